r"""One command per table: the 0.17M XFeat-family method comparison (the paper's Table 1)
and the appendix ablations, all at one short step budget, same data, steps and seed.

    python experiments/tables_xfeat.py --table methods  [--steps 2000] [--workdir runs/xfeat_tables]
    python experiments/tables_xfeat.py --table terms    # L_match only / L_KD only / both
    python experiments/tables_xfeat.py --table lambda   # lambda_KD in {0, 1, 2, 4}
    python experiments/tables_xfeat.py --table tau      # (tau_s, tau_t) as in the appendix
    python experiments/tables_xfeat.py --table tau_d    # the L_match confidence threshold
    python experiments/tables_xfeat.py --table kd_conf  # L_KD's detector weighting w ** p
    python experiments/tables_xfeat.py --table beyond   # AsymLoc + CSD's same-image term
    python experiments/tables_xfeat.py --table all

Each setting trains (through `asymloc_jax.sweep`) into its own sub-folder of --workdir
(`method=csd`, `lambda_kd=0`, ...; a setting shared by two tables trains once, and an
interrupted run resumes), then is evaluated with evaluation/studies.py's protocol: the
held-out set (random teacher/student assignment) and the boat pair. Evaluations are
cached per folder in `heldout_eval.json`. `--eval-only` tabulates the finished folders
and lists the missing ones without training. `--only method=csd method=asymloc` trains
and evaluates just those rows (folder names; the others read "not run"), e.g. to test a
ranking at a longer budget. `--set data.builtin=wheels` applies config overrides to
every row (use a separate --workdir: the folder names do not carry them).
Writes `<workdir>/table_<name>.md`.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import asymloc_jax  # noqa: E402
from asymloc_jax.evaluation.studies import (  # noqa: E402
    add_keypoints_arg,
    cached_eval,
    protocol_key)
from asymloc_jax.evaluation import studies  # noqa: E402
from asymloc_jax.deploy.feature_cache import CachedExtractor  # noqa: E402

ASYMLOC = {"loss.method": "asymloc"}  # the default setting, shared by every ablation
# (label, asymmetric, setting, pairing reported): Table 1 reports naive both ways.
METHODS = [
    ("Standard", False, {"loss.method": "standard"}, "ss"),
    ("Naive", False, {"loss.method": "naive"}, "ss"),
    ("Naive", True, {"loss.method": "naive"}, "st"),
    ("AML", True, {"loss.method": "aml"}, "st"),
    ("RKD", True, {"loss.method": "rkd"}, "st"),
    ("CSD", True, {"loss.method": "csd"}, "st"),
    ("D3still", True, {"loss.method": "d3still"}, "st"),
    ("AsymLoc", True, ASYMLOC, "st"),
]
TERMS = [("L_match only", {"loss.lambda_kd": "0"}),
         ("L_KD only", {"loss.use_match": "False"}),
         ("L_match + L_KD", ASYMLOC)]
LAMBDA = [("0", {"loss.lambda_kd": "0"}), ("1", {"loss.lambda_kd": "1"}),
          ("2", ASYMLOC), ("4", {"loss.lambda_kd": "4"})]
TAU = [("1 / 1", {"loss.tau_s": "1", "loss.tau_t": "1"}), ("0.5 / 0.5", ASYMLOC),
       ("0.1 / 0.1", {"loss.tau_s": "0.1", "loss.tau_t": "0.1"}),
       ("0.5 / 0.1", {"loss.tau_t": "0.1"})]
# tau_d: our XFeat default 0.25 keeps about half of the teacher's 2048 keypoints per
# training photo, 0.1 nearly all (experiments/diagnose_kd.py); the paper uses 0.65 (SiLK).
TAU_D = [("0.25", ASYMLOC), ("0.1", {"loss.tau_d": "0.1"})]
# kd_conf: L_KD's detector weighting. With XFeat's w (mean 0.12) the paper's target is
# near uniform and ranks confident columns first; w ** 0 keeps the similarity ranking at
# a SiLK-like sharpness (experiments/diagnose_kd.py, training pairs; w ** 0.5 keeps
# only 0.021 of it, so it was not trained).
KD_CONF = [("L_match only (lambda_KD = 0)", {"loss.lambda_kd": "0"}),
           ("w (paper, eq. 5)", ASYMLOC),
           ("1 (no detector weighting)", {"loss.kd_conf_power": "0"})]
# beyond: the strongest baseline's same-image term added to L_AsymLoc (not in the paper).
BEYOND = [("CSD", {"loss.method": "csd"}), ("AsymLoc (paper)", ASYMLOC),
          ("AsymLoc + CSD term (csd_weight 1)", {"loss.csd_weight": "1"})]
TABLES = {"methods": [m[2] for m in METHODS], "terms": [t[1] for t in TERMS],
          "lambda": [t[1] for t in LAMBDA], "tau": [t[1] for t in TAU],
          "tau_d": [t[1] for t in TAU_D], "kd_conf": [t[1] for t in KD_CONF],
          "beyond": [t[1] for t in BEYOND]}


def settings_of(names):
    """Distinct settings of the named tables, in order (shared ones once)."""
    out = []
    for n in names:
        for s in TABLES[n]:
            if s not in out:
                out.append(s)
    return out


def select(settings, only):
    """The settings whose folder names are in `only` (all when `only` is empty)."""
    from asymloc_jax.train import sweep

    if not only:
        return settings
    names = {sweep.setting_name(s): s for s in settings}
    unknown = [o for o in only if o not in names]
    if unknown:
        raise SystemExit(f"--only {' '.join(unknown)}: not a row of these tables; "
                         f"choose from {' '.join(names)}")
    return [names[o] for o in only]


def folder(workdir, setting):
    from asymloc_jax.train import sweep

    return os.path.join(workdir, sweep.setting_name(setting))


def finished(wd, steps):
    """True when `wd` holds an exported student trained for exactly `steps` steps."""
    if not os.path.exists(os.path.join(wd, "export", "student.json")):
        return False
    cfg = json.load(open(os.path.join(wd, "config.json")))
    if cfg["train"]["steps"] != steps:
        raise ValueError(f"{wd} was trained for {cfg['train']['steps']} steps, not "
                         f"--steps {steps}; use another --workdir")
    return True


def fmt_metrics(r):
    """acc@1, acc@3 (+- s.e.: studies.acc3_se), acc@5, MMA@3 (+- s.e. over pairs; the fraction
    of MNN matches within 3 px, averaged over pairs: a finer signal than acc when
    budgets are short)."""
    return [f"{r['acc@1']:.2f}", f"{r['acc@3']:.2f} +- {studies.acc3_se(r):.2f}",
            f"{r['acc@5']:.2f}", studies.fmt_mma(r)]


def methods_table(res, tt, sets):
    """Table 1 layout: one row per (method, asymmetric or not), the pairing that row
    reports (ss for symmetric, st for asymmetric), plus the other pairing's acc@3."""
    names = list(sets)
    head = ["Method", "Asym.", "pairing"]
    for n in names:
        head += [f"{n} acc@1", "acc@3", "acc@5", "MMA@3 (+- s.e.)"]
    head += [f"other pairing acc@3 ({names[0]})"]
    rows = [["Teacher (XFeat)", "", "tt"] + sum((fmt_metrics(tt[n]) for n in names), [])
            + [""]]
    for label, asym, setting, pairing in METHODS:
        r = res.get(json.dumps(setting, sort_keys=True))
        if r is None:
            rows.append([label, "yes" if asym else "no", pairing] + ["not run"] * 4 * len(names)
                        + [""])
            continue
        other = "ss" if pairing == "st" else "st"
        rows.append([label, "yes" if asym else "no", pairing]
                    + sum((fmt_metrics(r[n][pairing]) for n in names), [])
                    + [f"{other} {r[names[0]][other]['acc@3']:.2f}"])
    return markdown(head, rows)


