"""Merging the features of several image scales into one map (host side, NumPy).

The per-scale extraction is the jitted single-scale path (models/extractor.py); this
module only decides which keypoints of the union are kept:

* budget "score": every scale is extracted with the full budget k and the union is
  cut to the k highest scores (scales compete by score);
* budget "equal": scale i is extracted with k_i = k // S keypoints (the first k % S
  scales one more), so every scale keeps its share whatever its scores;
* nms_radius r > 0: greedy, in descending score order, a keypoint is dropped when a
  kept keypoint of ANOTHER scale lies within r input pixels (Euclidean); keypoints of
  one scale never suppress each other (the single-scale NMS already ran). r = 0 keeps
  every duplicate: each carries its scale's descriptor.

Arrays: keypoints [N_s, 2] float32 (x, y) in input pixels (pixel-centre convention),
scores [N_s], descriptors [N_s, D].
"""

from __future__ import annotations

import numpy as np

BUDGETS = ("score", "equal")


def check_budget(budget):
    if budget not in BUDGETS:
        raise ValueError(f"scale_budget must be one of {BUDGETS}, got {budget!r}")
    return budget


def check_radius(r):
    try:
        r = float(r)
    except (TypeError, ValueError):
        raise ValueError(f"scale_nms must be a number of pixels, got {r!r}") from None
    if not (np.isfinite(r) and r >= 0):
        raise ValueError(f"scale_nms must be finite and >= 0 pixels, got {r!r}")
    return r


def per_scale_budgets(k, num_scales, budget):
    """The keypoint budget of each scale's extraction: [num_scales] ints."""
    check_budget(budget)
    if budget == "score":
        return [k] * num_scales
    base, extra = divmod(k, num_scales)
    return [base + (1 if i < extra else 0) for i in range(num_scales)]


def cross_scale_nms(xy, scores, scale_ids, radius):
    """Indices kept by the greedy cross-scale suppression described above.

    Args:
      xy: [N, 2] float; scores: [N]; scale_ids: [N] int; radius: float >= 0.
    Returns:
      [M] int64 indices into the inputs, in descending score order (ties: lower index
      first).
    """
    order = np.argsort(-np.asarray(scores), kind="stable")
    if radius <= 0 or len(order) == 0:
        return order.astype(np.int64)
    xy = np.asarray(xy, np.float64)
    cells = np.floor(xy / radius).astype(np.int64)
    grid = {}  # (cx, cy) -> list of kept indices
    r2 = radius * radius
    kept = []
    for i in order:
        cx, cy = cells[i]
        s = scale_ids[i]
        drop = False
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in grid.get((cx + dx, cy + dy), ()):
                    if scale_ids[j] != s and ((xy[i] - xy[j]) ** 2).sum() <= r2:
                        drop = True
                        break
                if drop:
                    break
            if drop:
                break
        if not drop:
            kept.append(i)
            grid.setdefault((cx, cy), []).append(i)
    return np.asarray(kept, np.int64)


def merge(keypoints, scores, descriptors, k, *, budget="score", nms_radius=0.0):
    """One image's per-scale features -> the merged map features.

    Args:
      keypoints / scores / descriptors: lists over scales of [N_s, 2] / [N_s] / [N_s, D].
      k: the image's keypoint budget.
    Returns:
      (keypoints [M, 2] float32, scores [M] float32, descriptors [M, D] float32) with
      M <= k, in descending score order.
    """
    check_budget(budget)
    r = check_radius(nms_radius)
    kp = np.concatenate(keypoints).astype(np.float32)
    sc = np.concatenate(scores).astype(np.float32)
    de = np.concatenate(descriptors).astype(np.float32)
    sid = np.concatenate([np.full(len(s), i, np.int64) for i, s in enumerate(scores)])
    keep = cross_scale_nms(kp, sc, sid, r)[:k]
    return kp[keep], sc[keep], de[keep]
