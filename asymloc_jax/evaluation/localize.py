"""Asymmetric visual localisation: a teacher-built map, student queries, pycolmap PnP.

1. Map: teacher features on database images with known poses (cam_from_world R, t) and
   pinhole intrinsics (from a manifest or an existing COLMAP model); teacher-teacher MNN
   for the given database pairs; then either COLMAP's triangulator through pycolmap
   (`build_map_pycolmap`, the default, as hloc's triangulation) or a NumPy/OpenCV path
   (`build_map`): each match triangulated from the two known cameras (DLT), kept when it
   lies in front of both with reprojection error <= `max_reproj` px, matches sharing a
   keypoint merged into tracks (union-find), a track's point the mean of its
   triangulations.
2. Queries: student features, MNN to the features of each retrieved database image,
   2D-3D correspondences through the map's tracks, then
   `pycolmap.estimate_and_refine_absolute_pose` (RANSAC max error 12 px, as hloc).
   Keypoints get +0.5 at the hand-off (COLMAP puts the top-left pixel centre at 0.5).
3. Metrics: percentage of queries within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg).

Camera dicts: {"K": [3, 3] (package convention), "width", "height"}; poses: (R, t) with
x_cam = R x_world + t.
"""

from __future__ import annotations

import os

import numpy as np

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def _projection(K, R, t):
    return K @ np.concatenate([R, t[:, None]], 1)


def _reproj(P, X):
    p = np.c_[X, np.ones(len(X))] @ P.T
    return p[:, :2] / p[:, 2:], p[:, 2]


class _UnionFind:
    def __init__(self):
        self.parent = {}

    def find(self, a):
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a, b):
        self.parent[self.find(a)] = self.find(b)


def build_map(db_feats, db_cams, db_poses, db_pairs, *, max_reproj=4.0):
    """Returns {"points": [P, 3], "obs": {(image, keypoint): point index}}."""
    import cv2

    from asymloc_jax import matching

    uf, tri = _UnionFind(), {}
    for a, b in db_pairs:
        fa, fb = db_feats[a], db_feats[b]
        pr = matching.match_mnn_numpy(fa["descriptors"], fb["descriptors"])
        if len(pr) == 0:
            continue
        Pa = _projection(db_cams[a]["K"], *db_poses[a])
        Pb = _projection(db_cams[b]["K"], *db_poses[b])
        ka, kb = fa["keypoints"][pr[:, 0]].astype(np.float64), fb["keypoints"][pr[:, 1]]
        Xh = cv2.triangulatePoints(Pa, Pb, ka.T, kb.T.astype(np.float64))
        X = (Xh[:3] / Xh[3]).T
        pa, za = _reproj(Pa, X)
        pb, zb = _reproj(Pb, X)
        ok = ((za > 0) & (zb > 0) & (np.linalg.norm(pa - ka, axis=1) <= max_reproj)
              & (np.linalg.norm(pb - kb, axis=1) <= max_reproj))
        for (i, j), x in zip(pr[ok], X[ok]):
            na, nb = (a, int(i)), (b, int(j))
            uf.union(na, nb)
            tri.setdefault(na, []).append(x)
            tri.setdefault(nb, []).append(x)
    tracks = {}
    for node in tri:
        tracks.setdefault(uf.find(node), []).append(node)
    points, obs = [], {}
    for nodes in tracks.values():
        images = [n[0] for n in nodes]
        if len(images) != len(set(images)):  # inconsistent track: one image twice
            continue
        idx = len(points)
        points.append(np.mean(np.concatenate([np.array(tri[n]) for n in nodes]), axis=0))
        for n in nodes:
            obs[n] = idx
    return {"points": np.array(points).reshape(-1, 3), "obs": obs}


def _colmap_camera(cam):
    """Our camera dict -> a pycolmap PINHOLE camera (principal point +0.5 for COLMAP)."""
    import pycolmap

    K = np.asarray(cam["K"], np.float64)
    return pycolmap.Camera(model="PINHOLE", width=int(cam["width"]),
                           height=int(cam["height"]),
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])


