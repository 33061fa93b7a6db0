"""experiments/pareto_xfeat.py: Figure 5 from an `evaluate compare` result (rows, main)."""

import json

import matplotlib.image
import pytest

from asymloc_jax.reporting import report
from conftest import load_experiment


def _result(tmp_path):
    """A hand-made compare result: tt AUC@5 0.5, MMA@3 0.8 on group "val"; label a
    (the shipped 0.05M preset) st 0.4 / 0.6, ss 0.1 / 0.2; paired s.e. 0.05 / 0.02."""
    d = {"auc@5": {"se": 0.05}, "mma@3": {"se": 0.02}}
    res = {"bench": "val", "models": {"a": {"model": "xfeat-s50k"}},
           "summary": {"val": {"teacher": {"tt": {"auc@5": 0.5, "mma@3": 0.8}},
                               "a": {"st": {"auc@5": 0.4, "mma@3": 0.6},
                                     "ss": {"auc@5": 0.1, "mma@3": 0.2}}}},
           "paired": {"val": {"a": {"vs_tt": d, "ss_vs_tt": d}}},
           "records": {"tt": {}}}
    path = tmp_path / "val.json"
    path.write_text(json.dumps(res))
    return res, str(path)


def test_curve_labels_may_hold_equals_signs():
    p = load_experiment("pareto_xfeat")
    assert p.parse_curve("AsymLoc tau_desc=0=a,b") == ("AsymLoc tau_desc=0", ("a", "b"))
    for bad in ("no-labels", "=a,b", "CSD="):
        with pytest.raises(ValueError, match="LABEL=label"):
            p.parse_curve(bad)


def test_rows_are_shares_of_tt_with_the_paired_se_over_tt(tmp_path):
    p = load_experiment("pareto_xfeat")
    res, _ = _result(tmp_path)
    st, ss = p.rows(res, [("C", ("a",))], "val", ("auc@5", "mma@3"))
    assert (st["asym"], ss["asym"]) == (True, False)
    assert st["params_online"] == 48_054 and round(st["gmacs_480x640"], 3) == 0.297
    assert st["auc@5"] == pytest.approx(0.8) and st["auc@5_se"] == pytest.approx(0.1)
    assert st["mma@3"] == pytest.approx(0.75) and ss["mma@3"] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="'b' is not a label"):
        p.rows(res, [("C", ("b",))], "val", ("auc@5",))


def test_main_writes_figure_and_table(tmp_path):
    p = load_experiment("pareto_xfeat")
    _, path = _result(tmp_path)
    out = tmp_path / "fig"
    assert p.main(["--result", path, "--curve", "Tiny=a", "--out", str(out)]) == 0
    md = (tmp_path / "fig.md").read_text()
    assert "| Tiny | a | 48,054 | 0.297 | st | 80% +- 10 | 75% +- 2 |" in md
    assert matplotlib.image.imread(str(tmp_path / "fig.png")).shape[0] > 900
    with pytest.raises(SystemExit):
        p.main(["--result", path, "--curve", "Tiny=nobody", "--out", str(out)])
    with pytest.raises(SystemExit):
        p.main(["--result", path, "--curve", "Tiny=a", "--group", "real", "--out", str(out)])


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


