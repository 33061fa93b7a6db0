import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax import baselines


def _norm(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _np_silk(d0, d1, l0, l1, c0, c1, T):
    S = d0 @ d1.T / T
    lse_r = np.log(np.exp(S).sum(1))
    lse_c = np.log(np.exp(S).sum(0))
    v0, v1 = c0 >= 0, c1 >= 0
    desc = (-(S[np.arange(len(d0)), np.clip(c0, 0, None)] - lse_r)[v0].mean()
            - (S[np.clip(c1, 0, None), np.arange(len(d1))] - lse_c)[v1].mean())
    nn01, nn10 = S.argmax(1), S.argmax(0)
    ok0 = (nn10[nn01] == np.arange(len(d0))) & (nn01 == c0)
    ok1 = (nn01[nn10] == np.arange(len(d1))) & (nn10 == c1)
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731
    b0 = np.where(ok0, sp(-l0), sp(l0))[v0].sum()
    b1 = np.where(ok1, sp(-l1), sp(l1))[v1].sum()
    return desc, (b0 + b1) / (v0.sum() + v1.sum())


@pytest.mark.parametrize("block", [3, 16, 1000])
def test_silk_loss_matches_numpy_and_blocking(block):
    rng = np.random.default_rng(0)
    d0 = _norm(rng.normal(size=(20, 6)))
    d1 = _norm(d0 + 0.3 * rng.normal(size=(20, 6)))
    c0 = np.arange(20)
    c0[[3, 7]] = -1
    c1 = c0.copy()
    l0, l1 = rng.normal(size=20), rng.normal(size=20)
    out = baselines.silk_loss(*(jnp.asarray(x, jnp.float32) for x in (d0, d1, l0, l1)),
                              jnp.asarray(c0), jnp.asarray(c1), temperature=0.2,
                              block_size=block)
    ref_d, ref_k = _np_silk(d0, d1, l0, l1, c0, c1, 0.2)
    assert float(out["desc"]) == pytest.approx(ref_d, rel=1e-4)
    assert float(out["keypoint"]) == pytest.approx(ref_k, rel=1e-4)
    g = jax.grad(lambda x: baselines.silk_loss(x, jnp.asarray(d1, jnp.float32),
                                               jnp.asarray(l0, jnp.float32),
                                               jnp.asarray(l1, jnp.float32),
                                               jnp.asarray(c0), jnp.asarray(c1),
                                               block_size=block)["total"])(
        jnp.asarray(d0, jnp.float32))
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize("method", ["naive", "rkd", "csd", "d3still"])
def test_distillation_losses_vanish_when_student_equals_teacher(method):
    rng = np.random.default_rng(1)
    t = jnp.asarray(_norm(rng.normal(size=(16, 8))), jnp.float32)
    mask = jnp.ones(16, bool)
    assert abs(float(baselines.descriptor_loss(method, t, t, mask))) < 1e-4
    s = jnp.asarray(_norm(rng.normal(size=(16, 8))), jnp.float32)
    assert float(baselines.descriptor_loss(method, s, t, mask)) > 1e-3


def test_aml_hand_case_and_masks():
    t = jnp.eye(3)
    s = jnp.eye(3)
    # positives at distance 0, negatives at sqrt(2) > margin -> zero loss
    assert float(baselines.aml_contrastive(s, t, jnp.ones(3, bool), margin=1.0)) == 0.0
    v = float(baselines.aml_contrastive(s, t, jnp.ones(3, bool), margin=2.0))
    assert v == pytest.approx(0.5 * (2 - np.sqrt(2)) ** 2, rel=1e-4)
    mask = jnp.array([1, 1, 0], bool)
    s2 = s.at[2].set(jnp.array([1.0, 0, 0]))  # garbage in the masked row
    assert float(baselines.aml_contrastive(s2, t, mask, margin=2.0)) == pytest.approx(v)


def test_soft_bce_and_cell_ce():
    assert float(baselines.soft_bce(jnp.zeros(4), jnp.full(4, 0.5))) == pytest.approx(np.log(2))
    logits = jnp.zeros((2, 2, 65))
    assert float(baselines.soft_cell_ce(logits, logits)) == pytest.approx(np.log(65), rel=1e-5)


def test_rkd_gradient_is_finite_with_zero_and_duplicate_difference_vectors():
    # the angle term's difference vectors are zero on the diagonal (and for duplicate
    # descriptors); a plain vector norm has a NaN gradient there
    rng = np.random.default_rng(3)
    s = _norm(rng.normal(size=(12, 8)))
    s[1] = s[0]
    t = jnp.asarray(_norm(rng.normal(size=(12, 8))), jnp.float32)
    g = jax.grad(lambda x: baselines.rkd(x, t, jnp.ones(12, bool)))(jnp.asarray(s, jnp.float32))
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
    # central finite difference on one coordinate of a non-duplicate row
    f = lambda x: float(baselines.rkd(jnp.asarray(x, jnp.float32), t, jnp.ones(12, bool)))
    h = 1e-2
    e = np.zeros_like(s)
    e[5, 2] = h
    assert float(g[5, 2]) == pytest.approx((f(s + e) - f(s - e)) / (2 * h), rel=0.1, abs=1e-3)
