"""Compute each image's features once: a memoising wrapper around an extractor.

In asymmetric evaluation the map (teacher) side is fixed while many query models are
compared against it, exactly as in deployment, where the map is built offline once.
`CachedExtractor(teacher)` returns the features of an image it has already seen (same
pixels, shape, dtype and keypoint budget) without running the network again.

    teacher = CachedExtractor(asymloc_jax.load_extractor("xfeat"))
    for student in students:
        hpatches_eval(student, teacher, root)   # teacher runs once per image in all

Entries are never evicted (a 2048-keypoint XFeat entry is about 0.5 MB); call `clear()`
to drop them. Returned arrays are copies, so callers may modify them freely.
"""

from __future__ import annotations

import hashlib

import numpy as np


def image_key(image, max_num_keypoints):
    """Content key of one image array and a keypoint budget."""
    a = np.ascontiguousarray(image)
    digest = hashlib.blake2b(a.tobytes(), digest_size=16).hexdigest()
    return digest, a.shape, a.dtype.str, int(max_num_keypoints)


class CachedExtractor:
    """Wraps anything with `extract_batch(images, max_num_keypoints)` (api.Extractor);
    other attributes (`info`, `descriptor_dim`, ...) are the wrapped extractor's."""

    def __init__(self, extractor):
        self.extractor = extractor
        self._cache = {}
        self.hits = 0
        self.misses = 0

    def __getattr__(self, name):
        if name == "extractor":  # not yet set (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.extractor, name)

    def __len__(self):
        return len(self._cache)

    def clear(self):
        self._cache.clear()

    def extract_batch(self, images, max_num_keypoints=None):
        k = self.extractor.max_num_keypoints if max_num_keypoints is None \
            else max_num_keypoints
        keys = [image_key(im, k) for im in images]
        todo = {}
        for im, key in zip(images, keys):
            if key not in self._cache and key not in todo:
                todo[key] = im
        self.misses += len(todo)
        self.hits += len(keys) - len(todo)
        if todo:
            for key, feats in zip(todo, self.extractor.extract_batch(list(todo.values()), k)):
                self._cache[key] = feats
        return [{n: np.array(v, copy=True) for n, v in self._cache[key].items()}
                for key in keys]

    def extract(self, image, max_num_keypoints=None):
        return self.extract_batch([image], max_num_keypoints)[0]

    __call__ = extract
