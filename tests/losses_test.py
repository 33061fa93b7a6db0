import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax import losses
from conftest import dense_pair_views, sampled_pair_descriptors


def _np_softmax(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def _np_P(d0, d1, w0, w1, T):
    S = d0 @ d1.T / T
    return w0[:, None] * w1[None] * _np_softmax(S, 1) * _np_softmax(S, 0)


def _np_kl(sim_st, w_s, sim_tt, wr, wc, ts, tt):
    a = (w_s / ts)[:, None] * sim_st * (wc / tt)[None]
    b = (wr / tt)[:, None] * sim_tt * (wc / tt)[None]

    def kl(p, q):
        return np.sum(p * (np.log(p) - np.log(q)), axis=-1).mean()

    rows = kl(_np_softmax(b, 1), _np_softmax(a, 1))
    cols = kl(_np_softmax(b, 0).T, _np_softmax(a, 0).T)
    return rows + cols


def _rand(rng, n, m, d=8):
    d0 = rng.normal(size=(n, d))
    d1 = rng.normal(size=(m, d))
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    return d0, d1, rng.uniform(0.05, 0.95, n), rng.uniform(0.05, 0.95, m)


def test_mutual_matching_matrix_matches_numpy():
    rng = np.random.default_rng(0)
    d0, d1, w0, w1 = _rand(rng, 7, 5)
    P = losses.mutual_matching_matrix(*(jnp.asarray(x, jnp.float32) for x in
                                        (d0, d1, w0, w1)), 0.3)
    np.testing.assert_allclose(P, _np_P(d0, d1, w0, w1, 0.3), atol=1e-5)


def test_softmaxes_normalise():
    rng = np.random.default_rng(1)
    d0, d1, _, _ = _rand(rng, 6, 4)
    one0, one1 = jnp.ones(6), jnp.ones(4)
    # with unit weights, P = r * c and r sums to 1 over rows: check via log space parts
    S = jnp.asarray(d0 @ d1.T / 0.2)
    r = jax.nn.softmax(S, axis=1)
    c = jax.nn.softmax(S, axis=0)
    P = losses.mutual_matching_matrix(jnp.asarray(d0), jnp.asarray(d1), one0, one1, 0.2)
    np.testing.assert_allclose(P, r * c, atol=1e-6)
    np.testing.assert_allclose(r.sum(1), 1, atol=1e-6)
    np.testing.assert_allclose(c.sum(0), 1, atol=1e-6)


def test_match_nll_hand_computed_and_threshold():
    P = jnp.array([[0.5, 0.1], [0.2, 0.25]])
    gt = jnp.array([[True, False], [False, True]])
    conf = jnp.array([0.9, 0.7])
    v = losses.match_nll(P, gt, conf, 0.65)
    assert float(v) == pytest.approx(-(np.log(0.5) + np.log(0.25)) / 2, rel=1e-6)
    v = losses.match_nll(P, gt, conf, 0.8)
    assert float(v) == pytest.approx(-np.log(0.5), rel=1e-6)
    assert float(losses.match_nll(P, gt, conf, 0.95)) == 0.0
    assert np.isfinite(float(losses.match_nll(jnp.zeros((2, 2)), gt, conf, 0.5)))


def test_joint_distillation_kl_matches_numpy_and_is_zero_for_equal():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(6, 5))
    b = rng.normal(size=(6, 5))
    ws, wr, wc = rng.uniform(0.1, 0.9, 6), rng.uniform(0.1, 0.9, 6), rng.uniform(0.1, 0.9, 5)
    f = jax.jit(losses.joint_distillation_kl)
    v = f(*(jnp.asarray(x, jnp.float32) for x in (a, ws, b, wr, wc)), 0.5, 0.3)
    assert float(v) == pytest.approx(_np_kl(a, ws, b, wr, wc, 0.5, 0.3), rel=1e-4)
    z = f(jnp.asarray(b), jnp.asarray(wr), jnp.asarray(b), jnp.asarray(wr), jnp.asarray(wc),
          0.5, 0.5)
    assert abs(float(z)) < 1e-6


