"""The localisation protocol: teacher-built map, student queries, recall at
(0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) and the median errors.

The map and the query's pose come from deploy/localize.py (pycolmap triangulation or
DLT; pycolmap PnP). The manifest (`load_manifest`, docs/evaluation.md) gives the
database cameras and poses, the database pairs, the queries' cameras and retrieval and,
optionally, their ground-truth poses; every image is checked before anything runs.
"""

from __future__ import annotations

import os

import numpy as np

from asymloc_jax.deploy.localize import (build_map, build_map_pycolmap, load_colmap_model,
                                         localize_query)

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def pose_error(est, gt):
    """(position error m, orientation error deg) between cam_from_world poses."""
    if est is None:
        return np.inf, np.inf
    (R, t), (Rg, tg) = est, gt
    c, cg = -R.T @ t, -Rg.T @ tg
    cos = np.clip((np.trace(R.T @ Rg) - 1) / 2, -1, 1)
    return float(np.linalg.norm(c - cg)), float(np.degrees(np.arccos(cos)))


def recall(errors):
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    return {f"({m}m,{d}deg)": float(100 * np.mean((e[:, 0] <= m) & (e[:, 1] <= d)))
            for m, d in THRESHOLDS}


def error_summary(errors):
    """[(position m, rotation deg)] per query -> {"queries", "localized" (a pose was
    estimated), "median_position_m", "median_rotation_deg"} over all queries (a query
    without a pose counts as an infinite error, so the medians are inf when half or
    more failed)."""
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    med = np.median(e, axis=0) if len(e) else np.array([np.inf, np.inf])
    return {"queries": int(len(e)), "localized": int(np.sum(np.isfinite(e[:, 0]))),
            "median_position_m": float(med[0]), "median_rotation_deg": float(med[1])}


def results_table(res):
    """Markdown: recall at each threshold and the median errors (res: run()'s output)."""
    s = res.get("summary")
    lines = ["| queries | localized | map points | " + " | ".join(
        f"recall {k} %" for k in res.get("recall", {})) + " | median position | "
        "median rotation |", "|---" * (5 + len(res.get("recall", {}))) + "|"]
    if s is None:
        lines.append(f"| {len(res['poses'])} | "
                     f"{sum(v is not None for v in res['poses'].values())} | "
                     f"{res['num_points']} | no ground-truth query poses: no recall | - |")
        return "\n".join(lines[:1] + ["|---|---|---|---|"] + lines[2:])
    lines.append(f"| {s['queries']} | {s['localized']} | {res['num_points']} | " + " | ".join(
        f"{v:.1f}" for v in res["recall"].values()) +
        f" | {100 * s['median_position_m']:.1f} cm | {s['median_rotation_deg']:.2f} deg |")
    return "\n".join(lines)


def run(teacher, student, db_images, db_cams, db_poses, db_pairs, queries, q_cams,
        retrieval, q_poses=None, max_keypoints=4096, triangulation="pycolmap",
        map_dir=None):
    """End to end. Dicts keyed by image name; retrieval: {query: [db names]}.

    triangulation: "pycolmap" (COLMAP's triangulator, build_map_pycolmap; its database
    and model go to map_dir, or to a temporary folder that is removed afterwards) or
    "dlt" (build_map). Returns {"num_points", "poses": {query: (R, t) or None}} and,
    with q_poses, "errors" {query: (position m, rotation deg)}, "recall" and "summary"
    (error_summary).
    """
    import tempfile

    from tqdm import tqdm

    db_feats = {n: teacher.extract(img, max_keypoints)
                for n, img in tqdm(db_images.items(), desc="map features", unit="img")}
    if triangulation == "pycolmap":
        if map_dir is not None:
            the_map = build_map_pycolmap(db_feats, db_cams, db_poses, db_pairs, map_dir)
        else:
            with tempfile.TemporaryDirectory(prefix="asymloc_map_") as tmp:
                the_map = build_map_pycolmap(db_feats, db_cams, db_poses, db_pairs, tmp)
    elif triangulation == "dlt":
        the_map = build_map(db_feats, db_cams, db_poses, db_pairs)
    else:
        raise ValueError(f"unknown triangulation {triangulation!r} (pycolmap or dlt)")
    out = {"num_points": len(the_map["points"]), "poses": {}}
    errs = {}
    for n, img in tqdm(queries.items(), desc="queries", unit="img"):
        est = localize_query(student.extract(img, max_keypoints), q_cams[n], retrieval[n],
                             db_feats, the_map)
        out["poses"][n] = est
        if q_poses is not None and n in q_poses:
            errs[n] = pose_error(est, q_poses[n])
    if q_poses is not None:
        out["recall"] = recall(list(errs.values()))
        out["errors"] = errs
        out["summary"] = error_summary(list(errs.values()))
    return out


