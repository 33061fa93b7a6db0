"""A compiled CPU kernel for few-channel convolutions, called from XLA through jax.ffi.

XLA's CPU convolution is slow when both channel counts are small: XFeat's full-resolution
stem (4 -> 8 and 8 -> 8 channels at 240x320, 8 -> 24 at 120x160), its 24-channel block2,
and the students' 8-40 channel layers. `kernels/small_conv.cc` computes those 3x3 layers
directly, one 8-float register per 8 output channels per pixel, sharing rows with XLA's
intra-op thread pool (benchmarks/README.md has the timings).

The kernel is C++ against the XLA FFI headers that ship with jaxlib; it is compiled with
the machine's C++ compiler on first use (about 5 s) into a cache folder
($ASYMLOC_CACHE_DIR, else $XDG_CACHE_HOME/asymloc_jax, else ~/.cache/asymloc_jax), keyed by
the source, jaxlib's version, the compiler, the flags and the CPU (it is built for the
machine's own instruction set, -march=native), and written atomically, so concurrent processes never read half a
library. `small_conv` has `lax.conv_general_dilated`'s signature (nn.Conv's hook): the
forward runs the kernel on CPU and `lax.conv` on any other platform, and the backward is
`lax.conv`'s, so training through it works as through a plain convolution.

Mode (XFeatNet.native_convs): "auto" uses the kernel when JAX's default backend is the
CPU and the kernel builds, and says once, in the log, when it falls back to XLA; "native" raises where it cannot build; "xla" never
uses it (exports to ONNX / TFLite / StableHLO do this: a custom call does not travel;
so does training over several devices, since a custom call has no SPMD partitioning
rule and XLA would gather the sharded batch to run it).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax.nets.layers import check_plain_conv

log = logging.getLogger(__name__)

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "kernels", "small_conv.cc")
TARGET = "asymloc_small_conv"
MODES = ("auto", "native", "xla")
FLAGS = ("-O3", "-march=native", "-std=c++17", "-fPIC", "-shared", "-w")
MAX_CIN, COUT_STEP, MAX_COUT = 40, 8, 40


class NativeKernelError(RuntimeError):
    """The kernel could not be built or loaded (no compiler, a compile error)."""


def cache_dir():
    d = os.environ.get("ASYMLOC_CACHE_DIR")
    if not d:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        d = os.path.join(base, "asymloc_jax")
    return os.path.join(d, "kernels")


def _compiler():
    env = os.environ.get("CXX")
    if env:
        if not shutil.which(env):
            raise NativeKernelError(f"CXX={env!r} is not an executable")
        return env
    cxx = shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if not cxx:
        raise NativeKernelError("no C++ compiler found (set CXX, or install g++)")
    return cxx


def _cpu_id():
    """The CPU's model and instruction-set flags (-march=native builds for them)."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "Features"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def library_path():
    """Build (once) and return the kernel's shared library; NativeKernelError on failure."""
    import jaxlib

    cxx = _compiler()
    with open(SOURCE, "rb") as f:
        src = f.read()
    key = hashlib.sha256(b"\0".join([src, jaxlib.__version__.encode(), cxx.encode(),
                                     " ".join(FLAGS).encode(), platform.machine().encode(),
                                     _cpu_id().encode()])).hexdigest()[:16]
    out = os.path.join(cache_dir(), f"small_conv-{key}.so")
    if os.path.exists(out):
        return out
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=os.path.dirname(out))
    os.close(fd)
    cmd = [cxx, *FLAGS, "-I", jax.ffi.include_dir(), SOURCE, "-o", tmp]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise NativeKernelError(f"compiling {SOURCE} failed ({' '.join(cmd)}):\n"
                                    f"{r.stderr[-2000:]}")
        os.replace(tmp, out)  # atomic: a reader sees no library or a whole one
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


@functools.lru_cache(maxsize=None)
def _registered():
    """Build, load and register the FFI target once; returns (ok, reason)."""
    import ctypes

    try:
        path = library_path()
        lib = ctypes.cdll.LoadLibrary(path)
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.AsymlocSmallConv),
                                    platform="cpu")
    except (NativeKernelError, OSError) as e:
        return False, str(e)
    return True, ""


def available():
    """(True, '') when the kernel is built and registered, else (False, why)."""
    return _registered()


