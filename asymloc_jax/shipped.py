"""Trained students shipped as package data (asymloc_jax/weights/<name>.{msgpack,json}).

Each shipped model is a Flax msgpack of its variables plus a JSON card with the preset it
instantiates, the teacher it was trained against, its training config and the metrics it
reached. `load_extractor(name)` finds them here; `python -m asymloc_jax.models` lists them.
"""

from __future__ import annotations

import json
import os

WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")


def names():
    if not os.path.isdir(WEIGHTS_DIR):
        return []
    return sorted(f[:-5] for f in os.listdir(WEIGHTS_DIR)
                  if f.endswith(".json") and os.path.exists(
                      os.path.join(WEIGHTS_DIR, f[:-5] + ".msgpack")))


def has_weights(name):
    return name in names()


def card(name):
    with open(os.path.join(WEIGHTS_DIR, name + ".json")) as f:
        return json.load(f)


def load_variables(name):
    from flax import serialization

    with open(os.path.join(WEIGHTS_DIR, name + ".msgpack"), "rb") as f:
        return serialization.msgpack_restore(f.read())


def save(name, variables, card_dict, directory=None):
    """Writes a shipped model (atomically: temp file + rename)."""
    from flax import serialization
    import jax

    directory = directory or WEIGHTS_DIR
    os.makedirs(directory, exist_ok=True)
    blob = serialization.msgpack_serialize(jax.device_get(variables))
    for ext, data, mode in ((".msgpack", blob, "wb"),
                            (".json", json.dumps(card_dict, indent=1), "w")):
        tmp = os.path.join(directory, f".{name}{ext}.tmp")
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, os.path.join(directory, name + ext))


def table_rows():
    from asymloc_jax import models

    rows = []
    for n in names():
        c = card(n)
        s = models.stats(c["preset"])
        rows.append({"name": n, "family": models.get_preset(c["preset"]).family,
                     "role": "student", "params": s["params"],
                     "gmacs_224": round(s["gmacs_224"], 4),
                     "gmacs_480x640": round(s["gmacs_480x640"], 4), "pretrained": True,
                     "teacher": c.get("teacher", ""), "note": c.get("note", "")})
    return rows
