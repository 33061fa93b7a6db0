r"""Which half limits student-teacher matching, the detector or the descriptor?

    python experiments/diagnose_xfeat.py asymloc=runs/w/method=asymloc \
        csd=runs/w/method=csd [--baseline asymloc] [--seqs-per-image 4] [--out F.md]

On the held-out synthetic set of evaluation/studies.py (`--photos val`: one pair per val
photo of the corpus), student on image 1, teacher on the others, 2048 keypoints
(sub-pixel unless `--keypoints integer`), MNN + RANSAC 3 px, besides tt / st / ss it
swaps one half:
  st_kpT    student descriptors sampled at the TEACHER's keypoints, vs the teacher
  st_descT  TEACHER descriptors sampled at the student's keypoints, vs the teacher
  ss_kpT    student descriptors at the teacher's keypoints on both sides
st_kpT close to tt means the detector is the limit; st_descT close to tt means the
descriptor is. Each row gives acc@1/3/5 and MMA@3 (with standard errors over pairs).
`--baseline LABEL` adds, for every other student and swap, the paired difference with
that student on the same pairs (evaluation.studies.compare), which tells whether a gap
between two students lies in the detector or in the descriptor. A bare workdir or
preset is labelled by its folder name.
"""

import argparse
import glob
import os
import sys
import tempfile

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax.evaluation.studies import hybrid, parse_students  # noqa: E402
from asymloc_jax.evaluation import metrics as evaluation  # noqa: E402
from asymloc_jax.evaluation.studies import compare  # noqa: E402
from asymloc_jax.evaluation.studies import (  # noqa: E402
    DEFAULT_SHARED,
    acc3_se,
    emit,
    heldout_name,
    heldout_set)
from asymloc_jax.evaluation.studies import add_keypoints_arg, add_ransac_orders_arg  # noqa: E402

# pairing -> (image-1 features, image-j features); "SS" = student keypoints and
# descriptors, "TS" = teacher keypoints with student descriptors, and so on
COMBOS = {"tt": ("TT", "TT"), "st": ("SS", "TT"), "ss": ("SS", "SS"),
          "st_kpT": ("TS", "TT"), "st_descT": ("ST", "TT"), "ss_kpT": ("TS", "TS")}


def summary_table(records):
    """{student: {pairing: per-pair records}} -> markdown: one row per student and
    pairing with acc@1 / acc@3 (+- s.e., acc3_se, as studies' tables) / acc@5,
    MMA@3 (+- s.e.) and the mean numbers
    of MNN matches and of correct ones (RANSAC needs many correct matches, not only a
    high fraction)."""
    lines = ["| student | pairing | acc@1 | acc@3 (+- s.e.) | acc@5 | MMA@3 (+- s.e.) | "
             "matches | correct@3 |", "|---|---|---|---|---|---|---|---|"]
    for label, by in records.items():
        for name, recs in by.items():
            h = evaluation.homography_summary(evaluation.pair_errors(recs))
            m = evaluation.matching_summary(recs)
            se = acc3_se({**h, "pairs": recs})
            lines.append(f"| {label} | {name} | {h['acc@1']:.2f} | {h['acc@3']:.2f} +- "
                         f"{se:.2f} | {h['acc@5']:.2f} | {m['mma@3']:.3f} +- "
                         f"{m['mma@3_se']:.3f} | {m['matches']:.0f} | {m['correct@3']:.0f} |")
    return "\n".join(lines)


