"""Trained students shipped as package data (asymloc_jax/models/weights/<name>.{msgpack,json}).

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


PATH_KEYS = ("init", "folder", "list", "checkpoint", "workdir")


def _run_name(path):
    """'/any/where/runs/w14k/method=csd' -> 'runs/w14k/method=csd' (from a `runs` folder on);
    any other absolute path -> its last component."""
    parts = os.path.normpath(path).split(os.sep)
    if "runs" in parts:
        return "/".join(parts[len(parts) - 1 - parts[::-1].index("runs"):])
    return parts[-1]


def portable_card(card):
    """The card with every path of the machine that trained it reduced to a name: an
    absolute value of a path key (student.init, data.folder, data.list,
    teacher.checkpoint, ...) becomes the run's name (from a `runs` folder on) or the
    file's name. The
    data themselves are identified by the card's file-set hashes, not by paths."""
    if isinstance(card, dict):
        return {k: (_run_name(v) if k in PATH_KEYS and isinstance(v, str) and os.path.isabs(v)
                    else portable_card(v)) for k, v in card.items()}
    if isinstance(card, list):
        return [portable_card(v) for v in card]
    return card


def save(name, variables, card_dict, directory=None):
    """Writes a shipped model or a workdir export (atomically: temp file + rename)."""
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
    from asymloc_jax.models import presets

    rows = []
    for n in names():
        c = card(n)
        s = presets.stats(c["preset"])
        rows.append({"name": n, "family": presets.get_preset(c["preset"]).family,
                     "role": "student", "params": s["params"],
                     "gmacs_224": round(s["gmacs_224"], 4),
                     "gmacs_480x640": round(s["gmacs_480x640"], 4), "pretrained": True,
                     "teacher": c.get("teacher", ""), "note": c.get("note", "")})
    return rows


def training_chain(run_card):
    """[{steps, method, config}] of the runs a student came from, first run first:
    follows config.student.init back through the workdirs that still exist; a shipped
    model met on the way contributes the chain its card recorded, so a student
    fine-tuned from a shipped one records the whole recipe."""
    chain, seen, c = [], set(), run_card
    while c is not None:
        cfg = c.get("config", {})
        chain.append({"steps": c.get("steps"), "method": c.get("method"), "config": cfg,
                      **({"config_changes": c["config_changes"]}
                         if c.get("config_changes") else {})})
        src = cfg.get("student", {}).get("init", "")
        c = None
        if src and src not in seen:
            seen.add(src)
            path = os.path.join(src, "export", "student.json")
            if os.path.exists(path):
                with open(path) as f:
                    c = json.load(f)
            elif has_weights(src):
                c = card(src)
                if c.get("training_chain"):  # a shipped student recorded its own chain
                    chain.extend(c["training_chain"][::-1])
                    c = None
    return chain[::-1]


def ship_workdir(workdir, name, note="", extra=None, directory=None):
    """Copies a finished training workdir's student into the shipped models."""
    from asymloc_jax.models import workdir as workdir_lib

    card, variables = workdir_lib.load(workdir)
    card = {**card, "name": name, "note": note, **(extra or {})}
    card["training_chain"] = training_chain(card)
    card["total_steps"] = sum(int(r["steps"] or 0) for r in card["training_chain"])
    save(name, variables, portable_card(card), directory)  # chain resolved, then no paths
    return card


def validation_summary(result, label, digits=4):
    """An `evaluate compare` result (its OUT.json) -> the card's "validation" block:
    the protocol and, per group, tt and `label`'s st / ss metrics (no per-pair
    records), floats rounded to `digits`."""
    def metrics(m):
        return {k: round(v, digits) if isinstance(v, float) else v for k, v in m.items()}
    try:
        if label not in result["models"]:
            raise ValueError(f"label {label!r} is not in the result "
                             f"({sorted(result['models'])})")
        return {"bench": result["bench"], "protocol": result["protocol"], "groups": {
            g: {"tt": metrics(by["teacher"]["tt"]),
                **{p: metrics(m) for p, m in by[label].items()}}
            for g, by in result["summary"].items()}}
    except (AttributeError, TypeError, KeyError) as e:
        raise ValueError(f"not an `evaluate compare` result: {e!r}") from None


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.models.shipped",
                                 description="List shipped models, or ship a workdir.")
    ap.add_argument("--from", dest="workdir", default=None)
    ap.add_argument("--name", default=None)
    ap.add_argument("--note", default="")
    ap.add_argument("--evaluation", default=None,
                    help="JSON file with evaluation results to record in the card")
    ap.add_argument("--validation", nargs=2, default=None, metavar=("JSON", "LABEL"),
                    help="record LABEL's metrics of an `evaluate compare` OUT.json "
                         "(without per-pair records) as the card's validation block")
    a = ap.parse_args(argv)
    if a.workdir:
        if not a.name:
            ap.error("--from needs --name")
        extra = {}
        if a.evaluation:
            with open(a.evaluation) as f:
                extra["evaluation"] = json.load(f)
        if a.validation is not None:
            path, label = a.validation
            if not os.path.exists(path):
                ap.error(f"--validation: {path} does not exist (write it with "
                         "`evaluate compare --out`)")
            with open(path) as f:
                try:
                    extra["validation"] = validation_summary(json.load(f), label)
                except (ValueError, json.JSONDecodeError) as e:
                    ap.error(f"--validation {path}: {e}")
        ship_workdir(a.workdir, a.name, a.note, extra or None)
        print(f"shipped {a.name} -> {WEIGHTS_DIR}")
    for n in names():
        c = card(n)
        print(f"{n}: preset {c['preset']}, teacher {c.get('teacher')}, "
              f"method {c.get('method')}, steps {c.get('total_steps', c.get('steps'))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
