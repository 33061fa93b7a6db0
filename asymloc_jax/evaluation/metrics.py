"""Homography-estimation metrics and the pair evaluation loop (host side, OpenCV RANSAC).

Protocol (docs/evaluation.md 3.1, SuperPoint/SiLK): MNN matches, cv2.findHomography with
RANSAC at 3 px, mean corner error over the (w-1, h-1) corners, accuracy@eps = fraction of
pairs with error <= eps, AUC@eps by the trapezoid rule. A failed estimate counts as a
failed pair (error = inf), never a crash.

RANSAC's sampling: OpenCV seeds its sampler the same way on every call, so one pair's
estimate depends on the ORDER of its matches, and that noise is large (2026-12-21: the
same 328 val pairs' matches, reordered only, moved st AUC@5 by +0.039 +- 0.019; a pair's
AUC@5 varies with the order by 0.23, as a standard deviation). `ransac_orders = T > 1`
also estimates each pair from T - 1 seeded permutations of its matches and reports every
metric as the mean over the T orders (the first is the given order, the protocol's
single estimate): the same quantity in expectation, with that noise averaged out.
"""

from __future__ import annotations

import cv2
import numpy as np

from asymloc_jax import geometry, matching


def estimate_homography(kpts0, kpts1, pairs, threshold=3.0, method=cv2.RANSAC):
    """[3, 3] float64 or None (fewer than 4 matches, or the estimate failed); `method`
    an OpenCV robust estimator (cv2.RANSAC, cv2.USAC_MAGSAC)."""
    if len(pairs) < 4:
        return None
    try:
        H, _ = cv2.findHomography(kpts0[pairs[:, 0]].astype(np.float64),
                                  kpts1[pairs[:, 1]].astype(np.float64), method,
                                  threshold)
    except cv2.error:
        return None
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H


def warp_points(H, pts):
    """NumPy float64 twin of geometry.apply_homography for host-side metrics:
    H [3, 3], pts [N, 2] -> [N, 2] (inf/nan where a point maps to infinity)."""
    p = np.concatenate([np.asarray(pts, np.float64), np.ones((len(pts), 1))], 1)
    p = p @ np.asarray(H, np.float64).T
    with np.errstate(all="ignore"):
        return p[:, :2] / p[:, 2:3]


def corner_error(H_est, H_gt, width, height, convention="superpoint"):
    """Mean corner error in pixels (inf for a missing or degenerate estimate)."""
    if H_est is None:
        return float("inf")
    c = np.asarray(geometry.image_corners(width, height, convention), np.float64)
    with np.errstate(all="ignore"):
        e = np.linalg.norm(warp_points(H_est, c) - warp_points(H_gt, c), axis=1).mean()
    return float(e) if np.isfinite(e) else float("inf")


def error_auc(errors, thresholds):
    """SuperGlue/LoFTR-style AUC of the recall curve up to each threshold."""
    errors = np.sort(np.asarray(errors, np.float64))
    n = len(errors)
    recall = (np.arange(n) + 1) / max(n, 1)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    out = {}
    for t in thresholds:
        last = np.searchsorted(errors, t, side="left")
        e = np.concatenate([errors[:last], [t]])
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        out[t] = float(np.trapezoid(r, x=e) / t)
    return out


def homography_summary(errors, thresholds=(1, 3, 5)):
    """Corner errors [N] (one per pair) or [N, T] (T RANSAC orders per pair, pair_errors)
    -> acc@t over all N x T estimates (the mean of each order's accuracy), auc@t of
    their pooled recall curve (the mean of the orders' recall curves), and num_pairs N."""
    errors = np.asarray(errors, np.float64)
    n = len(errors)
    errors = errors.reshape(-1)
    out = {f"acc@{t}": float(np.mean(errors <= t)) if len(errors) else 0.0
           for t in thresholds}
    out.update({f"auc@{t}": v for t, v in error_auc(errors, thresholds).items()})
    out["num_pairs"] = int(n)
    return out


