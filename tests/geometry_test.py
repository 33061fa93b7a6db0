import os
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax import geometry


def _rand_H(rng, jitter=0.1):
    H = np.eye(3) + rng.normal(0, jitter, (3, 3)) * np.array([[1, 1, 30], [1, 1, 30],
                                                               [1e-3, 1e-3, 0]])
    return H / H[2, 2]


def test_apply_homography_matches_opencv():
    rng = np.random.default_rng(0)
    H = _rand_H(rng)
    pts = rng.uniform(0, 100, (50, 2))
    ref = cv2.perspectiveTransform(pts[None], H)[0]
    np.testing.assert_allclose(geometry.apply_homography(jnp.asarray(H), jnp.asarray(pts)),
                               ref, atol=1e-3)


def test_compose_and_invert_round_trip():
    rng = np.random.default_rng(1)
    H = jnp.asarray(_rand_H(rng))
    np.testing.assert_allclose(geometry.compose(geometry.invert(H), H), np.eye(3), atol=1e-5)


def test_warp_image_matches_opencv_interior():
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 1, (40, 50)).astype(np.float32)
    H = np.array([[1.05, 0.05, 2.0], [-0.03, 0.98, 1.5], [1e-4, -2e-4, 1.0]])
    ours, valid = geometry.warp_image(jnp.asarray(img)[..., None], jnp.asarray(H), (40, 50))
    ref = cv2.warpPerspective(img, H, (50, 40), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inner = np.zeros((40, 50), bool)
    inner[5:-5, 5:-5] = True
    m = inner & np.asarray(valid)
    assert m.sum() > 500
    # OpenCV quantises bilinear weights to 1/32; allow that.
    np.testing.assert_allclose(np.asarray(ours)[..., 0][m], ref[m], atol=2e-2)
    assert np.abs(np.asarray(ours)[..., 0][m] - ref[m]).mean() < 3e-3


def test_sampled_homography_without_tilt_is_a_centred_zoom():
    H = geometry.sample_homography(jax.random.key(0), (100, 200), scale=(0.8, 0.8), tilt=0.0,
                                   rotation=0.0)
    c = jnp.array([[99.5, 49.5]])  # image centre in pixel-centre coordinates
    np.testing.assert_allclose(geometry.apply_homography(H, c), c, atol=1e-3)
    p = geometry.apply_homography(H, jnp.array([[109.5, 49.5]]))
    np.testing.assert_allclose(p, [[99.5 + 10 / 0.8, 49.5]], atol=1e-3)


def test_sampled_homographies_are_valid_and_vary():
    keys = jax.random.split(jax.random.key(3), 32)
    Hs = jax.vmap(lambda k: geometry.sample_homography(k, (64, 64)))(keys)
    assert bool(jnp.all(jax.vmap(geometry.homography_valid)(Hs)))
    assert float(jnp.std(Hs[:, 0, 1])) > 0.05


def test_degenerate_homography_host_error_and_jit_mask():
    with pytest.raises(ValueError, match="non-finite"):
        geometry.check_homography(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="degenerate"):
        geometry.check_homography(np.zeros((3, 3)) + np.eye(3) * [1, 1, 0])
    with pytest.raises(ValueError, match="shape"):
        geometry.check_homography(np.eye(2))
    f = jax.jit(geometry.homography_valid)
    assert bool(f(jnp.eye(3)))
    assert not bool(f(jnp.full((3, 3), jnp.nan)))
    assert not bool(f(jnp.diag(jnp.array([1.0, 1.0, 0.0]))))
    err = geometry.mean_corner_error(jnp.full((3, 3), jnp.nan), jnp.eye(3), 10, 10)
    assert float(err) == np.inf


def test_mean_corner_error_hand_computed():
    T = jnp.array([[1.0, 0, 3.0], [0, 1.0, 4.0], [0, 0, 1.0]])
    assert float(geometry.mean_corner_error(T, jnp.eye(3), 100, 50)) == pytest.approx(5.0)
    S = jnp.diag(jnp.array([2.0, 2.0, 1.0]))
    # corners (0,0),(9,0),(0,9),(9,9) -> distances 0, 9, 9, 9*sqrt2
    e = float(geometry.mean_corner_error(S, jnp.eye(3), 10, 10))
    assert e == pytest.approx((0 + 9 + 9 + 9 * np.sqrt(2)) / 4, rel=1e-5)
    e2 = float(geometry.mean_corner_error(S, jnp.eye(3), 10, 10, convention="gluefactory"))
    assert e2 == pytest.approx((0 + 10 + 10 + 10 * np.sqrt(2)) / 4, rel=1e-5)


def test_reprojection_correspondences_hand_case():
    k0 = jnp.array([[0.0, 0.0], [10.0, 0.0], [20.0, 20.0]])
    k1 = jnp.array([[11.0, 1.0], [1.5, 0.5], [50.0, 50.0]])
    T = jnp.array([[1.0, 0, 1.0], [0, 1.0, 1.0], [0, 0, 1.0]])
    m = geometry.reprojection_correspondences(k0, k1, T, threshold=1.0)
    np.testing.assert_array_equal(m, [1, 0, -1])
    m = geometry.reprojection_correspondences(k0, k1, T, threshold=0.5)
    np.testing.assert_array_equal(m, [-1, 0, -1])
    m = geometry.reprojection_correspondences(k0, k1, T, 1.0, mask1=jnp.array([1, 0, 1], bool))
    np.testing.assert_array_equal(m, [-1, 0, -1])


def _np_dense_corr(shape, H, stride, offset):
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel(), ys.ravel()], 1) * stride + offset

    def one(Hm):
        q = cv2.perspectiveTransform(pts[None].astype(np.float64), Hm)[0]
        c = np.floor((q - offset) / stride + 0.5).astype(int)
        ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        return np.where(ok, c[:, 1] * w + c[:, 0], -1)

    f, b = one(H), one(np.linalg.inv(H))
    c0 = np.array([f[i] if f[i] >= 0 and b[f[i]] == i else -1 for i in range(len(f))])
    return c0


