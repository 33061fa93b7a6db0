r"""The Table-1 chain on the shared corpus in one command: a 0.17M XFeat-family student
distilled from the frozen XFeat teacher for 12,000 steps at 128x128 (batch 4), then
2,000 more at 256x256 (batch 2, 1,024 positions) started from the first phase's student.

    python -m experiments.chain_xfeat --workdir runs/x                 # AsymLoc, tau_desc = 0
    python -m experiments.chain_xfeat --workdir runs/c --method csd --seed 1
    python -m experiments.chain_xfeat --workdir runs/k --set loss.lambda_kd=0   # an ablation arm
    python -m experiments.chain_xfeat --workdir runs/p --student xfeat-s170k-s2d --dry-run

Phase 1 trains into `<workdir>_12k`, phase 2 into `<workdir>_14k` (the names follow the
cumulative steps, `--steps 12000,2000`). Each phase is one `python -m asymloc_jax.train`
process, so an interrupted chain resumes from its checkpoints when the same command runs
again, and a finished phase is skipped by the trainer. Training reads `--photos`
(default ../shared/data/photos) through its MANIFEST.tsv, `split=train` only; nothing
is validated during training (the students are compared afterwards with
`paired_xfeat.py --photos val`). `--set KEY=VALUE` overrides a config key in both phases
(`loss.tau_desc=-1` restores the paper's single threshold); a key the config does not
have, in either phase, is refused before phase 1 starts. Paths are relative to the
directory the command runs from (the repository root, as for the other scripts).
`--dry-run` checks and prints the two commands.
"""

import argparse
import os
import shlex
import subprocess
import sys

from asymloc_jax import data
from asymloc_jax.train.chain import (  # noqa: F401 (CONFIG, phase_dir: for tests)
    CONFIG, DEFAULT_PHOTOS, check_keys, commands, parse_sets, phase_dir)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="prefix of the two phase workdirs")
    ap.add_argument("--method", default="asymloc")
    ap.add_argument("--student", default="xfeat-s170k", help="student preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", default="12000,2000", help="phase 1, phase 2 steps")
    ap.add_argument("--photos", default=os.path.relpath(DEFAULT_PHOTOS))
    ap.add_argument("--split", default="train")
    ap.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = ap.parse_args(argv)
    try:
        steps = tuple(int(s) for s in a.steps.split(","))
        # the trainer's own selection: a missing folder, list or file, an unknown split
        data.select_files(a.photos, os.path.join(a.photos, "MANIFEST.tsv"), a.split)
        cmds = commands(a.workdir, a.method, a.student, a.seed, steps, a.photos, a.split,
                        parse_sets(a.set))
        check_keys(cmds)
    except (ValueError, KeyError, FileNotFoundError) as e:
        ap.error(str(e))
    for i, cmd in enumerate(cmds, 1):
        print(f"phase {i}: {shlex.join(cmd)}", flush=True)
        if a.dry_run:
            continue
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
        rc = subprocess.call(cmd, env=env)
        if rc:
            print(f"phase {i} failed (exit {rc}); the same command resumes it", file=sys.stderr)
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
