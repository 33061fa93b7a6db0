"""Training throughput (pairs/s) and peak memory of the jitted train step, and the input
pipeline's pairs/s (it must be at least 3x what the step consumes).

    python benchmarks/train_step.py        # (a) xfeat -> xfeat-s170k, 128x128, batch 4
                                           #     (the Table-1 chain's first phase)
                                           # (b) the same at 256x256, batch 8
                                           # (c) silk -> silk-s130k, 164x164 crops, batch 1
"""

import os
import subprocess
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from asymloc_jax import data  # noqa: E402
from asymloc_jax.train import config_lib  # noqa: E402
from asymloc_jax.models import presets as models  # noqa: E402
from asymloc_jax.train import sharding  # noqa: E402
from asymloc_jax.train import train_step as ts  # noqa: E402
from benchmarks.common import header, peak_rss_mb  # noqa: E402

CASES = {"xfeat128": ("experiments/xfeat.py", "xfeat", "xfeat-s170k", (128, 128), 4),
         "xfeat": ("experiments/xfeat.py", "xfeat", "xfeat-s170k", (256, 256), 8),
         "silk": ("experiments/silk.py", "silk", "silk-s130k", (164, 164), 1)}


def run_case(name, steps=6):
    path, teacher, student, crop, bs = CASES[name]
    cfg, _ = config_lib.load_config(path)
    with cfg.unlocked():
        cfg.data.crop, cfg.data.batch_size = crop, bs
    net, fam = models.build(student)
    tnet, _ = models.build(teacher)
    if teacher == "xfeat":
        from asymloc_jax.models import xfeat
        tvars = xfeat.pretrained_variables()
    else:
        tvars = models.init_variables(teacher)
    tx = ts.make_optimizer(cfg.opt)
    state = ts.create_train_state(models.init_variables(student), tx, 0)
    mesh = sharding.make_mesh()
    # the step exactly as the trainer builds it (replicated state and teacher,
    # out_shardings, donation), so no call after the first compiles again
    fn, rep = ts.jit_train_step(student_net=net, teacher_net=tnet, family=fam, tx=tx,
                                loss_cfg=cfg.loss, mesh=mesh, data_cfg=cfg.data)
    state, tvars = jax.device_put(state, rep), jax.device_put(tvars, rep)
    src = data.ImageSource(None, "train")
    warm = 2  # compile + one steady call, neither timed
    # the host's crops; the step makes the pairs on the device, as in training
    batches = [sharding.shard_batch(data.make_crops(src, 0, i, bs, crop), mesh)
               for i in range(steps + warm)]
    for b in batches[:warm]:
        state, m = fn(state, tvars, b)
    jax.block_until_ready(m)
    batches = batches[warm:]
    t = time.perf_counter()
    for b in batches:
        state, m = fn(state, tvars, b)
    jax.block_until_ready(m)
    step_rate = steps * bs / (time.perf_counter() - t)
    t = time.perf_counter()
    n = 0
    pf = data.Prefetcher(src, 1, bs, crop, 0, max(4, 32 // bs), workers=2)
    for _, b in pf:
        n += bs
    pipe_rate = n / (time.perf_counter() - t)
    return step_rate, pipe_rate, peak_rss_mb()


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        print(*run_case(sys.argv[2]))
        sys.exit(0)
    print(header())
    print("| case | train pairs/s | input pipeline pairs/s | pipeline / step | peak RSS MB |")
    print("|---|---|---|---|---|")
    for name in CASES:
        out = subprocess.run([sys.executable, __file__, "--child", name], capture_output=True,
                             text=True, check=True).stdout.split()
        s, p, mem = map(float, out[-3:])
        print(f"| {name} ({CASES[name][2]}, {CASES[name][3][0]}^2, batch {CASES[name][4]}) | "
              f"{s:.2f} | {p:.1f} | {p / s:.1f}x | {mem:.0f} |")
