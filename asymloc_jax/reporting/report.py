r"""Paper-style tables and figures from `python -m asymloc_jax.evaluate` result files.

    python -m asymloc_jax.report results/*.json --out report/       # table.md, table.csv,
                                                                    # pareto.png (Fig. 5 A-D)
    python -m asymloc_jax.report --matches img1 img2 H --teacher xfeat --student WORKDIR \
        --out report/                                               # matches.png

The table follows the paper's Table 1: method, asymmetric or not, online (query) and
offline (map) parameters, GMACs of the online model at 224x224 and 480x640, then the
metric columns of each benchmark (HPatches accuracy at 1/3 px, pose AUC at 10/20 deg).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from asymloc_jax import cli, outputs


def model_info(name):
    """(label, preset, method) of a preset name, shipped name or workdir."""
    from asymloc_jax.models import presets
    from asymloc_jax.models import registry, shipped

    card_path = os.path.join(str(name), "export", "student.json")
    if os.path.exists(card_path):
        card = json.load(open(card_path))
        return os.path.basename(os.path.normpath(str(name))), card["preset"], card.get(
            "method", "")
    if name in shipped.names():
        c = shipped.card(name)
        return name, c["preset"], c.get("method", "")
    presets.get_preset(name)
    return name, name, "pretrained" if registry.is_pretrained(name) else "preset"


def table_rows(result_files, latency=None):
    """latency: optional {preset: ms at 480x640} from `benchmarks/models.py --json-out`."""
    from asymloc_jax.models import presets

    rows = {}
    for path in result_files:
        r = json.load(open(path))
        q_label, q_preset, method = model_info(r["query"])
        _, d_preset, _ = model_info(r["db"])
        key = (r["query"], r["db"])
        sq, sd = presets.stats(q_preset), presets.stats(d_preset)
        row = rows.setdefault(key, {
            "method": method, "query": q_label, "asym": r["query"] != r["db"],
            "params_online": sq["params"], "params_offline": sd["params"],
            "gmacs_224": round(sq["gmacs_224"], 3),
            "gmacs_480x640": round(sq["gmacs_480x640"], 3)})
        if latency and q_preset in latency:
            row["cpu_ms_480x640"] = latency[q_preset]
        s = r["overall"]
        if r.get("benchmark") == "imc":
            row["imc_mAA"] = round(r["mAA"], 3)
        elif r.get("benchmark") == "pose":
            row["pose_auc@10"] = round(100 * s["auc@10"], 1)
            row["pose_auc@20"] = round(100 * s["auc@20"], 1)
        else:
            row["hpatches_acc@1"] = round(s["acc@1"], 3)
            row["hpatches_acc@3"] = round(s["acc@3"], 3)
    return list(rows.values())


def write_table(rows, out_dir):
    from asymloc_jax.reporting import tables

    fmt = {"asym": lambda v: "yes" if v else "no",
           "params_online": lambda v: f"{v / 1e6:.2f}M",
           "params_offline": lambda v: f"{v / 1e6:.2f}M", **{
               c: str for r in rows for c, v in r.items() if isinstance(v, float)}}
    return tables.write_csv_and_markdown(rows, os.path.join(out_dir, "table.csv"),
                                         os.path.join(out_dir, "table.md"), fmt=fmt)


PANELS = (("A", "hpatches_acc@3", "gmacs", "HPatches HE acc@3 vs online GMACs"),
          ("B", "hpatches_acc@3", "per_gmac", "HPatches HE acc@3 per GMAC vs params"),
          ("C", "imc_mAA", "gmacs", "IMC2022 mAA vs online GMACs"),
          ("D", "imc_mAA", "per_gmac", "IMC2022 mAA per GMAC vs params"))


def panel_points(rows, metric, kind, with_se=False):
    """{asym (bool): [(x, y, query label)]} for one panel of Fig. 5, sorted by x.

    kind "gmacs": x = online GMACs at 480x640, y = metric (panels A, C);
    kind "per_gmac": x = online parameters, y = metric / online GMACs (panels B, D);
    kind "latency": x = the measured query latency in ms (rows' "latency_ms"; rows
    without one are left out), y = metric.
    with_se: 4-tuples (x, y, label, s.e. of y) from the rows' f"{metric}_se" (0 where a
    row has none), scaled like y.
    """
    out = {}
    for asym in (True, False):
        pts = []
        for r in rows:
            if r["asym"] != asym or metric not in r:
                continue
            if kind == "latency" and r.get("latency_ms") is None:
                continue
            scale = 1.0 / r["gmacs_480x640"] if kind == "per_gmac" else 1.0
            x = {"gmacs": r["gmacs_480x640"], "per_gmac": r["params_online"],
                 "latency": r.get("latency_ms")}[kind]
            p = (x, r[metric] * scale, r["query"])
            pts.append(p + (r.get(f"{metric}_se", 0.0) * scale,) if with_se else p)
        out[asym] = sorted(pts)
    return out


def pareto_figure(rows, path, panels=PANELS, annotate=True, legend="panel"):
    """The paper's Fig. 5 A-D as one 2x2 PNG: accuracy vs GMACs and accuracy per GMAC vs
    parameters for HPatches (A, B) and IMC2022 (C, D); asymmetric (student query,
    teacher map) and symmetric models as two curves. Panels without results say so.
    `panels`: (letter, metric, kind, title) in PANELS' form, for other metrics (four,
    or six with two "latency" panels: two rows of len(panels) / 2 columns);
    rows with f"{metric}_se" get error bars of one s.e. `annotate`: each point labelled
    with its query name; `legend`: "panel" (one per panel) or "figure" (one below the
    panels, for many curves)."""
    if legend not in ("panel", "figure"):
        raise ValueError(f"legend={legend!r}: expected 'panel' or 'figure'")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker as mticker

    cols = (len(panels) + 1) // 2
    fig, axes = plt.subplots(2, cols, figsize=(4.5 * cols, 6.5))
    methods = sorted({r["method"] for r in rows})
    colors = {m: f"C{i}" for i, m in enumerate(methods)}
    for ax, (letter, metric, kind, title) in zip(axes.ravel(), panels):
        pts = panel_points(rows, metric, kind)
        for m in methods:  # one curve per (method, asymmetric or not), as in the paper
            sub = panel_points([r for r in rows if r["method"] == m], metric, kind,
                               with_se=True)
            for asym, style, how in ((True, "o-", "asymmetric (teacher map)"),
                                     (False, "s--", "symmetric")):
                if sub[asym]:
                    x, y, _, se = zip(*sub[asym])
                    ax.errorbar(x, y, yerr=se if any(se) else None, fmt=style,
                                color=colors[m], label=f"{m}, {how}", capsize=2, lw=1,
                                ms=4)
                    for xi, yi, n, _ in sub[asym] if annotate else ():
                        ax.annotate(n, (xi, yi), fontsize=6, xytext=(2, 2),
                                    textcoords="offset points")
        ax.set_title(f"({letter}) {title}", fontsize=8)
        if not (pts[True] or pts[False]):
            ax.text(0.5, 0.5, f"no {metric} results", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8, color="gray")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        ax.set_xscale("log")
        # ticks at 1, 2, 5 x 10^k with plain labels (the default crowds 2-9 x 10^k)
        ax.xaxis.set_major_locator(mticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_minor_formatter(mticker.NullFormatter())
        ax.xaxis.set_major_formatter(mticker.FuncFormatter(
            (lambda v, _: f"{v / 1e6:g}M") if kind == "per_gmac" else (lambda v, _: f"{v:g}")))
        ax.set_xlabel({"gmacs": "online GMACs at 480x640", "per_gmac": "online parameters",
                       "latency": "query latency, ms (480x640, this CPU)"}[kind])
        label = metric.split("_", 1)[-1]  # "hpatches_acc@3" -> "acc@3"
        ax.set_ylabel(f"{label} / GMAC" if kind == "per_gmac" else label)
        ax.grid(alpha=0.3)
        if legend == "panel":
            ax.legend(fontsize=6)
    if legend == "figure":
        handles = {}
        for ax in axes.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(lab, h)
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=3,
                   fontsize=7, frameon=False)
        fig.tight_layout(rect=(0, 0.03 + 0.025 * ((len(handles) + 2) // 3), 1, 1))
    else:
        fig.tight_layout()
    outputs.savefig(fig, path, dpi=150)
    plt.close(fig)
    return path


def match_figure(img0, img1, H_0to1, teacher, student, path, max_keypoints=1024,
                 threshold=3.0, dpi=80):
    """Teacher-teacher, student-teacher and student-student matches of one pair, correct
    (reprojection error <= threshold px under H) in green, wrong in red (Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from asymloc_jax import matching

    combos = [("teacher-teacher", teacher, teacher), ("student-teacher", teacher, student),
              ("student-student", student, student)]
    fig, axes = plt.subplots(3, 1, figsize=(8, 9))
    w0 = img0.shape[1]
    for ax, (title, m0, m1) in zip(axes, combos):
        f0, f1 = m0.extract(img0, max_keypoints), m1.extract(img1, max_keypoints)
        pr = matching.match_mnn_numpy(f0["descriptors"], f1["descriptors"])
        k0, k1 = f0["keypoints"][pr[:, 0]], f1["keypoints"][pr[:, 1]]
        p = np.c_[k0, np.ones(len(k0))] @ np.asarray(H_0to1).T
        err = np.linalg.norm(p[:, :2] / p[:, 2:] - k1, axis=1)
        ok = err <= threshold
        h = max(img0.shape[0], img1.shape[0])
        canvas = np.zeros((h, w0 + img1.shape[1]), np.float32)
        canvas[:img0.shape[0], :w0] = img0
        canvas[:img1.shape[0], w0:] = img1
        ax.imshow(canvas, cmap="gray", vmin=0, vmax=1)
        for good, color in ((False, "red"), (True, "lime")):
            sel = ok == good
            ax.plot(np.stack([k0[sel, 0], k1[sel, 0] + w0]), np.stack([k0[sel, 1], k1[sel, 1]]),
                    color=color, lw=0.4, alpha=0.7)
        ax.set_title(f"{title}: {ok.sum()} / {len(ok)} correct (<= {threshold:g} px)",
                     fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    outputs.savefig(fig, path, dpi=dpi)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.report")
    ap.add_argument("results", nargs="*", help="result JSON files of asymloc_jax.evaluate")
    ap.add_argument("--out", default="report")
    ap.add_argument("--matches", nargs=3, metavar=("IMG0", "IMG1", "H_0to1"))
    ap.add_argument("--latency", default=None,
                    help="JSON {preset: ms} from benchmarks/models.py --json-out")
    ap.add_argument("--teacher", default="xfeat")
    ap.add_argument("--student", default=None)
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    if a.results:
        rows = table_rows(a.results, json.load(open(a.latency)) if a.latency else None)
        print(write_table(rows, a.out))
        if any("hpatches_acc@3" in r or "imc_mAA" in r for r in rows):
            print("wrote", pareto_figure(rows, os.path.join(a.out, "pareto.png")))
    if a.matches:
        import asymloc_jax
        from asymloc_jax import data

        if not a.student:
            ap.error("--matches needs --student")
        t = asymloc_jax.load_extractor(a.teacher)
        s = asymloc_jax.load_extractor(a.student)
        i0, i1 = data.read_image(a.matches[0]), data.read_image(a.matches[1])
        from asymloc_jax.evaluation import sets

        H = sets.read_homography(a.matches[2], image_size=(i0.shape[1], i0.shape[0]))
        print("wrote", match_figure(i0, i1, H, t, s, os.path.join(a.out, "matches.png")))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.report"))
