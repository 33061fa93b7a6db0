import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asymloc_jax
from asymloc_jax import matching


def _np_mnn(d0, d1):
    s = d0 @ d1.T
    a, b = s.argmax(1), s.argmax(0)
    return np.where(b[a] == np.arange(len(d0)), a, -1)


def _desc(rng, n, d=16):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("block", [7, 64, 4096])
def test_mnn_equals_numpy_brute_force(block):
    rng = np.random.default_rng(0)
    d0, d1 = _desc(rng, 100), _desc(rng, 83)
    m = jax.jit(matching.match_mnn, static_argnames=("block_size",))(d0, d1, block_size=block)
    np.testing.assert_array_equal(m, _np_mnn(d0, d1))


def test_masks_and_min_similarity():
    rng = np.random.default_rng(1)
    d0 = _desc(rng, 30)
    d1 = d0 + 0.01 * rng.normal(size=d0.shape).astype(np.float32)
    m = matching.match_mnn(d0, d1)
    np.testing.assert_array_equal(m, np.arange(30))
    mask1 = np.ones(30, bool)
    mask1[5] = False
    m = np.asarray(matching.match_mnn(d0, d1, mask1=mask1))
    assert m[5] != 5 and 5 not in m
    mask0 = np.ones(30, bool)
    mask0[3] = False
    assert int(matching.match_mnn(d0, d1, mask0=mask0)[3]) == -1
    d2 = _desc(rng, 40)
    ref = _np_mnn(d0, d2)
    sim = (d0 @ d2.T)[np.arange(30), ref]
    expected = np.where((ref >= 0) & (sim >= 0.3), ref, -1)
    assert (expected == -1).any() and (expected >= 0).any()
    np.testing.assert_array_equal(matching.match_mnn(d0, d2, min_similarity=0.3), expected)


def test_empty_nan_and_public_pairs():
    rng = np.random.default_rng(2)
    d = _desc(rng, 10)
    assert asymloc_jax.match_mnn(d[:0], d).shape == (0, 2)
    assert matching.match_mnn(jnp.zeros((0, 16)), d).shape == (0,)
    bad = d.copy()
    bad[2] = np.nan
    m = np.asarray(matching.match_mnn(bad, d))
    assert m[2] == -1 and 2 not in m[np.arange(10) != 2]
    pairs = asymloc_jax.match_mnn(d, d)
    assert pairs.dtype == np.int64 and pairs.shape == (10, 2)
    np.testing.assert_array_equal(pairs[:, 0], pairs[:, 1])
    with pytest.raises(ValueError, match="dimensions differ"):
        asymloc_jax.match_mnn(d, d[:, :8])


def test_row_buckets_by_hand():
    got = {n: matching.padded_rows(n) for n in (1, 256, 257, 384, 385, 513, 1000, 1025,
                                                1537, 2048, 2049, 100_000)}
    assert got == {1: 256, 256: 256, 257: 384, 384: 384, 385: 512, 513: 768, 1000: 1024,
                   1025: 1536, 1537: 2048, 2048: 2048, 2049: 3072, 100_000: 131072}


def test_host_helper_pads_to_buckets_so_compilations_stay_bounded():
    # keypoint counts differ per image; every (N, M) used to compile (and keep) a new
    # program, which on a long run exhausts the process's memory maps
    rng = np.random.default_rng(4)
    sizes = [(300, 310), (301, 333), (350, 299), (384, 290), (290, 384), (1000, 900),
             (1020, 800), (999, 1024), (5, 7), (1, 200)]
    before = matching._jit_match._cache_size()
    for n, m in sizes:
        d0, d1 = _desc(rng, n), _desc(rng, m)
        d1[: min(n, m) // 2] = d0[: min(n, m) // 2]  # some true matches among the noise
        pairs, scores = matching.match_mnn_numpy(d0, d1, return_scores=True)
        ref = _np_mnn(d0, d1)
        i = np.nonzero(ref >= 0)[0]
        np.testing.assert_array_equal(pairs, np.stack([i, ref[i]], 1))
        np.testing.assert_allclose(scores, np.sum(d0[i] * d1[ref[i]], 1), atol=1e-5)
    # buckets: (384, 384) x5, (1024, 1024) x2, (1024, 768), (256, 256) x2 -> 3 programs
    assert matching._jit_match._cache_size() - before <= 3
