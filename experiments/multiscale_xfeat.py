r"""Multi-scale maps: a single-scale query against the teacher's map extracted at several
scales, against the paper's single-scale teacher pipeline.

    python experiments/multiscale_xfeat.py [--student [LABEL=]NAME,...] [--baseline LABEL] \
        [--scales 1,0.7071,0.5,1.4142] [--max-keypoints 2048] [--out FILE] \
        [--subpixel | --subpixel-only] [--merge score:2,equal:0] [--sets val,zoom,...] \
        [--map-keypoints 2048,4096,8192] [--ransac-orders 16]

Sets: the 328 `val` photos of ../shared/data/photos (one 240x320 pair each) under the
validation homographies (scale 0.7-1.0, tilt and rotation +-0.3 rad) and under strong
zoom (scale 0.35-0.6: B is A magnified 1.7-2.9x; tilt and rotation +-0.3 rad), the two
real HPatches sequences and the boat pair. Rows: tt (teacher query, teacher map: the
paper's teacher pipeline), tt with the multi-scale map, st (student query, teacher map)
single- and multi-scale, each with the paper's random query/map assignment per pair,
MNN, OpenCV RANSAC 3 studies. Paired differences against tt on the same pairs: acc@T on the
discordant pairs, MMA@3 with its paired standard error.

--subpixel adds the same four rows with sub-pixel keypoints on both sides (3x3
quadratic refinement, models/xfeat.sparse); --merge adds tt rows whose map merges the
scales otherwise (BUDGET:RADIUS, deploy/multiscale.py: budget "score" or "equal",
cross-scale suppression radius in input pixels; the default map is score:0).
--map-keypoints N[,N...] gives the multi-scale map rows a map of N keypoints, one set
of rows per N (the map is built offline and may keep more; the query keeps
--max-keypoints, and the single-scale rows, tt above all, keep --max-keypoints on both
sides). --ransac-orders T averages each pair's acc / AUC over T orders of its matches
(OpenCV's RANSAC samples by the order; on 10 real pairs one order's AUC@5 is mostly that
noise).
"""

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax.evaluation import studies  # noqa: E402
from asymloc_jax.deploy import multiscale  # noqa: E402
from asymloc_jax.deploy.extractor import check_scales  # noqa: E402
from asymloc_jax.deploy.feature_cache import CachedExtractor  # noqa: E402
from asymloc_jax.evaluation import hpatches  # noqa: E402

ZOOM = dict(scale=(0.35, 0.6), tilt=0.3, rotation=0.3)


SETS = ("val", "zoom", "hpatches", "boat")


def parse_merge(token):
    """'equal:2' -> ('equal', 2.0); refused naming the token."""
    budget, _, r = token.partition(":")
    try:
        return multiscale.check_budget(budget), multiscale.check_radius(r or 0)
    except ValueError as e:
        raise SystemExit(f"--merge {token!r}: {e}") from None


def parse_map_keypoints(text, default):
    """'2048,4096' -> (2048, 4096); None -> (default,); refused naming a bad value."""
    if text is None:
        return (default,)
    try:
        ks = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise SystemExit(f"--map-keypoints {text!r}: comma-separated positive integers "
                         "expected") from None
    if not ks or min(ks) < 1:
        raise SystemExit(f"--map-keypoints must be positive, got {text}")
    return ks


def parse_student(token):
    """'m=runs/ms_14k' -> ('m', 'runs/ms_14k'); a bare name is its own label."""
    label, _, name = token.rpartition("=")
    return (label or name), name


def diffs(c):
    """The three paired differences of studies.compare's result as table cells."""
    return " | ".join(f"{c[m]['diff']:+.3f} +- {c[m]['se']:.3f}"
                      for m in ("acc@3", "auc@5", "mma@3"))


