"""experiments/tables_xfeat.py: which settings train, and which pairing each row reports."""

import json
import os

import pytest

from conftest import load_experiment


def _module():
    return load_experiment("tables_xfeat")


def _metrics(a1, a3, a5, n=4, mma=0.125):
    return {"acc@1": a1, "acc@3": a3, "acc@5": a5, "num_pairs": n, "mma@3": mma}


def test_shared_settings_train_once_under_the_sweep_folder_names():
    t = _module()
    s = t.settings_of(["terms", "lambda", "tau"])
    # asymloc default, lambda 0 shared by terms and lambda: 3 + 2 + 3 distinct settings
    assert len(s) == 8 and s.count({"loss.method": "asymloc"}) == 1
    assert t.folder("w", {"loss.tau_s": "0.1", "loss.tau_t": "0.1"}) == os.path.join(
        "w", "tau_s=0.1,tau_t=0.1")
    assert len(t.settings_of(["methods"])) == 7  # naive trained once, reported twice


def test_methods_table_reports_ss_for_symmetric_rows_and_st_for_asymmetric():
    t = _module()
    sets = {"H": "root"}
    res = {}
    for i, (_, _, setting, _) in enumerate(t.METHODS):
        # st = i / 10, ss = i / 10 + 0.05: each row's cell says which one it shows
        res[json.dumps(setting, sort_keys=True)] = {"H": {
            "st": _metrics(0.0, i / 10, 1.0), "ss": _metrics(0.0, i / 10 + 0.05, 1.0)}}
    res.pop(json.dumps({"loss.method": "rkd"}, sort_keys=True))
    md = t.methods_table(res, {"H": _metrics(0.5, 0.75, 1.0)}, sets).splitlines()
    rows = {(r.split(" | ")[0].lstrip("| "), r.split(" | ")[1]): r for r in md[2:]}
    assert "| tt | 0.50 | 0.75 +- 0.22 | 1.00 | 0.125 |" in rows[("Teacher (XFeat)", "")]
    # Naive is METHODS index 1 and 2 but one training (the entry written last, i = 2):
    # the sym row shows its ss (0.25), the asym row its st (0.20); hand-computed s.e.
    # sqrt(.25 * .75 / 4) = 0.22 and sqrt(.2 * .8 / 4) = 0.20
    assert "| ss | 0.00 | 0.25 +- 0.22 |" in rows[("Naive", "no")]
    assert rows[("Naive", "no")].endswith("| st 0.20 |")
    assert "| st | 0.00 | 0.20 +- 0.20 |" in rows[("Naive", "yes")]
    assert rows[("Naive", "yes")].endswith("| ss 0.25 |")
    assert "not run" in rows[("RKD", "yes")]
    # with a standard error over pairs, MMA@3 carries it
    cells = t.fmt_metrics({**_metrics(0.0, 0.5, 1.0), "mma@3_se": 0.0104})
    assert cells == ["0.00", "0.50 +- 0.25", "1.00", "0.125 +- 0.010"]


def test_a_folder_trained_for_another_budget_is_refused(tmp_path):
    t = _module()
    os.makedirs(tmp_path / "export")
    (tmp_path / "export" / "student.json").write_text("{}")
    (tmp_path / "config.json").write_text(json.dumps({"train": {"steps": 12000}}))
    assert t.finished(str(tmp_path), 12000)
    with pytest.raises(ValueError, match="12000 steps"):
        t.finished(str(tmp_path), 2000)
    assert not t.finished(str(tmp_path / "nothing"), 2000)


def test_only_selects_rows_by_folder_name_and_rejects_unknown_ones():
    t = _module()
    s = t.settings_of(["methods"])
    assert t.select(s, ()) == s
    assert t.select(s, ["method=csd", "method=asymloc"]) == [
        {"loss.method": "csd"}, {"loss.method": "asymloc"}]
    with pytest.raises(SystemExit, match="lambda_kd=4: not a row.*method=rkd"):
        t.select(s, ["lambda_kd=4"])


def test_every_table_setting_is_a_real_config_key():
    # a misspelt key in a table would train the default under a misleading folder name
    from asymloc_jax.train import config_lib

    t = _module()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for s in t.settings_of(list(t.TABLES)):
        cfg, _ = config_lib.load_config(os.path.join(root, "experiments", "xfeat.py"))
        for k, v in s.items():
            config_lib.set_override(cfg, k, v)
    cfg, _ = config_lib.load_config(os.path.join(root, "experiments", "xfeat.py"))
    with pytest.raises(KeyError, match="unknown config key"):
        config_lib.set_override(cfg, "loss.kd_conf_pwr", "0")
