import cv2
import numpy as np
import pytest

from asymloc_jax import data
from asymloc_jax.evaluation import pose, protocols, scoring
from conftest import require_xfeat_weights


def _rot(ax, ay, az):
    return cv2.Rodrigues(np.array([ax, ay, az], np.float64))[0]


def _scene(rng, n=200):
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (n, 3))
    R, t = _rot(0.05, -0.1, 0.02), np.array([0.5, 0.05, 0.1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t

    def proj(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    return K, proj(X), proj(X @ R.T + t), T


def test_estimate_pose_recovers_known_motion():
    rng = np.random.default_rng(0)
    K, k0, k1, T = _scene(rng)
    k1 = k1 + rng.normal(0, 0.1, k1.shape)
    est = scoring.estimate_pose(k0, k1, K, K, threshold=1.0)
    assert scoring.pose_error(est, T) < 1.0
    assert scoring.pose_error(None, T) == np.inf
    assert scoring.estimate_pose(k0[:4], k1[:4], K, K) is None


def test_angle_errors_hand_cases_and_auc():
    R = _rot(0, 0, np.radians(10))
    T = np.eye(4)
    T[:3, 3] = [1.0, 0, 0]
    x, y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    # the pose error is max(rotation angle, translation angle up to sign), in degrees
    assert scoring.pose_error((R, x, None), T) == pytest.approx(10.0, abs=1e-6)
    assert scoring.pose_error((np.eye(3), -x, None), T) == pytest.approx(0.0, abs=1e-6)
    assert scoring.pose_error((np.eye(3), y, None), T) == pytest.approx(90.0)
    assert scoring.pose_error((np.eye(3), np.zeros(3), None), T) == np.inf
    s = pose.pose_summary(np.array([0.0, 0.0, np.inf, np.inf]))
    assert s["auc@5"] == pytest.approx(0.5) and s["failures"] == 2


def test_superglue_pair_file_and_intrinsics_scaling(tmp_path):
    K = np.array([[1165.7, 0, 649.1], [0, 1165.7, 484.8], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    line = " ".join(["a/0.jpg", "a/15.jpg", "0", "0"] + [str(v) for v in K.ravel()] * 2
                    + [str(v) for v in T.ravel()])
    p = tmp_path / "pairs.txt"
    p.write_text(line + "\n")
    pr = pose.read_superglue_pairs(p)
    np.testing.assert_allclose(pr[0]["K0"], K)
    np.testing.assert_allclose(pr[0]["T_0to1"], T)
    p.write_text("a b 0\n")
    with pytest.raises(ValueError, match="38 fields"):
        pose.read_superglue_pairs(p)
    Ks = protocols.scale_matrix(640 / 1296, 480 / 968) @ K
    np.testing.assert_allclose(Ks[0, 0], 1165.7 * 640 / 1296)
    # principal point moves with the pixel-centre convention: (c + 0.5) * s - 0.5
    np.testing.assert_allclose(Ks[0, 2], (649.1 + 0.5) * 640 / 1296 - 0.5)


def test_rendered_scene_through_evaluate_pairs(tmp_path):
    """Two views of a textured step (the left half of the first view a plane at depth 5,
    the right half one at depth 3), each half rendered with its plane-induced
    homography. Two planes, because one plane alone is a degenerate scene for the
    essential matrix: the more accurate the keypoints (sub-pixel), the more freely
    RANSAC picks among its pose solutions (89 degrees off here with one plane)."""
    require_xfeat_weights()
    import asymloc_jax

    K = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    R, t = _rot(0.0, 0.12, 0.0), np.array([-0.6, 0.0, 0.05])
    n = np.array([0, 0, 1.0])
    tex = data.to_gray(data.builtin_image("astronaut"))
    tex = cv2.resize(tex, (640, 480))
    right = np.zeros((480, 640), np.float32)
    right[:, 320:] = 1.0
    img1 = np.zeros_like(tex)
    for d, part in ((5.0, 1.0 - right), (3.0, right)):
        H = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
        m = cv2.warpPerspective(part, H, (640, 480), flags=cv2.INTER_NEAREST) > 0.5
        img1[m] = cv2.warpPerspective(tex, H, (640, 480))[m]
    cv2.imwrite(str(tmp_path / "0.png"), (tex * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "1.png"), (img1 * 255).astype(np.uint8))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    pairs = [{"name0": "0.png", "name1": "1.png", "K0": K, "K1": K, "T_0to1": T}]
    x = asymloc_jax.load_extractor("xfeat")
    r = pose.evaluate_pairs(x, x, pairs, str(tmp_path), resize=None, threshold=1.0,
                            progress=False)
    assert r["pairs"][0]["matches"] > 200
    assert r["pairs"][0]["error"] < 5.0, r["pairs"][0]


def test_pose_cli_on_a_superglue_pair_file(tmp_path):
    require_xfeat_weights()
    import json
    import subprocess
    import sys

    K = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    tex = cv2.resize(data.to_gray(data.builtin_image("astronaut")), (640, 480))
    cv2.imwrite(str(tmp_path / "a.png"), (tex * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), (tex * 255).astype(np.uint8))
    line = " ".join(["a.png", "b.png", "0", "0"] + [str(v) for v in K.ravel()] * 2
                    + [str(v) for v in np.eye(4).ravel()])
    (tmp_path / "p.txt").write_text(line + "\n")
    out = tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "asymloc_jax.evaluate", "pose", "--query", "xfeat",
                    "--db", "xfeat", "--data", str(tmp_path), "--pairs", str(tmp_path / "p.txt"),
                    "--out", str(out), "--max-keypoints", "512"], check=True,
                   capture_output=True)
    r = json.load(open(out))
    # identical images: zero translation makes the pose error undefined -> counted, no crash
    assert r["overall"]["num_pairs"] == 1


def test_loftr_megadepth_scene_info_reader(tmp_path):
    P0, P1 = np.eye(4), np.eye(4)
    P1[:3, 3] = [1.0, 0, 0]
    K = np.array([[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]])
    pair_infos = np.empty(1, dtype=object)
    pair_infos[0] = ((0, 1), 0.4, np.zeros(0))
    np.savez(tmp_path / "s.npz", image_paths=np.array(["a.jpg", "b.jpg"], dtype=object),
             depth_paths=np.array(["", ""], dtype=object), intrinsics=np.stack([K, K]),
             poses=np.stack([P0, P1]), pair_infos=pair_infos)
    pr = pose.read_loftr_megadepth([str(tmp_path / "s.npz")])
    assert pr[0]["name0"] == "a.jpg" and pr[0]["name1"] == "b.jpg"
    np.testing.assert_allclose(pr[0]["T_0to1"][:3, 3], [1.0, 0, 0])


def test_poselib_option_recovers_known_motion():
    pytest.importorskip("poselib", reason="optional: pip install poselib")
    rng = np.random.default_rng(0)
    K, k0, k1, T = _scene(rng)
    k1 = k1 + rng.normal(0, 0.1, k1.shape)
    est = scoring.estimate_pose_poselib(k0, k1, K, K, threshold=1.0)
    assert scoring.pose_error(est, T) < 1.0
