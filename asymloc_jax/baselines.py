"""Comparison objectives of AsymLoc Section 4, each for ONE pair (vmap for batches).

* `silk_loss`: the "Standard" self-supervised objective of the SiLK family (docs/silk.md
  3.3-3.5): dense dual-softmax InfoNCE over bijective correspondences plus a keypoint BCE
  whose target is "the mutual nearest neighbour is the true correspondence". Computed in
  row blocks with `lax.map` under `jax.checkpoint`, so memory is O(block * M).
* Descriptor distillation losses on N corresponding positions (student rows, teacher
  columns). Each states the formula implemented; it was written from the papers' method
  descriptions as we know them (the papers were not available offline here, so equation
  numbers are not cited and details such as margins / context sizes are our choices):
  - `naive_cosine`: mean (1 - <s_i, t_i>).
  - `aml_contrastive` (Budnik & Avrithis 2021, asymmetric contrastive): anchors
    are student descriptors, positives/negatives teacher descriptors:
    1/2 y d^2 + 1/2 (1 - y) max(0, margin - d)^2 with d = |s_i - t_j|.
  - `rkd` (Park et al. 2019): Huber loss between mean-normalised pairwise
    distances, plus Huber loss between triplet angle cosines (lambda_D = 1,
    lambda_A = 2), on a fixed subset of positions for the O(N^3) angle term.
    `cross=True` (the default, AsymLoc's Table 1: AML and RKD "applied in an asymmetric
    manner", as CSD and D3Still are) takes each relation across the two spaces, the
    student descriptor s_i against teacher items t_j, t_k, with the teacher's own
    relation of t_i as the target; `cross=False` is Park et al.'s within-space form,
    which any rotation of the student's space satisfies, so it cannot align the student
    with the teacher (measured: st 0.00).
  - `csd` (Wu et al. 2022): KL(softmax(t_i . T / tau) || softmax(s_i . T / tau))
    over the teacher context T of each anchor (its k most similar teacher neighbours).
  - `d3still` (Xie et al. 2024): decoupled similarity (|s_i.t_j - t_i.t_j|), differential
    (|(s_i.t_j - s_i.t_k) - (t_i.t_j - t_i.t_k)| over sampled (j, k)) and identity
    (1 - s_i.t_i) terms.
* `soft_bce`: SoftBCE of student detector logits against teacher probabilities.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from asymloc_jax.losses import NEG


# ----------------------------------------------------------------------------- SiLK
def _pad_rows(x, block):
    n = x.shape[0]
    nb = -(-n // block)
    return jnp.pad(x, ((0, nb * block - n),) + ((0, 0),) * (x.ndim - 1)), nb


def _row_stats(desc_a, desc_b, mask_b, temperature, block):
    """Per row of desc_a: (logsumexp over desc_b, argmax) in blocks; [N], [N]."""
    n = desc_a.shape[0]
    b = max(1, min(block, n))
    da, nb = _pad_rows(desc_a, b)

    @jax.checkpoint
    def one(blk):
        s = jnp.where(mask_b[None, :], blk @ desc_b.T / temperature, NEG)
        return jax.nn.logsumexp(s, axis=1), jnp.argmax(s, axis=1)

    lse, arg = jax.lax.map(one, da.reshape(nb, b, -1))
    return lse.reshape(-1)[:n], jax.lax.stop_gradient(arg.reshape(-1)[:n])


def silk_loss(desc0, desc1, logits0, logits1, corr0, corr1, *, temperature=0.05,
              block_size=1024):
    """SiLK's descriptor + keypoint loss over two dense maps flattened to positions.

    Args:
      desc0: [N0, D], desc1: [N1, D] L2-normalised; logits0 [N0], logits1 [N1] detector
      logits; corr0 [N0] / corr1 [N1] bijective correspondence index or -1
      (`geometry.dense_mutual_correspondences`).
    Returns:
      dict total, desc, keypoint, precision, recall.
    """
    v0, v1 = corr0 >= 0, corr1 >= 0
    lse0, nn01 = _row_stats(desc0, desc1, jnp.ones(desc1.shape[0], bool), temperature,
                            block_size)
    lse1, nn10 = _row_stats(desc1, desc0, jnp.ones(desc0.shape[0], bool), temperature,
                            block_size)
    num0 = jnp.sum(desc0 * desc1[jnp.clip(corr0, 0)], -1) / temperature
    num1 = jnp.sum(desc1 * desc0[jnp.clip(corr1, 0)], -1) / temperature
    n0, n1 = jnp.maximum(jnp.sum(v0), 1), jnp.maximum(jnp.sum(v1), 1)
    l_desc = (-jnp.sum(jnp.where(v0, num0 - lse0, 0.0)) / n0
              - jnp.sum(jnp.where(v1, num1 - lse1, 0.0)) / n1)
    mutual0 = nn10[nn01] == jnp.arange(desc0.shape[0])
    mutual1 = nn01[nn10] == jnp.arange(desc1.shape[0])
    ok0 = mutual0 & (nn01 == corr0)
    ok1 = mutual1 & (nn10 == corr1)

    def bce(logit, target):  # softplus(-l) for positives, softplus(l) for negatives
        return jnp.where(target, jax.nn.softplus(-logit), jax.nn.softplus(logit))

    l_key = ((jnp.sum(jnp.where(v0, bce(logits0, ok0), 0.0))
              + jnp.sum(jnp.where(v1, bce(logits1, ok1), 0.0))) / (n0 + n1))
    has = jnp.sum(mutual0 & v0)
    tp = jnp.sum(ok0 & v0)
    return {"total": l_desc + l_key, "desc": l_desc, "keypoint": l_key,
            "precision": tp / jnp.maximum(has, 1), "recall": tp / n0}


# ----------------------------------------------------------------------------- detector
def soft_bce(student_logits, teacher_prob, mask=None):
    """Mean binary cross-entropy of sigmoid logits against soft targets in [0, 1]."""
    ce = (jax.nn.softplus(-student_logits) * teacher_prob
          + jax.nn.softplus(student_logits) * (1 - teacher_prob))
    if mask is None:
        return jnp.mean(ce)
    return jnp.sum(jnp.where(mask, ce, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def soft_cell_ce(student_cell_logits, teacher_cell_logits, mask=None):
    """Cell-family SoftBCE analogue: cross-entropy between 65-way cell distributions."""
    pt = jax.nn.softmax(teacher_cell_logits, axis=-1)
    ce = -jnp.sum(pt * jax.nn.log_softmax(student_cell_logits, axis=-1), axis=-1)
    if mask is None:
        return jnp.mean(ce)
    return jnp.sum(jnp.where(mask, ce, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


# ----------------------------------------------------------------------------- descriptors
def _mean(x, mask):
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def naive_cosine(s, t, mask):
    """mean_i (1 - <s_i, t_i>). s, t: [N, D]; mask [N]."""
    return _mean(1.0 - jnp.sum(s * t, -1), mask)


def aml_contrastive(s, t, mask, margin=0.7):
    """Asymmetric contrastive loss: student anchors vs teacher positives/negatives."""
    d2 = jnp.maximum(2.0 - 2.0 * s @ t.T, 0.0)
    d = jnp.sqrt(d2 + 1e-12)
    n = s.shape[0]
    pos = jnp.eye(n, dtype=bool)
    valid = mask[:, None] & mask[None, :]
    per = jnp.where(pos, 0.5 * d2, 0.5 * jnp.maximum(margin - d, 0.0) ** 2)
    lp = jnp.sum(jnp.where(pos & valid, per, 0.0)) / jnp.maximum(jnp.sum(pos & valid), 1)
    ln = jnp.sum(jnp.where(~pos & valid, per, 0.0)) / jnp.maximum(jnp.sum(~pos & valid), 1)
    return lp + ln


def _huber(x):
    a = jnp.abs(x)
    return jnp.where(a < 1.0, 0.5 * x * x, a - 0.5)


def rkd(s, t, mask, lambda_d=1.0, lambda_a=2.0, n_angle=48, cross=True):
    """Relational KD: distance-wise + angle-wise (Park et al. 2019). s, t: [N, D]; mask [N].

    Distances over the valid pairs i != j: the student's d(s_i, t_j) (cross) or
    d(s_i, s_j) (within) against the teacher's d(t_i, t_j), each divided by its mean.
    Angles over triplets of the first n_angle positions: the cosine at j between the
    directions to i and to k, the student's from s_i and t_k (cross; i != j != k) or s_i
    and s_k (within), against the teacher's from t_i and t_k. Huber on both differences.
    """
    valid = mask[:, None] & mask[None, :] & ~jnp.eye(s.shape[0], dtype=bool)

    def pdist(x, y):
        return jnp.sqrt(jnp.maximum(2.0 - 2.0 * x @ y.T, 0.0) + 1e-12)

    ds = pdist(s, t) if cross else pdist(s, s)
    dt = jax.lax.stop_gradient(pdist(t, t))
    ds = ds / jnp.maximum(_mean(ds, valid), 1e-6)
    dt = dt / jnp.maximum(_mean(dt, valid), 1e-6)
    l_d = _mean(_huber(ds - dt), valid)
    k = min(n_angle, s.shape[0])

    def unit(e):
        # sqrt(|e|^2 + eps), not jnp.linalg.norm: the norm's gradient is NaN at e = 0
        # (the diagonal e_jj), and 0 * NaN poisons the whole gradient
        n = jnp.sqrt(jnp.sum(e * e, axis=-1, keepdims=True) + 1e-12)
        return e / jnp.maximum(n, 1e-6)

    def angles(anchor, other):
        e_i = unit(anchor[:k, None, :] - other[None, :k, :])  # [i, j, D]: anchor_i - other_j
        e_k = unit(other[:k, None, :] - other[None, :k, :])  # [k, j, D]: other_k - other_j
        return jnp.einsum("ijd,kjd->ijk", e_i, e_k)  # cos of the angle at j

    m = mask[:k]
    tri = m[:, None, None] & m[None, :, None] & m[None, None, :]
    if cross:  # s_i - t_j does not vanish at i = j, t_i - t_j does: drop those triplets
        off = ~jnp.eye(k, dtype=bool)
        tri = tri & off[:, :, None] & off.T[None, :, :]
    a_s = angles(s, t) if cross else angles(s, s)
    l_a = _mean(_huber(a_s - jax.lax.stop_gradient(angles(t, t))), tri)
    return lambda_d * l_d + lambda_a * l_a


def csd(s, t, mask, tau=0.05, k=64):
    """Contextual similarity distillation over each anchor's k nearest teacher items."""
    n = s.shape[0]
    k = min(k, n)
    tt = jax.lax.stop_gradient(t @ t.T)
    valid = mask[:, None] & mask[None, :]
    _, ctx = jax.lax.top_k(jnp.where(valid, tt, NEG), k)  # [N, k] teacher context
    st = jnp.take_along_axis(s @ t.T, ctx, axis=1)
    tt = jnp.take_along_axis(tt, ctx, axis=1)
    cv = jnp.take_along_axis(valid, ctx, axis=1)
    lt = jax.nn.log_softmax(jnp.where(cv, tt / tau, NEG), axis=1)
    ls = jax.nn.log_softmax(jnp.where(cv, st / tau, NEG), axis=1)
    kl = jnp.sum(jnp.where(cv, jnp.exp(lt) * (lt - ls), 0.0), axis=1)
    return _mean(kl, mask)


def d3still(s, t, mask, alpha=1.0, beta=1.0, n_pairs=64):
    """Decoupled similarity + differential + identity distillation."""
    st = s @ t.T
    tt = jax.lax.stop_gradient(t @ t.T)
    valid = mask[:, None] & mask[None, :]
    l_sim = _mean(jnp.abs(st - tt), valid)
    k = min(n_pairs, s.shape[0])
    dst = st[:, :k, None] - st[:, None, :k]
    dtt = tt[:, :k, None] - tt[:, None, :k]
    m = valid[:, :k, None] & valid[:, None, :k]
    l_diff = _mean(jnp.abs(dst - dtt), m)
    l_id = _mean(1.0 - jnp.sum(s * t, -1), mask)
    return l_sim + alpha * l_diff + beta * l_id


DESCRIPTOR_LOSSES = {"naive": naive_cosine, "aml": aml_contrastive, "rkd": rkd,
                     "csd": csd, "d3still": d3still}


def descriptor_loss(method, s, t, mask, **kw):
    return functools.partial(DESCRIPTOR_LOSSES[method], **kw)(s, t, mask)
