"""Homographies: sampling, composition, point and image warps, correspondences, errors.

Coordinate convention (the one convention of the whole package):
    Points are (x, y) in pixels, and the centre of the top-left pixel is (0, 0)
    (OpenCV / hloc / LightGlue). Pixel (row r, col c) covers [c-0.5, c+0.5] x
    [r-0.5, r+0.5]. A dense map with stride s and offset o has cell (r, c) centred at
    image point (s*c + o, s*r + o); see `asymloc_jax.sampling`.

Everything here is written for ONE image or pair, is jittable and `jax.vmap`-able; the
only host-side function is `check_homography`, which raises a clear error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import sampling


# ----------------------------------------------------------------------------- basics
def to_homogeneous(pts):
    """[..., 2] -> [..., 3]."""
    return jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], axis=-1)


def apply_homography(H, pts):
    """Warps points. H: [3, 3]; pts: [N, 2] (x, y) -> [N, 2].

    Points that land at infinity (w ~ 0) come back as NaN-free large values; use
    `points_in_front` to mask them and the ones behind the target camera.
    """
    p = to_homogeneous(pts) @ H.T
    w = p[..., 2:3]
    w = jnp.where(jnp.abs(w) < 1e-12, jnp.where(w < 0, -1e-12, 1e-12), w)
    return p[..., :2] / w


def points_in_front(H, pts, target_size):
    """[N] bool: points pts [N, 2] of the source lie on the same side of H's vanishing
    line (w = 0) as the source point that H maps to the centre of the target image of
    `target_size` (h, w), which the target sees: those are imaged in front of the
    target's camera, the others behind it.

    A homography is defined up to scale, sign included, so the sign of w alone says
    nothing: a sampled H normalised to H33 = 1 has w < 0 at every visible point in
    about 10% of SiLK-style samples (tests/geometry_test.py)."""
    h, w = target_size
    centre = jnp.array([[(w - 1) / 2.0, (h - 1) / 2.0]], H.dtype)
    ref = apply_homography(inv3(H), centre)  # [1, 2], the source point
    w_ref = (to_homogeneous(ref) @ H.T)[0, 2]
    w_pts = (to_homogeneous(pts) @ H.T)[..., 2]
    return w_pts * jnp.sign(w_ref) > 1e-12


def compose(H_1to2, H_0to1):
    """H_0to2 = H_1to2 @ H_0to1, normalised so that H[2, 2] = 1 where possible."""
    return normalize(H_1to2 @ H_0to1)


def invert(H):
    """Inverse homography, normalised."""
    return normalize(inv3(H))


def normalize(H):
    s = H[..., 2:3, 2:3]
    s = jnp.where(jnp.abs(s) < 1e-12, 1.0, s)
    return H / s


def _conditioned(H, size, xp):
    """T H T^-1 with T = diag(2/s, 2/s, 1), s = max(width, height): H acting on
    coordinates of order 1, scaled so that its largest singular value is 1. A
    homography's degeneracy is judged on this form, so that a large translation (in
    pixels) does not scale the determinant away."""
    s = 2.0 / xp.maximum(xp.asarray(size[0], H.dtype), xp.asarray(size[1], H.dtype))
    one = xp.ones((), H.dtype)
    T = xp.diag(xp.stack([s, s, one]))
    Ti = xp.diag(xp.stack([1.0 / s, 1.0 / s, one]))
    return T @ H @ Ti


def homography_valid(H, *, image_size=(1024, 1024), min_abs_det=1e-8, max_cond=1e8):
    """Jittable validity mask for one H [3, 3]: finite, non-singular, well conditioned,
    judged on H conditioned by `image_size` (width, height; see check_homography)."""
    finite = jnp.all(jnp.isfinite(H))
    Hs = jnp.where(finite, H, jnp.eye(3, dtype=H.dtype))
    Hc = _conditioned(Hs, image_size, jnp)
    sv = jnp.linalg.svd(Hc, compute_uv=False)
    nonzero = sv[0] > 1e-30
    svn = sv / jnp.maximum(sv[0], 1e-30)
    det = svn[0] * svn[1] * svn[2]
    cond = 1.0 / jnp.maximum(svn[-1], 1e-30)
    return finite & nonzero & (det > min_abs_det) & (cond < max_cond)


def check_homography(H, name="homography", image_size=None):
    """Host-side check: returns H as float64 [3, 3] or raises ValueError naming the problem.

    Degeneracy is judged on the singular values of H conditioned by the image size
    (`image_size` = (width, height) of the source image; 1024 px when unknown): H is
    taken to coordinates of order 1 (T H T^-1, T = diag(2/s, 2/s, 1)) and scaled to unit
    largest singular value, then refused when the product of its singular values (its
    |determinant|) is below 1e-8 or their ratio above 1e8. Real ground truth such as the
    Oxford boat 1-to-4 homography (a rotation-zoom of 0.53 with a 500-pixel translation)
    passes; a rank-deficient or all-zero H does not.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {H.shape}")
    if not np.all(np.isfinite(H)):
        raise ValueError(f"{name} has non-finite entries (NaN or Inf): {H.tolist()}")
    if not np.any(H):
        raise ValueError(f"{name} is degenerate (all zeros)")
    Hc = _conditioned(H, image_size or (1024, 1024), np)
    sv = np.linalg.svd(Hc, compute_uv=False)
    sv = sv / sv[0]
    if np.prod(sv) < 1e-8:
        raise ValueError(f"{name} is degenerate (determinant ~ 0 at image scale): "
                         f"{H.tolist()}")
    if sv[-1] < 1e-8:
        raise ValueError(f"{name} is ill-conditioned (condition number {1 / sv[-1]:.3g})")
    return H


