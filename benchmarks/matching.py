"""MNN matching speed as a ratio to one matmul desc0 @ desc1.T of the same size (same run).

    python -m benchmarks.matching            # N = M = 4096 (D 64, 128) and 20000 (blocked)
    python -m benchmarks.matching --host     # the host helper over pairs of varying size

`--host` matches 40 pairs whose keypoint counts vary (1,500-2,048 per image, D 64, as
after a threshold on XFeat's top 2048) with `match_mnn_numpy`, which pads to row buckets,
against jitting `match_mnn` at each exact shape (what the helper did before), each in a
fresh process: total seconds (compilation included), programs compiled, and the
process's memory-map growth (each program keeps its maps; vm.max_map_count is 65530).
"""

import argparse
import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import matching
from benchmarks.common import header, peak_rss_mb, timeit


def naive(d0, d1):
    s = d0 @ d1.T
    a, b = jnp.argmax(s, 1), jnp.argmax(s, 0)
    return jnp.where(b[a] == jnp.arange(d0.shape[0]), a, -1)


def run(n, d, block, with_naive=True):
    rng = np.random.default_rng(0)
    d0 = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    d1 = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    mm = jax.jit(lambda a, b: a @ b.T)
    t_mm = timeit(mm, d0, d1, repeat=5)
    f = jax.jit(functools.partial(matching.match_mnn, block_size=block))
    t = timeit(f, d0, d1, repeat=5)
    row = {"N": n, "D": d, "block": block, "matmul_ms": t_mm * 1e3, "mnn_ms": t * 1e3,
           "ratio": t / t_mm}
    if with_naive:
        row["naive_ratio"] = timeit(jax.jit(naive), d0, d1, repeat=5) / t_mm
    return row


def map_count():
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


def host_child(mode, pairs=40, d=64):
    import time
    rng = np.random.default_rng(0)
    sizes = rng.integers(1500, 2049, size=(pairs, 2))
    exact = jax.jit(functools.partial(matching.match_mnn, return_scores=True))
    warm = rng.normal(size=(8, d)).astype(np.float32)
    matching.match_mnn_numpy(warm, warm) if mode == "bucketed" else exact(warm, warm)
    maps0, t0 = map_count(), time.perf_counter()
    for n, m in sizes:
        d0 = rng.normal(size=(n, d)).astype(np.float32)
        d1 = rng.normal(size=(m, d)).astype(np.float32)
        if mode == "bucketed":
            matching.match_mnn_numpy(d0, d1)
        else:
            jax.block_until_ready(exact(d0, d1))
    fn = matching._jit_match if mode == "bucketed" else exact
    print(time.perf_counter() - t0, fn._cache_size(), map_count() - maps0)


def host_rows():
    out = {}
    for mode in ("exact", "bucketed"):
        r = subprocess.run([sys.executable, __file__, "--host-child", mode],
                           capture_output=True, text=True, check=True).stdout.split()[-3:]
        out[mode] = (float(r[0]), int(r[1]), int(r[2]))
        print(f"host {mode}: {out[mode][0]:.1f} s for 40 pairs, {out[mode][1]} programs, "
              f"+{out[mode][2]} memory maps")
    print(f"bucketed / exact time: {out['bucketed'][0] / out['exact'][0]:.2f}")


def memory_child(n, d, block):
    rng = np.random.default_rng(0)
    d0 = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    f = jax.jit(functools.partial(matching.match_mnn, block_size=block))
    jax.block_until_ready(f(d0, d0))
    print(peak_rss_mb())


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--memory-child", nargs=3, type=int)
    ap.add_argument("--host-child", choices=["exact", "bucketed"])
    ap.add_argument("--host", action="store_true")
    args = ap.parse_args()
    if args.memory_child:
        memory_child(*args.memory_child)
        sys.exit(0)
    if args.host_child:
        host_child(args.host_child)
        sys.exit(0)
    print(header())
    if args.host:
        host_rows()
        sys.exit(0)
    for n, d, blk in [(4096, 64, 512), (4096, 128, 512), (20000, 128, 512)]:
        r = run(n, d, blk, with_naive=n <= 4096)
        print(" | ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in r.items()))
    out = subprocess.run([sys.executable, __file__, "--memory-child", "20000", "128", "512"],
                         capture_output=True, text=True, check=True).stdout.split()[-1]
    print(f"peak RSS of a process matching N=M=20000, D=128: {float(out):.0f} MB")