def test_masked_entries_have_no_effect():
    rng = np.random.default_rng(3)
    d0, d1, w0, w1 = (jnp.asarray(x, jnp.float32) for x in _rand(rng, 6, 6))
    mask = jnp.array([1, 1, 1, 1, 0, 0], bool)
    P = losses.mutual_matching_matrix(d0, d1, w0, w1, 0.3, mask, mask)
    P4 = losses.mutual_matching_matrix(d0[:4], d1[:4], w0[:4], w1[:4], 0.3)
    np.testing.assert_allclose(P[:4, :4], P4, atol=1e-6)
    assert float(jnp.abs(P[4:]).max()) == 0.0
    sa, sb = rng.normal(size=(6, 6)), rng.normal(size=(6, 6))
    args = [jnp.asarray(x, jnp.float32) for x in (sa, w0, sb, w1, w1)]
    full = losses.joint_distillation_kl(*args, 0.5, 0.5, mask, mask)
    cut = losses.joint_distillation_kl(*[x[:4, :4] if x.ndim == 2 else x[:4] for x in args],
                                       0.5, 0.5)
    assert float(full) == pytest.approx(float(cut), rel=1e-5)
    # garbage in padded rows changes nothing
    args2 = [a.at[4:].set(1e3) for a in args]
    assert float(losses.joint_distillation_kl(*args2, 0.5, 0.5, mask, mask)) == pytest.approx(
        float(full), rel=1e-5)


def _features(rng, n, d=8):
    def f():
        x = rng.normal(size=(n, d))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        return {"desc": jnp.asarray(x, jnp.float32),
                "w": jnp.asarray(rng.uniform(0.3, 0.95, n), jnp.float32)}
    return f(), f(), f(), f()


def test_asymloc_loss_terms_match_the_equations():
    rng = np.random.default_rng(4)
    ta, tb, sa, sb = _features(rng, 10)
    mask = jnp.ones(10, bool)
    out = losses.asymloc_loss(ta, tb, sa, sb, mask, temperature=0.1, tau_d=0.5, lambda_kd=2.0)
    npf = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in
           zip("ta tb sa sb".split(), (ta, tb, sa, sb))}
    P_ts = _np_P(npf["ta"]["desc"], npf["sb"]["desc"], npf["ta"]["w"], npf["sb"]["w"], 0.1)
    sel = npf["ta"]["w"] > 0.5
    ref_ts = -np.log(np.diag(P_ts))[sel].mean()
    P_st = _np_P(npf["sa"]["desc"], npf["tb"]["desc"], npf["sa"]["w"], npf["tb"]["w"], 0.1)
    sel = npf["tb"]["w"] > 0.5
    ref_st = -np.log(np.diag(P_st))[sel].mean()
    S = lambda a, b: npf[a]["desc"] @ npf[b]["desc"].T / 0.1  # noqa: E731
    kd_st = _np_kl(S("sa", "tb"), npf["sa"]["w"], S("ta", "tb"), npf["ta"]["w"],
                   npf["tb"]["w"], 0.5, 0.5)
    kd_ts = _np_kl(S("sb", "ta"), npf["sb"]["w"], S("tb", "ta"), npf["tb"]["w"],
                   npf["ta"]["w"], 0.5, 0.5)
    assert float(out["match_ts"]) == pytest.approx(ref_ts, rel=1e-4)
    assert float(out["match_st"]) == pytest.approx(ref_st, rel=1e-4)
    assert float(out["kd_st"]) == pytest.approx(kd_st, rel=1e-3)
    assert float(out["kd_ts"]) == pytest.approx(kd_ts, rel=1e-3)
    assert float(out["total"]) == pytest.approx(ref_ts + ref_st + 2 * (kd_st + kd_ts),
                                                rel=1e-3)
    one = losses.asymloc_loss(ta, tb, sa, sb, mask, temperature=0.1, tau_d=0.5,
                              one_sided=True)
    assert float(one["match_st"]) == 0.0 and float(one["kd_st"]) == 0.0
    kd_only = losses.asymloc_loss(ta, tb, sa, sb, mask, temperature=0.1, use_match=False)
    assert float(kd_only["total"]) == pytest.approx(2 * (kd_st + kd_ts), rel=1e-3)


