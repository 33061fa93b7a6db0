"""experiments/chain_xfeat.py: the Table-1 chain's two trainer commands, as RESULTS.md
records them, and its refusals before any training."""

import json

import pytest

from conftest import load_experiment


def _module():
    return load_experiment("chain_xfeat")


def _keys(cmd):
    """--config.KEY=VALUE arguments of one command -> {KEY: VALUE} (each key at most once)."""
    pairs = [a[len("--config."):].partition("=") for a in cmd if a.startswith("--config.")]
    keys = [k for k, _, _ in pairs]
    assert len(keys) == len(set(keys)), f"a key given twice: {keys}"
    return {k: v for k, _, v in pairs}


def _config(cmd):
    from asymloc_jax.train import config_lib

    return config_lib.load_config(cmd[cmd.index("--config") + 1],
                                  [a for a in cmd if a.startswith("--config.")])[0]


def test_the_two_phases_are_the_recorded_table1_chain():
    c = _module()
    p1, p2 = c.commands("runs/x", photos="P", python="py")
    assert p1[:4] == ["py", "-m", "asymloc_jax.train", "--config"]
    assert p1[p1.index("--workdir") + 1] == "runs/x_12k"
    assert p2[p2.index("--workdir") + 1] == "runs/x_14k"
    # the configs the trainer builds are the recorded chain (RESULTS.md): phase 1 12k
    # steps at 128x128, batch 4, 512 positions; phase 2 2k at 256x256, batch 2, 1,024
    # positions from phase 1's student; no validation; AsymLoc's tau_desc = 0
    c1, c2 = _config(p1), _config(p2)
    for cfg in (c1, c2):
        assert (cfg.data.folder, cfg.data.list, cfg.data.split, cfg.seed) == (
            "P", "P/MANIFEST.tsv", "train", 0)
        assert (cfg.loss.method, cfg.loss.tau_desc, cfg.train.eval_every,
                cfg.eval.num_pairs, cfg.student.preset) == ("asymloc", 0.0, 0, 0,
                                                             "xfeat-s170k")
    assert (c1.train.steps, c1.data.crop, c1.data.batch_size, c1.loss.num_positions,
            c1.student.init) == (12000, (128, 128), 4, 512, "")
    assert (c2.train.steps, c2.data.crop, c2.data.batch_size, c2.loss.num_positions,
            c2.student.init) == (2000, (256, 256), 2, 1024, "runs/x_12k")


def test_overrides_reach_both_phases_and_names_follow_the_steps():
    c = _module()
    p1, p2 = c.commands("runs/k", method="csd", seed=1, steps=(500, 250), photos="P",
                        overrides=["--config.loss.lambda_kd=0", "--config.data.split=val"])
    for cmd in (p1, p2):
        cfg = _config(cmd)
        assert cfg.loss.lambda_kd == 0.0 and cfg.seed == 1 and cfg.loss.method == "csd"
        assert cfg.data.split == "val"  # the user's override wins over the chain's
        assert cfg.loss.tau_desc == -1.0  # AsymLoc's threshold is AsymLoc's alone
    assert p1[6] == "runs/k_500" and p2[6] == "runs/k_750"
    assert _config(p2).student.init == "runs/k_500"
    assert c.chain.phase_dir("w", 14000) == "w_14k"
    for bad in (["loss.lambda_kd=0"], ["--config.loss.lambda_kd"],
                ["--config.a=1", "--config.a=2"]):
        with pytest.raises(ValueError, match="KEY=VALUE|twice"):
            c.commands("w", overrides=bad)
    with pytest.raises(ValueError, match="two positive"):
        c.commands("w", steps=(12000,))


def test_keys_are_checked_as_the_trainer_reads_them_before_any_phase_runs():
    c = _module()
    c.chain.check_keys(c.commands("runs/x", photos="P",
                                  overrides=["--config.loss.lambda_kd=1"]))
    with pytest.raises(ValueError, match="lambda_kdd"):
        c.chain.check_keys(c.commands("runs/x", photos="P",
                                      overrides=["--config.loss.lambda_kdd=1"]))
    with pytest.raises(ValueError):
        c.chain.check_keys(c.commands("runs/x", photos="P",
                                      overrides=["--config.loss.lambda_kd=two"]))


