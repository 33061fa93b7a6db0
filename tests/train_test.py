import functools
import glob
import json
import os
import re
import subprocess
import sys

import chex
import jax
import numpy as np
import pytest

from asymloc_jax import data
from asymloc_jax.models import extractor as api
from asymloc_jax.models import presets
from asymloc_jax.models import workdir as workdir_lib
from asymloc_jax.train import sharding
from asymloc_jax.train import trainer as train
from asymloc_jax.train import train_step as ts
import experiments.silk as silk_cfg
import experiments.superpoint as sp_cfg
import experiments.xfeat as xfeat_cfg


def _cfg(arg="smoke,stages=student,student=silk-s5k"):
    c = silk_cfg.get_config(arg)
    with c.unlocked():
        c.teacher.preset = "silk-s20k"  # a small same-family stand-in teacher
        c.eval.num_pairs = 0
        c.data.crop = (40, 40)
        c.loss.num_positions = 32
    return c


def _setup(c, mesh):
    net, fam = presets.build(c.student.preset)
    tnet, _ = presets.build(c.teacher.preset)
    tx = ts.make_optimizer(c.opt)
    state = ts.create_train_state(presets.init_variables(c.student.preset), tx, 0)
    tvars = presets.init_variables(c.teacher.preset, seed=1)
    fn = jax.jit(functools.partial(ts.train_step, student_net=net, teacher_net=tnet,
                                   family=fam, tx=tx, loss_cfg=c.loss, data_cfg=c.data))
    src = data.ImageSource(None, "train")
    batch = data.make_crops(src, 0, 0, 4, c.data.crop)
    rep = sharding.replicated(mesh)
    return (fn, jax.device_put(state, rep), jax.device_put(tvars, rep),
            sharding.shard_batch(batch, mesh), tvars)


@pytest.mark.parametrize("method", ["asymloc", "standard", "csd"])
def test_step_updates_student_and_leaves_teacher_untouched(method):
    c = _cfg(f"smoke,stages=student,student=silk-s5k,method={method}")
    fn, state, tv, batch, tv_host = _setup(c, sharding.make_mesh(1))
    before = jax.device_get(tv)
    p0 = jax.device_get(state.params)
    new, m = fn(state, tv, batch)
    assert np.isfinite(float(m["loss"]))
    changed = jax.tree.map(lambda a, b: bool(np.any(a != b)), p0, jax.device_get(new.params))
    assert any(jax.tree.leaves(changed))
    chex.assert_trees_all_equal(jax.device_get(tv), before)
    assert int(new.step) == 1


def test_four_devices_match_one_device():
    assert jax.device_count() >= 4
    c = _cfg()
    with c.unlocked():  # Adam's first step is ~lr*sign(g): it amplifies float noise in
        c.opt.name = "sgd"  # near-zero gradients, so compare with plain SGD
        c.opt.b1 = 0.0
    fn1, s1, t1, b1, _ = _setup(c, sharding.make_mesh(1))
    fn4, s4, t4, b4, _ = _setup(c, sharding.make_mesh(4))
    assert len(b4["crop"].sharding.device_set) == 4
    n1, m1 = fn1(s1, t1, b1)
    n4, m4 = fn4(s4, t4, b4)
    assert float(m1["loss"]) == pytest.approx(float(m4["loss"]), abs=1e-5)
    assert float(m1["grad_norm"]) == pytest.approx(float(m4["grad_norm"]), rel=1e-5)
    chex.assert_trees_all_close(jax.device_get(n1.params), jax.device_get(n4.params),
                                atol=1e-5)


def test_no_retracing_across_steps():
    c = _cfg()
    net, fam = presets.build(c.student.preset)
    tnet, _ = presets.build(c.teacher.preset)
    tx = ts.make_optimizer(c.opt)
    @chex.assert_max_traces(n=1)
    def step(state, tv, batch):
        return ts.train_step(state, tv, batch, student_net=net, teacher_net=tnet, family=fam,
                             tx=tx, loss_cfg=c.loss, data_cfg=c.data)

    fn = jax.jit(step)
    _, state, tv, batch, _ = _setup(c, sharding.make_mesh(1))
    for _ in range(2):
        state, _ = fn(state, tv, batch)


def _run(c, workdir, stop_after=None):
    return train.train_and_evaluate(c, str(workdir), stop_after=stop_after)


