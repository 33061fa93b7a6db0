import json

import numpy as np
import pytest

from asymloc_jax.evaluation import stats
from asymloc_jax.reporting import curves


def _planar(errors, correct=5, matches=10):
    return [{"seq": "s", "k": i + 2, "db_image": 1, "error": e, "errors": [e, e],
             "correct": correct, "matches": matches} for i, e in enumerate(errors)]


def _pose(errors):
    return [{"scene": "x", "name0": f"a{i}", "name1": f"b{i}", "db_image": 0, "error": e,
             "errors": [e], "matches": 9} for i, e in enumerate(errors)]


def _results(planar, pose, val):
    """Fake compare results: {label: errors} per group (tt's under "tt")."""
    def real(label):
        return {"p": _planar(planar[label][:2]), "q": _planar(planar[label][2:]),
                "strecha": _pose(pose[label])}

    rr = {"bench": "real", "sets": {"p": {"kind": "planar"}, "q": {"kind": "planar"},
                                    "strecha": {"kind": "pose"}},
          "records": {"tt": real("tt")}, "protocol": {"keypoints": 2048}, "models": {}}
    rv = {"bench": "val", "sets": {"val": {"kind": "planar"}},
          "records": {"tt": {"val": _planar(val["tt"])}}, "protocol": {"keypoints": 2048},
          "models": {}}
    for lb in planar:
        if lb != "tt":
            rr["models"][lb] = rv["models"][lb] = {"spec": lb}
            rr["records"][lb] = {"st": real(lb), "ss": real(lb)}
            rv["records"][lb] = {"st": {"val": _planar(val[lb])},
                                 "ss": {"val": _planar(val[lb])}}
    return {"real": rr, "val": rv}


def _write(tmp_path, res, suffix=""):
    """Writes fake results as real{suffix}.json / val{suffix}.json; the CLI's args."""
    for k, r in res.items():
        (tmp_path / f"{k}{suffix}.json").write_text(json.dumps(r))
    return ["--real", str(tmp_path / f"real{suffix}.json"),
            "--val", str(tmp_path / f"val{suffix}.json")]


PLANAR = {"tt": [0.0, 1.0, 2.0, 10.0], "a": [1.0, 2.0, 4.0, 10.0], "b": [0.5, 1.0, 3.0, 10.0]}
POSE = {"tt": [0.0, 5.0, 20.0], "a": [5.0, 5.0, 20.0], "b": [2.5, 5.0, 20.0]}
VAL = {"tt": [0.0, 0.0, 2.5, 2.5], "a": [2.5, 2.5, 2.5, 5.0], "b": [0.0, 2.5, 2.5, 5.0]}


def test_shares_and_changes_are_the_hand_computed_ratios():
    res = _results(PLANAR, POSE, VAL)
    sh = curves.share(res, "a")
    # planar AUC@5 per pair 1 - e / 5 clipped: tt (1, .8, .6, 0) -> .6; a (.8, .6, .2, 0) -> .4
    assert sh["real planar AUC@5"]["share"] == pytest.approx(0.4 / 0.6)
    d = np.array([-0.2, -0.2, -0.4, 0.0])
    assert sh["real planar AUC@5"]["se"] == pytest.approx(d.std(ddof=1) / 2 / 0.6)
    # Strecha AUC@10: tt (1, .5, 0) -> .5; a (.5, .5, 0) -> 1/3
    assert sh["Strecha pose AUC@10"]["share"] == pytest.approx((1 / 3) / 0.5)
    # val AUC@5: tt (1, 1, .5, .5) -> .75; a (.5, .5, .5, 0) -> .375
    assert sh["val AUC@5"]["share"] == pytest.approx(0.5)
    assert sh["real planar MMA@3"]["share"] == pytest.approx(1.0)
    ch = curves.change(res, "a", "b")
    # b - a on planar AUC@5: (.1, .2, .2, 0) / 4 = .125, over tt's .6
    assert ch["real planar AUC@5"]["diff"] == pytest.approx(0.125 / 0.6)
    assert ch["real planar AUC@5"]["se"] == pytest.approx(
        np.std([0.1, 0.2, 0.2, 0.0], ddof=1) / 2 / 0.6)
    with pytest.raises(KeyError, match="zz"):
        curves.share(res, "zz")


