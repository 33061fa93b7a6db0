r"""Paired comparison of trained students on the same held-out pairs.

    python -m experiments.paired_xfeat --students csd=runs/w/method=csd \
        asymloc=runs/w/method=asymloc [--baseline csd[:ss]] [--pairing st] [--seqs-per-image 4]

Every student is evaluated on the same pairs with the same teacher/student assignment
(evaluation/studies.py's protocol; evaluations are cached in each folder's
`heldout_eval.json`, studies.cached_eval, and redone once when they predate the
per-pair records). Two students' per-pair outcomes are then compared pair by pair:
acc@T differences are counted on the pairs where exactly one of them is within T px
(the discordant pairs), MMA@3 differences carry the paired standard error. Because the
pairs' difficulty is shared, this separates students that the unpaired
standard errors of the tables cannot. Each student is also compared with the
teacher-teacher result on the same pairs (its gap to the teacher) and with its own
other pairing (st against ss: asymmetric against symmetric use). `--baseline
standard:ss` compares every student's `--pairing` with the baseline used the other way
(the paper's asymmetric student against the symmetric Standard one). Per-photo MMA@3
differences show whether a gap holds on each held-out photo or comes from one.
A student may be a shipped name: its evaluations are cached under `--cache` (default
runs/shipped_eval/<name>/, shared with pareto_xfeat.py). `--photos train` compares on
pairs of the 23 training photos instead (other crops and
homographies than training drew), for choices that must not look at the held-out
photos; `--photos val` on one pair per `val` photo of ../shared/data/photos (328 pairs,
240x320; plus the two real HPatches sequences and the boat pair): the corpus students'
protocol. `--groups asymloc=a0,a1 csd=c0,c1 --group-baseline csd` adds a table of methods
over seeds (students named by their labels, one per seed, in the same seed order in
every group): each group's seed-mean acc@3 / AUC@5 / MMA@3 with the seeds' spread, and
its difference from the baseline group pair by pair (metrics.seed_group_difference:
paired s.e. over the pairs, the same-seed differences, whether they agree in sign).
`--baseline a --twin a1` (a1: a's recipe at another seed) adds the ablation verdicts:
each student above, below or level with a on AUC@5 and MMA@3, a difference counting
only beyond two paired s.e. and a1's own difference (the seed noise); `--figure
ablations.png` draws them. `--ablations docs/figures/ablations.json` keeps the arms in a
record, so that arms evaluated on different days draw in one figure: each run adds (or
re-evaluates) its arms, refused unless its protocol and its reference's values are the
record's; without `--twin` the record's seed-twin difference decides; `--ablations R
--figure F` alone redraws F from R. `--ransac-orders 16` averages each pair's homography metrics
over 16 orders of its matches: OpenCV's RANSAC draws its samples by the matches' order,
and on the val pairs that noise is most of the paired AUC@5 s.e. (0.019 -> 0.005).
Writes the table, then every set's overall metrics, to stdout (and `--out`).
"""

import argparse
import json
import os
import sys

import numpy as np

import asymloc_jax
from asymloc_jax.evaluation.studies import compare, photo_of
from asymloc_jax.evaluation import studies
from asymloc_jax import data, outputs
from asymloc_jax.evaluation import metrics
from asymloc_jax.evaluation import report
from asymloc_jax.models import shipped
from asymloc_jax.deploy.feature_cache import CachedExtractor

OTHER = {"st": "ss", "ss": "st"}  # a pairing's counterpart for the own-use comparison


def only_photos(records, names):
    """The per-pair records whose photo is one of `names`, in the records' order. The
    name "skimage" stands for the 16 photos of data.BUILTIN_TRAIN (the photos a student
    trained with data.builtin=skimage saw). A name with no pairs in `records` is
    refused."""
    have = {photo_of(r["seq"]) for r in records}
    keep = set()
    for n in names:
        want = set(data.BUILTIN_TRAIN) if n == "skimage" else {n}
        if not want & have:
            raise ValueError(f"--only-photos: this set has no pairs of {n!r}; its photos "
                             f"are {sorted(have)}")
        keep |= want
    return [r for r in records if photo_of(r["seq"]) in keep]


