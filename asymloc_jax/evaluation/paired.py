"""The paired protocol: every model on the same pairs with the same map / query assignment.

For one pairing (a query extractor against a map extractor) and one benchmark set,
`run_set` gives one record per pair:

* planar (homography) pairs: {"seq", "k", "db_image", "errors" [T] mean corner errors of
  MNN + OpenCV RANSAC (3 px) over T orders of the matches, "error" (= errors[0], the
  protocol's single estimate), "matches", "correct" (within 3 px under the ground truth)};
* pose pairs: {"scene", "name0", "name1", "db_image", "errors" [T] max(rotation error,
  translation angle) in degrees of the essential matrix (the pairs' intrinsics, OpenCV
  RANSAC at `pose_threshold` px) over T orders of the matches, "error", "matches"}. A
  failed estimate (too few matches, RANSAC failure) is an error of inf: it counts as a
  miss in every metric and is never dropped.

`assignment(n, seed)` decides per pair which image the map model extracts (the paper's
random assignment): the same seed gives the same assignment to every model, so two
models' records are paired pair by pair. Image 1 of a planar pair / image 0 of a pose
pair is the map's where the draw is True.

`summary` turns records into a set's metrics (planar: acc@1/3/5 and AUC@5 of the
corner error, MMA@3; pose: AUC@5/10/20, failures), `difference` two models' paired
difference on one metric (mean of the per-pair differences +- its standard error).
Records of several sets are pooled by concatenation (`pooled`).
"""

from __future__ import annotations

import concurrent.futures
import os

import numpy as np

from asymloc_jax import data, matching
from asymloc_jax.evaluation import metrics, pose, protocols

PLANAR_METRICS = ("acc@1", "acc@3", "acc@5", "auc@5", "mma@3")
POSE_METRICS = ("auc@5", "auc@10", "auc@20")


def assignment(n, seed=0):
    """[n] bools: True where the map model takes the pair's first image. The draw is
    hpatches_eval's (one rng.integers(2) per pair, in order), so the val pairs keep the
    assignment of the earlier tables."""
    rng = np.random.default_rng(seed)
    return [bool(rng.integers(2)) for _ in range(n)]


def _features(query, db, path_a, path_b, db_first, kq, kd, short_side=None):
    """(features of a, features of b, S_a, S_b): S maps each original image's pixels to
    those of the image extracted (identity unless short_side resizes them)."""
    a, b = data.read_image(path_a), data.read_image(path_b)
    S_a = S_b = np.eye(3)
    if short_side:
        a, S_a = protocols.resize_short_side(a, short_side)
        b, S_b = protocols.resize_short_side(b, short_side)
    if db_first:
        return db.extract(a, kd), query.extract(b, kq), S_a, S_b
    return query.extract(a, kq), db.extract(b, kd), S_a, S_b


def planar_record(fa, fb, H, size, orders, ransac_threshold=3.0, estimator="ransac"):
    r = metrics.pair_eval(fa, fb, H, size, ransac_threshold, ransac_orders=orders,
                          method=protocols.ESTIMATORS[estimator])
    r.setdefault("errors", [r["error"]])
    return r


def pose_record(fa, fb, pair, orders, threshold):
    """One pose pair's record from the features of its image 0 (fa) and image 1 (fb)."""
    pr = matching.match_mnn_numpy(fa["descriptors"], fb["descriptors"])
    k0 = fa["keypoints"].astype(np.float64)
    k1 = fb["keypoints"].astype(np.float64)

    def one(order):  # OpenCV releases the GIL: the orders run on every core
        p = pr[order]
        est = pose.estimate_pose(k0[p[:, 0]], k1[p[:, 1]], pair.K0, pair.K1, threshold)
        return pose.pose_error(est, pair.T_0to1)
    errors = list(_pool().map(one, metrics.match_orders(len(pr), orders)))
    return {"error": errors[0], "errors": errors, "matches": int(len(pr))}


_POOL = []


def _pool():
    if not _POOL:
        _POOL.append(concurrent.futures.ThreadPoolExecutor(max(1, os.cpu_count() or 1)))
    return _POOL[0]


