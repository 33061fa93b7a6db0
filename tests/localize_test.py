"""Asymmetric localisation end to end on a rendered scene: a textured plane seen by
database cameras with known poses; query poses recovered within (0.25 m, 2 deg)."""

import os
import re

import cv2
import numpy as np
import pytest

from asymloc_jax import data
from asymloc_jax.deploy import localize as deploy_localize
from asymloc_jax.evaluation import localize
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


DB_SPECS = {f"db{i}": (x, y, 0.02 * i, -0.03 * i) for i, (x, y) in enumerate(
    [(-1.0, -0.3), (-0.3, 0.3), (0.4, -0.2), (1.0, 0.3)])}
Q_SPECS = {"q0": (-0.6, 0.0, 0.03, 0.05), "q1": (0.7, 0.1, -0.04, 0.02)}


@pytest.fixture(scope="module")
def scene():
    """The textured plane z = 0 seen from 4 database and 2 query cameras at z = -5."""
    tex = cv2.resize(data.to_gray(data.builtin_image("astronaut")), (1024, 1024))
    poses = {n: _camera(*s) for n, s in {**DB_SPECS, **Q_SPECS}.items()}
    imgs = {n: _render(tex, *poses[n], 10.0 / 1024) for n in poses}
    cams = {n: {"K": K, "width": 640, "height": 480} for n in poses}
    return poses, imgs, cams


@pytest.mark.parametrize("triangulation", ["pycolmap", "dlt"])
def test_rendered_plane_scene_localises_queries(scene, triangulation, tmp_path):
    require_xfeat_weights()
    import asymloc_jax

    poses, imgs, cams = scene
    db = list(DB_SPECS)
    db_pairs = [(a, b) for i, a in enumerate(db) for b in db[i + 1:]]
    x = asymloc_jax.load_extractor("xfeat")
    out = localize.run(x, x, {n: imgs[n] for n in db}, cams, poses, db_pairs,
                       {n: imgs[n] for n in Q_SPECS}, cams, {q: db for q in Q_SPECS},
                       q_poses={n: poses[n] for n in Q_SPECS}, max_keypoints=2048,
                       triangulation=triangulation, map_dir=str(tmp_path / "map"))
    assert out["num_points"] > 500
    assert out["recall"]["(0.25m,2.0deg)"] == 100.0, out["errors"]


def test_pycolmap_map_points_lie_on_the_rendered_plane(scene, tmp_path, capfd):
    """COLMAP's triangulation of teacher matches recovers the scene: the plane z = 0
    (the texture spans +-5 m), observations reproject within a pixel."""
    require_xfeat_weights()
    import asymloc_jax

    poses, imgs, cams = scene
    db = list(DB_SPECS)
    x = asymloc_jax.load_extractor("xfeat")
    feats = {n: x.extract(imgs[n], 2048) for n in db}
    pairs = [(a, b) for i, a in enumerate(db) for b in db[i + 1:]]
    m = deploy_localize.build_map_pycolmap(feats, cams, poses, pairs, str(tmp_path))
    glog = re.compile(r"^[IW]\d{8} ", re.M)  # COLMAP's INFO / WARNING lines
    assert not glog.search(capfd.readouterr().err)  # quiet by default
    deploy_localize.build_map_pycolmap(feats, cams, poses, pairs[:1], str(tmp_path / "v"),
                                colmap_log_level=0)
    assert glog.search(capfd.readouterr().err)  # and the level is honoured
    P = m["points"]
    assert len(P) > 500 and (tmp_path / "sfm" / "points3D.bin").exists()
    assert np.median(np.abs(P[:, 2])) < 0.05
    assert np.mean(np.abs(P[:, 2]) < 0.25) > 0.95
    assert np.mean(np.all(np.abs(P[:, :2]) < 5.0, axis=1)) > 0.99
    # every observation: the 3D point projects (package convention) onto its keypoint
    errs = []
    for (name, j), pid in m["obs"].items():
        R, t = poses[name]
        p = K @ (R @ P[pid] + t)
        errs.append(np.linalg.norm(p[:2] / p[2] - feats[name]["keypoints"][j]))
    assert np.median(errs) < 1.0 and np.max(errs) <= 4.0 + 1e-6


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
    (tmp_path / "scene").mkdir()
    for n, s in specs.items():
        R, t = _camera(*s)
        cv2.imwrite(str(tmp_path / "scene" / f"{n}.png"),
                    (_render(tex, R, t, 10 / 1024) * 255).astype(np.uint8))
        items[n] = {"name": f"scene/{n}.png", "K": K.tolist(), "width": 640,
                    "height": 480, "R": R.tolist(), "t": t.tolist()}
    man = {"db": [items[n] for n in ("db0", "db1", "db2")], "queries": [items["q0"]]}
    (tmp_path / "m.json").write_text(json.dumps(man))
    out, poses = tmp_path / "r.json", tmp_path / "poses.txt"
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    r = subprocess.run([sys.executable, "-m", "asymloc_jax.evaluate", "localize", "--query",
                        "xfeat", "--db", "xfeat", "--data", str(tmp_path), "--manifest",
                        str(tmp_path / "m.json"), "--out", str(out), "--poses-out",
                        str(poses), "--max-keypoints", "2048"], check=True,
                       capture_output=True, text=True, env={**os.environ, "TMPDIR": str(tmp)})
    res = json.load(open(out))
    assert res["recall"]["(0.25m,2.0deg)"] == 100.0
    s = res["summary"]
    assert s["queries"] == 1 and s["localized"] == 1 and s["median_position_m"] < 0.25
    assert set(res["errors"]["scene/q0.png"]) == {"position_m", "rotation_deg"}
    # the printed table: recall and the medians
    assert "recall (0.25m,2.0deg) %" in r.stdout and "median position" in r.stdout
    line = open(poses).read().split()
    assert line[0] == "scene/q0.png" and len(line) == 8  # the full name, not the stem
    assert not [p for p in os.listdir(tmp) if p.startswith("asymloc_map_")]  # removed


