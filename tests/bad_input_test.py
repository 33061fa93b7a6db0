"""The CLIs' bad-input contract (issue: bad input never costs finished work): one line on
stderr naming the problem, exit code 2, checked before any model loads; outputs written
through a temporary file so an existing one survives a failure."""

import json
import os

import cv2
import numpy as np
import pytest

from asymloc_jax import cli, outputs
from asymloc_jax import evaluate


def _hpatches(root, seqs=("v_a", "v_b"), n=3, size=(48, 64)):
    rng = np.random.default_rng(0)
    for s in seqs:
        d = os.path.join(root, s)
        os.makedirs(d)
        for k in range(1, n + 1):
            cv2.imwrite(os.path.join(d, f"{k}.png"),
                        rng.integers(0, 255, size).astype(np.uint8))
            if k > 1:
                np.savetxt(os.path.join(d, f"H_1_{k}"), np.eye(3))
    return root


def _run(main, argv, capsys):
    rc = cli.run(main, argv, prog="tool")
    err = [ln for ln in capsys.readouterr().err.strip().splitlines()
           if "%|" not in ln]  # progress bars are not messages
    return rc, err


def test_evaluate_refuses_a_bad_h_in_the_last_sequence_before_any_work(tmp_path, capsys):
    root = _hpatches(str(tmp_path / "hp"))
    np.savetxt(os.path.join(root, "v_b", "H_1_3"), np.zeros((3, 3)))  # the last pair
    out = tmp_path / "res.json"
    out.write_text('{"good": 1}')
    rc, err = _run(evaluate.main, ["hpatches", "--data", root, "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1
    assert "v_b" in err[0] and "H_1_3" in err[0] and "all zeros" in err[0]
    assert json.loads(out.read_text()) == {"good": 1}  # the earlier output is untouched
    with open(os.path.join(root, "v_a", "H_1_2"), "w") as f:
        f.write("1 2 3\n")
    rc, err = _run(evaluate.main, ["hpatches", "--data", root], capsys)
    assert rc == 2 and "v_a" in err[0] and "H_1_2" in err[0]


def test_evaluate_refuses_an_image_without_ground_truth(tmp_path, capsys):
    root = _hpatches(str(tmp_path / "hp"))
    os.remove(os.path.join(root, "v_a", "H_1_2"))
    rc, err = _run(evaluate.main, ["hpatches", "--data", root], capsys)
    assert rc == 2 and len(err) == 1 and "H_1_2 is missing" in err[0]


def test_cli_maps_bad_input_to_exit_2_and_debug_reraises(capsys):
    def main(argv):
        raise FileNotFoundError("image x.png does not exist")
    rc, err = _run(main, [], capsys)
    assert rc == 2 and err == ["tool: error: FileNotFoundError: image x.png does not exist"]
    with pytest.raises(FileNotFoundError):
        cli.run(main, ["--debug"])

    def broken(argv):  # an internal error is not bad input: its traceback stays
        raise ZeroDivisionError("bug")
    with pytest.raises(ZeroDivisionError):
        cli.run(broken, [])
    assert cli.run(lambda argv: None, []) == 0


def test_atomic_outputs_keep_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "out.json"
    outputs.write_json(target, {"a": 1})
    assert json.loads(target.read_text()) == {"a": 1}
    with pytest.raises(TypeError):
        outputs.write_json(target, {"a": object()})  # not serialisable: fails mid-write
    assert json.loads(target.read_text()) == {"a": 1}
    assert os.listdir(tmp_path) == ["out.json"]  # no temporary left behind
    with pytest.raises(RuntimeError):
        with outputs.atomic_path(target) as tmp:
            with open(tmp, "w") as f:
                f.write("partial")
            raise RuntimeError("killed")
    assert json.loads(target.read_text()) == {"a": 1}


# ----------------------------------------------------------------------------- extract


MODEL = "asymloc-xfeat-s50k"  # a shipped student: real weights, small compile


def _folder(root, n_good=2):
    os.makedirs(root)
    rng = np.random.default_rng(1)
    for i in range(n_good):
        cv2.imwrite(os.path.join(root, f"good{i}.png"),
                    rng.integers(0, 255, (64, 96)).astype(np.uint8))
    with open(os.path.join(root, "broken.png"), "w") as f:
        f.write("not an image")
    cv2.imwrite(os.path.join(root, "tiny.png"), np.zeros((1, 1), np.uint8))
    return root


def test_extract_skips_bad_images_writes_the_rest_and_refuses_other_settings(tmp_path,
                                                                               capsys):
    import h5py

    from asymloc_jax.deploy import extract, hloc_io

    imgs = _folder(str(tmp_path / "imgs"))
    out = str(tmp_path / "f.h5")
    with pytest.warns(UserWarning, match="skipping"):
        rc, err = _run(extract.main, ["--model", MODEL, "--images", imgs, "--out", out,
                                      "--max-keypoints", "64"], capsys)
    assert rc == 0
    assert hloc_io.list_names(out) == ["good0.png", "good1.png"]
    with h5py.File(out) as f:
        skipped = json.loads(f.attrs["skipped"])
        assert sorted(skipped) == ["broken.png", "tiny.png"]
        assert "32x32" in skipped["tiny.png"]
        assert json.loads(f.attrs[hloc_io.SETTINGS_ATTR])["model"] == MODEL
    # the same settings resume (nothing new to write, the bad images named again);
    # other settings are refused
    with pytest.warns(UserWarning, match="skipping") as again:
        rc, _ = _run(extract.main, ["--model", MODEL, "--images", imgs, "--out", out,
                                    "--max-keypoints", "64"], capsys)
    assert sorted(str(w.message).split(":")[0] for w in again) == [
        "skipping broken.png", "skipping tiny.png"]
    assert rc == 0
    rc, err = _run(extract.main, ["--model", MODEL, "--images", imgs, "--out", out,
                                  "--max-keypoints", "128"], capsys)
    assert rc == 2 and len(err) == 1 and "'max_keypoints': 64" in err[0] \
        and "'max_keypoints': 128" in err[0] and "--overwrite" in err[0]
    # --strict: a skip is an error naming the image
    rc, err = _run(extract.main, ["--model", MODEL, "--images", imgs, "--out",
                                  str(tmp_path / "s.h5"), "--strict"], capsys)
    assert rc == 2 and "broken.png" in err[0]


def test_extract_redoes_a_half_written_group_and_refuses_a_truncated_file(tmp_path,
                                                                            capsys):
    import h5py

    from asymloc_jax.deploy import extract, hloc_io

    imgs = str(tmp_path / "imgs")
    os.makedirs(imgs)
    cv2.imwrite(os.path.join(imgs, "a.png"), np.full((64, 64), 128, np.uint8))
    out = str(tmp_path / "f.h5")
    settings = extract.settings_record(MODEL, 32, None)
    with h5py.File(out, "w") as f:  # a run killed inside write_features
        f.attrs[hloc_io.SETTINGS_ATTR] = json.dumps(settings)
        f.create_group("done.png").attrs[hloc_io.COMPLETE_ATTR] = True
        f["done.png"].create_dataset("keypoints", data=np.zeros((1, 2)))
        f.create_group("a.png").create_dataset("keypoints", data=np.zeros((1, 2)))
    assert hloc_io.list_names(out) == ["done.png"]  # a.png is not done
    r = extract.run(MODEL, imgs, out, max_keypoints=32, progress=False)
    assert r["written"] == ["a.png"]
    with open(str(tmp_path / "t.h5"), "wb") as f:  # killed before anything was written
        f.write(b"\x89HDF\r\n\x1a\n" + b"\0" * 88)
    rc, err = _run(extract.main, ["--model", MODEL, "--images", imgs, "--out",
                                  str(tmp_path / "t.h5")], capsys)
    assert rc == 2 and len(err) == 1 and "not a readable HDF5 file" in err[0]
    r = extract.run(MODEL, imgs, str(tmp_path / "t.h5"), overwrite=True, progress=False)
    assert r["written"] == ["a.png"] and hloc_io.list_names(str(tmp_path / "t.h5")) == \
        ["a.png"]


# ----------------------------------------------------------------------------- match


def _features(path, names, d=8, nan=False):
    import h5py

    from asymloc_jax.deploy import hloc_io

    rng = np.random.default_rng(2)
    with h5py.File(path, "w") as f:
        for n in names:
            desc = rng.normal(size=(5, d)).astype(np.float32)
            if nan:
                desc[1] = np.nan
            hloc_io.write_features(f, n, {"keypoints": np.zeros((5, 2)), "descriptors": desc,
                                          "keypoint_scores": np.ones(5),
                                          "image_size": [10, 10]})


def test_match_checks_every_pair_before_matching(tmp_path, capsys):
    from asymloc_jax.deploy import hloc_io, match

    feats = str(tmp_path / "f.h5")
    _features(feats, ["a.png", "b.png", "c.png"])
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\nb.png zz.png\nc.png a.png\n")
    out = str(tmp_path / "m.h5")
    rc, err = _run(match.main, ["--pairs", str(pairs), "--features", feats, "--out", out],
                   capsys)
    assert rc == 2 and len(err) == 1 and "zz.png" in err[0] and not os.path.exists(out)
    rc, err = _run(match.main, ["--pairs", str(pairs), "--features", feats, "--out", out,
                                "--skip-missing"], capsys)
    assert rc == 0 and any("zz.png" in e for e in err)
    import h5py
    with h5py.File(out) as f:
        assert sorted(f) == ["a.png", "c.png"]
        m0 = f[hloc_io.names_to_pair("a.png", "b.png")]["matches0"][()]
    # independent check: the MNN pairs of a brute-force NumPy re-derivation
    da = hloc_io.read_features(feats, "a.png")["descriptors"]
    db = hloc_io.read_features(feats, "b.png")["descriptors"]
    s = da @ db.T
    ref = [j if np.argmax(s[:, j]) == i else -1 for i, j in enumerate(np.argmax(s, 1))]
    np.testing.assert_array_equal(m0, ref)
    pairs.write_text("a.png b.png c.png\n")
    rc, err = _run(match.main, ["--pairs", str(pairs), "--features", feats, "--out", out],
                   capsys)
    assert rc == 2 and "pairs.txt:1" in err[0] and "3 name(s)" in err[0]
    rc, err = _run(match.main, ["--pairs", str(pairs), "--features", str(tmp_path / "no.h5"),
                                "--out", str(tmp_path / "m2.h5")], capsys)
    assert rc == 2 and not os.path.exists(tmp_path / "m2.h5")


def test_match_refuses_nan_descriptors_naming_the_pair(tmp_path, capsys):
    from asymloc_jax.deploy import match

    feats = str(tmp_path / "f.h5")
    _features(feats, ["a.png", "b.png"], nan=True)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    rc, err = _run(match.main, ["--pairs", str(pairs), "--features", feats, "--out",
                                str(tmp_path / "m.h5")], capsys)
    assert rc == 2 and "a.png b.png" in err[0] and "NaN" in err[0]


# ----------------------------------------------------------------------------- API


def test_api_refuses_a_fractional_keypoint_budget_and_nan_descriptors():
    import asymloc_jax

    ext = asymloc_jax.load_extractor(MODEL, max_num_keypoints=16)
    for bad in (1.5, True, 0, "8"):
        with pytest.raises(ValueError, match="max_num_keypoints"):
            ext.extract(np.zeros((64, 64), np.uint8), max_num_keypoints=bad)
    with pytest.raises(ValueError, match="max_num_keypoints"):
        asymloc_jax.load_extractor(MODEL, max_num_keypoints=2.5)
    d = np.eye(4, dtype=np.float32)
    d2 = d.copy()
    d2[2, 0] = np.nan
    with pytest.raises(ValueError, match="desc1 has 1 of 4 descriptor rows with NaN"):
        asymloc_jax.match_mnn(d, d2)
    np.testing.assert_array_equal(asymloc_jax.match_mnn(d, d), [[i, i] for i in range(4)])


# ----------------------------------------------------------------------------- export


def test_export_refuses_bad_sizes_and_never_destroys_an_existing_export(tmp_path, capsys):
    from asymloc_jax.deploy import export

    out = tmp_path / "student.stablehlo"
    out.write_bytes(b"a good export")
    for size, why in (("481x641", "multiples of"), ("0x0", "positive"), ("big", "HxW")):
        rc, err = _run(export.main, ["--model", MODEL, "--size", size, "--out", str(out)],
                       capsys)
        assert rc == 2 and len(err) == 1 and why in err[0], (size, err)
        assert out.read_bytes() == b"a good export"
    assert sorted(os.listdir(tmp_path)) == ["student.stablehlo"]
    # a real export replaces it only once written and checked against the JAX forward
    rc, _ = _run(export.main, ["--model", MODEL, "--size", "64x96", "--out", str(out)],
                 capsys)
    assert rc == 0 and out.stat().st_size > 1000
    assert sorted(os.listdir(tmp_path)) == ["student.stablehlo"]


# ----------------------------------------------------------------------------- train


def _train(args, cwd):
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return subprocess.run([sys.executable, "-m", "asymloc_jax.train",
                           "--config", os.path.join(repo, "experiments", "xfeat.py"), *args],
                          cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": repo})


def test_train_refuses_unknown_keys_and_missing_folders_in_one_line(tmp_path):
    wd = tmp_path / "wd"
    r = _train(["--config.loss.lambda_kdd=1", f"--workdir={wd}"], tmp_path)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "lambda_kdd" in err[0] and 'Did you mean "lambda_kd"' in err[0]
    r = _train([f"--config.data.folder={tmp_path / 'nope'}", f"--workdir={wd}"], tmp_path)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and "nope" in err[0], r.stderr
    assert not wd.exists()  # refused before the workdir is made


def test_metrics_of_replayed_steps_replace_the_earlier_lines(tmp_path):
    from asymloc_jax.train.trainer import MetricWriter

    path = tmp_path / "metrics.jsonl"
    lines = [{"stage": "teacher", "step": s, "loss": 1.0} for s in (10, 20, 30, 40)]
    lines += [{"stage": "student", "step": s, "loss": 2.0} for s in (10, 20, 30)]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"stage": "stu')
    w = MetricWriter(str(tmp_path), "student", resume_step=10)  # checkpoint at 10
    w.write(20, {"loss": 0.5})
    recs = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in recs] == [
        ("teacher", 10), ("teacher", 20), ("teacher", 30), ("teacher", 40),
        ("student", 10), ("student", 20)]
    assert recs[-1]["loss"] == 0.5


# ----------------------------------------------------------------------------- pose


def test_pose_refuses_missing_and_undecodable_images_before_any_pair(tmp_path):
    from asymloc_jax.cli import BadInput
    from asymloc_jax.evaluation import pose

    class Fake:  # an extractor that must never be reached for the refused list
        calls = 0

        def extract(self, img, k):
            Fake.calls += 1
            rng = np.random.default_rng(Fake.calls)
            return {"keypoints": rng.uniform(0, 60, (20, 2)).astype(np.float32),
                    "descriptors": rng.normal(size=(20, 8)).astype(np.float32)}

    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1.0
    cv2.imwrite(str(tmp_path / "a.png"), np.full((48, 64), 100, np.uint8))
    (tmp_path / "bad.png").write_text("not an image")
    pair = lambda n0, n1: {"name0": n0, "name1": n1, "K0": K, "K1": K, "T_0to1": T}  # noqa
    with pytest.raises(BadInput, match="nope.png"):
        pose.evaluate_pairs(Fake(), Fake(), [pair("a.png", "a.png"), pair("a.png", "nope.png")],
                            str(tmp_path), resize=None, progress=False)
    with pytest.raises(BadInput, match="bad.png cannot be decoded"):
        pose.evaluate_pairs(Fake(), Fake(), [pair("a.png", "a.png"), pair("a.png", "bad.png")],
                            str(tmp_path), resize=None, progress=False)
    assert Fake.calls == 0  # both refused before any pair is extracted
    res = pose.evaluate_pairs(Fake(), Fake(), [pair("a.png", "a.png")], str(tmp_path),
                              resize=None, progress=False)
    assert len(res["pairs"]) == 1 and Fake.calls == 2


def test_extract_warns_about_names_an_hloc_pairs_file_cannot_hold(tmp_path):
    from asymloc_jax.deploy import extract, hloc_io

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    cv2.imwrite(str(imgs / "my photo.png"), np.full((64, 64), 90, np.uint8))
    with pytest.warns(UserWarning, match="whitespace.*'my photo.png'"):
        r = extract.run(MODEL, str(imgs), str(tmp_path / "f.h5"), max_keypoints=16,
                        progress=False)
    assert r["written"] == ["my photo.png"]
    assert hloc_io.list_names(str(tmp_path / "f.h5")) == ["my photo.png"]


def _one_image_folder(tmp_path):
    """A folder with one 96x128 noise PNG, and the features path beside it."""
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(imgs / "a.png"), rng.integers(0, 255, (96, 128)).astype(np.uint8))
    return imgs, str(tmp_path / "f.h5")


@pytest.mark.parametrize("flag,bad,message,good,key,recorded", [
    ("--scales", "1,-0.5", "-0.5", "1,0.5", "scales", [1.0, 0.5]),
    ("--rotations", "0,360", "repeated angle", "0,90", "rotations", [0.0, 90.0])])
def test_extract_views_are_checked_recorded_and_a_change_refused(tmp_path, capsys, flag,
                                                                 bad, message, good, key,
                                                                 recorded):
    import h5py

    from asymloc_jax.deploy import extract, hloc_io

    imgs, out = _one_image_folder(tmp_path)
    base = ["--model", MODEL, "--images", str(imgs), "--out", out, "--max-keypoints", "64"]
    rc, err = _run(extract.main, base + [flag, bad], capsys)
    assert rc == 2 and flag in err[0] and message in err[0]
    assert not os.path.exists(out)
    rc, _ = _run(extract.main, base + [flag, good], capsys)
    assert rc == 0
    with h5py.File(out) as f:
        assert json.loads(f.attrs[hloc_io.SETTINGS_ATTR])[key] == recorded
    rc, err = _run(extract.main, base, capsys)  # one view now: refused, the file kept
    assert rc == 2 and f"'{key}': {recorded}" in err[0]


def test_extract_merge_and_subpixel_options_are_checked_and_recorded(tmp_path, capsys):
    import h5py

    from asymloc_jax.deploy import extract, hloc_io

    imgs, out = _one_image_folder(tmp_path)
    base = ["--model", MODEL, "--images", str(imgs), "--out", out, "--scales", "1,0.5"]
    rc, err = _run(extract.main, base + ["--scale-nms", "-2"], capsys)
    assert rc == 2 and "--scale-nms" in err[0] and "-2" in err[0]
    assert not os.path.exists(out)
    rc, _ = _run(extract.main, base + ["--scale-nms", "2", "--scale-budget", "equal",
                                       "--subpixel", "on", "--max-keypoints", "64"], capsys)
    assert rc == 0
    with h5py.File(out) as f:
        rec = json.loads(f.attrs[hloc_io.SETTINGS_ATTR])
    assert (rec["scale_nms"], rec["scale_budget"], rec["subpixel"]) == (2.0, "equal", True)
    rc, err = _run(extract.main, base + ["--max-keypoints", "64"], capsys)  # defaults now
    assert rc == 2 and "'scale_nms': 2.0" in err[0]
