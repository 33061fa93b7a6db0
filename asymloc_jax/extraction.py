"""Sparse features from a family's dense view: detect -> refine -> sample descriptors.

`sparse_from_dense` is written for ONE image (jittable; vmap for batches). Keypoints come
back in the network-input image's pixels, pixel-centre convention (geometry.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asymloc_jax import keypoints as kp_lib
from asymloc_jax import sampling


def subpixel_offsets(scores, xy):
    """Quadratic peak refinement on log-scores in a 3x3 window.

    Exact for Gaussian-shaped peaks. Args: scores [H, W] > 0, xy [K, 2] int.
    Returns [K, 2] float offsets clipped to [-0.5, 0.5].
    """
    h, w = scores.shape
    ls = jnp.log(jnp.maximum(scores, 1e-12))

    def at(dx, dy):
        x = jnp.clip(xy[:, 0] + dx, 0, w - 1)
        y = jnp.clip(xy[:, 1] + dy, 0, h - 1)
        return ls[y, x]

    c = at(0, 0)
    off = []
    for lo, hi in ((at(-1, 0), at(1, 0)), (at(0, -1), at(0, 1))):
        den = lo - 2 * c + hi
        o = jnp.where(den < -1e-9, 0.5 * (lo - hi) / jnp.where(den < -1e-9, den, -1.0), 0.0)
        off.append(jnp.clip(o, -0.5, 0.5))
    inner = ((xy[:, 0] > 0) & (xy[:, 0] < w - 1) & (xy[:, 1] > 0) & (xy[:, 1] < h - 1))
    return jnp.where(inner[:, None], jnp.stack(off, axis=-1), 0.0)


def sparse_from_dense(dense, *, k, nms_radius, border, threshold, desc_sampling,
                      subpixel=True):
    """One image's dense view (no batch axis, see families.py) -> sparse features.

    Returns:
      dict keypoints [k, 2] float32 (x, y) input pixels, scores [k], descriptors [k, D]
      L2-normalised, mask [k] bool.
    """
    score = dense["score"]
    xy, vals, mask = kp_lib.detect(score, k=k, nms_radius=nms_radius, border=border,
                                   threshold=threshold)
    pts = xy.astype(jnp.float32)
    if subpixel:
        pts = pts + subpixel_offsets(score, xy)
    img_xy = pts + dense["score_offset"]
    uv = sampling.image_to_map(img_xy, dense["desc_stride"], dense["desc_offset"])
    desc = sampling.l2_normalize(sampling.sample(dense["desc"], uv, desc_sampling))
    return {"keypoints": jnp.where(mask[:, None], img_xy, 0.0),
            "scores": jnp.where(mask, vals, 0.0),
            "descriptors": jnp.where(mask[:, None], desc, 0.0), "mask": mask}


def squeeze(tree):
    return jax.tree.map(lambda a: a[0] if hasattr(a, "ndim") and a.ndim else a, tree)


GEOMETRY_KEYS = ("score_offset", "desc_offset", "desc_stride")


def split_dense(dense):
    """(array entries, static geometry floats) of a families.Family.dense view."""
    arrays = {k: v for k, v in dense.items() if k not in GEOMETRY_KEYS}
    return arrays, {k: dense[k] for k in GEOMETRY_KEYS}