def build_map_pycolmap(db_feats, db_cams, db_poses, db_pairs, workdir, *,
                       max_reproj=4.0, colmap_log_level=2):
    """The map through COLMAP's triangulator (pycolmap.triangulate_points), as hloc's
    triangulation does: a COLMAP database with the teacher keypoints (+0.5), the
    teacher-teacher MNN matches as CALIBRATED two-view geometries (an UNDEFINED config
    would be skipped and give 0 points: docs/ecosystem.md), and a reconstruction holding
    the known poses; COLMAP triangulates, merges tracks and filters (max reprojection
    error `max_reproj` px). Returns the same {"points", "obs"} as build_map, plus the
    pycolmap Reconstruction under "reconstruction" (also written to workdir/sfm).
    colmap_log_level: COLMAP's glog minloglevel while it runs (0 INFO, 1 WARNING,
    2 ERROR: the default keeps its per-image INFO/WARNING lines out of CLI output).
    """
    import os

    import pycolmap

    from asymloc_jax import matching

    os.makedirs(workdir, exist_ok=True)
    db_path = os.path.join(workdir, "database.db")
    if os.path.exists(db_path):
        os.remove(db_path)
    names = sorted(db_feats)
    ids = {n: i + 1 for i, n in enumerate(names)}
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        for n in names:
            cam = _colmap_camera(db_cams[n])
            cam.camera_id = ids[n]
            rec.add_camera_with_trivial_rig(cam)
            kp = np.asarray(db_feats[n]["keypoints"], np.float64) + 0.5
            img = pycolmap.Image(name=n, keypoints=kp, camera_id=ids[n], image_id=ids[n])
            R, t = db_poses[n]
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)),
                                    np.asarray(t, np.float64))
            rec.add_image_with_trivial_frame(img, pose)
            db.write_camera(cam, use_camera_id=True)
            db.write_rig(rec.rig(ids[n]), use_rig_id=True)
            db.write_frame(rec.frame(ids[n]), use_frame_id=True)
            db.write_image(rec.image(ids[n]), use_image_id=True)
            db.write_keypoints(ids[n], kp.astype(np.float32))
        for a, b in db_pairs:
            pr = matching.match_mnn_numpy(db_feats[a]["descriptors"],
                                          db_feats[b]["descriptors"]).astype(np.uint32)
            if ids[a] > ids[b]:  # COLMAP stores a pair with the smaller id first
                a, b, pr = b, a, pr[:, ::-1].copy()
            db.write_matches(ids[a], ids[b], pr)
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.inlier_matches = pr
            db.write_two_view_geometry(ids[a], ids[b], tvg)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.triangulation.ignore_two_view_tracks = False
    opts.mapper.filter_max_reproj_error = max_reproj
    out_dir = os.path.join(workdir, "sfm")
    os.makedirs(out_dir, exist_ok=True)
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = colmap_log_level
    try:
        rec = pycolmap.triangulate_points(rec, db_path, workdir, out_dir, options=opts)
    finally:
        pycolmap.logging.minloglevel = before
    points, obs = [], {}
    for pid, p3 in rec.points3D.items():
        idx = len(points)
        points.append(np.asarray(p3.xyz, np.float64))
        for el in p3.track.elements:
            obs[(rec.image(el.image_id).name, int(el.point2D_idx))] = idx
    return {"points": np.array(points).reshape(-1, 3), "obs": obs, "reconstruction": rec}


def localize_query(q_feats, q_cam, retrieved, db_feats, the_map, *, max_error=12.0):
    """(R, t) cam_from_world of the query, or None."""
    import pycolmap

    from asymloc_jax import matching

    p2d, p3d, seen = [], [], set()
    for name in retrieved:
        pr = matching.match_mnn_numpy(q_feats["descriptors"], db_feats[name]["descriptors"])
        for i, j in pr:
            pid = the_map["obs"].get((name, int(j)))
            if pid is not None and (int(i), pid) not in seen:
                seen.add((int(i), pid))
                p2d.append(q_feats["keypoints"][i])
                p3d.append(the_map["points"][pid])
    if len(p2d) < 4:
        return None
    cam = _colmap_camera(q_cam)
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = max_error
    res = pycolmap.estimate_and_refine_absolute_pose(
        np.asarray(p2d, np.float64) + 0.5, np.asarray(p3d, np.float64), cam, opts)
    if res is None:
        return None
    T = res["cam_from_world"]
    return np.asarray(T.rotation.matrix()), np.asarray(T.translation)


def pose_error(est, gt):
    """(position error m, orientation error deg) between cam_from_world poses."""
    if est is None:
        return np.inf, np.inf
    (R, t), (Rg, tg) = est, gt
    c, cg = -R.T @ t, -Rg.T @ tg
    cos = np.clip((np.trace(R.T @ Rg) - 1) / 2, -1, 1)
    return float(np.linalg.norm(c - cg)), float(np.degrees(np.arccos(cos)))


def recall(errors):
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    return {f"({m}m,{d}deg)": float(100 * np.mean((e[:, 0] <= m) & (e[:, 1] <= d)))
            for m, d in THRESHOLDS}


