"""Training pairs made on the device, inside the jitted step, from host crops.

The host decodes and crops (data.make_crops: uint8, [B, h, w]); for pair i of step s
the device then draws, from keys folded from (seed, s, i):
    H_ab      geometry.sample_homography (SiLK's virtual-crop model, data.homography)
    image_b   the crop warped by H_ab (geometry.warp_image: bilinear, zeros outside,
              the pixel-centre convention; equal to cv2.warpPerspective)
    valid_b   B pixels whose source lies inside A (and in front of the camera)
and applies SiLK's photometric recipe A (augment.photometric, data.augment) to each
image independently. With data.homography.pyramid = (p_1, ..., p_n) (default (1.0,):
off) pair i also draws a map scale p uniformly from the list and B is rendered at p
times the magnification (sample_homography's zoom): the teacher's view of B is then the
database image at scale p of a multi-scale map, which the student's query of A must
match (the scale-paired training of a student for such maps). Where B is smaller than
A (magnification m < 1 at B's centre) the crop is low-passed first with a Gaussian of
sigma = sqrt(1 / m^2 - 1) / sqrt(12) (a box of width 1 / m, what an area resize
averages) so that B is not aliased. A pair is a function of (seed, step, i) alone, so a resumed run,
or one split over any number of processes, sees exactly the same batches.

Batch dict (as the train step consumes it):
    image_a [B, h, w, 1] float32 in [0, 1]   the crop, augmented
    image_b [B, h, w, 1] float32             the crop warped by H_ab, then augmented
    H_ab    [B, 3, 3] float32                maps A pixels to B pixels
    valid_b [B, h, w] bool
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from asymloc_jax import augment, geometry

_PAIRS = 0x70616972  # folded into the run's key first: pair draws are their own stream


def pair_key(seed_key, step, i):
    """The key of pair i of step `step` from the run's key (jax.random.key(seed))."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(seed_key, _PAIRS),
                                                 step), i)


_AA_RADIUS = 4  # taps of the anti-aliasing Gaussian: 9 x 9, sigma up to about 1.3


def gaussian_kernel(sigma, radius=_AA_RADIUS):
    """[2r+1, 2r+1] normalised Gaussian of a traced sigma (a delta below 1e-3)."""
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    g = jnp.exp(-0.5 * (x / jnp.maximum(sigma, 1e-3)) ** 2)
    g = jnp.where(sigma < 1e-3, (x == 0).astype(jnp.float32), g)
    g = g / jnp.sum(g)
    return g[:, None] * g[None, :]


def magnification(H, image_size):
    """How many times B = warp(A, H) magnifies A at B's centre: sqrt |det J| of H^-1's
    inverse at that point, i.e. 1 / sqrt |det d(H^-1)/dx| (a scalar)."""
    h, w = image_size
    Hi = geometry.inv3(H)
    c = jnp.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    q = Hi @ c
    # Jacobian of x -> (Hi x)_{0,1} / (Hi x)_2 at c
    J = (Hi[:2, :2] * q[2] - jnp.outer(q[:2], Hi[2, :2])) / q[2] ** 2
    return 1.0 / jnp.sqrt(jnp.abs(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]))


def make_pair(key, crop, cfg):
    """One pair from a uint8 crop [h, w] (see module docstring); cfg: config.data."""
    h, w = crop.shape
    k_h, k_a, k_b = jax.random.split(key, 3)
    hc = cfg.homography
    pyramid = tuple(float(p) for p in hc.get("pyramid", (1.0,)))
    bad = [p for p in pyramid if not (math.isfinite(p) and p > 0)]
    if bad or not pyramid:
        raise ValueError(f"data.homography.pyramid must be positive finite scales, got "
                         f"{pyramid}")
    zoom = 1.0
    if pyramid != (1.0,):
        k_h, k_p = jax.random.split(k_h)
        zoom = jax.random.choice(k_p, jnp.asarray(pyramid, jnp.float32))
    H = geometry.sample_homography(k_h, (h, w), scale=tuple(hc.scale), tilt=hc.tilt,
                                   rotation=hc.rotation, translation=hc.translation,
                                   zoom=zoom)
    a = crop.astype(jnp.float32) / 255.0
    src = a
    if pyramid != (1.0,):
        m = magnification(H, (h, w))
        sigma = jnp.sqrt(jnp.maximum(1.0 / m ** 2 - 1.0, 0.0) / 12.0)
        src = augment.correlate(a, gaussian_kernel(sigma))
    b, valid = geometry.warp_image(src[..., None], H, (h, w))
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
