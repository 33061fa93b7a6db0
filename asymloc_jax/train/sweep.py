r"""Run a grid of settings and tabulate the validation metrics.

    python -m asymloc_jax.sweep --config experiments/xfeat.py \
        --grid loss.tau_s=1,0.5,0.1 loss.tau_t=1,0.5,0.1 loss.lambda_kd=0,1,2,4 \
        [--workdir runs/sweep] [--set train.steps=500 ...]

Without --grid the config's own `sweep()` list is used. Each setting trains in its own
sub-folder (so an interrupted sweep resumes, finished settings are skipped), then
`sweep.csv` and `sweep.md` collect the last validation record of every setting.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys

from asymloc_jax.train import config_lib


def grid_settings(items):
    keys, values = [], []
    for it in items:
        k, _, v = it.partition("=")
        if not v:
            raise ValueError(f"grid item {it!r} must look like key=v1,v2,...")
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


def run(config_spec, settings, workdir, overrides=()):
    from asymloc_jax.train import trainer as train

    rows = []
    for setting in settings:
        cfg, _ = config_lib.load_config(config_spec)
        for item in overrides:
            k, _, v = item.partition("=")
            config_lib.set_override(cfg, k, v)
        for k, v in setting.items():
            config_lib.set_override(cfg, k, v)
        wd = os.path.join(workdir, setting_name(setting))
        print(f"== {setting_name(setting)} -> {wd}", flush=True)
        train.train_and_evaluate(cfg, wd)
        rec = last_validation(wd)
        rows.append({**{k: str(v) for k, v in setting.items()},
                     **{k: v for k, v in rec.items() if k.startswith("val_")}})
    write_tables(rows, workdir)
    return rows


def write_tables(rows, workdir):
    from asymloc_jax.evaluation import tables

    cols = list(dict.fromkeys(k for r in rows for k in r))
    show = [c for c in cols if not c.startswith("val_") or "acc@" in c]
    md = tables.write_csv_and_markdown(rows, os.path.join(workdir, "sweep.csv"),
                                       os.path.join(workdir, "sweep.md"), columns=show)
    print(md, end="")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.sweep")
    ap.add_argument("--config", required=True, help="experiments/x.py[:variant]")
    ap.add_argument("--grid", nargs="*", default=None, help="key=v1,v2 ...")
    ap.add_argument("--set", nargs="*", default=(), help="fixed overrides key=value")
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args(argv)
    cfg, mod = config_lib.load_config(args.config)
    if args.grid:
        settings = grid_settings(args.grid)
    elif hasattr(mod, "sweep"):
        settings = [{k: str(v) for k, v in s.items()} for s in mod.sweep()]
    else:
        ap.error("no --grid given and the config defines no sweep()")
    workdir = args.workdir or os.path.join("runs", f"sweep_{cfg.name}")
    run(args.config, settings, workdir, args.set)
    return 0


if __name__ == "__main__":
    sys.exit(main())