def without_kernel(net):
    """`net` with the kernel off (exports, multi-device training); None stays None."""
    if net is not None and getattr(net, "native_convs", "xla") != "xla":
        return net.clone(native_convs="xla")
    return net


def check_mode(mode):
    if mode not in MODES:
        raise ValueError(f"unknown native_convs mode {mode!r}; known: {', '.join(MODES)}")


@functools.lru_cache(maxsize=None)
def _warn_fallback(why):
    log.warning("native small-conv kernel unavailable, using XLA's convolution: %s", why)


def use_kernel(mode, cin, cout):
    """Whether a conv of cin -> cout channels runs the native kernel under `mode`."""
    check_mode(mode)
    if mode == "xla" or not supports(cin, cout):
        return False
    if mode == "auto" and jax.default_backend() != "cpu":
        return False  # a GPU / TPU runs XLA's own convolution well; nothing to build
    ok, why = available()
    if not ok:
        if mode == "native":
            raise NativeKernelError(f"native_convs='native' but the kernel is unavailable: {why}")
        _warn_fallback(why)
    return ok


def supports(cin, cout):
    """The shapes the kernel is written for (larger channel counts: XLA is fast there)."""
    return cin <= MAX_CIN and cout % COUT_STEP == 0 and COUT_STEP <= cout <= MAX_COUT


def _out_size(n, k, s, lo, hi):
    return (n + lo + hi - k) // s + 1


def _ffi_forward(x, w, strides, padding):
    """x [..., H, W, Cin], w [KH, KW, Cin, Cout] -> [..., Ho, Wo, Cout] (zero padding)."""
    (pt, pb), (pl, pr) = padding
    kh, kw, _, cout = w.shape
    ho = _out_size(x.shape[-3], kh, strides[0], pt, pb)
    wo = _out_size(x.shape[-2], kw, strides[1], pl, pr)
    out = jax.ShapeDtypeStruct((*x.shape[:-3], ho, wo, cout), jnp.float32)
    call = jax.ffi.ffi_call(TARGET, out, vmap_method="expand_dims")
    return call(x.astype(jnp.float32), w.astype(jnp.float32), stride_y=np.int64(strides[0]),
                stride_x=np.int64(strides[1]), pad_top=np.int64(pt), pad_left=np.int64(pl))


def _xla(x, w, strides, padding):
    return jax.lax.conv_general_dilated(x, w, strides, padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x, w, strides, padding):
    return jax.lax.platform_dependent(x, w, cpu=lambda x, w: _ffi_forward(x, w, strides, padding),
                                      default=lambda x, w: _xla(x, w, strides, padding))


def _conv_fwd(x, w, strides, padding):
    return _conv(x, w, strides, padding), (x, w)


def _conv_bwd(strides, padding, res, g):
    x, w = res
    _, vjp = jax.vjp(lambda x, w: _xla(x, w, strides, padding), x, w)
    return vjp(g)


_conv.defvjp(_conv_fwd, _conv_bwd)


def small_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
               dimension_numbers=None, feature_group_count=1, precision=None):
    """lax.conv_general_dilated for NHWC x HWIO, float32, few channels (see `supports`),
    run by the native kernel on CPU. Same result up to float reassociation. vmap over the
    input is supported; over the weights (an ensemble) it raises at run time ("batched
    weights"): use native_convs="xla" there."""
    del dimension_numbers, precision  # Flax passes NHWC / HWIO numbers
    check_plain_conv("small_conv", lhs_dilation, rhs_dilation, feature_group_count)
    if isinstance(padding, str):
        raise ValueError("small_conv needs explicit padding pairs, not " + repr(padding))
    if not supports(rhs.shape[2], rhs.shape[3]):
        raise ValueError(f"small_conv does not support {rhs.shape[2]} -> {rhs.shape[3]} "
                         f"channels (Cin <= {MAX_CIN}, Cout a multiple of {COUT_STEP} "
                         f"up to {MAX_COUT})")
    ok, why = available()
    if not ok:
        raise NativeKernelError(why)
    padding = tuple((int(a), int(b)) for a, b in padding)
    if any(v < 0 for p in padding for v in p):
        raise ValueError(f"small_conv supports no negative padding, got {padding}")
    return _conv(lhs, rhs, tuple(int(s) for s in window_strides), padding).astype(lhs.dtype)
