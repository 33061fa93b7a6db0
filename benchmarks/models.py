"""Forward latency of each preset at 480x640 on this CPU, and achieved GFLOP/s as a
fraction of a same-run large matmul's GFLOP/s.

    python benchmarks/models.py [--presets xfeat,silk-s130k]
"""

import argparse
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from asymloc_jax.models import presets as models  # noqa: E402
from benchmarks.common import header, timeit  # noqa: E402


def matmul_gflops(n=2048):
    a = jnp.ones((n, n), jnp.float32)
    t = timeit(jax.jit(lambda x: x @ x), a, repeat=5)
    return 2 * n ** 3 / t / 1e9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default=",".join(models.PRESETS))
    ap.add_argument("--size", default="480x640")
    ap.add_argument("--json-out", default=None,
                    help="write {preset: latency_ms} (python -m asymloc_jax.report --latency)")
    a = ap.parse_args()
    h, w = (int(t) for t in a.size.split("x"))
    print(header())
    peak = matmul_gflops()
    print(f"reference matmul 2048^3: {peak:.1f} GFLOP/s")
    print("| preset | params | GMACs | latency ms | GFLOP/s | fraction of matmul |")
    print("|---|---|---|---|---|---|")
    lat = {}
    for name in a.presets.split(","):
        net, fam = models.build(name)
        v = models.init_variables(name)
        x = jnp.zeros((1, h, w, 1), jnp.float32)
        t = timeit(jax.jit(net.apply), v, x, repeat=5, warmup=1)
        from asymloc_jax.nets.layers import count_macs

        macs = count_macs(net, v, x.shape)  # as run (SiLK: VALID maps)
        gf = 2 * macs / t / 1e9
        s = models.stats(name)
        lat[name] = round(t * 1e3, 2)
        print(f"| {name} | {s['params']:,} | {macs / 1e9:.2f} | {t * 1e3:.1f} | {gf:.1f} | "
              f"{gf / peak:.2f} |")
    if a.json_out:
        import json

        with open(a.json_out, "w") as f:
            json.dump(lat, f, indent=1)


if __name__ == "__main__":
    main()
