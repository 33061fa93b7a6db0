"""Query-side latency where a device runs it: the teacher and the shipped XFeat-family
students through their ONNX exports (ONNX Runtime, 1 and 2 threads), beside the JAX
forward and `extract` end to end (image in, keypoints out), at 480x640, batch 1.

    python -m benchmarks.deployed [--models xfeat,asymloc-xfeat-s170k,...] [--rounds 30]
                                  [--keypoints 2048] [--runtimes jax,onnxruntime,litert]
                                  [--json-out FILE]

Every model and runtime is loaded and warmed first; then each round times every
(model, runtime) once, in turn, so a drift of this shared machine's speed hits all of
them alike. Reported: medians with the 25th-75th percentile, each model's median share
of the teacher's latency per runtime, and that share over its GMAC share (1.0: the
latency follows the FLOPs). `extract` is the public API on a uint8 image (grey
conversion, the jitted forward, NMS, top-k, descriptor sampling, host copies);
`extract - forward` is what the sparse stage costs on top of the network. LiteRT rows
(the TFLite export at a fixed batch of 1 through `ai_edge_litert`'s interpreter,
XNNPACK, 1 and 2 threads)
appear when the tflite extra is installed (its own ~2.4 GB environment,
requirements-tflite.txt, since its converter needs TensorFlow); ONNX Runtime rows when
the onnx extra is, and with it OpenCV rows: OpenCV 5's own `cv2.XFeat` on the
`export --format opencv` model, detectAndCompute end to end (docs/opencv.md). A model may also be a training workdir. `--runtimes jax` times the
JAX rows alone (no other runtime's thread pool in the process); ONNX Runtime's worker
threads are told not to spin between runs (`session.intra_op.allow_spinning = 0`), so
they do not eat into the next row's time in the interleaved rounds.
"""

import argparse
import json
import os
import statistics
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

import asymloc_jax
from asymloc_jax import data
from asymloc_jax.deploy import export
from asymloc_jax.models import presets
from benchmarks.common import header
from benchmarks.models import interleaved

MODELS = "xfeat,asymloc-xfeat-s170k,asymloc-xfeat-s100k,asymloc-xfeat-s50k"
H, W = 480, 640


def _ort_session(path, threads):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # an idle worker spinning for work would compete with the next row of the round
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return lambda x: sess.run(None, {name: x})


def _litert_interpreter(path, threads, x):
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_path=path, num_threads=threads)  # XNNPACK: LiteRT's default
    inp = it.get_input_details()[0]
    it.resize_tensor_input(inp["index"], x.shape)
    it.allocate_tensors()
    outs = [o["index"] for o in it.get_output_details()]

    def run():
        it.set_tensor(inp["index"], x)
        it.invoke()
        return [it.get_tensor(o) for o in outs]

    return run


RUNTIMES = ("jax", "onnxruntime", "litert", "opencv")


def runners(name, tmp, image, k, runtimes=RUNTIMES):
    """{runtime: zero-argument callable} for one model, for the runtime families in
    `runtimes` (jax: forward and extract; onnxruntime, litert: 1 and 2 threads)."""
    ext = asymloc_jax.load_extractor(name, max_num_keypoints=k)
    x = image.astype(np.float32)[None, :, :, None] / 255.0
    fam, net, v = ext.family, ext.net, ext.variables  # the extractor's own network
    def forward(x):
        d = fam.dense(net, net.apply(v, x))
        return d["score"], d["desc"]

    fwd = jax.jit(forward)
    xj = jnp.asarray(x)
    out = {"jax forward": lambda: jax.block_until_ready(fwd(xj)),
           "jax extract": lambda: ext.extract(image)} if "jax" in runtimes else {}
    if "onnxruntime" in runtimes:
        _onnx_rows(out, ext, name, tmp, x)
    if "litert" in runtimes:
        _litert_rows(out, ext, name, tmp, x)
    if "opencv" in runtimes:
        _opencv_rows(out, ext, name, tmp, image, k)
    return out


def _opencv_rows(out, ext, name, tmp, image, k):
    """OpenCV 5's own cv2.XFeat on the `--format opencv` export: detectAndCompute end to
    end (uint8 image in, cv2.KeyPoint list and descriptors out), 1 and 2 threads."""
    import cv2

    try:
        path = os.path.join(tmp, name.replace("/", "_") + ".opencv.onnx")
        export.export_opencv(ext, H, W, path, batch=1)
    except ImportError as e:
        print(f"# {name}: no OpenCV rows ({e})", file=sys.stderr)
        return
    det = cv2.XFeat_create(path, k, 0.05, (W, H))

    def run(t):
        cv2.setNumThreads(t)
        return det.detectAndCompute(image, None)

    for t in (1, 2):
        out[f"opencv xfeat {t} thread{'s' if t > 1 else ''}"] = lambda t=t: run(t)


