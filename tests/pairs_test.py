"""Pairs made on the device (asymloc_jax/pairs.py) against OpenCV on the same H, and
as a function of (seed, step, pair index) alone."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import data, geometry, pairs
import experiments.xfeat as xfeat_cfg


def _cfg(augment):
    c = xfeat_cfg.get_config("smoke").data.copy_and_resolve_references()
    with c.unlocked():
        c.augment.enabled = augment
    return c


def _crops(n=4, size=(64, 64)):
    return data.make_crops(data.ImageSource(None, "train"), 0, 3, n, size)["crop"]


def test_device_warp_matches_cv2_warp_perspective():
    """Bilinear, zeros outside, the same pixel-centre convention: interior pixels agree
    to OpenCV's fixed-point interpolation weights (1/32), the validity mask with
    cv2's nearest-neighbour warp of ones."""
    crops = _crops(8)
    got = jax.jit(lambda c: pairs.make_batch(jax.random.key(0), 5, c, _cfg(False)))(crops)
    for i in range(8):
        a = crops[i].astype(np.float32) / 255.0
        H = np.asarray(got["H_ab"][i], np.float64)
        ref = cv2.warpPerspective(a, H, (64, 64), flags=cv2.INTER_LINEAR, borderValue=0)
        vref = cv2.warpPerspective(np.ones_like(a), H, (64, 64), flags=cv2.INTER_NEAREST,
                                   borderValue=0) > 0.5
        valid = np.asarray(got["valid_b"][i])
        assert (valid != vref).mean() < 0.01  # at most a border pixel here and there
        inner = cv2.erode(vref.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        b = np.asarray(got["image_b"][i, ..., 0])
        assert np.abs(b - ref)[inner].max() < 1.0 / 32
        np.testing.assert_allclose(np.asarray(got["image_a"][i, ..., 0]), a, atol=1e-7)


def test_the_sampled_homography_is_the_geometry_sampler_s():
    cfg = _cfg(False)
    got = pairs.make_pair(pairs.pair_key(jax.random.key(0), 2, 1), jnp.asarray(_crops(1)[0]),
                          cfg)
    k_h = jax.random.split(pairs.pair_key(jax.random.key(0), 2, 1), 3)[0]
    hc = cfg.homography
    H = geometry.sample_homography(k_h, (64, 64), scale=tuple(hc.scale), tilt=hc.tilt,
                                   rotation=hc.rotation, translation=hc.translation)
    np.testing.assert_allclose(np.asarray(got["H_ab"]), np.asarray(H), rtol=1e-6)


def test_pairs_depend_on_seed_step_and_index_only():
    crops = _crops(4)
    cfg = _cfg(True)
    f = jax.jit(lambda k, s, c: pairs.make_batch(k, s, c, cfg))
    a = f(jax.random.key(0), 7, crops)
    b = f(jax.random.key(0), 7, crops)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    c = f(jax.random.key(0), 8, crops)
    assert not np.array_equal(np.asarray(a["H_ab"]), np.asarray(c["H_ab"]))
    # pair 2 alone (another process's or device's row) is row 2 of the batch, to the
    # bit: no batched LAPACK call whose rounding depends on the batch (geometry.inv3)
    one = jax.jit(lambda k, c: pairs.make_batch(k, 7, c, cfg))(jax.random.key(0),
                                                               crops[:3])
    for k in a:
        np.testing.assert_array_equal(np.asarray(one[k][2]), np.asarray(a[k][2]))
    assert a["image_b"].shape == (4, 64, 64, 1) and a["valid_b"].dtype == jnp.bool_


def test_every_view_point_is_in_front_whatever_the_sign_of_h():
    """H is defined up to sign; normalised to H33 = 1, about 10% of sampled H have w < 0
    at every point of the view. Their A points inside B must still count as in front
    (objectives.pair_positions drops the others)."""
    keys = jax.random.split(jax.random.key(3), 300)
    Hs = np.asarray(jax.vmap(lambda k: geometry.sample_homography(k, (64, 64)))(keys))
    g = np.asarray(geometry.pixel_grid(64, 64))
    front_fn = jax.jit(lambda H: geometry.points_in_front(H, jnp.asarray(g), (64, 64)))
    flipped = 0
    for H in Hs:
        p = np.concatenate([g, np.ones((len(g), 1))], 1) @ H.T
        q = p[:, :2] / p[:, 2:]
        inside = (q[:, 0] > 0) & (q[:, 0] < 63) & (q[:, 1] > 0) & (q[:, 1] < 63)
        if not inside.any():
            continue
        flipped += bool((p[inside, 2] < 0).all())
        front = np.asarray(front_fn(jnp.asarray(H)))
        assert front[inside].all()
        # -H is the same homography: the same answer
        np.testing.assert_array_equal(np.asarray(front_fn(jnp.asarray(-H))), front)
    assert 0.03 < flipped / len(Hs) < 0.2  # the case exists in the sampler's range


def _pyramid_cfg(pyramid, scale=(0.8, 0.8), tilt=0.0, rotation=0.0):
    c = _cfg(False)
    with c.unlocked():
        c.homography.pyramid = pyramid
        c.homography.scale = scale
        c.homography.tilt = tilt
        c.homography.rotation = rotation
    return c


def test_pyramid_renders_b_at_the_drawn_map_scale():
    """No tilt or rotation: H is a scaling about the image centre by p / s (by hand: the
    view's corners are the source's scaled by s / p, so B magnifies A p / s times)."""
    crops = _crops(6)
    got = jax.jit(lambda c: pairs.make_batch(jax.random.key(0), 3, c,
                                             _pyramid_cfg((0.5, 1.4142))))(crops)
    c = np.array([31.5, 31.5])
    seen = set()
    for i in range(6):
        H = np.asarray(got["H_ab"][i], np.float64)
        H = H / H[2, 2]
        m = H[0, 0]
        assert min(abs(m - 0.5 / 0.8), abs(m - 1.4142 / 0.8)) < 1e-4
        seen.add(round(m, 3))
        np.testing.assert_allclose(H[:2, :2], m * np.eye(2), atol=1e-5)
        np.testing.assert_allclose(H[:2, 2], c - m * c, atol=1e-3)  # fixes the centre
        np.testing.assert_allclose(float(pairs.magnification(jnp.asarray(H), (64, 64))), m,
                                   rtol=1e-5)
    assert len(seen) == 2  # both map scales drawn among six pairs (seed 0, step 3)


def test_default_pyramid_leaves_the_pair_stream_unchanged():
    crops = jnp.asarray(_crops(2))
    key = pairs.pair_key(jax.random.key(1), 4, 0)
    a = pairs.make_pair(key, crops[0], _cfg(True))
    c = _cfg(True)
    with c.unlocked():
        del c.homography["pyramid"]  # a config from before the option
    b = pairs.make_pair(key, crops[0], c)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))


