"""Multi-process training on 127.0.0.1: JAX's runtime with CPU (gloo) collectives, each
process with emulated CPU devices, against one process with the same devices in total.

The optimiser in the runs compared is SGD: two reductions in a different order
(in-process against gloo) differ by float32 rounding, about 1e-7 of a gradient, and
Adam turns that into an lr-sized step on parameters whose gradient is near zero, so
with Adam no two data-parallel layouts agree to 1e-5 even on one machine; SGD keeps the
difference at rounding size, so 1e-5 tests that the same pairs, steps and updates were
applied.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from conftest import FAST_COMPILE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the 0.05M XFeat student: the layouts are compared, not the model (a third less time)
BASE = ["--config",
        os.path.join(ROOT, "experiments", "xfeat.py:smoke,student=xfeat-s50k-lat"),
        "--config.train.steps=3", "--config.eval.num_pairs=0", "--config.opt.name=sgd",
        "--config.data.workers=1"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices):
    env = dict(os.environ)
    # the suite's LLVM -O0 (conftest), which also shares its compilation cache: the two
    # layouts' float32 rounding then differs by at most 1e-7 after three steps, as at -O2
    # (measured 2026-12-18)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices} {FAST_COMPILE}"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("JAX_PLATFORMS", None)
    return env


def _launch(workdir, processes, devices, *extra, timeout=600):
    """Runs `python -m asymloc_jax.train` as `processes` processes of `devices` emulated
    CPU devices each; returns [(returncode, output)] in process order. When one process
    has failed, the others get 60 s to end too and are then sent SIGABRT, so the faulthandler
    (PYTHONFAULTHANDLER) prints where each of them is stuck."""
    args = [sys.executable, "-m", "asymloc_jax.train", *BASE, "--workdir", str(workdir),
            *extra]
    if processes > 1:
        args += [f"--config.dist.coordinator=127.0.0.1:{_free_port()}",
                 f"--config.dist.num_processes={processes}", "--config.dist.timeout_s=120"]
    env = dict(_env(devices), PYTHONFAULTHANDLER="1")
    logs = [tempfile.TemporaryFile("w+") for _ in range(processes)]
    procs = [subprocess.Popen(args + ([f"--config.dist.process_id={i}"]
                                      if processes > 1 else []),
                              env=env, cwd=ROOT, stdout=logs[i], stderr=subprocess.STDOUT,
                              text=True)
             for i in range(processes)]
    start, failed_at = time.monotonic(), None
    while any(p.poll() is None for p in procs):
        now = time.monotonic()
        if failed_at is None and any(p.returncode not in (None, 0) for p in procs):
            failed_at = now
        if now - start > timeout or (failed_at is not None and now - failed_at > 60):
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGABRT)
            for p in procs:
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            break
        time.sleep(0.2)
    out = []
    for p, f in zip(procs, logs):
        f.seek(0)
        out.append((p.returncode, f.read()))
        f.close()
    return out


def _ok(results):
    """Every process exited 0; else the tail of every process's output."""
    if any(rc != 0 for rc, _ in results):
        pytest.fail("\n".join(f"--- process {i}: exit {rc}\n{text[-2500:]}"
                               for i, (rc, text) in enumerate(results)), pytrace=False)


def _params(workdir):
    from flax import serialization

    with open(os.path.join(workdir, "export", "student.msgpack"), "rb") as f:
        return serialization.msgpack_restore(f.read())


