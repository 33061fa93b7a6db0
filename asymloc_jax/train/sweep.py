r"""Run a grid of settings and tabulate the validation metrics.

    python -m asymloc_jax.sweep --config experiments/xfeat.py \
        --grid loss.tau_s=1,0.5,0.1 loss.tau_t=1,0.5,0.1 loss.lambda_kd=0,1,2,4 \
        [--workdir runs/sweep] [--config.train.steps=500 ...]

Without --grid the config's own `sweep()` list is used. Each setting trains in its own
sub-folder (so an interrupted sweep resumes, finished settings are skipped), then
`sweep.csv` and `sweep.md` collect the last validation record of every setting.

Across machines, as a job array of independent jobs (e.g. SLURM `--array=0-N`):

    python -m asymloc_jax.sweep --config ... --grid ... --list        # the numbered settings
    python -m asymloc_jax.sweep --config ... --grid ... --index I     # job I ($SLURM_ARRAY_TASK_ID)
    python -m asymloc_jax.sweep --config ... --grid ... --collect     # tables of the finished ones
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys

from asymloc_jax import cli
from asymloc_jax.cli import BadInput
from asymloc_jax.train import chain, config_lib


def grid_settings(items):
    keys, values = [], []
    for it in items:
        k, _, v = it.partition("=")
        if not v:
            raise ValueError(f"grid item {it!r} must look like key=v1,v2,...")
        if k in keys:
            raise ValueError(f"the grid gives {k} twice")
        keys.append(k)
        values.append(v.split(","))
    return [dict(zip(keys, combo)) for combo in itertools.product(*values)]


def setting_name(setting):
    return ",".join(f"{k.split('.')[-1]}={v}" for k, v in setting.items()) or "default"


def last_validation(workdir):
    rec = {}
    path = os.path.join(workdir, "metrics.jsonl")
    if os.path.exists(path):
        for line in open(path):
            r = json.loads(line)
            if any(k.startswith("val_") for k in r) and r.get("stage") == "student":
                rec = r
    return rec


def build_config(config_spec, setting, overrides=()):
    """The config of one setting: the file's config with the fixed `--config.KEY=VALUE`
    overrides and the setting's (config_lib.load_config: ml_collections parses them)."""
    fixed = {k: v for k, v in chain.override_pairs(overrides).items() if k not in setting}
    cfg, _ = config_lib.load_config(config_spec, [
        f"--config.{k}={v}" for k, v in {**fixed, **setting}.items()])
    return cfg


def run(config_spec, settings, workdir, overrides=(), index=None):
    """Trains every setting (or only settings[index]) in workdir/<setting name>, then
    writes the tables of the finished ones. Every setting's keys are checked first, so a
    typo in the grid fails before the first training."""
    from asymloc_jax.train import trainer as train

    cfgs = [build_config(config_spec, s, overrides) for s in settings]
    todo = range(len(settings)) if index is None else [index]
    for i in todo:
        wd = os.path.join(workdir, setting_name(settings[i]))
        print(f"== [{i}/{len(settings)}] {setting_name(settings[i])} -> {wd}", flush=True)
        train.train_and_evaluate(cfgs[i], wd)
    if index is None:
        return collect(settings, workdir)
    return None


def finished(wd):
    return os.path.exists(os.path.join(wd, "export", "student.json"))


def collect(settings, workdir):
    """sweep.csv / sweep.md from the settings whose workdirs are finished; the others are
    listed (stdout and a line under the table), never silently dropped."""
    rows, missing = [], []
    for setting in settings:
        wd = os.path.join(workdir, setting_name(setting))
        if not finished(wd):
            missing.append(setting_name(setting))
            continue
        rec = last_validation(wd)
        rows.append({**{k: str(v) for k, v in setting.items()},
                     **{k: v for k, v in rec.items() if k.startswith("val_")}})
    if rows:
        write_tables(rows, workdir, missing)
    if missing:
        print(f"unfinished ({len(missing)} of {len(settings)}): {', '.join(missing)}")
    return rows


def write_tables(rows, workdir, missing=()):
    from asymloc_jax.reporting import tables

    cols = list(dict.fromkeys(k for r in rows for k in r))
    show = [c for c in cols if not c.startswith("val_") or "acc@" in c]
    md_path = os.path.join(workdir, "sweep.md")
    md = tables.write_csv_and_markdown(rows, os.path.join(workdir, "sweep.csv"), md_path,
                                       columns=show)
    if missing:
        note = f"\nunfinished, not in the table: {', '.join(missing)}\n"
        with open(md_path, "a") as f:
            f.write(note)
        md += note
    print(md, end="")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.sweep")
    ap.add_argument("--config", required=True, help="experiments/x.py[:variant]")
    ap.add_argument("--grid", nargs="*", action="extend", default=None, help="key=v1,v2 ...")
    ap.add_argument("--workdir", default=None)
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--list", action="store_true", help="print the numbered settings")
    mode.add_argument("--index", type=int, default=None,
                      help="train only setting I (default: $SLURM_ARRAY_TASK_ID when set), "
                           "for a job array; a rerun resumes it")
    mode.add_argument("--collect", action="store_true",
                      help="write sweep.csv / sweep.md from the finished settings")
    args, overrides = ap.parse_known_args(argv)
    cfg, mod = config_lib.load_config(args.config)
    if args.grid:
        settings = grid_settings(args.grid)
    elif hasattr(mod, "sweep"):
        settings = [{k: str(v) for k, v in s.items()} for s in mod.sweep()]
    else:
        raise BadInput("no --grid given and the config defines no sweep()")
    workdir = args.workdir or os.path.join("runs", f"sweep_{cfg.name}")
    if args.list:
        for i, st in enumerate(settings):
            print(f"{i}\t{setting_name(st)}\t{os.path.join(workdir, setting_name(st))}")
        return 0
    if args.collect:
        for st in settings:
            build_config(args.config, st, overrides)  # bad keys are refused here too
        collect(settings, workdir)
        return 0
    index = args.index
    if index is None and not args.list and os.environ.get("SLURM_ARRAY_TASK_ID"):
        index = int(os.environ["SLURM_ARRAY_TASK_ID"])
    if index is not None and not 0 <= index < len(settings):
        raise BadInput(f"--index {index} is out of range: the sweep has {len(settings)} "
                       f"settings (0-{len(settings) - 1}; --list prints them)")
    run(args.config, settings, workdir, overrides, index=index)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.sweep"))