def _std_cfg():
    c = _cfg("smoke,stages=student,student=silk-s5k,method=standard")
    with c.unlocked():
        c.train.steps = 3
    return c


def _half_cosine(lr, i, total, warm=0, end=0.0):
    """NumPy re-derivation of the documented schedule, step i (0-based)."""
    if i < warm:
        return lr * i / warm
    t = min(i - warm, total - warm) / (total - warm)
    return end + (lr - end) * 0.5 * (1.0 + np.cos(np.pi * t))


def _opt_cfg(**kw):
    c = _cfg()
    with c.unlocked():
        c.opt.update(kw)
    return c.opt


def test_schedules_follow_their_definition():
    cos = ts.make_schedule(_opt_cfg(schedule="cosine", warmup_steps=10, end_lr_frac=0.1),
                           110)
    for i in (0, 3, 10, 35, 60, 109, 110, 500):
        assert float(cos(i)) == pytest.approx(_half_cosine(1e-3, i, 110, 10, 1e-4), abs=1e-9)
    lin = ts.make_schedule(_opt_cfg(schedule="linear", decay_steps=40), 1000)
    for i, want in ((0, 1e-3), (10, 7.5e-4), (20, 5e-4), (40, 0.0), (41, 0.0)):
        assert float(lin(i)) == pytest.approx(want, abs=1e-9)
    assert float(ts.make_schedule(_opt_cfg(), None)(12345)) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="unknown opt.schedule 'step'"):
        ts.make_schedule(_opt_cfg(schedule="step"), 100)
    with pytest.raises(ValueError, match="greater than warmup_steps"):
        ts.make_optimizer(_opt_cfg(schedule="cosine", warmup_steps=5), 5)


def test_sgd_steps_by_the_scheduled_rate():
    # Constant gradient g: after k plain-SGD updates, p = p0 - g * sum of the rates.
    tx = ts.make_optimizer(_opt_cfg(name="sgd", b1=0.0, schedule="cosine"), 8)
    p = {"w": np.ones(3, np.float32)}
    g = {"w": np.array([1.0, -2.0, 0.5], np.float32)}
    state = tx.init(p)
    for _ in range(8):
        upd, state = tx.update(g, state, p)
        p = jax.tree.map(lambda a, u: a + u, p, upd)
    rates = sum(_half_cosine(1e-3, i, 8) for i in range(8))
    np.testing.assert_allclose(p["w"], 1.0 - g["w"] * rates, rtol=1e-6)


# (a constant rate without an EMA takes the cosine case's path, less the schedule)
@pytest.mark.parametrize("schedule", ["cosine", "constant+ema"])
def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path, schedule, capsys):
    def cfg():
        c = _std_cfg()
        with c.unlocked():
            c.opt.schedule = schedule.split("+")[0]
            c.opt.ema_decay = 0.9 if schedule.endswith("+ema") else 0.0
        return c

    full, _ = _run(cfg(), tmp_path / "a")
    assert _run(cfg(), tmp_path / "b", stop_after=2) is None
    assert sorted(os.listdir(tmp_path / "b" / "ckpt"))[-1] == "2"
    capsys.readouterr()
    resumed, _ = _run(cfg(), tmp_path / "b")
    assert re.search(r"resumed student at step 2 from \S+ckpt", capsys.readouterr().out)
    # bit for bit: on one machine a run resumed from its checkpoint is the uninterrupted
    # run exactly (XLA's CPU code may differ between CPU types, so runs on different
    # machines need not be)
    chex.assert_trees_all_equal(jax.device_get(full), jax.device_get(resumed))
    recs = [json.loads(line) for line in open(tmp_path / "b" / "metrics.jsonl")]
    assert [r["step"] for r in recs if "loss" in r] == [1, 2, 3]
    want = [_half_cosine(1e-3, i, 3) for i in range(3)] if schedule == "cosine" else [
        1e-3] * 3
    np.testing.assert_allclose([r["lr"] for r in recs if "loss" in r], want, atol=1e-9)
    e = api.load_extractor(str(tmp_path / "b"))
    f = e.extract(np.zeros((64, 64), np.uint8) + 100, max_num_keypoints=8)
    assert f["descriptors"].shape == (8, 128)


