r"""Regenerates the XFeat tables of RESULTS.md from trained workdirs.

    python experiments/results_xfeat.py --students asymloc=runs/x_asym standard=runs/x_std \
        [--shared ../shared] [--out RESULTS_xfeat.md]

(a) a held-out HPatches-format set written from the built-in held-out photos (never used
in training) under known homographies, with the paper's random teacher/student
assignment; (b) the real boat pair of ../shared/data/boat. For every student:
teacher-teacher (tt), student-teacher (st, asymmetric) and student-student (ss).
"""

import argparse
import os
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax import data, hpatches  # noqa: E402
from asymloc_jax.evaluate import hpatches_eval  # noqa: E402


def heldout_set(root, seqs_per_image, seed=0):
    imgs, names = data.builtin_images("heldout")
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--students", nargs="+", required=True, help="label=workdir")
    ap.add_argument("--shared", default=os.path.join(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))), "..", "shared"))
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seqs-per-image", type=int, default=4,
                    help="sequences (5 pairs each) per held-out photo")
    ap.add_argument("--out", default=None)
    ap.add_argument("--json-out", default=None,
                    help="also write {label: {set: {pairing: metrics}}} as JSON")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    n = 15 * a.seqs_per_image
    sets = {f"held-out synthetic ({n} pairs, 384x512)": (
        heldout_set(os.path.join(tmp, "h"), a.seqs_per_image), "none")}
    b = boat_set(os.path.join(tmp, "b"), a.shared)
    if b:
        sets["boat (real, 1 pair)"] = (b, "none")
    teacher = asymloc_jax.load_extractor("xfeat")
    lines = ["| student | params | set | pairing | acc@1 | acc@3 (+- s.e.) | acc@5 | AUC@3 |",
             "|---|---|---|---|---|---|---|---|"]
    tt_cache, records = {}, {}
    for item in a.students:
        label, wd = item.split("=", 1)
        s = asymloc_jax.load_extractor(wd)
        from asymloc_jax import models
        params = models.stats(s.info["preset"])["params"]
        for set_name, (root, resize) in sets.items():
            if set_name not in tt_cache:
                tt_cache[set_name] = hpatches_eval(teacher, teacher, root, resize=resize,
                                                   max_keypoints=a.max_keypoints,
                                                   progress=False)["overall"]
            rows = {"tt": tt_cache[set_name],
                    "st": hpatches_eval(s, teacher, root, assign="random", resize=resize,
                                        max_keypoints=a.max_keypoints,
                                        progress=False)["overall"],
                    "ss": hpatches_eval(s, s, root, resize=resize,
                                        max_keypoints=a.max_keypoints,
                                        progress=False)["overall"]}
            records.setdefault(label, {"workdir": wd})[set_name] = rows
            n_pairs = rows["tt"]["num_pairs"]
            for pairing, r in rows.items():
                se = (r["acc@3"] * (1 - r["acc@3"]) / n_pairs) ** 0.5  # binomial s.e.
                lines.append(f"| {label} | {params:,} | {set_name} | {pairing} | "
                             f"{r['acc@1']:.2f} | {r['acc@3']:.2f} +- {se:.2f} | "
                             f"{r['acc@5']:.2f} | "
                             f"{r['auc@3']:.2f} |")
    table = "\n".join(lines)
    print(table)
    if a.out:
        with open(a.out, "w") as f:
            f.write(table + "\n")
    if a.json_out:
        import json

        with open(a.json_out, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
