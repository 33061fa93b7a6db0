import numpy as np

from asymloc_jax.deploy import extractor as api
from asymloc_jax.deploy import feature_cache


class Counting:
    """Fake extractor: features are a function of the image; counts network calls."""

    max_num_keypoints = 7
    info = {"preset": "fake"}

    def __init__(self):
        self.calls = []

    def extract_batch(self, images, max_num_keypoints=None):
        self.calls.append(len(images))
        return [{"keypoints": np.full((max_num_keypoints, 2), float(im.sum()), np.float32),
                 "descriptors": np.ones((max_num_keypoints, 4), np.float32)}
                for im in images]


def test_each_image_is_extracted_once_per_budget():
    inner = Counting()
    c = feature_cache.CachedExtractor(inner)
    a, b = np.zeros((4, 5), np.uint8), np.ones((4, 5), np.uint8)
    out = c.extract_batch([a, b, a])  # duplicate inside one batch: computed once
    assert inner.calls == [2] and len(c) == 2
    assert out[0]["keypoints"].shape == (7, 2) and out[1]["keypoints"][0, 0] == 20
    f = c.extract(b.copy())  # same pixels, different array object: a hit
    assert inner.calls == [2] and f["keypoints"][0, 0] == 20
    c.extract(b, max_num_keypoints=3)  # another budget: computed
    c.extract(b.astype(np.float32))  # another dtype: computed
    c.extract(np.ones((5, 4), np.uint8))  # same bytes, another shape: computed
    assert inner.calls == [2, 1, 1, 1] and (c.hits, c.misses) == (2, 5)
    f["keypoints"][:] = -1  # callers get copies
    assert c.extract(b)["keypoints"][0, 0] == 20
    assert c.info == {"preset": "fake"} and c.max_num_keypoints == 7  # delegated
    c.clear()
    c.extract(b)
    assert inner.calls[-1] == 1 and len(c) == 1


def test_cached_equals_uncached_on_a_shipped_student():
    e = api.load_extractor("asymloc-xfeat-s50k")
    rng = np.random.default_rng(0)
    img = (rng.random((96, 128)) * 255).astype(np.uint8)
    ref = e.extract(img, 64)
    c = feature_cache.CachedExtractor(e)
    for _ in range(2):
        got = c.extract(img, 64)
        assert set(got) == set(ref)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k])
    assert (c.hits, c.misses) == (1, 1)