def test_resuming_with_another_schedule_names_the_cause(tmp_path):
    assert _run(_std_cfg(), tmp_path, stop_after=2) is None
    c = _std_cfg()
    with c.unlocked():
        c.opt.schedule = "cosine"
    with pytest.raises(ValueError, match="checkpoint step 2 .* opt.schedule"):
        _run(c, tmp_path)


def test_track_ema_follows_its_definition():
    import optax

    tx = optax.chain(optax.sgd(0.1), ts.track_ema(0.9))
    p = {"w": np.array([1.0, -2.0], np.float32)}
    grads = [np.array([1.0, 0.0]), np.array([0.5, 2.0]), np.array([-1.0, 1.0]),
             np.array([0.0, 3.0])]
    state, ema, cur = tx.init(p), p["w"].astype(np.float64), p["w"].astype(np.float64)
    for t, g in enumerate(grads):
        u, state = tx.update({"w": g.astype(np.float32)}, state, p)
        p = optax.apply_updates(p, u)
        cur = cur - 0.1 * g  # plain SGD: the EMA leaves the updates alone
        d = min(0.9, (1 + t) / (10 + t))  # 0.1, 0.18, 0.25, 0.31: the warm-up
        ema = d * ema + (1 - d) * cur
    np.testing.assert_allclose(p["w"], cur, atol=1e-6)
    got = ts.averaged_params(ts.TrainState(step=0, params=p, batch_stats={},
                                           opt_state=state, rng=0))
    np.testing.assert_allclose(got["w"], ema, atol=1e-6)
    # without an EMA in the optimiser the current parameters are exported
    plain = optax.sgd(0.1)
    st = ts.TrainState(step=0, params=p, batch_stats={}, opt_state=plain.init(p), rng=0)
    assert ts.averaged_params(st) is p
    for bad in (1.0, -0.5):
        with pytest.raises(ValueError, match="ema_decay must be in"):
            ts.track_ema(bad)


def test_ema_run_exports_the_average_of_its_checkpointed_weights(tmp_path):
    from asymloc_jax.train import checkpointing

    c = _std_cfg()
    with c.unlocked():
        c.opt.ema_decay = 0.5  # below the warm-up for these 3 steps: d = .1, .18, .25
    _run(c, tmp_path)
    tx = ts.make_optimizer(c.opt, c.train.steps)
    init = presets.init_variables(c.student.preset, seed=c.seed, size=tuple(c.data.crop))
    like = ts.create_train_state(init, tx, c.seed)
    ck = checkpointing.Checkpointer(str(tmp_path / "ckpt"), keep=3)
    raw = [jax.device_get(ck.restore(like, step).params) for step in (1, 2, 3)]
    ck.close()
    ema = jax.tree.map(np.asarray, jax.device_get(init["params"]))
    for t, p in enumerate(raw):
        d = min(0.5, (1 + t) / (10 + t))
        ema = jax.tree.map(lambda e, q: d * e + (1 - d) * np.asarray(q), ema, p)
    card, exported = workdir_lib.load(str(tmp_path))
    chex.assert_trees_all_close(exported["params"], ema, atol=1e-6)
    assert card["config"]["opt"]["ema_decay"] == 0.5
    # resuming an EMA-less checkpoint with the EMA switched on names the setting
    with c.unlocked():
        c.opt.ema_decay = 0.0
    _run(c, tmp_path / "plain", stop_after=2)
    with c.unlocked():
        c.opt.ema_decay = 0.5
    with pytest.raises(ValueError, match="opt.ema_decay"):
        _run(c, tmp_path / "plain")


def test_config_changes_are_flattened_and_leave_out_display_settings():
    old = {"opt": {"lr": 1e-3, "name": "adam"}, "progress": True, "data": {"workers": 2}}
    new = {"opt": {"lr": 5e-4, "name": "adam", "schedule": "cosine"}, "progress": False,
           "data": {"workers": 0}}
    assert train.config_changes(old, new) == {"opt.lr": [1e-3, 5e-4],
                                              "opt.schedule": [None, "cosine"]}
    assert train.config_changes(old, old) == {}


