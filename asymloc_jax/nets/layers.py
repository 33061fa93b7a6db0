"""Shared Flax (Linen) building blocks and the analytic MAC counter.

Why Linen and not NNX: every network here is used as a pure function
`apply(variables, images)` at the jit boundary (teacher as frozen data, student params
as the differentiated argument, BatchNorm statistics as an explicit collection), which is
exactly Linen's calling convention; the torch weight mapping is also stated for Linen
in docs/xfeat.md. NNX would need split/merge around every call for the same result.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def conv(features, kernel, stride=1, padding=0, bias=True, name=None, conv_fn=None):
    """Conv with explicit symmetric padding (never XLA 'SAME', which pads (0, 1)).

    conv_fn: an implementation with lax.conv_general_dilated's signature (default: that);
    the parameters and the module stay a plain nn.Conv either way.
    """
    p = ((padding, padding), (padding, padding))
    return nn.Conv(features, (kernel, kernel), strides=(stride, stride), padding=p,
                   use_bias=bias, name=name, conv_general_dilated=conv_fn)


def check_plain_conv(name, lhs_dilation, rhs_dilation, feature_group_count):
    """The conv_general_dilated hooks here (shifted, pointwise, native) compute neither
    dilated nor grouped convolutions: refuse them by the hook's name."""
    for d in (lhs_dilation, rhs_dilation):
        if d is not None and any(v != 1 for v in d):
            raise ValueError(f"{name} supports no dilation")
    if feature_group_count != 1:
        raise ValueError(f"{name} supports no grouped convolution")


def shifted_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                 dimension_numbers=None, feature_group_count=1, precision=None):
    """lax.conv_general_dilated for NHWC x HWIO with very few input channels, written as
    a sum of kh * kw * Cin shifted (strided) slices times weight rows.

    XLA's CPU convolution is slow on 1-4 channel full-resolution inputs (XFeat's first two
    layers: ~20x and ~3x slower than this); the sum is one fused elementwise loop. Same
    result up to float reassociation; use it only where Cin is tiny.
    """
    del dimension_numbers, precision  # Flax passes NHWC / HWIO numbers
    check_plain_conv("shifted_conv", lhs_dilation, rhs_dilation, feature_group_count)
    kh, kw, cin, _ = rhs.shape
    sy, sx = window_strides
    x = jnp.pad(lhs, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    ho = (x.shape[1] - kh) // sy + 1
    wo = (x.shape[2] - kw) // sx + 1
    out = None
    for dy in range(kh):
        for dx in range(kw):
            sl = jax.lax.slice(x, (0, dy, dx, 0),
                               (x.shape[0], dy + (ho - 1) * sy + 1, dx + (wo - 1) * sx + 1,
                                cin), (1, sy, sx, 1))
            for c in range(cin):
                term = jax.lax.slice_in_dim(sl, c, c + 1, axis=3) * rhs[dy, dx, c]
                out = term if out is None else out + term
    return out


def pointwise_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                   dimension_numbers=None, feature_group_count=1, precision=None):
    """lax.conv_general_dilated for a 1x1, stride-1, unpadded NHWC x HWIO convolution,
    written as one matmul over the channel axis (XLA's CPU dot runs a 60x80x64 -> 64
    layer in about 0.5 ms where its convolution takes 0.8; benchmarks/README.md)."""
    del dimension_numbers, precision
    if rhs.shape[:2] != (1, 1) or tuple(window_strides) != (1, 1):
        raise ValueError(f"pointwise_conv needs a 1x1 stride-1 kernel, got {rhs.shape[:2]} "
                         f"stride {tuple(window_strides)}")
    if isinstance(padding, str) or any(v != 0 for p in padding for v in p):
        raise ValueError(f"pointwise_conv needs zero padding, got {padding!r}")
    check_plain_conv("pointwise_conv", lhs_dilation, rhs_dilation, feature_group_count)
    return jnp.dot(lhs, rhs[0, 0])


def block_mean(x, block):
    """[B, H, W, C] -> [B, H/b, W/b, C], the mean of each b x b block (= nn.avg_pool with
    window and stride b), as sums of b row slices then b column slices: about 6x faster
    than XLA's CPU reduce-window over a 480x640 image."""
    b, h, w, c = x.shape
    if h % block or w % block:
        raise ValueError(f"block_mean needs H, W multiples of {block}, got {h}x{w}")
    y = x.reshape(b, h // block, block, w * c)
    y = sum(y[:, :, i] for i in range(block))
    y = y.reshape(b, h // block, w // block, block, c)
    return sum(y[:, :, :, i] for i in range(block)) / (block * block)


def batch_norm(train, affine=True, name=None):
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                        use_scale=affine, use_bias=affine, name=name)


def space_to_depth(x, block=8):
    """[B, H, W, C] -> [B, H/b, W/b, b*b*C], channel = (dy * b + dx) * C + c."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // block, block, w // block, block, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // block, w // block, block * block * c)


def depth_to_space(x, block=8):
    """[B, h, w, b*b] -> [B, h*b, w*b] with channel = dy * b + dx."""
    bsz, h, w, _ = x.shape
    x = x.reshape(bsz, h, w, block, block).transpose(0, 1, 3, 2, 4)
    return x.reshape(bsz, h * block, w * block)


def cell_scores(cell_logits, block=8):
    """65-way cell logits [B, h, w, b*b+1] -> full-res keypoint probability [B, H, W]."""
    # static slice (not x[..., :-1], which becomes a gather under a symbolic batch)
    p = jax.nn.softmax(cell_logits, axis=-1)
    p = jax.lax.slice_in_dim(p, 0, p.shape[-1] - 1, axis=-1)
    return depth_to_space(p, block)


def count_macs(module, variables, input_shape):
    """Analytic multiply-accumulates of every nn.Conv / nn.Dense in a forward pass.

    Traces the network with `jax.eval_shape` (nothing is computed) and sums
    out_h * out_w * out_c * in_c * kh * kw / groups over the convolutions it meets.
    """
    total = [0]

    def interceptor(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        mod = context.module
        if context.method_name == "__call__" and isinstance(mod, (nn.Conv, nn.Dense)):
            x = args[0]
            if isinstance(mod, nn.Conv):
                kh, kw = mod.kernel_size
                cin = x.shape[-1] // mod.feature_group_count
                total[0] += int(np.prod(out.shape[:-1])) * out.shape[-1] * cin * kh * kw
            else:
                total[0] += int(np.prod(out.shape[:-1])) * out.shape[-1] * x.shape[-1]
        return out

    def run(v, x):
        with nn.intercept_methods(interceptor):
            return module.apply(v, x)

    jax.eval_shape(run, variables, jax.ShapeDtypeStruct(input_shape, jnp.float32))
    return total[0]


def param_count(params):
    return int(sum(np.prod(p.shape) for p in jax.tree.leaves(params)))