def _manifest(folder, rows):
    folder.mkdir(exist_ok=True)
    (folder / "MANIFEST.tsv").write_text(
        "file\tsplit\n" + "".join(f"{p}\t{s}\n" for p, s in rows))
    for p, _ in rows:
        (folder / p).write_bytes(b"")


def test_main_refuses_a_folder_without_manifest_an_unknown_split_or_key(tmp_path, capsys):
    c = _module()
    for argv, message in (
            (["--photos", str(tmp_path / "none")], "does not exist"),
            (["--photos", str(tmp_path)], "MANIFEST.tsv' does not exist"),
            (["--photos", str(tmp_path / "p"), "--split", "test"], "unknown data.split='test'"),
            (["--photos", str(tmp_path / "p"), "--config.nope=1"], "nope")):
        _manifest(tmp_path / "p", [("a.jpg", "train"), ("b.jpg", "val")])
        with pytest.raises(SystemExit) as e:
            c.main(["--workdir", str(tmp_path / "w"), "--dry-run", *argv])
        assert e.value.code == 2 and message in capsys.readouterr().err
    # a good dry run prints both commands and trains nothing
    assert c.main(["--workdir", str(tmp_path / "w"), "--dry-run",
                   "--photos", str(tmp_path / "p")]) == 0
    out = capsys.readouterr().out
    assert out.count("phase ") == 2 and not (tmp_path / "w_12k").exists()


