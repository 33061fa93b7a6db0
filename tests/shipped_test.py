import json
import subprocess
import sys

import numpy as np
import pytest

from asymloc_jax.models import extractor as api
from asymloc_jax.models import presets
from asymloc_jax.models import registry, shipped


def test_shipped_student_loads_by_name_and_is_listed(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "WEIGHTS_DIR", str(tmp_path))
    v = presets.init_variables("superpoint-s60k", seed=5)
    shipped.save("asymloc-test-s60k", v, {"preset": "superpoint-s60k", "teacher":
                                          "superpoint", "metrics": {"x": 1}})
    assert shipped.names() == ["asymloc-test-s60k"]
    e = api.load_extractor("asymloc-test-s60k")
    f = e.extract(np.zeros((64, 64), np.uint8) + 50, max_num_keypoints=5)
    assert f["descriptors"].shape[1] == 256
    rows = [r for r in registry.table() if r["name"] == "asymloc-test-s60k"]
    assert rows and rows[0]["pretrained"] is True and rows[0]["params"] == 61_441


def test_every_shipped_model_loads_and_has_a_card():
    for name in shipped.names():
        card = shipped.card(name)
        assert {"preset", "teacher", "metrics", "steps"} <= set(card)
        e = api.load_extractor(name)
        f = e.extract(np.zeros((96, 128), np.uint8) + 80, max_num_keypoints=16)
        assert f["keypoints"].shape[1] == 2
    out = json.loads(subprocess.run([sys.executable, "-m", "asymloc_jax.models", "--json"],
                                    capture_output=True, text=True, check=True).stdout)
    listed = {r["name"] for r in out if r["pretrained"]}
    assert set(shipped.names()) <= listed


def _finished_workdir(wd):
    """A workdir holding an exported (untrained) SuperPoint student, as training leaves it."""
    v = presets.init_variables("superpoint-s60k", seed=2)
    shipped.save("student", v, {"preset": "superpoint-s60k", "teacher": "superpoint",
                                "steps": 3, "metrics": {}}, directory=str(wd / "export"))
    return wd


def test_ship_a_finished_workdir(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "WEIGHTS_DIR", str(tmp_path / "w"))
    wd = _finished_workdir(tmp_path / "run")
    shipped.main(["--from", str(wd), "--name", "sp-shipped"])
    assert shipped.card("sp-shipped")["name"] == "sp-shipped"
    e = api.load_extractor("sp-shipped")
    assert e.info["preset"] == "superpoint-s60k"


def test_ship_records_the_workdirs_validation_without_per_pair_records(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "WEIGHTS_DIR", str(tmp_path / "w"))
    wd = _finished_workdir(tmp_path / "run")
    res = tmp_path / "val.json"
    with pytest.raises(SystemExit):  # nothing evaluated yet: refused, nothing shipped
        shipped.main(["--from", str(wd), "--name", "sp-val", "--validation", str(res), "a"])
    assert not shipped.has_weights("sp-val")
    result = {"bench": "val", "protocol": {"name": "asymloc"}, "models": {"a": {}},
              "summary": {"val": {"teacher": {"tt": {"auc@5": 0.5}}, "a": {
                  "st": {"acc@3": 0.123456, "num_pairs": 2}, "ss": {"mma@3": 2 / 3}}}},
              "records": {"tt": {"val": [{"seq": "x"}]}}}
    res.write_text(json.dumps(result))
    shipped.main(["--from", str(wd), "--name", "sp-val", "--validation", str(res), "a"])
    assert shipped.card("sp-val")["validation"] == {
        "bench": "val", "protocol": {"name": "asymloc"}, "groups": {"val": {
            "tt": {"auc@5": 0.5}, "st": {"acc@3": 0.1235, "num_pairs": 2},
            "ss": {"mma@3": 0.6667}}}}
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    for args in ([str(bad), "a"], [str(res), "nobody"]):
        with pytest.raises(SystemExit):
            shipped.main(["--from", str(wd), "--name", "sp-bad", "--validation", *args])
    assert not shipped.has_weights("sp-bad")


def test_shipped_card_records_the_whole_training_chain(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "WEIGHTS_DIR", str(tmp_path / "w"))
    v = presets.init_variables("superpoint-s60k", seed=2)
    first, second = tmp_path / "first", tmp_path / "second"
    shipped.save("student", v, {"preset": "superpoint-s60k", "teacher": "superpoint",
                                "steps": 10, "method": "asymloc", "metrics": {},
                                "config": {"student": {"init": ""}, "data": {"crop": [64, 64]}}},
                 directory=str(first / "export"))
    shipped.save("student", v, {"preset": "superpoint-s60k", "teacher": "superpoint",
                                "steps": 2, "method": "asymloc", "metrics": {},
                                "config": {"student": {"init": str(first)},
                                           "data": {"crop": [128, 128]}},
                                "config_changes": [{"from_steps": {"student": 1},
                                                    "changes": {"opt.lr": [1e-3, 5e-4]}}]},
                 directory=str(second / "export"))
    (tmp_path / "eval.json").write_text(json.dumps({"acc@3": 0.5}))
    shipped.main(["--from", str(second), "--name", "sp-ft", "--evaluation",
                  str(tmp_path / "eval.json")])
    c = shipped.card("sp-ft")
    assert [r["steps"] for r in c["training_chain"]] == [10, 2]
    assert c["training_chain"][0]["config"]["data"]["crop"] == [64, 64]
    # a run resumed under other settings says so in its link of the chain
    assert "config_changes" not in c["training_chain"][0]
    assert c["training_chain"][1]["config_changes"][0]["changes"] == {
        "opt.lr": [1e-3, 5e-4]}
    assert c["evaluation"] == {"acc@3": 0.5}
    # fine-tuned from the shipped student (whose source workdirs are gone): its whole
    # recorded chain comes first
    import shutil
    shutil.rmtree(first)
    third = tmp_path / "third"
    shipped.save("student", v, {"preset": "superpoint-s60k", "teacher": "superpoint",
                                "steps": 5, "method": "asymloc", "metrics": {},
                                "config": {"student": {"init": "sp-ft"}}},
                 directory=str(third / "export"))
    shipped.ship_workdir(str(third), "sp-ft2")
    c2 = shipped.card("sp-ft2")
    assert [r["steps"] for r in c2["training_chain"]] == [10, 2, 5]
    assert c2["total_steps"] == 17


def test_cards_hold_no_paths_of_the_training_machine():
    card = {"config": {"student": {"init": "/tmp/x/runs/w14k/method=csd"},
                       "data": {"folder": "../shared/data/photos", "list": "/home/u/l.tsv"}},
            "training_chain": [{"config": {"student": {"init": "/srv/x/run_a/"}}}],
            "note": "kept /as written"}
    out = shipped.portable_card(card)
    assert out["config"]["student"]["init"] == "runs/w14k/method=csd"
    assert out["config"]["data"] == {"folder": "../shared/data/photos", "list": "l.tsv"}
    assert out["training_chain"][0]["config"]["student"]["init"] == "run_a"
    assert out["note"] == "kept /as written"
    for n in shipped.names():  # every shipped card, as it is in the package
        text = json.dumps(shipped.card(n))
        assert "/tmp/" not in text and "/work/" not in text and "/home/" not in text, n
        assert "session" not in text.lower(), n
