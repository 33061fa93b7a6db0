r"""Learning curves: the Table-1 chain at 1x, 2x, 4x and 8x its budget (RESULTS.md, Is
the gap the budget?), one first-phase run extended rather than four from scratch.

    python experiments/curve_xfeat.py --workdir runs/curve_asymloc
    python experiments/curve_xfeat.py --workdir runs/curve_csd --method csd
    python experiments/curve_xfeat.py --workdir runs/c --multiples 1,2 --dry-run

For each multiple m (in order): phase 1 trains to m x 12,000 steps at 128x128 in
`<workdir>_<12m>k`, which starts as a copy of the previous multiple's phase-1 workdir
(asymloc_jax.train.chain.extend: its checkpoints resume at their step with the same
optimiser state and batch stream, the same run as one started for the longer budget);
then phase 2 runs m x 2,000 steps at 256x256 from it into `<workdir>_<14m>k`, a complete
student (`export/`) that has seen m x 52k training pairs. The student preset defaults to
the latency stem `xfeat-s170k-s2d`. Rerunning the same command resumes wherever it
stopped (finished phases are skipped by the trainer). `--dry-run` prints the commands.
`--multiples 4,8` trains the 4x first phase from step 0 (the same run, by the test of
`chain.extend`); `--multiples 2,4` extends a finished 2x first phase to 4x instead. Judge each point with `python -m asymloc_jax.evaluate compare`, then
draw the curve with `python -m asymloc_jax.evaluation.curves` (docs/training.md).
"""

import argparse
import os
import shlex
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from asymloc_jax import data  # noqa: E402
from asymloc_jax.train import chain  # noqa: E402


def plan(workdir, multiples, base=(12000, 2000), **kw):
    """[(m, source of phase 1 or None, phase-1 workdir, [phase-1 cmd, phase-2 cmd])]."""
    if sorted(set(multiples)) != list(multiples) or not multiples or multiples[0] < 1:
        raise ValueError(f"--multiples must be increasing positive integers, got {multiples}")
    out, prev = [], None
    for m in multiples:
        cmds = chain.commands(workdir, steps=(m * base[0], m * base[1]), **kw)
        d1 = chain.phase_dir(workdir, m * base[0])
        out.append((m, prev, d1, cmds))
        prev = d1
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="prefix of the curve's workdirs")
    ap.add_argument("--method", default="asymloc")
    ap.add_argument("--student", default="xfeat-s170k-s2d", help="student preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--multiples", default="1,2,4,8")
    ap.add_argument("--photos", default=os.path.relpath(chain.DEFAULT_PHOTOS))
    ap.add_argument("--split", default="train")
    ap.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = ap.parse_args(argv)
    try:
        multiples = [int(m) for m in a.multiples.split(",")]
        data.select_files(a.photos, os.path.join(a.photos, "MANIFEST.tsv"), a.split)
        steps = plan(a.workdir, multiples, method=a.method, student=a.student,
                     seed=a.seed, photos=a.photos, split=a.split,
                     sets=chain.parse_sets(a.set))
        for _, _, _, cmds in steps:
            chain.check_keys(cmds)
    except (ValueError, KeyError, FileNotFoundError) as e:
        ap.error(str(e))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
    for m, src, d1, cmds in steps:
        if src is not None:
            print(f"{m}x: phase 1 extends {src} -> {d1}", flush=True)
            if not a.dry_run:
                chain.extend(src, d1)
        for i, cmd in enumerate(cmds, 1):
            print(f"{m}x phase {i}: {shlex.join(cmd)}", flush=True)
            if a.dry_run:
                continue
            rc = subprocess.call(cmd, env=env)
            if rc:
                print(f"{m}x phase {i} failed (exit {rc}); the same command resumes it",
                      file=sys.stderr)
                return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