# ----------------------------------------------------------------------------- sampling H
def _normalizer(width, height):
    """Pixel (x, y) -> normalised [-1, 1] coordinates (pixel edges map to +-1)."""
    return jnp.array(
        [[2.0 / width, 0.0, 1.0 / width - 1.0], [0.0, 2.0 / height, 1.0 / height - 1.0],
         [0.0, 0.0, 1.0]], jnp.float32)


def inv3(H):
    """[..., 3, 3] inverse by the adjugate (elementwise arithmetic only: the same
    rounding for one matrix or a sharded batch of them, where a LAPACK call's result
    depends on the batch it is solved in)."""
    a, b, c = H[..., 0, 0], H[..., 0, 1], H[..., 0, 2]
    d, e, f = H[..., 1, 0], H[..., 1, 1], H[..., 1, 2]
    g, h, i = H[..., 2, 0], H[..., 2, 1], H[..., 2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    adj = jnp.stack([jnp.stack([A, c * h - b * i, b * f - c * e], -1),
                     jnp.stack([B, a * i - c * g, c * d - a * f], -1),
                     jnp.stack([C, b * g - a * h, a * e - b * d], -1)], -2)
    return adj / det[..., None, None]


def _square_to_quad(q):
    """The projective map of the unit square's corners (0,0), (1,0), (1,1), (0,1) onto
    q [4, 2] in that order (Heckbert's closed form), [3, 3] with H33 = 1."""
    x0, x1, x2, x3 = q[0, 0], q[1, 0], q[2, 0], q[3, 0]
    y0, y1, y2, y3 = q[0, 1], q[1, 1], q[2, 1], q[3, 1]
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    one = jnp.ones_like(g)
    return jnp.stack([jnp.stack([x1 - x0 + g * x1, x3 - x0 + h * x3, x0]),
                      jnp.stack([y1 - y0 + g * y1, y3 - y0 + h * y3, y0]),
                      jnp.stack([g, h, one])])


def homography_from_corners(src, dst):
    """The homography of 4 correspondences (no three points collinear). src, dst:
    [4, 2] -> H [3, 3] with dst ~ H src, H33 = 1. Closed form (unit square -> dst after
    src -> unit square), elementwise like inv3."""
    return normalize(_square_to_quad(dst) @ inv3(_square_to_quad(src))).at[2, 2].set(1.0)


def _rot(axis, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    if axis == "x":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return jnp.stack([jnp.stack(r) for r in m])


def sample_homography(key, image_size, *, scale=(0.6, 0.9), tilt=0.78, rotation=0.39,
                      translation=0.0, zoom=1.0):
    """Random H_0to1 mapping pixels of an image of `image_size` to its warped view.

    SiLK's virtual-crop model (docs/silk.md 4.1): the corners of the output view, in
    normalised coordinates, are scaled by s ~ U(scale), tilted about x and y by
    U(-tilt, tilt) rad (a perspective rotation of the crop plane at unit focal length),
    rotated in-plane by U(-rotation, rotation) and, optionally, translated by
    U(-translation, translation) (normalised units). The result maps the view onto the
    source image; H_0to1 is its inverse, in pixels of the (h, w) image. `zoom` (a
    scalar, may be traced) divides s: the view's content is magnified `zoom` times more
    (zoom < 1 sees more of the source, smaller, beyond its borders).

    Args:
      key: PRNG key.
      image_size: (height, width), static.
    Returns:
      H_0to1: [3, 3] float32.
    """
    h, w = image_size
    ks = jax.random.split(key, 6)
    s = jax.random.uniform(ks[0], (), minval=scale[0], maxval=scale[1])
    ax = jax.random.uniform(ks[1], (), minval=-tilt, maxval=tilt)
    ay = jax.random.uniform(ks[2], (), minval=-tilt, maxval=tilt)
    az = jax.random.uniform(ks[3], (), minval=-rotation, maxval=rotation)
    t = jax.random.uniform(ks[4], (2,), minval=-translation, maxval=translation)
    corners = jnp.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])
    c = corners * (s / zoom)
    # Tilt: points on the plane z = 1 rotated about the origin of that plane, then projected.
    p3 = jnp.concatenate([c, jnp.zeros((4, 1))], axis=1)
    R = _rot("y", ay) @ _rot("x", ax)
    p3 = p3 @ R.T
    p3 = p3.at[:, 2].add(1.0)
    c = p3[:, :2] / p3[:, 2:3]
    c = c @ _rot("z", az)[:2, :2].T + t
    Hn_view_to_src = homography_from_corners(corners, c)
    N = _normalizer(w, h)
    H_1to0 = inv3(N) @ Hn_view_to_src @ N
    return normalize(inv3(H_1to0))


