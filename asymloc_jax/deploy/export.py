r"""Export the dense network (score map + descriptor map) for edge runtimes.

    python -m asymloc_jax.export --model runs/xfeat --format stablehlo --size 480x640 \
        --out student.stablehlo

The exported function maps images [B, H, W, 1] float32 in [0, 1] (symbolic batch B, or
a fixed one with `--batch N`) to (score [B, Hs, Ws], descriptors [B, Hd, Wd, D]); weights
are baked in as constants. A fixed batch is what a device running one query at a time
wants for LiteRT: with a symbolic batch the converter emits shape arithmetic
(BROADCAST_TO, segment products) that XNNPACK does not take, and the teacher runs 6x
slower (benchmarks/README.md).
`postprocess_numpy` turns that dense output into the same keypoints the JAX extractor
gives (NMS, border, top-K, descriptor sampling) with NumPy only.
Formats:

* stablehlo: core, through `jax.export`.
* onnx: optional extra, through jax2onnx, checked with onnxruntime
  (`pip install -r requirements-onnx.txt` and `pip install --no-deps jax2onnx==0.17.1`;
  jax2onnx's metadata pins orbax-checkpoint < 0.11.37, which it does not need for export).
* opencv: an XFeat-family model as OpenCV 5's `cv2.XFeat_create` loads it (ONNX with
  input [N, 1, H, W] and outputs output_feats / output_keypoints / output_heatmap; the
  ONNX extra above), checked through OpenCV's own DNN engine (docs/opencv.md).
* tflite: optional extra, through jax2tf + the TFLite converter, checked with LiteRT
  (tensorflow-cpu and ai-edge-litert; about 2.4 GB, so in its own environment).

Every export is compared with the JAX forward pass on a batch of 2 and the max |diff|
printed.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import cli, outputs
from asymloc_jax.cli import BadInput
from asymloc_jax.nets import native


def dense_fn(extractor):
    fam, net, v = extractor.family, extractor.net, extractor.variables
    # plain Conv ops for edge runtimes: no slice sums, no custom call
    if getattr(net, "shifted_small_convs", False):
        net = net.clone(shifted_small_convs=False)
    if getattr(net, "fast_glue", False):
        net = net.clone(fast_glue=False)
    net = native.without_kernel(net)

    def f(images):
        d = fam.dense(net, net.apply(v, images))
        return d["score"], d["desc"]

    return f


def export_stablehlo(extractor, height, width, batch=None):
    from jax import export

    b = export.symbolic_shape("b")[0] if batch is None else batch
    spec = jax.ShapeDtypeStruct((b, height, width, 1), jnp.float32)
    return export.export(jax.jit(dense_fn(extractor)))(spec)


def load_stablehlo(path):
    from jax import export

    with open(path, "rb") as f:
        return export.deserialize(bytearray(f.read()))


ONNX_HINT = ("ONNX export needs the optional extra: pip install -r requirements-onnx.txt "
             "&& pip install --no-deps jax2onnx==0.17.1")
TFLITE_HINT = ("TFLite export needs the optional extra (its own environment, ~2.4 GB): "
               "pip install -r requirements-tflite.txt")


class _MissingEquinox(logging.Filter):
    """Drops jax2onnx's report, with a traceback, of each Equinox plugin it cannot import:
    Equinox is left out on purpose (the Linen networks need none of them), and the 50
    tracebacks buried the export's own output."""

    def filter(self, record):
        return "No module named 'equinox'" not in record.getMessage()


def export_onnx(extractor, height, width, path, batch=None):
    """Writes the dense network as ONNX (input "images" [B, H, W, 1], symbolic B unless
    `batch` fixes it)."""
    plugins, quiet = logging.getLogger("jax2onnx.plugins.plugin_system"), _MissingEquinox()
    plugins.addFilter(quiet)
    try:
        return _export_onnx(extractor, height, width, path, batch)
    finally:
        plugins.removeFilter(quiet)


# -- OpenCV 5's own XFeat detector (cv2.XFeat_create) ------------------------------------
#
# The contract, read off OpenCV 5.1's documentation and probed with opencv-python-headless
# 5.1.0.95 (docs/opencv.md): one input, grey N x 1 x H x W in [0, 1]; exactly three
# outputs at 1/8 of the input, `output_feats` (N x 64: the descriptor map),
# `output_keypoints` (N x 65: the cell logits, the 65th a dustbin, softmaxed by OpenCV)
# and `output_heatmap` (N x 1: the reliability, in (0, 1)). OpenCV resizes each image
# with its aspect ratio kept to fit `inputSize`, pads it, runs the model, keeps 5x5
# local maxima of the keypoint probability above `scoreThreshold`, scores them by
# probability x reliability, keeps the `maxKeypoints` best at integer pixels and maps
# them back to the image; descriptors are sampled from `output_feats` and L2-normalised.

OPENCV_OUTPUTS = ("output_feats", "output_keypoints", "output_heatmap")


