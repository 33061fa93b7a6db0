"""SiLK's photometric recipe A (docs/silk.md 4.2) as a jittable function of one grey image.

Every operation is drawn and applied with fixed shapes (a skipped one is computed and
discarded with `jnp.where`), so `photometric` jits and vmaps over a batch of keys and
images. The point operations are dm-pix's (`adjust_gamma`, `adjust_brightness`); the
two blurs are correlations of the image with a kernel of the drawn size embedded in the
largest size's frame, with OpenCV's default border (BORDER_REFLECT_101):

    blur(x, k)            = cv2.blur(x, (k, k))
    motion_blur(x, k, a)  = cv2.filter2D(x, -1, K / K.sum()), K = the k x k kernel with
                            its middle row set to 1, rotated by `a` degrees about its
                            centre (cv2.getRotationMatrix2D + cv2.warpAffine, bilinear)

(tests/augment_test.py checks each against OpenCV.) An image is [h, w] float32 in
[0, 1]; the output is clipped to [0, 1].
"""

from __future__ import annotations

import dm_pix as pix
import jax
import jax.numpy as jnp


def correlate(x, kernel):
    """x [h, w] correlated with kernel [2R+1, 2R+1], border reflected (REFLECT_101): a
    sum of shifted copies, a loop over the kernel's rows with its columns unrolled
    (vmapped over a batch with per-image kernels XLA keeps it one fused loop nest; a
    vmapped convolution with per-image kernels is several times slower on CPU, and a
    fully unrolled sum compiles slowly)."""
    r = kernel.shape[0] // 2
    h, w = x.shape
    xp = jnp.pad(x, r, mode="reflect")

    def row(dy, out):
        band = jax.lax.dynamic_slice_in_dim(xp, dy, h, axis=0)  # [h, w + 2r]
        k = jax.lax.dynamic_index_in_dim(kernel, dy, axis=0, keepdims=False)
        return out + sum(k[dx] * band[:, dx:dx + w] for dx in range(2 * r + 1))

    return jax.lax.fori_loop(0, 2 * r + 1, row, jnp.zeros_like(x))


def _box(x, r, R):
    """cv2.blur(x, (2r+1, 2r+1)) as two 1-D passes in a (2R+1) frame."""
    h, w = x.shape
    wts = jnp.where(jnp.abs(jnp.arange(-R, R + 1)) <= r, 1.0 / (2 * r + 1.0), 0.0)
    xp = jnp.pad(x, ((0, 0), (R, R)), mode="reflect")
    y = sum(wts[d] * xp[:, d:d + w] for d in range(2 * R + 1))
    yp = jnp.pad(y, ((R, R), (0, 0)), mode="reflect")
    return sum(wts[d] * yp[d:d + h, :] for d in range(2 * R + 1))


def _offsets(R):
    d = jnp.arange(-R, R + 1, dtype=jnp.float32)
    return d[:, None], d[None, :]  # dy [2R+1, 1], dx [1, 2R+1]


def motion_kernel(r, angle_deg, R):
    """The normalised motion-blur kernel of size k = 2r+1 at `angle_deg` degrees, in a
    (2R+1)^2 frame: the middle row of the k x k kernel rotated about its centre the way
    cv2.getRotationMatrix2D(centre, angle, 1) + cv2.warpAffine (bilinear, zeros
    outside, output k x k) rotate it, then divided by its sum."""
    dy, dx = _offsets(R + 1)  # one pixel of zeros around: dm-pix's constant mode
    line = jnp.where((dy == 0) & (jnp.abs(dx) <= r), 1.0, 0.0)  # zeroes a sample with
    # any tap outside the array, OpenCV interpolates with the zero border
    # dm-pix's positive angle turns (row, col) coordinates the way OpenCV's positive
    # angle turns (x, y) ones on screen
    rot = pix.rotate(line[..., None], jnp.deg2rad(angle_deg), order=1, mode="constant",
                     cval=0.0)[1:-1, 1:-1, 0]
    dy, dx = _offsets(R)
    rot = jnp.where((jnp.abs(dy) <= r) & (jnp.abs(dx) <= r), rot, 0.0)
    return rot / jnp.maximum(rot.sum(), 1e-6)


def blur(x, r, R):
    return _box(x, r, R)


def motion_blur(x, r, angle_deg, R):
    return correlate(x, motion_kernel(r, angle_deg, R))


def _radius(key, limits):
    """The half-size r of an odd kernel size drawn from limits (k_min, k_max)."""
    return jax.random.randint(key, (), limits[0] // 2, limits[1] // 2 + 1).astype(
        jnp.float32)


def photometric(key, x, cfg):
    """Recipe A on one image. key: PRNG key; x: [h, w] float in [0, 1]; cfg: the
    data.augment config (p_any, p_gamma, gamma, p_hsv, value_shift, p_blur, blur,
    p_motion_blur, motion_blur, p_brightness_contrast, brightness, contrast, p_noise,
    noise_var; ranges on the 0-255 scale where the library's are). The whole pipeline
    runs with probability p_any; each operation, in this order, with its own p:
    gamma x^g; value shift x + v / 255; box blur; motion blur; brightness / contrast
    (x - 0.5) * (1 + c) + 0.5 + b; Gaussian noise of variance var / 255^2. -> [h, w]."""
    k = jax.random.split(key, 13)
    u = jax.random.uniform(k[0], (7,))

    def pick(i, p, fn, y):
        return jnp.where(u[i] < p, fn(y), y)

    def unif(kk, lim):
        return jax.random.uniform(kk, (), minval=lim[0], maxval=lim[1])

    y = x.astype(jnp.float32)
    y = pick(1, cfg.p_gamma, lambda z: pix.adjust_gamma(z, unif(k[1], cfg.gamma)), y)
    y = pick(2, cfg.p_hsv, lambda z: pix.adjust_brightness(
        z, unif(k[2], cfg.value_shift) / 255.0), y)
    y = pick(3, cfg.p_blur, lambda z: blur(z, _radius(k[3], cfg.blur), cfg.blur[1] // 2), y)
    y = pick(4, cfg.p_motion_blur, lambda z: motion_blur(
        z, _radius(k[4], cfg.motion_blur), unif(k[5], (0.0, 180.0)),
        cfg.motion_blur[1] // 2), y)
    y = pick(5, cfg.p_brightness_contrast, lambda z: pix.adjust_brightness(
        (z - 0.5) * (1.0 + unif(k[7], cfg.contrast)) + 0.5, unif(k[6], cfg.brightness)), y)
    y = pick(6, cfg.p_noise, lambda z: z + jnp.sqrt(unif(k[8], cfg.noise_var)) / 255.0
             * jax.random.normal(k[9], z.shape), y)
    y = jnp.where(jax.random.uniform(k[10]) < cfg.p_any, y, x)
    return jnp.clip(y, 0.0, 1.0)
