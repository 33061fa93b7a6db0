"""The AsymLoc objective (paper Section 3) for ONE image pair; batch with `jax.vmap`.

Notation follows the paper: "TS" = first image by the teacher, second by the student.
For a pair (A, B) the inputs are N positions with exact correspondences (position i in
A corresponds to position i in B, see `objectives.py`), so ground truth is the diagonal
restricted to valid positions. Masked entries take no part in any softmax or mean.

    mutual_matching_matrix  P_ij = w0_i w1_j softmax_row(S)_ij softmax_col(S)_ij
    match_nll               mean of -log P_ij over GT pairs with teacher conf > tau_d
    joint_distillation_kl   row + column KL between detector-weighted similarity spaces
    asymloc_loss            L_match (TS + ST) + lambda_KD * L_KD (ST + TS)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

NEG = -1e30  # finite "minus infinity": fully masked rows give zeros, never NaN


def _masks(n, m, mask0, mask1):
    mask0 = jnp.ones((n,), bool) if mask0 is None else mask0
    mask1 = jnp.ones((m,), bool) if mask1 is None else mask1
    return mask0, mask1


def _log_mutual_parts(desc0, desc1, w0, w1, temperature, mask0, mask1):
    """(log w0_i + log w1_j, log softmax_row(S)_ij + log softmax_col(S)_ij, valid),
    each [N, M]: the detector and descriptor factors of log P."""
    n, m = desc0.shape[0], desc1.shape[0]
    mask0, mask1 = _masks(n, m, mask0, mask1)
    valid = mask0[:, None] & mask1[None, :]
    S = jnp.where(valid, desc0 @ desc1.T / temperature, NEG)
    log_r = S - jax.nn.logsumexp(S, axis=1, keepdims=True)
    log_c = S - jax.nn.logsumexp(S, axis=0, keepdims=True)
    eps = 1e-12
    lw = jnp.log(jnp.maximum(w0, eps))[:, None] + jnp.log(jnp.maximum(w1, eps))[None, :]
    return lw, log_r + log_c, valid


# One exp pass serves both normalisers of S when every entry lies within
# _SHARED_RANGE of S's maximum: then no row or column sum of exp(S - max S) can fall
# below exp(-_SHARED_RANGE) = 1.8e-35, a normal float32, and each sum is as exact as
# with its own shift. With unit-norm (or shorter) descriptors |S| <= 1 / temperature,
# so the range is at most 2 / temperature: temperatures above 0.025 (SiLK's 0.05)
# take the shared pass, smaller ones two logsumexps.
_SHARED_RANGE = 80.0


def _row_col_logsumexp(S, valid, temperature):
    """(logsumexp over each row [N], over each column [M]) of S [N, M] restricted to
    valid [N, M]; rows / columns with no valid entry get a finite value that callers
    never select. S must come from descriptors of norm <= 1 at `temperature`."""
    Sm = jnp.where(valid, S, NEG)
    try:
        shared = 2.0 / float(temperature) <= _SHARED_RANGE
    except (TypeError, jax.errors.ConcretizationTypeError):  # a traced temperature
        shared = False
    if not shared:
        return jax.nn.logsumexp(Sm, axis=1), jax.nn.logsumexp(Sm, axis=0)
    top = jax.lax.stop_gradient(jnp.max(Sm))
    top = jnp.where(top > 0.5 * NEG, top, 0.0)  # nothing valid: any finite shift
    e = jnp.exp(Sm - top)  # masked entries -> exactly 0
    tiny = jnp.finfo(S.dtype).tiny  # an empty row's sum: log stays finite, grad 0
    return (top + jnp.log(jnp.maximum(jnp.sum(e, axis=1), tiny)),
            top + jnp.log(jnp.maximum(jnp.sum(e, axis=0), tiny)))


def _diagonal_log_mutual_parts(desc0, desc1, w0, w1, temperature, mask):
    """The diagonal of `_log_mutual_parts` without forming its [N, N] factors: for
    position i (row i of A against column i of B, the ground-truth pair) -> (log w0_i +
    log w1_i, log softmax_row(S)_ii + log softmax_col(S)_ii), each [N]. S is masked as
    there, so the row and column normalisers are the same; only the N GT entries of the
    N x N matrices are ever read by L_match, and both normalisers come from one pass of
    exp (`_row_col_logsumexp`). Entries of masked positions are not meaningful."""
    valid = mask[:, None] & mask[None, :]
    S = desc0 @ desc1.T / temperature
    lse_rows, lse_cols = _row_col_logsumexp(S, valid, temperature)
    ld = 2.0 * jnp.diagonal(S) - lse_rows - lse_cols
    eps = 1e-12
    lw = jnp.log(jnp.maximum(w0, eps)) + jnp.log(jnp.maximum(w1, eps))
    return lw, ld


def _mean_selected(x, sel):
    """Mean of x [N] over sel [N] (0 when nothing is selected), as match_nll_from_log
    averages over its selected GT entries."""
    n = jnp.sum(sel)
    return jnp.where(n > 0, jnp.sum(jnp.where(sel, x, 0.0)) / jnp.maximum(n, 1), 0.0)


def log_mutual_matching_matrix(desc0, desc1, w0, w1, temperature, mask0=None, mask1=None):
    """log P [N, M] (see `mutual_matching_matrix`); masked entries are NEG."""
    lw, ld, valid = _log_mutual_parts(desc0, desc1, w0, w1, temperature, mask0, mask1)
    return jnp.where(valid, lw + ld, NEG)


def mutual_matching_matrix(desc0, desc1, w0, w1, temperature, mask0=None, mask1=None):
    """P_ij = w0_i w1_j softmax_row(S)_ij softmax_col(S)_ij, S = desc0 desc1^T / T.

    Args:
      desc0: [N, D]; desc1: [M, D]; w0: [N], w1: [M] detector confidences in (0, 1).
      temperature: scalar.
      mask0, mask1: optional [N], [M] bool valid entries.
    Returns:
      P: [N, M] (0 where masked).
    """
    logp = log_mutual_matching_matrix(desc0, desc1, w0, w1, temperature, mask0, mask1)
    return jnp.exp(logp)


def match_nll_from_log(log_p, gt, teacher_conf, tau_d):
    """`match_nll` on log P directly (the numerically safe path used in training)."""
    sel = gt & (teacher_conf[:, None] > tau_d)
    n = jnp.sum(sel)
    return jnp.where(n > 0, -jnp.sum(jnp.where(sel, log_p, 0.0)) / jnp.maximum(n, 1), 0.0)


def match_nll(P, gt, teacher_conf, tau_d):
    """Mean of -log P_ij over (i, j) with gt_ij and teacher_conf_i > tau_d (0 if none).

    Args:
      P: [N, M] matching probabilities; gt: [N, M] bool; teacher_conf: [N]; tau_d: scalar.
    """
    log_p = jnp.log(jnp.maximum(P, 1e-30))
    return match_nll_from_log(log_p, gt, teacher_conf, tau_d)


def _teacher_softmax(logits, valid, axis):
    """(p, log p) [N, M] of the masked softmax along `axis` from one exp pass (the
    teacher's side of a KL: no gradient flows through it)."""
    x = jnp.where(valid, logits, NEG)
    shifted = x - jnp.max(x, axis=axis, keepdims=True)
    e = jnp.exp(shifted)
    total = jnp.sum(e, axis=axis, keepdims=True)
    return e / total, shifted - jnp.log(total)


def _teacher_parts(logits_t, valid):
    """The teacher's row and column softmaxes of one joint space, computed once and
    read by every KL against it: ((p_row, log p_row), (p_col, log p_col))."""
    logits_t = jax.lax.stop_gradient(logits_t)
    return _teacher_softmax(logits_t, valid, 1), _teacher_softmax(logits_t, valid, 0)


def _kl_lines(teacher, logits_s, valid, line_mask, axis):
    """Mean over the valid lines along `axis` (rows: 1, columns: 0) of
    KL(teacher || softmax(logits_s)); teacher = (p, log p) from `_teacher_softmax`."""
    p_t, lp_t = teacher
    ls = jax.nn.log_softmax(jnp.where(valid, logits_s, NEG), axis=axis)
    kl = jnp.sum(jnp.where(valid, p_t * (lp_t - ls), 0.0), axis=axis)
    n = jnp.sum(line_mask)
    return jnp.sum(jnp.where(line_mask, kl, 0.0)) / jnp.maximum(n, 1)


def _joint_kl(teacher_parts, sb_st, valid, mask_rows, mask_cols):
    """Row + column KL of the student's joint space sb_st [N, M] against the teacher's,
    given as `_teacher_parts` of the same [N, M] orientation."""
    rows, cols = teacher_parts
    return (_kl_lines(rows, sb_st, valid, mask_rows, 1)
            + _kl_lines(cols, sb_st, valid, mask_cols, 0))


def _joint_space(w_rows, sim, w_cols):
    """S_bar [N, M] = w_rows_i sim_ij w_cols_j (the weights already divided by tau)."""
    return w_rows[:, None] * sim * w_cols[None, :]


def joint_distillation_kl(sim_st, w_s, sim_tt, w_t_rows, w_t_cols, tau_s, tau_t,
                          mask_rows=None, mask_cols=None):
    """Row and column KL between the teacher's and the student's joint spaces.

    S_bar_st = (w_s / tau_s)_i sim_st_ij (w_t_cols / tau_t)_j,
    S_bar_tt = (w_t_rows / tau_t)_i sim_tt_ij (w_t_cols / tau_t)_j;
    returns mean_rows KL(row_softmax(S_bar_tt) || row_softmax(S_bar_st))
          + mean_cols KL(col_softmax(S_bar_tt) || col_softmax(S_bar_st)).
    The teacher's side is constant (no gradient flows into sim_tt or its weights).

    Args:
      sim_st, sim_tt: [N, M]; w_s, w_t_rows: [N]; w_t_cols: [M]; tau_s, tau_t: scalars.
      mask_rows: [N] bool; mask_cols: [M] bool (optional).
    """
    n, m = sim_st.shape
    mask_rows, mask_cols = _masks(n, m, mask_rows, mask_cols)
    valid = mask_rows[:, None] & mask_cols[None, :]
    col = w_t_cols / tau_t
    sb_st = _joint_space(w_s / tau_s, sim_st, col)
    sb_tt = _joint_space(w_t_rows / tau_t, sim_tt, col)
    return _joint_kl(_teacher_parts(sb_tt, valid), sb_st, valid, mask_rows, mask_cols)


def asymloc_loss(teacher_a, teacher_b, student_a, student_b, mask, *, temperature=0.05,
                 tau_d=0.65, tau_s=0.5, tau_t=0.5, lambda_kd=2.0, use_match=True,
                 use_kd=True, one_sided=False, kd_conf_power=1.0, tau_desc=None,
                 anchor=False):
    """L_AsymLoc for one pair at N corresponding positions.

    Args:
      teacher_a, teacher_b, student_a, student_b: dicts with "desc" [N, D]
        (L2-normalised) and "w" [N] detector confidence in (0, 1), sampled at the same
        N positions (position i of A corresponds to position i of B).
      mask: [N] bool, the correspondence is valid in both images.
      temperature: descriptor temperature (SiLK: 0.05 on cosine).
      one_sided: Figure 2's variant, student on B only (TS terms).
      kd_conf_power: L_KD weights positions by w ** kd_conf_power (1: the paper's
        eq. 5; 0: plain similarities, no detector weighting; in between flattens the
        spread of w). L_match always uses w itself.
      tau_desc: None (the paper) thresholds all of -log P at tau_d. A number splits
        -log P = -(log w0 + log w1) - (log softmax_row + log softmax_col): the
        detector part is averaged over GT pairs with teacher conf > tau_d, the
        descriptor part over those with teacher conf > tau_desc, so the descriptors can
        be supervised at positions where the student's detector is not pushed up
        (tau_desc = tau_d gives the paper's value).
      anchor: the teacher-anchored L_match (beyond the paper). Each GT pair's detector
        part -(log w0 + log w1) and descriptor part -(log softmax_row + log softmax_col)
        counts only by how much it exceeds the same part with the teacher on both sides
        (TT at the same positions): relu(part - part_TT). Its minimum, 0, is reached by
        the teacher itself, where the paper's L_match rewards a student that is more
        confident and more discriminative across the two spaces than the teacher is.
    Returns:
      dict with "total", "match_ts", "match_st", "kd_st", "kd_ts".
    """
    if anchor:  # the teacher's own parts at the same positions: constants
        lw_tt, ld_tt = jax.lax.stop_gradient(_diagonal_log_mutual_parts(
            teacher_a["desc"], teacher_b["desc"], teacher_a["w"], teacher_b["w"],
            temperature, mask))

    def nll(a, b, conf):  # L_match with rows from a, columns from b
        lw, ld = _diagonal_log_mutual_parts(a["desc"], b["desc"], a["w"], b["w"],
                                            temperature, mask)
        if anchor:  # -part - (-part_TT), counted only where positive
            lw, ld = -jax.nn.relu(lw_tt - lw), -jax.nn.relu(ld_tt - ld)
        if tau_desc is None:
            return _mean_selected(-(lw + ld), mask & (conf > tau_d))
        return (_mean_selected(-lw, mask & (conf > tau_d))
                + _mean_selected(-ld, mask & (conf > tau_desc)))

    zero = jnp.zeros((), jnp.float32)
    # TS: teacher on A (rows), student on B; threshold on the teacher's w(a).
    match_ts = nll(teacher_a, student_b, teacher_a["w"])
    # ST: student on A, teacher on B; threshold on the teacher's w(b) (the GT pairs are
    # the diagonal, so rows or columns name the same positions).
    match_st = zero if one_sided else nll(student_a, teacher_b, teacher_b["w"])

    # L_KD. Both directions distil the same teacher joint space: ST's S_bar_tt (rows
    # teacher A, columns teacher B) is the transpose of TS's, so its row and column
    # softmaxes are computed once, and TS's KL is taken in ST's orientation (its rows
    # KL is the column KL there and vice versa; the sum is the same).
    w_ta, w_tb, w_sa, w_sb = (x["w"] ** kd_conf_power
                              for x in (teacher_a, teacher_b, student_a, student_b))
    valid = mask[:, None] & mask[None, :]
    sim_tt = teacher_a["desc"] @ teacher_b["desc"].T / temperature
    teacher = _teacher_parts(_joint_space(w_ta / tau_t, sim_tt, w_tb / tau_t), valid)
    kd_st = zero if one_sided else _joint_kl(
        teacher, _joint_space(w_sa / tau_s, student_a["desc"] @ teacher_b["desc"].T
                              / temperature, w_tb / tau_t), valid, mask, mask)
    kd_ts = _joint_kl(
        teacher, _joint_space(w_ta / tau_t, teacher_a["desc"] @ student_b["desc"].T
                              / temperature, w_sb / tau_s), valid, mask, mask)
    l_match = (match_ts + match_st) if use_match else zero
    l_kd = (kd_st + kd_ts) if use_kd else zero
    total = l_match + lambda_kd * l_kd
    return {"total": total, "match_ts": match_ts, "match_st": match_st, "kd_st": kd_st,
            "kd_ts": kd_ts}
