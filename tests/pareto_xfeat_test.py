"""experiments/pareto_xfeat.py: Figure 5 from shipped students (curves, cache, rows)."""

import json
import math

import matplotlib.image
import pytest

from asymloc_jax.evaluation import report
from asymloc_jax.models import shipped
from conftest import load_experiment

SET = "held-out synthetic (180 pairs, 384x512)"


def _metrics(acc3, mma, n=180):
    return {"acc@1": 0.0, "acc@3": acc3, "acc@5": acc3, "auc@3": 0.0, "num_pairs": n,
            "mma@3": mma, "mma@3_se": 0.01}


def _fake_shipped(tmp_path, monkeypatch, name="tiny-xfeat-s50k", blob=b"weights-v1"):
    wdir = tmp_path / "weights"
    wdir.mkdir(exist_ok=True)
    (wdir / f"{name}.msgpack").write_bytes(blob)
    (wdir / f"{name}.json").write_text(json.dumps({"preset": "xfeat-s50k"}))
    monkeypatch.setattr(shipped, "WEIGHTS_DIR", str(wdir))
    return name


def test_curve_labels_may_hold_equals_signs():
    p = load_experiment("pareto_xfeat")
    assert p.parse_curve("AsymLoc tau_desc=0=a,b") == ("AsymLoc tau_desc=0", ("a", "b"))
    assert p.parse_curve("CSD=runs/x") == ("CSD", ("runs/x",))
    for bad in ("no-students", "=a,b", "CSD="):
        with pytest.raises(ValueError, match="LABEL=student"):
            p.parse_curve(bad)


def test_shipped_folder_copies_weights_and_drops_stale_evaluations(tmp_path, monkeypatch):
    from asymloc_jax.evaluation import studies as p
    name = _fake_shipped(tmp_path, monkeypatch)
    cache = tmp_path / "cache"
    wd = p.shipped_folder(name, str(cache))
    assert open(f"{wd}/export/student.msgpack", "rb").read() == b"weights-v1"
    assert json.load(open(f"{wd}/export/student.json"))["preset"] == "xfeat-s50k"
    (cache / name / "heldout_eval.json").write_text("{}")
    assert p.shipped_folder(name, str(cache)) == wd  # same weights: the cache is kept
    assert (cache / name / "heldout_eval.json").exists()
    _fake_shipped(tmp_path, monkeypatch, blob=b"weights-v2")  # re-shipped under the name
    wd = p.shipped_folder(name, str(cache))
    assert not (cache / name / "heldout_eval.json").exists()
    assert open(f"{wd}/export/student.msgpack", "rb").read() == b"weights-v2"
    run = tmp_path / "run"
    (run / "export").mkdir(parents=True)
    (run / "export" / "student.json").write_text("{}")
    assert p.shipped_folder(str(run), str(cache)) == str(run)  # a finished workdir as it is
    with pytest.raises(ValueError, match="neither a shipped student"):
        p.shipped_folder(str(tmp_path / "nothing"), str(cache))


def test_rows_and_table_from_hand_made_evaluations():
    p = load_experiment("pareto_xfeat")
    ev = {SET: {"st": _metrics(0.21, 0.40), "ss": _metrics(0.30, 0.50)},
          "boat (real, 1 pair)": {"st": _metrics(1.0, 0.3, 1), "ss": _metrics(0.0, 0.5, 1)}}
    rows = p.rows_for("C", "asymloc-xfeat-s50k-td0", "xfeat-s50k", ev, SET)
    st, ss = rows
    assert (st["asym"], ss["asym"]) == (True, False)
    assert st["query"] == "s50k-td0" and st["params_online"] == 48_054
    assert round(st["gmacs_480x640"], 3) == 0.297
    assert st["hpatches_acc@3_se"] == pytest.approx(math.sqrt(0.21 * 0.79 / 180))
    assert ss["hpatches_mma@3"] == 0.50
    tt = _metrics(0.42, 0.615)
    md = p.markdown([("C", "asymloc-xfeat-s50k-td0", "xfeat-s50k", ev)], tt, SET)
    line = md.splitlines()[-1]
    # 0.21 / 0.42 = 50% of the teacher; s.e. sqrt(.21 * .79 / 180) = 0.030
    assert line.startswith("| C | `asymloc-xfeat-s50k-td0` | 48,054 | 0.297 | 0.21 +- 0.03 | 50% |")
    assert line.endswith("| 0.30 | 0.500 | 1.00 / 0.00 |")
    no_boat = p.markdown([("C", "x", "xfeat-s50k", {SET: ev[SET]})], tt, SET)
    assert no_boat.splitlines()[-1].endswith("| n/a |")


