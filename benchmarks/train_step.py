"""Training throughput (pairs/s) and peak memory of the jitted train step, and the input
pipeline's pairs/s (it must be at least 3x what the step consumes).

    python -m benchmarks.train_step        # (a) xfeat -> xfeat-s170k, 128x128, batch 4
                                           #     (the Table-1 chain's first phase)
                                           # (b) the same at 256x256, batch 8
                                           # (c) silk -> silk-s130k, 164x164 crops, batch 1
    python -m benchmarks.train_step --breakdown [--rounds 10]
    python -m benchmarks.train_step --against REV [--repeats 3] [--rounds 5]

`--breakdown`: one step of the Table-1 chain (the 0.17M latency stem `xfeat-s170k-s2d`,
128x128 batch 4 with 512 loss positions and 256x256 batch 2 with 1,024, as
chain_xfeat.py runs them; AsymLoc with `tau_desc = 0` and CSD) cut into its
parts, each jitted alone on the step's own inputs and timed in interleaved rounds
(medians): the pairs made from the crops (input), the teacher's forward, the student's
forward (train mode), its forward and backward (a vjp with a fixed cotangent), the loss
and its gradient with respect to the student's outputs, the optimiser update, and the
whole step. GFLOP/s come from XLA's cost analysis of the same part built with plain XLA
ops (a custom call's FLOPs are invisible to it), beside the teacher forward's and a
1024^3 matmul's in the same run.

`--against REV`: the same breakdown of the chain's step at REV (a git revision, exported
with `git archive` to a temporary folder) and at the working tree, in alternating child
processes within one run (`--repeats` of each, medians), and each part's speed-up as a
ratio (REV's time / the working tree's): the before and after of a change to the step,
measured side by side on the same machine.
"""

import os
import subprocess
import sys
import time

import jax

from asymloc_jax import data
from asymloc_jax.train import config_lib
from asymloc_jax.models import presets
from asymloc_jax.train import sharding
from asymloc_jax.train import train_step as ts
from benchmarks.common import header, peak_rss_mb

CASES = {"xfeat128": ("experiments/xfeat.py", "xfeat", "xfeat-s170k", (128, 128), 4),
         "xfeat": ("experiments/xfeat.py", "xfeat", "xfeat-s170k", (256, 256), 8),
         "silk": ("experiments/silk.py", "silk", "silk-s130k", (164, 164), 1)}


def run_case(name, steps=6):
    path, teacher, student, crop, bs = CASES[name]
    cfg, _ = config_lib.load_config(path)
    with cfg.unlocked():
        cfg.data.crop, cfg.data.batch_size = crop, bs
    net, fam = presets.build(student)
    tnet, _ = presets.build(teacher)
    if teacher == "xfeat":
        from asymloc_jax.models import xfeat
        tvars = xfeat.pretrained_variables()
    else:
        tvars = presets.init_variables(teacher)
    tx = ts.make_optimizer(cfg.opt)
    state = ts.create_train_state(presets.init_variables(student), tx, 0)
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


def _flops(fn, *args):
    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops", float("nan")))
    except Exception:  # noqa: BLE001 (a backend without cost analysis)
        return float("nan")


