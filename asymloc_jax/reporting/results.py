r"""RESULTS.md's tables, generated from the committed records in one command.

    python -m asymloc_jax.reporting.results            # rewrites RESULTS.md's tables
    python -m asymloc_jax.reporting.results --check    # exit 1 if one is out of date

Every table of RESULTS.md sits between `<!-- table:NAME -->` and `<!-- /table -->`; its
spec is NAME in results/tables.json, its numbers the `evaluate compare` / `diagnose`
records of results/ (per-pair records, so a later model can be paired with them). A
spec: {"records": {ALIAS: path below results/}, "head": [column titles], "cells":
[[ALIAS, GROUP, METRIC, KIND(, LABEL)]], "rows": [{"name", "label", "text": [leading
literal cells], "records": {ALIAS: path} (this row's own), "metric" / "kind" (for
cells whose METRIC is "*" / KIND is "KIND"), "labels": {cell LABEL: this row's}}]}. A row without "label" is literal (a number recorded
before per-pair records were kept; its source is in its name). KIND:

* `value`: the label's st mean (tt: the teacher's), 3 decimals;
* `share`: the same and its share of tt, "0.447 (93%)";
* `pct`: the share of tt alone, "93%";
* `d:tt`, `d:LABEL`: the paired difference of st from tt's / LABEL's st, "+0.050 +- 0.006";
* `ss`, `ss_share`: the label's ss (both sides the model) as value / share;
* diagnose records: `diag` (the label's mean of METRIC, e.g. det@1) and `swap:PAIRING`
  (the mean of METRIC over that pairing: st, st_kpT, st_descT, tt).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

from asymloc_jax import cli, outputs
from asymloc_jax.evaluation import compare, stats

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BLOCK = re.compile(r"(<!-- table:([\w-]+) -->\n)(.*?)(<!-- /table -->)", re.S)


def _records(path, cache):
    if path not in cache:
        full = os.path.join(ROOT, "results", path)
        if not os.path.exists(full):
            raise FileNotFoundError(f"record results/{path} does not exist")
        with open(full) as f:
            res = json.load(f)
        cache[path] = compare.from_json(res) if "records" in res else res  # or diagnose
    return cache[path]


def _st(res, group, label):
    """The per-pair st records of `label` (tt: the teacher's) on a set or pooled group."""
    names = [ns for g, _, ns in compare.groups(res) if g == group]
    if not names:
        raise KeyError(f"group {group!r} is not in the record (it has "
                       f"{[g for g, _, _ in compare.groups(res)]})")
    return compare.select(res["records"]["tt"] if label == "tt" else
                          res["records"][label]["st"], names[0])


def cell(res, group, metric, kind, label):
    """One table cell (see the module docstring): values and shares as the record's
    summary reports them, differences paired pair by pair from its per-pair records."""
    if "per_pair" in res:  # a diagnose record
        s = res["summary"]
        if kind == "diag":
            return f"{s[label][metric]['mean']:.3f}"
        pairing = kind.split(":", 1)[1]
        row = s["teacher"]["swap"] if pairing == "tt" else s[label]["swap"]
        return f"{row[pairing][metric]['mean']:.3f}"
    if kind.startswith("d:"):
        d = stats.difference(_st(res, group, label), _st(res, group, kind[2:]), metric)
        return f"{d['diff']:+.3f} +- {d['se']:.3f}"
    summ = res["summary"][group]
    tt = summ["teacher"]["tt"][metric]
    v = tt if label == "tt" else summ[label]["ss" if kind.startswith("ss") else "st"][metric]
    if kind == "pct":
        return f"{100 * v / tt:.0f}%"
    if kind in ("share", "ss_share") and label != "tt":
        return f"{v:.3f} ({100 * v / tt:.0f}%)"
    return f"{v:.3f}"


def table(spec, cache):
    """The Markdown of one spec."""
    lines = ["| " + " | ".join(spec["head"]) + " |", "|" + "---|" * len(spec["head"])]
    for row in spec["rows"]:
        cells = [row["name"]] + list(row.get("text", []))
        if "label" in row:
            recs = {**spec.get("records", {}), **row.get("records", {})}
            for c in spec["cells"]:
                alias, group, metric, kind = c[:4]
                label = c[4] if len(c) > 4 else row["label"]
                label = row.get("labels", {}).get(label, label)
                metric = row["metric"] if metric == "*" else metric
                kind = row["kind"] if kind == "KIND" else kind
                cells.append(cell(_records(recs[alias], cache), group, metric, kind, label))
        if len(cells) != len(spec["head"]):
            raise ValueError(f"row {row['name']!r}: {len(cells)} cells for "
                             f"{len(spec['head'])} columns")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def render(text, specs):
    """RESULTS.md's text with every marked table regenerated; a marker without a spec
    is refused by name."""
    cache = {}

    def one(m):
        name = m.group(2)
        if name not in specs:
            raise KeyError(f"RESULTS.md table {name!r} has no spec in results/tables.json")
        return m.group(1) + table(specs[name], cache) + m.group(4)
    return BLOCK.sub(one, text)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.reporting.results",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", default=os.path.join(ROOT, "RESULTS.md"))
    ap.add_argument("--specs", default=os.path.join(ROOT, "results", "tables.json"))
    ap.add_argument("--check", action="store_true",
                    help="exit 1 (writing nothing) when a table differs from its records")
    a = ap.parse_args(argv)
    text = open(a.results).read()
    with open(a.specs) as f:
        specs = json.load(f)
    new = render(text, specs)
    names = [m.group(2) for m in BLOCK.finditer(text)]
    if a.check:
        stale = [n for n, o, w in zip(names, BLOCK.finditer(text), BLOCK.finditer(new))
                 if o.group(3) != w.group(3)]
        print(f"{len(names)} tables; out of date: {', '.join(stale) or 'none'}")
        return 1 if stale else 0
    with outputs.atomic_path(a.results) as tmp, open(tmp, "w") as f:
        f.write(new)
    print(f"regenerated {len(names)} tables of {a.results}: {', '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.reporting.results"))
