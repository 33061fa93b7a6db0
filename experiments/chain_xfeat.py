r"""The Table-1 chain on the shared corpus in one command: a 0.17M XFeat-family student
distilled from the frozen XFeat teacher for 12,000 steps at 128x128 (batch 4), then
2,000 more at 256x256 (batch 2, 1,024 positions) started from the first phase's student
(the phases: the `chain=1` / `chain=2` variants of experiments/xfeat.py).

    python -m experiments.chain_xfeat --workdir runs/x                 # AsymLoc, tau_desc = 0
    python -m experiments.chain_xfeat --workdir runs/c --method csd --seed 1
    python -m experiments.chain_xfeat --workdir runs/k --config.loss.lambda_kd=0   # an arm
    python -m experiments.chain_xfeat --workdir runs/p --student xfeat-s170k-s2d --dry-run

Phase 1 trains into `<workdir>_12k`, phase 2 into `<workdir>_14k` (the names follow the
cumulative steps, `--steps 12000,2000`). Each phase is one `python -m asymloc_jax.train`
process, so an interrupted chain resumes from its checkpoints when the same command runs
again. Training reads `--photos` (default ../shared/data/photos) through its
MANIFEST.tsv, `split=train` only. `--config.KEY=VALUE` overrides a key in both phases
(`--config.loss.tau_desc=-1` restores the paper's single threshold); every phase's config
is built before phase 1 starts, so an unknown key or a bad value is refused first.
`--anneal` decays phase 2's learning rate to 0 on a cosine over its steps (the
`anneal` variant; phase 1 keeps its constant rate, so it can still be extended).
`--dry-run` checks and prints the two commands.
"""

import argparse
import os
import shlex
import subprocess
import sys

from asymloc_jax import data
from asymloc_jax.train import chain

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.relpath(os.path.join(ROOT, "experiments", "xfeat.py"))
DEFAULT_PHOTOS = os.path.join(os.path.dirname(ROOT), "shared", "data", "photos")


def commands(workdir, method="asymloc", student="xfeat-s170k", seed=0, steps=(12000, 2000),
             photos=DEFAULT_PHOTOS, split="train", overrides=(), anneal=False,
             python=sys.executable):
    """The chain's two `asymloc_jax.train` argument lists, phase 1 then phase 2."""
    if len(steps) != 2 or any(int(s) <= 0 for s in steps):
        raise ValueError(f"--steps takes two positive step counts, got {steps}")
    s1, s2 = (int(s) for s in steps)
    d1, d2 = chain.phase_dir(workdir, s1), chain.phase_dir(workdir, s1 + s2)
    user = chain.override_pairs(overrides)
    corpus = {"data.folder": photos, "data.list": os.path.join(photos, "MANIFEST.tsv"),
              "data.split": split, "seed": str(seed)}
    cmds = []
    for phase, n, wd, extra in ((1, s1, d1, {}), (2, s2, d2, {"student.init": d1})):
        spec = f"{CONFIG}:chain={phase},steps={n},method={method},student={student}"
        spec += ",anneal" if anneal and phase == 2 else ""
        keys = {**corpus, **extra, **user}
        cmds.append([python, "-m", "asymloc_jax.train", "--config", spec, "--workdir", wd]
                    + [f"--config.{k}={v}" for k, v in keys.items()])
    return cmds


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
    ap.add_argument("--anneal", action="store_true",
                    help="phase 2's learning rate decays to 0 (cosine)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a, overrides = ap.parse_known_args(argv)
    try:
        steps = tuple(int(s) for s in a.steps.split(","))
        # the trainer's own selection: a missing folder, list or file, an unknown split
        data.select_files(a.photos, os.path.join(a.photos, "MANIFEST.tsv"), a.split)
        cmds = commands(a.workdir, a.method, a.student, a.seed, steps, a.photos, a.split,
                        overrides, anneal=a.anneal)
        chain.check_keys(cmds)
    except (ValueError, KeyError, FileNotFoundError) as e:
        ap.error(str(e))
    for i, cmd in enumerate(cmds, 1):
        print(f"phase {i}: {shlex.join(cmd)}", flush=True)
        if a.dry_run:
            continue
        rc = subprocess.call(cmd, env={**os.environ, "PYTHONPATH": os.pathsep.join(
            p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)})
        if rc:
            print(f"phase {i} failed (exit {rc}); the same command resumes it", file=sys.stderr)
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
