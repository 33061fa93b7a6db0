"""From network outputs on a pair (A, B = warp(A) by H_AtoB) to the loss of a method.

Positions (the choice the losses issue asks to document): N pixels of A are drawn
without replacement (Gumbel top-k) from a mixture of 50% teacher-confidence-weighted and
50% uniform probability over A's pixels; they are warped by H into B. A position is valid
when it lies inside every network's score and descriptor maps in both images and inside
the warped (non-black) part of B. Descriptors are sampled bilinearly from each network's
own dense map with its own (stride, offset), confidences w bilinearly from its `conf`
map (families.py). With loss.per_cell_positions (cell families) the N positions are
instead N distinct 8x8 cells, each at the teacher's most likely pixel in the cell
(`sample_cell_positions`), so no two positions share one stride-8 descriptor cell.
Shapes are fixed (N) and validity is a mask, so everything jits and vmaps.

Methods: asymloc (+ switches match-only / KD-only / one-sided), standard (SiLK objective
on the trained network alone), naive, aml, rkd, csd, d3still (descriptor distillation +
SoftBCE on the detector).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asymloc_jax import baselines, geometry, losses, sampling

METHODS = ("asymloc", "standard", "naive", "aml", "rkd", "csd", "d3still")


def _inside(uv, shape):
    h, w = shape
    return (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)


def sample_features(dense, pos):
    """One image's dense view at image positions pos [N, 2] ->
    {"desc" [N, D], "w" [N], "inside" [N] bool}."""
    uv = sampling.image_to_map(pos, dense["desc_stride"], dense["desc_offset"])
    desc = sampling.l2_normalize(sampling.bilinear(dense["desc"], uv))
    suv = pos - dense["score_offset"]
    w = sampling.bilinear(dense["conf"][..., None], suv)[:, 0]
    inside = _inside(uv, dense["desc"].shape[:2]) & _inside(suv, dense["score"].shape)
    return {"desc": desc, "w": jnp.clip(w, 1e-6, 1 - 1e-6), "inside": inside}


def sample_positions(key, weight_a, n, image_shape):
    """N distinct integer pixels of A. weight_a: [H, W] >= 0 (teacher confidence)."""
    h, w = image_shape
    p = weight_a.ravel()
    p = 0.5 * p / jnp.maximum(jnp.sum(p), 1e-12) + 0.5 / (h * w)
    g = jax.random.gumbel(key, p.shape)
    _, idx = jax.lax.top_k(jnp.log(p) + g, n)
    return jnp.stack([idx % w, idx // w], axis=-1).astype(jnp.float32)


def _score_image(dense, image_shape):
    """Score map placed on the image grid (zeros outside the map)."""
    h, w = image_shape
    s = dense["conf"]
    o = int(dense["score_offset"])
    return jnp.pad(s, ((o, h - s.shape[0] - o), (o, w - s.shape[1] - o)))


def sample_cell_positions(key, cell_logits, cell_weight, n):
    """One position in each of N distinct 8x8 cells of A (cell families).

    cell_logits: [h, w, 65] the teacher's cell logits; cell_weight: [h, w] >= 0 (teacher
    confidence per cell). Cells are drawn without replacement from 50% confidence-
    weighted + 50% uniform probability; inside its cell a position sits on the teacher's
    most likely keypoint pixel (argmax of the 64 in-cell logits), where the teacher
    would detect it. N is min(n, h * w). Returns [N, 2] (x, y) image pixels.
    """
    h, w, c = cell_logits.shape
    block = int(round((c - 1) ** 0.5))
    n = min(n, h * w)
    cells = sample_positions(key, cell_weight, n, (h, w)).astype(jnp.int32)  # (cx, cy)
    sub = jnp.argmax(cell_logits[cells[:, 1], cells[:, 0], :-1], axis=-1)
    return (cells * block + jnp.stack([sub % block, sub // block], -1)).astype(jnp.float32)


def pair_positions(key, teacher_a, image_shape, H_ab, valid_b, n, per_cell=False):
    """(pos_a [N, 2], pos_b [N, 2], mask [N]) before network-specific insideness.

    per_cell (cell families only): at most one position per 8x8 descriptor cell (see
    sample_cell_positions); otherwise N distinct pixels, which on a stride-8 descriptor
    map puts several positions, with near-identical descriptors, in one cell.
    """
    if per_cell:
        if teacher_a is None or teacher_a["logits"].ndim != 3:
            raise ValueError("loss.per_cell_positions needs a cell-family teacher "
                             "(superpoint / xfeat)")
        lg = jax.lax.stop_gradient(teacher_a["logits"])
        b = int(round((lg.shape[-1] - 1) ** 0.5))
        weight = jax.lax.stop_gradient(teacher_a["conf"])[::b, ::b]
        pos_a = sample_cell_positions(key, lg, weight, n)
    else:
        weight = _score_image(teacher_a, image_shape) if teacher_a is not None else \
            jnp.ones(image_shape)
        pos_a = sample_positions(key, jax.lax.stop_gradient(weight), n, image_shape)
    pos_b = geometry.apply_homography(H_ab, pos_a)
    ok = geometry.points_in_front(H_ab, pos_a, valid_b.shape)
    vb = sampling.nearest(valid_b[..., None].astype(jnp.float32), pos_b)[:, 0] > 0.5
    return pos_a, pos_b, ok & vb


def _cell_keypoint_logit(cell_logits):
    """Cell families: logit of 'this cell holds a keypoint' = lse(64 cells) - dustbin."""
    return jax.nn.logsumexp(cell_logits[..., :-1], axis=-1) - cell_logits[..., -1]


def standard_pair_loss(dense_a, dense_b, H_ab, valid_b, *, temperature, block_size):
    """SiLK's objective on one network's dense maps of A and B."""
    desc_a, desc_b = dense_a["desc"], dense_b["desc"]
    shape = desc_a.shape[:2]
    stride, off = dense_a["desc_stride"], dense_a["desc_offset"]
    if dense_a["logits"].ndim == 3:  # cell family: one logit per descriptor cell
        la, lb = _cell_keypoint_logit(dense_a["logits"]), _cell_keypoint_logit(
            dense_b["logits"])
    else:
        la, lb = dense_a["logits"], dense_b["logits"]
    cells = geometry.pixel_grid(*shape) * stride + off
    vb = sampling.nearest(valid_b[..., None].astype(jnp.float32), cells)[:, 0] > 0.5
    corr_a, corr_b = geometry.dense_mutual_correspondences(
        shape, shape, H_ab, stride=stride, offset=off, valid1=vb.reshape(shape))
    d = desc_a.shape[-1]
    return baselines.silk_loss(desc_a.reshape(-1, d), desc_b.reshape(-1, d), la.ravel(),
                               lb.ravel(), corr_a, corr_b, temperature=temperature,
                               block_size=block_size)


def _detector_distillation(s_dense, t_dense, s_feat, t_feat, mask):
    if s_dense["logits"].ndim == 3 and s_dense["logits"].shape == t_dense["logits"].shape:
        ce = baselines.soft_cell_ce(s_dense["logits"], t_dense["logits"])
        if "reliability" in s_dense:  # XFeat's reliability head, SoftBCE per cell
            r = jnp.clip(s_dense["reliability"], 1e-6, 1 - 1e-6)
            ce = ce + baselines.soft_bce(jnp.log(r) - jnp.log1p(-r), t_dense["reliability"])
        return ce
    logit = jnp.log(s_feat["w"]) - jnp.log1p(-s_feat["w"])
    return baselines.soft_bce(logit, jax.lax.stop_gradient(t_feat["w"]), mask)


def pair_loss(key, teacher_a, teacher_b, student_a, student_b, H_ab, valid_b, *, cfg):
    """Loss dict of `cfg.method` for one pair (dense views without batch axis).

    cfg: the config's `loss` section (method, temperature, tau_d, tau_s, tau_t,
    lambda_kd, use_match, use_kd, one_sided, kd_conf_power, tau_desc, match_anchor,
    csd_weight, rkd_cross, num_positions, per_cell_positions, block_size).
    """
    method = cfg.method
    if method not in METHODS:
        raise ValueError(f"unknown loss.method {method!r}; choose from {METHODS}")
    if cfg.csd_weight and method != "asymloc":
        raise ValueError(f"loss.csd_weight adds CSD's term to the asymloc objective; "
                         f"use loss.method=csd for CSD itself (got method {method!r})")
    if cfg.match_anchor and method != "asymloc":
        raise ValueError(f"loss.match_anchor changes the asymloc objective's L_match; it "
                         f"has no effect on loss.method={method!r}")
    if not cfg.rkd_cross and method != "rkd":
        raise ValueError(f"loss.rkd_cross=False selects RKD's within-space form; it has no "
                         f"effect on loss.method={method!r}")
    if method == "standard":
        return standard_pair_loss(student_a, student_b, H_ab, valid_b,
                                  temperature=cfg.temperature, block_size=cfg.block_size)
    shape = valid_b.shape
    pos_a, pos_b, mask = pair_positions(key, teacher_a, shape, H_ab, valid_b,
                                        cfg.num_positions, cfg.per_cell_positions)
    t_a, t_b = sample_features(teacher_a, pos_a), sample_features(teacher_b, pos_b)
    s_a, s_b = sample_features(student_a, pos_a), sample_features(student_b, pos_b)
    t_a, t_b = jax.tree.map(jax.lax.stop_gradient, (t_a, t_b))
    mask = mask & t_a["inside"] & t_b["inside"] & s_a["inside"] & s_b["inside"]
    if method == "asymloc":
        out = losses.asymloc_loss(t_a, t_b, s_a, s_b, mask, temperature=cfg.temperature,
                                  tau_d=cfg.tau_d, tau_s=cfg.tau_s, tau_t=cfg.tau_t,
                                  lambda_kd=cfg.lambda_kd, use_match=cfg.use_match,
                                  use_kd=cfg.use_kd, one_sided=cfg.one_sided,
                                  kd_conf_power=cfg.kd_conf_power,
                                  tau_desc=None if cfg.tau_desc < 0 else cfg.tau_desc,
                                  anchor=cfg.match_anchor)
        if cfg.cell_detector_weight and student_a["logits"].ndim == 3:
            # Cell families: w is a per-cell confidence, so the equations say nothing
            # about WHERE in its 8x8 cell a keypoint lies; distil the 65-way cell
            # distribution (and XFeat's reliability) for that (see experiments/xfeat.py).
            det = (_detector_distillation(student_a, teacher_a, s_a, t_a, mask)
                   + _detector_distillation(student_b, teacher_b, s_b, t_b, mask))
            out["detector"] = det
            out["total"] = out["total"] + cfg.cell_detector_weight * det
        if cfg.csd_weight:
            # Beyond the paper: CSD's same-image contextual similarity distillation
            # added to L_AsymLoc (the strongest baseline here).
            out["csd"] = (baselines.csd(s_a["desc"], t_a["desc"], mask)
                          + baselines.csd(s_b["desc"], t_b["desc"], mask))
            out["total"] = out["total"] + cfg.csd_weight * out["csd"]
    else:
        kw = {"cross": bool(cfg.rkd_cross)} if method == "rkd" else {}
        ld = (baselines.descriptor_loss(method, s_a["desc"], t_a["desc"], mask, **kw)
              + baselines.descriptor_loss(method, s_b["desc"], t_b["desc"], mask, **kw))
        ldet = (_detector_distillation(student_a, teacher_a, s_a, t_a, mask)
                + _detector_distillation(student_b, teacher_b, s_b, t_b, mask))
        out = {"total": ld + ldet, "desc": ld, "detector": ldet}
    out["valid_positions"] = jnp.sum(mask).astype(jnp.float32)
    return out
