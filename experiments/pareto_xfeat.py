r"""Figure 5 of RESULTS.md (the Pareto curves) from the shipped XFeat students.

    python -m experiments.pareto_xfeat [--cache runs/pareto] [--out docs/figures] \
        [--curve "LABEL=student,student,..." ...] [--seqs-per-image 12]

Every student is evaluated with evaluation/studies.py's protocol (held-out synthetic pairs
from the three held-out photos, the paper's random teacher/student assignment, MNN,
OpenCV RANSAC 3 px, 2048 keypoints; default 12 sequences per photo = 180 pairs, the set
of the built-in held-out photos), student-teacher (st: the asymmetric curve) and student-student (ss:
the symmetric one), and the teacher teacher-teacher. A student is a shipped name or a
training workdir. A shipped student's evaluation is cached in `--cache/<name>/`
(studies.shipped_folder: a copy of its weights, refreshed with its cache when the
shipped weights change; paired_xfeat.py shares it). Writes `pareto.png` (panels A, B: acc@3 against online GMACs
and acc@3 per GMAC against online parameters, as the paper's Fig. 5 A-B; panels C, D:
the same for MMA@3, in place of the paper's IMC2022 panels, whose data is not here;
error bars = one s.e. over pairs) and `pareto.md` (the numbers, with each student's
share of the teacher's acc@3 and its boat-pair result when ../shared is there).
`--latency FILE` (the JSON of `benchmarks/deployed.py --json-out`, measured with the
same models) adds panels E, F: acc@3 and MMA@3 against the measured query latency of
`--latency-runtime` (default the JAX forward), the paper's latency view; a student or
the teacher missing from the file is refused by name. `--ransac-orders 16` reads every
accuracy as its mean over 16 orders of each pair's matches (OpenCV's RANSAC sampling
follows the order; paired_xfeat.py).
"""

import argparse
import json
import os
import sys

import asymloc_jax
from asymloc_jax.evaluation import studies
from asymloc_jax.models import presets
from asymloc_jax.evaluation import report
from asymloc_jax.deploy.feature_cache import CachedExtractor

# (curve label, students smallest first): one recipe per curve, so a curve shows the
# effect of size alone (RESULTS.md, "Shipped", says how each student was trained)
CURVES = (
    ("AsymLoc tau_desc=0, corpus, designed for latency",
     ("asymloc-xfeat-s50k", "asymloc-xfeat-s100k")),
    ("AsymLoc tau_desc=0, corpus, latency stem", ("asymloc-xfeat-s170k",)),
    ("AsymLoc (paper's loss), 16 photos", ("asymloc-xfeat-s500k",)),
    ("CSD", ("csd-xfeat-s170k",)),
    ("Standard", ("standard-xfeat-s170k",)),
)
TEACHER = "xfeat"
PANELS = (("A", "hpatches_acc@3", "gmacs", "acc@3 vs online GMACs"),
          ("B", "hpatches_acc@3", "per_gmac", "acc@3 per GMAC vs params"),
          ("C", "hpatches_mma@3", "gmacs", "MMA@3 vs online GMACs"),
          ("D", "hpatches_mma@3", "per_gmac", "MMA@3 per GMAC vs params"))


def parse_curve(text):
    """'LABEL=a,b' -> ('LABEL', ('a', 'b')); the label is everything before the last '='
    (labels may hold '=', as "AsymLoc tau_desc=0" does)."""
    label, sep, students = text.rpartition("=")
    names = tuple(s for s in students.split(",") if s)
    if not sep or not label or not names:
        raise ValueError(f"--curve {text!r}: expected LABEL=student[,student...]")
    return label, names


def short_label(name):
    """'asymloc-xfeat-s170k-td0' -> 's170k-td0' (the point labels of the figure)."""
    return name.split("xfeat-", 1)[-1] if "xfeat-" in name else os.path.basename(
        os.path.normpath(name))


LATENCY_PANELS = (("E", "hpatches_acc@3", "latency", "acc@3 vs query latency"),
                  ("F", "hpatches_mma@3", "latency", "MMA@3 vs query latency"))


def figure_row(curve, label, asym, preset, r, latency_ms=None):
    """One point of the figure: a model's metrics `r` of one pairing, as the row
    report.pareto_figure plots (acc@3 and MMA@3 with their standard errors)."""
    s = presets.stats(preset)
    return {"method": curve, "query": label, "asym": asym, "params_online": s["params"],
            "gmacs_480x640": s["gmacs_480x640"], "hpatches_acc@3": r["acc@3"],
            "hpatches_acc@3_se": studies.acc3_se(r), "hpatches_mma@3": r["mma@3"],
            "hpatches_mma@3_se": r["mma@3_se"], "latency_ms": latency_ms}


def rows_for(curve, name, preset, evals, set_name, latency_ms=None):
    """The figure's two rows (asymmetric = st, symmetric = ss) of one student from its
    {set: {pairing: metrics}} evaluation."""
    return [figure_row(curve, short_label(name), asym, preset, evals[set_name][pairing],
                       latency_ms)
            for asym, pairing in ((True, "st"), (False, "ss"))]


def teacher_row(tt, latency_ms=None):
    return figure_row("XFeat teacher", TEACHER, False, TEACHER, tt, latency_ms)