def test_resuming_with_changed_settings_is_recorded(tmp_path, caplog):
    assert _run(_std_cfg(), tmp_path, stop_after=2) is None
    _run(_std_cfg(), tmp_path, stop_after=2)  # the same settings again: nothing recorded
    assert not os.path.exists(tmp_path / train.CHANGES_FILE)
    c = _std_cfg()
    with c.unlocked():
        c.opt.lr = 5e-4
        c.progress = not c.progress
    with caplog.at_level("WARNING", logger="asymloc_jax.train"):
        _run(c, tmp_path)
    assert "opt.lr 0.001 -> 0.0005" in caplog.text and "progress" not in caplog.text
    recs = [json.loads(line) for line in open(tmp_path / train.CHANGES_FILE)]
    assert len(recs) == 1 and recs[0]["from_steps"] == {"student": 2}
    assert recs[0]["changes"] == {"opt.lr": [1e-3, 5e-4]}
    card = json.load(open(tmp_path / "export" / "student.json"))
    assert card["config_changes"] == recs and card["config"]["opt"]["lr"] == 5e-4
    lrs = [r["lr"] for r in map(json.loads, open(tmp_path / "metrics.jsonl")) if "loss" in r]
    np.testing.assert_allclose(lrs[-3:], [1e-3, 1e-3, 5e-4])  # step 3 ran at the new rate


def test_nan_loss_stops_naming_the_step(tmp_path):
    c = _std_cfg()
    with c.unlocked():
        c.loss.temperature = 0.0  # S = x / 0 -> inf - inf = NaN
    with pytest.raises(train.NonFiniteLoss, match="step 1"):
        _run(c, tmp_path / "nan")
    assert not glob.glob(str(tmp_path / "nan" / "ckpt" / "1"))


def test_teacher_then_student_stages_with_validation(tmp_path):
    c = silk_cfg.get_config("smoke")
    with c.unlocked():
        c.student.preset = "silk-s5k"
        c.teacher.preset = "silk-s20k"  # the stages are tested, not the teacher's size
    out, table = _run(c, tmp_path / "w")
    res = json.load(open(tmp_path / "w" / "results.json"))
    assert {"teacher", "student"} <= set(res)
    assert "val_st_acc@3" in res["student"] and "student query, teacher map (st)" in table
    # the teacher stage's row says what it measured: the trained teacher against itself
    assert "| teacher | teacher-teacher (the teacher this stage trained) |" in table
    r = res["student"]
    for combo in ("tt", "st", "ss"):
        # the globally most similar pair is always mutual, so non-empty features give
        # at least one match per pair; correct ones are a subset
        assert r[f"val_{combo}_matches"] >= 1
        assert 0 <= r[f"val_{combo}_correct@3"] <= r[f"val_{combo}_matches"]
        assert 0 <= r[f"val_{combo}_mma@3"] <= 1
    card = json.load(open(tmp_path / "w" / "export" / "student.json"))
    assert card["preset"] == "silk-s5k" and card["method"] == "asymloc"
    assert os.path.exists(tmp_path / "w" / "teacher" / "export" / "student.msgpack")
    assert os.path.exists(tmp_path / "w" / "config.json")


@pytest.mark.parametrize("mod", [silk_cfg, sp_cfg, xfeat_cfg])
def test_every_config_builds_with_smoke_and_rejects_unknown_variants(mod):
    c = mod.get_config("smoke")
    assert c.loss.method == "asymloc" and c.opt.lr == 1e-3
    assert c.loss.lambda_kd == 2.0 and c.loss.tau_s == 0.5 == c.loss.tau_t
    with pytest.raises(KeyError, match="bogus"):
        mod.get_config("smoke,bogus=1")


def test_cli_rejects_unknown_config_key(tmp_path):
    r = subprocess.run([sys.executable, "-m", "asymloc_jax.train", "--config",
                        "experiments/silk.py:smoke", "--workdir", str(tmp_path),
                        "--config.train.lrr=1"], capture_output=True, text=True)
    assert r.returncode != 0 and "lrr" in r.stderr


def test_finished_run_extends_when_steps_grow(tmp_path):
    c = _std_cfg()
    _run(c, tmp_path / "e")
    with c.unlocked():
        c.train.steps = 4
    more, _ = _run(c, tmp_path / "e")
    recs = [json.loads(line) for line in open(tmp_path / "e" / "metrics.jsonl")]
    assert [r["step"] for r in recs if "loss" in r] == [1, 2, 3, 4]
    card = json.load(open(tmp_path / "e" / "export" / "student.json"))
    assert card["steps"] == 4