def opencv_fn(extractor):
    """images [N, 1, H, W] in [0, 1] -> (output_feats [N, 64, H/8, W/8] L2-normalised,
    output_keypoints [N, 65, H/8, W/8] cell logits, output_heatmap [N, 1, H/8, W/8]
    reliability) of an XFeat-family extractor's network, written with the operations
    OpenCV's DNN engine runs (no einsum: the fusion's upsampling is slice blends)."""
    from asymloc_jax.nets import native

    if extractor.family.name != "xfeat":
        raise ValueError(f"OpenCV's XFeat detector runs XFeat-family models; "
                         f"{extractor.name} is {extractor.family.name}")
    net = native.without_kernel(extractor.net.clone(shifted_small_convs=False,
                                                    fast_glue=True))
    v = extractor.variables

    def f(images):
        import jax.numpy as jnp

        o = net.apply(v, jnp.transpose(images, (0, 2, 3, 1)))

        def nchw(a):
            return jnp.transpose(a, (0, 3, 1, 2))

        return (nchw(o["descriptors"]), nchw(o["cell_logits"]),
                nchw(o["reliability"][..., None]))

    return f


def run_opencv_dnn(path, images):
    """images [B, H, W, 1] -> the three outputs of an OpenCV-format model through
    OpenCV's own DNN engine (what cv2.XFeat runs), in OPENCV_OUTPUTS order."""
    import cv2

    net = cv2.dnn.readNet(str(path))
    x = np.ascontiguousarray(np.transpose(np.asarray(images, np.float32), (0, 3, 1, 2)))
    net.setInput(x)
    outs = net.forward(list(OPENCV_OUTPUTS))
    return tuple(np.asarray(o) for o in outs)


def export_opencv(extractor, height, width, path, batch=None):
    """Writes an XFeat-family model in the form OpenCV 5's `cv2.XFeat_create` loads:
    input "images" [N, 1, H, W] grey in [0, 1] (N = `batch`, default 1), outputs
    output_feats / output_keypoints / output_heatmap (OPENCV_OUTPUTS, docs/opencv.md)."""
    plugins, quiet = logging.getLogger("jax2onnx.plugins.plugin_system"), _MissingEquinox()
    plugins.addFilter(quiet)
    try:
        return _export_onnx(extractor, height, width, path, batch or 1,
                            fn=opencv_fn(extractor), nchw=True,
                            output_names=list(OPENCV_OUTPUTS), name="asymloc_xfeat")
    finally:
        plugins.removeFilter(quiet)


def _export_onnx(extractor, height, width, path, batch, fn=None, nchw=False,
                 output_names=("score", "descriptors"), name="asymloc_dense"):
    try:
        import onnx
        from jax2onnx import to_onnx
    except ImportError as e:
        raise ImportError(f"{ONNX_HINT} ({e})") from e
    # onnx_ir warns once per shape constant whose value type it leaves out of the
    # value_info ("Skipping serialization"); the value_info is re-inferred below anyway
    serde = logging.getLogger("onnx_ir.serde")
    level = serde.level
    serde.setLevel(logging.ERROR)
    try:
        b = "B" if batch is None else batch
        model = to_onnx(fn or dense_fn(extractor),
                        [(b, 1, height, width) if nchw else (b, height, width, 1)],
                        model_name=name, input_names=["images"],
                        output_names=list(output_names))
    finally:
        serde.setLevel(level)
    # jax2onnx 0.17.1 keeps the NHWC shape in the value_info of tensors its layout pass
    # made NCHW, and onnxruntime then warns on every session that it cannot merge them:
    # drop the intermediate shapes and let ONNX infer them from the nodes (strictly, so
    # a graph it cannot type fails here, not on the device)
    del model.graph.value_info[:]
    model = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    onnx.save(model, path)


def run_onnx(path, images):
    """images [B, H, W, 1] float32 -> (score, descriptors) through onnxruntime (CPU)."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ImportError(f"{ONNX_HINT} ({e})") from e
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return tuple(sess.run(None, {sess.get_inputs()[0].name: np.asarray(images, np.float32)}))


def export_tflite(extractor, height, width, path, batch=None):
    """Writes the dense network as a TFLite flatbuffer (built-in ops; symbolic batch
    unless `batch` fixes it, which lets XNNPACK take the whole graph)."""
    try:
        import tensorflow as tf
        from jax.experimental import jax2tf
    except ImportError as e:
        raise ImportError(f"{TFLITE_HINT} ({e})") from e
    poly = None if batch is not None else [f"(b, {height}, {width}, 1)"]
    f = jax2tf.convert(dense_fn(extractor), polymorphic_shapes=poly, with_gradient=False)
    tf_fn = tf.function(f, autograph=False, input_signature=[
        tf.TensorSpec([batch, height, width, 1], tf.float32, name="images")])
    conv = tf.lite.TFLiteConverter.from_concrete_functions(
        [tf_fn.get_concrete_function()], tf_fn)
    conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]
    with open(path, "wb") as fh:
        fh.write(conv.convert())


def run_tflite(path, images):
    """images [B, H, W, 1] float32 -> (score, descriptors) through the LiteRT interpreter."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:
        raise ImportError(f"{TFLITE_HINT} ({e})") from e
    x = np.asarray(images, np.float32)
    it = Interpreter(model_path=str(path))
    inp = it.get_input_details()[0]
    it.resize_tensor_input(inp["index"], x.shape)
    it.allocate_tensors()
    it.set_tensor(inp["index"], x)
    it.invoke()
    outs = [it.get_tensor(o["index"]) for o in it.get_output_details()]
    # output order in the flatbuffer is not guaranteed: the score map is the 3-D one
    outs.sort(key=lambda a: a.ndim)
    return tuple(outs)


