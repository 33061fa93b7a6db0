"""Relative-pose evaluation (ScanNet-1500 / MegaDepth-1500 / YFCC protocols,
docs/evaluation.md 4 and 7): pair-file parsers, OpenCV essential-matrix estimation,
pose errors and AUC at 5/10/20 degrees.

Conventions: T_0to1 maps camera-0 coordinates to camera-1 coordinates; keypoints are
pixels of the (resized) images with the pixel-centre convention, K scaled to the resize.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from asymloc_jax.evaluation import metrics


# ----------------------------------------------------------------------------- pair files
def read_superglue_pairs(path):
    """SuperGlue 38-field text: name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16) per line."""
    pairs = []
    for i, line in enumerate(open(path)):
        f = line.split()
        if not f:
            continue
        if len(f) != 38:
            raise ValueError(f"{path}:{i + 1}: expected 38 fields, got {len(f)}")
        v = np.array(f[4:], np.float64)
        pairs.append({"name0": f[0], "name1": f[1], "rot0": int(f[2]), "rot1": int(f[3]),
                      "K0": v[:9].reshape(3, 3), "K1": v[9:18].reshape(3, 3),
                      "T_0to1": v[18:].reshape(4, 4)})
    return pairs


def read_loftr_scannet(test_npz, intrinsics_npz):
    """LoFTR's ScanNet-1500 test.npz + intrinsics.npz (K for 640x480)."""
    t = np.load(test_npz, allow_pickle=True)
    K = np.load(intrinsics_npz, allow_pickle=True)
    pairs = []
    for name, rel in zip(t["name"], t["rel_pose"]):
        scene = f"scene{int(name[0]):04d}_{int(name[1]):02d}"
        T = np.eye(4)
        T[:3] = np.asarray(rel, np.float64).reshape(3, 4)
        pairs.append({"name0": f"{scene}/color/{int(name[2])}.jpg",
                      "name1": f"{scene}/color/{int(name[3])}.jpg", "rot0": 0, "rot1": 0,
                      "K0": K[scene], "K1": K[scene], "T_0to1": T, "K_size": (640, 480)})
    return pairs


def read_loftr_megadepth(paths):
    """LoFTR MegaDepth-1500 scene_info npz files (poses world->camera, K original res)."""
    out = []
    for path in paths:
        d = np.load(path, allow_pickle=True)
        for info in d["pair_infos"]:
            (i, j) = info[0]
            T = d["poses"][j] @ np.linalg.inv(d["poses"][i])
            out.append({"name0": str(d["image_paths"][i]), "name1": str(d["image_paths"][j]),
                        "rot0": 0, "rot1": 0, "K0": np.asarray(d["intrinsics"][i], float),
                        "K1": np.asarray(d["intrinsics"][j], float), "T_0to1": T})
    return out


def read_xfeat_megadepth(path):
    """XFeat's megadepth_1500.json (K at original resolution)."""
    out = []
    for d in json.load(open(path)):
        out.append({"name0": d["pair_names"][0], "name1": d["pair_names"][1], "rot0": 0,
                    "rot1": 0, "K0": np.array(d["K0"]), "K1": np.array(d["K1"]),
                    "T_0to1": np.array(d["T_0to1"])})
    return out


def scale_intrinsics(K, sx, sy):
    """K' for an image resized by (sx, sy) (pixel-centre convention)."""
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return S @ K


