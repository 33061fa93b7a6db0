r"""Benchmarks for any query model x database model pairing.

    python -m asymloc_jax.evaluate hpatches --query xfeat-student-workdir --db xfeat \
        --data path/to/hpatches-sequences-release [--assign random] [--out results.json]

    python -m asymloc_jax.evaluate pose --query Q --db xfeat --data scannet_test_images \
        --pairs scannet_test_pairs_with_gt.txt [--pose-threshold 0.5]

    python -m asymloc_jax.evaluate compare --models a=asymloc-xfeat-s170k \
        b=csd-xfeat-s170k --baseline b --bench real [--out results/real]

Each subcommand has its own options (`evaluate SUBCOMMAND --help`); one it does not
honour is refused. `compare` (evaluation/compare.py) runs several models pair by pair
on the real benchmark or the validation pairs.

MODEL is a preset / shipped name (`xfeat`) or a training workdir. Query features come
from --query, map features from --db. HPatches: `--assign random` draws per pair (seeded)
which image goes to the db model as the paper does; `--assign fixed` keeps image 1 on the
db side. Resize: short side 480 (SiLK) by default, `--resize 480x640` (SuperPoint) or
`none`. Metrics: MNN, OpenCV RANSAC 3 px, mean corner error, accuracy and AUC at
1/3/5 px, overall and for i_ / v_ sequences. Pose: image 0 of each pair goes to the db
model, image 1 to the query model; K scaled to the resize; OpenCV essential matrix +
recoverPose; AUC of max(rotation, translation) error at 5/10/20 degrees. IMC: the
IMC2022 train-folder layout (asymloc_jax/evaluation/imc.py), mAA over 10 threshold pairs,
`--max-pairs` random subsets per scene (seeded) as the paper does.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from asymloc_jax import cli, outputs
from asymloc_jax.evaluation import hpatches, protocols, sets
from asymloc_jax.cli import BadInput


def _models(sp, query_default="asymloc-xfeat-s170k"):
    sp.add_argument("--query", default=query_default,
                    help="query-side model: shipped name, preset or workdir "
                         "(default: the shipped asymloc-xfeat-s170k student)")
    sp.add_argument("--db", default="xfeat",
                    help="map-side model (default: the pretrained XFeat teacher)")
    sp.add_argument("--db-scales", default="1",
                    help="the map side's image scales, e.g. 1,0.7071,0.5,1.4142 (a "
                         "multi-scale map; the query stays single-scale)")
    sp.add_argument("--max-keypoints", type=int, default=None,
                    help="keypoints per image (default 4,096, or hpatches --protocol's)")
    sp.add_argument("--out", default=None, help="results JSON (written atomically)")


def parser():
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.evaluate",
                                 description="Benchmarks for any query x map pairing; "
                                 "`compare` runs several models on the real or val pairs.")
    sub = ap.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    h = sub.add_parser("hpatches", help="homographies on HPatches-layout sequences")
    _models(h)
    h.add_argument("--data", required=True, help="HPatches-format folder")
    h.add_argument("--protocol", default=None, choices=sorted(protocols.PROTOCOLS),
                   help="a named protocol (evaluation/protocols.py): sets --resize, the "
                        "keypoint budget (unless --max-keypoints), the estimator and the "
                        "reported thresholds (xfeat: native, 4,096, MAGSAC++, MHA@3/5/7; "
                        "silk: short side 480, AUC@1/3/5)")
    h.add_argument("--assign", choices=["random", "fixed"], default="random")
    h.add_argument("--seed", type=int, default=0)
    h.add_argument("--resize", default="short480", choices=sorted(hpatches.RESIZES))
    h.add_argument("--db-keypoints", type=int, default=None,
                   help="the map side's keypoint budget (default --max-keypoints; the "
                        "query keeps --max-keypoints)")
    h.add_argument("--ransac-threshold", type=float, default=3.0)
    h.add_argument("--ransac-orders", type=int, default=1,
                   help="average each pair's homography metrics over this many orders of "
                        "its matches (OpenCV's RANSAC sampling depends on the order; 1 = "
                        "the protocol's single estimate)")
    p = sub.add_parser("pose", help="relative pose AUC on a pairs file")
    _models(p)
    p.add_argument("--data", required=True, help="the image root of the pairs file")
    p.add_argument("--pairs", required=True,
                   help="SuperGlue 38-field .txt (ScanNet, YFCC, Strecha), XFeat "
                        "megadepth_1500.json, LoFTR MegaDepth scene-info npz "
                        "(comma-separated) or LoFTR ScanNet test.npz (with --intrinsics)")
    p.add_argument("--intrinsics", default=None, help="LoFTR intrinsics.npz")
    p.add_argument("--estimator", choices=["opencv", "poselib"], default="opencv",
                   help="OpenCV essential matrix or PoseLib")
    p.add_argument("--pose-resize", default="640x480",
                   help="WxH the images are resized to, or none")
    p.add_argument("--pose-threshold", type=float, default=0.5,
                   help="RANSAC threshold in pixels (LoFTR 0.5, SuperGlue 1.0)")
    m = sub.add_parser("imc", help="IMC2022 train-folder layout, mAA")
    _models(m)
    m.add_argument("--data", required=True, help="IMC2022 train folder")
    m.add_argument("--max-pairs", type=int, default=None, help="random subset size per scene")
    m.add_argument("--seed", type=int, default=0)
    lo = sub.add_parser("localize", help="student queries against a teacher-built map")
    _models(lo)
    lo.add_argument("--data", required=True, help="the image root of the manifest's names")
    lo.add_argument("--manifest", required=True, help="JSON manifest (docs/evaluation.md)")
    lo.add_argument("--poses-out", default=None,
                    help="hloc-style results txt, one `name qw qx qy qz tx ty tz` per query")
    lo.add_argument("--colmap-model", default=None, help="an existing COLMAP model giving "
                    "the database cameras and poses (re-triangulated with the --db "
                    "model's features)")
    lo.add_argument("--triangulation", choices=["pycolmap", "dlt"], default="pycolmap",
                    help="COLMAP's triangulator (pycolmap) or DLT per match")
    lo.add_argument("--map-dir", default=None, help="keep the COLMAP database and "
                    "triangulated model here (default: a temporary folder, removed)")
    c = sub.add_parser("compare", help="several models, tt / st / ss, paired, on the "
                       "real pairs or the val pairs (evaluation/compare.py)")
    c.add_argument("--models", nargs="+", action="extend", required=True,
                   metavar="LABEL=MODEL[:OPT=V...]",
                   help="options: keypoints, subpixel, map_scales, map_rotations, "
                        "map_keypoints, map_subpixel (evaluation/compare.py)")
    c.add_argument("--baseline", default=None, metavar="LABEL",
                   help="compare every model's st with this model's st, pair by pair")
    c.add_argument("--groups", nargs="+", default=None, metavar="NAME=LABEL,LABEL",
                   help="methods over seeds: one label per seed, in the same seed order "
                        "in every group; each group's st against --group-baseline's, "
                        "pair by pair, with the seeds' spread (stats.seed_group_difference)")
    c.add_argument("--group-baseline", default=None, metavar="NAME")
    c.add_argument("--bench", default="real", choices=["real", "val", "planar", "pose"])
    c.add_argument("--shared", default=None,
                   help="the folder holding data/ (default: ../shared beside the "
                        "repository, else ./shared)")
    c.add_argument("--images", default=None, metavar="DIR",
                   help="with --bench val: the val protocol's synthetic pairs built from "
                        "this folder of your own photos (one pair per image file)")
    c.add_argument("--teacher", default="xfeat", help="the map model (default XFeat)")
    c.add_argument("--protocol", default="asymloc", choices=["asymloc", "xfeat", "silk"],
                   help="the homography protocol (evaluation/protocols.py): asymloc = "
                        "native size, 2,048 keypoints, RANSAC, AUC@5 / acc@3 / MMA@3; "
                        "xfeat = native, 4,096, MAGSAC++, MHA@3/5/7; silk = short side "
                        "480, RANSAC, AUC@1/3/5")
    c.add_argument("--keypoints", type=int, default=None,
                   help="keypoints per image (default: the protocol's)")
    c.add_argument("--ransac-orders", type=int, default=16,
                   help="homographies: RANSAC runs per pair, each on another order of "
                        "its matches, averaged (OpenCV's sampling follows the order)")
    c.add_argument("--pose-orders", type=int, default=4,
                   help="poses: the same for the essential matrix (each takes 10-100 ms)")
    c.add_argument("--pose-threshold", type=float, default=1.0,
                   help="essential-matrix RANSAC threshold in pixels")
    c.add_argument("--seed", type=int, default=0, help="the map / query assignment's seed")
    c.add_argument("--cache", default=None, help="feature cache folder (default "
                   "~/.cache/asymloc_jax/compare or $ASYMLOC_CACHE_DIR/compare)")
    c.add_argument("--out", default=None, help="writes OUT.md and OUT.json")
    c.add_argument("--no-progress", action="store_true")
    g = sub.add_parser("diagnose", help="where a model's features part from the "
                       "teacher's: detector agreement, descriptor fidelity, the swap, "
                       "objective values (evaluation/diagnose.py)")
    g.add_argument("--models", nargs="+", action="extend", required=True,
                   metavar="LABEL=MODEL")
    g.add_argument("--baseline", default=None, metavar="LABEL",
                   help="every model's paired difference from this model")
    g.add_argument("--bench", default="val", choices=["val", "real"],
                   help="the planar pairs of the bench (real: its planar sets)")
    g.add_argument("--shared", default=None, help="the folder holding data/")
    g.add_argument("--teacher", default="xfeat")
    g.add_argument("--keypoints", type=int, default=2048)
    g.add_argument("--ransac-orders", type=int, default=16)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--no-objectives", action="store_true",
                   help="skip the objective values (the slowest part)")
    g.add_argument("--cache", default=None, help="folder of the val pairs (as compare)")
    g.add_argument("--out", default=None, help="writes OUT.md and OUT.json")
    g.add_argument("--no-progress", action="store_true")
    return ap


def _diagnose_main(args):
    from asymloc_jax.evaluation import compare, diagnose

    specs = compare.parse_models(args.models)
    if any(s.describe() != s.model for s in specs):
        raise BadInput("diagnose takes LABEL=MODEL without options")
    for name, v in (("--keypoints", args.keypoints), ("--ransac-orders", args.ransac_orders)):
        if v < 1:
            raise BadInput(f"{name} must be a positive integer, got {v}")
    if args.out and os.path.isdir(args.out):
        raise BadInput(f"--out {args.out} is a folder; give a file stem (OUT.md, OUT.json)")
    res = diagnose.run({s.label: s.model for s in specs}, args.bench,
                       shared=args.shared or sets.default_shared(),
                       cache_dir=args.cache or compare.default_cache(),
                       teacher=args.teacher, keypoints=args.keypoints,
                       orders=args.ransac_orders, seed=args.seed, baseline=args.baseline,
                       with_objectives=not args.no_objectives,
                       progress=not args.no_progress)
    from asymloc_jax.reporting.markdown import diagnose_report

    md = diagnose_report(res, args.baseline)
    if args.out:
        with outputs.atomic_path(args.out + ".md") as tmp, open(tmp, "w") as f:
            f.write(md)
        outputs.write_json(args.out + ".json", res)
    print(md, end="")
    return 0


def _groups(items):
    """['asymloc=a0,a1', ...] -> {'asymloc': ['a0', 'a1']}; malformed items refused."""
    out = {}
    for item in items or ():
        name, eq, labels = item.partition("=")
        if not eq or not name or not labels or name in out:
            raise BadInput(f"--groups takes NAME=LABEL,LABEL... once per name, got {item!r}")
        out[name] = [lb for lb in labels.split(",") if lb]
    return out or None


def _compare_main(args):
    from asymloc_jax.evaluation import compare

    specs = compare.parse_models(args.models)
    cache = args.cache or compare.default_cache()
    if args.out and os.path.isdir(args.out):
        raise BadInput(f"--out {args.out} is a folder; give a file stem (OUT.md, OUT.json)")
    res = compare.run(specs, args.bench, shared=args.shared or sets.default_shared(),
                      cache_dir=cache, teacher=args.teacher, keypoints=args.keypoints,
                      orders=args.ransac_orders, pose_orders=args.pose_orders,
                      pose_threshold=args.pose_threshold,
                      seed=args.seed, baseline=args.baseline,
                      progress=not args.no_progress, images=args.images,
                      protocol=args.protocol, method_groups=_groups(args.groups),
                      group_baseline=args.group_baseline)
    from asymloc_jax.reporting.markdown import compare_report

    print(compare.write(res, args.out, compare_report(res)), end="")
    return 0


def main(argv=None):
    args = parser().parse_args(argv)
    if args.benchmark == "compare":
        return _compare_main(args)
    if args.benchmark == "diagnose":
        return _diagnose_main(args)
    import asymloc_jax

    if args.max_keypoints is None and not (args.benchmark == "hpatches" and args.protocol):
        args.max_keypoints = 4096
    if args.out and os.path.isdir(args.out):
        raise BadInput(f"--out {args.out} is a folder; give a .json file path")
    if args.benchmark == "hpatches":  # every image and ground truth, before any model
        hp_set = sets.planar_set("hpatches", args.data)
    if args.benchmark == "localize":  # the manifest and every image, before any model
        from asymloc_jax.deploy.localize import write_poses
        from asymloc_jax.evaluation import localize

        manifest = localize.load_manifest(args.manifest, args.colmap_model)
        localize.check_images(args.data, manifest)

    from asymloc_jax.models.extractor import check_scales

    try:
        db_scales = check_scales(args.db_scales)
    except ValueError as e:
        raise BadInput(f"--db-scales: {e}") from None
    q = asymloc_jax.load_extractor(args.query)
    d = q if args.db == args.query and db_scales == (1.0,) else \
        asymloc_jax.load_extractor(args.db, scales=db_scales)
    if args.benchmark == "pose":
        return _pose_main(args, q, d)
    if args.benchmark == "localize":
        from asymloc_jax import data

        db_cams, db_poses, pairs, q_cams, retrieval, q_poses = manifest
        read = lambda names: {n: data.read_image(os.path.join(args.data, n))  # noqa: E731
                              for n in names}
        res = localize.run(d, q, read(db_cams), db_cams, db_poses, pairs, read(q_cams),
                           q_cams, retrieval, q_poses, args.max_keypoints,
                           triangulation=args.triangulation, map_dir=args.map_dir)
        if args.poses_out:
            with outputs.atomic_path(args.poses_out) as tmp:
                write_poses(tmp, res["poses"])
        print(localize.results_table(res))
        res["poses"] = {k: None if v is None else {"R": np.asarray(v[0]).tolist(),
                                                   "t": np.asarray(v[1]).tolist()}
                        for k, v in res["poses"].items()}
        if "errors" in res:
            res["errors"] = {k: {"position_m": _finite(e[0]), "rotation_deg": _finite(e[1])}
                             for k, e in res["errors"].items()}
            res["summary"] = {k: _finite(v) for k, v in res["summary"].items()}
        res.update(query=args.query, db=args.db, benchmark="localize",
                   db_scales=list(db_scales), max_keypoints=args.max_keypoints,
                   triangulation=args.triangulation)
        if args.out:
            outputs.write_json(args.out, res)
        return 0
    if args.benchmark == "imc":
        from asymloc_jax.evaluation import imc

        res = imc.evaluate(q, d, args.data, max_pairs=args.max_pairs, seed=args.seed,
                           max_keypoints=args.max_keypoints)
        print(f"imc mAA={res['mAA']:.3f} over {len(res['scenes'])} scenes")
        for f in res["failures"]:
            print(f"failed {f['scene']} {f['pair']}: {f['error']}", file=sys.stderr)
        res.update(query=args.query, db=args.db, benchmark="imc",
                   overall={"mAA": res["mAA"]})
        if args.out:
            outputs.write_json(args.out, res)
        return 1 if res["failures"] else 0
    kw = dict(resize=args.resize, max_keypoints=args.max_keypoints or 4096,
              ransac_threshold=args.ransac_threshold)
    thresholds = (1, 3, 5)
    if args.protocol:
        pr = protocols.get(args.protocol)
        if args.resize != "short480" and (pr.short_side is None) != (args.resize == "none"):
            raise BadInput(f"--resize {args.resize} contradicts --protocol {pr.name}")
        kw = dict(resize="none" if pr.short_side is None else "short480",
                  max_keypoints=args.max_keypoints or pr.keypoints,
                  ransac_threshold=pr.ransac_px, estimator=pr.estimator)
        thresholds = tuple(sorted({int(m[4:]) for m in pr.metrics if m[:4] in ("acc@", "auc@")}))
    res = hpatches.evaluate(q, d, hp_set, assign=args.assign, seed=args.seed,
                            db_keypoints=args.db_keypoints, ransac_orders=args.ransac_orders,
                            thresholds=thresholds, **kw)
    res["protocol"] = args.protocol
    res["query"], res["db"], res["benchmark"] = args.query, args.db, args.benchmark
    res["ransac_orders"] = args.ransac_orders
    res["db_scales"] = list(db_scales)
    res["db_keypoints"] = args.db_keypoints or args.max_keypoints
    for split in ("overall", "i", "v"):
        if split in res:
            s = res[split]
            print(f"{split:8s} pairs={s['num_pairs']:4d} " + " ".join(
                f"acc@{t}={s[f'acc@{t}']:.3f}" for t in thresholds) + " " + " ".join(
                f"auc@{t}={s[f'auc@{t}']:.3f}" for t in thresholds))
    if args.out:
        outputs.write_json(args.out, res)
    return 0


def _finite(v):
    return float(v) if np.isfinite(v) else None


def _pose_main(args, q, d):
    from asymloc_jax.evaluation import pose

    if args.pairs.endswith(".json"):
        pairs = pose.read_xfeat_megadepth(args.pairs)
    elif args.pairs.endswith(".npz") and "pair_infos" in __import__("numpy").load(
            args.pairs, allow_pickle=True).files:
        pairs = pose.read_loftr_megadepth(args.pairs.split(","))
    elif args.pairs.endswith(".npz"):
        if not args.intrinsics:
            raise BadInput("a LoFTR test.npz needs --intrinsics intrinsics.npz")
        pairs = pose.read_loftr_scannet(args.pairs, args.intrinsics)
    else:
        pairs = pose.read_superglue_pairs(args.pairs)
    resize = None if args.pose_resize == "none" else tuple(
        int(v) for v in args.pose_resize.lower().split("x"))
    res = pose.evaluate_pairs(q, d, pairs, args.data, resize=resize,
                              threshold=args.pose_threshold,
                              max_keypoints=args.max_keypoints, estimator=args.estimator)
    s = res["overall"]
    print(f"pose pairs={s['num_pairs']} failures={s['failures']} " + " ".join(
        f"auc@{t}={100 * s[f'auc@{t}']:.1f}" for t in (5, 10, 20)))
    res.update(query=args.query, db=args.db, benchmark="pose")
    if args.out:
        outputs.write_json(args.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.evaluate"))
