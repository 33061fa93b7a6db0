r"""RESULTS.md's real-pair tables, through `evaluate compare` (evaluation/compare.py).

    python -m experiments.real_xfeat --table students [--bench real|val] [--out runs/real]
    python -m experiments.real_xfeat --table maps [--bench real|val]

`students`: every shipped student and the Table-1 students that still exist (git
history, as workdirs: see RESULTS.md, Regenerating the tables), baseline
`csd-xfeat-s170k`; a workdir that is not there is left out with a note. `maps`: the
0.17M student's and the teacher's own query against the teacher's map built at 4
scales, at 4 rotations, at both, and at both with 4,096 keypoints. Writes
`<out>/<table>_<bench>.md` and `.json`.
"""

import argparse
import os
import sys

from asymloc_jax.evaluation import compare
from asymloc_jax.evaluation.sets import default_shared
from asymloc_jax.reporting.markdown import compare_report

SCALES = "map_scales=1,0.7071,0.5,1.4142"
ROTATIONS = "map_rotations=0,90,180,270"
TABLES = {
    "students": ("csd", [
        "s170k=asymloc-xfeat-s170k", "csd=csd-xfeat-s170k", "std=standard-xfeat-s170k",
        "s50k=asymloc-xfeat-s50k", "s100k=asymloc-xfeat-s100k", "s500k=asymloc-xfeat-s500k",
        # Table 1's XFeat-stem seed-0 students and the 23-photo student (git history)
        "a0=runs/a0", "c0=runs/c0", "std0=runs/std0", "w23=runs/w23"]),
    "maps": (None, [
        "s=asymloc-xfeat-s170k", f"s_ms=asymloc-xfeat-s170k:{SCALES}",
        f"s_rot=asymloc-xfeat-s170k:{ROTATIONS}",
        f"s_ms_rot=asymloc-xfeat-s170k:{SCALES}:{ROTATIONS}",
        f"s_ms_rot4k=asymloc-xfeat-s170k:{SCALES}:{ROTATIONS}:map_keypoints=4096",
        f"t_ms=xfeat:{SCALES}", f"t_rot=xfeat:{ROTATIONS}",
        f"t_ms_rot=xfeat:{SCALES}:{ROTATIONS}"]),
}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", choices=sorted(TABLES), required=True)
    ap.add_argument("--bench", choices=["real", "val"], default="real")
    ap.add_argument("--shared", default=None)
    ap.add_argument("--out", default="runs/real")
    a = ap.parse_args(argv)
    baseline, models = TABLES[a.table]
    keep = []
    for m in models:
        path = m.split("=", 1)[1].split(":")[0]
        if path.startswith("runs/") and not os.path.isdir(path):
            print(f"left out {m}: {path} is not here (RESULTS.md says how to make it)")
            continue
        keep.append(m)
    res = compare.run(compare.parse_models(keep), a.bench, shared=a.shared or default_shared(),
                      baseline=baseline if any(m.startswith(f"{baseline}=") for m in keep)
                      else None)
    print(compare.write(res, os.path.join(a.out, f"{a.table}_{a.bench}"),
                        compare_report(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