def correct_matches(kpts0, kpts1, pairs, H_gt, threshold=3.0):
    """Number of matches (pairs [M, 2] into kpts0 [N0, 2] / kpts1 [N1, 2]) whose image-0
    keypoint, warped by the ground truth H_gt, lands within `threshold` px of its
    image-1 keypoint (the MMA numerator of D2-Net's HPatches protocol)."""
    if len(pairs) == 0:
        return 0
    with np.errstate(all="ignore"):
        d = np.linalg.norm(warp_points(H_gt, kpts0[pairs[:, 0]]) - kpts1[pairs[:, 1]], axis=1)
    return int(np.sum(d <= threshold))


def match_orders(n, orders, seed=0):
    """[orders, n] int64 orders of n matches: the given order first, then orders - 1
    permutations drawn in sequence from np.random.default_rng(seed) (reproducible)."""
    if int(orders) != orders or orders < 1:
        raise ValueError(f"ransac_orders must be a positive integer, got {orders!r}")
    rng = np.random.default_rng(seed)
    return np.stack([np.arange(n)] + [rng.permutation(n) for _ in range(int(orders) - 1)])


def pair_eval(feats0, feats1, H_gt, size, ransac_threshold=3.0, ransac_orders=1, seed=0,
              method=cv2.RANSAC):
    """features of image 0 and 1 (api dicts) -> {"error": corner error of the MNN+RANSAC
    estimate, "matches": MNN matches, "correct": those within 3 px under H_gt}; with
    ransac_orders = T > 1 also "errors": the T corner errors of RANSAC run on the
    matches in each of match_orders(M, T, seed) (errors[0] == error)."""
    pairs = matching.match_mnn_numpy(feats0["descriptors"], feats1["descriptors"])
    errors = [corner_error(estimate_homography(feats0["keypoints"], feats1["keypoints"],
                                               pairs[order], ransac_threshold, method),
                           H_gt, size[0], size[1])
              for order in match_orders(len(pairs), ransac_orders, seed)]
    out = {"error": errors[0], "matches": len(pairs),
           "correct": correct_matches(feats0["keypoints"], feats1["keypoints"], pairs,
                                      H_gt)}
    if ransac_orders > 1:
        out["errors"] = errors
    return out


def pair_errors(records):
    """Per-pair records -> [N, T] float64 corner errors: each record's "errors" (T RANSAC
    orders, pair_eval) or its one "error" (T = 1). Records with different T are refused."""
    rows = [r["errors"] if "errors" in r else [r["error"]] for r in records]
    if len({len(e) for e in rows}) > 1:
        raise ValueError("the records were evaluated with different ransac_orders: "
                         f"{sorted({len(e) for e in rows})}")
    if not rows:
        return np.zeros((0, 1))
    return np.array(rows, np.float64)


def pair_error(feats0, feats1, H_gt, size, ransac_threshold=3.0):
    """(corner error of the MNN+RANSAC estimate, number of MNN matches)."""
    r = pair_eval(feats0, feats1, H_gt, size, ransac_threshold)
    return r["error"], r["matches"]


def matching_summary(records):
    """Per-pair {"matches", "correct"} -> mma@3 (mean over pairs of correct / matches,
    0 for a pair without matches), its standard error over pairs (mma@3_se: sample
    standard deviation / sqrt(pairs), 0 below two pairs) and the mean numbers of
    correct matches (correct@3) and of MNN matches (matches)."""
    if not records:
        return {"mma@3": 0.0, "mma@3_se": 0.0, "correct@3": 0.0, "matches": 0.0}
    per = per_pair_values(records, "mma@3")
    se = float(np.std(per, ddof=1) / np.sqrt(len(per))) if len(per) > 1 else 0.0
    return {"mma@3": float(np.mean(per)), "mma@3_se": se,
            "correct@3": float(np.mean([r["correct"] for r in records])),
            "matches": float(np.mean([r["matches"] for r in records]))}