def test_kd_conf_power_reweights_only_the_kd_terms():
    rng = np.random.default_rng(6)
    ta, tb, sa, sb = _features(rng, 9)
    mask = jnp.ones(9, bool)
    kw = dict(temperature=0.1, tau_d=0.5, lambda_kd=2.0)
    paper = losses.asymloc_loss(ta, tb, sa, sb, mask, **kw)
    npf = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in
           zip("ta tb sa sb".split(), (ta, tb, sa, sb))}
    S = lambda a, b: npf[a]["desc"] @ npf[b]["desc"].T / 0.1  # noqa: E731
    for p in (0.0, 0.5):
        out = losses.asymloc_loss(ta, tb, sa, sb, mask, kd_conf_power=p, **kw)
        w = {k: npf[k]["w"] ** p for k in npf}
        # p = 0: no detector weighting at all, S_bar = S / (tau_s tau_t)
        kd_st = _np_kl(S("sa", "tb"), w["sa"], S("ta", "tb"), w["ta"], w["tb"], 0.5, 0.5)
        kd_ts = _np_kl(S("sb", "ta"), w["sb"], S("tb", "ta"), w["tb"], w["ta"], 0.5, 0.5)
        assert float(out["kd_st"]) == pytest.approx(kd_st, rel=1e-3)
        assert float(out["kd_ts"]) == pytest.approx(kd_ts, rel=1e-3)
        # L_match keeps the paper's w-weighted P and threshold
        assert float(out["match_ts"]) == pytest.approx(float(paper["match_ts"]), rel=1e-6)
        assert float(out["match_st"]) == pytest.approx(float(paper["match_st"]), rel=1e-6)
        assert float(out["kd_st"]) != pytest.approx(float(paper["kd_st"]), rel=1e-3)
    # p = 0: the student's confidence gets no gradient from L_KD (finite, not NaN)
    g = jax.grad(lambda w: losses.asymloc_loss(
        ta, tb, dict(sa, w=w), sb, mask, use_match=False, kd_conf_power=0.0,
        **kw)["total"])(sa["w"])
    assert np.all(np.asarray(g) == 0.0)


def test_tau_desc_splits_the_match_threshold_between_detector_and_descriptor():
    rng = np.random.default_rng(11)
    ta, tb, sa, sb = _features(rng, 12)
    mask = jnp.asarray(np.arange(12) != 3)
    kw = dict(temperature=0.1, tau_d=0.6, lambda_kd=2.0)
    npf = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in
           zip("ta tb sa sb".split(), (ta, tb, sa, sb))}
    m = np.asarray(mask)
    # NumPy reference on the 11 valid positions only (a masked position is not there)
    ta_, sb_ = ({k: v[m] for k, v in npf[n].items()} for n in ("ta", "sb"))
    S = ta_["desc"] @ sb_["desc"].T / 0.1
    desc_part = -np.log(np.diag(_np_softmax(S, 1)) * np.diag(_np_softmax(S, 0)))
    det_part = -np.log(ta_["w"] * sb_["w"])
    conf = ta_["w"]
    for tau_desc in (0.0, 0.4):
        out = losses.asymloc_loss(ta, tb, sa, sb, mask, tau_desc=tau_desc, **kw)
        ref = det_part[conf > 0.6].mean() + desc_part[conf > tau_desc].mean()
        assert float(out["match_ts"]) == pytest.approx(ref, rel=1e-4)
    # tau_desc = tau_d is the paper's single-threshold L_match (and None is the default)
    paper = losses.asymloc_loss(ta, tb, sa, sb, mask, **kw)
    same = losses.asymloc_loss(ta, tb, sa, sb, mask, tau_desc=0.6, **kw)
    ref = (det_part + desc_part)[conf > 0.6].mean()
    assert float(paper["match_ts"]) == pytest.approx(ref, rel=1e-4)
    for k in ("match_ts", "match_st", "total"):
        assert float(same[k]) == pytest.approx(float(paper[k]), rel=1e-5)
    # the descriptor part at low-confidence positions never reaches the student's w
    low = np.asarray(conf <= 0.6)
    g = jax.grad(lambda w: losses.asymloc_loss(
        ta, tb, sa, dict(sb, w=w), mask, tau_desc=0.0, use_kd=False, one_sided=True,
        **kw)["total"])(sb["w"])
    g = np.asarray(g)[m]
    assert 0 < low.sum() < low.size
    assert np.all(g[low] == 0.0) and np.all(g[~low] < 0.0)


def test_kd_zero_when_student_equals_teacher():
    rng = np.random.default_rng(5)
    ta, tb, _, _ = _features(rng, 8)
    out = losses.asymloc_loss(ta, tb, ta, tb, jnp.ones(8, bool))
    assert abs(float(out["kd_st"])) < 1e-5 and abs(float(out["kd_ts"])) < 1e-5