def test_database_poses_from_an_existing_colmap_model(tmp_path):
    import pycolmap

    rec = pycolmap.synthesize_dataset(pycolmap.SyntheticDatasetOptions())
    rec.write(str(tmp_path))
    cams, poses = deploy_localize.load_colmap_model(str(tmp_path))
    assert len(cams) == rec.num_images()
    im = next(iter(rec.images.values()))
    T = im.cam_from_world()
    np.testing.assert_allclose(poses[im.name][0], T.rotation.matrix())
    cam = rec.cameras[im.camera_id]
    Kc = np.array(cam.calibration_matrix())
    np.testing.assert_allclose(cams[im.name]["K"][:2, 2], Kc[:2, 2] - 0.5)  # pixel centres
    np.testing.assert_allclose(poses[im.name][1], T.translation)


def test_localize_cli_against_an_existing_colmap_model(tmp_path):
    """Database cameras and poses from a COLMAP model written by pycolmap (text format,
    COLMAP's own pixel convention), queries from a manifest without 'db' entries."""
    require_xfeat_weights()
    import json
    import subprocess
    import sys

    import pycolmap

    tex = cv2.resize(data.to_gray(data.builtin_image("astronaut")), (1024, 1024))
    specs = {"db0.png": (-0.8, 0.0, 0.0, 0.0), "db1.png": (0.0, 0.2, 0.02, 0.0),
             "db2.png": (0.8, -0.1, 0.0, -0.03), "q0.png": (0.4, 0.05, 0.01, 0.02)}
    rec = pycolmap.Reconstruction()
    for i, (n, s) in enumerate(specs.items(), start=1):
        R, t = _camera(*s)
        cv2.imwrite(str(tmp_path / n), (_render(tex, R, t, 10 / 1024) * 255).astype(np.uint8))
        if n.startswith("q"):
            q = {"name": n, "K": K.tolist(), "width": 640, "height": 480, "R": R.tolist(),
                 "t": t.tolist()}
            continue
        cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, camera_id=i,
                              params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=n, camera_id=i, image_id=i),
            pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    model = tmp_path / "model"
    model.mkdir()
    rec.write_text(str(model))
    (tmp_path / "m.json").write_text(json.dumps({"queries": [q]}))
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "asymloc_jax.evaluate", "localize", "--query",
                        "xfeat", "--db", "xfeat", "--data", str(tmp_path), "--manifest",
                        str(tmp_path / "m.json"), "--colmap-model", str(model), "--out",
                        str(out), "--map-dir", str(tmp_path / "map"), "--max-keypoints",
                        "2048"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.load(open(out))
    assert res["num_points"] > 300
    assert res["recall"]["(0.25m,2.0deg)"] == 100.0
    assert (tmp_path / "map" / "database.db").exists()


def test_localize_refuses_what_it_cannot_honour_and_bad_manifests(tmp_path, capsys):
    """--resize is not a localize option (refused, exit 2); a manifest with a missing
    key, a malformed matrix or an image that does not exist is refused naming it,
    before any model loads."""
    import json

    from asymloc_jax import cli
    from asymloc_jax import evaluate

    with pytest.raises(SystemExit) as e:
        evaluate.main(["localize", "--data", str(tmp_path), "--manifest", "m.json",
                       "--resize", "none"])
    assert e.value.code == 2
    assert "unrecognized arguments: --resize none" in capsys.readouterr().err
    item = {"name": "a.png", "K": K.tolist(), "width": 640, "height": 480,
            "R": np.eye(3).tolist(), "t": [0, 0, 0]}
    cases = [({"db": [item]}, "needs a non-empty \"queries\" list"),
             ({"db": [{**item, "K": [[1, 0], [0, 1]]}], "queries": [item]},
              "db[0] (a.png) 'K' must be (3, 3)"),
             ({"db": [{k: v for k, v in item.items() if k != "R"}], "queries": [item]},
              "db[0] (a.png) has no 'R'"),
             ({"db": [item], "queries": [item], "retrieval": {"a.png": ["zz.png"]}},
              "names unknown database images"),
             ({"db": [item], "queries": [item]}, "a.png of the manifest does not exist")]
    for i, (man, msg) in enumerate(cases):
        p = tmp_path / f"m{i}.json"
        p.write_text(json.dumps(man))
        rc = cli.run(evaluate.main, ["localize", "--data", str(tmp_path), "--manifest",
                                     str(p)])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err, err
        assert str(p) in err or str(tmp_path / "a.png") in err
        assert len(err.strip().splitlines()) == 1


def test_the_documented_manifest_example_loads():
    """docs/evaluation.md's manifest example is a valid manifest (its images aside)."""
    import json

    doc = open(os.path.join(os.path.dirname(__file__), "..", "docs", "evaluation.md")).read()
    block = doc.split("```json", 1)[1].split("```", 1)[0]
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(json.loads(block), f)
    db_cams, db_poses, pairs, q_cams, retrieval, q_poses = localize.load_manifest(f.name)
    os.remove(f.name)
    assert list(db_cams) == ["scene/0000.jpg", "scene/0001.jpg"] and list(q_cams) == ["scene/0005.jpg"]
    assert q_poses["scene/0005.jpg"][1].tolist() == [1.6, 0, 0.2]
