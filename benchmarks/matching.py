"""MNN matching speed as a ratio to one matmul desc0 @ desc1.T of the same size (same run).

    python benchmarks/matching.py            # N = M = 4096 (D 64, 128) and 20000 (blocked)
"""

import argparse
import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from asymloc_jax import matching  # noqa: E402
from benchmarks.common import header, peak_rss_mb, timeit  # noqa: E402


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


def memory_child(n, d, block):
    rng = np.random.default_rng(0)
    d0 = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    f = jax.jit(functools.partial(matching.match_mnn, block_size=block))
    jax.block_until_ready(f(d0, d0))
    print(peak_rss_mb())


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--memory-child", nargs=3, type=int)
    args = ap.parse_args()
    if args.memory_child:
        memory_child(*args.memory_child)
        sys.exit(0)
    print(header())
    for n, d, blk in [(4096, 64, 512), (4096, 128, 512), (20000, 128, 512)]:
        r = run(n, d, blk, with_naive=n <= 4096)
        print(" | ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in r.items()))
    out = subprocess.run([sys.executable, __file__, "--memory-child", "20000", "128", "512"],
                         capture_output=True, text=True, check=True).stdout.split()[-1]
    print(f"peak RSS of a process matching N=M=20000, D=128: {float(out):.0f} MB")
