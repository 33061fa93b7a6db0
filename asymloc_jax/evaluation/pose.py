"""Relative-pose evaluation (ScanNet-1500 / MegaDepth-1500 / YFCC protocols,
docs/evaluation.md 4 and 7): the pair files' readers, and `evaluate_pairs`, which runs
them through the one runner (evaluation/runner.py: OpenCV essential matrix or PoseLib,
errors scored by evaluation/scoring.py) and reports AUC at 5/10/20 degrees.

Conventions: T_0to1 maps camera-0 coordinates to camera-1 coordinates; keypoints are
pixels of the (resized) images with the pixel-centre convention, K scaled to the resize.
"""

from __future__ import annotations

import json
import os

import numpy as np


# ----------------------------------------------------------------------------- pair files
def read_superglue_pairs(path):
    """SuperGlue 38-field text: name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16) per line."""
    pairs = []
    for i, line in enumerate(open(path)):
        f = line.split()
        if not f:
            continue
        if len(f) != 38:
            raise ValueError(f"{path}:{i + 1}: expected 38 fields, got {len(f)}")
        v = np.array(f[4:], np.float64)
        pairs.append({"name0": f[0], "name1": f[1], "rot0": int(f[2]), "rot1": int(f[3]),
                      "K0": v[:9].reshape(3, 3), "K1": v[9:18].reshape(3, 3),
                      "T_0to1": v[18:].reshape(4, 4)})
    return pairs


def read_loftr_scannet(test_npz, intrinsics_npz):
    """LoFTR's ScanNet-1500 test.npz + intrinsics.npz (K for 640x480)."""
    t = np.load(test_npz, allow_pickle=True)
    K = np.load(intrinsics_npz, allow_pickle=True)
    pairs = []
    for name, rel in zip(t["name"], t["rel_pose"]):
        scene = f"scene{int(name[0]):04d}_{int(name[1]):02d}"
        T = np.eye(4)
        T[:3] = np.asarray(rel, np.float64).reshape(3, 4)
        pairs.append({"name0": f"{scene}/color/{int(name[2])}.jpg",
                      "name1": f"{scene}/color/{int(name[3])}.jpg", "rot0": 0, "rot1": 0,
                      "K0": K[scene], "K1": K[scene], "T_0to1": T, "K_size": (640, 480)})
    return pairs


def read_loftr_megadepth(paths):
    """LoFTR MegaDepth-1500 scene_info npz files (poses world->camera, K original res)."""
    out = []
    for path in paths:
        d = np.load(path, allow_pickle=True)
        for info in d["pair_infos"]:
            (i, j) = info[0]
            T = d["poses"][j] @ np.linalg.inv(d["poses"][i])
            out.append({"name0": str(d["image_paths"][i]), "name1": str(d["image_paths"][j]),
                        "rot0": 0, "rot1": 0, "K0": np.asarray(d["intrinsics"][i], float),
                        "K1": np.asarray(d["intrinsics"][j], float), "T_0to1": T})
    return out


def read_xfeat_megadepth(path):
    """XFeat's megadepth_1500.json (K at original resolution)."""
    out = []
    for d in json.load(open(path)):
        out.append({"name0": d["pair_names"][0], "name1": d["pair_names"][1], "rot0": 0,
                    "rot1": 0, "K0": np.array(d["K0"]), "K1": np.array(d["K1"]),
                    "T_0to1": np.array(d["T_0to1"])})
    return out


def pose_set(pairs, image_root):
    """Reader dicts -> sets.PoseSet, every image checked before any pair is matched;
    intrinsics given for another size (`K_size`, LoFTR ScanNet) scaled to the stored
    image's."""
    import cv2

    from asymloc_jax.cli import BadInput
    from asymloc_jax.evaluation import protocols, sets

    missing = sorted({n for p in pairs for n in (p["name0"], p["name1"])
                      if not os.path.isfile(os.path.join(image_root, n))})
    if missing:
        raise BadInput(f"{len(missing)} image(s) of the pairs are missing below "
                       f"{image_root}: {', '.join(missing[:10])}"
                       f"{' ...' if len(missing) > 10 else ''}")
    out = []
    for p in pairs:
        paths = [os.path.join(image_root, p[n]) for n in ("name0", "name1")]
        Ks = []
        for path, K in zip(paths, (p["K0"], p["K1"])):
            img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise BadInput(f"pose pairs: image {path} cannot be decoded")
            ks = p.get("K_size", (img.shape[1], img.shape[0]))
            Ks.append(protocols.scale_matrix(img.shape[1] / ks[0], img.shape[0] / ks[1])
                      @ np.asarray(K, np.float64))
        scene = p["name0"].split("/")[0] if "/" in p["name0"] else "pairs"
        out.append(sets.PosePair(scene, p["name0"], p["name1"], *paths, Ks[0], Ks[1],
                                 np.asarray(p["T_0to1"], np.float64)))
    return sets.PoseSet("pose", tuple(out))


def pose_summary(errors, thresholds=(5, 10, 20)):
    from asymloc_jax.evaluation import stats

    auc = stats.error_auc(errors, thresholds)
    return {**{f"auc@{t}": v for t, v in auc.items()}, "num_pairs": len(errors),
            "failures": int(np.sum(~np.isfinite(errors)))}


def evaluate_pairs(query, db, pairs, image_root, *, resize=(640, 480), threshold=0.5,
                   max_keypoints=4096, progress=True, estimator="opencv"):
    """image 0 -> db model (map), image 1 -> query model; `resize` (w, h) or None.
    Returns {"overall": pose_summary, "pairs": the runner's records}; a missing or
    undecodable image is refused before any pair is matched."""
    from tqdm import tqdm

    from asymloc_jax.evaluation import protocols, runner

    bset = pose_set(pairs, image_root)
    with tqdm(total=len(bset.pairs), desc="pose pairs", disable=not progress) as bar:
        recs = runner.run_set(query, db, bset, query_keypoints=max_keypoints,
                              map_keypoints=max_keypoints, pose_orders=1,
                              pose_threshold=threshold, assign="fixed",
                              resize=protocols.resizer(resize), progress=bar.update,
                              pose_estimator=estimator)
    return {"overall": pose_summary(np.array([r["error"] for r in recs])), "pairs": recs}
