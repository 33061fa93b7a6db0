r"""Figure 5 (the Pareto curves) from `evaluate compare` results of the shipped students.

    python -m asymloc_jax.evaluate compare --bench val --out results/pareto/val \
        --models s50k=asymloc-xfeat-s50k s100k=asymloc-xfeat-s100k ...
    python -m experiments.pareto_xfeat --result results/pareto/val.json \
        --curve "AsymLoc=s50k,s100k,s170k" --curve "CSD=csd" --out docs/figures/pareto

Each point is one compare label: x its query's online GMACs at 480x640 (panels A, C) or
parameters (B, D, y per GMAC), y its share of tt (st: the asymmetric curve, ss: the
symmetric one) on val AUC@5 (A, B) and on the result's first other headline metric
(C, D), error bars one paired s.e. of the share. A curve is LABEL=label,label,... (the
curve's label is everything before the last '='). Writes OUT.png and OUT.md.
"""

import argparse
import sys

from asymloc_jax import cli, outputs
from asymloc_jax.evaluation import compare
from asymloc_jax.reporting import report
from asymloc_jax.models import presets


def parse_curve(text):
    """'LABEL=a,b' -> ('LABEL', ('a', 'b')); labels may hold '='."""
    label, sep, names = text.rpartition("=")
    names = tuple(s for s in names.split(",") if s)
    if not sep or not label or not names:
        raise ValueError(f"--curve {text!r}: expected LABEL=label[,label...]")
    return label, names


def rows(result, curves, group, metrics):
    """report.pareto_figure's rows: per curve label and pairing (st, ss) the share of
    tt of each metric on `group` with its paired s.e. (over tt)."""
    summ, diffs = result["summary"][group], result["paired"][group]
    out = []
    for curve, labels in curves:
        for lb in labels:
            if lb not in result["models"]:
                raise ValueError(f"--curve {curve!r}: {lb!r} is not a label of the result "
                                 f"({sorted(result['models'])})")
            _, preset, _ = report.model_info(result["models"][lb]["model"])
            s = presets.stats(preset)
            for asym, pairing, ref in ((True, "st", "vs_tt"), (False, "ss", "ss_vs_tt")):
                row = {"method": curve, "query": lb, "asym": asym,
                       "params_online": s["params"], "gmacs_480x640": s["gmacs_480x640"]}
                for m in metrics:
                    tt = summ["teacher"]["tt"][m]
                    row[m] = summ[lb][pairing][m] / tt
                    row[f"{m}_se"] = diffs[lb][ref][m]["se"] / tt
                out.append(row)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--result", required=True, help="an `evaluate compare` OUT.json")
    ap.add_argument("--curve", action="append", required=True, metavar="LABEL=l1,l2")
    ap.add_argument("--group", default=None, help="the result's group (default: its "
                    "pooled planar group, else its only set)")
    ap.add_argument("--out", required=True, help="path prefix of OUT.png / OUT.md")
    a = ap.parse_args(argv)
    try:
        curves = [parse_curve(c) for c in a.curve]
        result = compare.load(a.result)
        groups = list(result["summary"])
        group = a.group or ("real planar, pooled" if "real planar, pooled" in groups
                            else groups[0])
        if group not in groups:
            raise ValueError(f"--group {group!r}: the result has {groups}")
        metrics = ("auc@5", "mma@3")
        pts = rows(result, curves, group, metrics)
    except (ValueError, KeyError, FileNotFoundError) as e:
        ap.error(str(e))
    panels = tuple((letter, m, kind, f"{group} {m} (share of tt) {how}")
                   for (letter, kind, how), m in zip(
                       (("A", "gmacs", "vs GMACs"), ("B", "per_gmac", "per GMAC vs params"),
                        ("C", "gmacs", "vs GMACs"), ("D", "per_gmac", "per GMAC vs params")),
                       (metrics[0], metrics[0], metrics[1], metrics[1])))
    report.pareto_figure(pts, a.out + ".png", panels=panels, legend="figure")
    lines = [f"{group}, shares of tt (+- paired s.e.)", "",
             "| curve | label | params | GMACs | pairing | " + " | ".join(metrics) + " |",
             "|---|---|---|---|---|" + "---|" * len(metrics)]
    lines += [f"| {r['method']} | {r['query']} | {r['params_online']:,} | "
              f"{r['gmacs_480x640']:.3f} | {'st' if r['asym'] else 'ss'} | " + " | ".join(
                  f"{100 * r[m]:.0f}% +- {100 * r[m + '_se']:.0f}" for m in metrics) + " |"
              for r in pts]
    with outputs.atomic_path(a.out + ".md") as tmp, open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