def test_several_overrides_add_up_and_a_key_given_twice_is_refused(tmp_path, capsys):
    c = _module()
    _manifest(tmp_path / "p", [("a.jpg", "train")])
    base = ["--workdir", str(tmp_path / "w"), "--dry-run", "--photos", str(tmp_path / "p")]
    assert c.main([*base, "--config.loss.tau_s=0.1", "--config.loss.tau_t=0.2"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("phase ")]
    assert len(lines) == 2
    for ln in lines:
        assert "--config.loss.tau_s=0.1" in ln.split() and "--config.loss.tau_t=0.2" in ln.split()
    with pytest.raises(SystemExit) as e:
        c.main([*base, "--config.loss.tau_s=0.1", "--config.loss.tau_s=0.5"])
    assert e.value.code == 2 and "loss.tau_s given twice" in capsys.readouterr().err


def test_the_curve_extends_one_first_phase_and_runs_each_point_s_second_phase(tmp_path):
    """experiments/curve_xfeat.py's plan: multiple m trains phase 1 to m x 12k steps in
    <w>_<12m>k, started from the previous multiple's phase-1 workdir, then phase 2 for
    m x 2k steps from it into <w>_<14m>k."""
    cv = load_experiment("curve_xfeat")
    steps = cv.plan("w", [1, 2, 4], photos="P", python="py")
    assert [(m, src, d1) for m, src, d1, _ in steps] == [
        (1, None, "w_12k"), (2, "w_12k", "w_24k"), (4, "w_24k", "w_48k")]
    p1, p2 = steps[2][3]
    assert p1[p1.index("--workdir") + 1] == "w_48k" and "steps=48000" in p1[4]
    assert p2[p2.index("--workdir") + 1] == "w_56k" and "steps=8000" in p2[4]
    assert "--config.student.init=w_48k" in p2
    for bad in ([2, 1], [], [0, 1]):
        with pytest.raises(ValueError, match="increasing positive"):
            cv.plan("w", bad)


def test_a_later_multiple_extends_the_largest_earlier_first_phase_unless_told_not_to(
        tmp_path, capsys):
    """`--multiples 4,8` after a finished `--multiples 1,2` extends <w>_24k (not <w>_12k,
    not step 0); `--from-scratch` or no earlier checkpoints train from step 0; a first
    phase left without checkpoints is not a source."""
    cv = load_experiment("curve_xfeat")
    w = str(tmp_path / "w")
    _manifest(tmp_path / "p", [("a.jpg", "train")])
    base = ["--workdir", w, "--dry-run", "--photos", str(tmp_path / "p"), "--method", "csd"]
    assert cv.chain.earlier_first_phase(w, 4) is None
    assert cv.main([*base, "--multiples", "4,8"]) == 0
    assert "4x: phase 1 extends" not in capsys.readouterr().out
    (tmp_path / "w_36k").mkdir()  # no ckpt/: not a source
    for k in (12, 24):
        (tmp_path / f"w_{k}k" / "ckpt").mkdir(parents=True)
        (tmp_path / f"w_{k}k" / "config.json").write_text(json.dumps(
            {"seed": 0, "loss": {"method": "csd", "tau_s": 0.5},
             "student": {"preset": "xfeat-s170k-s2d"}}))
    assert cv.chain.earlier_first_phase(w, 4) == f"{w}_24k"
    assert cv.chain.earlier_first_phase(w, 2) == f"{w}_12k"
    assert cv.main([*base, "--multiples", "4,8"]) == 0
    out = capsys.readouterr().out
    assert f"4x: phase 1 extends {w}_24k -> {w}_48k" in out
    assert f"8x: phase 1 extends {w}_48k -> {w}_96k" in out
    assert not (tmp_path / "w_48k").exists()  # a dry run copies nothing
    assert cv.main([*base, "--multiples", "4,8", "--from-scratch"]) == 0
    assert "4x: phase 1 extends" not in capsys.readouterr().out
    # a source trained with another method, seed or override is not this curve's run
    for other in (["--method", "asymloc"], ["--seed", "1"], ["--config.loss.tau_s=0.1"]):
        with pytest.raises(SystemExit):
            cv.main([*base, "--multiples", "4,8", *other])
        assert "another recipe" in capsys.readouterr().err
    assert cv.main([*base, "--multiples", "4,8", "--config.loss.tau_s=0.50"]) == 0
    capsys.readouterr()
    (tmp_path / "w_24k" / "config.json").unlink()
    with pytest.raises(SystemExit):
        cv.main([*base, "--multiples", "4,8"])
    assert "no config.json" in capsys.readouterr().err
    steps = cv.plan(w, [4], source=f"{w}_24k", photos="P", python="py")
    assert [(m, src, d1) for m, src, d1, _ in steps] == [(4, f"{w}_24k", f"{w}_48k")]


def test_the_curve_refuses_a_schedule_that_decays_over_each_run_s_own_steps(tmp_path, capsys):
    cv = load_experiment("curve_xfeat")
    _manifest(tmp_path / "p", [("a.jpg", "train")])
    base = ["--workdir", str(tmp_path / "w"), "--dry-run", "--photos", str(tmp_path / "p")]
    with pytest.raises(SystemExit) as e:
        cv.main([*base, "--config.opt.schedule=cosine"])
    assert e.value.code == 2 and "opt.decay_steps" in capsys.readouterr().err
    # a fixed end (the longest run's steps) or the constant rate is one run throughout
    assert cv.main([*base, "--config.opt.schedule=cosine", "--config.opt.decay_steps=96000"]) == 0
    assert cv.main([*base, "--config.opt.schedule=constant"]) == 0


def test_anneal_decays_phase_two_only_to_zero_on_a_cosine():
    import math

    from asymloc_jax.train import config_lib, train_step

    c = _module()
    p1, p2 = c.commands("runs/l", photos="P", anneal=True)
    c1, c2 = _config(p1), _config(p2)
    assert c1.opt.schedule == "constant"  # phase 1 stays extendable
    assert (c2.opt.schedule, c2.opt.end_lr_frac, c2.train.steps) == ("cosine", 0.0, 2000)
    lr = train_step.make_schedule(c2.opt, c2.train.steps)
    for t in (0, 500, 1000, 1999, 2000):  # lr (1 + cos(pi t / T)) / 2, by hand
        want = 1e-3 * 0.5 * (1 + math.cos(math.pi * t / 2000))
        assert abs(float(lr(t)) - want) < 1e-9, t
    with pytest.raises(ValueError, match="chain=2"):
        config_lib.load_config(f"{c.CONFIG}:chain=1,anneal")


def test_the_curve_anneals_each_second_phase_over_its_own_steps_only():
    cv = load_experiment("curve_xfeat")
    for m, _, _, (p1, p2) in cv.plan("w", [1, 2], photos="P", python="py", anneal=True):
        c1, c2 = _config(p1), _config(p2)
        assert c1.opt.schedule == "constant"  # the extended phase never decays
        assert (c2.opt.schedule, c2.opt.decay_steps, c2.train.steps) == (
            "cosine", 0, m * 2000)