def test_gradients_match_finite_differences_in_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(6)
        ta, tb, sa, sb = _features(rng, 6, 4)
        to64 = lambda t: jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), t)  # noqa
        ta, tb, sa, sb = map(to64, (ta, tb, sa, sb))
        mask = jnp.ones(6, bool)

        def f(x):
            s_b = {"desc": x, "w": sb["w"]}
            return losses.asymloc_loss(ta, tb, sa, s_b, mask, temperature=0.2,
                                       tau_d=0.3)["total"]

        x0 = sb["desc"]
        g = jax.grad(f)(x0)
        assert bool(jnp.all(jnp.isfinite(g)))
        eps = 1e-6
        for idx in [(0, 0), (3, 2), (5, 1)]:
            e = jnp.zeros_like(x0).at[idx].set(eps)
            fd = (f(x0 + e) - f(x0 - e)) / (2 * eps)
            assert float(g[idx]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8)


def test_jit_vmap_equals_loop_and_no_retracing():
    rng = np.random.default_rng(7)
    batch = [_features(rng, 8) for _ in range(3)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *batch)
    mask = jnp.ones((3, 8), bool)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(ta, tb, sa, sb, m):
        return jax.vmap(lambda *a: losses.asymloc_loss(*a)["total"])(ta, tb, sa, sb, m)

    v = batched(*stacked, mask)
    loop = [float(losses.asymloc_loss(*b, mask[0])["total"]) for b in batch]
    np.testing.assert_allclose(v, loop, rtol=1e-5)
    batched(*jax.tree.map(lambda x: x + 0.0, stacked), mask)  # same shapes: no retrace


