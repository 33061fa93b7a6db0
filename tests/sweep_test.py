import json
import os

import pytest

from asymloc_jax.train import config_lib
from asymloc_jax.train import sweep
from conftest import require_xfeat_weights


def test_grid_settings_and_overrides():
    s = sweep.grid_settings(["loss.tau_s=1,0.5", "loss.lambda_kd=0,2"])
    assert len(s) == 4 and s[0] == {"loss.tau_s": "1", "loss.lambda_kd": "0"}
    # the overrides go through ml_collections' parser (config_lib.load_config)
    cfg, _ = config_lib.load_config("experiments/xfeat.py:smoke", [
        "--config.loss.tau_s=0.1", "--config.data.crop=32,48", "--config.loss.use_kd=false"])
    assert cfg.loss.tau_s == 0.1 and cfg.data.crop == (32, 48) and cfg.loss.use_kd is False
    with pytest.raises(ValueError, match="tau_x"):
        config_lib.load_config("experiments/xfeat.py:smoke", ["--config.loss.tau_x=1"])
    with pytest.raises(ValueError, match="loss.tau_s.*twice"):
        config_lib.load_config("experiments/xfeat.py:smoke",
                               ["--config.loss.tau_s=1", "--config.loss.tau_s=2"])
    with pytest.raises(ValueError, match="--config.KEY=VALUE"):
        config_lib.load_config("experiments/xfeat.py:smoke", ["loss.tau_s=1"])
    with pytest.raises(ValueError):
        config_lib.load_config("experiments/xfeat.py:smoke", ["--config.loss.tau_s=two"])
    with pytest.raises(ValueError, match="loss.tau_s twice"):
        sweep.grid_settings(["loss.tau_s=1", "loss.tau_s=0.5"])


def test_repeated_grid_and_set_flags_add_up(capsys):
    # `--grid a=.. --grid b=..` once kept only the last flag's keys
    assert sweep.main(["--config", "experiments/xfeat.py:smoke", "--grid", "seed=0,1",
                       "--grid", "loss.tau_s=1,0.5", "--config.train.steps=1",
                       "--config.eval.num_pairs=1", "--list"]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert [r.split("\t")[1] for r in rows] == [
        "seed=0,tau_s=1", "seed=0,tau_s=0.5", "seed=1,tau_s=1", "seed=1,tau_s=0.5"]


def test_sweep_runs_each_setting_and_writes_tables(tmp_path):
    require_xfeat_weights()
    # a grid over the seed: one compiled train step serves both settings (a loss
    # setting is a constant of the program); the loss keys' parsing is tested above
    rows = sweep.run("experiments/xfeat.py:smoke,student=xfeat-s50k",
                     [{"seed": "0"}, {"seed": "1"}], str(tmp_path),
                     overrides=["--config.eval.num_pairs=1", "--config.train.steps=1"])
    assert len(rows) == 2 and all("val_st_acc@3" in r for r in rows)
    md = open(tmp_path / "sweep.md").read()
    assert "| seed |" in md and md.count("\n") == 4
    assert os.path.exists(tmp_path / "sweep.csv")
    for seed in (0, 1):  # each run got its own setting
        card = json.load(open(tmp_path / f"seed={seed}" / "export" / "student.json"))
        assert card["config"]["seed"] == seed


def test_sweep_list_index_and_collect_for_job_arrays(tmp_path, capsys, monkeypatch):
    from asymloc_jax import cli

    grid = ["--config", "experiments/xfeat.py:smoke,student=xfeat-s50k", "--grid",
            "seed=0,1,2", "--workdir", str(tmp_path),
            "--config.eval.num_pairs=1", "--config.train.steps=1"]
    assert sweep.main(grid + ["--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split("\t")[:2] for ln in lines] == [["0", "seed=0"], ["1", "seed=1"],
                                                   ["2", "seed=2"]]
    assert cli.run(sweep.main, grid + ["--index", "3"]) == 2
    assert "out of range" in capsys.readouterr().err
    bad = grid[:4] + ["loss.lambda_kdd=0,1"] + grid[5:]
    assert cli.run(sweep.main, bad + ["--index", "0"]) == 2  # refused before any training
    assert not os.listdir(tmp_path)
    require_xfeat_weights()
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "1")
    assert sweep.main(grid) == 0  # trains setting 1 only
    assert sorted(os.listdir(tmp_path)) == ["seed=1"]
    capsys.readouterr()
    assert sweep.main(grid + ["--collect"]) == 0
    out = capsys.readouterr().out
    assert "unfinished (2 of 3): seed=0, seed=2" in out
    md = open(tmp_path / "sweep.md").read()
    assert md.count("| 1 |") == 1 and "unfinished, not in the table" in md