def run_set(query, db, bset, *, query_keypoints=2048, map_keypoints=2048, orders=16,
            pose_orders=4, pose_threshold=1.0, seed=0, progress=None, protocol=None):
    """Records of one pairing on one set (see the module docstring): homographies over
    `orders` RANSAC orders, poses over `pose_orders`. `progress` is called once per
    pair (a tqdm's update, or None). `protocol` (protocols.Protocol, default `asymloc`)
    sets the planar pairs' resize and estimator; the ground truth follows the resize."""
    protocol = protocol or protocols.PROTOCOLS["asymloc"]
    assign = assignment(len(bset.pairs), seed)
    out = []
    for p, db_first in zip(bset.pairs, assign):
        if bset.kind == "planar":
            fa, fb, S_a, S_b = _features(query, db, p.path1, p.pathk, db_first,
                                         query_keypoints, map_keypoints,
                                         protocol.short_side)
            size = tuple(int(v) for v in fa["image_size"])
            H = S_b @ p.H @ np.linalg.inv(S_a)
            r = {"seq": p.seq, "k": p.k, **planar_record(
                fa, fb, H, size, orders, protocol.ransac_px, protocol.estimator)}
            r["db_image"] = 1 if db_first else p.k
        else:
            fa, fb, _, _ = _features(query, db, p.path0, p.path1, db_first,
                                     query_keypoints, map_keypoints)
            r = {"scene": p.scene, "name0": p.name0, "name1": p.name1,
                 **pose_record(fa, fb, p, pose_orders, pose_threshold)}
            r["db_image"] = 0 if db_first else 1
        out.append(r)
        if progress:
            progress(1)
    return out


def values(records, metric):
    """[N] per-pair values of `metric` (each pair's mean over its RANSAC orders):
    acc@T 1 where the error <= T, auc@T the pair's share max(0, 1 - error / T) (their
    mean is the area under the step recall curve), mma@3 correct / matches."""
    return metrics.per_pair_values(records, metric)


def summary(records, kind, planar_metrics=PLANAR_METRICS):
    """A set's metrics from its records: planar {each of `planar_metrics`: acc@T over
    the pooled N x T corner errors, auc@T their trapezoid AUC (the protocol's); mma@3,
    mma@3_se, matches, num_pairs}; pose {auc@5/10/20 (the same over the pose errors),
    failures (share of the N x T estimates that failed), matches, num_pairs}."""
    errors = metrics.pair_errors(records)
    if kind == "planar":
        ts = sorted({int(m[4:]) for m in planar_metrics if m[:4] in ("acc@", "auc@")})
        full = metrics.homography_summary(errors, tuple(ts))
        out = {m: full[m] for m in planar_metrics if m in full}
        out["num_pairs"] = full["num_pairs"]
        out.update(metrics.matching_summary(records))
        return out
    auc = metrics.error_auc(errors.reshape(-1), (5, 10, 20))
    return {**{f"auc@{t}": v for t, v in auc.items()},
            "failures": float(np.mean(~np.isfinite(errors))) if errors.size else 0.0,
            "matches": float(np.mean([r["matches"] for r in records])) if records else 0.0,
            "num_pairs": len(records)}


def difference(a, b, metric):
    """Paired difference of records a and b (same pairs, same order) on `metric` ->
    {"diff", "se", "a_better", "b_better", "n", "a", "b"} (a / b: the two means)."""
    ka = [pair_key(r) for r in a]
    if ka != [pair_key(r) for r in b]:
        raise ValueError("paired difference of records of different pairs")
    va, vb = values(a, metric), values(b, metric)
    return {**metrics.paired_difference(va, vb), "a": float(va.mean()) if len(va) else 0.0,
            "b": float(vb.mean()) if len(vb) else 0.0}


def pair_key(r):
    """The identity of one pair's record (sequence, k, image names, database image):
    records of two runs pair up when their keys agree in order."""
    return (r.get("seq"), r.get("k"), r.get("name0"), r.get("name1"), r.get("db_image"))


def pooled(records_by_set, names):
    """The records of the sets `names`, concatenated in that order (a pooled set)."""
    return [r for n in names for r in records_by_set[n]]
