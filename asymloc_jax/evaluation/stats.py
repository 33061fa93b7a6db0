"""Statistics of per-pair records: per-pair values, set summaries, paired differences,
seed groups and slopes. Every number the reports print comes from here.

A record is one pair of one pairing (evaluation/runner.py): planar {"errors" [T] corner
errors over T RANSAC orders, "matches", "correct"}, pose {"errors" [T] degrees,
"matches"}. A failed estimate is an error of inf: a miss in every metric, never
dropped. Two models' records pair up when their `pair_key`s agree in order.
"""

from __future__ import annotations

import math

import numpy as np

PLANAR_METRICS = ("acc@1", "acc@3", "acc@5", "auc@5", "mma@3")
POSE_METRICS = ("auc@5", "auc@10", "auc@20")


def pair_errors(records):
    """records -> [N, T] float64 errors (each record's "errors", or its one "error");
    records with different T are refused."""
    rows = [r["errors"] if "errors" in r else [r["error"]] for r in records]
    if len({len(e) for e in rows}) > 1:
        raise ValueError("the records were evaluated with different ransac_orders: "
                         f"{sorted({len(e) for e in rows})}")
    return np.array(rows, np.float64) if rows else np.zeros((0, 1))


def error_auc(errors, thresholds):
    """SuperGlue/LoFTR-style AUC of the recall curve of `errors` up to each threshold
    (trapezoid rule) -> {t: auc}."""
    errors = np.sort(np.asarray(errors, np.float64))
    n = len(errors)
    recall = np.concatenate([[0.0], (np.arange(n) + 1) / max(n, 1)])
    errors = np.concatenate([[0.0], errors])
    out = {}
    for t in thresholds:
        last = np.searchsorted(errors, t, side="left")
        e = np.concatenate([errors[:last], [t]])
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        out[t] = float(np.trapezoid(r, x=e) / t)
    return out


def homography_summary(errors, thresholds=(1, 3, 5)):
    """Corner errors [N] or [N, T] -> acc@t over all N x T estimates (the mean of each
    order's accuracy), auc@t of their pooled recall curve, and num_pairs N."""
    errors = np.asarray(errors, np.float64)
    n = len(errors)
    errors = errors.reshape(-1)
    out = {f"acc@{t}": float(np.mean(errors <= t)) if len(errors) else 0.0
           for t in thresholds}
    out.update({f"auc@{t}": v for t, v in error_auc(errors, thresholds).items()})
    out["num_pairs"] = int(n)
    return out


def matching_summary(records):
    """mma@3 (mean over pairs of correct / matches, 0 without matches), mma@3_se (over
    pairs), correct@3 and matches (means)."""
    if not records:
        return {"mma@3": 0.0, "mma@3_se": 0.0, "correct@3": 0.0, "matches": 0.0}
    per = values(records, "mma@3")
    return {"mma@3": float(np.mean(per)), "mma@3_se": mean_se(per)["se"],
            "correct@3": float(np.mean([r["correct"] for r in records])),
            "matches": float(np.mean([r["matches"] for r in records]))}


def values(records, metric):
    """[N] per-pair values of `metric` (each pair's mean over its T orders): acc@T 1
    where the error <= T, auc@T max(0, 1 - error / T) (their mean is the area under the
    step recall curve, within 1 / (2N) of error_auc's trapezoid), mma@3 correct /
    matches (0 without matches)."""
    if metric.startswith("auc@"):
        return np.clip(1.0 - pair_errors(records) / float(metric[4:]), 0.0, 1.0).mean(1)
    if metric.startswith("acc@"):
        return (pair_errors(records) <= float(metric[4:])).mean(1).astype(np.float64)
    if metric == "mma@3":
        return np.array([r["correct"] / max(r["matches"], 1) for r in records], np.float64)
    raise ValueError(f"unknown per-pair metric {metric!r} (acc@T, auc@T or mma@3)")


def summary(records, kind, planar_metrics=PLANAR_METRICS):
    """A set's metrics: planar {each of `planar_metrics` (acc@T / auc@T over the pooled
    N x T errors), mma@3, mma@3_se, correct@3, matches, num_pairs}; pose {auc@5/10/20,
    failures (share of the N x T estimates that failed), matches, num_pairs}."""
    errors = pair_errors(records)
    if kind == "planar":
        ts = sorted({int(m[4:]) for m in planar_metrics if m[:4] in ("acc@", "auc@")})
        full = homography_summary(errors, tuple(ts))
        out = {m: full[m] for m in planar_metrics if m in full}
        out["num_pairs"] = full["num_pairs"]
        out.update(matching_summary(records))
        return out
    auc = error_auc(errors.reshape(-1), (5, 10, 20))
    return {**{f"auc@{t}": v for t, v in auc.items()},
            "failures": float(np.mean(~np.isfinite(errors))) if errors.size else 0.0,
            "matches": float(np.mean([r["matches"] for r in records])) if records else 0.0,
            "num_pairs": len(records)}


