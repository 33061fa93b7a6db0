"""Asymmetric localisation against a teacher-built map: the map, the query's pose.

1. Map (`build_map_pycolmap`, as hloc's triangulation, or `build_map`): teacher
   features on database images with known poses (cam_from_world R, t) and pinhole
   intrinsics (from a manifest or an existing COLMAP model, `load_colmap_model`);
   teacher-teacher MNN for the given database pairs; then COLMAP's triangulator through
   pycolmap, or a NumPy/OpenCV path: each match triangulated from the two known cameras
   (DLT), kept when it lies in front of both with reprojection error <= `max_reproj`
   px, matches sharing a keypoint merged into tracks (union-find), a track's point the
   mean of its triangulations.
2. Query (`localize_query`): student features, MNN to the features of each retrieved
   database image, 2D-3D correspondences through the map's tracks, then
   `pycolmap.estimate_and_refine_absolute_pose` (RANSAC max error 12 px, as hloc).
   Keypoints get +0.5 at the hand-off (COLMAP puts the top-left pixel centre at 0.5).
3. `write_poses`: hloc's results format.

Camera dicts: {"K": [3, 3] (package convention), "width", "height"}; poses: (R, t) with
x_cam = R x_world + t. The evaluation protocol around it: evaluation/localize.py.
"""

from __future__ import annotations

import os

import numpy as np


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


def quaternion(R):
    """Rotation matrix -> unit quaternion (w, x, y, z)."""
    q = np.empty(4)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q[:] = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return q / np.linalg.norm(q)


def write_poses(path, poses):
    """hloc / visuallocalization.net results: `name qw qx qy qz tx ty tz` per line, the
    name in full as the manifest gives it (scene/0001.jpg: two scenes' 0001.jpg stay
    apart)."""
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
