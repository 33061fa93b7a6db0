"""A finished training workdir as a model: its exported student (card + variables)."""

from __future__ import annotations

import json
import os

EXPORT = "export"  # <workdir>/export/student.{json,msgpack}, written by train/trainer.py


def load(path):
    """(card dict, variables) of the student exported in training workdir `path`."""
    d = os.path.join(path, EXPORT)
    card_path = os.path.join(d, "student.json")
    if not os.path.exists(card_path):
        raise FileNotFoundError(
            f"{path} is not a finished training workdir: {card_path} is missing "
            "(training writes it at the end of the student stage)")
    from flax import serialization

    with open(card_path) as f:
        card = json.load(f)
    with open(os.path.join(d, "student.msgpack"), "rb") as f:
        variables = serialization.msgpack_restore(f.read())
    return card, variables