def test_slope_per_doubling_and_its_error():
    # two points: the paired change over the doublings between them
    assert stats.slope([1, 4], [0.8, 0.9], [(0.1, 0.02)]) == pytest.approx((0.05, 0.01))
    # three points a doubling apart: least squares slope (y2 - y0) / 2 = (c0 + c1) / 2,
    # so its error is sqrt(se0^2 + se1^2) / 2
    y = [0.80, 0.84, 0.86]
    s, se = stats.slope([1, 2, 4], y, [(0.04, 0.01), (0.02, 0.02)])
    assert s == pytest.approx(np.polyfit([0, 1, 2], y, 1)[0])
    assert se == pytest.approx(np.sqrt(0.01 ** 2 + 0.02 ** 2) / 2)
    # 95% from 85% at 100k pairs, 5 points per doubling: two doublings -> 400k
    assert curves.budget_for(0.95, 100_000, 0.85, 0.05) == pytest.approx(400_000)
    assert curves.budget_for(0.95, 100_000, 0.85, -0.01) is None


def test_cli_writes_the_figure_record_and_table_and_rejects_bad_points(tmp_path, capsys):
    res = _results(PLANAR, POSE, VAL)
    for k, r in res.items():
        (tmp_path / f"{k}.json").write_text(json.dumps(r))
    out = tmp_path / "fig" / "curve"
    args = ["--real", str(tmp_path / "real.json"), "--val", str(tmp_path / "val.json"),
            "--out", str(out)]
    assert curves.main(args + ["--curve", "asymloc=1000:a,2000:b",
                               "--marker", "CSD shipped=1500:b"]) == 0
    rec = json.loads((tmp_path / "fig" / "curve.json").read_text())
    pts = rec["curves"]["asymloc"]["points"]
    assert [p["pairs"] for p in pts] == [1000, 2000]
    slope = rec["curves"]["asymloc"]["slopes"]["real planar AUC@5"]
    assert slope["per_doubling"] == pytest.approx(0.125 / 0.6)
    assert (tmp_path / "fig" / "curve.png").read_bytes()[:4] == b"\x89PNG"
    assert "per doubling" in (tmp_path / "fig" / "curve.md").read_text()
    assert curves.main(args + ["--curve", "asymloc=1000:b", "--curve", "csd=1000:a"]) == 0
    (bt,) = json.loads((tmp_path / "fig" / "curve.json").read_text())["between"]
    assert (bt["a"], bt["b"]) == ("b", "a")  # b - a: (.1, .2, .2, 0) / 4 over tt's .6
    assert bt["shares"]["real planar AUC@5"]["diff"] == pytest.approx(0.125 / 0.6)
    for bad in (["--curve", "asymloc=2000:a,1000:b"], ["--curve", "asymloc=a,b"], []):
        with pytest.raises(SystemExit):
            curves.main(args + bad)
    assert "must increase" in capsys.readouterr().err


def test_results_of_separate_runs_merge_when_their_teacher_records_agree(tmp_path):
    res = _results(PLANAR, POSE, VAL)
    a = json.loads(json.dumps(res["real"]))
    b = json.loads(json.dumps(res["real"]))
    a["records"].pop("b")
    b["records"].pop("a")
    merged = curves.merge([a, b])
    assert sorted(merged["records"]) == ["a", "b", "tt"]
    whole = {"real": res["real"], "val": res["val"]}
    parts = {"real": merged, "val": res["val"]}
    assert curves.change(parts, "a", "b") == curves.change(whole, "a", "b")
    with pytest.raises(ValueError, match="more than one"):
        curves.merge([a, a])
    c = json.loads(json.dumps(b))
    c["records"]["tt"]["p"][0]["errors"] = [9.0, 9.0]
    with pytest.raises(ValueError, match="teacher"):
        curves.merge([a, c])
    c = json.loads(json.dumps(b))
    c["protocol"] = {"keypoints": 1024}
    with pytest.raises(ValueError, match="protocol"):
        curves.merge([a, c])


def test_the_gap_change_between_two_budgets_is_the_per_pair_double_difference(tmp_path):
    # tt's AUC is 1 on every pair; a0 = a1 = 1 everywhere, b0 = 0 everywhere, b1 = (1, 1,
    # 0, 0) on the planar pairs: the gap a - b goes from 1 to (0, 0, 1, 1), a change of
    # (-1, -1, 0, 0) per pair -> -0.5 +- std / 2 (not the sum of two independent s.e.)
    zero, five = [0.0] * 4, [5.0] * 4
    planar = {"tt": zero, "a0": zero, "a1": zero, "b0": five, "b1": [0.0, 0.0, 5.0, 5.0]}
    pose = {"tt": [0.0] * 3, "a0": [0.0] * 3, "a1": [0.0] * 3, "b0": [10.0] * 3,
            "b1": [0.0, 10.0, 10.0]}
    val = {"tt": zero, "a0": zero, "a1": zero, "b0": five, "b1": [5.0, 5.0, 5.0, 0.0]}
    res = _results(planar, pose, val)
    g = curves.gap_change(res, "a0", "b0", "a1", "b1")
    assert g["real planar AUC@5"]["diff"] == pytest.approx(-0.5)
    assert g["real planar AUC@5"]["se"] == pytest.approx(np.std([-1, -1, 0, 0], ddof=1) / 2)
    assert g["Strecha pose AUC@10"]["diff"] == pytest.approx(-1 / 3)
    assert g["val AUC@5"]["diff"] == pytest.approx(-0.25)
    out = tmp_path / "c"
    assert curves.main(_write(tmp_path, res) + [
        "--out", str(out), "--curve", "x=1000:a0,4000:a1", "--curve", "y=1000:b0,4000:b1"]) == 0
    (gc,) = json.loads((tmp_path / "c.json").read_text())["gap_changes"]
    assert (gc["from"], gc["to"], gc["from_pairs"], gc["to_pairs"]) == (
        ["a0", "b0"], ["a1", "b1"], 1000, 4000)
    assert gc["shares"]["real planar AUC@5"]["diff"] == pytest.approx(-0.5)
    assert "(a1 - b1) - (a0 - b0) (paired, the gap's change) | 1,000 -> 4,000" in (
        tmp_path / "c.md").read_text()


