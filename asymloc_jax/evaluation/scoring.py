"""Scoring one pairing's matches against the ground truth: estimate on the host, score
with jittable transforms vmapped over the pairs.

Two halves, so that everything that can jit does:

* **estimate** (host, per pair; OpenCV is not jittable): MNN matches, then one robust
  estimate per order of the matches (`match_orders`): a homography
  (cv2.findHomography, RANSAC or MAGSAC++ at `ransac_px`) or a relative pose
  (essential matrix + recoverPose on normalised coordinates). A failed estimate (too
  few matches, OpenCV failure) is a masked slot, never a crash and never dropped.
* **score** (jitted, float64, vmapped over pairs and orders): the mean corner error of
  each estimate under the ground truth (`geometry.mean_corner_error`: the (w-1, h-1)
  corners, inf for a failed or degenerate estimate), the matches within `mma_px` px
  under the ground truth (`geometry.apply_homography`, padded matches masked), and the
  pose error max(rotation angle, translation angle) in degrees (inf where failed).

RANSAC's sampling: OpenCV seeds its sampler the same way on every call, so one pair's
estimate depends on the ORDER of its matches, and that noise is large (a pair's AUC@5
varies with the order by 0.23 as a standard deviation on the val pairs). T > 1 orders
estimate each pair from T - 1 seeded permutations of its matches as well (the first is
the given order, the protocol's single estimate); every metric is then the mean over
the T orders: the same quantity in expectation, with that noise averaged out.

Coordinates are input pixels in the pixel-centre convention of `asymloc_jax.geometry`.
"""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import geometry, matching

ESTIMATORS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}
_PAD = 512  # padded match counts are multiples of this (few compiled shapes)


def match_orders(n, orders, seed=0):
    """[orders, n] int64 orders of n matches: the given order first, then orders - 1
    permutations drawn in sequence from np.random.default_rng(seed) (reproducible)."""
    if int(orders) != orders or orders < 1:
        raise ValueError(f"ransac_orders must be a positive integer, got {orders!r}")
    rng = np.random.default_rng(seed)
    return np.stack([np.arange(n)] + [rng.permutation(n) for _ in range(int(orders) - 1)])


def estimate_homography(kpts0, kpts1, pairs, threshold=3.0, method=cv2.RANSAC):
    """[3, 3] float64 or None (fewer than 4 matches, or the estimate failed)."""
    if len(pairs) < 4:
        return None
    try:
        H, _ = cv2.findHomography(kpts0[pairs[:, 0]].astype(np.float64),
                                  kpts1[pairs[:, 1]].astype(np.float64), method, threshold)
    except cv2.error:
        return None
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H


def estimate_pose(kpts0, kpts1, K0, K1, threshold=0.5, conf=0.99999):
    """(R [3, 3], t [3] unit, inliers [n] bool) or None (fewer than 5 matches / failure):
    OpenCV's essential matrix (RANSAC at `threshold` px over the mean focal length) on
    normalised coordinates, the solution recoverPose finds most points in front for."""
    if len(kpts0) < 5:
        return None
    norm_thresh = threshold / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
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


def planar_estimate(fa, fb, H_gt, size, *, orders=1, ransac_px=3.0, estimator="ransac",
                    seed=0):
    """Host half for one homography pair: features of image a and b (api dicts:
    keypoints [N, 2], descriptors [N, D]), H_gt [3, 3] (a -> b pixels), size (w, h) of
    image a -> {"H_est" [T, 3, 3] (NaN where failed), "ok" [T], "k0" / "k1" [M, 2] the
    matched keypoints, "H_gt", "size"}."""
    pr = matching.match_mnn_numpy(fa["descriptors"], fb["descriptors"])
    k0, k1 = (np.asarray(f["keypoints"], np.float64) for f in (fa, fb))
    Hs = [estimate_homography(k0, k1, pr[o], ransac_px, ESTIMATORS[estimator])
          for o in match_orders(len(pr), orders, seed)]
    return {"H_est": np.stack([np.full((3, 3), np.nan) if H is None else H for H in Hs]),
            "ok": np.array([H is not None for H in Hs]), "k0": k0[pr[:, 0]],
            "k1": k1[pr[:, 1]], "H_gt": np.asarray(H_gt, np.float64),
            "size": (float(size[0]), float(size[1]))}


