"""Keypoint selection on a dense score map: NMS -> border -> top-K (fixed K + mask).

All functions take ONE score map [H, W] and are jittable; batch with `jax.vmap`.
Positions are integer (x, y) score-map pixels; convert them to image pixels with the
network's (stride, offset), see `asymloc_jax.sampling.map_to_image`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def local_max(scores, radius):
    """[H, W] -> [H, W] max over a (2r+1)^2 window, -inf padding."""
    if radius <= 0:
        return scores
    k = 2 * radius + 1
    pad = (radius, radius)
    # Separable: a k x k max is a k x 1 max of a 1 x k max (2k instead of k^2 compares).
    rows = jax.lax.reduce_window(scores, -jnp.inf, jax.lax.max, (1, k), (1, 1), ((0, 0), pad))
    return jax.lax.reduce_window(rows, -jnp.inf, jax.lax.max, (k, 1), (1, 1), (pad, (0, 0)))


def nms_mask(scores, radius):
    """[H, W] bool: pixel equals its local max (ties all kept). radius 0 keeps all."""
    if radius <= 0:
        return jnp.ones(scores.shape, bool)
    return scores == local_max(scores, radius)


def border_mask(shape, border):
    h, w = shape
    ys, xs = jnp.arange(h)[:, None], jnp.arange(w)[None, :]
    return (ys >= border) & (ys < h - border) & (xs >= border) & (xs < w - border)


def top_k_positions(scores, candidates, k):
    """Top-k of `scores` [H, W] among `candidates` [H, W] bool.

    Returns:
      xy [k, 2] int32 (x, y), values [k] float32, mask [k] bool. When fewer than k
      candidates exist (or k > H*W) the tail is masked out (xy = 0, value = -inf).
    """
    h, w = scores.shape
    flat = jnp.where(candidates, scores, -jnp.inf).ravel()
    kk = min(k, h * w)
    vals, idx = jax.lax.top_k(flat, kk)
    if kk < k:
        vals = jnp.concatenate([vals, jnp.full((k - kk,), -jnp.inf, vals.dtype)])
        idx = jnp.concatenate([idx, jnp.zeros((k - kk,), idx.dtype)])
    mask = jnp.isfinite(vals)
    xy = jnp.stack([idx % w, idx // w], axis=-1).astype(jnp.int32)
    return jnp.where(mask[:, None], xy, 0), vals, mask


def detect(scores, *, k, nms_radius=0, border=0, threshold=None):
    """Score map [H, W] -> (xy [k, 2] int32, values [k], mask [k]).

    NaN scores are never selected. `threshold` (strict >) is optional.
    """
    scores = jnp.where(jnp.isnan(scores), -jnp.inf, scores)
    cand = nms_mask(scores, nms_radius) & border_mask(scores.shape, border)
    cand = cand & jnp.isfinite(scores)
    if threshold is not None:
        cand = cand & (scores > threshold)
    return top_k_positions(scores, cand, k)
