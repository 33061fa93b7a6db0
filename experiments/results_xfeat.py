r"""Regenerates the XFeat tables of RESULTS.md from trained workdirs.

    python experiments/results_xfeat.py --students asymloc=runs/x_asym standard=runs/x_std \
        [--shared ../shared] [--out RESULTS_xfeat.md]

(a) a held-out HPatches-format set written from the built-in held-out photos (never used
in training) under known homographies, with the paper's random teacher/student
assignment; (b) the real boat pair of ../shared/data/boat. For every student:
teacher-teacher (tt), student-teacher (st, asymmetric) and student-student (ss).
`--teacher` takes another map model (a preset or a workdir, e.g. a SiLK teacher trained
by the teacher stage: `--teacher runs/silk_t/teacher`).
`experiments/tables_xfeat.py` reuses `eval_sets` and `evaluate_student` for the method
and ablation tables.
"""

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax import data  # noqa: E402
from asymloc_jax.evaluation import hpatches, metrics  # noqa: E402
from asymloc_jax.deploy.feature_cache import CachedExtractor  # noqa: E402
from asymloc_jax.evaluation.cli import hpatches_eval  # noqa: E402

DEFAULT_SHARED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                              "..", "shared")
BOAT = "boat (real, 1 pair)"
HPATCHES_SAMPLE = "HPatches sample (real, 10 pairs)"


# synthetic sets: "heldout" = the three held-out photos (every reported table);
# "train" = the 23 training photos of data.builtin=wheels, for decisions that must not
# look at the held-out photos (other crops and homographies than training saw);
# "val" = one pair from each of the 328 `val` photos of ../shared/data/photos (never
# trained on), at 240x320: the corpus students' validation set
PHOTOS = {"heldout": ("held-out synthetic", None), "train": ("training-photo synthetic",
                                                              "wheels"),
          "val": ("validation-photo synthetic", "val")}
VAL_SIZE = (240, 320)


def val_photos(shared):
    """(grey float images, unique names) of the `val` split of shared/data/photos."""
    folder = os.path.join(shared, "data", "photos")
    files = data.select_files(folder, os.path.join(folder, "MANIFEST.tsv"), "val",
                              what="eval")
    names = [f"{i:03d}_{os.path.splitext(os.path.basename(f))[0]}"
             for i, f in enumerate(files)]
    return [data.read_image(os.path.join(folder, f)) for f in files], names


def heldout_set(root, seqs_per_image, seed=0, photos="heldout", shared=DEFAULT_SHARED):
    label, builtin = PHOTOS[photos]
    if photos == "val":  # one pair per photo, whatever seqs_per_image says
        imgs, names = val_photos(shared)
        return hpatches.write_synthetic(root, imgs, names, pairs_per_seq=1, seed=seed,
                                        size=VAL_SIZE, seqs_per_image=1)
    imgs, names = (data.builtin_images("heldout") if builtin is None
                   else data.builtin_images("train", builtin))
    return hpatches.write_synthetic(root, imgs, names, pairs_per_seq=5, seed=seed,
                                    size=(384, 512), seqs_per_image=seqs_per_image)


def boat_set(root, shared):
    d = os.path.join(shared, "data", "boat")
    if not os.path.isdir(d):
        return None
    seq = os.path.join(root, "v_boat")
    os.makedirs(seq, exist_ok=True)
    shutil.copy(os.path.join(d, "img1.pgm"), os.path.join(seq, "1.pgm"))
    shutil.copy(os.path.join(d, "img2.pgm"), os.path.join(seq, "2.pgm"))
    shutil.copy(os.path.join(d, "H1to2p"), os.path.join(seq, "H_1_2"))
    return root


def heldout_name(seqs_per_image, photos="heldout"):
    label, builtin = PHOTOS[photos]
    if photos == "val":
        return f"{label} (328 pairs, {VAL_SIZE[0]}x{VAL_SIZE[1]})"
    n = len(data.BUILTIN_HELDOUT if builtin is None else data.BUILTIN_SETS[builtin])
    return f"{label} ({5 * n * seqs_per_image} pairs, 384x512)"


def eval_sets(seqs_per_image, shared, photos="heldout"):
    """{set name: HPatches-format root} in a fresh temporary folder (boat only when
    `shared` holds it; with photos="val" also the two real HPatches sequences of
    shared/data/hpatches-sample)."""
    tmp = tempfile.mkdtemp()
    sets = {heldout_name(seqs_per_image, photos): heldout_set(
        os.path.join(tmp, "h"), seqs_per_image, photos=photos, shared=shared)}
    b = boat_set(os.path.join(tmp, "b"), shared)
    if b:
        sets[BOAT] = b
    hp = os.path.join(shared, "data", "hpatches-sample")
    if photos == "val" and os.path.isdir(hp):  # the corpus protocol adds the real pairs
        sets[HPATCHES_SAMPLE] = hp
    return sets


