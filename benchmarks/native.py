"""The compiled few-channel convolution (asymloc_jax/nets/native.py) against XLA's own, and
what it and the CPU glue formulations (`fast_glue`) buy the XFeat forward, in
interleaved rounds (medians; each case's ratio to XLA is the median of per-round ratios).

    python -m benchmarks.native [--rounds 40]

1. Per layer: `native.small_conv` vs `lax.conv_general_dilated` on the 3x3 shapes the
   teacher and the shipped students have, batch 1.
2. The XFeat teacher's forward at 480x640, batch 1, four ways: plain XLA ops
   (`native_convs="xla", fast_glue=False`, what the exports run), the glue alone, the
   kernel alone, both (the default).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax.models import xfeat
from asymloc_jax.nets import native
from asymloc_jax.nets.xfeat import XFeatNet
from benchmarks.common import header
from benchmarks.models import interleaved

# (H, W, Cin, Cout, stride, where)
SHAPES = [(480, 640, 4, 8, 2, "XFeat block1_1"), (240, 320, 8, 8, 1, "XFeat block1_2"),
          (240, 320, 8, 24, 2, "XFeat block1_3"), (120, 160, 24, 24, 1, "XFeat block2"),
          (120, 160, 16, 16, 1, "0.17M stem / block2"), (120, 160, 32, 32, 1, "0.05M / 0.1M block2"),
          (120, 160, 32, 24, 2, "0.05M block3_0"), (60, 80, 40, 40, 1, "0.17M block3 / fusion")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=40)
    a = ap.parse_args()
    print(header())
    ok, why = native.available()
    if not ok:
        print(f"native kernel unavailable: {why}")
        return
    rng = np.random.default_rng(0)
    print(f"\n1. per layer, batch 1, {a.rounds} interleaved rounds")
    print("| layer | in | Cin -> Cout, stride | XLA ms | kernel ms | kernel / XLA |")
    print("|---|---|---|---|---|---|")
    for h, w, cin, cout, st, where in SHAPES:
        x = jnp.asarray(rng.normal(size=(1, h, w, cin)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, cin, cout)), jnp.float32)
        args = ((st, st), ((1, 1), (1, 1)))
        xla = jax.jit(lambda x, k: jax.lax.conv_general_dilated(
            x, k, *args, dimension_numbers=("NHWC", "HWIO", "NHWC")))
        nat = jax.jit(lambda x, k: native.small_conv(x, k, *args))
        ts = {n: np.asarray(t) for n, t in
              interleaved({"xla": (xla, (x, k)), "kernel": (nat, (x, k))}, a.rounds).items()}
        print(f"| {where} | {h}x{w} | {cin} -> {cout}, {st} | {np.median(ts['xla']) * 1e3:.2f} | "
              f"{np.median(ts['kernel']) * 1e3:.2f} | {np.median(ts['kernel'] / ts['xla']):.2f} |")
    v = xfeat.pretrained_variables()
    img = jnp.asarray(rng.uniform(size=(1, 480, 640, 1)), jnp.float32)
    nets = {"plain XLA": XFeatNet(native_convs="xla", fast_glue=False),
            "glue only": XFeatNet(native_convs="xla"),
            "kernel only": XFeatNet(fast_glue=False),
            "kernel + glue (default)": XFeatNet()}
    fns = {n: (jax.jit(m.apply), (v, img)) for n, m in nets.items()}
    ts = {n: np.asarray(t) for n, t in interleaved(fns, a.rounds).items()}
    print(f"\n2. XFeat forward, 480x640, batch 1, {a.rounds} interleaved rounds")
    print("| network | ms (median) | p25-p75 | / plain XLA |")
    print("|---|---|---|---|")
    for n, t in ts.items():
        print(f"| {n} | {np.median(t) * 1e3:.1f} | {np.percentile(t, 25) * 1e3:.1f}-"
              f"{np.percentile(t, 75) * 1e3:.1f} | {np.median(t / ts['plain XLA']):.2f} |")


if __name__ == "__main__":
    main()
