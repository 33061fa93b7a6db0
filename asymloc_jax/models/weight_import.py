"""Import official SiLK (.ckpt) and SuperPoint (.pth) weights into the presets, torch-free.

SiLK (PyTorch Lightning checkpoint, docs/silk.md 1.5): keys under `state_dict`, prefixed
`_mods.model.`; backbone conv `backbone._backbone.layers.<b>.<c>.0`, its BN `.2`; heads
`backbone._heads._mods.logits._detH1/_detH2` and `..._mods.raw_descriptors._desH1/_desH2`.
SuperPoint (Magic Leap `superpoint_v1.pth`): `conv1a..conv4b`, `convPa/Pb`, `convDa/Db`.
Conv weights OIHW -> HWIO; BN weight/bias/running stats -> scale/bias/mean/var.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from asymloc_jax.models import presets
from asymloc_jax.models import torch_weights


def _conv(sd, key):
    out = {"kernel": np.transpose(sd[f"{key}.weight"], (2, 3, 1, 0))}
    if f"{key}.bias" in sd:
        out["bias"] = sd[f"{key}.bias"]
    return out


def _bn(sd, key):
    return ({"scale": sd[f"{key}.weight"], "bias": sd[f"{key}.bias"]},
            {"mean": sd[f"{key}.running_mean"], "var": sd[f"{key}.running_var"]})


def _strip(sd, prefix):
    if "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    return {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in sd.items()}


def silk_variables(sd, net):
    sd = _strip(sd, "_mods.model.")
    params, stats = {}, {}
    for b in range(len(net.channels)):
        for c in range(net.convs_per_block):
            base = f"backbone._backbone.layers.{b}.{c}"
            params[f"b{b}_{c}_conv"] = _conv(sd, f"{base}.0")
            params[f"b{b}_{c}_bn"], stats[f"b{b}_{c}_bn"] = _bn(sd, f"{base}.2")
    heads = "backbone._heads._mods"
    for ours, theirs in (("det", f"{heads}.logits._detH"),
                         ("desc", f"{heads}.raw_descriptors._desH")):
        params[f"{ours}1_conv"] = _conv(sd, f"{theirs}1.0")
        params[f"{ours}1_bn"], stats[f"{ours}1_bn"] = _bn(sd, f"{theirs}1.2")
        params[f"{ours}2_conv"] = _conv(sd, f"{theirs}2.0")
        params[f"{ours}2_bn"], stats[f"{ours}2_bn"] = _bn(sd, f"{theirs}2.1")
    return {"params": params, "batch_stats": stats}


def superpoint_variables(sd, net):
    params = {}
    for n in [f"conv{i}{s}" for i in "1234" for s in "ab"] + ["convPa", "convPb", "convDa",
                                                               "convDb"]:
        params[n] = _conv(sd, n)
    return {"params": params}


def load(preset, path):
    """Reads `path` and returns Flax variables for `preset` (shapes checked)."""
    net, fam = presets.build(preset)
    sd = torch_weights.load_state_dict(path)
    try:
        if fam.name == "silk":
            v = silk_variables(sd, net)
        elif fam.name == "superpoint":
            v = superpoint_variables(sd, net)
        else:
            from asymloc_jax.nets.xfeat import variables_from_state_dict

            return variables_from_state_dict(sd, net)
    except KeyError as e:
        raise ValueError(f"{path}: missing key {e} for a {fam.name} checkpoint") from e
    ref = presets.init_variables(preset)
    v = {c: v[c] for c in ref}
    import jax

    ref_shapes = jax.tree.map(lambda a: a.shape, ref)
    got_shapes = jax.tree.map(lambda a: tuple(np.shape(a)), v)
    if ref_shapes != got_shapes:
        raise ValueError(f"{path}: weight shapes do not fit preset {preset!r}")
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), v)
