import cv2
import jax.numpy as jnp
import numpy as np

from asymloc_jax import sampling


def _maps():
    rng = np.random.default_rng(0)
    return rng.uniform(-1, 1, (12, 15)).astype(np.float32), rng


def _cv_remap(img, uv, interp):
    mx = uv[:, 0].reshape(1, -1).astype(np.float32)
    my = uv[:, 1].reshape(1, -1).astype(np.float32)
    return cv2.remap(img, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)[0]


def test_bilinear_matches_opencv_remap_with_zero_border():
    img, rng = _maps()
    uv = np.stack([rng.uniform(-1.5, 15.5, 200), rng.uniform(-1.5, 12.5, 200)], 1)
    ours = sampling.bilinear(jnp.asarray(img)[..., None], jnp.asarray(uv))[:, 0]
    np.testing.assert_allclose(ours, _cv_remap(img, uv, cv2.INTER_LINEAR), atol=0.04)


def test_bicubic_matches_numpy_keys_kernel_and_reproduces_grid_values():
    img, rng = _maps()
    uv = np.stack([rng.uniform(2, 11, 50), rng.uniform(2, 8, 50)], 1)

    def k(x, A=-0.75):
        x = abs(x)
        if x <= 1:
            return (A + 2) * x ** 3 - (A + 3) * x ** 2 + 1
        if x < 2:
            return A * x ** 3 - 5 * A * x ** 2 + 8 * A * x - 4 * A
        return 0.0

    ref = []
    for u, v in uv:
        x0, y0 = int(np.floor(u)), int(np.floor(v))
        s = 0.0
        for yy in range(y0 - 1, y0 + 3):
            for xx in range(x0 - 1, x0 + 3):
                s += img[yy, xx] * k(u - xx) * k(v - yy)
        ref.append(s)
    ours = sampling.bicubic(jnp.asarray(img)[..., None], jnp.asarray(uv))[:, 0]
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    grid = np.array([[3.0, 4.0], [7.0, 2.0]])
    np.testing.assert_allclose(sampling.bicubic(jnp.asarray(img)[..., None],
                                                jnp.asarray(grid))[:, 0],
                               [img[4, 3], img[2, 7]], atol=1e-6)


def test_nearest_and_zero_padding():
    img, _ = _maps()
    f = jnp.asarray(img)[..., None]
    np.testing.assert_allclose(sampling.nearest(f, jnp.array([[2.4, 3.6]]))[0, 0], img[4, 2])
    assert float(sampling.nearest(f, jnp.array([[-1.0, 0.0]]))[0, 0]) == 0.0
    assert float(sampling.bilinear(f, jnp.array([[100.0, 0.0]]))[0, 0]) == 0.0


def test_image_map_round_trip():
    xy = jnp.array([[3.5, 11.5], [0.0, 0.0]])
    uv = sampling.image_to_map(xy, 8.0, 3.5)
    np.testing.assert_allclose(uv, [[0.0, 1.0], [-3.5 / 8, -3.5 / 8]])
    np.testing.assert_allclose(sampling.map_to_image(uv, 8.0, 3.5), xy)