def evaluate_pairing(query, db, root, max_keypoints, assign="random", db_keypoints=None,
                     ransac_orders=1):
    """Overall metrics of one pairing, with its per-pair records under "pairs" ({"seq",
    "k", "error", "matches", "correct"}, and "errors" with ransac_orders > 1: what
    experiments/paired_xfeat.py compares). The map side extracts `db_keypoints`
    (default `max_keypoints`)."""
    out = hpatches_eval(query, db, root, assign=assign, resize="none",
                        max_keypoints=max_keypoints, progress=False,
                        db_keypoints=db_keypoints, ransac_orders=ransac_orders)
    keep = ("seq", "k", "error", "errors", "matches", "correct")
    return {**out["overall"],
            "pairs": [{n: r[n] for n in keep if n in r} for r in out["pairs"]]}


def evaluate_student(student, teacher, sets, max_keypoints, pairings=("st", "ss"),
                     ransac_orders=1):
    """{set name: {pairing: overall metrics}} for pairings among st (student query,
    teacher map, random assignment) and ss. Each image's features are computed once
    per model (pass the teacher as a CachedExtractor to share it across students).
    `ransac_orders`: see evaluate_pairing."""
    student = CachedExtractor(student)
    out = {}
    for set_name, root in sets.items():
        rows = {}
        if "st" in pairings:
            rows["st"] = evaluate_pairing(student, teacher, root, max_keypoints,
                                          ransac_orders=ransac_orders)
        if "ss" in pairings:
            rows["ss"] = evaluate_pairing(student, student, root, max_keypoints,
                                          ransac_orders=ransac_orders)
        out[set_name] = rows
    return out


def release_compiled():
    """Drop JAX's compiled functions after a student is done. Each student compiles its
    own XLA executables; a dozen in one process exhausted this VM's memory-map limit
    (LLVM "Cannot allocate memory") (seen 2026-12-15). Cached features are kept."""
    import jax

    jax.clear_caches()


def emit(md, out=None):
    """Print a markdown table and, when `out` names a file, write it there too."""
    print(md)
    if out:
        with open(out, "w") as f:
            f.write(md + "\n")


def acc3_se(r):
    """Standard error of acc@3 over the set's pairs: the population standard deviation
    of the pairs' acc@3 (each averaged over its RANSAC orders, "errors") over sqrt(N).
    At one order per pair that is the binomial sqrt(p (1 - p) / N), which is used when
    the record holds no per-pair records; over several orders it is smaller when a
    pair's orders disagree (a pair's mean is not one Bernoulli draw)."""
    if r.get("pairs"):
        v = metrics.per_pair_values(r["pairs"], "acc@3")
        return float(np.std(v) / np.sqrt(len(v)))
    return (r["acc@3"] * (1 - r["acc@3"]) / r["num_pairs"]) ** 0.5


def fmt_mma(r):
    """MMA@3 with its standard error over pairs when the record has one."""
    if "mma@3" not in r:
        return ""
    return f"{r['mma@3']:.3f}" + (f" +- {r['mma@3_se']:.3f}" if "mma@3_se" in r else "")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--students", nargs="+", action="extend", required=True, help="label=workdir")
    ap.add_argument("--shared", default=DEFAULT_SHARED)
    ap.add_argument("--teacher", default="xfeat", help="map model: preset or workdir")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seqs-per-image", type=int, default=4,
                    help="sequences (5 pairs each) per held-out photo")
    ap.add_argument("--out", default=None)
    ap.add_argument("--json-out", default=None,
                    help="also write {label: {set: {pairing: metrics}}} as JSON")
    a = ap.parse_args()
    from asymloc_jax.models import presets as models

    sets = eval_sets(a.seqs_per_image, a.shared)
    teacher = CachedExtractor(asymloc_jax.load_extractor(a.teacher))
    tt = {name: evaluate_pairing(teacher, teacher, root, a.max_keypoints)
          for name, root in sets.items()}
    lines = ["| student | params | set | pairing | acc@1 | acc@3 (+- s.e.) | acc@5 | AUC@3 "
             "| MMA@3 (+- s.e.) |", "|---|---|---|---|---|---|---|---|---|"]
    records = {}
    for item in a.students:
        label, wd = item.split("=", 1)
        s = asymloc_jax.load_extractor(wd)
        params = models.stats(s.info["preset"])["params"]
        res = evaluate_student(s, teacher, sets, a.max_keypoints)
        release_compiled()
        records[label] = {"workdir": wd}
        for set_name, rows in res.items():
            rows = {"tt": tt[set_name], **rows}
            records[label][set_name] = rows
            for pairing, r in rows.items():
                lines.append(f"| {label} | {params:,} | {set_name} | {pairing} | "
                             f"{r['acc@1']:.2f} | {r['acc@3']:.2f} +- {acc3_se(r):.2f} | "
                             f"{r['acc@5']:.2f} | {r['auc@3']:.2f} | "
                             f"{fmt_mma(r)} |")
    emit("\n".join(lines), a.out)
    if a.json_out:
        import json

        with open(a.json_out, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