# ----------------------------------------------------------------------------- image warp
def pixel_grid(height, width):
    """[H*W, 2] (x, y) pixel centres in row-major order."""
    ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                          jnp.arange(width, dtype=jnp.float32), indexing="ij")
    return jnp.stack([xs.ravel(), ys.ravel()], axis=-1)


def warp_image(image, H_0to1, out_size):
    """Renders image 1 = image 0 warped by H_0to1 (bilinear, zeros outside).

    Args:
      image: [H0, W0, C] float.
      H_0to1: [3, 3] maps image-0 pixels to output pixels.
      out_size: (H1, W1), static.
    Returns:
      (warped [H1, W1, C], valid [H1, W1] bool: the source point lies inside image 0).
    """
    h1, w1 = out_size
    h0, w0 = image.shape[:2]
    grid = pixel_grid(h1, w1)
    H_1to0 = inv3(H_0to1)
    src = apply_homography(H_1to0, grid)
    front = points_in_front(H_0to1, src, (h1, w1))
    vals = sampling.bilinear(image, src)
    inside = ((src[:, 0] >= -0.5) & (src[:, 0] <= w0 - 0.5) & (src[:, 1] >= -0.5)
              & (src[:, 1] <= h0 - 0.5) & front)
    vals = jnp.where(inside[:, None], vals, 0.0)
    return vals.reshape(h1, w1, -1), inside.reshape(h1, w1)


def resize_homography(H_0to1, scale0, scale1):
    """Adapts H to images resized by (sx, sy) factors with the pixel-centre convention.

    A point x in the original image is (x + 0.5) * s - 0.5 in the resized one.
    """
    def S(s):
        sx, sy = s
        return jnp.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return normalize(S(scale1) @ H_0to1 @ inv3(S(scale0)))


# ----------------------------------------------------------------------------- errors
def image_corners(width, height, convention="superpoint"):
    """[4, 2] corners: (w-1, h-1) convention (SuperPoint/SiLK) or (w, h) (glue-factory)."""
    if convention == "superpoint":
        W, Hh = width - 1.0, height - 1.0
    elif convention == "gluefactory":
        W, Hh = float(width), float(height)
    else:
        raise ValueError(f"unknown corner convention {convention!r}")
    return jnp.array([[0.0, 0.0], [W, 0.0], [0.0, Hh], [W, Hh]])


def mean_corner_error(H_est, H_gt, width, height, convention="superpoint"):
    """Mean over the 4 image corners of |H_est c - H_gt c| (pixels); inf if H_est invalid."""
    c = image_corners(width, height, convention)
    err = jnp.linalg.norm(apply_homography(H_est, c) - apply_homography(H_gt, c), axis=-1)
    return jnp.where(homography_valid(H_est, image_size=(width, height)), jnp.mean(err),
                     jnp.inf)