def test_dense_mutual_correspondences_identity_and_numpy_reference():
    c0, c1 = geometry.dense_mutual_correspondences((6, 7), (6, 7), jnp.eye(3))
    np.testing.assert_array_equal(c0, np.arange(42))
    np.testing.assert_array_equal(c1, np.arange(42))
    T = jnp.array([[1.0, 0, 1.0], [0, 1.0, 0.0], [0, 0, 1.0]])
    c0, _ = geometry.dense_mutual_correspondences((6, 7), (6, 7), T)
    assert int(c0[0]) == 1 and int(c0[6]) == -1  # last column leaves the map
    H = np.array([[1.1, 0.05, -2.0], [0.02, 0.95, 1.0], [1e-3, 0, 1.0]])
    c0, c1 = geometry.dense_mutual_correspondences((20, 24), (20, 24), jnp.asarray(H),
                                                   stride=8.0, offset=3.5)
    ref = _np_dense_corr((20, 24), H, 8.0, 3.5)
    assert np.mean(np.asarray(c0) == ref) > 0.995  # float rounding at exact .5 ties
    valid = np.asarray(c0) >= 0
    np.testing.assert_array_equal(np.asarray(c1)[np.asarray(c0)[valid]],
                                  np.nonzero(valid)[0])


def test_resize_homography_pixel_centre():
    H = jnp.eye(3)
    S = geometry.resize_homography(H, (0.5, 0.5), (0.5, 0.5))
    np.testing.assert_allclose(S, np.eye(3), atol=1e-6)
    S = geometry.resize_homography(H, (1.0, 1.0), (2.0, 2.0))
    # pixel 0 of the original covers [-0.5, 0.5] -> [-0.5, 1.5] -> centre 0.5
    np.testing.assert_allclose(geometry.apply_homography(S, jnp.array([[0.0, 0.0]])),
                               [[0.5, 0.5]], atol=1e-6)


SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


def test_real_ground_truth_homographies_are_accepted():
    # Oxford boat 1-to-4 (rotation-zoom 0.53, 500 px translation; det of the pixel H ~0.28):
    # dividing by the largest entry used to scale its determinant to ~1e-6 and refuse it.
    H = np.array([[0.100, 0.523, 205.9], [-0.523, 0.087, 534.5], [9.49e-06, -9.83e-06, 1]])
    np.testing.assert_array_equal(geometry.check_homography(H, image_size=(850, 680)), H)
    assert bool(geometry.homography_valid(jnp.asarray(H, jnp.float32), image_size=(850, 680)))
    # a pure 2000 px translation of a 1000x1000 image is a valid (if useless) homography
    T = np.array([[1.0, 0, 2000.0], [0, 1.0, -2000.0], [0, 0, 1]])
    geometry.check_homography(T, image_size=(1000, 1000))
    # rank-deficient: every point maps onto one line -> refused whatever the translation
    R = np.array([[1.0, 2.0, 300.0], [2.0, 4.0, 600.0], [0, 0, 1]])
    with pytest.raises(ValueError, match="degenerate"):
        geometry.check_homography(R, image_size=(640, 480))
    assert not bool(geometry.homography_valid(jnp.asarray(R), image_size=(640, 480)))
    with pytest.raises(ValueError, match="all zeros"):
        geometry.check_homography(np.zeros((3, 3)))
    assert not bool(geometry.homography_valid(jnp.zeros((3, 3))))


@pytest.mark.skipif(not os.path.isdir(os.path.join(SHARED, "hpatches-sample")),
                    reason="../shared/data/hpatches-sample not present (CI has it beside the clone)")
def test_every_hpatches_sample_homography_is_accepted():
    from asymloc_jax.evaluation import sets
    root = os.path.join(SHARED, "hpatches-sample")
    n = 0
    for seq in sorted(os.listdir(root)):
        d = os.path.join(root, seq)
        if not os.path.isdir(d):
            continue
        h, w = cv2.imread(os.path.join(d, "1.ppm"), cv2.IMREAD_GRAYSCALE).shape
        for k in range(2, 7):
            H = sets.read_homography(os.path.join(d, f"H_1_{k}"), image_size=(w, h))
            # independent check: cv2 maps the image corners to finite points with the
            # same orientation (no fold), as a valid homography of a real pair must
            c = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64).reshape(-1, 1, 2)
            m = cv2.perspectiveTransform(c, H).reshape(-1, 2)
            assert np.all(np.isfinite(m))
            area = 0.5 * np.sum(m[:, 0] * np.roll(m[:, 1], -1) - np.roll(m[:, 0], -1) * m[:, 1])
            assert area > 0.05 * w * h
            n += 1
    assert n == 10


def test_closed_form_inverse_and_four_point_homography_against_numpy_and_opencv():
    rng = np.random.default_rng(0)
    Hs = np.eye(3) + rng.normal(0, 0.3, (20, 3, 3))
    np.testing.assert_allclose(np.asarray(geometry.inv3(jnp.asarray(Hs))),
                               np.linalg.inv(Hs), rtol=1e-4, atol=1e-4)
    for _ in range(10):
        src = rng.uniform(0, 100, (4, 2)).astype(np.float32)
        dst = (src + rng.normal(0, 8, (4, 2))).astype(np.float32)
        ref = cv2.getPerspectiveTransform(src, dst)
        got = np.asarray(geometry.homography_from_corners(jnp.asarray(src), jnp.asarray(dst)))
        assert got[2, 2] == 1.0
        pts = rng.uniform(0, 100, (16, 2))
        np.testing.assert_allclose(cv2.perspectiveTransform(pts[None], got.astype(np.float64))[0],
                                   cv2.perspectiveTransform(pts[None], ref)[0], rtol=1e-3,
                                   atol=2e-2)
