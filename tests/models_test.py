import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from asymloc_jax.models import presets
from asymloc_jax.nets import native
from asymloc_jax.nets.layers import count_macs


def test_teacher_parameter_counts():
    assert presets.stats("silk")["params"] == 942_147
    assert presets.stats("xfeat")["params"] == 657_910
    assert presets.stats("superpoint")["params"] == 1_300_865


def test_silk_teacher_gmacs_near_paper():
    assert presets.stats("silk")["gmacs_224"] == pytest.approx(47.3, rel=0.02)
    assert presets.stats("xfeat")["gmacs_480x640"] == pytest.approx(1.311, rel=1e-3)


@pytest.mark.parametrize("name", [n for n, p in presets.PRESETS.items() if p.role == "student"])
def test_student_size_within_5_percent_and_teacher_dim(name):
    p = presets.get_preset(name)
    target = float(name.split("-s")[1].split("k")[0]) * 1e3
    assert presets.stats(name)["params"] == pytest.approx(target, rel=0.05)
    net, _ = presets.build(name)
    tnet, _ = presets.build(p.teacher)
    assert net.desc_dim == tnet.desc_dim


@pytest.mark.parametrize("name,shape", [("silk-s40k", (1, 48, 56, 1)),
                                        ("superpoint-s60k", (1, 64, 72, 1)),
                                        ("xfeat", (1, 256, 256, 1)),
                                        ("xfeat-s170k-s2d", (1, 256, 256, 1))])
def test_analytic_macs_agree_with_xla_cost_analysis(name, shape):
    net, _ = presets.build(name)
    # XLA's own convolutions: its cost analysis does not see into the CPU kernel's
    # custom calls (nets/native.py)
    net = native.without_kernel(net)
    v = presets.init_variables(name)
    macs = count_macs(net, v, shape)
    cost = jax.jit(net.apply).lower(v, jnp.zeros(shape)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    ratio = cost["flops"] / (2 * macs)
    # XLA also counts BN / ReLU / softmax flops, and skips taps on padding zeros.
    assert 0.95 < ratio < 1.35, ratio


def test_models_cli_json():
    out = subprocess.run([sys.executable, "-m", "asymloc_jax.models", "--json"],
                         capture_output=True, text=True, check=True).stdout
    rows = json.loads(out)
    assert {r["name"] for r in rows} >= set(presets.PRESETS)
    for r in rows:
        assert {"name", "family", "role", "params", "gmacs_224", "gmacs_480x640",
                "pretrained"} <= set(r)
        assert r["role"] in ("teacher", "student")
    silk = next(r for r in rows if r["name"] == "silk")
    assert silk["pretrained"] is False and silk["params"] == 942_147
