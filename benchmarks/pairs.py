"""Pairs made on the host (before) against pairs made on the device (now), same run.

    python -m benchmarks.pairs [--before 93252d2^] [--batches 12]

Before: the data module of git revision --before (the host path: crop, H through a JAX
call, cv2 warps, NumPy photometric augmentation in threads; loaded from git, not kept in
the package), feeding the train step ready pairs. Now: data.make_crops (decode and
crop, uint8) and the step making the pairs on the device (asymloc_jax/pairs.py). At the
Table-1 settings (xfeat -> xfeat-s170k, 128x128 batch 4 and 256x256 batch 8):

    host ms/pair     one thread making batches (the photos decoded once, cached)
    loader pairs/s   data.Prefetcher with ONE worker thread
    step pairs/s     the jitted step, steady state (compiled first), the two variants
                     timed in alternating rounds
"""

import argparse
import importlib.util
import os
import subprocess
import tempfile
import time

import jax

from asymloc_jax import data
from asymloc_jax.models import presets
from asymloc_jax.models import xfeat
from asymloc_jax.train import config_lib, sharding
from asymloc_jax.train import train_step as ts
from benchmarks.common import header

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def old_data(rev):
    """The data module as it was at git revision `rev`."""
    src = subprocess.run(["git", "show", f"{rev}:asymloc_jax/data.py"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "data_before.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("data_before", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def per_pair_ms(fn, batches, bs):
    fn(0)  # warm: decode cache, the H sampler's compile
    t = time.perf_counter()
    for s in range(1, batches + 1):
        fn(s)
    return 1e3 * (time.perf_counter() - t) / (batches * bs)


def loader_rate(make, batches, bs):
    import concurrent.futures as cf

    with cf.ThreadPoolExecutor(max_workers=1) as pool:  # one decode worker
        t = time.perf_counter()
        list(pool.map(make, range(batches)))
    return batches * bs / (time.perf_counter() - t)


def case(before, crop, bs, batches):
    cfg, _ = config_lib.load_config(os.path.join(ROOT, "experiments", "xfeat.py"))
    with cfg.unlocked():
        cfg.data.crop, cfg.data.batch_size = crop, bs
    src = data.ImageSource(None, "train")
    old_src = before.ImageSource(None, "train")
    old = lambda s: before.make_batch(old_src, 0, s, bs, cfg.data)  # noqa: E731
    new = lambda s: data.make_crops(src, 0, s, bs, crop)  # noqa: E731
    host = (per_pair_ms(old, batches, bs), per_pair_ms(new, batches, bs))
    loader = (loader_rate(old, batches, bs), loader_rate(new, batches, bs))
    net, fam = presets.build("xfeat-s170k")
    tnet, _ = presets.build("xfeat")
    tx = ts.make_optimizer(cfg.opt)
    mesh = sharding.make_mesh()
    tv = sharding.replicate(xfeat.pretrained_variables(), mesh)
    steps = {}
    for name, dcfg, make in (("before", None, old), ("now", cfg.data, new)):
        fn, _ = ts.jit_train_step(student_net=net, teacher_net=tnet, family=fam, tx=tx,
                                  loss_cfg=cfg.loss, mesh=mesh, data_cfg=dcfg)
        state = sharding.replicate(ts.create_train_state(
            presets.init_variables("xfeat-s170k"), tx, 0), mesh)
        bl = [sharding.shard_batch(make(s), mesh) for s in range(batches)]
        for b in bl[:2]:
            state, m = fn(state, tv, b)
        jax.block_until_ready(m)
        steps[name] = (fn, state, bl)
    rates = {"before": [], "now": []}
    for _ in range(3):  # alternating rounds
        for name in ("before", "now"):
            fn, state, bl = steps[name]
            t = time.perf_counter()
            for b in bl:
                state, m = fn(state, tv, b)
            jax.block_until_ready(m)
            steps[name] = (fn, state, bl)
            rates[name].append(len(bl) * bs / (time.perf_counter() - t))
    step = tuple(sorted(rates[n])[1] for n in ("before", "now"))  # the median round
    return host, loader, step


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", default="93252d2^")
    ap.add_argument("--batches", type=int, default=12)
    a = ap.parse_args()
    before = old_data(a.before)
    print(header())
    print(f"before = data.py at {a.before}; one decode worker; median of 3 step rounds")
    print("| case | host ms/pair before / now (ratio) | loader pairs/s before / now | "
          "step pairs/s before / now (ratio) | loader / step now |")
    print("|---|---|---|---|---|")
    for crop, bs in (((128, 128), 4), ((256, 256), 8)):
        host, loader, step = case(before, crop, bs, a.batches)
        print(f"| {crop[0]}^2 batch {bs} | {host[0]:.2f} / {host[1]:.3f} "
              f"({host[0] / host[1]:.0f}x) | {loader[0]:.0f} / {loader[1]:.0f} | "
              f"{step[0]:.2f} / {step[1]:.2f} ({step[1] / step[0]:.2f}) | "
              f"{loader[1] / step[1]:.0f}x |", flush=True)


if __name__ == "__main__":
    main()