def breakdown_case(crop, bs, method, rounds):
    """{part: (median seconds, GFLOP)} for one step of the chain (see the docstring)."""
    import statistics

    import jax.numpy as jnp
    import numpy as np
    import optax

    from asymloc_jax import objectives, pairs
    from asymloc_jax.extraction import split_dense
    from asymloc_jax.models import xfeat

    cfg = config_lib.recipe(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments",
                     "xfeat.py"),
                            f"student=xfeat-s170k-s2d,method={method}")
    with cfg.unlocked():
        cfg.data.crop, cfg.data.batch_size = crop, bs
        if crop[0] >= 256:  # the chain's 256x256 phase (experiments/chain_xfeat.py)
            cfg.loss.num_positions = 1024
        if method == "asymloc":
            cfg.loss.tau_desc = 0.0
    net, fam = presets.build("xfeat-s170k-s2d")
    tnet, _ = presets.build("xfeat")
    plain = {"native_convs": "xla", "fast_glue": False}
    net_x, tnet_x = net.clone(**plain), tnet.clone(**plain)
    tvars = xfeat.pretrained_variables()
    tx = ts.make_optimizer(cfg.opt)
    state = ts.create_train_state(presets.init_variables("xfeat-s170k-s2d"), tx, 0)
    src = data.ImageSource(None, "train")
    crops = jnp.asarray(data.make_crops(src, 0, 0, bs, crop)["crop"])
    key = jax.random.wrap_key_data(state.rng)
    batch = pairs.make_batch(key, state.step, crops, cfg.data)
    images = jnp.concatenate([batch["image_a"], batch["image_b"]], 0)

    def teacher(tv, im, n=tnet):
        return split_dense(fam.dense(n, n.apply(tv, im, train=False)))[0]

    def student(params, im, n=net):
        out, _ = n.apply({"params": params, "batch_stats": state.batch_stats}, im,
                         train=True, mutable=["batch_stats"])
        return split_dense(fam.dense(n, out))[0]

    t_arr = jax.jit(teacher)(tvars, images)
    s_arr = jax.jit(student)(state.params, images)
    consts = split_dense(fam.dense(net, net.apply(
        {"params": state.params, "batch_stats": state.batch_stats}, images[:1],
        train=False)))[1]
    ct = jax.tree.map(lambda a: jnp.asarray(np.random.default_rng(0).normal(
        size=a.shape), a.dtype), s_arr)
    keys = jax.random.split(key, bs)

    def loss(s_arr):
        sa, sb = ts._split_ab(s_arr, bs)
        ta, tb = ts._split_ab(t_arr, bs)

        def one(k, ta, tb, sa, sb, H, vb):
            return objectives.pair_loss(k, {**ta, **consts}, {**tb, **consts},
                                        {**sa, **consts}, {**sb, **consts}, H, vb,
                                        cfg=cfg.loss)["total"]
        return jnp.mean(jax.vmap(one)(keys, ta, tb, sa, sb, batch["H_ab"],
                                      batch["valid_b"]))

    grads = jax.tree.map(jnp.zeros_like, state.params)

    def opt(g, o, p):
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o

    def fwd_bwd(p, c, n=net):
        return jax.vjp(lambda q: student(q, images, n), p)[1](c)

    mesh = sharding.make_mesh()
    step, rep = ts.jit_train_step(student_net=net, teacher_net=tnet, family=fam, tx=tx,
                                  loss_cfg=cfg.loss, mesh=mesh, data_cfg=cfg.data)
    st = jax.device_put(jax.tree.map(jnp.copy, state), rep)  # donated: its own buffers
    tv = jax.device_put(tvars, rep)
    b0 = sharding.shard_batch({"crop": np.asarray(crops)}, mesh)
    holder = {"state": st}

    def full():
        holder["state"], m = step(holder["state"], tv, b0)
        return m

    parts = {
        "input (pairs from crops)": (jax.jit(lambda c: pairs.make_batch(key, 0, c, cfg.data)),
                                     (crops,), None),
        "teacher forward": (jax.jit(teacher), (tvars, images),
                            _flops(lambda v, i: teacher(v, i, tnet_x), tvars, images)),
        "student forward (train)": (jax.jit(student), (state.params, images),
                                    _flops(lambda p, i: student(p, i, net_x),
                                           state.params, images)),
        "student forward + backward": (jax.jit(fwd_bwd), (state.params, ct),
                                       _flops(lambda p, c: fwd_bwd(p, c, net_x),
                                              state.params, ct)),
        "loss + its gradient": (jax.jit(jax.value_and_grad(loss)), (s_arr,),
                                _flops(jax.value_and_grad(loss), s_arr)),
        "optimiser update": (jax.jit(opt), (grads, state.opt_state, state.params),
                             _flops(opt, grads, state.opt_state, state.params)),
    }
    parts["input (pairs from crops)"] = parts["input (pairs from crops)"][:2] + (
        _flops(lambda c: pairs.make_batch(key, 0, c, cfg.data), crops),)
    for fn, args, _ in parts.values():
        jax.block_until_ready(fn(*args))
        jax.block_until_ready(fn(*args))
    jax.block_until_ready(full())
    jax.block_until_ready(full())
    times = {k: [] for k in list(parts) + ["whole step"]}
    for _ in range(rounds):
        for k, (fn, args, _) in parts.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(full())
        times["whole step"].append(time.perf_counter() - t)
    out = {k: (statistics.median(v), (parts[k][2] if k in parts else float("nan")) / 1e9)
           for k, v in times.items()}
    return out


