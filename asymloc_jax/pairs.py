"""Training pairs made on the device, inside the jitted step, from host crops.

The host decodes and crops (data.make_crops: uint8, [B, h, w]); for pair i of step s
the device then draws, from keys folded from (seed, s, i):
    H_ab      geometry.sample_homography (SiLK's virtual-crop model, data.homography)
    image_b   the crop warped by H_ab (geometry.warp_image: bilinear, zeros outside,
              the pixel-centre convention; equal to cv2.warpPerspective)
    valid_b   B pixels whose source lies inside A (and in front of the camera)
and applies SiLK's photometric recipe A (augment.photometric, data.augment) to each
image independently. A pair is a function of (seed, step, i) alone, so a resumed run,
or one split over any number of processes, sees exactly the same batches.

Batch dict (as the train step consumes it):
    image_a [B, h, w, 1] float32 in [0, 1]   the crop, augmented
    image_b [B, h, w, 1] float32             the crop warped by H_ab, then augmented
    H_ab    [B, 3, 3] float32                maps A pixels to B pixels
    valid_b [B, h, w] bool
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asymloc_jax import augment, geometry

_PAIRS = 0x70616972  # folded into the run's key first: pair draws are their own stream


def pair_key(seed_key, step, i):
    """The key of pair i of step `step` from the run's key (jax.random.key(seed))."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(seed_key, _PAIRS),
                                                 step), i)


def make_pair(key, crop, cfg):
    """One pair from a uint8 crop [h, w] (see module docstring); cfg: config.data."""
    h, w = crop.shape
    k_h, k_a, k_b = jax.random.split(key, 3)
    hc = cfg.homography
    H = geometry.sample_homography(k_h, (h, w), scale=tuple(hc.scale), tilt=hc.tilt,
                                   rotation=hc.rotation, translation=hc.translation)
    a = crop.astype(jnp.float32) / 255.0
    b, valid = geometry.warp_image(a[..., None], H, (h, w))
    b = b[..., 0]
    if cfg.augment.enabled:
        a = augment.photometric(k_a, a, cfg.augment)
        b = augment.photometric(k_b, b, cfg.augment)
    return {"image_a": a[..., None], "image_b": b[..., None], "H_ab": H,
            "valid_b": valid}


def make_batch(seed_key, step, crops, cfg):
    """Pairs 0..B-1 of step `step` from crops uint8 [B, h, w] (the global batch; under a
    sharded jit each device makes its own rows)."""
    i = jnp.arange(crops.shape[0])
    keys = jax.vmap(lambda j: pair_key(seed_key, step, j))(i)
    return jax.vmap(lambda k, c: make_pair(k, c, cfg))(keys, crops)