def test_student_init_starts_from_another_workdir(tmp_path):
    first, _ = _run(_std_cfg(), tmp_path / "a")
    c = _std_cfg()
    with c.unlocked():
        c.student.init = str(tmp_path / "a")
        c.opt.name, c.opt.lr = "sgd", 0.0  # no update: the result is the initialisation
    second, _ = _run(c, tmp_path / "b")
    chex.assert_trees_all_close(jax.device_get(first["params"]),
                                jax.device_get(second["params"]), atol=0)
    with c.unlocked():
        c.student.preset = "silk-s20k"
    with pytest.raises(ValueError, match="silk-s5k model, not silk-s20k"):
        _run(c, tmp_path / "c")


def test_per_cell_positions_train_a_cell_family_and_reject_others():
    c = sp_cfg.get_config("smoke,stages=student")
    with c.unlocked():
        c.teacher.preset, c.student.preset = "superpoint-s80k", "superpoint-s60k"
        c.eval.num_pairs = 0
        c.loss.per_cell_positions = True
        c.data.crop = (64, 64)
    fn, state, tv, batch, _ = _setup(c, sharding.make_mesh(1))
    _, m = fn(state, tv, batch)
    assert np.isfinite(float(m["loss"]))
    c = _cfg()
    with c.unlocked():
        c.loss.per_cell_positions = True
    fn, state, tv, batch, _ = _setup(c, sharding.make_mesh(1))
    with pytest.raises(ValueError, match="cell-family teacher"):
        fn(state, tv, batch)


def test_summary_table_reads_the_last_validation_of_each_stage(tmp_path):
    from asymloc_jax.train import validation

    acc = {"val_st_acc@1": 0.0, "val_st_acc@3": 0.25, "val_st_acc@5": 0.5}
    recs = [{"stage": "student", "step": 10, "loss": 1.0},
            {"stage": "teacher", "step": 5, "val_tt_acc@1": 0.1, "val_tt_acc@3": 0.2,
             "val_tt_acc@5": 0.3},  # logged before MMA and match counts existed
            {"stage": "student", "step": 20, **acc, "val_st_mma@3": 0.4,
             "val_st_matches": 123.4},
            {"stage": "student", "step": 30, **acc, "val_st_acc@3": 0.75,
             "val_st_mma@3": 0.5, "val_st_matches": 99.6}]
    with open(tmp_path / "metrics.jsonl", "w") as f:
        f.write("\n".join(json.dumps(r) for r in recs) + "\n")
    lines = validation.summary_table(str(tmp_path)).splitlines()
    assert lines[2] == "| teacher | teacher-teacher (tt) | 0.100 | 0.200 | 0.300 | - | - |"
    assert lines[3] == ("| student | student query, teacher map (st) | 0.000 | 0.750 | 0.500 | "
                        "0.500 | 100 |")
    assert json.load(open(tmp_path / "results.json"))["student"]["step"] == 30


def test_validation_pairs_come_from_the_photos_eval_photos_names(tmp_path):
    import cv2

    from asymloc_jax.train import validation

    # one training image whose grey levels all lie in 100..110; the held-out photos'
    # pixels mostly do not
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "only.png"), rng.integers(100, 111, (200, 260), np.uint8))
    c = silk_cfg.get_config("smoke")
    with c.unlocked():
        c.data.folder = str(tmp_path)
        c.eval.num_pairs = 2

    def inside_fraction(photos):
        c.eval.photos = photos
        img = np.asarray(validation.validation_pairs(c)[0]["image_a"])[..., 0]
        return np.mean((img >= 99.5 / 255) & (img <= 110.5 / 255))

    assert inside_fraction("train") > 0.9
    assert inside_fraction("heldout") < 0.5
    with pytest.raises(ValueError, match="eval.photos"):
        inside_fraction("bogus")


