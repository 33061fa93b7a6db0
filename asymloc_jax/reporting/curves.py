r"""Learning curves from `evaluate compare` results: each point's share of the teacher,
the paired change between neighbouring points, the slope per doubling of the training
pairs, and the figure.

    python -m asymloc_jax.reporting.curves --real real.json --val val.json \
        --curve asymloc=52000:a1,104000:a2 --marker "CSD shipped=60000:csd" \
        --out docs/figures/learning_curve

real.json / val.json: `evaluate compare --bench real|val --out ...` results holding every
label named here; several files per bench (separate compare runs, e.g. a new point
judged later against the cached teacher) are merged when their protocol, sets and
teacher records agree, and a label may appear in only one of them. A curve is METHOD=PAIRS:LABEL,... in increasing PAIRS (training
pairs the student saw); a marker is one labelled point drawn alone. Writes OUT.png
(share of tt against pairs seen, log scale, one panel per headline metric, the paper's
budget and 95% of tt marked, each curve's slope per doubling extrapolated from its
last point as a dotted line), OUT.json (every number plotted, with standard errors) and
OUT.md (the table), and prints the table.

Two curves' points at the same PAIRS are also compared pair by pair (the first curve's
minus the other's, in shares of tt), and where they share two budgets or more, the
gap's change from the first shared budget to the last, (a1 - b1) - (a0 - b0) pair by
pair.

`--base OUT.json` extends a curve recorded earlier (this tool's OUT.json) whose students
or compare results are gone: a label the new compare results hold is judged anew, any
other keeps its recorded shares; a neighbour change, same-budget difference or gap
change is paired when the new results hold all its labels, else kept from the record
when it holds it (measured with the recorded points, even when one of them has been
judged again since), else listed under "not_paired" and in the table. The record's
teacher (tt) means must agree with the new results' within `--base-tolerance` (relative,
default 1%: RANSAC on another machine moves them by about 0.5%), and its protocol must
be the same where it records one. Points and changes carry "source": "judged" or
"record". Share of tt: the student's mean on the group over the teacher's (st / tt, both on the
same pairs); its standard error is the paired difference's over tt. The change between
neighbouring points is the paired difference of their st records (same pairs, same
order), so its error is far smaller than either share's. Slope per doubling: the least
squares slope of share against log2(pairs); with two points it is their paired change,
with more its error is propagated from the neighbours' paired changes (independent
pairs assumed), a plain estimate to read with the points, not a fit of a model.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from asymloc_jax import cli, outputs
from asymloc_jax.evaluation import compare, stats

PAPER_PAIRS = 6_000_000  # the paper's training budget (about 6M pairs)
# (panel title, result: "real" | "val", group, metric); the first three are drawn
HEADLINE = (("real planar AUC@5", "real", "real planar, pooled", "auc@5"),
            ("Strecha pose AUC@10", "real", "strecha", "auc@10"),
            ("val AUC@5", "val", "val", "auc@5"),
            ("real planar acc@3", "real", "real planar, pooled", "acc@3"),
            ("real planar MMA@3", "real", "real planar, pooled", "mma@3"),
            ("val MMA@3", "val", "val", "mma@3"))
DRAWN = 3


def _records(result, group):
    """{label or "tt": st records of the group}, the group a set or the pooled planar
    sets (as compare.tabulate names them)."""
    names = dict((g, n) for g, _, n in compare.groups(result))
    if group not in names:
        raise KeyError(f"no group {group!r} in the {result['bench']} result; groups: "
                       f"{sorted(names)}")
    recs = result["records"]
    out = {"tt": compare.select(recs["tt"], names[group])}
    for lb, by in recs.items():
        if lb != "tt":
            out[lb] = compare.select(by["st"], names[group])
    return out


def merge(results):
    """One compare result from several of the same bench and protocol (their teacher
    records must be the same pairs with the same errors); labels must not repeat."""
    first = results[0]
    out = {**first, "records": dict(first["records"]), "models": dict(first["models"])}
    for r in results[1:]:
        for key in ("bench", "protocol", "sets"):
            if r[key] != first[key]:
                raise ValueError(f"cannot merge compare results with different {key}: "
                                 f"{first[key]!r} and {r[key]!r}")
        if _errors(r["records"]["tt"]) != _errors(first["records"]["tt"]):
            raise ValueError("cannot merge compare results whose teacher (tt) records "
                             "differ: not the same protocol, cache or code")
        for lb, by in r["records"].items():
            if lb == "tt":
                continue
            if lb in out["records"]:
                raise ValueError(f"label {lb!r} is in more than one {first['bench']} result")
            out["records"][lb] = by
            out["models"][lb] = r["models"].get(lb)
    return out


def _errors(records_by_set):
    return {n: [(stats.pair_key(x), list(x["errors"])) for x in recs]
            for n, recs in records_by_set.items()}


def share(results, label):
    """{title: {"st", "tt", "share", "se"}} of one label on every HEADLINE metric."""
    out = {}
    for title, which, group, metric in HEADLINE:
        recs = _records(results[which], group)
        if label not in recs:
            raise KeyError(f"label {label!r} is not in the {which} result (labels: "
                           f"{[k for k in recs if k != 'tt']})")
        d = stats.difference(recs[label], recs["tt"], metric)
        tt = d["b"]
        out[title] = {"st": d["a"], "tt": tt, "share": d["a"] / tt if tt else math.nan,
                      "se": d["se"] / tt if tt else math.nan}
    return out


def change(results, a, b):
    """{title: paired difference of b's st over a's, in shares of tt (diff, se)}."""
    out = {}
    for title, which, group, metric in HEADLINE:
        recs = _records(results[which], group)
        d = stats.difference(recs[b], recs[a], metric)
        tt = float(np.mean(stats.values(recs["tt"], metric)))
        out[title] = {"diff": d["diff"] / tt, "se": d["se"] / tt}
    return out


def gap_change(results, a0, b0, a1, b1):
    """{title: (a1 - b1) - (a0 - b0), pair by pair, in shares of tt (diff, se)}: how the
    gap between two methods moved from one budget (a0, b0) to another (a1, b1). The
    per-pair combination keeps the correlation the shared pairs carry, which treating
    the two same-budget differences as independent would not."""
    out = {}
    for title, which, group, metric in HEADLINE:
        recs = _records(results[which], group)
        keys = [stats.pair_key(r) for r in recs["tt"]]
        for lb in (a0, b0, a1, b1):
            if [stats.pair_key(r) for r in recs[lb]] != keys:
                raise ValueError(f"{lb!r}'s {group} records are not tt's pairs")
        v = {lb: stats.values(recs[lb], metric) for lb in (a0, b0, a1, b1)}
        d = (v[a1] - v[b1]) - (v[a0] - v[b0])
        tt = float(np.mean(stats.values(recs["tt"], metric)))
        se = float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else math.nan
        out[title] = {"diff": float(np.mean(d)) / tt, "se": se / tt}
    return out


def budget_for(target, pairs, share_now, per_doubling):
    """Training pairs at which the share would reach target, extrapolating the slope
    from the last point; None when the slope is not positive."""
    if not per_doubling > 0:
        return None
    return float(pairs * 2.0 ** ((target - share_now) / per_doubling))


def _tt_means(results):
    """{title: tt's mean} of the compare results on every HEADLINE metric."""
    out = {}
    for title, which, group, metric in HEADLINE:
        recs = _records(results[which], group)
        out[title] = float(np.mean(stats.values(recs["tt"], metric)))
    return out


def check_base(results, base, tolerance=0.01):
    """Raises ValueError unless the recorded curve `base` (an OUT.json) was judged
    against the same teacher: every recorded tt mean within `tolerance` (relative) of
    the new results' and, where the record names them, the same protocols. Returns
    {title: (recorded tt, judged tt)}."""
    for which, proto in base.get("protocol", {}).items():
        # a record written before protocols had names is the `asymloc` protocol: its
        # keys must agree, the keys added since (name, estimator, metrics) must be those
        # of `asymloc`
        got = results.get(which, {}).get("protocol", {})
        older = {"name": "asymloc", "homography_estimator": "ransac"}
        if which in results and any(got.get(k, older.get(k)) != v for k, v in
                                    {**older, **proto}.items()):
            raise ValueError(f"the --base record's {which} protocol {proto!r} is not the "
                             f"new results' {results[which]['protocol']!r}")
    new = _tt_means(results)
    out = {}
    entries = [pt for c in base.get("curves", {}).values() for pt in c["points"]]
    entries += list(base.get("markers", {}).values())
    for e in entries:
        for title, sh in e["shares"].items():
            if title not in new:
                continue
            old = sh["tt"]
            if abs(old - new[title]) > tolerance * max(abs(old), 1e-12):
                raise ValueError(
                    f"the --base record's teacher differs from the judged one on {title}: "
                    f"tt {old:.4f} recorded, {new[title]:.4f} now (more than "
                    f"{tolerance:.1%}): not the same pairs, teacher or protocol")
            out[title] = (old, new[title])
    return out


def _index(base):
    """A recorded OUT.json's points (by label), changes, same-budget differences and
    gap changes, for `build`'s base."""
    idx = {"points": {}, "changes": {}, "between": {}, "gap_changes": {}}
    for c in (base or {}).get("curves", {}).values():
        for pt in c["points"]:
            idx["points"].setdefault(pt["label"], pt["shares"])
        for ch in c["changes"]:
            idx["changes"][(ch["from"], ch["to"])] = ch["shares"]
    for m in (base or {}).get("markers", {}).values():
        idx["points"].setdefault(m["label"], m["shares"])
    for bt in (base or {}).get("between", []):
        idx["between"][(bt["a"], bt["b"])] = bt["shares"]
    for g in (base or {}).get("gap_changes", []):
        idx["gap_changes"][(tuple(g["from"]), tuple(g["to"]))] = g["shares"]
    return idx


def build(results, curves, markers=(), base=None):
    """The record written to OUT.json: per curve its points (pairs, label, shares),
    neighbour changes and slopes; per marker its shares. `base`: an earlier OUT.json
    whose points and changes stand in for labels the results do not hold (module
    docstring; check it with `check_base` first)."""
    rec = {"headline": [h[0] for h in HEADLINE], "paper_pairs": PAPER_PAIRS,
           "protocol": {w: r["protocol"] for w, r in results.items()},
           "curves": {}, "markers": {}, "not_paired": []}
    idx = _index(base)

    def judged(*labels):
        return all(lb in r["records"] for r in results.values() for lb in labels)

    def point(lb):
        if base is None or judged(lb):
            return share(results, lb), "judged"
        if lb in idx["points"]:
            return idx["points"][lb], "record"
        raise KeyError(f"label {lb!r} is neither in the compare results nor in the "
                       "--base record")

    def paired_or_recorded(kind, key, labels, compute, what):
        if base is None or judged(*labels):
            return compute(), "judged"
        if key in idx[kind]:
            return idx[kind][key], "record"
        missing = [lb for lb in labels if not judged(lb)]
        rec["not_paired"].append({"what": what, "labels": list(labels),
                                  "reason": f"no per-pair records of {missing}"})
        return None, None

    for method, pts in curves.items():
        pts = sorted(pts)
        got = [point(lb) for _, lb in pts]
        shares = [sh for sh, _ in got]
        changes, sources = [], []
        for i in range(len(pts) - 1):
            a, b = pts[i][1], pts[i + 1][1]
            c, src = paired_or_recorded("changes", (a, b), (a, b),
                                        lambda a=a, b=b: change(results, a, b),
                                        f"{method}: {b} - {a}")
            if c is None:
                raise ValueError(f"{method}: the change {a} -> {b} cannot be paired "
                                 f"({rec['not_paired'][-1]['reason']}) and the --base "
                                 "record does not hold it: judge both in one compare run")
            changes.append(c)
            sources.append(src)
        slopes = {}
        for title in rec["headline"]:
            s, se = stats.slope([p for p, _ in pts], [sh[title]["share"] for sh in shares],
                          [(c[title]["diff"], c[title]["se"]) for c in changes])
            last = shares[-1][title]["share"]
            slopes[title] = {"per_doubling": s, "se": se,
                             "pairs_for_95": budget_for(0.95, pts[-1][0], last, s)
                             if last < 0.95 else pts[-1][0]}
        rec["curves"][method] = {
            "points": [{"pairs": p, "label": lb, "shares": sh, "source": src}
                       for (p, lb), (sh, src) in zip(pts, got)],
            "changes": [{"from": pts[i][1], "to": pts[i + 1][1], "shares": c,
                         "source": sources[i]} for i, c in enumerate(changes)],
            "slopes": slopes}
    for name, (p, lb) in dict(markers).items():
        sh, src = point(lb)
        rec["markers"][name] = {"pairs": p, "label": lb, "shares": sh, "source": src}
    # two methods at the same budget, pair by pair (the first curve minus the other)
    rec["between"] = []
    names = list(curves)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            at_b = dict(curves[b])
            for p, lb in sorted(curves[a]):
                if p in at_b:
                    bl = at_b[p]
                    sh, src = paired_or_recorded(
                        "between", (lb, bl), (lb, bl),
                        lambda lb=lb, bl=bl: change(results, bl, lb),
                        f"{lb} - {bl} at {p:,}")
                    if sh is not None:
                        rec["between"].append({"pairs": p, "a": lb, "b": bl,
                                               "shares": sh, "source": src})
    # how each same-budget gap moved from the first shared budget to the last
    rec["gap_changes"] = []
    for a in names:
        for b in names[names.index(a) + 1:]:
            common = [bt for bt in rec["between"] if bt["a"] in dict(curves[a]).values()
                      and bt["b"] in dict(curves[b]).values()]
            if len(common) >= 2:
                f, t = common[0], common[-1]
                labels = (f["a"], f["b"], t["a"], t["b"])
                sh, src = paired_or_recorded(
                    "gap_changes", ((f["a"], f["b"]), (t["a"], t["b"])), labels,
                    lambda: gap_change(results, *labels),
                    f"({t['a']} - {t['b']}) - ({f['a']} - {f['b']})")
                if sh is not None:
                    rec["gap_changes"].append({
                        "from_pairs": f["pairs"], "to_pairs": t["pairs"],
                        "from": [f["a"], f["b"]], "to": [t["a"], t["b"]],
                        "shares": sh, "source": src})
    return rec


def markdown(rec):
    lines = ["| curve | pairs | label | " + " | ".join(rec["headline"]) + " |",
             "|---|---|---|" + "---|" * len(rec["headline"])]

    def tag(e):
        return " (recorded)" if e.get("source") == "record" else ""

    def row(name, p, lb, sh):
        cells = [f"{sh[t]['share']:.1%} +- {sh[t]['se']:.1%}" for t in rec["headline"]]
        lines.append(f"| {name} | {p:,} | {lb} | " + " | ".join(cells) + " |")

    for method, c in rec["curves"].items():
        for pt in c["points"]:
            row(method, pt["pairs"], pt["label"] + tag(pt), pt["shares"])
    for name, m in rec["markers"].items():
        row(name, m["pairs"], m["label"] + tag(m), m["shares"])
    for method, c in rec["curves"].items():
        for ch in c["changes"]:
            cells = [f"{ch['shares'][t]['diff']:+.1%} +- {ch['shares'][t]['se']:.1%}"
                     for t in rec["headline"]]
            lines.append(f"| {method}: {ch['to']} - {ch['from']} (paired){tag(ch)} | | | "
                         + " | ".join(cells) + " |")
        cells = []
        for t in rec["headline"]:
            s = c["slopes"][t]
            b = s["pairs_for_95"]
            reached = c["points"][-1]["shares"][t]["share"] >= 0.95
            if len(c["points"]) < 2:
                cells.append("one point: no slope")
                continue
            cells.append(f"{s['per_doubling']:+.1%} +- {s['se']:.1%} per doubling" + (
                "; at or above 95% already" if reached else
                f"; 95% at ~{b:,.0f} pairs" if b else "; no 95% (slope <= 0)"))
        lines.append(f"| {method}: slope | | | " + " | ".join(cells) + " |")
    for bt in rec.get("between", []):
        cells = [f"{bt['shares'][t]['diff']:+.1%} +- {bt['shares'][t]['se']:.1%}"
                 for t in rec["headline"]]
        lines.append(f"| {bt['a']} - {bt['b']} (paired, same budget){tag(bt)} | "
                     f"{bt['pairs']:,} | | "
                     + " | ".join(cells) + " |")
    for g in rec.get("gap_changes", []):
        cells = [f"{g['shares'][t]['diff']:+.1%} +- {g['shares'][t]['se']:.1%}"
                 for t in rec["headline"]]
        lines.append(f"| ({g['to'][0]} - {g['to'][1]}) - ({g['from'][0]} - {g['from'][1]}) "
                     f"(paired, the gap's change){tag(g)} | {g['from_pairs']:,} -> "
                     f"{g['to_pairs']:,} | | " + " | ".join(cells) + " |")
    for n in rec.get("not_paired", []):
        lines.append(f"| {n['what']}: not paired ({n['reason']}) | | | "
                     + " | ".join("" for _ in rec["headline"]) + " |")
    return "\n".join(lines)


def figure(rec, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = rec["headline"][:DRAWN]
    fig, axes = plt.subplots(1, len(titles), figsize=(4.2 * len(titles), 3.6), sharey=True)
    colours = {"asymloc": "tab:blue", "csd": "tab:orange", "asymloc-tkp": "tab:green"}
    for ax, title in zip(np.atleast_1d(axes), titles):
        for method, c in rec["curves"].items():
            p = [pt["pairs"] for pt in c["points"]]
            y = [pt["shares"][title]["share"] for pt in c["points"]]
            e = [pt["shares"][title]["se"] for pt in c["points"]]
            ax.errorbar(p, y, yerr=e, marker="o", capsize=3, label=method,
                        color=colours.get(method))
        for method, c in rec["curves"].items():  # the local slope, extrapolated
            last, sl = c["points"][-1], c["slopes"][title]["per_doubling"]
            if len(c["points"]) > 1 and sl == sl:
                x = np.geomspace(last["pairs"], rec["paper_pairs"], 20)
                y = last["shares"][title]["share"] + sl * np.log2(x / last["pairs"])
                ax.plot(x, y, ":", color=colours.get(method), lw=1)
        for name, m in rec["markers"].items():
            ax.errorbar([m["pairs"]], [m["shares"][title]["share"]],
                        yerr=[m["shares"][title]["se"]], marker="s", ls="none", capsize=3,
                        mfc="none", label=name,
                        color=colours.get(name.split()[0].lower(), "grey"))
        ax.axvline(rec["paper_pairs"], color="k", ls=":", lw=1)
        ax.text(rec["paper_pairs"], 1.13, "paper's budget ", fontsize=8, va="top",
                ha="right")
        ax.axhline(0.95, color="grey", ls="--", lw=1)
        ax.text(2.2e4, 0.955, "95% of tt", fontsize=8, color="grey")
        ax.set_xscale("log")
        ax.set_xlim(2e4, 1.2e7)
        ax.set_ylim(0.6, 1.15)
        ax.set_title(title)
        ax.set_xlabel("training pairs seen")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("student / teacher (st / tt)")
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    with outputs.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def _points(text, what):
    try:
        pts = []
        for item in text.split(","):
            p, lb = item.split(":", 1)
            pts.append((int(p), lb))
    except ValueError:
        raise ValueError(f"{what} wants PAIRS:LABEL[,PAIRS:LABEL...], got {text!r}") from None
    if [p for p, _ in pts] != sorted(set(p for p, _ in pts)):
        raise ValueError(f"{what}: the pairs must increase, got {text!r}")
    return pts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--real", required=True, nargs="+",
                    help="`evaluate compare --bench real` OUT.json (one or more)")
    ap.add_argument("--val", required=True, nargs="+",
                    help="`evaluate compare --bench val` OUT.json (one or more)")
    ap.add_argument("--curve", action="append", default=[], metavar="METHOD=PAIRS:LABEL,..")
    ap.add_argument("--marker", action="append", default=[], metavar="NAME=PAIRS:LABEL")
    ap.add_argument("--out", required=True, help="path prefix of OUT.png / .json / .md")
    ap.add_argument("--base", help="an earlier OUT.json: labels the results do not hold "
                    "keep its recorded shares and changes")
    ap.add_argument("--base-tolerance", type=float, default=0.01,
                    help="relative agreement asked of the record's and the results' tt")
    a = ap.parse_args(argv)
    try:
        curves, markers = {}, {}
        for c in a.curve:
            method, _, pts = c.partition("=")
            curves[method] = _points(pts, f"--curve {c!r}")
        for m in a.marker:
            name, _, pt = m.partition("=")
            (markers[name],) = _points(pt, f"--marker {m!r}")
        if not curves:
            raise ValueError("give at least one --curve")
        results = {}
        for which, paths in (("real", a.real), ("val", a.val)):
            for path in paths:
                if not os.path.exists(path):
                    raise FileNotFoundError(f"--{which} {path}: no such file")
            results[which] = merge([compare.load(p) for p in paths])
            if results[which]["bench"] != which:
                raise ValueError(f"--{which} got a {results[which]['bench']!r} result")
        base = None
        if a.base:
            if not os.path.exists(a.base):
                raise FileNotFoundError(f"--base {a.base}: no such file")
            with open(a.base) as f:
                base = json.load(f)
            for title, (old, new) in check_base(results, base, a.base_tolerance).items():
                print(f"tt {title}: {old:.4f} recorded, {new:.4f} judged")
        rec = build(results, curves, markers, base)
    except (ValueError, KeyError, FileNotFoundError) as e:
        ap.error(str(e.args[0] if isinstance(e, KeyError) else e))
    os.makedirs(os.path.dirname(os.path.abspath(a.out)) or ".", exist_ok=True)
    md = markdown(rec)
    with outputs.atomic_path(a.out + ".json") as tmp, open(tmp, "w") as f:
        json.dump(rec, f, indent=1)
    with outputs.atomic_path(a.out + ".md") as tmp, open(tmp, "w") as f:
        f.write(md + "\n")
    figure(rec, a.out + ".png")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
