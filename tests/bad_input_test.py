"""The CLIs' bad-input contract (issue: bad input never costs finished work): one line on
stderr naming the problem, exit code 2, checked before any model loads; outputs written
through a temporary file so an existing one survives a failure."""

import json
import os

import cv2
import numpy as np
import pytest

from asymloc_jax import cli, outputs
from asymloc_jax.evaluation import cli as evaluate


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
    err = capsys.readouterr().err.strip().splitlines()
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