def test_a_recorded_curve_is_extended_with_newly_judged_points(tmp_path, capsys):
    # the record: curve x = a (1000), b (2000), judged together
    assert curves.main(_write(tmp_path, _results(PLANAR, POSE, VAL)) + [
        "--out", str(tmp_path / "rec"), "--curve", "x=1000:a,2000:b",
        "--curve", "y=1000:b"]) == 0
    recorded = json.loads((tmp_path / "rec.json").read_text())
    # later, a's students are gone: b is judged again beside a new point c (a's errors)
    later = _results({"tt": PLANAR["tt"], "b": PLANAR["b"], "c": PLANAR["a"]},
                     {"tt": POSE["tt"], "b": POSE["b"], "c": POSE["a"]},
                     {"tt": VAL["tt"], "b": VAL["b"], "c": VAL["a"]})
    args = _write(tmp_path, later, "2") + [
        "--base", str(tmp_path / "rec.json"), "--out", str(tmp_path / "ext")]
    assert curves.main(args + ["--curve", "x=1000:a,2000:b,4000:c"]) == 0
    rec = json.loads((tmp_path / "ext.json").read_text())
    pts = rec["curves"]["x"]["points"]
    assert [p["source"] for p in pts] == ["record", "judged", "judged"]
    assert pts[0]["shares"] == recorded["curves"]["x"]["points"][0]["shares"]
    # c carries a's errors: its share is a's hand-computed 0.4 / 0.6 on planar AUC@5
    assert pts[2]["shares"]["real planar AUC@5"]["share"] == pytest.approx(0.4 / 0.6)
    ch = rec["curves"]["x"]["changes"]
    assert [c["source"] for c in ch] == ["record", "judged"]
    assert ch[0]["shares"] == recorded["curves"]["x"]["changes"][0]["shares"]
    # c - b = a - b: minus the hand-computed b - a of 0.125 over tt's 0.6
    assert ch[1]["shares"]["real planar AUC@5"]["diff"] == pytest.approx(-0.125 / 0.6)
    md = (tmp_path / "ext.md").read_text()
    assert "| x | 1,000 | a (recorded) |" in md and "x: b - a (paired) (recorded)" in md
    # a same-budget difference neither judged nor recorded is listed, not invented
    assert curves.main(args + ["--curve", "x=1000:a", "--curve", "y=1000:c"]) == 0
    rec = json.loads((tmp_path / "ext.json").read_text())
    assert rec["between"] == [] and rec["not_paired"][0]["labels"] == ["a", "c"]
    assert "not paired (no per-pair records of ['a'])" in (tmp_path / "ext.md").read_text()
    # a neighbour change that cannot be paired is an error
    with pytest.raises(SystemExit):
        curves.main(args + ["--curve", "x=1000:a,4000:c"])
    assert "cannot be paired" in capsys.readouterr().err
    # a record judged against another teacher is refused
    other = json.loads(json.dumps(later))
    for r in other["real"]["records"]["tt"]["p"]:
        r["errors"] = [0.0, 0.0]
        r["error"] = 0.0
    (tmp_path / "real3.json").write_text(json.dumps(other["real"]))
    with pytest.raises(SystemExit):
        curves.main(["--real", str(tmp_path / "real3.json")] + args[2:]
                    + ["--curve", "x=1000:a,2000:b"])
    assert "teacher differs" in capsys.readouterr().err
    bad = json.loads(json.dumps(recorded))
    bad["protocol"]["val"] = {"keypoints": 1024}
    with pytest.raises(ValueError, match="protocol"):
        curves.check_base(later, bad)