def baseline_table(records, baseline):
    """Paired differences (student - baseline) per pairing on the same pairs ->
    markdown; the teacher-only pairing tt is left out (it is the same for all)."""
    if baseline not in records:
        raise ValueError(f"baseline {baseline!r} is not one of the students {sorted(records)}")
    lines = [f"| student - {baseline} | pairing | d acc@3 (+- paired s.e.) | pairs better "
             "at 3 px (student / baseline) | d MMA@3 (+- paired s.e.) | pairs with higher "
             "MMA (student / baseline) |", "|---|---|---|---|---|---|"]
    for label, by in records.items():
        if label == baseline:
            continue
        for name, recs in by.items():
            if name == "tt":
                continue
            c = compare(recs, records[baseline][name])
            a3, m = c["acc@3"], c["mma@3"]
            lines.append(f"| {label} | {name} | {a3['diff']:+.2f} +- {a3['se']:.2f} | "
                         f"{a3['a_better']} / {a3['b_better']} | {m['diff']:+.3f} +- "
                         f"{m['se']:.3f} | {m['a_better']} / {m['b_better']} |")
    return "\n".join(lines)


def evaluate(teacher, student, root, subpixel=False, ransac_orders=1):
    """Extractors -> {pairing: per-pair records {"seq", "k", "error", "matches",
    "correct"} ("errors" too with ransac_orders > 1: evaluation.pair_eval)} over the
    HPatches-format folder `root` (every H_1_j of each sequence)."""
    nets = {"T": teacher, "S": student}
    fns = {dd: hybrid(nets[dd[0]], nets[dd[1]], subpixel=subpixel)
           for dd in ("TT", "SS", "TS", "ST")}
    recs = {k: [] for k in COMBOS}
    for seq in sorted(glob.glob(os.path.join(root, "v_*"))):
        im1 = cv2.imread(os.path.join(seq, "1.png"), 0) / 255.0
        f1 = {dd: fn(im1) for dd, fn in fns.items()}
        targets = sorted(int(os.path.basename(h)[4:])
                         for h in glob.glob(os.path.join(seq, "H_1_*")))
        for j in targets:
            im2 = cv2.imread(os.path.join(seq, f"{j}.png"), 0) / 255.0
            H = np.loadtxt(os.path.join(seq, f"H_1_{j}"))
            f2 = {dd: fn(im2) for dd, fn in fns.items()}
            for name, (q, d) in COMBOS.items():
                r = evaluation.pair_eval(f1[q], f2[d], H, (im1.shape[1], im1.shape[0]),
                                         ransac_orders=ransac_orders)
                recs[name].append({"seq": os.path.basename(seq), "k": j, **r})
    return recs


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("students", nargs="+", help="label=workdir (or a workdir / preset)")
    ap.add_argument("--baseline", default=None, help="a student label to compare with")
    ap.add_argument("--seqs-per-image", type=int, default=4)
    ap.add_argument("--photos", choices=("heldout", "val"), default="heldout",
                    help="the built-in held-out photos' pairs, or one pair per val photo "
                         "of ../shared/data/photos (the corpus protocol)")
    ap.add_argument("--shared", default=DEFAULT_SHARED)
    ap.add_argument("--out", default=None)
    add_keypoints_arg(ap)
    add_ransac_orders_arg(ap)
    a = ap.parse_args(argv)
    try:
        students = parse_students(a.students)
    except ValueError as e:
        ap.error(str(e))
    if a.baseline is not None and a.baseline not in students:
        ap.error(f"--baseline {a.baseline!r} is not one of the students {sorted(students)}")
    sp = a.keypoints == "subpixel"
    teacher = asymloc_jax.load_extractor("xfeat")
    try:
        root = heldout_set(tempfile.mkdtemp(), a.seqs_per_image, photos=a.photos,
                           shared=a.shared)
    except (FileNotFoundError, ValueError) as e:
        ap.error(f"--photos {a.photos}: {e}")
    records = {label: evaluate(teacher, asymloc_jax.load_extractor(wd), root, subpixel=sp,
                               ransac_orders=a.ransac_orders)
               for label, wd in students.items()}
    n = len(records[next(iter(records))]["tt"])
    md = (f"{heldout_name(a.seqs_per_image, a.photos)}, {n} pairs, student on image 1, "
          f"2048 {a.keypoints} keypoints\n\n" + summary_table(records))
    if a.baseline:
        md += "\n\n" + baseline_table(records, a.baseline)
    emit(md, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