def test_cell_positions_are_distinct_cells_at_the_teacher_argmax_pixel():
    from asymloc_jax import objectives

    logits = np.random.default_rng(0).normal(size=(4, 5, 65)).astype(np.float32)
    w = np.zeros((4, 5), np.float32)
    w[1, 2] = 1.0  # a confident cell is always drawn first among 50%-weighted ones
    pos = np.asarray(objectives.sample_cell_positions(jax.random.key(3), jnp.asarray(logits),
                                                      jnp.asarray(w), 64))
    assert pos.shape == (20, 2)  # min(64, 4 * 5): every cell exactly once
    cells = (pos // 8).astype(int)
    assert len({tuple(c) for c in cells}) == 20
    for (x, y), (cx, cy) in zip(pos.astype(int), cells):
        k = np.argmax(logits[cy, cx, :64])
        assert (x % 8, y % 8) == (k % 8, k // 8)
    # one draw: P(the confident cell) = 0.5 * 1 + 0.5 / 20 = 0.525
    draw = jax.jit(jax.vmap(lambda k: objectives.sample_cell_positions(
        k, jnp.asarray(logits), jnp.asarray(w), 1)[0]))
    first = np.asarray(draw(jax.random.split(jax.random.key(0), 400))) // 8
    hit = np.mean((first[:, 0] == 2) & (first[:, 1] == 1))
    assert 0.45 < hit < 0.60


def _np_csd(s, t, mask, tau=0.05, k=64):
    """CSD re-derived: per valid anchor, KL over its k most teacher-similar valid items."""
    idx = np.flatnonzero(mask)
    s, t = s[idx], t[idx]
    tt, st = t @ t.T, s @ t.T
    out = []
    for i in range(len(idx)):
        ctx = np.argsort(-tt[i], kind="stable")[:min(k, len(idx))]
        p, q = _np_softmax(tt[i, ctx] / tau, 0), _np_softmax(st[i, ctx] / tau, 0)
        out.append(np.sum(p * (np.log(p) - np.log(q))))
    return float(np.mean(out))


def test_csd_weight_adds_same_image_csd_to_the_asymloc_loss():
    from asymloc_jax import objectives
    from asymloc_jax.train import config_lib

    rng = np.random.default_rng(7)
    h, w, d = 12, 14, 8

    ta, tb, sa, sb = dense_pair_views(rng, h, w, d)
    H, valid = jnp.eye(3), jnp.ones((h, w), bool)
    cfg = config_lib.base_config(name="t", teacher="silk", student="silk-s5k",
                                 method="asymloc", crop=(h, w), batch_size=1, steps=1,
                                 stages="student").loss
    with cfg.unlocked():
        cfg.num_positions = 40
    key = jax.random.key(0)
    base = objectives.pair_loss(key, ta, tb, sa, sb, H, valid, cfg=cfg)
    cfg.csd_weight = 0.5
    out = objectives.pair_loss(key, ta, tb, sa, sb, H, valid, cfg=cfg)
    g, m = sampled_pair_descriptors(key, (ta, tb, sa, sb), (h, w), H, valid, 40)
    ref = _np_csd(g["sa"], g["ta"], m) + _np_csd(g["sb"], g["tb"], m)
    assert "csd" not in base
    assert float(out["csd"]) == pytest.approx(ref, rel=1e-3)
    assert float(out["total"]) == pytest.approx(float(base["total"]) + 0.5 * ref, rel=1e-4)
    cfg.method = "naive"  # silently ignoring the weight would mislabel a run
    with pytest.raises(ValueError, match="csd_weight"):
        objectives.pair_loss(key, ta, tb, sa, sb, H, valid, cfg=cfg)


def test_match_terms_from_the_diagonal_equal_the_full_matrix_in_value_and_gradient():
    """asymloc_loss's L_match reads only the ground-truth diagonal of log P; the full
    [N, N] log mutual matching matrix (with masks) gives the same value and gradient."""
    rng = np.random.default_rng(7)
    ta, tb, sa, sb = _features(rng, 24)
    mask = jnp.asarray(rng.random(24) > 0.25)
    n = 24
    gt = jnp.eye(n, dtype=bool) & mask[:, None] & mask[None, :]

    def full(s_b, s_a):
        lp_ts = losses.log_mutual_matching_matrix(ta["desc"], s_b["desc"], ta["w"],
                                                  s_b["w"], 0.1, mask, mask)
        lp_st = losses.log_mutual_matching_matrix(s_a["desc"], tb["desc"], s_a["w"],
                                                  tb["w"], 0.1, mask, mask)
        return (losses.match_nll_from_log(lp_ts, gt, ta["w"], 0.5)
                + losses.match_nll_from_log(lp_st.T, gt, tb["w"], 0.5))

    def ours(s_b, s_a):
        out = losses.asymloc_loss(ta, tb, s_a, s_b, mask, temperature=0.1, tau_d=0.5,
                                  use_kd=False)
        return out["total"]

    v0, g0 = jax.value_and_grad(full, argnums=(0, 1))(sb, sa)
    v1, g1 = jax.value_and_grad(ours, argnums=(0, 1))(sb, sa)
    assert float(v1) == pytest.approx(float(v0), rel=1e-6)
    chex.assert_trees_all_close(g1, g0, atol=1e-6)


@pytest.mark.parametrize("temperature", [0.05, 0.02])  # one shared exp pass / two
@pytest.mark.parametrize("variant", [dict(tau_desc=0.0), dict(), dict(one_sided=True),
                                     dict(kd_conf_power=0.5, tau_desc=0.3)])
def test_asymloc_loss_equals_the_textbook_terms_in_value_and_gradient(temperature, variant):
    """asymloc_loss shares its exp passes (both normalisers of each L_match matrix from
    one exp; the teacher's joint space softmaxed once for both KD directions); the
    term-by-term reference (conftest.textbook_asymloc_loss) gives the same terms and the
    same gradient with respect to the student's descriptors and confidences."""
    from conftest import textbook_asymloc_loss

    rng = np.random.default_rng(11)
    ta, tb, sa, sb = _features(rng, 40, d=16)
    sa["w"] = jnp.asarray(rng.uniform(0.01, 0.99, 40), jnp.float32)  # the full range
    mask = jnp.asarray(rng.random(40) > 0.3)
    kw = dict(temperature=temperature, tau_d=0.5, **variant)

    def total(fn):
        return lambda s_a, s_b: fn(ta, tb, s_a, s_b, mask, **kw)["total"]

    got = losses.asymloc_loss(ta, tb, sa, sb, mask, **kw)
    ref = textbook_asymloc_loss(ta, tb, sa, sb, mask, **kw)
    for k in ("match_ts", "match_st", "kd_st", "kd_ts", "total"):
        assert float(got[k]) == pytest.approx(float(ref[k]), rel=2e-6, abs=1e-6), k
    g1 = jax.grad(total(losses.asymloc_loss), argnums=(0, 1))(sa, sb)
    g0 = jax.grad(total(textbook_asymloc_loss), argnums=(0, 1))(sa, sb)
    chex.assert_trees_all_close(g1, g0, atol=2e-5, rtol=1e-5)  # |g| up to ~10


def test_shared_normalisers_are_exact_at_the_extremes_and_finite_when_empty():
    """Cosines of +1 on the diagonal and -1 elsewhere put S at +-1/T, the widest range
    the shared exp pass admits; the logsumexps still equal NumPy's
    (float64), and a mask with nothing valid leaves the loss and its gradient finite."""
    n, T = 6, 0.05
    S = np.where(np.eye(n, dtype=bool), 1.0, -1.0) / T  # cosines of +-1
    valid = np.ones((n, n), bool)
    valid[2, 3] = valid[4, :] = False
    rows, cols = losses._row_col_logsumexp(jnp.asarray(S, jnp.float32), jnp.asarray(valid), T)

    def np_lse(x, axis):
        x = np.where(valid, x, -np.inf)
        m = np.max(x, axis=axis, keepdims=True)
        return np.squeeze(m + np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)), axis)

    ok_rows = valid.any(1)
    np.testing.assert_allclose(np.asarray(rows)[ok_rows], np_lse(S, 1)[ok_rows], rtol=1e-6)
    np.testing.assert_allclose(cols, np_lse(S, 0), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(rows)))

    rng = np.random.default_rng(12)
    ta, tb, sa, sb = _features(rng, 8)
    none = jnp.zeros(8, bool)
    g = jax.grad(lambda s: losses.asymloc_loss(ta, tb, s, sb, none, tau_desc=0.0)["total"])(sa)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))
    assert float(losses.asymloc_loss(ta, tb, sa, sb, none, tau_desc=0.0)["total"]) == 0.0


