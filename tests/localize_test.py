"""Asymmetric localisation end to end on a rendered scene: a textured plane seen by
database cameras with known poses; query poses recovered within (0.25 m, 2 deg)."""

import cv2
import numpy as np

from asymloc_jax import data, localize
from conftest import require_xfeat_weights

K = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])


def _camera(cx, cy, rx, ry):
    R = cv2.Rodrigues(np.array([rx, ry, 0.0]))[0]
    c = np.array([cx, cy, -5.0])
    return R, -R @ c


def _render(tex, R, t, scale):
    h, w = tex.shape
    S = np.array([[scale, 0, -w / 2 * scale], [0, scale, -h / 2 * scale], [0, 0, 1]])
    H = K @ np.c_[R[:, 0], R[:, 1], t] @ S
    return cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR)


def test_rendered_plane_scene_localises_queries():
    require_xfeat_weights()
    import asymloc_jax

    tex = cv2.resize(data.to_gray(data.builtin_image("astronaut")), (1024, 1024))
    scale = 10.0 / 1024
    db_specs = {f"db{i}": (x, y, 0.02 * i, -0.03 * i) for i, (x, y) in enumerate(
        [(-1.0, -0.3), (-0.3, 0.3), (0.4, -0.2), (1.0, 0.3)])}
    q_specs = {"q0": (-0.6, 0.0, 0.03, 0.05), "q1": (0.7, 0.1, -0.04, 0.02)}
    poses = {n: _camera(*s) for n, s in {**db_specs, **q_specs}.items()}
    imgs = {n: _render(tex, *poses[n], scale) for n in poses}
    cams = {n: {"K": K, "width": 640, "height": 480} for n in poses}
    db = list(db_specs)
    db_pairs = [(a, b) for i, a in enumerate(db) for b in db[i + 1:]]
    x = asymloc_jax.load_extractor("xfeat")
    out = localize.run(x, x, {n: imgs[n] for n in db}, cams, poses, db_pairs,
                       {n: imgs[n] for n in q_specs}, cams, {q: db for q in q_specs},
                       q_poses={n: poses[n] for n in q_specs}, max_keypoints=2048)
    assert out["num_points"] > 500
    assert out["recall"]["(0.25m,2.0deg)"] == 100.0, out["errors"]


def test_pose_error_and_recall_hand_cases():
    R = np.eye(3)
    assert localize.pose_error((R, np.array([0, 0, 1.0])), (R, np.zeros(3)))[0] == 1.0
    assert localize.pose_error(None, (R, np.zeros(3)))[0] == np.inf
    r = localize.recall([(0.1, 1.0), (0.4, 4.0), (np.inf, np.inf), (3.0, 9.0)])
    assert r == {"(0.25m,2.0deg)": 25.0, "(0.5m,5.0deg)": 50.0, "(5.0m,10.0deg)": 75.0}


def test_localize_cli_with_manifest(tmp_path):
    require_xfeat_weights()
    import json
    import subprocess
    import sys

    tex = cv2.resize(data.to_gray(data.builtin_image("astronaut")), (1024, 1024))
    specs = {"db0": (-0.8, 0.0, 0.0, 0.0), "db1": (0.0, 0.2, 0.02, 0.0),
             "db2": (0.8, -0.1, 0.0, -0.03), "q0": (0.4, 0.05, 0.01, 0.02)}
    items = {}
    for n, s in specs.items():
        R, t = _camera(*s)
        cv2.imwrite(str(tmp_path / f"{n}.png"), (_render(tex, R, t, 10 / 1024) * 255)
                    .astype(np.uint8))
        items[n] = {"name": f"{n}.png", "K": K.tolist(), "width": 640, "height": 480,
                    "R": R.tolist(), "t": t.tolist()}
    man = {"db": [items[n] for n in ("db0", "db1", "db2")], "queries": [items["q0"]]}
    (tmp_path / "m.json").write_text(json.dumps(man))
    out, poses = tmp_path / "r.json", tmp_path / "poses.txt"
    subprocess.run([sys.executable, "-m", "asymloc_jax.evaluate", "localize", "--query",
                    "xfeat", "--db", "xfeat", "--data", str(tmp_path), "--manifest",
                    str(tmp_path / "m.json"), "--out", str(out), "--poses-out", str(poses),
                    "--max-keypoints", "2048"], check=True, capture_output=True)
    r = json.load(open(out))
    assert r["recall"]["(0.25m,2.0deg)"] == 100.0
    line = open(poses).read().split()
    assert line[0] == "q0.png" and len(line) == 8


def test_database_poses_from_an_existing_colmap_model(tmp_path):
    import pycolmap

    rec = pycolmap.synthesize_dataset(pycolmap.SyntheticDatasetOptions())
    rec.write(str(tmp_path))
    cams, poses = localize.load_colmap_model(str(tmp_path))
    assert len(cams) == rec.num_images()
    im = next(iter(rec.images.values()))
    T = im.cam_from_world()
    np.testing.assert_allclose(poses[im.name][0], T.rotation.matrix())
    cam = rec.cameras[im.camera_id]
    Kc = np.array(cam.calibration_matrix())
    np.testing.assert_allclose(cams[im.name]["K"][:2, 2], Kc[:2, 2] - 0.5)  # pixel centres
    np.testing.assert_allclose(poses[im.name][1], T.translation)