def estimate_pose_poselib(kpts0, kpts1, K0, K1, threshold=1.0):
    """PoseLib LO-RANSAC (pixel-space epipolar threshold), as XFeat and glue-factory
    use for MegaDepth-1500. Same return as `estimate_pose`."""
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


POSE_ESTIMATORS = {"opencv": estimate_pose, "poselib": estimate_pose_poselib}


def pose_estimate(fa, fb, K0, K1, T_0to1, *, orders=1, threshold=1.0, pool=None,
                  estimator="opencv"):
    """Host half for one relative-pose pair (image 0's features fa, image 1's fb) ->
    {"R" [T, 3, 3], "t" [T, 3], "ok" [T], "T_gt" [4, 4], "matches"}. `pool`: an
    executor the orders run on (OpenCV releases the GIL); `estimator` "opencv" |
    "poselib"."""
    fn = POSE_ESTIMATORS[estimator]
    pr = matching.match_mnn_numpy(fa["descriptors"], fb["descriptors"])
    k0 = np.asarray(fa["keypoints"], np.float64)
    k1 = np.asarray(fb["keypoints"], np.float64)

    def one(o):
        p = pr[o]
        return fn(k0[p[:, 0]], k1[p[:, 1]], K0, K1, threshold)
    ests = list((pool.map if pool else map)(one, match_orders(len(pr), orders)))
    return {"R": np.stack([np.eye(3) if e is None else e[0] for e in ests]),
            "t": np.stack([np.zeros(3) if e is None else e[1] for e in ests]),
            "ok": np.array([e is not None for e in ests]),
            "T_gt": np.asarray(T_0to1, np.float64), "matches": int(len(pr))}


# ----------------------------------------------------------------------------- jitted
_warp = jax.jit(geometry.apply_homography)


def warp(H, pts):
    """geometry.apply_homography in float64 for host callers: H [3, 3], pts [N, 2] ->
    [N, 2] NumPy (points at infinity come back as large finite values)."""
    with jax.enable_x64(True):
        return np.asarray(_warp(jnp.asarray(H, jnp.float64), jnp.asarray(pts, jnp.float64)))


def _corner_errors(H_est, ok, H_gt, size):
    """One pair: H_est [T, 3, 3], ok [T], H_gt [3, 3], size [2] (w, h) -> [T]."""
    e = jax.vmap(lambda H: geometry.mean_corner_error(H, H_gt, size[0], size[1]))(
        jnp.where(ok[:, None, None], H_est, jnp.eye(3, dtype=H_est.dtype)))
    return jnp.where(ok & jnp.isfinite(e), e, jnp.inf)


def _correct(k0, k1, mask, H_gt, px):
    """One pair: matched keypoints k0 / k1 [M, 2] (mask [M]) -> matches within px."""
    d = jnp.linalg.norm(geometry.apply_homography(H_gt, k0) - k1, axis=-1)
    return jnp.sum(mask & (d <= px))


def _angle(cos):
    return jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))


def _pose_errors(R, t, ok, T_gt):
    """One pair: R [T, 3, 3], t [T, 3], ok [T], T_gt [4, 4] -> [T] degrees."""
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    e_R = _angle((jnp.trace(jnp.swapaxes(R, -1, -2) @ R_gt, axis1=-2, axis2=-1) - 1) / 2)
    n = jnp.linalg.norm(t, axis=-1) * jnp.linalg.norm(t_gt)
    e_t = _angle(t @ t_gt / jnp.maximum(n, 1e-300))
    e_t = jnp.minimum(e_t, 180.0 - e_t)  # the sign of t from E is ambiguous
    return jnp.where(ok & (n >= 1e-12), jnp.maximum(e_R, e_t), jnp.inf)


@functools.partial(jax.jit, static_argnames=("px",))
def _planar_scores(H_est, ok, H_gt, size, k0, k1, mask, px):
    errors = jax.vmap(_corner_errors)(H_est, ok, H_gt, size)
    correct = jax.vmap(_correct, in_axes=(0, 0, 0, 0, None))(k0, k1, mask, H_gt, px)
    return errors, correct


