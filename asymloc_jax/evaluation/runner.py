"""The one runner every protocol calls: predict, then feature cache, then score.

    records = runner.run_set(query, db, bset, query_keypoints=2048, map_keypoints=2048,
                             orders=16, protocol=protocols.get("asymloc"))

For one pairing (a query extractor against a map extractor; either may sit behind a
`deploy.feature_cache.DiskFeatureCache`) and one set of evaluation/sets.py, `run_set`

1. **predicts**: reads each pair's images, resizes them as the protocol says (the ground
   truth, or the intrinsics, follow the resize), and extracts the query's and the map's
   features (the feature cache, where the extractor has one, makes a rerun free);
2. **estimates** on the host (evaluation/scoring.py: MNN, OpenCV RANSAC per order);
3. **scores** the whole set in one jitted, vmapped call (scoring.score_planar /
   score_pose), and returns one record per pair, in the set's order:

* planar {"seq", "k", "db_image", "errors" [T] corner errors over T orders, "error"
  (= errors[0]), "matches", "correct" (within 3 px under the ground truth)};
* pose {"scene", "name0", "name1", "db_image", "errors" [T] degrees, "error",
  "matches"}.

`assignment(n, seed)` decides per pair which image the map model extracts (the paper's
random assignment); the same seed gives every model the same assignment, so two models'
records pair up pair by pair (stats.difference). `assign="fixed"` gives the map image 1
of a planar pair and image 0 of a pose pair. `score_planar_features` scores features the
caller already has (the trainer's validation extracts its pairs in batches).
"""

from __future__ import annotations

import concurrent.futures
import os

import numpy as np

from asymloc_jax import data
from asymloc_jax.evaluation import protocols, scoring


def assignment(n, seed=0):
    """[n] bools: True where the map model takes the pair's first image (one
    rng.integers(2) per pair, in order, from np.random.default_rng(seed))."""
    rng = np.random.default_rng(seed)
    return [bool(rng.integers(2)) for _ in range(n)]


_POOL = []


def _pool():
    if not _POOL:
        _POOL.append(concurrent.futures.ThreadPoolExecutor(max(1, os.cpu_count() or 1)))
    return _POOL[0]


def _read(path, resize):
    img = data.read_image(path)
    return resize(img) if resize else (img, np.eye(3))


def predict(query, db, path_a, path_b, db_first, kq, kd, resize=None):
    """(features of a, features of b, S_a, S_b, (w, h) of the extracted a) of one pair:
    the map model extracts a when db_first, else b; S maps each original image's pixels
    to the extracted one's (`resize`: img -> (img', S), protocols.resizer)."""
    (a, S_a), (b, S_b) = _read(path_a, resize), _read(path_b, resize)
    size = (a.shape[1], a.shape[0])  # the extractor's own record of it, where it has one
    if db_first:
        fa, fb = db.extract(a, kd), query.extract(b, kq)
    else:
        fa, fb = query.extract(a, kq), db.extract(b, kd)
    if "image_size" in fa:
        size = tuple(int(v) for v in fa["image_size"])
    return fa, fb, S_a, S_b, size


def run_set(query, db, bset, *, query_keypoints=2048, map_keypoints=2048, orders=16,
            pose_orders=4, pose_threshold=1.0, seed=0, progress=None, protocol=None,
            assign="random", resize=None, pose_estimator="opencv"):
    """Records of one pairing on one set (see the module docstring). `protocol`
    (protocols.Protocol, default `asymloc`) sets the planar pairs' resize and estimator;
    `resize` (img -> (img', S)) overrides the resize, for pose pairs too (their
    intrinsics follow it). `progress` is called once per pair (a tqdm's update)."""
    protocol = protocol or protocols.PROTOCOLS["asymloc"]
    n = len(bset.pairs)
    draws = assignment(n, seed) if assign == "random" else [True] * n
    if bset.kind == "planar":
        resize = resize or protocols.resizer(protocol.short_side)
    est, keys = [], []
    for p, db_first in zip(bset.pairs, draws):
        if bset.kind == "planar":
            fa, fb, S_a, S_b, size = predict(query, db, p.path1, p.pathk, db_first,
                                             query_keypoints, map_keypoints, resize)
            est.append(scoring.planar_estimate(
                fa, fb, S_b @ p.H @ np.linalg.inv(S_a), size, orders=orders,
                ransac_px=protocol.ransac_px, estimator=protocol.estimator))
            keys.append({"seq": p.seq, "k": p.k, "db_image": 1 if db_first else p.k})
        else:
            fa, fb, S_0, S_1, _ = predict(query, db, p.path0, p.path1, db_first,
                                          query_keypoints, map_keypoints, resize)
            est.append(scoring.pose_estimate(fa, fb, S_0 @ p.K0, S_1 @ p.K1, p.T_0to1,
                                             orders=pose_orders, threshold=pose_threshold,
                                             pool=_pool(), estimator=pose_estimator))
            keys.append({"scene": p.scene, "name0": p.name0, "name1": p.name1,
                         "db_image": 0 if db_first else 1})
        if progress:
            progress(1)
    scored = scoring.score_planar(est) if bset.kind == "planar" else scoring.score_pose(est)
    return [{**k, **r} for k, r in zip(keys, scored)]


def score_planar_features(feats_a, feats_b, Hs, sizes, *, orders=1, protocol=None,
                          seed=0):
    """Records of features the caller extracted: feats_a / feats_b [P] api dicts, Hs
    [P, 3, 3] (a -> b pixels), sizes [P] (w, h) of image a."""
    protocol = protocol or protocols.PROTOCOLS["asymloc"]
    return scoring.score_planar([
        scoring.planar_estimate(fa, fb, H, size, orders=orders, seed=seed,
                                ransac_px=protocol.ransac_px, estimator=protocol.estimator)
        for fa, fb, H, size in zip(feats_a, feats_b, Hs, sizes)])
