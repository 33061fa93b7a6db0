r"""Export the dense network (score map + descriptor map) for edge runtimes.

    python -m asymloc_jax.export --model runs/xfeat --format stablehlo --size 480x640 \
        --out student.stablehlo

The exported function maps images [B, H, W, 1] float32 in [0, 1] (symbolic batch B) to
(score [B, Hs, Ws], descriptors [B, Hd, Wd, D]); weights are baked in as constants.
`postprocess_numpy` turns that dense output into the same keypoints the JAX extractor
gives (NMS, border, top-K, descriptor sampling) with NumPy only.
Formats: stablehlo (core, through jax.export). ONNX (jax2onnx + onnxruntime) and TFLite
(jax2tf + LiteRT) are not available in this version.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np


def dense_fn(extractor):
    fam, net, v = extractor.family, extractor.net, extractor.variables

    def f(images):
        d = fam.dense(net, net.apply(v, images))
        return d["score"], d["desc"]

    return f


def export_stablehlo(extractor, height, width):
    from jax import export

    b = export.symbolic_shape("b")[0]
    spec = jax.ShapeDtypeStruct((b, height, width, 1), jnp.float32)
    return export.export(jax.jit(dense_fn(extractor)))(spec)


def load_stablehlo(path):
    from jax import export

    with open(path, "rb") as f:
        return export.deserialize(bytearray(f.read()))


def _np_local_max(s, r):
    p = np.pad(s, r, constant_values=-np.inf)
    out = np.full_like(s, -np.inf)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out = np.maximum(out, p[dy:dy + s.shape[0], dx:dx + s.shape[1]])
    return out


def _np_bilinear(fmap, uv):
    h, w = fmap.shape[:2]
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    out = 0
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                       (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        v = fmap[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)] * ok[:, None]
        out = out + v * wt[:, None]
    return out


def postprocess_numpy(score, desc, *, k, nms_radius, border, threshold, score_offset,
                      desc_stride, desc_offset):
    """One image's dense output -> (keypoints [n, 2] (x, y), scores [n], desc [n, D]).

    Integer-pixel keypoints with bilinear descriptors (the extractor with
    subpixel=False and bilinear descriptor sampling gives the same set).
    """
    s = np.where(np.isnan(score), -np.inf, score)
    cand = np.isfinite(s)
    if nms_radius > 0:
        cand &= s == _np_local_max(s, nms_radius)
    h, w = s.shape
    ys, xs = np.mgrid[0:h, 0:w]
    cand &= (ys >= border) & (ys < h - border) & (xs >= border) & (xs < w - border)
    if threshold is not None:
        cand &= s > threshold
    idx = np.flatnonzero(cand)
    idx = idx[np.argsort(-s.ravel()[idx], kind="stable")][:k]
    xy = np.stack([idx % w, idx // w], -1).astype(np.float32) + score_offset
    d = _np_bilinear(desc, (xy - desc_offset) / desc_stride)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return xy, s.ravel()[idx], d.astype(np.float32)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.export")
    ap.add_argument("--model", required=True)
    ap.add_argument("--format", choices=["stablehlo"], default="stablehlo")
    ap.add_argument("--size", default="480x640", help="HxW")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    import asymloc_jax

    h, w = (int(t) for t in a.size.lower().split("x"))
    ext = asymloc_jax.load_extractor(a.model)
    exp = export_stablehlo(ext, h, w)
    with open(a.out, "wb") as f:
        f.write(exp.serialize())
    x = np.random.default_rng(0).uniform(0, 1, (2, h, w, 1)).astype(np.float32)
    ref = dense_fn(ext)(jnp.asarray(x))
    got = load_stablehlo(a.out).call(jnp.asarray(x))
    diff = max(float(jnp.max(jnp.abs(r - g))) for r, g in zip(ref, got))
    print(f"wrote {a.out}: {a.model} at {h}x{w}, symbolic batch; max |diff| vs JAX "
          f"forward on a batch of 2: {diff:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