def ablation_table(entries, res, sets, first_col):
    """One row per setting: st acc@1/3/5 and MMA@3 on each set, ss acc@3 on the held-out
    set."""
    names = list(sets)
    head = [first_col]
    for n in names:
        head += [f"{n} st acc@1", "st acc@3", "st acc@5", "st MMA@3 (+- s.e.)"]
    head += [f"ss acc@3 ({names[0]})"]
    rows = []
    for label, setting in entries:
        r = res.get(json.dumps(setting, sort_keys=True))
        if r is None:
            rows.append([label] + ["not run"] * (4 * len(names) + 1))
            continue
        rows.append([label] + sum((fmt_metrics(r[n]["st"]) for n in names), [])
                    + [f"{r[names[0]]['ss']['acc@3']:.2f}"])
    return markdown(head, rows)


def markdown(head, rows):
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", choices=list(TABLES) + ["all"], required=True)
    ap.add_argument("--steps", type=int, default=2000, help="student steps per setting")
    ap.add_argument("--workdir", default=os.path.join("runs", "xfeat_tables"))
    ap.add_argument("--eval-only", action="store_true",
                    help="tabulate finished settings only; train nothing")
    ap.add_argument("--only", nargs="*", action="extend", default=[],
                    help="folder names of the rows to train / evaluate (method=csd ...)")
    ap.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                    help="config overrides for every row, e.g. data.builtin=wheels")
    ap.add_argument("--shared", default=studies.DEFAULT_SHARED)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seqs-per-image", type=int, default=4)
    add_keypoints_arg(ap)
    a = ap.parse_args(argv)
    from asymloc_jax.train import sweep

    names = list(TABLES) if a.table == "all" else [a.table]
    settings = select(settings_of(names), a.only)
    spec = f"experiments/xfeat.py:steps={a.steps}"
    if not a.eval_only:
        sweep.run(spec, settings, a.workdir, overrides=a.set)
    sets = studies.eval_sets(a.seqs_per_image, a.shared)
    sp = a.keypoints == "subpixel"
    key = protocol_key(a.seqs_per_image, a.max_keypoints, sets, sp)
    teacher = CachedExtractor(asymloc_jax.load_extractor("xfeat", subpixel=sp))
    tt = {n: studies.evaluate_pairing(teacher, teacher, root, a.max_keypoints)
          for n, root in sets.items()}
    res, missing = {}, []
    for s in settings:
        wd = folder(a.workdir, s)
        if not finished(wd, a.steps):
            missing.append(wd)
            continue
        res[json.dumps(s, sort_keys=True)] = cached_eval(wd, teacher, sets, key,
                                                         a.max_keypoints, subpixel=sp)
    overrides = "".join(", " + o for o in a.set)
    budget = (f"0.17M XFeat-family students, {a.steps} steps each at 128x128, batch 4, "
              f"seed 0{overrides}; teacher-teacher acc@3 on {list(sets)[0]}: "
              f"{tt[list(sets)[0]]['acc@3']:.2f}\n\n")
    out = []
    for n in names:
        if n == "methods":
            md = methods_table(res, tt, sets)
        else:
            entries, col = {"terms": (TERMS, "loss terms"),
                            "lambda": (LAMBDA, "lambda_KD"),
                            "tau": (TAU, "tau_s / tau_t"),
                            "tau_d": (TAU_D, "tau_d"),
                            "kd_conf": (KD_CONF, "L_KD confidence"),
                            "beyond": (BEYOND, "objective")}[n]
            md = ablation_table(entries, res, sets, col)
        md = f"### {n}\n\n{budget}{md}"
        os.makedirs(a.workdir, exist_ok=True)
        with open(os.path.join(a.workdir, f"table_{n}.md"), "w") as f:
            f.write(md)
        out.append(md)
    print("\n".join(out))
    if missing:
        print("not finished (train them without --eval-only):", *missing, sep="\n  ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
