r"""The Table-1 chain on the shared corpus in one command: a 0.17M XFeat-family student
distilled from the frozen XFeat teacher for 12,000 steps at 128x128 (batch 4), then
2,000 more at 256x256 (batch 2, 1,024 positions) started from the first phase's student.

    python experiments/chain_xfeat.py --workdir runs/x                 # AsymLoc, tau_desc = 0
    python experiments/chain_xfeat.py --workdir runs/c --method csd --seed 1
    python experiments/chain_xfeat.py --workdir runs/k --set loss.lambda_kd=0   # an ablation arm
    python experiments/chain_xfeat.py --workdir runs/p --student xfeat-s170k-s2d --dry-run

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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from asymloc_jax import data  # noqa: E402
DEFAULT_PHOTOS = os.path.join(os.path.dirname(ROOT), "shared", "data", "photos")
CONFIG = os.path.relpath(os.path.join(ROOT, "experiments", "xfeat.py"))
# every phase: the shipped recipe's descriptor threshold, no validation while training
COMMON = {"loss.tau_desc": "0.0", "train.eval_every": "0", "eval.num_pairs": "0"}
# the second phase only: larger crops, smaller batches
PHASE2 = {"data.crop": "256,256", "data.batch_size": "2", "loss.num_positions": "1024"}


def phase_dir(workdir, total_steps):
    """`runs/x`, 12000 -> `runs/x_12k` (`runs/x_12500` off the thousands)."""
    tag = f"{total_steps // 1000}k" if total_steps % 1000 == 0 else str(total_steps)
    return f"{workdir}_{tag}"


def parse_sets(items):
    """['loss.lambda_kd=0', ...] -> {'loss.lambda_kd': '0', ...}; a malformed item or a
    key given twice is refused."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        if key in out:
            raise ValueError(f"--set gives {key} twice ({out[key]!r} and {value!r})")
        out[key] = value
    return out


def commands(workdir, method="asymloc", student="xfeat-s170k", seed=0, steps=(12000, 2000),
             photos=DEFAULT_PHOTOS, split="train", sets=None, python=sys.executable):
    """The chain's two `asymloc_jax.train` argument lists, phase 1 then phase 2."""
    if len(steps) != 2 or any(int(s) <= 0 for s in steps):
        raise ValueError(f"--steps takes two positive step counts, got {steps}")
    s1, s2 = (int(s) for s in steps)
    d1, d2 = phase_dir(workdir, s1), phase_dir(workdir, s1 + s2)
    corpus = {"data.folder": photos, "data.list": os.path.join(photos, "MANIFEST.tsv"),
              "data.split": split, "seed": str(seed)}
    sets = dict(sets or {})
    cmds = []
    for n, wd, extra in ((s1, d1, {}), (s2, d2, {"student.init": d1, **PHASE2})):
        keys = {**corpus, **COMMON, **extra, **sets}
        spec = f"{CONFIG}:steps={n},method={method},student={student}"
        cmd = [python, "-m", "asymloc_jax.train", "--config", spec, "--workdir", wd]
        cmd += [f"--config.{k}={v}" for k, v in keys.items()]
        cmds.append(cmd)
    return cmds


def check_keys(cmds):
    """Builds each phase's config as the trainer will, so an unknown key or a value of the
    wrong type fails before phase 1 starts (not after it, for a phase-2 key)."""
    from asymloc_jax.train import config_lib

    for cmd in cmds:
        cfg, _ = config_lib.load_config(cmd[cmd.index("--config") + 1])
        for arg in cmd:
            if arg.startswith("--config."):
                key, _, value = arg[len("--config."):].partition("=")
                config_lib.set_override(cfg, key, value)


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