def test_validation_pools_its_homography_metrics_over_ransac_orders(monkeypatch):
    """eval.ransac_orders reaches every pair's RANSAC, and acc@t counts all N x T
    estimates: hand-made corner errors for 2 pairs x 4 orders."""
    from asymloc_jax.evaluation import runner
    from asymloc_jax.train import validation

    c = silk_cfg.get_config("smoke")
    with c.unlocked():
        c.eval.num_pairs = 2
        c.eval.ransac_orders = 4
    val = validation.Validator(c, "silk-tiny", None)
    errors = iter([[0.5, 4.0, 10.0, 2.0], [1.0, 1.0, 1.0, 6.0]])
    seen = []

    def fake_score(fa, fb, Hs, sizes, orders=1, **kw):
        seen.append(orders)
        return [{"error": e[0], "errors": e, "matches": 10, "correct": 5}
                for e in (next(errors) for _ in fa)]

    class Features:  # two images per pair, any features: the scoring is replaced
        def extract_batch(self, imgs):
            return [{} for _ in imgs]

    monkeypatch.setattr(runner, "score_planar_features", fake_score)
    out = val.evaluate(Features())
    assert seen == [4]
    # acc@1: 0.5, 1, 1, 1 of 8; acc@3: also 2.0; acc@5: also 4.0
    assert out["val_ss_acc@1"] == pytest.approx(4 / 8)
    assert out["val_ss_acc@3"] == pytest.approx(5 / 8)
    assert out["val_ss_acc@5"] == pytest.approx(6 / 8)
    assert out["val_ss_mma@3"] == pytest.approx(0.5)


def test_train_stop_after_ends_an_invocation_at_a_checkpoint(tmp_path):
    c = _std_cfg()
    with c.unlocked():
        c.train.stop_after = 2
    assert _run(c, tmp_path) is None  # stopped: no export yet
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["1", "2"]
    assert not (tmp_path / "export").exists()
    with c.unlocked():
        c.train.stop_after = -1
    with pytest.raises(ValueError, match=r"train\.stop_after must be an integer >= 0"):
        _run(c, tmp_path)


@pytest.mark.parametrize("key, value", [("train.steps", 0), ("train.steps", -1),
                                        ("train.ckpt_every", 0), ("train.log_every", 0),
                                        ("teacher_train.keep", 0),
                                        ("train.eval_every", -5),
                                        ("eval.ransac_orders", 0)])
def test_loop_counts_that_cannot_run_are_refused_naming_the_key(key, value, tmp_path):
    c = _std_cfg()
    stage, field = key.split(".")
    with c.unlocked():
        c[stage][field] = value
    with pytest.raises(ValueError, match=rf"{key.replace('.', '[.]')} must be an integer"):
        _run(c, tmp_path / "w")
    assert not (tmp_path / "w").exists()  # refused before the workdir was made


def test_partial_init_copies_what_fits_and_keeps_the_rest_fresh(tmp_path):
    from flax.traverse_util import flatten_dict

    # the source: a finished workdir of the full-resolution-stem preset, exported as
    # training exports it (its own seed, so a copied variable differs from the fresh one)
    src = presets.init_variables("xfeat-s170k", seed=11)
    w = str(tmp_path / "w")
    train.export(w, "xfeat-s170k", src, {})
    like = presets.init_variables("xfeat-s170k-s2d", seed=3)
    got = train.init_from(w, "xfeat-s170k-s2d", like, partial=True)
    f_got, f_like, f_src = (flatten_dict({k: t[k] for k in like}) for t in (got, like, src))
    # the new stem and the skip's kernel (16 inputs, was 1) are fresh; the skip's bias
    # (16,) and everything after the stem fit and are copied
    fresh = {k for k in f_like if k[1] in ("stem_0", "stem_1")} | {
        ("params", "skip1", "kernel")}
    assert set(f_got) == set(f_like) and ("params", "skip1", "bias") in f_src
    assert len(fresh) < len(f_like) / 2
    for k, a in f_got.items():
        np.testing.assert_array_equal(np.asarray(a), np.asarray(f_like[k] if k in fresh
                                                                 else f_src[k]))
    with pytest.raises(ValueError, match="not of the silk family"):
        train.init_from(w, "silk-s20k", presets.init_variables("silk-s20k"), partial=True)
    with pytest.raises(ValueError, match="init_partial=True"):
        train.init_from(w, "xfeat-s170k-s2d", like)


