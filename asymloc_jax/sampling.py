"""Sampling dense maps at sub-pixel positions (bilinear, bicubic, nearest), zero padding.

All samplers take positions in the MAP's own pixel-centre coordinates: (u, v) = (0, 0) is
the centre of map cell [0, 0], (w-1, h-1) the centre of the last cell. Taps that fall
outside the map count as zero (PyTorch grid_sample padding_mode='zeros'). Mapping image
points to map coordinates is `image_to_map` (stride s, offset o: u = (x - o) / s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def image_to_map(xy, stride, offset):
    """Image (x, y) [N, 2] -> map coordinates of a map whose cell c is at s*c + o."""
    return (xy - offset) / stride


def map_to_image(uv, stride, offset):
    return uv * stride + offset


def _tap(flat, w, h, xi, yi):
    """flat [h*w, C] (row-major map); integer xi, yi [N] -> [N, C], zero outside."""
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    v = flat[jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)]
    return jnp.where(inside[:, None], v, 0.0)


def bilinear(fmap, uv):
    """fmap: [h, w, C]; uv: [N, 2] map coordinates -> [N, C]."""
    h, w = fmap.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    x0, y0 = jnp.floor(u), jnp.floor(v)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    # four gathers of whole rows of a flattened map: on CPU several times faster than
    # one gather of [N, 4] (row, column) index pairs into [h, w, C]
    flat = fmap.reshape(h * w, fmap.shape[2])
    return ((1 - fx) * (1 - fy) * _tap(flat, w, h, x0, y0)
            + fx * (1 - fy) * _tap(flat, w, h, x0 + 1, y0)
            + (1 - fx) * fy * _tap(flat, w, h, x0, y0 + 1)
            + fx * fy * _tap(flat, w, h, x0 + 1, y0 + 1))


def _cubic_weights(t, A=-0.75):
    """Keys cubic-convolution weights for taps at offsets -1, 0, 1, 2 (t in [0, 1))."""
    def near(x):  # |x| <= 1
        return ((A + 2) * x - (A + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((A * x - 5 * A) * x + 8 * A) * x - 4 * A

    return jnp.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def bicubic(fmap, uv, A=-0.75):
    """Bicubic (PyTorch's A = -0.75 convolution) sampling, zero padding. [N, C]."""
    h, w = fmap.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    x0, y0 = jnp.floor(u), jnp.floor(v)
    wx, wy = _cubic_weights(u - x0, A), _cubic_weights(v - y0, A)  # [N, 4]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    # sixteen gathers of whole rows of the flattened map, as in `bilinear`: one gather of
    # [N, 16] (row, column) pairs was 8x slower alone and ~130x under jax.vmap (XLA's
    # CPU gather with a batch dimension), which every batched extract pays
    flat = fmap.reshape(h * w, fmap.shape[2])
    out = 0.0
    for j in range(4):
        row = 0.0
        for i in range(4):
            row = row + wx[:, i:i + 1] * _tap(flat, w, h, x0 + (i - 1), y0 + (j - 1))
        out = out + wy[:, j:j + 1] * row
    return out


def nearest(fmap, uv):
    """Nearest-cell sampling (round half to even, as torch's nearbyint). [N, C]."""
    h, w = fmap.shape[:2]
    xi = jnp.round(uv[:, 0]).astype(jnp.int32)
    yi = jnp.round(uv[:, 1]).astype(jnp.int32)
    return _tap(fmap.reshape(h * w, fmap.shape[2]), w, h, xi, yi)


SAMPLERS = {"bilinear": bilinear, "bicubic": bicubic, "nearest": nearest}


def sample(fmap, uv, mode="bilinear"):
    if mode not in SAMPLERS:
        raise ValueError(f"unknown sampling mode {mode!r}; choose from {sorted(SAMPLERS)}")
    return SAMPLERS[mode](fmap, uv)


def l2_normalize(x, axis=-1, eps=1e-12):
    """x / max(|x|, eps), with a finite gradient at x = 0 (no sqrt of zero)."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))