def load_manifest(path, colmap_model=None):
    """JSON manifest (docs/evaluation.md has an example): {"db": [{"name", "K", "width",
    "height", "R", "t"}], "queries": [{"name", "K", "width", "height", optional "R",
    "t"}], "db_pairs": [[a, b], ...], "retrieval": {query: [db names]}} (db_pairs
    default: all db pairs; retrieval default: every db image for every query). K is
    3x3 in the package's pixel-centre convention, (R, t) cam_from_world (x_cam = R
    x_world + t, t in metres). Names are paths below the image root (--data).

    With colmap_model (a COLMAP model folder) the database cameras and poses come from
    the model (load_colmap_model) and the manifest's "db" may be left out. A missing
    file, bad JSON, a missing key or a malformed matrix is refused naming the manifest
    and the entry.
    """
    import json

    from asymloc_jax.cli import BadInput

    try:
        with open(path) as f:
            m = json.load(f)
    except FileNotFoundError:
        raise BadInput(f"manifest {path} does not exist") from None
    except (OSError, ValueError) as e:
        raise BadInput(f"manifest {path}: not readable JSON ({e})") from None
    if not isinstance(m, dict) or not isinstance(m.get("queries"), list) or not m["queries"]:
        raise BadInput(f"manifest {path}: needs a non-empty \"queries\" list")

    def matrix(d, key, shape, where):
        try:
            a = np.array(d[key], float)
        except KeyError:
            raise BadInput(f"manifest {path}: {where} has no {key!r}") from None
        except (TypeError, ValueError):
            raise BadInput(f"manifest {path}: {where} {key!r} is not numeric") from None
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise BadInput(f"manifest {path}: {where} {key!r} must be {shape} finite "
                           f"numbers, got shape {a.shape}")
        return a

    def entries(items, section, need_pose):
        cams_, poses_ = {}, {}
        for i, d in enumerate(items):
            where = f"{section}[{i}]"
            if not isinstance(d, dict) or "name" not in d:
                raise BadInput(f"manifest {path}: {where} has no \"name\"")
            where = f"{section}[{i}] ({d['name']})"
            for key in ("width", "height"):
                if not isinstance(d.get(key), int) or d[key] < 1:
                    raise BadInput(f"manifest {path}: {where} needs a positive integer "
                                   f"{key!r}")
            cams_[d["name"]] = {"K": matrix(d, "K", (3, 3), where), "width": d["width"],
                                "height": d["height"]}
            if need_pose or "R" in d or "t" in d:
                poses_[d["name"]] = (matrix(d, "R", (3, 3), where),
                                     matrix(d, "t", (3,), where))
        return cams_, poses_

    if colmap_model is not None:
        db_cams, db_poses = load_colmap_model(colmap_model)
    elif not isinstance(m.get("db"), list) or not m["db"]:
        raise BadInput(f"manifest {path}: no \"db\" entries (or pass a COLMAP model)")
    else:
        db_cams, db_poses = entries(m["db"], "db", True)
    q_cams, q_poses = entries(m["queries"], "queries", False)
    names = sorted(db_cams)
    pairs = m.get("db_pairs") or [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    for i, pr in enumerate(pairs):
        if len(pr) != 2 or any(n not in db_cams for n in pr):
            raise BadInput(f"manifest {path}: db_pairs[{i}] {pr!r} does not name two "
                           "database images")
    retrieval = m.get("retrieval") or {n: names for n in q_cams}
    for q in q_cams:
        bad = [n for n in retrieval.get(q, []) if n not in db_cams]
        if q not in retrieval or bad:
            raise BadInput(f"manifest {path}: retrieval for query {q!r} "
                           + (f"names unknown database images {bad[:3]}" if bad
                              else "is missing"))
    return db_cams, db_poses, pairs, q_cams, retrieval, q_poses or None


def check_images(root, manifest):
    """Refuses (naming it) a database or query image of a loaded manifest that is not
    a file below `root`, before any model runs."""
    from asymloc_jax.cli import BadInput

    db_cams, _, _, q_cams, _, _ = manifest
    for n in list(db_cams) + list(q_cams):
        p = os.path.join(root, n)
        if not os.path.isfile(p):
            raise BadInput(f"image {p} of the manifest does not exist")


