"""Forward latency of presets at 480x640, batch 1, measured in interleaved rounds, against
their GMACs; and, for the XFeat family, a per-layer breakdown of where the time goes.

    python -m benchmarks.models [--presets xfeat,xfeat-s170k,xfeat-s100k,xfeat-s50k]
                                [--rounds 40] [--breakdown] [--floor] [--json-out FILE]

Every preset is compiled first; then each round times every preset once, in turn, so a
drift of this shared machine's speed hits all of them alike. Reported: the median and
the 25th-75th percentile of each preset's latency, its median share of the first
preset's (the teacher's) latency over the rounds, its GMAC share, and the ratio of the
two (1.0: the latency follows the FLOPs). `--breakdown`: every conv layer of each
XFeat-family preset timed alone (jitted, the same interleaving) beside its MACs, plus
the remainder (pooling, upsampling, heads' glue). A layer timed alone also pays one
call's dispatch and its own memory traffic, which the fused forward partly saves, so
the remainder can come out negative: read the per-layer column for where the time goes
relative to the MACs (ms per GMAC), not as an exact partition. `--floor` adds a row for
the XFeat-family floor (FLOOR below): every layer count at its least and 4 channels, so
it keeps only what every student of the XFeat teacher must compute (the normalised
full-resolution input, 64-dim descriptors at H/8 from the fused pyramid, the reliability
map and 65 cell logits read from the image's 8x8 blocks). Its latency share is a
practical floor for an XFeat-family student's share on the machine it runs on.
"""

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax.models import presets
from asymloc_jax.nets.layers import count_macs
from benchmarks.common import header

XFEAT = "xfeat,xfeat-s170k,xfeat-s100k,xfeat-s50k"
FLOOR = dict(block1=(4,), stem="s2d", stem_convs=0, block2_layers=0, block3=4, block5=4,
             block4_layers=1, block5_layers=1, fusion=4, fusion_layers=0, head=4,
             head_layers=0, kpt_head=4, kpt_layers=0)


def _once(fn, *args):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def interleaved(fns, rounds):
    """{name: [seconds per round]}: fns {name: (fn, args)} compiled, then timed in turn."""
    for fn, args in fns.values():
        for _ in range(2):
            _once(fn, *args)
    out = {n: [] for n in fns}
    for _ in range(rounds):
        for n, (fn, args) in fns.items():
            out[n].append(_once(fn, *args))
    return out


def layers_of(name, v, x):
    """[(layer name, bound-free module, input shape, its variables)] of the BasicLayer
    calls of an XFeat-family forward, in call order."""
    import flax.linen as nn

    from asymloc_jax.nets.xfeat import BasicLayer

    net, _ = presets.build(name)
    found = []

    def spy(next_fun, args, kwargs, context):
        m = context.module
        if isinstance(m, BasicLayer) and context.method_name == "__call__":
            found.append((m.name, m.clone(parent=None), args[0].shape))
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(spy):
        net.apply(v, x)
    out = []
    for lname, mod, shape in found:
        sub = {c: v[c][lname] for c in v if lname in v[c]}
        out.append((lname, mod, shape, sub))
    return out


def breakdown(name, v, x, rounds):
    rows = []
    fns = {}
    for lname, mod, shape, sub in layers_of(name, v, x):
        xin = jnp.zeros(shape, jnp.float32)
        fn = jax.jit(lambda s, a, m=mod: m.apply(s, a))
        out_shape = jax.eval_shape(fn, sub, xin).shape
        k = mod.kernel
        macs = out_shape[1] * out_shape[2] * k * k * shape[-1] * out_shape[-1]
        fns[lname] = (fn, (sub, xin))
        rows.append((lname, shape, out_shape, macs))
    times = interleaved(fns, rounds)
    return [(lname, shape, out, macs, statistics.median(times[lname]))
            for lname, shape, out, macs in rows]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default=XFEAT)
    ap.add_argument("--size", default="480x640")
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--breakdown", action="store_true")
    ap.add_argument("--floor", action="store_true",
                    help="add the XFeat-family floor network (FLOOR) as a row")
    ap.add_argument("--json-out", default=None,
                    help="write {preset: median latency_ms} (python -m asymloc_jax.report "
                         "--latency)")
    a = ap.parse_args()
    h, w = (int(t) for t in a.size.split("x"))
    names = a.presets.split(",")
    print(header())
    x = jnp.zeros((1, h, w, 1), jnp.float32)
    fns, macs, vs, params = {}, {}, {}, {}
    for n in names:
        net, _ = presets.build(n)
        vs[n] = presets.init_variables(n)
        fns[n] = (jax.jit(net.apply), (vs[n], x))
        macs[n] = count_macs(net, vs[n], x.shape)
        params[n] = presets.stats(n)["params"]
    if a.floor:
        from asymloc_jax.nets.layers import param_count
        from asymloc_jax.nets.xfeat import XFeatNet

        net = XFeatNet(**FLOOR)
        v = net.init(jax.random.key(0), jnp.zeros((1, 64, 64, 1), jnp.float32))
        fns["floor"] = (jax.jit(net.apply), (v, x))
        macs["floor"], params["floor"] = count_macs(net, v, x.shape), param_count(v["params"])
    t = interleaved(fns, a.rounds)
    ref = names[0]
    print(f"{a.rounds} interleaved rounds, batch 1, {h}x{w}; shares are of {ref}'s")
    print("| preset | params | GMACs | median ms | p25-p75 ms | latency share | GMAC share "
          "| latency / GMAC share |")
    print("|---|---|---|---|---|---|---|---|")
    lat = {}
    for n in fns:
        ts = np.array(t[n]) * 1e3
        share = float(np.median(np.array(t[n]) / np.array(t[ref])))
        gshare = macs[n] / macs[ref]
        lat[n] = round(float(np.median(ts)), 2)
        print(f"| {n} | {params[n]:,} | {macs[n] / 1e9:.3f} | "
              f"{np.median(ts):.1f} | {np.percentile(ts, 25):.1f}-{np.percentile(ts, 75):.1f}"
              f" | {share:.2f} | {gshare:.2f} | {share / gshare:.2f} |")
    if a.breakdown:
        for n in names:
            if presets.get_preset(n).family != "xfeat":
                continue
            rows = breakdown(n, vs[n], x, max(5, a.rounds // 4))
            total = lat[n]
            print(f"\n{n}: per layer, each timed alone (median ms), total forward "
                  f"{total:.1f} ms")
            print("| layer | in | out | MMACs | ms | ms per GMAC |")
            print("|---|---|---|---|---|---|")
            for lname, sin, sout, m, sec in rows:
                print(f"| {lname} | {'x'.join(map(str, sin[1:]))} | "
                      f"{'x'.join(map(str, sout[1:]))} | {m / 1e6:.1f} | {sec * 1e3:.2f} | "
                      f"{sec * 1e3 / max(m / 1e9, 1e-9):.0f} |")
            rest = total - 1e3 * sum(r[-1] for r in rows)
            print(f"| rest (pooling, upsampling, head glue, overhead) | | | | {rest:.2f} | |")
    if a.json_out:
        with open(a.json_out, "w") as f:
            json.dump(lat, f, indent=1)


if __name__ == "__main__":
    main()
