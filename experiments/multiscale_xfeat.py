r"""Multi-scale maps: a single-scale query against the teacher's map extracted at several
scales, against the paper's single-scale teacher pipeline.

    python experiments/multiscale_xfeat.py [--student asymloc-xfeat-s170k] \
        [--scales 1,0.7071,0.5,1.4142] [--max-keypoints 2048] [--out FILE]

Sets: the 328 `val` photos of ../shared/data/photos (one 240x320 pair each) under the
validation homographies (scale 0.7-1.0, tilt and rotation +-0.3 rad) and under strong
zoom (scale 0.35-0.6: B is A magnified 1.7-2.9x; tilt and rotation +-0.3 rad), the two
real HPatches sequences and the boat pair. Rows: tt (teacher query, teacher map: the
paper's teacher pipeline), tt with the multi-scale map, st (student query, teacher map)
single- and multi-scale, each with the paper's random query/map assignment per pair,
MNN, OpenCV RANSAC 3 px. Paired differences against tt on the same pairs: acc@T on the
discordant pairs, MMA@3 with its paired standard error.
"""

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
import paired_xfeat as px  # noqa: E402
import results_xfeat as rx  # noqa: E402
from asymloc_jax.deploy.extractor import check_scales  # noqa: E402
from asymloc_jax.deploy.feature_cache import CachedExtractor  # noqa: E402
from asymloc_jax.evaluation import hpatches  # noqa: E402

ZOOM = dict(scale=(0.35, 0.6), tilt=0.3, rotation=0.3)


def sets(shared, tmp):
    imgs, names = rx.val_photos(shared)
    out = {
        "val pairs (scale 0.7-1.0)": hpatches.write_synthetic(
            os.path.join(tmp, "v"), imgs, names, pairs_per_seq=1, seed=0, size=rx.VAL_SIZE),
        "val pairs, strong zoom (scale 0.35-0.6)": hpatches.write_synthetic(
            os.path.join(tmp, "z"), imgs, names, pairs_per_seq=1, seed=1, size=rx.VAL_SIZE,
            homography=ZOOM)}
    hp = os.path.join(shared, "data", "hpatches-sample")
    if os.path.isdir(hp):
        out[rx.HPATCHES_SAMPLE] = hp
    b = rx.boat_set(os.path.join(tmp, "b"), shared)
    if b:
        out[rx.BOAT] = b
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--student", default="asymloc-xfeat-s170k")
    ap.add_argument("--scales", default="1,0.7071,0.5,1.4142")
    ap.add_argument("--shared", default=rx.DEFAULT_SHARED)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    scales = check_scales(a.scales)
    k = a.max_keypoints
    teacher = CachedExtractor(asymloc_jax.load_extractor("xfeat"))
    ms_map = CachedExtractor(asymloc_jax.load_extractor("xfeat", scales=scales))
    student = CachedExtractor(asymloc_jax.load_extractor(a.student))
    rows = {"tt": (teacher, teacher), f"tt, map at {a.scales}": (teacher, ms_map),
            "st": (student, teacher), f"st, map at {a.scales}": (student, ms_map)}
    lines = [f"query {a.student} (st) or xfeat (tt); map xfeat; {k} keypoints\n",
             "| set | pairing | pairs | acc@1 | acc@3 | acc@5 | AUC@5 | MMA@3 | "
             "d acc@3 vs tt (+- s.e.) | d MMA@3 vs tt (+- s.e.) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for set_name, root in sets(a.shared, tmp).items():
            res = {label: rx.evaluate_pairing(q, d, root, k) for label, (q, d) in
                   rows.items()}
            for label, m in res.items():
                c = px.compare(m["pairs"], res["tt"]["pairs"])
                lines.append(
                    f"| {set_name} | {label} | {m['num_pairs']} | {m['acc@1']:.3f} | "
                    f"{m['acc@3']:.3f} | {m['acc@5']:.3f} | {m['auc@5']:.3f} | "
                    f"{m['mma@3']:.3f} | {c['acc@3']['diff']:+.3f} +- "
                    f"{c['acc@3']['se']:.3f} | {c['mma@3']['diff']:+.3f} +- "
                    f"{c['mma@3']['se']:.3f} |")
            print(lines[-1], flush=True)
    rx.emit("\n".join(lines), a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