def test_zoomed_out_views_are_low_passed_before_the_warp():
    """The anti-aliasing kernel is OpenCV's sampled 9-tap Gaussian (a delta at sigma 0),
    and a zoomed-out B is the warp of the blurred crop (cv2.GaussianBlur with sigma =
    sqrt(1 / m^2 - 1) / sqrt(12), then cv2.warpPerspective)."""
    np.testing.assert_array_equal(np.asarray(pairs.gaussian_kernel(jnp.float32(0.0)))[4],
                                  np.eye(9)[4])
    for sigma in (0.4, 0.9, 1.3):
        k = np.asarray(pairs.gaussian_kernel(jnp.float32(sigma)))
        g = cv2.getGaussianKernel(9, sigma)
        np.testing.assert_allclose(k, g @ g.T, atol=1e-6)
    crop = np.random.default_rng(0).integers(0, 256, (64, 64)).astype(np.uint8)  # sharp
    cfg = _pyramid_cfg((0.35,), scale=(0.9, 0.9))
    got = pairs.make_pair(pairs.pair_key(jax.random.key(0), 0, 0), jnp.asarray(crop), cfg)
    m = 0.35 / 0.9
    sigma = np.sqrt((1 / m ** 2 - 1) / 12)
    a = crop.astype(np.float32) / 255.0
    blurred = cv2.GaussianBlur(a, (9, 9), sigma, borderType=cv2.BORDER_REFLECT_101)
    H = np.asarray(got["H_ab"], np.float64)
    ref = cv2.warpPerspective(blurred, H, (64, 64), flags=cv2.INTER_LINEAR, borderValue=0)
    inner = cv2.erode(np.asarray(got["valid_b"]).astype(np.uint8), np.ones((3, 3))) > 0
    assert inner.sum() > 400
    assert np.abs(np.asarray(got["image_b"][..., 0]) - ref)[inner].max() < 1.0 / 32
    unblurred = cv2.warpPerspective(a, H, (64, 64), flags=cv2.INTER_LINEAR, borderValue=0)
    assert np.abs(unblurred - ref)[inner].max() > 3.0 / 32  # the blur is not a no-op


def test_bad_pyramid_is_refused_naming_it():
    import pytest

    for bad in ((1.0, 0.0), (1.0, float("inf"))):
        with pytest.raises(ValueError, match="data.homography.pyramid must be positive"):
            pairs.make_pair(jax.random.key(0), jnp.asarray(_crops(1)[0]), _pyramid_cfg(bad))
