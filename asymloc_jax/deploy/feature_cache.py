"""Compute each image's features once: a memoising wrapper around an extractor.

In asymmetric evaluation the map (teacher) side is fixed while many query models are
compared against it, exactly as in deployment, where the map is built offline once.
`CachedExtractor(teacher)` returns the features of an image it has already seen (same
pixels, shape, dtype and keypoint budget) without running the network again.

    teacher = CachedExtractor(asymloc_jax.load_extractor("xfeat"))
    for student in students:
        hpatches.evaluate(student, teacher, root)   # teacher runs once per image in all

Entries are never evicted (a 2048-keypoint XFeat entry is about 0.5 MB); call `clear()`
to drop them. Returned arrays are copies, so callers may modify them freely.
"""

from __future__ import annotations

import hashlib
import os
import zipfile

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


def weights_digest(variables):
    """A short content hash of a model's variables (every leaf's bytes, in tree order)."""
    import jax

    h = hashlib.blake2b(digest_size=12)
    for leaf in jax.tree_util.tree_leaves(variables):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(a.dtype.str.encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def extractor_fingerprint(extractor):
    """What an Extractor's output depends on besides the image and the keypoint budget:
    its network, weights and every extraction option -> a hex string."""
    e = extractor
    parts = [e.name, e.info.get("preset", ""), weights_digest(e.variables), e.subpixel,
             e.nms_radius, e.border, e.threshold, e.resize, e.resize_max, e.scales,
             getattr(e, "rotations", (0.0,)), e.scale_budget, e.scale_nms]
    return hashlib.blake2b(repr(parts).encode(), digest_size=10).hexdigest()


class DiskFeatureCache(CachedExtractor):
    """A CachedExtractor that also keeps every entry on disk, one `.npz` per image and
    keypoint budget in `folder/<fingerprint>/`, written atomically (outputs.atomic_path):
    a run that is interrupted keeps what it finished and the next one starts there.
    `fingerprint` names the model and its options (extractor_fingerprint); give two
    extractors the same one only when they give the same features."""

    def __init__(self, extractor, folder, fingerprint=None):
        super().__init__(extractor)
        self.fingerprint = fingerprint or extractor_fingerprint(extractor)
        self.folder = os.path.join(folder, self.fingerprint)
        self.disk_hits = 0

    def _path(self, key):
        digest, shape, dtype, k = key
        return os.path.join(self.folder, f"{digest}-{'x'.join(map(str, shape))}-{k}.npz")

    def extract_batch(self, images, max_num_keypoints=None):
        k = self.extractor.max_num_keypoints if max_num_keypoints is None \
            else max_num_keypoints
        for im in images:
            key = image_key(im, k)
            if key not in self._cache:
                path = self._path(key)
                if os.path.exists(path):
                    try:
                        with np.load(path) as z:
                            self._cache[key] = {n: z[n] for n in z.files}
                        self.disk_hits += 1
                    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # damaged: anew
                        pass
        before = set(self._cache)
        out = super().extract_batch(images, max_num_keypoints)
        from asymloc_jax import outputs

        for key in set(self._cache) - before:
            with outputs.atomic_path(self._path(key)) as tmp:
                np.savez(tmp, **self._cache[key])
        return out
