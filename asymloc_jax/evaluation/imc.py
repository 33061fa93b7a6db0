"""IMC2022 mean average accuracy (docs/evaluation.md 5) on a pair list with poses.

Data layout (the IMC2022 train folders): <root>/scaling_factors.csv (scene,scaling_factor)
and per scene <root>/<scene>/calibration.csv (image_id, camera_intrinsics,
rotation_matrix, translation_vector: 9 / 9 / 3 space-separated values, world->camera),
<root>/<scene>/pair_covisibility.csv (pair "id0-id1", covisibility) and
<root>/<scene>/images/<image_id>.jpg. Pairs with covisibility >= 0.1 are evaluated; the
paper samples random subsets with several seeds (`max_pairs`, `seed`).

Estimation: MNN matches -> cv2.findFundamentalMat (USAC MAGSAC, 0.25 px) ->
E = K1^T F K0 -> recoverPose on the inliers. Errors: quaternion angle (deg) and the
metric translation error after scaling; accurate iff both under each of the 10 paired
thresholds; mAA = mean over thresholds, averaged over scenes.
"""

from __future__ import annotations

import csv
import os

import cv2
import numpy as np

from asymloc_jax.deploy.localize import quaternion

ROT_THRESHOLDS = np.linspace(1, 10, 10)
TRANS_THRESHOLDS = np.geomspace(0.2, 5, 10)


def pose_errors(R_est, t_est, R_gt, t_gt, scale):
    """(rotation error deg, translation error metres) as the IMC2022 metric defines them."""
    if R_est is None:
        return np.inf, np.inf
    q_est, q_gt = quaternion(R_est), quaternion(R_gt)
    d = np.clip(1 - 2 * (1 - np.dot(q_est, q_gt) ** 2), -1.0, 1.0)
    err_q = float(np.degrees(np.arccos(d)))
    t_gt_s = t_gt * scale
    t_est_s = t_est / max(np.linalg.norm(t_est), 1e-12) * np.linalg.norm(t_gt) * scale
    err_t = float(min(np.linalg.norm(t_gt_s - t_est_s), np.linalg.norm(t_gt_s + t_est_s)))
    return err_q, err_t


def maa(err_q, err_t):
    """Mean over the 10 threshold pairs of the fraction of accurate pairs."""
    err_q, err_t = np.asarray(err_q), np.asarray(err_t)
    if err_q.size == 0:
        return 0.0
    acc = [np.mean((err_q < tq) & (err_t < tt)) for tq, tt in
           zip(ROT_THRESHOLDS, TRANS_THRESHOLDS)]
    return float(np.mean(acc))


def load_scene(root, scene, min_covisibility=0.1):
    calib = {}
    with open(os.path.join(root, scene, "calibration.csv")) as f:
        for r in csv.DictReader(f):
            calib[r["image_id"]] = (
                np.array(r["camera_intrinsics"].split(), float).reshape(3, 3),
                np.array(r["rotation_matrix"].split(), float).reshape(3, 3),
                np.array(r["translation_vector"].split(), float))
    pairs = []
    with open(os.path.join(root, scene, "pair_covisibility.csv")) as f:
        for r in csv.DictReader(f):
            if float(r["covisibility"]) >= min_covisibility:
                a, b = r["pair"].split("-")
                pairs.append((a, b))
    return calib, pairs


def scaling_factors(root):
    with open(os.path.join(root, "scaling_factors.csv")) as f:
        return {r["scene"]: float(r["scaling_factor"]) for r in csv.DictReader(f)}


def relative_gt(calib, a, b):
    _, R0, t0 = calib[a]
    _, R1, t1 = calib[b]
    R = R1 @ R0.T
    return R, t1 - R @ t0


def estimate_from_matches(k0, k1, K0, K1, threshold=0.25):
    if len(k0) < 8:
        return None, None
    try:
        F, mask = cv2.findFundamentalMat(k0, k1, cv2.USAC_MAGSAC, threshold, 0.99999, 10000)
    except cv2.error:
        return None, None
    if F is None or F.shape != (3, 3):
        return None, None
    E = K1.T @ F @ K0
    inl = mask.ravel() > 0
    n0 = cv2.undistortPoints(k0[inl].reshape(-1, 1, 2), K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(k1[inl].reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    if len(n0) < 5:
        return None, None
    try:
        _, R, t, _ = cv2.recoverPose(E, n0, n1, np.eye(3))
    except cv2.error:
        return None, None
    return R, t[:, 0]


def evaluate(query, db, root, *, max_pairs=None, seed=0, max_keypoints=4096,
             threshold=0.25, progress=True):
    """image 0 of each pair -> db model, image 1 -> query model. {'mAA', 'scenes',
    'failures'}: every scene's files are checked before the first pair; a pair whose
    image cannot be decoded later is listed under 'failures' and the rest goes on."""
    from tqdm import tqdm

    from asymloc_jax import data, matching

    scales = scaling_factors(root)
    rng = np.random.default_rng(seed)
    out, failures, scenes = {}, [], {}
    for scene in sorted(scales):  # every scene's ground truth and images, before any work
        calib, pairs = load_scene(root, scene)
        if max_pairs and len(pairs) > max_pairs:
            pairs = [pairs[i] for i in rng.choice(len(pairs), max_pairs, replace=False)]
        missing = sorted({n for p in pairs for n in p if not os.path.isfile(
            os.path.join(root, scene, "images", n + ".jpg"))})
        if missing:
            raise FileNotFoundError(f"IMC scene {scene}: {len(missing)} image(s) of its "
                                    f"pairs are missing: {', '.join(missing[:10])}")
        scenes[scene] = (calib, pairs)
    for scene, (calib, pairs) in scenes.items():
        eq, et = [], []
        for a, b in tqdm(pairs, desc=f"imc {scene}", disable=not progress):
            try:
                fa = db.extract(data.read_image(os.path.join(root, scene, "images",
                                                             a + ".jpg")), max_keypoints)
                fb = query.extract(data.read_image(os.path.join(root, scene, "images",
                                                                b + ".jpg")), max_keypoints)
            except (ValueError, OSError) as e:  # recorded; the other pairs go on
                failures.append({"scene": scene, "pair": [a, b],
                                 "error": f"{type(e).__name__}: {e}"})
                continue
            pr = matching.match_mnn_numpy(fa["descriptors"], fb["descriptors"])
            R, t = estimate_from_matches(fa["keypoints"][pr[:, 0]].astype(np.float64),
                                         fb["keypoints"][pr[:, 1]].astype(np.float64),
                                         calib[a][0], calib[b][0], threshold)
            R_gt, t_gt = relative_gt(calib, a, b)
            q, tt = pose_errors(R, t, R_gt, t_gt, scales[scene])
            eq.append(q)
            et.append(tt)
        out[scene] = {"mAA": maa(eq, et), "num_pairs": len(pairs)}
    return {"mAA": float(np.mean([s["mAA"] for s in out.values()])) if out else 0.0,
            "scenes": out, "failures": failures}