def sets(shared, tmp, which=SETS):
    bad = [w for w in which if w not in SETS]
    if bad:
        raise SystemExit(f"--sets: unknown set {bad[0]!r} (known: {', '.join(SETS)})")
    out = {}
    if "val" in which or "zoom" in which:
        imgs, names = studies.val_photos(shared)
    if "val" in which:
        out["val pairs (scale 0.7-1.0)"] = hpatches.write_synthetic(
            os.path.join(tmp, "v"), imgs, names, pairs_per_seq=1, seed=0, size=studies.VAL_SIZE)
    if "zoom" in which:
        out["val pairs, strong zoom (scale 0.35-0.6)"] = hpatches.write_synthetic(
            os.path.join(tmp, "z"), imgs, names, pairs_per_seq=1, seed=1, size=studies.VAL_SIZE,
            homography=ZOOM)
    hp = os.path.join(shared, "data", "hpatches-sample")
    if "hpatches" in which and os.path.isdir(hp):
        out[studies.HPATCHES_SAMPLE] = hp
    b = studies.boat_set(os.path.join(tmp, "b"), shared) if "boat" in which else None
    if b:
        out[studies.BOAT] = b
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--student", default="asymloc-xfeat-s170k",
                    help="query model(s): NAME or LABEL=NAME, comma-separated")
    ap.add_argument("--baseline", default=None,
                    help="a --student label every other student is compared with")
    ap.add_argument("--subpixel-only", action="store_true",
                    help="only the sub-pixel rows (and the integer tt reference)")
    ap.add_argument("--scales", default="1,0.7071,0.5,1.4142")
    ap.add_argument("--shared", default=studies.DEFAULT_SHARED)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--out", default=None)
    ap.add_argument("--subpixel", action="store_true")
    ap.add_argument("--merge", default="", help="extra map merges, e.g. score:2,equal:0")
    ap.add_argument("--sets", default="val,zoom,hpatches,boat")
    ap.add_argument("--map-keypoints", default=None,
                    help="keypoints of the multi-scale map, comma-separated for several "
                         "(default --max-keypoints)")
    studies.add_ransac_orders_arg(ap)
    a = ap.parse_args(argv)
    kmaps = parse_map_keypoints(a.map_keypoints, a.max_keypoints)
    scales = check_scales(a.scales)
    merges = [parse_merge(t) for t in a.merge.split(",") if t]
    k = a.max_keypoints
    students = dict(parse_student(t) for t in a.student.split(",") if t)
    if a.baseline is not None and a.baseline not in students:
        raise SystemExit(f"--baseline {a.baseline!r} is not one of the --student labels "
                         f"{sorted(students)}")
    modes = (True,) if a.subpixel_only else (False, True) if a.subpixel else (False,)
    ref = CachedExtractor(asymloc_jax.load_extractor("xfeat", subpixel=False))
    rows = {"tt": (ref, ref)}  # the paper's teacher pipeline: every difference is to it
    map_k = {}  # row label -> the multi-scale map's keypoint budget
    map_tag = (lambda km: f", {km} map keypoints") if kmaps != (k,) else (lambda km: "")
    for sp in modes:
        tag = ", sub-pixel" if sp else ""
        teacher = ref if not sp else CachedExtractor(
            asymloc_jax.load_extractor("xfeat", subpixel=True))
        ms_map = CachedExtractor(asymloc_jax.load_extractor("xfeat", scales=scales,
                                                            subpixel=sp))
        rows[f"tt{tag}"] = (teacher, teacher)
        for km in kmaps:
            rows[f"tt{tag}, map at {a.scales}{map_tag(km)}"] = (teacher, ms_map)
            map_k[f"tt{tag}, map at {a.scales}{map_tag(km)}"] = km
        for label, name in students.items():
            q = CachedExtractor(asymloc_jax.load_extractor(name, subpixel=sp))
            who = f"st[{label}]" if len(students) > 1 else "st"
            rows[f"{who}{tag}"] = (q, teacher)
            for km in kmaps:
                rows[f"{who}{tag}, map at {a.scales}{map_tag(km)}"] = (q, ms_map)
                map_k[f"{who}{tag}, map at {a.scales}{map_tag(km)}"] = km
        if not sp:
            for budget, r in merges:
                m = CachedExtractor(asymloc_jax.load_extractor(
                    "xfeat", scales=scales, scale_budget=budget, scale_nms=r))
                rows[f"tt, map at {a.scales} ({budget} budget, nms {r:g} px)"] = (
                    teacher, m)
    who = ", ".join(f"{lab}={n}" for lab, n in students.items())
    lines = [f"query {who} (st) or xfeat (tt); map xfeat; {k} keypoints; "
             f"differences against tt (integer keypoints, single scale)"
             + (f"; homography metrics over {a.ransac_orders} RANSAC orders"
                if a.ransac_orders > 1 else "") + "\n",
             "| set | pairing | pairs | acc@1 | acc@3 | acc@5 | AUC@5 | MMA@3 | "
             "d acc@3 vs tt (+- s.e.) | d AUC@5 vs tt (+- s.e.) | d MMA@3 vs tt (+- s.e.) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    paired = []
    with tempfile.TemporaryDirectory() as tmp:
        for set_name, root in sets(a.shared, tmp, a.sets.split(",")).items():
            res = {label: studies.evaluate_pairing(q, d, root, k, db_keypoints=map_k.get(label),
                                              ransac_orders=a.ransac_orders)
                   for label, (q, d) in rows.items()}
            for label, m in res.items():
                lines.append(f"| {set_name} | {label} | {m['num_pairs']} | "
                             f"{m['acc@1']:.3f} | {m['acc@3']:.3f} | {m['acc@5']:.3f} | "
                             f"{m['auc@5']:.3f} | {m['mma@3']:.3f} | "
                             + diffs(studies.compare(m["pairs"], res["tt"]["pairs"])) + " |")
            print(lines[-1], flush=True)
            if a.baseline is not None:
                b = f"st[{a.baseline}]"
                for label in res:
                    if label.startswith("st[") and not label.startswith(b):
                        same = b + label[label.index("]") + 1:]
                        c = studies.compare(res[label]["pairs"], res[same]["pairs"])
                        paired.append(f"| {set_name} | {label} - {same} | {diffs(c)} |")
            for label, km in map_k.items():  # each other map budget against the first
                if km != kmaps[0]:
                    same = label.replace(map_tag(km), map_tag(kmaps[0]))
                    c = studies.compare(res[label]["pairs"], res[same]["pairs"])
                    paired.append(f"| {set_name} | {label} - {same} | {diffs(c)} |")
    if paired:
        against = " and ".join(
            ([f"each student against {a.baseline}"] if a.baseline is not None else [])
            + ([f"each map against the {kmaps[0]}-keypoint one"] if len(kmaps) > 1 else []))
        lines += ["", f"Paired, {against}, in the same pairing:", "",
                  "| set | difference | d acc@3 (+- s.e.) | d AUC@5 (+- s.e.) | "
                  "d MMA@3 (+- s.e.) |", "|---|---|---|---|---|"] + paired
    studies.emit("\n".join(lines), a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