def matmul_gflops(n=1024, rounds=10):
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    ts_ = []
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(f(a))
        ts_.append(time.perf_counter() - t)
    return 2 * n ** 3 / sorted(ts_)[len(ts_) // 2] / 1e9


def breakdown(rounds):
    print(header())
    mm = matmul_gflops()
    print(f"1024^3 matmul: {mm:.1f} GFLOP/s")
    for crop, bs in (((128, 128), 4), ((256, 256), 2)):
        for method in ("asymloc", "csd"):
            res = breakdown_case(crop, bs, method, rounds)
            whole = res["whole step"][0]
            tf = res["teacher forward"]
            print(f"\n{crop[0]}x{crop[1]} batch {bs}, {method}: whole step {1000 * whole:.1f} "
                  f"ms ({bs / whole:.1f} pairs/s)\n")
            print("| part | ms | share of the step | GFLOP | GFLOP/s | / teacher forward's "
                  "| / matmul's |\n|---|---|---|---|---|---|---|")
            for k, (sec, gf) in res.items():
                rate = gf / sec if gf == gf else float("nan")
                print(f"| {k} | {1000 * sec:.1f} | {sec / whole:.2f} | {gf:.3f} | "
                      f"{rate:.1f} | {rate / (tf[1] / tf[0]):.2f} | {rate / mm:.2f} |")


_CHILD = """
import json, sys
from benchmarks import train_step as b
print("RESULT " + json.dumps({{f"{{c[0]}}x{{c[1]}} b{{bs}} {{m}}": {{k: v[0] for k, v in
      b.breakdown_case(c, bs, m, {rounds}).items()}} for c, bs, m in {cases!r}}}))
"""
CHAIN_CASES = [((128, 128), 4, "asymloc"), ((128, 128), 4, "csd"),
               ((256, 256), 2, "asymloc"), ((256, 256), 2, "csd")]


def _child(root, rounds, cases):
    import json

    env = dict(os.environ, PYTHONPATH=root)
    out = subprocess.run([sys.executable, "-c", _CHILD.format(root=root, rounds=rounds,
                                                              cases=cases)],
                         capture_output=True, text=True, env=env, cwd=root)
    if out.returncode:
        raise RuntimeError(f"benchmark child in {root} failed:\n{out.stderr[-2000:]}")
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def against(rev, repeats=3, rounds=5, cases=CHAIN_CASES):
    """{case: {part: (REV's median s, the working tree's median s)}}, children alternating."""
    import statistics
    import tempfile

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=here, check=True,
                         capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        arch = subprocess.run(["git", "archive", sha], cwd=here, check=True,
                              capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=arch, check=True)
        runs = {"base": [], "head": []}
        for _ in range(repeats):
            runs["base"].append(_child(tmp, rounds, cases))
            runs["head"].append(_child(here, rounds, cases))
    out = {}
    for case in runs["head"][0]:
        out[case] = {part: tuple(statistics.median(r[case][part] for r in runs[k])
                                 for k in ("base", "head"))
                     for part in runs["head"][0][case]}
    return sha, out


def print_against(rev, repeats, rounds):
    print(header())
    sha, res = against(rev, repeats, rounds)
    print(f"REV {sha} against the working tree, {repeats} alternating child runs each, "
          f"{rounds} rounds per run (medians)\n")
    print("| case | part | REV ms | tree ms | speed-up |\n|---|---|---|---|---|")
    for case, parts in res.items():
        for part, (b, h) in parts.items():
            print(f"| {case} | {part} | {1000 * b:.1f} | {1000 * h:.1f} | {b / h:.2f}x |")
    for case, parts in res.items():
        b, h = parts["whole step"]
        bs = int(case.split()[1][1:])
        print(f"{case}: whole step {bs / b:.1f} -> {bs / h:.1f} pairs/s ({b / h:.2f}x)")


def _opt(name, default):
    return type(default)(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


if __name__ == "__main__":
    if "--against" in sys.argv:
        print_against(_opt("--against", ""), _opt("--repeats", 3), _opt("--rounds", 5))
        sys.exit(0)
    if "--breakdown" in sys.argv:
        r = sys.argv[sys.argv.index("--rounds") + 1] if "--rounds" in sys.argv else 10
        breakdown(int(r))
        sys.exit(0)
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
