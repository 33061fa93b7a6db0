"""The Table-1 chain as trainer commands (experiments/chain_xfeat.py and
experiments/curve_xfeat.py run them): a 0.17M XFeat-family student distilled from the
frozen XFeat teacher for 12,000 steps at 128x128 (batch 4), then 2,000 more at 256x256
(batch 2, 1,024 positions) from the first phase's student; each phase one `python -m
asymloc_jax.train` process into its own workdir (`<workdir>_12k`, `<workdir>_14k`:
the names follow the cumulative steps), so a rerun resumes from its checkpoints.

`extend(src, dst)` starts a longer first phase from a finished shorter one: the
checkpoints and config of `src` copied to `dst`, so the trainer resumes there at
src's step with the same optimiser state and the same batch stream (a batch is a
function of (seed, step)): the same run as one started for the longer budget.
"""

import os
import shutil
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_PHOTOS = os.path.join(os.path.dirname(ROOT), "shared", "data", "photos")
CONFIG = os.path.relpath(os.path.join(ROOT, "experiments", "xfeat.py"))
# every phase: no validation while training; AsymLoc's: the shipped recipe's descriptor
# threshold (the other methods have no such setting, so it is not passed to them)
COMMON = {"train.eval_every": "0", "eval.num_pairs": "0"}
ASYMLOC = {"loss.tau_desc": "0.0"}
# the second phase only: larger crops, smaller batches
PHASE2 = {"data.crop": "256,256", "data.batch_size": "2", "loss.num_positions": "1024"}


def phase_dir(workdir, total_steps):
    """`runs/x`, 12000 -> `runs/x_12k` (`runs/x_12500` off the thousands)."""
    tag = f"{total_steps // 1000}k" if total_steps % 1000 == 0 else str(total_steps)
    return f"{workdir}_{tag}"


def parse_sets(items):
    """['loss.lambda_kd=0', ...] -> {'loss.lambda_kd': '0', ...}; a malformed item or a
    key given twice is refused."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        if key in out:
            raise ValueError(f"--set gives {key} twice ({out[key]!r} and {value!r})")
        out[key] = value
    return out


def commands(workdir, method="asymloc", student="xfeat-s170k", seed=0, steps=(12000, 2000),
             photos=DEFAULT_PHOTOS, split="train", sets=None, python=sys.executable):
    """The chain's two `asymloc_jax.train` argument lists, phase 1 then phase 2."""
    if len(steps) != 2 or any(int(s) <= 0 for s in steps):
        raise ValueError(f"--steps takes two positive step counts, got {steps}")
    s1, s2 = (int(s) for s in steps)
    d1, d2 = phase_dir(workdir, s1), phase_dir(workdir, s1 + s2)
    corpus = {"data.folder": photos, "data.list": os.path.join(photos, "MANIFEST.tsv"),
              "data.split": split, "seed": str(seed)}
    sets = dict(sets or {})
    cmds = []
    for n, wd, extra in ((s1, d1, {}), (s2, d2, {"student.init": d1, **PHASE2})):
        own = ASYMLOC if method == "asymloc" else {}
        keys = {**corpus, **own, **COMMON, **extra, **sets}
        spec = f"{CONFIG}:steps={n},method={method},student={student}"
        cmd = [python, "-m", "asymloc_jax.train", "--config", spec, "--workdir", wd]
        cmd += [f"--config.{k}={v}" for k, v in keys.items()]
        cmds.append(cmd)
    return cmds


def check_keys(cmds):
    """Builds each phase's config as the trainer will, so an unknown key or a value of the
    wrong type fails before phase 1 starts (not after it, for a phase-2 key)."""
    from asymloc_jax.train import config_lib

    for cmd in cmds:
        cfg, _ = config_lib.load_config(cmd[cmd.index("--config") + 1])
        for arg in cmd:
            if arg.startswith("--config."):
                key, _, value = arg[len("--config."):].partition("=")
                config_lib.set_override(cfg, key, value)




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