def row(label, ref, c):
    a3, m = c["acc@3"], c["mma@3"]
    photos = (", ".join(f"{p} {d:+.3f}" for p, d in c["photos"].items())
              if len(c["photos"]) <= 12 else f"({len(c['photos'])} photos)")
    (a_acc, b_acc), (a_mma, b_mma) = c["values"]["acc@3"], c["values"]["mma@3"]
    return (f"| {label} | {ref} | {a_acc:.2f} / {b_acc:.2f} | {a_mma:.3f} / {b_mma:.3f} | "
            f"{a3['diff']:+.2f} +- {a3['se']:.2f} | "
            f"{a3['a_better']} / {a3['b_better']} | {c['acc@5']['diff']:+.2f} +- "
            f"{c['acc@5']['se']:.2f} | {c['auc@5']['diff']:+.3f} +- {c['auc@5']['se']:.3f} | "
            f"{m['diff']:+.3f} +- {m['se']:.3f} | "
            f"{m['a_better']} / {m['b_better']} | {photos} |")


def table(records, tt, baseline, pairing, own=None, baseline_pairing=None):
    """records {label: per-pair records of `pairing`}, tt: the teacher's, own {label:
    records of the other pairing} (st against the same student's ss) -> markdown.
    The baseline is used with `baseline_pairing` (default `pairing`; the other pairing
    reads its records from `own`)."""
    lines = ["| student | compared with | acc@3 (student / other) | MMA@3 (student / other) "
             "| d acc@3 (+- paired s.e.) | pairs better at 3 px (student / other) | d acc@5 "
             "| d AUC@5 (+- paired s.e.) | d MMA@3 (+- paired s.e.) "
             "| pairs with higher MMA (student / other) | d MMA@3 per photo |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    other = OTHER[pairing]
    bp = baseline_pairing or pairing
    if baseline and bp != pairing and not (own and baseline in own):
        raise ValueError(f"the baseline {baseline!r} has no {bp} records")
    base = (records if bp == pairing else own or {}).get(baseline)
    for label, recs in records.items():
        lines.append(row(f"{label} ({pairing})", "teacher (tt)", compare(recs, tt)))
        if own:
            lines.append(row(f"{label} ({pairing})", f"itself ({other})",
                             compare(recs, own[label])))
        if baseline and label != baseline:
            lines.append(row(f"{label} ({pairing})", f"{baseline} ({bp})",
                             compare(recs, base)))
    return "\n".join(lines)


GROUP_METRICS = ("acc@3", "auc@5", "mma@3")


def check_groups(labels, groups, baseline):
    """Refuses groups naming unknown student labels, a baseline that is no group, or a
    group with another number of seeds than the baseline's."""
    for name, members in groups.items():
        missing = [lb for lb in members if lb not in labels]
        if missing:
            raise ValueError(f"--groups {name}: {missing} are not --students labels "
                             f"{sorted(labels)}")
    if baseline is not None and baseline not in groups:
        raise ValueError(f"--group-baseline {baseline!r} is not one of the groups {sorted(groups)}")
    for name, members in groups.items():
        if baseline is not None and len(members) != len(groups[baseline]):
            raise ValueError(f"--groups {name} has {len(members)} seeds, the baseline "
                             f"{baseline} {len(groups[baseline])}: same-seed differences "
                             "need the same number")


def group_table(records, groups, baseline):
    """records {label: per-pair records}, groups {name: [labels, one per seed]}, baseline:
    a group name or None -> markdown: each group's seed-mean metrics (+- the spread over
    its seeds) and, against the baseline group, the seed-mean difference (+- paired
    s.e.), the same-seed differences and whether they agree in sign."""
    check_groups(records, groups, baseline)

    def values(name, m):
        recs = [records[lb] for lb in groups[name]]
        for r in recs[1:]:
            if [(x["seq"], x["k"]) for x in r] != [(x["seq"], x["k"]) for x in recs[0]]:
                raise ValueError(f"--groups {name}: its students were not evaluated on "
                                 "the same pairs")
        return np.stack([metrics.per_pair_values(r, m) for r in recs])
    head = " | ".join(f"{m} (+- seeds)" for m in GROUP_METRICS)
    dhead = " | ".join(f"d {m} (+- paired s.e.; per seed)" for m in GROUP_METRICS)
    lines = [f"| method | seeds | {head} | compared with | {dhead} |",
             "|---|---|" + "---|" * len(GROUP_METRICS) + "---|" + "---|" * len(GROUP_METRICS)]
    for name, labels in groups.items():
        cells, dcells = [], []
        for m in GROUP_METRICS:
            v = values(name, m)
            ref = values(baseline, m) if baseline and name != baseline else v
            g = metrics.seed_group_difference(v, ref)
            cells.append(f"{v.mean():.3f} +- {g['a_spread']:.3f}")
            if baseline and name != baseline:
                per = ", ".join(f"{p:+.3f}" for p in g["per_seed"])
                agree = "agree" if g["consistent"] else "disagree"
                dcells.append(f"{g['diff']:+.3f} +- {g['se']:.3f} ({per}; {agree})")
        other = baseline if baseline and name != baseline else "-"
        lines.append(f"| {name} | {len(labels)} | " + " | ".join(cells) + f" | {other} | "
                     + " | ".join(dcells or ["-"] * len(GROUP_METRICS)) + " |")
    return "\n".join(lines)


ABLATION_METRICS = ("auc@5", "mma@3")


def ablation_table(records, baseline, twin=None, names=ABLATION_METRICS, twin_diffs=None):
    """records {label: per-pair records}, baseline: the reference recipe's label, twin:
    the label of the same recipe at another seed, or None with `twin_diffs` {metric:
    diff}, that twin's difference recorded earlier (an ablation record's) -> (markdown,
    arms, twin_diffs): each other student's paired difference from the baseline on
    `names` (metrics) with its verdict (metrics.ablation_verdict: above / below only beyond
    two paired s.e. and the twin's own difference), arms [(label, {metric: (diff, se)})]
    and twin_diffs {metric: diff} for report.ablation_figure."""
    if (twin is None) == (twin_diffs is None):
        raise ValueError("ablation_table: give the seed twin's label or its recorded "
                         "differences, one of the two")
    for role, label in (("--baseline", baseline), ("--twin", twin)):
        if label is not None and label not in records:
            raise ValueError(f"{role} {label!r} is not one of the --students labels "
                             f"{sorted(records)}")
    if twin == baseline:
        raise ValueError("--twin must be another student than the --baseline")
    diffs = {label: compare(recs, records[baseline]) for label, recs in records.items()
             if label != baseline}
    if not diffs:
        raise ValueError("ablation_table: no arm besides the --baseline")
    if twin is not None:
        twin_diffs = {m: diffs[twin][m]["diff"] for m in names}
    missing = [m for m in names if m not in twin_diffs]
    if missing:
        raise ValueError(f"ablation_table: the recorded twin has no {missing}")
    ref = reference_values(records[baseline], names)
    head = " | ".join(f"{m} | d {m} (+- paired s.e.) | verdict" for m in names)
    lines = [f"| arm | {head} |", "|---|" + "---|---|---|" * len(names),
             f"| {baseline} (reference) | " + " | ".join(
                 f"{ref[m]:.3f} | - | -" for m in names) + " |"]
    if twin is None:
        lines.append("| seed twin (recorded) | " + " | ".join(
            f"- | {twin_diffs[m]:+.4f} | the seed noise" for m in names) + " |")
    arms = []
    for label, c in diffs.items():
        cells = []
        for m in names:
            d, se = c[m]["diff"], c[m]["se"]
            verdict = ("the seed noise" if label == twin
                       else metrics.ablation_verdict(d, se, twin_diffs[m]))
            cells.append(f"{c['values'][m][0]:.3f} | {d:+.4f} +- {se:.4f} | {verdict}")
        name = f"{label} (seed twin)" if label == twin else label
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if label != twin:
            arms.append((label, {m: (c[m]["diff"], c[m]["se"]) for m in names}))
    return "\n".join(lines), arms, twin_diffs


def reference_values(records, names=ABLATION_METRICS):
    """Per-pair records -> {metric: mean}, the reference recipe's own values."""
    return {m: float(metrics.per_pair_values(records, m).mean()) for m in names}


# An ablation record (JSON, e.g. docs/figures/ablations.json) keeps every arm evaluated
# against one reference so that arms evaluated on different days draw in one figure:
# {"protocol": str, "reference": {"label", "values": {metric: mean}}, "twin": {"label",
# "diff": {metric: diff}}, "arms": [{"label", "diff": {metric: [diff, se]}, optional
# "paper": the paper's number for that setting, kept by hand}], "title": the figure's,
# "note": str}.
RECORD_TOLERANCE = 5e-4  # the reference's values must agree to the printed digit


def ablation_record(protocol, baseline, ref_values, twin, twin_diffs, arms, title="",
                    note=""):
    return {"protocol": protocol, "title": title,
            "reference": {"label": baseline, "values": dict(ref_values)},
            "twin": {"label": twin, "diff": dict(twin_diffs)},
            "arms": [{"label": label, "diff": {m: list(v) for m, v in d.items()}}
                     for label, d in arms],
            "note": note}


def merge_ablation_record(old, new, tol=RECORD_TOLERANCE):
    """The record `old` with `new`'s arms added (an arm of the same label replaced, in
    place) and, when `new` measured its twin, `new`'s twin. Refused unless both are
    the same protocol and the same reference (its values within `tol`): a paired
    difference means nothing against another reference."""
    if old["protocol"] != new["protocol"]:
        raise ValueError(f"the ablation record is of another protocol:\n  "
                         f"{old['protocol']}\nnot\n  {new['protocol']}")
    ov, nv = old["reference"]["values"], new["reference"]["values"]
    off = {m: (ov[m], nv[m]) for m in nv if m not in ov or abs(ov[m] - nv[m]) > tol}
    if off or set(ov) != set(nv):
        raise ValueError(f"the ablation record's reference {old['reference']['label']!r} "
                         f"is not this run's {new['reference']['label']!r}: (recorded, "
                         f"now) {off or (sorted(ov), sorted(nv))}")
    out = {**old, "arms": [dict(a) for a in old["arms"]]}
    index = {a["label"]: i for i, a in enumerate(out["arms"])}
    for a in new["arms"]:
        if a["label"] in index:  # re-evaluated: new numbers, hand-kept fields stay
            i = index[a["label"]]
            out["arms"][i] = {**out["arms"][i], **a}
        else:
            out["arms"].append(dict(a))
    if new["twin"]["label"] is not None:
        out["twin"] = new["twin"]
    if new.get("note"):
        out["note"] = new["note"]
    return out


def load_record(path):
    try:
        with open(path) as f:
            record = json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--ablations {path}: cannot read the ablation record ({e})")
    need = {"protocol", "reference", "twin", "arms"} - set(record)
    if need:
        raise SystemExit(f"--ablations {path}: not an ablation record (no {sorted(need)})")
    return record


def record_arms(record):
    """An ablation record -> (arms, twin_diffs, notes) as report.ablation_figure takes
    them (notes: {label: "paper X"} for the arms with a recorded paper number)."""
    arms = [(a["label"], {m: tuple(v) for m, v in a["diff"].items()}) for a in record["arms"]]
    notes = {a["label"]: f"paper {a['paper']}" for a in record["arms"] if a.get("paper")}
    return arms, dict(record["twin"]["diff"]), notes


def summary(evals, tt):
    """Markdown: every set's overall acc@1/3/5, AUC@5 and MMA@3 (+- s.e.) for the
    teacher (tt) and each student's st and ss. evals {label: {set: {pairing: metrics}}},
    tt {set: metrics}."""
    lines = ["| set | model | pairing | pairs | acc@1 | acc@3 | acc@5 | AUC@5 | MMA@3 |",
             "|---|---|---|---|---|---|---|---|---|"]

    def line(set_name, label, pairing, m):
        lines.append(f"| {set_name} | {label} | {pairing} | {m['num_pairs']} | "
                     f"{m['acc@1']:.3f} | {m['acc@3']:.3f} | {m['acc@5']:.3f} | "
                     f"{m['auc@5']:.3f} | {m['mma@3']:.3f} +- {m['mma@3_se']:.3f} |")
    for set_name, t in tt.items():
        line(set_name, "teacher", "tt", t)
        for label, e in evals.items():
            for pairing in ("st", "ss"):
                line(set_name, label, pairing, e[set_name][pairing])
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--students", nargs="+", action="extend", default=[],
                    help="label=workdir (or a shipped name)")
    ap.add_argument("--baseline", default=None, metavar="LABEL[:st|ss]",
                    help="student every student is compared with, used with --pairing "
                         "or, after a colon, the other way")
    ap.add_argument("--pairing", choices=["st", "ss"], default="st")
    ap.add_argument("--shared", default=studies.DEFAULT_SHARED)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seqs-per-image", type=int, default=4)
    ap.add_argument("--photos", choices=sorted(studies.PHOTOS), default="heldout",
                    help="synthetic pairs from the held-out photos or the training ones")
    ap.add_argument("--only-photos", nargs="+", action="extend", default=None, metavar="PHOTO",
                    help="compare on the pairs of these photos only (\"skimage\": the 16 "
                         "default training photos, those a data.builtin=skimage student "
                         "saw)")
    ap.add_argument("--cache", default=studies.SHIPPED_CACHE,
                    help="where shipped students' evaluations are cached")
    ap.add_argument("--groups", nargs="+", action="extend", default=None, metavar="NAME=LABEL,LABEL",
                    help="methods over seeds: each group's students, one per seed, in the "
                         "same seed order in every group")
    ap.add_argument("--group-baseline", default=None, metavar="NAME",
                    help="the group every other group is compared with")
    ap.add_argument("--twin", default=None, metavar="LABEL",
                    help="ablations: the baseline's recipe at another seed; adds each "
                         "student's verdict against the baseline (run K's rule)")
    ap.add_argument("--figure", default=None, metavar="PNG",
                    help="with --twin or --ablations: the ablation figure (paired "
                         "differences, seed band; with --ablations every recorded arm)")
    ap.add_argument("--ablations", default=None, metavar="JSON",
                    help="the ablation record: this run's arms are added to it (the "
                         "same protocol and reference only); without --twin its seed "
                         "twin's recorded difference decides the verdicts; without "
                         "--students, --figure redraws it and nothing is evaluated")
    ap.add_argument("--out", default=None)
    studies.add_keypoints_arg(ap)
    studies.add_ransac_orders_arg(ap)
    a = ap.parse_args(argv)
    if not a.students:
        if a.ablations and a.figure:
            record = load_record(a.ablations)
            arms, twin_d, notes = record_arms(record)
            report.ablation_figure(arms, twin_d, a.figure, title=record.get("title"),
                                   notes=notes)
            print("wrote", a.figure)
            return 0
        ap.error("--students is required (without it only --ablations JSON --figure PNG "
                 "redraws a recorded ablation figure)")
    sp = a.keypoints == "subpixel"
    ro = a.ransac_orders
    students = {label: studies.shipped_folder(src, a.cache) if shipped.has_weights(src) else src
                for label, src in (s.split("=", 1) for s in a.students)}
    baseline, _, bpairing = (a.baseline or "").partition(":")
    if a.baseline is not None and baseline not in students:
        ap.error(f"--baseline {baseline!r} is not one of the --students labels "
                 f"{sorted(students)}")
    groups = {}
    for g in a.groups or []:
        gname, eq, labels = g.partition("=")
        if not eq or not gname or not labels:
            ap.error(f"--groups {g!r}: expected NAME=LABEL[,LABEL...]")
        groups[gname] = labels.split(",")
    try:
        check_groups(students, groups, a.group_baseline)
    except ValueError as e:
        ap.error(str(e))
    if a.group_baseline is not None and not groups:
        ap.error("--group-baseline needs --groups")
    if a.twin is not None and baseline not in students:
        ap.error("--twin needs --baseline, the reference recipe")
    if a.twin is not None and a.twin not in students:
        ap.error(f"--twin {a.twin!r} is not one of the --students labels {sorted(students)}")
    if a.twin is not None and bpairing not in ("", a.pairing):
        ap.error(f"--twin compares every arm used {a.pairing} with the baseline used the "
                 f"same way; --baseline {a.baseline!r} asks for {bpairing}")
    if a.figure is not None and a.twin is None and a.ablations is None:
        ap.error("--figure draws the ablation verdicts: it needs --twin or --ablations")
    if a.ablations is not None and baseline not in students:
        ap.error("--ablations needs --baseline, the reference recipe")
    if a.ablations is not None and a.twin is None and not os.path.exists(a.ablations):
        ap.error(f"--ablations {a.ablations}: no such record; the first run that writes "
                 "it needs --twin (the seed noise)")
    if bpairing not in ("", "st", "ss"):
        ap.error(f"--baseline {a.baseline!r}: the pairing after ':' must be st or ss")
    sets = studies.eval_sets(a.seqs_per_image, a.shared, a.photos)
    name = main_set = studies.heldout_name(a.seqs_per_image, a.photos)
    key = studies.protocol_key(a.seqs_per_image, a.max_keypoints, sets, sp, ro)
    teacher = CachedExtractor(asymloc_jax.load_extractor("xfeat", subpixel=sp))
    tt_all = studies.evaluate_pairing(teacher, teacher, sets[name], a.max_keypoints,
                                 ransac_orders=ro)
    tt = tt_all["pairs"]
    full = {label: studies.cached_eval(wd, teacher, sets, key, a.max_keypoints, need_pairs=True,
                                  subpixel=sp, ransac_orders=ro)
            for label, wd in students.items()}
    evals = {label: e[name] for label, e in full.items()}
    records = {label: e[a.pairing]["pairs"] for label, e in evals.items()}
    own = {label: e[OTHER[a.pairing]]["pairs"] for label, e in evals.items()}
    if a.only_photos:
        tt = only_photos(tt, a.only_photos)
        records = {k: only_photos(v, a.only_photos) for k, v in records.items()}
        own = {k: only_photos(v, a.only_photos) for k, v in own.items()}
        name += f", only the {len(tt)} pairs of {' '.join(a.only_photos)}"
    orders = f", homography metrics over {ro} RANSAC orders" if ro > 1 else ""
    md = (f"{name}, {a.pairing} pairing, {a.max_keypoints} {a.keypoints} keypoints{orders}"
          "\n\n") + table(
        records, tt, baseline or None, a.pairing, own, bpairing or None)
    if groups:
        md += (f"\n\nMethods over seeds ({a.pairing}; seed means pair by pair)\n\n"
               + group_table(records, groups, a.group_baseline))
    if a.twin is not None or a.ablations is not None:
        old = load_record(a.ablations) if a.ablations and os.path.exists(a.ablations) else None
        recorded = old["twin"]["diff"] if old is not None and a.twin is None else None
        try:
            ab, arms, twin_d = ablation_table(records, baseline, a.twin, twin_diffs=recorded)
        except ValueError as e:
            ap.error(str(e))
        twin_name = a.twin or f"{old['twin']['label']}, recorded"
        md += (f"\n\nAblations against {baseline} ({a.pairing}; seed twin {twin_name}: a "
               "difference counts beyond two paired s.e. and the twin's own)\n\n" + ab)
        title = f"{name}, {a.pairing}, against {baseline}"
        if a.ablations:
            new = ablation_record(f"{key}; {a.pairing}", baseline,
                                  reference_values(records[baseline]),
                                  a.twin, twin_d, arms, title=title)
            try:
                record = new if old is None else merge_ablation_record(old, new)
            except ValueError as e:
                ap.error(f"--ablations {a.ablations}: {e}")
            outputs.write_json(a.ablations, record)  # whole or not at all
            arms, twin_d, notes = record_arms(record)
            title = record.get("title") or title  # the record's, as when redrawn alone
        if a.figure:
            report.ablation_figure(arms, twin_d, a.figure, title=title,
                                   notes=notes if a.ablations else None)
    tts = {s: (tt_all if s == main_set else studies.evaluate_pairing(
        teacher, teacher, root, a.max_keypoints, ransac_orders=ro))
        for s, root in sets.items()}
    md += "\n\n" + summary(full, tts)
    studies.emit(md, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
