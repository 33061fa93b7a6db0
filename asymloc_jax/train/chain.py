"""Helpers for runs made of several `python -m asymloc_jax.train` processes (the Table-1
chain of experiments/chain_xfeat.py, the learning curves of experiments/curve_xfeat.py):
workdir names, overrides as pairs, every command's config checked before the first
runs, and `extend`.

`extend(src, dst)` starts a longer run from a finished shorter one: the checkpoints and
config of `src` copied to `dst`, so the trainer resumes there at src's step with the
same optimiser state and the same batch stream (a batch is a function of (seed, step)):
the same run as one started for the longer budget.
"""

import json
import os
import shutil


def phase_dir(workdir, total_steps):
    """`runs/x`, 12000 -> `runs/x_12k` (`runs/x_12500` off the thousands)."""
    tag = f"{total_steps // 1000}k" if total_steps % 1000 == 0 else str(total_steps)
    return f"{workdir}_{tag}"


def override_pairs(overrides):
    """['--config.loss.lambda_kd=0', ...] -> {'loss.lambda_kd': '0', ...} (the text as
    given: values are parsed by ml_collections, config_lib.load_config); a malformed item
    or a key given twice is refused."""
    out = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not key.startswith("--config.") or not sep or key == "--config.":
            raise ValueError(f"overrides take --config.KEY=VALUE, got {item!r}")
        key = key[len("--config."):]
        if key in out:
            raise ValueError(f"--config.{key} given twice ({out[key]!r} and {value!r})")
        out[key] = value
    return out


def check_keys(cmds):
    """Builds each command's config as the trainer will (config_lib.load_config), so an
    unknown key or a value of the wrong type fails before the first command runs."""
    from asymloc_jax.train import config_lib

    for cmd in cmds:
        config_lib.load_config(cmd[cmd.index("--config") + 1],
                               [a for a in cmd if a.startswith("--config.")])


def extend(src, dst):
    """Copies the workdir `src` (its ckpt/ and config.json) to `dst` through a temporary
    folder renamed when complete; a `dst` that exists is left as it is (a resumed
    curve). Returns True when it copied."""
    if os.path.exists(dst):
        return False
    if not os.path.isdir(os.path.join(src, "ckpt")):
        raise ValueError(f"{src} holds no checkpoints to extend")
    tmp = f"{dst}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    shutil.copytree(os.path.join(src, "ckpt"), os.path.join(tmp, "ckpt"))
    for name in ("config.json", "config_changes.jsonl"):
        if os.path.exists(os.path.join(src, name)):
            shutil.copy2(os.path.join(src, name), os.path.join(tmp, name))
    os.replace(tmp, dst)
    return True


def earlier_first_phase(workdir, first, base=12000):
    """The phase-1 workdir of the largest multiple below `first` that holds checkpoints
    (`<workdir>_<12k>k` ...), or None: where the first planned multiple can extend from."""
    for k in range(first - 1, 0, -1):
        d = phase_dir(workdir, k * base)
        if os.path.isdir(os.path.join(d, "ckpt")):
            return d
    return None


def _same(recorded, given):
    """A recorded config value against a command-line string (numbers by value)."""
    if str(recorded) == given:
        return True
    try:
        return float(recorded) == float(given)
    except (TypeError, ValueError):
        return False


def check_source(src, method, student, seed, sets):
    """Refuses to extend the workdir `src` unless its config.json was trained with this
    run's method, student preset, seed and every override ({key: text}): an extension
    continues that run, so another recipe's checkpoints would give a point of neither
    curve."""
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"{src} has no config.json: cannot tell what its checkpoints "
                         "were trained with (use --from-scratch)")
    with open(path) as f:
        cfg = json.load(f)

    def get(key):
        node = cfg
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                return "<unset>"
            node = node[part]
        return node

    want = {"loss.method": method, "student.preset": student, "seed": str(seed), **sets}
    bad = [f"{k}: {get(k)!r} there, {v!r} here" for k, v in want.items()
           if not _same(get(k), v)]
    if bad:
        raise ValueError(f"{src} was trained with another recipe, so extending it would "
                         f"not be this curve's run ({'; '.join(bad)}); use --from-scratch "
                         "or another --workdir")


def check_schedule(sets):
    """Refuses overrides whose learning rate decays over each run's own steps
    (opt.schedule cosine / linear with opt.decay_steps 0): a first phase extended from
    multiple to multiple would then not be the run trained for the longer budget."""
    kind = sets.get("opt.schedule", "constant")
    if kind != "constant" and int(sets.get("opt.decay_steps", "0")) == 0:
        raise ValueError(
            f"opt.schedule={kind} decays over each run's own steps, so an extended first "
            "phase would not be the run trained for the longer budget; set "
            "opt.decay_steps (e.g. the largest multiple's phase-1 steps) or keep "
            "opt.schedule=constant")
