import cv2
import numpy as np
import pytest

from asymloc_jax.deploy.localize import quaternion
from asymloc_jax.evaluation import imc


def _rot(*a):
    return cv2.Rodrigues(np.array(a, np.float64))[0]


def test_rotation_error_is_the_rotation_angle_and_translation_is_scaled():
    R = _rot(0, 0, np.radians(10))
    q, t = imc.pose_errors(R, np.array([1.0, 0, 0]), np.eye(3), np.array([2.0, 0, 0]), 3.0)
    assert q == pytest.approx(10.0, abs=1e-6) and t == pytest.approx(0.0, abs=1e-9)
    q, t = imc.pose_errors(np.eye(3), np.array([0, 1.0, 0]), np.eye(3), np.array([1.0, 0, 0]),
                           2.0)
    assert t == pytest.approx(2 * np.sqrt(2))
    for v in (_rot(0.3, -1.2, 2.0), _rot(2.9, 0.1, 0.0), _rot(0, 3.1, 0)):
        Rq = quaternion(v)
        w, x, y, z = Rq
        back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(back, v, atol=1e-9)


def test_maa_hand_cases():
    assert imc.maa([0.0], [0.0]) == 1.0
    assert imc.maa([5.5], [0.0]) == pytest.approx(0.5)  # accurate for 6..10 deg
    assert imc.maa([0.0], [0.3]) == pytest.approx(0.8)  # 0.2, 0.286 fail; rest pass
    assert imc.maa([np.inf], [np.inf]) == 0.0
    assert imc.maa([0.0, np.inf], [0.0, np.inf]) == pytest.approx(0.5)


def test_estimation_on_synthetic_correspondences_and_scene_loader(tmp_path):
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    X = rng.uniform([-2, -2, 5], [2, 2, 9], (300, 3))
    R0, t0 = np.eye(3), np.zeros(3)
    R1, t1 = _rot(0.02, 0.15, -0.01), np.array([-0.8, 0.1, 0.05])

    def proj(R, t):
        p = (X @ R.T + t) @ K.T
        return p[:, :2] / p[:, 2:]

    k0, k1 = proj(R0, t0), proj(R1, t1) + rng.normal(0, 0.1, (300, 2))
    R, t = imc.estimate_from_matches(k0, k1, K, K, threshold=0.5)
    q, e = imc.pose_errors(R, t, *imc.relative_gt({"a": (K, R0, t0), "b": (K, R1, t1)},
                                                   "a", "b"), 1.0)
    assert q < 1.0 and e < 0.05
    scene = tmp_path / "s1"
    scene.mkdir()
    fmt = lambda a: " ".join(str(v) for v in np.ravel(a))  # noqa: E731
    (scene / "calibration.csv").write_text(
        "image_id,camera_intrinsics,rotation_matrix,translation_vector\n"
        f"a,{fmt(K)},{fmt(R0)},{fmt(t0)}\nb,{fmt(K)},{fmt(R1)},{fmt(t1)}\n")
    (scene / "pair_covisibility.csv").write_text("pair,covisibility\na-b,0.5\nb-a,0.05\n")
    (tmp_path / "scaling_factors.csv").write_text("scene,scaling_factor\ns1,2.5\n")
    calib, pairs = imc.load_scene(str(tmp_path), "s1")
    assert pairs == [("a", "b")] and imc.scaling_factors(str(tmp_path)) == {"s1": 2.5}
    np.testing.assert_allclose(imc.relative_gt(calib, "a", "b")[1], t1)