def per_pair_values(records, metric):
    """Per-pair {"error", "matches", "correct"} records -> [N] float64 values of `metric`:
    "acc@T" gives 1.0 where the corner error is <= T px (else 0.0), "mma@3" the pair's
    correct / matches (0 without matches, what matching_summary averages), "auc@T" the
    pair's share of the area under the recall curve, max(0, 1 - error / T): their mean
    is the area under the empirical (step) recall curve, within 1 / (2N) of error_auc's
    trapezoid. Records with T RANSAC orders ("errors") give each pair's mean over them."""
    if metric.startswith("auc@"):
        t = float(metric[4:])
        return np.clip(1.0 - pair_errors(records) / t, 0.0, 1.0).mean(1)
    if metric.startswith("acc@"):
        t = float(metric[4:])
        return (pair_errors(records) <= t).mean(1).astype(np.float64)
    if metric == "mma@3":
        return np.array([r["correct"] / max(r["matches"], 1) for r in records], np.float64)
    raise ValueError(f"unknown per-pair metric {metric!r} (acc@T, auc@T or mma@3)")


def paired_difference(a, b):
    """Values a [N] and b [N] of two models on the same N pairs -> {"diff": mean(a - b),
    "se": the paired standard error (sample std of a - b / sqrt(N), 0 below two pairs),
    "a_better" / "b_better": pairs where a > b / b > a, "n": N}. Pairing removes the
    pair-to-pair difficulty both models share, so two models are told apart on fewer
    pairs than by comparing their two unpaired standard errors."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired values need the same pairs: shapes {a.shape} and {b.shape}")
    d = a - b
    n = len(d)
    return {"diff": float(np.mean(d)) if n else 0.0,
            "se": float(np.std(d, ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
            "a_better": int(np.sum(d > 0)), "b_better": int(np.sum(d < 0)), "n": int(n)}


def seed_group_difference(a_seeds, b_seeds):
    """Per-pair values of two methods, each trained with several seeds, on the same N
    pairs: a_seeds [S_a, N], b_seeds [S_b, N] (one row per seed) -> {"diff": the mean
    over pairs of (a's seed mean - b's seed mean), "se": its paired standard error over
    the pairs, "per_seed": [the mean difference of seed i of a and seed i of b, for the
    first min(S_a, S_b) seeds], "consistent": True when every per-seed difference has
    the sign of "diff" (and is non-zero), "a_spread" / "b_spread": the standard error of
    each method's overall mean across its seeds (sample std / sqrt(S), 0 for one seed),
    "n": N}. The paired s.e. counts the pairs' noise, the spread the seeds'; a method is
    ahead only where both agree (see RESULTS.md's decision rules)."""
    a, b = np.atleast_2d(np.asarray(a_seeds, np.float64)), np.atleast_2d(np.asarray(b_seeds, np.float64))
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not (a.size and b.size):
        raise ValueError(f"seed groups need [seeds, pairs] values on the same pairs: shapes "
                         f"{a.shape} and {b.shape}")
    d = paired_difference(a.mean(0), b.mean(0))
    per_seed = [float(np.mean(a[i] - b[i])) for i in range(min(len(a), len(b)))]

    def spread(x):
        m = x.mean(1)
        return float(np.std(m, ddof=1) / np.sqrt(len(m))) if len(m) > 1 else 0.0
    sign = np.sign(d["diff"])
    return {"diff": d["diff"], "se": d["se"], "per_seed": per_seed,
            "consistent": bool(sign != 0 and all(np.sign(p) == sign for p in per_seed)),
            "a_spread": spread(a), "b_spread": spread(b), "n": d["n"]}


def ablation_verdict(diff, se, twin_diff, z=2.0):
    """One arm of an ablation against the reference recipe, on one metric: "above" or
    "below" when its paired difference `diff` exceeds `z` paired standard errors `se`
    AND the seed twin's own difference from the reference (`twin_diff`: the same recipe
    at another seed, the seed noise that the paired s.e. leaves out) in size; else
    "level" (RESULTS.md, run K's rule)."""
    for name, v in (("diff", diff), ("se", se), ("twin_diff", twin_diff), ("z", z)):
        if not np.isfinite(v):
            raise ValueError(f"ablation_verdict: {name} is {v}")
    if se < 0 or z < 0:
        raise ValueError(f"ablation_verdict: se and z must be >= 0, got {se}, {z}")
    if abs(diff) > z * se and abs(diff) > abs(twin_diff):
        return "above" if diff > 0 else "below"
    return "level"
