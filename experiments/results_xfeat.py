r"""Regenerates the XFeat tables of RESULTS.md from trained workdirs.

    python experiments/results_xfeat.py --students asymloc=runs/x_asym standard=runs/x_std \
        [--shared ../shared] [--out RESULTS_xfeat.md]

(a) a held-out HPatches-format set written from the built-in held-out photos (never used
in training) under known homographies, with the paper's random teacher/student
assignment; (b) the real boat pair of ../shared/data/boat. For every student:
teacher-teacher (tt), student-teacher (st, asymmetric) and student-student (ss).
`--teacher` takes another map model (a preset or a workdir, e.g. a SiLK teacher trained
by the teacher stage: `--teacher runs/silk_t/teacher`).
The protocol's code (`eval_sets`, `evaluate_student`) is asymloc_jax/evaluation/
studies.py, shared with the method and ablation tables.
"""

import argparse
import os
import sys


sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax.evaluation.studies import (  # noqa: E402
    DEFAULT_SHARED,
    acc3_se,
    emit,
    eval_sets,
    evaluate_pairing,
    evaluate_student,
    fmt_mma,
    release_compiled)
from asymloc_jax.deploy.feature_cache import CachedExtractor  # noqa: E402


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