def read_latency(path, runtime, names):
    """{model name: median ms} of `runtime` from a benchmarks/deployed.py JSON; every
    name in `names` must be in it."""
    with open(path) as f:
        rec = json.load(f)
    out = {}
    for n in names:
        m = rec.get("models", {}).get(n)
        if m is None or runtime not in m.get("runtimes", {}):
            have = sorted(rec.get("models", {}))
            raise ValueError(f"--latency {path}: no {runtime!r} latency for {n!r} (it "
                             f"has {have}); rerun benchmarks/deployed.py --models with it")
        out[n] = m["runtimes"][runtime]["ms"]
    return out


def markdown(entries, tt, set_name, title=None):
    """entries [(curve, name, preset, evals)] -> the table of pareto.md."""
    lines = [f"{title or set_name}; teacher-teacher acc@3 {tt['acc@3']:.2f} +- {studies.acc3_se(tt):.2f}, "
             f"MMA@3 {tt['mma@3']:.3f}", "",
             "| curve | student | params | GMACs 480x640 | st acc@3 (+- s.e.) | st / tt acc@3 "
             "| st MMA@3 (+- s.e.) | ss acc@3 | ss MMA@3 | boat st / ss acc@3 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for curve, name, preset, evals in entries:
        s = presets.stats(preset)
        st, ss = evals[set_name]["st"], evals[set_name]["ss"]
        boat = evals.get(studies.BOAT)
        b = f"{boat['st']['acc@3']:.2f} / {boat['ss']['acc@3']:.2f}" if boat else "n/a"
        lines.append(
            f"| {curve} | `{name}` | {s['params']:,} | {s['gmacs_480x640']:.3f} | "
            f"{st['acc@3']:.2f} +- {studies.acc3_se(st):.2f} | {st['acc@3'] / tt['acc@3']:.0%} | "
            f"{studies.fmt_mma(st)} | {ss['acc@3']:.2f} | {ss['mma@3']:.3f} | {b} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.pareto_xfeat")
    ap.add_argument("--curve", action="append", default=None, metavar="LABEL=S1,S2",
                    help="a curve of shipped students or workdirs, smallest first "
                         "(repeatable; default: every shipped XFeat student by recipe)")
    ap.add_argument("--cache", default=studies.SHIPPED_CACHE)
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--shared", default=studies.DEFAULT_SHARED)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seqs-per-image", type=int, default=12)
    ap.add_argument("--photos", choices=sorted(studies.PHOTOS), default="heldout",
                    help="heldout: the 180 built-in held-out pairs; val: one pair per val "
                         "photo of the shared corpus (328 pairs)")
    ap.add_argument("--latency", default=None, help="benchmarks/deployed.py --json-out "
                    "file: adds the latency panels E, F")
    ap.add_argument("--latency-runtime", default="jax forward",
                    help="which runtime's latency (e.g. 'onnxruntime 1 thread')")
    studies.add_keypoints_arg(ap)
    studies.add_ransac_orders_arg(ap)
    a = ap.parse_args(argv)
    sp, ro = a.keypoints == "subpixel", a.ransac_orders
    try:
        curves = [parse_curve(c) for c in a.curve] if a.curve else list(CURVES)
        folders = {n: studies.shipped_folder(n, a.cache) for _, names in curves for n in names}
        lat = (read_latency(a.latency, a.latency_runtime,
                            [TEACHER] + [n for _, ns in curves for n in ns])
               if a.latency else {})
    except ValueError as e:
        ap.error(str(e))
    sets = studies.eval_sets(a.seqs_per_image if a.photos != "val" else 4, a.shared, a.photos)
    set_name = studies.heldout_name(a.seqs_per_image, a.photos)
    key = studies.protocol_key(a.seqs_per_image if a.photos != "val" else 4, a.max_keypoints,
                          sets, sp, ro)
    teacher = CachedExtractor(asymloc_jax.load_extractor(TEACHER, subpixel=sp))
    tt = studies.evaluate_pairing(teacher, teacher, sets[set_name], a.max_keypoints,
                             ransac_orders=ro)
    entries, rows = [], [teacher_row(tt, lat.get(TEACHER))]
    from tqdm import tqdm

    for curve, name in tqdm([(c, n) for c, ns in curves for n in ns], desc="students",
                            unit="student"):
        wd = folders[name]
        with open(os.path.join(wd, "export", "student.json")) as f:
            preset = json.load(f)["preset"]
        evals = studies.cached_eval(wd, teacher, sets, key, a.max_keypoints, subpixel=sp,
                               ransac_orders=ro)
        entries.append((curve, name, preset, evals))
        rows += rows_for(curve, name, preset, evals, set_name, lat.get(name))
    os.makedirs(a.out, exist_ok=True)
    orders = f", homography metrics over {ro} RANSAC orders" if ro > 1 else ""
    md = markdown(entries, tt, set_name, f"{set_name}, {a.keypoints} keypoints{orders}")
    studies.emit(md, os.path.join(a.out, "pareto.md"))
    print("wrote", report.pareto_figure(rows, os.path.join(a.out, "pareto.png"),
                                        panels=PANELS + (LATENCY_PANELS if lat else ()),
                                        annotate=False,
                                        legend="figure"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