def _onnx_rows(out, ext, name, tmp, x):
    try:
        path = os.path.join(tmp, name.replace("/", "_") + ".onnx")
        export.export_onnx(ext, H, W, path)
        for t in (1, 2):
            run = _ort_session(path, t)
            out[f"onnxruntime {t} thread{'s' if t > 1 else ''}"] = (
                lambda run=run: run(x))
    except ImportError as e:
        print(f"# {name}: no ONNX runtime rows ({e})", file=sys.stderr)


def _litert_rows(out, ext, name, tmp, x):
    try:
        path = os.path.join(tmp, name.replace("/", "_") + ".tflite")
        export.export_tflite(ext, H, W, path, batch=1)  # static: XNNPACK takes it all
        for t in (1, 2):
            out[f"litert {t} thread{'s' if t > 1 else ''}"] = _litert_interpreter(path, t, x)
    except ImportError as e:
        print(f"# {name}: no LiteRT rows ({e})", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default=MODELS, help="comma-separated names, workdirs or "
                    "label=workdir; the first is the reference (the teacher)")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--keypoints", type=int, default=2048)
    ap.add_argument("--runtimes", default=",".join(RUNTIMES),
                    help=f"comma-separated runtime families to time, of {', '.join(RUNTIMES)}")
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    families = a.runtimes.split(",")
    bad = sorted(set(families) - set(RUNTIMES))
    if bad:
        ap.error(f"--runtimes: unknown {bad}; known: {', '.join(RUNTIMES)}")
    src = dict(m.split("=", 1) if "=" in m else (m, m) for m in a.models.split(","))
    names = list(src)
    rng = np.random.default_rng(0)
    crop = data.random_crop(rng, data.ImageSource(None, "train").get(0), (H, W))
    image = (np.clip(crop, 0, 1) * 255).astype(np.uint8)
    fns, gmacs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            ext_info = asymloc_jax.load_extractor(src[n]).info
            gmacs[n] = presets.stats(ext_info["preset"])["gmacs_480x640"]
            for rt, fn in runners(src[n], tmp, image, a.keypoints, families).items():
                fns[(n, rt)] = (fn, ())
        times = interleaved(fns, a.rounds)
    runtimes = list(dict.fromkeys(rt for _, rt in fns))
    ref = names[0]
    print(header())
    print(f"480x640, batch 1, {a.rounds} interleaved rounds, {a.keypoints} keypoints; "
          f"ms median [25th-75th]; share = median over rounds of latency / {ref}'s\n")
    print("| model | GMACs | GMAC share | runtime | ms | share | share / GMAC share |")
    print("|---|---|---|---|---|---|---|")
    record = {"rounds": a.rounds, "size": [H, W], "keypoints": a.keypoints, "models": {}}
    for n in names:
        rec = record["models"].setdefault(n, {"gmacs": gmacs[n], "runtimes": {}})
        for rt in runtimes:
            if (n, rt) not in times:
                continue
            ts = np.array(times[(n, rt)]) * 1e3
            q1, med, q3 = np.percentile(ts, [25, 50, 75])
            share = statistics.median(np.array(times[(n, rt)]) / np.array(times[(ref, rt)]))
            gs = gmacs[n] / gmacs[ref]
            rec["runtimes"][rt] = {"ms": float(med), "q1": float(q1), "q3": float(q3),
                                   "share": float(share)}
            print(f"| {n} | {gmacs[n]:.2f} | {gs:.2f} | {rt} | {med:.1f} [{q1:.1f}-{q3:.1f}] "
                  f"| {share:.2f} | {share / gs:.2f} |")
    print("\n| model | extract - forward, ms (JAX) |\n|---|---|")
    for n in names:
        if (n, "jax extract") in times:
            d = np.median(np.array(times[(n, "jax extract")]) -
                          np.array(times[(n, "jax forward")])) * 1e3
            record["models"][n]["sparse_overhead_ms"] = float(d)
            print(f"| {n} | {d:.1f} |")
    if a.json_out:
        with open(a.json_out, "w") as f:
            json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