# ----------------------------------------------------------------------------- estimation
def estimate_pose(kpts0, kpts1, K0, K1, threshold=0.5, conf=0.99999):
    """(R [3, 3], t [3] unit, inliers [n] bool) or None (fewer than 5 matches / failure)."""
    if len(kpts0) < 5:
        return None
    f_mean = np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    norm_thresh = threshold / f_mean
    n0 = (kpts0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    n1 = (kpts1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=norm_thresh, prob=conf,
                                       method=cv2.RANSAC)
    except cv2.error:  # degenerate input (e.g. no motion): a failed pair, never a crash
        return None
    if E is None:
        return None
    best, ret = 0, None
    for Ek in np.split(E, len(E) // 3):
        n, R, t, m = cv2.recoverPose(Ek, n0, n1, np.eye(3), 1e9, mask=mask.copy())
        if n > best:
            best, ret = n, (R, t[:, 0], m.ravel() > 0)
    return ret


def estimate_pose_poselib(kpts0, kpts1, K0, K1, threshold=1.0):
    """PoseLib LO-RANSAC alternative (pixel-space epipolar threshold), as XFeat and
    glue-factory use for MegaDepth-1500. Same return as `estimate_pose`."""
    import poselib

    if len(kpts0) < 5:
        return None

    def cam(K):
        return {"model": "PINHOLE", "width": int(2 * K[0, 2] + 1), "height":
                int(2 * K[1, 2] + 1), "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}

    pose_, info = poselib.estimate_relative_pose(
        kpts0, kpts1, cam(K0), cam(K1),
        {"max_epipolar_error": threshold, "success_prob": 0.99999, "min_iterations": 20,
         "max_iterations": 1000}, {})
    if not info.get("num_inliers"):
        return None
    return np.asarray(pose_.R), np.asarray(pose_.t), np.asarray(info["inliers"], bool)


def angle_error_rotation(R, R_gt):
    cos = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def angle_error_translation(t, t_gt):
    n = np.linalg.norm(t) * np.linalg.norm(t_gt)
    if n < 1e-12:
        return float("inf")
    e = float(np.degrees(np.arccos(np.clip(np.dot(t, t_gt) / n, -1.0, 1.0))))
    return min(e, 180.0 - e)  # the sign of t from E is ambiguous


def pose_error(est, T_0to1):
    """max(rotation error, translation angle error) in degrees; inf on failure."""
    if est is None:
        return float("inf")
    R, t, _ = est
    return max(angle_error_rotation(R, T_0to1[:3, :3]),
               angle_error_translation(t, T_0to1[:3, 3]))


def pose_summary(errors, thresholds=(5, 10, 20)):
    auc = metrics.error_auc(errors, thresholds)
    return {**{f"auc@{t}": v for t, v in auc.items()}, "num_pairs": len(errors),
            "failures": int(np.sum(~np.isfinite(errors)))}


def evaluate_pairs(query, db, pairs, image_root, *, resize=(640, 480), threshold=0.5,
                   max_keypoints=4096, progress=True, estimator="opencv"):
    """image 0 -> db model (map), image 1 -> query model. Returns summary + per pair, and
    the pairs that failed (e.g. an image that cannot be decoded) under "failures"; a
    missing image is refused before any pair is matched."""
    from tqdm import tqdm

    from asymloc_jax import data, matching

    missing = sorted({n for p in pairs for n in (p["name0"], p["name1"])
                      if not os.path.isfile(os.path.join(image_root, n))})
    if missing:  # every image is checked before the first pair is matched
        raise FileNotFoundError(
            f"{len(missing)} image(s) of the pairs are missing below {image_root}: "
            f"{', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}")
    errs, recs, failures = [], [], []
    for p in tqdm(pairs, desc="pose pairs", disable=not progress):
        feats, Ks = [], []
        try:
            for name, K, model in ((p["name0"], p["K0"], db), (p["name1"], p["K1"], query)):
                path = os.path.join(image_root, name)
                img = data.read_image(path)
                h, w = img.shape
                ks = p.get("K_size", (w, h))
                if resize:
                    img = cv2.resize(img, resize, interpolation=cv2.INTER_AREA)
                W, H = img.shape[1], img.shape[0]
                Ks.append(scale_intrinsics(K, W / ks[0], H / ks[1]))
                feats.append(model.extract(img, max_keypoints))
        except (ValueError, OSError) as e:  # recorded; the other pairs go on
            failures.append({"name0": p["name0"], "name1": p["name1"],
                             "error": f"{type(e).__name__}: {e}"})
            continue
        pr = matching.match_mnn_numpy(feats[0]["descriptors"], feats[1]["descriptors"])
        fn = estimate_pose_poselib if estimator == "poselib" else estimate_pose
        est = fn(feats[0]["keypoints"][pr[:, 0]].astype(np.float64),
                            feats[1]["keypoints"][pr[:, 1]].astype(np.float64), Ks[0], Ks[1],
                            threshold)
        e = pose_error(est, p["T_0to1"])
        errs.append(e)
        recs.append({"name0": p["name0"], "name1": p["name1"], "error": e, "matches": len(pr)})
    return {"overall": pose_summary(np.array(errs)), "pairs": recs, "failures": failures}