_pose_scores = jax.jit(jax.vmap(_pose_errors))


def score_planar(estimates, mma_px=3.0):
    """planar_estimate outputs of P pairs (the same T) -> P records {"errors" [T] corner
    errors (inf where failed), "error" (= errors[0]), "matches", "correct"}: one jitted,
    vmapped call in float64, matches padded to a multiple of 512 and masked."""
    if not estimates:
        return []
    m = max(len(e["k0"]) for e in estimates)
    m = max(_PAD, -(-m // _PAD) * _PAD)

    def pad(x):
        return np.concatenate([x, np.zeros((m - len(x), 2))]) if len(x) < m else x
    with jax.enable_x64(True):
        errors, correct = _planar_scores(
            jnp.asarray(np.stack([e["H_est"] for e in estimates])),
            jnp.asarray(np.stack([e["ok"] for e in estimates])),
            jnp.asarray(np.stack([e["H_gt"] for e in estimates])),
            jnp.asarray(np.array([e["size"] for e in estimates], np.float64)),
            jnp.asarray(np.stack([pad(e["k0"]) for e in estimates])),
            jnp.asarray(np.stack([pad(e["k1"]) for e in estimates])),
            jnp.asarray(np.stack([np.arange(m) < len(e["k0"]) for e in estimates])),
            px=float(mma_px))
        errors, correct = np.asarray(errors), np.asarray(correct)
    return [{"error": float(er[0]), "errors": [float(x) for x in er],
             "matches": int(len(e["k0"])), "correct": int(c)}
            for e, er, c in zip(estimates, errors, correct)]


def score_pose(estimates):
    """pose_estimate outputs of P pairs (the same T) -> P records {"errors" [T] degrees
    (inf where failed), "error", "matches"}: one jitted, vmapped float64 call."""
    if not estimates:
        return []
    with jax.enable_x64(True):
        errors = np.asarray(_pose_scores(*(jnp.asarray(np.stack([e[k] for e in estimates]))
                                           for k in ("R", "t", "ok", "T_gt"))))
    return [{"error": float(er[0]), "errors": [float(x) for x in er],
             "matches": e["matches"]} for e, er in zip(estimates, errors)]


# ----------------------------------------------------------------------------- one case
def corner_error(H_est, H_gt, width, height):
    """One estimate's mean corner error through the jitted scoring (float64); inf for
    a missing (None) or degenerate estimate."""
    ok = H_est is not None
    return score_planar([{"H_est": (np.asarray(H_est, np.float64) if ok else
                                    np.full((3, 3), np.nan))[None], "ok": np.array([ok]),
                          "k0": np.zeros((0, 2)), "k1": np.zeros((0, 2)),
                          "H_gt": np.asarray(H_gt, np.float64),
                          "size": (float(width), float(height))}])[0]["error"]


def correct_matches(kpts0, kpts1, pairs, H_gt, threshold=3.0):
    """Matches (pairs [M, 2] into kpts0 / kpts1) whose image-0 keypoint, warped by H_gt,
    lands within `threshold` px of its image-1 keypoint, through the jitted scoring."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    k0 = np.asarray(kpts0, np.float64)[pairs[:, 0]]
    k1 = np.asarray(kpts1, np.float64)[pairs[:, 1]]
    return score_planar([{"H_est": np.eye(3)[None], "ok": np.array([True]), "k0": k0,
                          "k1": k1, "H_gt": np.asarray(H_gt, np.float64),
                          "size": (1.0, 1.0)}], mma_px=threshold)[0]["correct"]


def pose_error(est, T_0to1):
    """max(rotation, translation angle) in degrees of one estimate_pose result through
    the jitted scoring; inf for None."""
    ok = est is not None
    R, t = (np.asarray(est[0], np.float64), np.asarray(est[1], np.float64)) if ok else \
        (np.eye(3), np.zeros(3))
    return score_pose([{"R": R[None], "t": t[None], "ok": np.array([ok]),
                        "T_gt": np.asarray(T_0to1, np.float64), "matches": 0}])[0]["error"]
