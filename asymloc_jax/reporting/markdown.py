"""Markdown reports of evaluation records: `evaluate compare`'s (`compare_report`: the
headline table of st and its share of tt, the paired differences, every set's and
scene's metrics) and `evaluate diagnose`'s (`diagnose_report`)."""

from __future__ import annotations

import numpy as np

from asymloc_jax.evaluation import compare, diagnose, stats


def _headline(result, kind):
    if kind == "planar":
        return tuple(result["protocol"].get("planar_headline", compare.HEADLINE["planar"]))
    return compare.HEADLINE[kind]


def compare_report(result):
    """The report: a headline table (st, share of tt, paired differences), then each
    set's / scene's metrics for tt, st and ss."""
    base = result.get("baseline")
    summ, diffs = result["summary"], result["paired"]
    labels = list(result["models"])
    p = result["protocol"]
    est = {"ransac": "OpenCV RANSAC", "magsac": "OpenCV MAGSAC++"}[
        p.get("homography_estimator", "ransac")]
    lines = [f"# compare, bench {result['bench']}, protocol {p.get('name', 'asymloc')}",
             "",
             f"{p['keypoints']} keypoints per image, {p['resolution']}; MNN; "
             f"homographies: {est} {p['homography_ransac_px']:g} px, mean corner "
             f"error; poses: essential matrix, RANSAC {p['pose_ransac_px']:g} px, "
             f"max(rotation, translation angle); every metric averaged over "
             f"{p['ransac_orders']} (homographies) / {p['pose_ransac_orders']} (poses) "
             f"RANSAC orders of each pair's matches; the map / "
             f"query assignment drawn per pair (seed {p['assignment_seed']}), the same "
             f"for every model. tt = teacher on both sides; st = the model's query "
             f"against the teacher's map (with the model's map options); ss = the model "
             f"on both sides. d = paired difference, mean +- its standard error over "
             f"the pairs. {result['seconds']:.0f} s.",
             "", "Models: " + "; ".join(f"`{lb}` = `{m['spec']}`"
                                        for lb, m in result["models"].items()), ""]
    pooled_ = [g for g in summ if g == "real planar, pooled"]
    head_groups = pooled_ + [g for g in summ if not _is_scene(g, summ) and (
        _kind(summ[g]) == "pose" or not pooled_)]
    heads = [(g, m) for g in head_groups for m in _headline(result, _kind(summ[g]))]
    per_set = [(g, _headline(result, _kind(summ[g]))[0]) for g in summ
               if g not in head_groups]
    for title, cols in (("Headline (st, share of tt)", heads),
                        ("Per set and scene (st, share of tt)", per_set)):
        if not cols:
            continue
        lines += [f"## {title}", "",
                  "| model | " + " | ".join(f"{g} {m}" for g, m in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        row = ["teacher (tt)"] + [f"{summ[g]['teacher']['tt'][m]:.3f}" for g, m in cols]
        lines.append("| " + " | ".join(row) + " |")
        for lb in labels:
            cells = []
            for g, m in cols:
                v, t = summ[g][lb]["st"][m], summ[g]["teacher"]["tt"][m]
                cells.append(f"{v:.3f} ({100 * v / t:.0f}%)" if t > 0 else f"{v:.3f}")
            lines.append(f"| {lb} | " + " | ".join(cells) + " |")
        lines.append("")
    for ref in ("vs_tt",) + (("vs_baseline",) if base else ()):
        title = "st - tt" if ref == "vs_tt" else f"st - {base}'s st"
        lines += [f"## Paired differences, {title}", "",
                  "| model | " + " | ".join(f"{g} d {m}" for g, m in heads) + " |",
                  "|---|" + "---|" * len(heads)]
        for lb in labels:
            if ref not in diffs[heads[0][0]][lb]:
                continue
            cells = [_d(diffs[g][lb][ref][m]) for g, m in heads]
            lines.append(f"| {lb} | " + " | ".join(cells) + " |")
        lines.append("")
    if result.get("seed_groups"):
        lines += _seed_group_lines(result)
    for g in summ:
        kind = _kind(summ[g])
        ms = compare.planar_metrics(result) if kind == "planar" else stats.POSE_METRICS
        extra = ("failures",) if kind == "pose" else ()
        n = summ[g]["teacher"]["tt"]["num_pairs"]
        lines += [f"## {g} ({n} pairs)", "",
                  "| model | pairing | " + " | ".join(ms + extra) + " | matches |",
                  "|---|---|" + "---|" * (len(ms) + len(extra) + 1)]
        for lb, by in summ[g].items():
            for pairing, s in by.items():
                cells = [f"{s[m]:.3f}" for m in ms + extra]
                lines.append(f"| {lb} | {pairing} | " + " | ".join(cells)
                             + f" | {s['matches']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def _seed_group_lines(result):
    """The methods-over-seeds table of a result with seed groups."""
    sg, base = result["seed_groups"], result["group_baseline"]
    lines = [f"## Methods over seeds, st - {base}'s st (seed means, paired over pairs)", "",
             "| group | set | metric | d +- s.e. | same-seed d | seeds agree | spread |",
             "|---|---|---|---|---|---|---|"]
    for name, by_set in sg.items():
        for g, by_m in by_set.items():
            for m, d in by_m.items():
                lines.append(f"| {name} | {g} | {m} | {d['diff']:+.3f} +- {d['se']:.3f} | "
                             + ", ".join(f"{x:+.3f}" for x in d["per_seed"])
                             + f" | {'yes' if d['consistent'] else 'no'} | "
                             f"{d['a_spread']:.3f} / {d['b_spread']:.3f} |")
    return lines + [""]


def _d(d):
    return f"{d['diff']:+.3f} +- {d['se']:.3f}"


def _kind(group_summary):
    return "pose" if "auc@10" in group_summary["teacher"]["tt"] else "planar"


def _is_scene(g, summ):
    return any(g != o and g.startswith(o + " ") for o in summ)


def _ms(d, digits=3):
    if not np.isfinite(d["mean"]):
        return "-"
    return f"{d['mean']:.{digits}f} +- {d['se']:.{digits}f}"


def _pd(d, digits=3):
    return f"{d['diff']:+.{digits}f} +- {d['se']:.{digits}f}"


def diagnose_report(result, baseline=None):
    s = result["summary"]
    n = sum(result["sets"].values())
    lines = [f"# Diagnostics, {result['bench']} ({n} planar pairs; "
             f"{result['protocol']['keypoints']} keypoints, teacher "
             f"{result['protocol']['teacher']})", "",
             "## Detector agreement and descriptor fidelity (mean +- s.e. over pairs)", "",
             "| model | det@1 | det@3 | cell argmax | cosine | nn@0 | nn@2 |",
             "|---|---|---|---|---|---|---|"]
    lines.append(f"| teacher | 1 | 1 | 1 | 1 | 1 | {_ms(s['teacher']['nn@2'])} |")
    labels = [k for k in s if k != "teacher"]
    for lab in labels:
        r = s[lab]
        lines.append(f"| {lab} | " + " | ".join(_ms(r[k]) for k in diagnose.DETECTOR + diagnose.DESCRIPTOR)
                     + " |")
    lines += ["", "## The swap (query against the teacher's map; acc@3 / AUC@5 / MMA@3)",
              "", "| model | pairing | acc@3 | AUC@5 | MMA@3 | d AUC@5 vs tt |",
              "|---|---|---|---|---|---|"]
    tt = s["teacher"]["swap"]["tt"]
    lines.append("| teacher | tt | " + " | ".join(_ms(tt[m]) for m in diagnose.SWAP_METRICS)
                 + " | - |")
    for lab in labels:
        for p in diagnose.SWAPS:
            r = s[lab]["swap"][p]
            lines.append(f"| {lab} | {p} | " + " | ".join(_ms(r[m]) for m in diagnose.SWAP_METRICS)
                         + f" | {_pd(s[lab]['vs_teacher'][f'{p}:auc@5'])} |")
    objectives = result["protocol"].get("objectives", diagnose.OBJECTIVES) or {}
    if objectives:
        lines += ["", "## Objectives with the model, and with the teacher, in the "
                  "student's place (lower is better for the objective)", "",
                  "| objective | teacher | " + " | ".join(labels) + " |",
                  "|---|---|" + "---|" * len(labels)]
    for o in objectives:
        k = f"obj:{o}"
        lines.append(f"| {o} | {_ms(s['teacher'][k])} | " + " | ".join(
            f"{_ms(s[lab][k])} (model - teacher {_pd(s[lab]['vs_teacher'][k])})"
            for lab in labels) + " |")
    if baseline:
        lines += ["", f"## Paired differences from {baseline}", "",
                  "| model | " + " | ".join(diagnose.DETECTOR + diagnose.DESCRIPTOR) +
                  " | st_kpT AUC@5 | st_descT AUC@5 | st AUC@5 | st MMA@3 |",
                  "|---|" + "---|" * (len(diagnose.DETECTOR + diagnose.DESCRIPTOR) + 4)]
        for lab in labels:
            if lab == baseline:
                continue
            vb = s[lab]["vs_baseline"]
            lines.append(f"| {lab} | " + " | ".join(_pd(vb[k]) for k in diagnose.DETECTOR + diagnose.DESCRIPTOR)
                         + f" | {_pd(vb['st_kpT:auc@5'])} | {_pd(vb['st_descT:auc@5'])} | "
                         f"{_pd(vb['st:auc@5'])} | {_pd(vb['st:mma@3'])} |")
    return "\n".join(lines) + "\n"
