"""The HPatches protocol: any query x map pairing on HPatches-layout sequences (the
layout: evaluation/sets.py), through the one runner, with the SiLK / SuperPoint resizes."""

from __future__ import annotations


RESIZES = {"short480": 480, "480x640": (640, 480), "none": None}


def evaluate(query, db, root, *, assign="random", seed=0, resize="short480",
             max_keypoints=4096, ransac_threshold=3.0, progress=True,
             db_keypoints=None, ransac_orders=1, estimator="ransac", thresholds=(1, 3, 5)):
    """Returns {"overall": {...}, "i": {...}, "v": {...}, "pairs": [...]} through the
    one runner (evaluation/runner.py) on the set below `root` (sets.planar_set: every
    image and ground-truth file is checked before the first pair is matched), or on
    `root` itself when it is that sets.PlanarSet already.

    The query extracts `max_keypoints`, the map `db_keypoints` (default the same).
    `resize`: short480 (short side 480), 480x640 (every image) or none. `ransac_orders`
    > 1 averages every pair's metrics over that many orders of its matches.
    `estimator` ("ransac" | "magsac") and `thresholds` (of acc@t / auc@t) come from a
    named protocol (evaluation/protocols.py) when `evaluate hpatches --protocol` gives one."""
    import dataclasses

    from tqdm import tqdm

    from asymloc_jax.cli import BadInput
    from asymloc_jax.evaluation import protocols, runner, sets, stats

    kq = max_keypoints
    kd = max_keypoints if db_keypoints is None else db_keypoints
    for name, k in (("max_keypoints", kq), ("db_keypoints", kd),
                    ("ransac_orders", ransac_orders)):
        if int(k) != k or k < 1:
            raise BadInput(f"{name} must be a positive integer, got {k!r}")
    if resize not in RESIZES:
        raise BadInput(f"unknown resize {resize!r} ({', '.join(RESIZES)})")
    bset = root if isinstance(root, sets.PlanarSet) else sets.planar_set("hpatches", root)
    proto = dataclasses.replace(protocols.PROTOCOLS["asymloc"], estimator=estimator,
                                ransac_px=ransac_threshold)
    with tqdm(total=len(bset.pairs), desc="hpatches pairs", disable=not progress) as bar:
        recs = runner.run_set(query, db, bset, query_keypoints=kq, map_keypoints=kd,
                              orders=ransac_orders, seed=seed, assign=assign,
                              protocol=proto, progress=bar.update,
                              resize=protocols.resizer(RESIZES[resize]))
    out = {"pairs": recs}
    for split in ("overall", "i", "v"):
        sel = [r for r in recs if split == "overall" or r["seq"].startswith(split + "_")]
        if sel:
            out[split] = {**stats.homography_summary(stats.pair_errors(sel), thresholds),
                          **stats.matching_summary(sel)}
    return out