def error_summary(errors):
    """[(position m, rotation deg)] per query -> {"queries", "localized" (a pose was
    estimated), "median_position_m", "median_rotation_deg"} over all queries (a query
    without a pose counts as an infinite error, so the medians are inf when half or
    more failed)."""
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    med = np.median(e, axis=0) if len(e) else np.array([np.inf, np.inf])
    return {"queries": int(len(e)), "localized": int(np.sum(np.isfinite(e[:, 0]))),
            "median_position_m": float(med[0]), "median_rotation_deg": float(med[1])}


def results_table(res):
    """Markdown: recall at each threshold and the median errors (res: run()'s output)."""
    s = res.get("summary")
    lines = ["| queries | localized | map points | " + " | ".join(
        f"recall {k} %" for k in res.get("recall", {})) + " | median position | "
        "median rotation |", "|---" * (5 + len(res.get("recall", {}))) + "|"]
    if s is None:
        lines.append(f"| {len(res['poses'])} | "
                     f"{sum(v is not None for v in res['poses'].values())} | "
                     f"{res['num_points']} | no ground-truth query poses: no recall | - |")
        return "\n".join(lines[:1] + ["|---|---|---|---|"] + lines[2:])
    lines.append(f"| {s['queries']} | {s['localized']} | {res['num_points']} | " + " | ".join(
        f"{v:.1f}" for v in res["recall"].values()) +
        f" | {100 * s['median_position_m']:.1f} cm | {s['median_rotation_deg']:.2f} deg |")
    return "\n".join(lines)


def run(teacher, student, db_images, db_cams, db_poses, db_pairs, queries, q_cams,
        retrieval, q_poses=None, max_keypoints=4096, triangulation="pycolmap",
        map_dir=None):
    """End to end. Dicts keyed by image name; retrieval: {query: [db names]}.

    triangulation: "pycolmap" (COLMAP's triangulator, build_map_pycolmap; its database
    and model go to map_dir, or to a temporary folder that is removed afterwards) or
    "dlt" (build_map). Returns {"num_points", "poses": {query: (R, t) or None}} and,
    with q_poses, "errors" {query: (position m, rotation deg)}, "recall" and "summary"
    (error_summary).
    """
    import tempfile

    from tqdm import tqdm

    db_feats = {n: teacher.extract(img, max_keypoints)
                for n, img in tqdm(db_images.items(), desc="map features", unit="img")}
    if triangulation == "pycolmap":
        if map_dir is not None:
            the_map = build_map_pycolmap(db_feats, db_cams, db_poses, db_pairs, map_dir)
        else:
            with tempfile.TemporaryDirectory(prefix="asymloc_map_") as tmp:
                the_map = build_map_pycolmap(db_feats, db_cams, db_poses, db_pairs, tmp)
    elif triangulation == "dlt":
        the_map = build_map(db_feats, db_cams, db_poses, db_pairs)
    else:
        raise ValueError(f"unknown triangulation {triangulation!r} (pycolmap or dlt)")
    out = {"num_points": len(the_map["points"]), "poses": {}}
    errs = {}
    for n, img in tqdm(queries.items(), desc="queries", unit="img"):
        est = localize_query(student.extract(img, max_keypoints), q_cams[n], retrieval[n],
                             db_feats, the_map)
        out["poses"][n] = est
        if q_poses is not None and n in q_poses:
            errs[n] = pose_error(est, q_poses[n])
    if q_poses is not None:
        out["recall"] = recall(list(errs.values()))
        out["errors"] = errs
        out["summary"] = error_summary(list(errs.values()))
    return out