def mean_se(v):
    """{"mean", "se" (sample std / sqrt(n), 0 below two), "n"} of the finite values."""
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    n = len(v)
    return {"mean": float(v.mean()) if n else math.nan,
            "se": float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0, "n": n}


def paired_difference(a, b, finite_only=False):
    """Values a [N] and b [N] of two models on the same pairs -> {"diff": mean(a - b),
    "se": sample std of a - b / sqrt(N) (0 below two pairs), "a_better" / "b_better":
    pairs where a > b / b > a, "n"}. `finite_only` drops pairs where either is not
    finite. Pairing removes the difficulty both models share."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired values need the same pairs: shapes {a.shape} and {b.shape}")
    if finite_only:
        ok = np.isfinite(a) & np.isfinite(b)
        a, b = a[ok], b[ok]
    d = a - b
    n = len(d)
    return {"diff": float(np.mean(d)) if n else 0.0,
            "se": float(np.std(d, ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
            "a_better": int(np.sum(d > 0)), "b_better": int(np.sum(d < 0)), "n": int(n)}


def pair_key(r):
    """One pair's identity (sequence, k, image names, map image): records of two runs
    pair up when their keys agree in order."""
    return (r.get("seq"), r.get("k"), r.get("name0"), r.get("name1"), r.get("db_image"))


def difference(a, b, metric):
    """Records a and b (same pairs, same order) on `metric` -> paired_difference plus
    "a" / "b", the two means."""
    if [pair_key(r) for r in a] != [pair_key(r) for r in b]:
        raise ValueError("paired difference of records of different pairs")
    va, vb = values(a, metric), values(b, metric)
    return {**paired_difference(va, vb), "a": float(va.mean()) if len(va) else 0.0,
            "b": float(vb.mean()) if len(vb) else 0.0}


def pooled(records_by_set, names):
    """The records of the sets `names`, concatenated in that order (a pooled set)."""
    return [r for n in names for r in records_by_set[n]]


def seed_group_difference(a_seeds, b_seeds):
    """Two methods, each trained with several seeds, on the same N pairs: a_seeds
    [S_a, N], b_seeds [S_b, N] per-pair values -> {"diff": mean over pairs of the seed
    means' difference, "se": its paired s.e. over pairs, "per_seed": the mean
    difference of seed i of a and of b (first min(S_a, S_b)), "consistent": every
    per-seed difference has diff's (non-zero) sign, "a_spread" / "b_spread": the s.e.
    of each method's mean across its seeds (0 for one), "n"}. The paired s.e. counts
    the pairs' noise, the spread the seeds'."""
    a = np.atleast_2d(np.asarray(a_seeds, np.float64))
    b = np.atleast_2d(np.asarray(b_seeds, np.float64))
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not (a.size and b.size):
        raise ValueError(f"seed groups need [seeds, pairs] values on the same pairs: "
                         f"shapes {a.shape} and {b.shape}")
    d = paired_difference(a.mean(0), b.mean(0))
    per_seed = [float(np.mean(a[i] - b[i])) for i in range(min(len(a), len(b)))]
    sign = np.sign(d["diff"])

    def spread(x):
        return mean_se(x.mean(1))["se"]
    return {"diff": d["diff"], "se": d["se"], "per_seed": per_seed,
            "consistent": bool(sign != 0 and all(np.sign(p) == sign for p in per_seed)),
            "a_spread": spread(a), "b_spread": spread(b), "n": d["n"]}


def slope(pairs, shares, neighbour_changes):
    """(slope per doubling, its s.e.) of shares [K] against log2(pairs) [K]: least
    squares, its error propagated from the K - 1 neighbours' paired changes (each
    (diff, se), independent pairs assumed); with two points, their paired change."""
    x = np.log2(np.asarray(pairs, float))
    y = np.asarray(shares, float)
    if len(x) < 2:
        return math.nan, math.nan
    if len(x) == 2:
        d, se = neighbour_changes[0]
        return d / (x[1] - x[0]), se / (x[1] - x[0])
    xc = x - x.mean()
    w = xc / np.sum(xc ** 2)  # slope = w . y, and y_k = y_0 + the first k changes
    cw = np.cumsum(w[::-1])[::-1][1:]  # the weight of change j
    ses = np.array([se for _, se in neighbour_changes])
    return float(w @ y), float(np.sqrt(np.sum((cw * ses) ** 2)))