def test_a_traced_temperature_takes_the_two_pass_normalisers():
    """The shared pass is chosen from a concrete temperature; one traced under jit (a
    sweep vmapped over temperatures) takes two logsumexps and gives the same loss."""
    rng = np.random.default_rng(13)
    ta, tb, sa, sb = _features(rng, 16)
    mask = jnp.ones(16, bool)
    f = jax.jit(lambda t: losses.asymloc_loss(ta, tb, sa, sb, mask, temperature=t,
                                              tau_desc=0.0)["total"])
    for t in (0.05, 0.02):
        want = losses.asymloc_loss(ta, tb, sa, sb, mask, temperature=t, tau_desc=0.0)
        assert float(f(jnp.float32(t))) == pytest.approx(float(want["total"]), rel=1e-5)


def test_anchored_match_counts_each_part_only_beyond_the_teachers_own():
    """loss.match_anchor: per GT pair, relu(part - part_TT) for the detector part
    -(log w0 + log w1) and the descriptor part -(log softmax_row + log softmax_col),
    averaged like L_match (NumPy re-derivation); the teacher in the student's place
    scores 0, and so does a student better than the teacher on every pair."""
    rng = np.random.default_rng(11)
    ta, tb, sa, sb = _features(rng, 9)
    mask = jnp.ones(9, bool)
    kw = dict(temperature=0.1, tau_d=0.5, use_kd=False, tau_desc=0.0, anchor=True)
    out = losses.asymloc_loss(ta, tb, sa, sb, mask, **kw)
    f = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in
         zip("ta tb sa sb".split(), (ta, tb, sa, sb))}

    def parts(a, b):
        S = f[a]["desc"] @ f[b]["desc"].T / 0.1
        ld = np.log(np.diag(_np_softmax(S, 1))) + np.log(np.diag(_np_softmax(S, 0)))
        lw = np.log(f[a]["w"]) + np.log(f[b]["w"])
        return -lw, -ld

    tw, td = parts("ta", "tb")
    for name, (a, b, conf) in {"match_ts": ("ta", "sb", f["ta"]["w"]),
                               "match_st": ("sa", "tb", f["tb"]["w"])}.items():
        w, d = parts(a, b)
        ref = np.maximum(w - tw, 0)[conf > 0.5].mean() + np.maximum(d - td, 0).mean()
        assert float(out[name]) == pytest.approx(ref, rel=1e-4), name
    same = losses.asymloc_loss(ta, tb, ta, tb, mask, **kw)
    assert float(same["total"]) == pytest.approx(0.0, abs=1e-6)
    # surer detections than the teacher's with its own descriptors: nothing to pay
    better = [{"desc": x["desc"], "w": jnp.clip(x["w"] * 1.05, 0, 0.999)} for x in (ta, tb)]
    plain = losses.asymloc_loss(ta, tb, *better, mask, **{**kw, "anchor": False})
    anchored = float(losses.asymloc_loss(ta, tb, *better, mask, **kw)["total"])
    assert anchored == pytest.approx(0.0, abs=1e-6) and float(plain["total"]) > 0