def load_manifest(path, colmap_model=None):
    """JSON manifest (docs/evaluation.md has an example): {"db": [{"name", "K", "width",
    "height", "R", "t"}], "queries": [{"name", "K", "width", "height", optional "R",
    "t"}], "db_pairs": [[a, b], ...], "retrieval": {query: [db names]}} (db_pairs
    default: all db pairs; retrieval default: every db image for every query). K is
    3x3 in the package's pixel-centre convention, (R, t) cam_from_world (x_cam = R
    x_world + t, t in metres). Names are paths below the image root (--data).

    With colmap_model (a COLMAP model folder) the database cameras and poses come from
    the model (load_colmap_model) and the manifest's "db" may be left out. A missing
    file, bad JSON, a missing key or a malformed matrix is refused naming the manifest
    and the entry.
    """
    import json

    from asymloc_jax.cli import BadInput

    try:
        with open(path) as f:
            m = json.load(f)
    except FileNotFoundError:
        raise BadInput(f"manifest {path} does not exist") from None
    except (OSError, ValueError) as e:
        raise BadInput(f"manifest {path}: not readable JSON ({e})") from None
    if not isinstance(m, dict) or not isinstance(m.get("queries"), list) or not m["queries"]:
        raise BadInput(f"manifest {path}: needs a non-empty \"queries\" list")

    def matrix(d, key, shape, where):
        try:
            a = np.array(d[key], float)
        except KeyError:
            raise BadInput(f"manifest {path}: {where} has no {key!r}") from None
        except (TypeError, ValueError):
            raise BadInput(f"manifest {path}: {where} {key!r} is not numeric") from None
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise BadInput(f"manifest {path}: {where} {key!r} must be {shape} finite "
                           f"numbers, got shape {a.shape}")
        return a

    def entries(items, section, need_pose):
        cams_, poses_ = {}, {}
        for i, d in enumerate(items):
            where = f"{section}[{i}]"
            if not isinstance(d, dict) or "name" not in d:
                raise BadInput(f"manifest {path}: {where} has no \"name\"")
            where = f"{section}[{i}] ({d['name']})"
            for key in ("width", "height"):
                if not isinstance(d.get(key), int) or d[key] < 1:
                    raise BadInput(f"manifest {path}: {where} needs a positive integer "
                                   f"{key!r}")
            cams_[d["name"]] = {"K": matrix(d, "K", (3, 3), where), "width": d["width"],
                                "height": d["height"]}
            if need_pose or "R" in d or "t" in d:
                poses_[d["name"]] = (matrix(d, "R", (3, 3), where),
                                     matrix(d, "t", (3,), where))
        return cams_, poses_

    if colmap_model is not None:
        db_cams, db_poses = load_colmap_model(colmap_model)
    elif not isinstance(m.get("db"), list) or not m["db"]:
        raise BadInput(f"manifest {path}: no \"db\" entries (or pass a COLMAP model)")
    else:
        db_cams, db_poses = entries(m["db"], "db", True)
    q_cams, q_poses = entries(m["queries"], "queries", False)
    names = sorted(db_cams)
    pairs = m.get("db_pairs") or [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    for i, pr in enumerate(pairs):
        if len(pr) != 2 or any(n not in db_cams for n in pr):
            raise BadInput(f"manifest {path}: db_pairs[{i}] {pr!r} does not name two "
                           "database images")
    retrieval = m.get("retrieval") or {n: names for n in q_cams}
    for q in q_cams:
        bad = [n for n in retrieval.get(q, []) if n not in db_cams]
        if q not in retrieval or bad:
            raise BadInput(f"manifest {path}: retrieval for query {q!r} "
                           + (f"names unknown database images {bad[:3]}" if bad
                              else "is missing"))
    return db_cams, db_poses, pairs, q_cams, retrieval, q_poses or None


def check_images(root, manifest):
    """Refuses (naming it) a database or query image of a loaded manifest that is not
    a file below `root`, before any model runs."""
    from asymloc_jax.cli import BadInput

    db_cams, _, _, q_cams, _, _ = manifest
    for n in list(db_cams) + list(q_cams):
        p = os.path.join(root, n)
        if not os.path.isfile(p):
            raise BadInput(f"image {p} of the manifest does not exist")


def write_poses(path, poses):
    """hloc / visuallocalization.net results: `name qw qx qy qz tx ty tz` per line, the
    name in full as the manifest gives it (scene/0001.jpg: two scenes' 0001.jpg stay
    apart)."""
    from asymloc_jax.evaluation.imc import quaternion

    with open(path, "w") as f:
        for n, est in poses.items():
            if est is None:
                continue
            R, t = est
            q = quaternion(R)
            f.write(" ".join([n] + [f"{v:.9f}" for v in (*q, *t)]) + "\n")


def load_colmap_model(path_or_reconstruction):
    """Database cameras and poses from an existing COLMAP model (folder or
    pycolmap.Reconstruction); the map is then re-triangulated with teacher features, as
    hloc does for a reference SfM model. Returns (db_cams, db_poses) keyed by image name.

    Only pinhole-like intrinsics are used (calibration matrix; distortion is ignored).
    """
    import pycolmap

    rec = path_or_reconstruction
    if not isinstance(rec, pycolmap.Reconstruction):
        rec = pycolmap.Reconstruction(str(rec))
    cams, poses = {}, {}
    for im in rec.images.values():
        T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cam = rec.cameras[im.camera_id]
        K = np.array(cam.calibration_matrix(), float)
        K[0, 2] -= 0.5  # COLMAP: top-left pixel centre at (0.5, 0.5); ours at (0, 0)
        K[1, 2] -= 0.5
        cams[im.name] = {"K": K, "width": cam.width, "height": cam.height}
        poses[im.name] = (np.array(T.rotation.matrix(), float), np.array(T.translation, float))
    return cams, poses
