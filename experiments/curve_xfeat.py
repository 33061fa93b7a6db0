r"""Learning curves: the Table-1 chain at 1x, 2x, 4x and 8x its budget (RESULTS.md, Is
the gap the budget?), one first-phase run extended rather than four from scratch.

    python -m experiments.curve_xfeat --workdir runs/curve_asymloc
    python -m experiments.curve_xfeat --workdir runs/curve_csd --method csd
    python -m experiments.curve_xfeat --workdir runs/c --multiples 1,2 --dry-run

For each multiple m (in order): phase 1 trains to m x 12,000 steps at 128x128 in
`<workdir>_<12m>k`, which starts as a copy of the previous multiple's phase-1 workdir
(asymloc_jax.train.chain.extend: its checkpoints resume at their step with the same
optimiser state and batch stream, the same run as one started for the longer budget);
then phase 2 runs m x 2,000 steps at 256x256 from it into `<workdir>_<14m>k`, a complete
student (`export/`) that has seen m x 52k training pairs. The student preset defaults to
the latency stem `xfeat-s170k-s2d`. Rerunning the same command resumes wherever it
stopped (finished phases are skipped by the trainer). `--dry-run` prints the commands.
`--multiples 4,8` extends the largest earlier first phase it finds (say `<workdir>_24k`,
left by an earlier `--multiples 1,2`) and trains from step 0 only when there is none or
with `--from-scratch` (the same run either way, by the test of `chain.extend`, so
extending saves the steps already trained); a source trained with another method,
student, seed or `--config.KEY=VALUE` override is refused. Extending needs a learning rate that does
not decay over each run's own steps: a decaying `opt.schedule` is refused unless
`opt.decay_steps` fixes where it ends (`--anneal` decays only each phase 2, which is never
extended). Judge each point with `python -m
asymloc_jax.evaluate compare`, then draw the curve with `python -m
asymloc_jax.reporting.curves` (docs/training.md).
"""

import argparse
import os
import shlex
import subprocess
import sys

from asymloc_jax import data
from asymloc_jax.train import chain
from experiments.chain_xfeat import DEFAULT_PHOTOS, commands

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def plan(workdir, multiples, base=(12000, 2000), source=None, **kw):
    """[(m, source of phase 1 or None, phase-1 workdir, [phase-1 cmd, phase-2 cmd])];
    `source`: a phase-1 workdir the first multiple extends (see earlier_first_phase)."""
    if sorted(set(multiples)) != list(multiples) or not multiples or multiples[0] < 1:
        raise ValueError(f"--multiples must be increasing positive integers, got {multiples}")
    out, prev = [], source
    for m in multiples:
        cmds = commands(workdir, steps=(m * base[0], m * base[1]), **kw)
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
    ap.add_argument("--photos", default=os.path.relpath(DEFAULT_PHOTOS))
    ap.add_argument("--split", default="train")
    ap.add_argument("--from-scratch", action="store_true",
                    help="train the first multiple's phase 1 from step 0 even when an "
                         "earlier multiple's phase-1 workdir exists")
    ap.add_argument("--anneal", action="store_true",
                    help="each phase 2's learning rate decays to 0 (cosine)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a, overrides = ap.parse_known_args(argv)
    try:
        multiples = [int(m) for m in a.multiples.split(",")]
        data.select_files(a.photos, os.path.join(a.photos, "MANIFEST.tsv"), a.split)
        sets = chain.override_pairs(overrides)
        chain.check_schedule(sets)
        source = None if a.from_scratch or not multiples else chain.earlier_first_phase(
            a.workdir, multiples[0])
        if source is not None:
            chain.check_source(source, a.method, a.student, a.seed, sets)
        steps = plan(a.workdir, multiples, source=source, method=a.method,
                     student=a.student, seed=a.seed, photos=a.photos, split=a.split,
                     overrides=overrides, anneal=a.anneal)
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