def test_an_extended_first_phase_equals_the_run_trained_for_the_longer_budget(tmp_path):
    """chain.extend (experiments/curve_xfeat.py): a finished 2-step run copied and
    resumed with 4 steps is, bit for bit, the run started for 4 steps (same optimiser
    state, same batch stream); the source keeps its own student."""
    from asymloc_jax.train import chain

    def cfg(steps):
        c = _std_cfg()
        with c.unlocked():
            c.train.steps = steps
        return c

    full, _ = _run(cfg(4), tmp_path / "full")
    _run(cfg(2), tmp_path / "w_2")
    before = open(tmp_path / "w_2" / "export" / "student.msgpack", "rb").read()
    assert chain.extend(str(tmp_path / "w_2"), str(tmp_path / "w_4"))
    assert not chain.extend(str(tmp_path / "w_2"), str(tmp_path / "w_4"))  # kept as is
    extended, _ = _run(cfg(4), tmp_path / "w_4")
    chex.assert_trees_all_equal(jax.device_get(full), jax.device_get(extended))
    assert open(tmp_path / "w_2" / "export" / "student.msgpack", "rb").read() == before
    with pytest.raises(ValueError, match="no checkpoints"):
        chain.extend(str(tmp_path / "nothing"), str(tmp_path / "x"))


def test_training_with_the_shared_pass_loss_equals_training_with_the_textbook_loss(
        monkeypatch):
    """The step's AsymLoc loss shares its exp passes (losses.py); five steps on a fixed
    seed give the same student as five steps with the term-by-term reference
    (conftest.textbook_asymloc_loss), within float32 tolerance. Plain SGD, so a
    parameter's change is its gradient times the rate: Adam would turn the float noise
    of a zero gradient (a bias ahead of a normalisation) into a full step."""
    from conftest import textbook_asymloc_loss
    from asymloc_jax import losses

    c = _cfg("smoke,stages=student,student=silk-s5k,method=asymloc")
    with c.unlocked():
        c.loss.tau_desc = 0.0
        c.opt.update(name="sgd", b1=0.0, lr=0.005)  # (0.05: chaotic steps)

    def train5():
        fn, state, tv, batch, _ = _setup(c, sharding.make_mesh(1))
        for _ in range(5):
            state, m = fn(state, tv, batch)
        return jax.device_get(state.params), float(m["loss"])

    ours, loss_ours = train5()
    monkeypatch.setattr(losses, "asymloc_loss", textbook_asymloc_loss)
    ref, loss_ref = train5()
    assert loss_ours == pytest.approx(loss_ref, rel=1e-5)
    chex.assert_trees_all_close(ours, ref, atol=1e-5, rtol=1e-4)
    moved = max(float(np.max(np.abs(a - b))) for a, b in zip(
        jax.tree.leaves(ours), jax.tree.leaves(jax.device_get(
            ts.create_train_state(presets.init_variables(c.student.preset), ts.make_optimizer(
                c.opt), 0).params))))
    assert moved > 1e-3  # the five steps did train


def test_the_teachers_frozen_keypoint_branch_stays_the_teachers(tmp_path):
    """xfeat-s190k-s2d-tkp: a fresh student copies the teacher's keypoint_* variables,
    and training moves neither them nor their BatchNorm statistics, while the rest of the
    network learns; its cell logits are the teacher's on any image."""
    from flax.traverse_util import flatten_dict

    from asymloc_jax.models import xfeat
    from asymloc_jax.train import config_lib
    from tests.conftest import require_xfeat_weights

    require_xfeat_weights()
    c = config_lib.recipe(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments",
                     "xfeat.py"),
                          "smoke,student=xfeat-s190k-s2d-tkp")
    with c.unlocked():
        c.eval.num_pairs = 0
        c.train.steps = 3
    _run(c, tmp_path)
    _, got = workdir_lib.load(str(tmp_path))
    teacher = xfeat.pretrained_variables()
    init = presets.init_variables("xfeat-s190k-s2d-tkp", size=(64, 64))
    for col in ("params", "batch_stats"):
        g, t, i = (flatten_dict(v[col]) for v in (got, teacher, init))
        kp = [k for k in g if k[0].startswith("keypoint_")]
        assert kp and all(np.array_equal(g[k], t[k]) for k in kp), col
        if col == "params":  # the rest trained away from its initial values
            rest = [k for k in g if not k[0].startswith("keypoint_")]
            assert any(not np.allclose(g[k], i[k]) for k in rest)
    net_s, _ = presets.build("xfeat-s190k-s2d-tkp")
    x = np.random.default_rng(0).uniform(0, 1, (1, 64, 96, 1)).astype(np.float32)
    ls = net_s.apply(got, x)["cell_logits"]
    lt = presets.build("xfeat")[0].apply(teacher, x)["cell_logits"]
    np.testing.assert_allclose(np.asarray(ls), np.asarray(lt), atol=1e-5)
