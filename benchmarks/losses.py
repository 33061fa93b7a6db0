"""asymloc_loss value-and-grad time at N = 1024 / 4096 positions, D = 64 / 128 (and at
N = 4096, D = 64 with the split descriptor threshold tau_desc = 0, as a ratio to the
paper's single threshold in the same run), and the blocked SiLK loss on a 146x146 map
(21,316 positions); peak memory of each run measured in a fresh process.

    python -m benchmarks.losses            # every case
    python -m benchmarks.losses asymloc    # only the cases whose kind starts so
"""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import baselines, losses
from benchmarks.common import header, peak_rss_mb, timeit


def feats(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return {"desc": jnp.asarray(x), "w": jnp.asarray(rng.uniform(0.1, 0.9, n), jnp.float32)}


def asymloc_case(n, d, tau_desc=None):
    rng = np.random.default_rng(0)
    ta, tb, sa, sb = (feats(rng, n, d) for _ in range(4))
    mask = jnp.ones(n, bool)

    def f(sa, sb):
        return losses.asymloc_loss(ta, tb, sa, sb, mask, tau_desc=tau_desc)["total"]

    g = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))
    return timeit(g, sa, sb, repeat=3)


def silk_case(side, block):
    rng = np.random.default_rng(0)
    n = side * side
    d0 = feats(rng, n, 128)["desc"]
    d1 = feats(rng, n, 128)["desc"]
    l0 = jnp.zeros(n)
    corr = jnp.arange(n, dtype=jnp.int32)

    def f(d0, d1):
        return baselines.silk_loss(d0, d1, l0, l0, corr, corr, block_size=block)["total"]

    g = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))
    return timeit(g, d0, d1, repeat=2, warmup=1)


# kind -> (timed call (a, b) -> seconds, row label)
CASES = {
    "asymloc": (asymloc_case, "asymloc_loss N={a} D={b}"),
    "asymloc_td0": (lambda a, b: asymloc_case(a, b, tau_desc=0.0),
                    "asymloc_loss N={a} D={b} tau_desc=0"),
    "silk": (silk_case, "silk_loss {a}x{a} block={b}"),
}


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        kind, a, b = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
        print(f"{CASES[kind][0](a, b)} {peak_rss_mb()}")
        sys.exit(0)
    print(header())
    print("| case | time ms | peak RSS MB |")
    print("|---|---|---|")
    cases = [("asymloc", 1024, 64), ("asymloc", 1024, 128), ("asymloc", 4096, 64),
             ("asymloc", 4096, 128), ("asymloc_td0", 4096, 64), ("silk", 146, 1024),
             ("silk", 146, 4096), ("silk", 73, 1024)]
    if len(sys.argv) > 1:
        cases = [c for c in cases if c[0].startswith(sys.argv[1])]
    times = {}
    for kind, a, b in cases:
        out = subprocess.run([sys.executable, __file__, "--child", kind, str(a), str(b)],
                             capture_output=True, text=True, check=True).stdout.split()
        times[kind, a, b] = float(out[0])
        label = CASES[kind][1].format(a=a, b=b)
        print(f"| {label} | {float(out[0]) * 1e3:.0f} | {float(out[1]):.0f} |")
    pair = [("asymloc_td0", 4096, 64), ("asymloc", 4096, 64)]
    if all(c in times for c in pair):
        ratio = times[pair[0]] / times[pair[1]]
        print(f"\ntau_desc = 0 / paper's threshold (N=4096, D=64): {ratio:.2f}")