# ----------------------------------------------------------------------------- correspondences
def reprojection_correspondences(kpts0, kpts1, H_0to1, threshold, mask0=None, mask1=None):
    """Ground-truth matches between two keypoint sets under H (mutual nearest, thresholded).

    i <-> j is a correspondence if j is the nearest (in image 1) to H(kpts0[i]), i is the
    nearest (in image 0) to H^-1(kpts1[j]), and both reprojection distances are
    <= threshold.

    Args:
      kpts0: [N, 2]; kpts1: [M, 2] (x, y).
      H_0to1: [3, 3].
      threshold: pixels.
      mask0: [N] bool or None; mask1: [M] bool or None.
    Returns:
      matches0: [N] int32 index into kpts1 or -1.
    """
    n, m = kpts0.shape[0], kpts1.shape[0]
    mask0 = jnp.ones((n,), bool) if mask0 is None else mask0
    mask1 = jnp.ones((m,), bool) if mask1 is None else mask1
    p01 = apply_homography(H_0to1, kpts0)
    p10 = apply_homography(inv3(H_0to1), kpts1)
    d01 = jnp.sum((p01[:, None] - kpts1[None]) ** 2, -1)  # [N, M] distance in image 1
    d10 = jnp.sum((kpts0[:, None] - p10[None]) ** 2, -1)  # [N, M] distance in image 0
    big = jnp.inf
    d01 = jnp.where(mask0[:, None] & mask1[None], d01, big)
    d10 = jnp.where(mask0[:, None] & mask1[None], d10, big)
    nn01 = jnp.argmin(d01, axis=1)
    nn10 = jnp.argmin(d10, axis=0)
    mutual = nn10[nn01] == jnp.arange(n)
    t2 = threshold ** 2
    ok = (mutual & (jnp.take_along_axis(d01, nn01[:, None], 1)[:, 0] <= t2)
          & (jnp.take_along_axis(d10, nn01[:, None], 1)[:, 0] <= t2) & mask0)
    return jnp.where(ok, nn01, -1).astype(jnp.int32)


def dense_mutual_correspondences(shape0, shape1, H_0to1, *, stride=1.0, offset=0.0,
                                 valid1=None):
    """SiLK-style bijective cell correspondences between two dense maps.

    Cell (r, c) of map k is centred at image point (stride*c + offset, stride*r + offset).
    Cell centres of map 0 are warped by H_0to1 into image 1, converted back to cell units
    and rounded to the nearest cell; the same backwards. A pair is kept only when both
    directions agree (bijective) and the target cell exists.

    Args:
      shape0, shape1: (h, w) of the two dense maps, static.
      H_0to1: [3, 3] in image pixels.
      valid1: optional [h1, w1] bool, cells of map 1 that are valid (e.g. not black
        padding).
    Returns:
      (corr0 [h0*w0] int32 index into map 1 (row-major) or -1,
       corr1 [h1*w1] int32 index into map 0 or -1).
    """
    def one_way(H, shape_src, shape_dst):
        hs, ws = shape_src
        hd, wd = shape_dst
        cells = pixel_grid(hs, ws)
        pts = cells * stride + offset
        q = (apply_homography(H, pts) - offset) / stride
        ok = points_in_front(H, pts, (hd * stride, wd * stride))
        qi = jnp.floor(q + 0.5).astype(jnp.int32)
        inside = (qi[:, 0] >= 0) & (qi[:, 0] < wd) & (qi[:, 1] >= 0) & (qi[:, 1] < hd) & ok
        return jnp.where(inside, qi[:, 1] * wd + qi[:, 0], -1)

    fwd = one_way(H_0to1, shape0, shape1)
    bwd = one_way(inv3(H_0to1), shape1, shape0)
    if valid1 is not None:
        bwd = jnp.where(valid1.ravel(), bwd, -1)
    n0 = fwd.shape[0]
    back = jnp.where(fwd >= 0, bwd[jnp.clip(fwd, 0)], -2)
    corr0 = jnp.where(back == jnp.arange(n0), fwd, -1).astype(jnp.int32)
    fwd_of_bwd = jnp.where(bwd >= 0, fwd[jnp.clip(bwd, 0)], -2)
    corr1 = jnp.where(fwd_of_bwd == jnp.arange(bwd.shape[0]), bwd, -1).astype(jnp.int32)
    return corr0, corr1
