import numpy as np

from asymloc_jax.models import extractor as api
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


def test_disk_cache_resumes_and_survives_a_damaged_entry(tmp_path):
    """Entries are one .npz per image and budget: a second cache on the same folder
    extracts nothing; a truncated entry (a crash outside the atomic write) is extracted
    again; another fingerprint (model or options) never sees the first one's entries."""
    a, b = np.zeros((4, 5), np.uint8), np.ones((4, 5), np.uint8)
    first = Counting()
    c = feature_cache.DiskFeatureCache(first, str(tmp_path), fingerprint="m1")
    ref = c.extract_batch([a, b])
    files = sorted((tmp_path / "m1").glob("*.npz"))
    assert first.calls == [2] and len(files) == 2
    again = Counting()
    c2 = feature_cache.DiskFeatureCache(again, str(tmp_path), fingerprint="m1")
    out = c2.extract_batch([a, b])
    assert again.calls == [] and c2.disk_hits == 2
    np.testing.assert_array_equal(out[1]["keypoints"], ref[1]["keypoints"])
    files[0].write_bytes(files[0].read_bytes()[:20])
    third = Counting()
    feature_cache.DiskFeatureCache(third, str(tmp_path), fingerprint="m1").extract_batch([a, b])
    assert third.calls == [1]
    other = Counting()
    feature_cache.DiskFeatureCache(other, str(tmp_path), fingerprint="m2").extract_batch([a])
    assert other.calls == [1]
    assert not list(tmp_path.rglob(".*tmp*"))  # no temporary file left behind


def test_fingerprint_follows_weights_and_options():
    import asymloc_jax

    x = asymloc_jax.load_extractor("asymloc-xfeat-s50k")
    fp = feature_cache.extractor_fingerprint
    assert fp(x) == fp(asymloc_jax.load_extractor("asymloc-xfeat-s50k"))
    assert fp(x) != fp(asymloc_jax.load_extractor("asymloc-xfeat-s50k", subpixel=False))
    assert fp(x) != fp(asymloc_jax.load_extractor("asymloc-xfeat-s50k", scales=(1, 0.5)))
    assert fp(x) != fp(asymloc_jax.load_extractor("asymloc-xfeat-s50k", rotations=(0, 90)))
    assert fp(x) != fp(asymloc_jax.load_extractor("asymloc-xfeat-s100k"))