def test_error_bars_scale_with_the_per_gmac_panels(tmp_path):
    rows = [{"method": "m", "query": "a", "asym": True, "params_online": 100,
             "gmacs_480x640": 0.5, "acc": 0.4, "acc_se": 0.02},
            {"method": "m", "query": "b", "asym": True, "params_online": 300,
             "gmacs_480x640": 2.0, "acc": 0.6}]
    pts = report.panel_points(rows, "acc", "per_gmac", with_se=True)[True]
    assert pts == [(100, 0.8, "a", 0.04), (300, 0.3, "b", 0.0)]
    assert report.panel_points(rows, "acc", "gmacs")[True] == [(0.5, 0.4, "a"), (2.0, 0.6, "b")]
    panels = [("A", "acc", "gmacs", "t"), ("B", "acc", "per_gmac", "t"),
              ("C", "missing", "gmacs", "t"), ("D", "missing", "per_gmac", "t")]
    for legend in ("panel", "figure"):
        png = report.pareto_figure(rows, str(tmp_path / f"{legend}.png"), panels=panels,
                                   annotate=legend == "panel", legend=legend)
        assert matplotlib.image.imread(png).shape[:2] == (975, 1350)
    with pytest.raises(ValueError, match="legend='side'"):
        report.pareto_figure(rows, str(tmp_path / "x.png"), panels=panels, legend="side")


def test_main_writes_figure_and_table_from_cached_evaluations(tmp_path, monkeypatch):
    p = load_experiment("pareto_xfeat")
    name = _fake_shipped(tmp_path, monkeypatch)
    ev = {SET: {"st": _metrics(0.30, 0.45), "ss": _metrics(0.25, 0.50)}}
    seen = []
    monkeypatch.setattr(p.studies, "eval_sets", lambda n, shared, photos="heldout": {SET: "root"})
    monkeypatch.setattr(p.studies, "evaluate_pairing",
                        lambda q, d, root, k, **kw: _metrics(0.42, 0.6))
    monkeypatch.setattr(p.asymloc_jax, "load_extractor", lambda n, **k: "teacher")
    monkeypatch.setattr(p.studies, "cached_eval",
                        lambda wd, t, sets, key, k, **kw: seen.append((wd, key)) or ev)
    out = tmp_path / "fig"
    assert p.main(["--curve", f"Tiny={name}", "--cache", str(tmp_path / "c"),
                   "--out", str(out)]) == 0
    assert seen == [(str(tmp_path / "c" / name),
                     f"seqs_per_image=12,max_keypoints=2048,sets={SET},keypoints=subpixel")]
    md = (out / "pareto.md").read_text()
    assert "teacher-teacher acc@3 0.42" in md and f"| Tiny | `{name}` | 48,054 |" in md
    assert "| 71% |" in md  # 0.30 / 0.42
    assert matplotlib.image.imread(str(out / "pareto.png")).shape[:2] == (975, 1350)
    # over 16 RANSAC orders: its own cache protocol, named in the table's title
    assert p.main(["--curve", f"Tiny={name}", "--cache", str(tmp_path / "c"),
                   "--out", str(out), "--ransac-orders", "16"]) == 0
    assert seen[-1][1].endswith(",keypoints=subpixel,ransac_orders=16")
    assert "over 16 RANSAC orders" in (out / "pareto.md").read_text()
    with pytest.raises(SystemExit):
        p.main(["--curve", "Tiny=no-such-student", "--out", str(out)])


def test_latency_panels_plot_measured_latency_and_skip_rows_without_it(tmp_path):
    rows = [{"method": "m", "query": "a", "asym": True, "params_online": 100,
             "gmacs_480x640": 0.5, "acc": 0.4, "latency_ms": 12.5},
            {"method": "m", "query": "b", "asym": True, "params_online": 300,
             "gmacs_480x640": 2.0, "acc": 0.6, "latency_ms": None}]
    assert report.panel_points(rows, "acc", "latency")[True] == [(12.5, 0.4, "a")]
    panels = [("A", "acc", "gmacs", "t"), ("B", "acc", "per_gmac", "t"),
              ("C", "acc", "gmacs", "t"), ("D", "acc", "per_gmac", "t"),
              ("E", "acc", "latency", "t"), ("F", "acc", "latency", "t")]
    png = report.pareto_figure(rows, str(tmp_path / "six.png"), panels=panels)
    assert matplotlib.image.imread(png).shape[:2] == (975, 2025)  # 13.5 x 6.5 in, 150 dpi


def test_latency_file_gives_each_model_s_median_and_refuses_a_missing_one(tmp_path):
    p = load_experiment("pareto_xfeat")
    f = tmp_path / "lat.json"
    f.write_text(json.dumps({"models": {
        "xfeat": {"runtimes": {"jax forward": {"ms": 40.0}}},
        "s": {"runtimes": {"jax forward": {"ms": 20.0},
                           "onnxruntime 1 thread": {"ms": 15.0}}}}}))
    assert p.read_latency(str(f), "jax forward", ["xfeat", "s"]) == {"xfeat": 40.0, "s": 20.0}
    with pytest.raises(ValueError, match="no 'onnxruntime 1 thread' latency for 'xfeat'"):
        p.read_latency(str(f), "onnxruntime 1 thread", ["xfeat", "s"])
    with pytest.raises(ValueError, match="'t'"):
        p.read_latency(str(f), "jax forward", ["t"])