def write_stablehlo(extractor, height, width, path, batch=None):
    with open(path, "wb") as f:
        f.write(export_stablehlo(extractor, height, width, batch).serialize())


def run_stablehlo(path, images):
    return load_stablehlo(path).call(jnp.asarray(images, jnp.float32))


def run_opencv(path, images):
    return run_opencv_dnn(path, images)


def reference(fmt, extractor, images):
    """The JAX outputs an export of format `fmt` must reproduce on images [B, H, W, 1]."""
    if fmt == "opencv":
        return opencv_fn(extractor)(jnp.transpose(jnp.asarray(images), (0, 3, 1, 2)))
    return dense_fn(extractor)(jnp.asarray(images))


# format -> (write(extractor, H, W, path, batch=None), run(path, images [B, H, W, 1]))
EXPORTERS = {"stablehlo": (write_stablehlo, run_stablehlo),
             "onnx": (export_onnx, run_onnx), "tflite": (export_tflite, run_tflite),
             "opencv": (export_opencv, run_opencv)}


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


def parse_size(text, multiple=1):
    """'480x640' -> (480, 640); refuses malformed, non-positive or (for the family)
    non-multiple sizes before anything is written."""
    try:
        h, w = (int(t) for t in str(text).lower().split("x"))
    except ValueError:
        raise BadInput(f"--size {text!r} must be HxW, e.g. 480x640") from None
    if h <= 0 or w <= 0:
        raise BadInput(f"--size {text!r}: height and width must be positive")
    if h % multiple or w % multiple:
        raise BadInput(f"--size {text!r}: this model needs H and W multiples of {multiple} "
                       f"(e.g. {max(multiple, h // multiple * multiple)}x"
                       f"{max(multiple, w // multiple * multiple)})")
    return h, w


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.export")
    ap.add_argument("--model", required=True)
    ap.add_argument("--format", choices=sorted(EXPORTERS), default="stablehlo")
    ap.add_argument("--size", default="480x640", help="HxW")
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=None,
                    help="fixed batch size (default: symbolic); 1 for a device that runs "
                         "one query at a time (LiteRT's XNNPACK needs static shapes)")
    a = ap.parse_args(argv)
    if a.batch is not None and a.batch < 1:
        raise BadInput(f"--batch must be a positive integer, got {a.batch}")
    import asymloc_jax

    parse_size(a.size)  # malformed sizes before the model loads
    if os.path.isdir(a.out):
        raise BadInput(f"--out {a.out} is a folder; give a file path")
    if a.format == "opencv":  # a preset of another family, before any weights load
        from asymloc_jax.models import presets

        if a.model in presets.PRESETS and presets.PRESETS[a.model].family != "xfeat":
            raise BadInput(f"--format opencv takes XFeat-family models (cv2.XFeat); "
                           f"{a.model} is {presets.PRESETS[a.model].family}")
    ext = asymloc_jax.load_extractor(a.model)
    h, w = parse_size(a.size, ext.family.input_multiple)
    if a.format == "opencv" and ext.family.name != "xfeat":
        raise BadInput(f"--format opencv takes XFeat-family models (cv2.XFeat); "
                       f"{a.model} is {ext.family.name}")
    nb = (1 if a.format == "opencv" else 2) if a.batch is None else a.batch
    x = np.random.default_rng(0).uniform(0, 1, (nb, h, w, 1)).astype(np.float32)
    write, run = EXPORTERS[a.format]
    # written beside --out and renamed only once complete and checked against JAX: an
    # existing export at --out survives any failure
    try:
        with outputs.atomic_path(a.out) as tmp:
            write(ext, h, w, tmp, a.batch)
            got = run(tmp, x)
            ref = reference(a.format, ext, x)
            diff = max(float(np.max(np.abs(np.asarray(r) - np.asarray(g))))
                       for r, g in zip(ref, got))
            if not diff <= 1e-4:
                raise _Mismatch(diff)
    except ImportError as e:
        raise BadInput(str(e)) from None
    except _Mismatch as e:
        print(f"not written: the {a.format} export differs from the JAX forward by "
              f"{e.args[0]:.2e} (> 1e-4)", file=sys.stderr)
        return 1
    kind = "symbolic batch" if a.batch is None else f"batch {a.batch}"
    if a.format == "opencv":
        kind = (f"batch {nb}; load it with cv2.XFeat_create({a.out!r}, 2048, 0.05, "
                f"({w}, {h}))")
    print(f"wrote {a.out}: {a.model} at {h}x{w} as {a.format}, {kind}; max |diff| "
          f"vs JAX forward on a batch of {nb}: {diff:.2e}")
    return 0


class _Mismatch(Exception):
    pass


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.export"))
