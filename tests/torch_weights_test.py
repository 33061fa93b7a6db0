import pickle
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax.models import extractor as api
from asymloc_jax.models import presets
from asymloc_jax.models import torch_weights


def test_round_trip_keeps_dtypes_shapes_and_scalars(tmp_path):
    sd = {"a": np.arange(12, dtype=np.float32).reshape(3, 4),
          "b": np.array(7, np.int64), "c": np.ones((2, 1, 3, 3), np.float64)}
    p = tmp_path / "w.pt"
    torch_weights.save_state_dict(p, sd)
    out = torch_weights.load_state_dict(p)
    for k, v in sd.items():
        assert out[k].dtype == v.dtype and out[k].shape == v.shape
        np.testing.assert_array_equal(out[k], v)


def test_refuses_arbitrary_globals(tmp_path):
    p = tmp_path / "evil.pt"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps({"x": print}))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        torch_weights.load_state_dict(p)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable torch zip"):
        torch_weights.load_state_dict(bad)


def _silk_state_dict(variables, prefix="_mods.model."):
    """Write our variables under the official SiLK key names (the mapping in reverse)."""
    p, s = variables["params"], variables["batch_stats"]
    sd = {}

    def conv(key, ours):
        sd[f"{key}.weight"] = np.transpose(np.asarray(ours["kernel"]), (3, 2, 0, 1))
        sd[f"{key}.bias"] = np.asarray(ours["bias"])

    def bn(key, ours, stats):
        sd[f"{key}.weight"] = np.asarray(ours["scale"])
        sd[f"{key}.bias"] = np.asarray(ours["bias"])
        sd[f"{key}.running_mean"] = np.asarray(stats["mean"])
        sd[f"{key}.running_var"] = np.asarray(stats["var"])
        sd[f"{key}.num_batches_tracked"] = np.array(5, np.int64)

    net, _ = presets.build("silk")
    for b in range(len(net.channels)):
        for c in range(net.convs_per_block):
            base = f"backbone._backbone.layers.{b}.{c}"
            conv(f"{base}.0", p[f"b{b}_{c}_conv"])
            bn(f"{base}.2", p[f"b{b}_{c}_bn"], s[f"b{b}_{c}_bn"])
    for ours, theirs in (("det", "backbone._heads._mods.logits._detH"),
                         ("desc", "backbone._heads._mods.raw_descriptors._desH")):
        conv(f"{theirs}1.0", p[f"{ours}1_conv"])
        bn(f"{theirs}1.2", p[f"{ours}1_bn"], s[f"{ours}1_bn"])
        conv(f"{theirs}2.0", p[f"{ours}2_conv"])
        bn(f"{theirs}2.1", p[f"{ours}2_bn"], s[f"{ours}2_bn"])
    sd["descriptor_scale_factor"] = np.array(1.41, np.float32)
    return {"state_dict": {prefix + k: v for k, v in sd.items()}, "epoch": np.array(3)}


def test_silk_checkpoint_import_reproduces_outputs(tmp_path):
    v = presets.init_variables("silk", seed=3)
    v = jax.tree.map(lambda a: a + 0.01 * jax.random.normal(jax.random.key(1), a.shape), v)
    p = tmp_path / "pvgg-4.ckpt"
    torch_weights.save_state_dict(p, _silk_state_dict(v))
    ext = api.load_extractor("silk", weights=str(p))
    net, _ = presets.build("silk")
    x = jax.random.uniform(jax.random.key(2), (1, 40, 44, 1))
    a, b = net.apply(v, x), net.apply(ext.variables, x)
    np.testing.assert_allclose(a["logits"], b["logits"], atol=1e-5)
    np.testing.assert_allclose(a["descriptors"], b["descriptors"], atol=1e-5)


def test_superpoint_pth_import(tmp_path):
    v = presets.init_variables("superpoint", seed=4)
    sd = {}
    for k, d in v["params"].items():
        sd[f"{k}.weight"] = np.transpose(np.asarray(d["kernel"]), (3, 2, 0, 1))
        sd[f"{k}.bias"] = np.asarray(d["bias"])
    p = tmp_path / "superpoint_v1.pth"
    torch_weights.save_state_dict(p, sd)
    ext = api.load_extractor("superpoint", weights=str(p))
    net, _ = presets.build("superpoint")
    x = jnp.ones((1, 32, 32, 1)) * 0.3
    np.testing.assert_allclose(net.apply(v, x)["cell_logits"],
                               net.apply(ext.variables, x)["cell_logits"], atol=1e-5)
    del sd["convDb.weight"]
    torch_weights.save_state_dict(p, sd)
    with pytest.raises(ValueError, match="missing key"):
        api.load_extractor("superpoint", weights=str(p))
