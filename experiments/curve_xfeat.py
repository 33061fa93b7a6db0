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
student, seed or `--set` override is refused. Extending needs a learning rate that does
not decay over each run's own steps: a decaying `opt.schedule` is refused unless
`opt.decay_steps` fixes where it ends. Judge each point with `python -m
asymloc_jax.evaluate compare`, then draw the curve with `python -m
asymloc_jax.evaluation.curves` (docs/training.md).
"""

import argparse
import json
import os
import shlex
import subprocess
import sys

from asymloc_jax import data
from asymloc_jax.train import chain

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def earlier_first_phase(workdir, first, base=12000):
    """The phase-1 workdir of the largest multiple below `first` that holds checkpoints
    (`<workdir>_<12k>k` ...), or None: where the first planned multiple can extend from."""
    for k in range(first - 1, 0, -1):
        d = chain.phase_dir(workdir, k * base)
        if os.path.isdir(os.path.join(d, "ckpt")):
            return d
    return None


def _same(recorded, given):
    """A recorded config value against a command-line string (numbers by value)."""
    if str(recorded) == given:
        return True
    try:
        return float(recorded) == float(given)
    except (TypeError, ValueError):
        return False


def check_source(src, method, student, seed, sets):
    """Refuses to extend the phase-1 workdir `src` unless its config.json was trained
    with this curve's method, student preset, seed and every `--set` override: an
    extension continues that run, so another recipe's checkpoints would give a point of
    neither curve."""
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"{src} has no config.json: cannot tell what its checkpoints "
                         "were trained with (use --from-scratch)")
    with open(path) as f:
        cfg = json.load(f)

    def get(key):
        node = cfg
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                return "<unset>"
            node = node[part]
        return node

    want = {"loss.method": method, "student.preset": student, "seed": str(seed), **sets}
    bad = [f"{k}: {get(k)!r} there, {v!r} here" for k, v in want.items()
           if not _same(get(k), v)]
    if bad:
        raise ValueError(f"{src} was trained with another recipe, so extending it would "
                         f"not be this curve's run ({'; '.join(bad)}); use --from-scratch "
                         "or another --workdir")


def check_schedule(sets):
    """Refuses `--set` overrides whose learning rate decays over each run's own steps
    (opt.schedule cosine / linear with opt.decay_steps 0): a first phase extended from
    multiple to multiple would then not be the run trained for the longer budget."""
    kind = sets.get("opt.schedule", "constant")
    if kind != "constant" and int(sets.get("opt.decay_steps", "0")) == 0:
        raise ValueError(
            f"opt.schedule={kind} decays over each run's own steps, so an extended first "
            "phase would not be the run trained for the longer budget; set "
            "opt.decay_steps (e.g. the largest multiple's phase-1 steps) or keep "
            "opt.schedule=constant")


def plan(workdir, multiples, base=(12000, 2000), source=None, **kw):
    """[(m, source of phase 1 or None, phase-1 workdir, [phase-1 cmd, phase-2 cmd])];
    `source`: a phase-1 workdir the first multiple extends (see earlier_first_phase)."""
    if sorted(set(multiples)) != list(multiples) or not multiples or multiples[0] < 1:
        raise ValueError(f"--multiples must be increasing positive integers, got {multiples}")
    out, prev = [], source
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
    ap.add_argument("--from-scratch", action="store_true",
                    help="train the first multiple's phase 1 from step 0 even when an "
                         "earlier multiple's phase-1 workdir exists")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = ap.parse_args(argv)
    try:
        multiples = [int(m) for m in a.multiples.split(",")]
        data.select_files(a.photos, os.path.join(a.photos, "MANIFEST.tsv"), a.split)
        sets = chain.parse_sets(a.set)
        check_schedule(sets)
        source = None if a.from_scratch or not multiples else earlier_first_phase(
            a.workdir, multiples[0])
        if source is not None:
            check_source(source, a.method, a.student, a.seed, sets)
        steps = plan(a.workdir, multiples, source=source, method=a.method,
                     student=a.student, seed=a.seed, photos=a.photos, split=a.split,
                     sets=sets)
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
