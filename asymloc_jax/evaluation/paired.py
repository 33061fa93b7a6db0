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
from asymloc_jax.evaluation import metrics, pose

PLANAR_METRICS = ("acc@1", "acc@3", "acc@5", "auc@5", "mma@3")
POSE_METRICS = ("auc@5", "auc@10", "auc@20")


def assignment(n, seed=0):
    """[n] bools: True where the map model takes the pair's first image. The draw is
    hpatches_eval's (one rng.integers(2) per pair, in order), so the val pairs keep the
    assignment of the earlier tables."""
    rng = np.random.default_rng(seed)
    return [bool(rng.integers(2)) for _ in range(n)]


def _features(query, db, path_a, path_b, db_first, kq, kd):
    a, b = data.read_image(path_a), data.read_image(path_b)
    if db_first:
        return db.extract(a, kd), query.extract(b, kq)
    return query.extract(a, kq), db.extract(b, kd)


def planar_record(fa, fb, H, size, orders, ransac_threshold=3.0):
    r = metrics.pair_eval(fa, fb, H, size, ransac_threshold, ransac_orders=orders)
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
            pose_orders=4, pose_threshold=1.0, seed=0, progress=None):
    """Records of one pairing on one set (see the module docstring): homographies over
    `orders` RANSAC orders, poses over `pose_orders`. `progress` is called once per
    pair (a tqdm's update, or None)."""
    assign = assignment(len(bset.pairs), seed)
    out = []
    for p, db_first in zip(bset.pairs, assign):
        if bset.kind == "planar":
            fa, fb = _features(query, db, p.path1, p.pathk, db_first, query_keypoints,
                               map_keypoints)
            size = tuple(int(v) for v in fa["image_size"])
            r = {"seq": p.seq, "k": p.k, **planar_record(fa, fb, p.H, size, orders)}
            r["db_image"] = 1 if db_first else p.k
        else:
            fa, fb = _features(query, db, p.path0, p.path1, db_first, query_keypoints,
                               map_keypoints)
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


def summary(records, kind):
    """A set's metrics from its records: planar {acc@1/3/5, auc@5 (trapezoid AUC of the
    pooled N x T corner errors, the protocol's), mma@3, mma@3_se, matches, num_pairs};
    pose {auc@5/10/20 (the same over the pose errors), failures (share of the N x T
    estimates that failed), matches, num_pairs}."""
    errors = metrics.pair_errors(records)
    if kind == "planar":
        out = metrics.homography_summary(errors, (1, 3, 5))
        out.update(metrics.matching_summary(records))
        out.pop("auc@1", None)
        out.pop("auc@3", None)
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
