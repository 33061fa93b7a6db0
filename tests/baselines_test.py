import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax import baselines
from conftest import dense_pair_views, sampled_pair_descriptors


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
    def f(x):
        return float(baselines.rkd(jnp.asarray(x, jnp.float32), t, jnp.ones(12, bool)))

    h = 1e-2
    e = np.zeros_like(s)
    e[5, 2] = h
    assert float(g[5, 2]) == pytest.approx((f(s + e) - f(s - e)) / (2 * h), rel=0.1, abs=1e-3)


def _np_rkd(s, t, mask, cross, lambda_d=1.0, lambda_a=2.0, n_angle=48):
    """Loop-by-loop RKD (Park et al. 2019) in float64; cross: student item s_i against
    teacher items t_j, t_k (i != j != k in the angles)."""
    hub = lambda x: 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5  # noqa: E731
    idx = [i for i in range(len(s)) if mask[i]]
    other = t if cross else s
    pairs = [(i, j) for i in idx for j in idx if i != j]
    ds = {(i, j): np.linalg.norm(s[i] - other[j]) for i, j in pairs}
    dt = {(i, j): np.linalg.norm(t[i] - t[j]) for i, j in pairs}
    ms, mt = np.mean(list(ds.values())), np.mean(list(dt.values()))
    l_d = np.mean([hub(ds[p] / ms - dt[p] / mt) for p in pairs])

    def cos(a, b):
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        return 0.0 if na < 1e-6 or nb < 1e-6 else float(a @ b) / (na * nb)

    k = min(n_angle, len(s))
    terms = []
    for i in (v for v in idx if v < k):
        for j in (v for v in idx if v < k):
            for m in (v for v in idx if v < k):
                if cross and (i == j or m == j):
                    continue
                a_s = cos(s[i] - other[j], other[m] - other[j])
                a_t = cos(t[i] - t[j], t[m] - t[j])
                terms.append(hub(a_s - a_t))
    return lambda_d * l_d + lambda_a * float(np.mean(terms))


@pytest.mark.parametrize("cross", [True, False])
def test_rkd_matches_a_loop_by_loop_numpy_rederivation(cross):
    rng = np.random.default_rng(11)
    s, t = _norm(rng.normal(size=(10, 6))), _norm(rng.normal(size=(10, 6)))
    mask = np.ones(10, bool)
    mask[[3, 8]] = False
    got = baselines.rkd(jnp.asarray(s, jnp.float32), jnp.asarray(t, jnp.float32),
                        jnp.asarray(mask), n_angle=7, cross=cross)
    assert float(got) == pytest.approx(_np_rkd(s, t, mask, cross, n_angle=7), rel=1e-4)


def test_within_space_rkd_cannot_tell_a_rotated_student_and_cross_rkd_can():
    # Park et al.'s relations hold for any rotation of the student's space, so they
    # cannot make the student's descriptors the teacher's; the cross-space form can
    rng = np.random.default_rng(5)
    t = _norm(rng.normal(size=(24, 8)))
    q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
    s = jnp.asarray(t @ q, jnp.float32)  # the same relations, another basis
    t, mask = jnp.asarray(t, jnp.float32), jnp.ones(24, bool)
    assert float(baselines.rkd(s, t, mask, cross=False)) < 1e-5
    assert float(baselines.rkd(s, t, mask, cross=True)) > 0.05
    assert float(baselines.rkd(t, t, mask, cross=True)) < 1e-5


@pytest.mark.parametrize("cross", [True, False])
def test_the_rkd_config_key_reaches_the_loss(cross):
    from asymloc_jax import objectives
    from asymloc_jax.train import config_lib

    rng = np.random.default_rng(2)
    h, w, d = 10, 12, 8

    ta, tb, sa, sb = dense_pair_views(rng, h, w, d)
    H, valid = jnp.eye(3), jnp.ones((h, w), bool)
    cfg = config_lib.base_config(name="t", teacher="silk", student="silk-s5k",
                                 method="rkd", crop=(h, w), batch_size=1, steps=1,
                                 stages="student").loss
    assert cfg.rkd_cross is True  # the paper's asymmetric use is the default
    with cfg.unlocked():
        cfg.num_positions = 30
    cfg.rkd_cross = cross
    key = jax.random.key(0)
    out = objectives.pair_loss(key, ta, tb, sa, sb, H, valid, cfg=cfg)
    g, m = sampled_pair_descriptors(key, (ta, tb, sa, sb), (h, w), H, valid, 30)
    ref = _np_rkd(g["sa"], g["ta"], m, cross) + _np_rkd(g["sb"], g["tb"], m, cross)
    assert float(out["desc"]) == pytest.approx(ref, rel=1e-3)
    if not cross:  # the within-space switch on another method would be silently ignored
        cfg.method = "csd"
        with pytest.raises(ValueError, match="rkd_cross"):
            objectives.pair_loss(key, ta, tb, sa, sb, H, valid, cfg=cfg)