def _losses(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [r for r in map(json.loads, f) if "loss" in r]


def _assert_close(a, b, tol=1e-5):
    """Every leaf within tol, absolute and relative. Measured 2026-12-18: at most 2.1e-7
    (BatchNorm variances) between the two layouts after three SGD steps (1e-7 with the
    0.05M student at -O0); it was 1.5e-5
    while the pairs' homographies went through batched LAPACK calls, whose rounding
    depends on how the batch is split (geometry.inv3 replaced them). A wrong or
    repeated slice of the global batch moves weights by about 1e-3."""
    import jax

    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for (path, x), y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=tol, atol=tol,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """The reference: one process with four emulated devices, uninterrupted."""
    wd = tmp_path_factory.mktemp("one_process")
    _ok(_launch(wd, 1, 4))
    return wd


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """The same run as two processes with two emulated devices each."""
    wd = tmp_path_factory.mktemp("two_processes")
    res = _launch(wd, 2, 2)
    _ok(res)
    return wd, res


def test_two_processes_train_the_same_student_as_one(single, two):
    wd, res = two
    _assert_close(_params(single), _params(wd))
    # one writer: process 0 printed the table and wrote the logs, process 1 nothing
    assert "done; student in" in res[0][1] and "done; student in" not in res[1][1]
    ref, got = _losses(single), _losses(wd)
    assert [r["step"] for r in got] == [1, 2, 3]  # one line a step, not one per process
    for r, g in zip(ref, got):  # the same global batch: the same losses
        assert abs(r["loss"] - g["loss"]) <= 1e-4 * abs(r["loss"])  # measured: 1.5e-5
    # the checkpoint was written cooperatively into the one workdir
    assert sorted(os.listdir(wd / "ckpt")) == ["1", "2", "3"]


def test_a_two_process_run_stopped_after_a_checkpoint_resumes_with_one_process(
        single, two, tmp_path):
    """The two-process run as if it had stopped right after its step-2 checkpoint (a
    crash: later checkpoints and the export gone), finished by ONE process with four
    devices: the same student as the uninterrupted runs."""
    src, _ = two
    wd = tmp_path / "stopped"
    shutil.copytree(src, wd)
    shutil.rmtree(wd / "ckpt" / "3")
    shutil.rmtree(wd / "export")
    (rc, text), = _launch(wd, 1, 4)
    assert rc == 0, text[-3000:]
    assert "resumed student at step 2" in text
    _assert_close(_params(single), _params(wd))
    assert [r["step"] for r in _losses(wd)] == [1, 2, 3]  # step 3 logged once


@pytest.mark.parametrize("what", ["config", "devices"])
def test_disagreeing_processes_stop_with_an_error(tmp_path, what):
    port = _free_port()
    base = [sys.executable, "-m", "asymloc_jax.train", *BASE, "--workdir",
            str(tmp_path / "w"), f"--config.dist.coordinator=127.0.0.1:{port}",
            "--config.dist.num_processes=2", "--config.dist.timeout_s=60"]
    procs = []
    for i in range(2):
        extra = ["--config.loss.lambda_kd=1"] if what == "config" and i == 1 else []
        devices = 2 if what == "devices" and i == 1 else 1
        procs.append(subprocess.Popen(base + [f"--config.dist.process_id={i}"] + extra,
                                      env=_env(devices), cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    outs = [p.communicate(timeout=120)[0] for p in procs]
    expect = ("process 1 runs a different config than process 0" if what == "config"
              else "process 1 has 2 local devices, process 0 has 1")
    for p, text in zip(procs, outs):
        assert p.returncode == 2, text[-2000:]
        assert expect in text, text[-2000:]
    assert not os.path.exists(tmp_path / "w" / "ckpt")


def test_a_coordinator_that_never_answers_is_an_error_not_a_hang(tmp_path):
    args = [sys.executable, "-m", "asymloc_jax.train", *BASE, "--workdir",
            str(tmp_path / "w"), f"--config.dist.coordinator=127.0.0.1:{_free_port()}",
            "--config.dist.num_processes=2", "--config.dist.process_id=1",
            "--config.dist.timeout_s=3"]
    p = subprocess.run(args, env=_env(1), cwd=ROOT, capture_output=True, text=True,
                       timeout=90)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "not every process reached the coordinator 127.0.0.1:" in p.stderr
    assert "dist.timeout_s=3 s" in p.stderr


@pytest.mark.parametrize("flags, message", [
    (["--config.dist.num_processes=2"], "is not HOST:PORT"),
    (["--config.dist.num_processes=2", "--config.dist.coordinator=h:1",
      "--config.dist.process_id=2"], "dist.process_id 2 is outside 0..1"),
    (["--config.dist.auto=True", "--config.dist.num_processes=2"], "dist.auto=True"),
])
def test_bad_dist_settings_are_refused_naming_the_key(flags, message):
    from asymloc_jax.train import config_lib, distributed

    cfg, _ = config_lib.load_config(os.path.join(ROOT, "experiments", "xfeat.py:smoke"),
                                    flags)
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        distributed.check_config(cfg.dist)
