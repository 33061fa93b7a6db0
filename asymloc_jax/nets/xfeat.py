"""XFeat family (Potje et al. 2024), the exact sparse-path architecture of docs/xfeat.md 2.

block4 has block3's width (the fusion sums x3, x4 and x5). Default widths give the official 657,910-parameter model; students shrink the widths and
keep the 64-D descriptor so they match the teacher with MNN. BasicLayer = conv (no bias)
-> BatchNorm (affine=False) -> ReLU. Input H, W must be multiples of 32.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax.sampling import l2_normalize
from asymloc_jax.nets import native
from asymloc_jax.nets.layers import (batch_norm, block_mean, conv, pointwise_conv, shifted_conv,
                                     space_to_depth)


def instance_norm(x, eps=1e-5):
    """Per-image, per-channel normalisation over (H, W), biased variance, no affine."""
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    d = x - mean
    # d * d, not d ** 2: the same in XLA, but exported to ONNX a Pow node, which ONNX
    # Runtime runs as a generic power at about 6 ms over a 480x640 image
    var = jnp.mean(d * d, axis=(1, 2), keepdims=True)
    return d / jnp.sqrt(var + eps)


def interp_matrix(n_out, n_in):
    """[n_out, n_in] 2-tap linear interpolation weights, align_corners=False, no antialias.

    Output sample i reads input coordinate (i + 0.5) * n_in / n_out - 0.5, clamped to
    [0, n_in - 1] (PyTorch's F.interpolate(..., mode="bilinear") convention).
    """
    src = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    lo = np.floor(src).astype(int)
    hi = np.minimum(lo + 1, n_in - 1)
    m = np.zeros((n_out, n_in), np.float32)
    np.add.at(m, (np.arange(n_out), lo), 1 - (src - lo))
    np.add.at(m, (np.arange(n_out), hi), src - lo)
    return m


def _upsample_axis(x, r, axis):
    """Integer-factor r bilinear upsampling of one axis (align_corners=False, clamped).

    Output sample r * i + k reads input coordinate i + o_k, o_k = (k + 0.5) / r - 0.5 in
    (-0.5, 0.5): a blend of x[i] with its previous (o_k < 0) or next (o_k > 0) sample,
    the image's edge sample repeated past its ends (= the coordinate clamp). Slices,
    one multiply-add per phase and an interleave: no gather, no matmul.
    """
    n = x.shape[axis]
    sl = functools.partial(jax.lax.slice_in_dim, x, axis=axis)
    prev = jnp.concatenate([sl(0, 1), sl(0, n - 1)], axis=axis)
    nxt = jnp.concatenate([sl(1, n), sl(n - 1, n)], axis=axis)
    phases = []
    for k in range(r):
        o = (k + 0.5) / r - 0.5
        phases.append(prev * -o + x * (1 + o) if o < 0 else x * (1 - o) + nxt * o)
    y = jnp.stack(phases, axis=axis + 1)
    return y.reshape(x.shape[:axis] + (n * r,) + x.shape[axis + 1:])


def upsample_bilinear(x, size, slices=False):
    """align_corners=False bilinear resize of [B, h, w, C] to (H, W) (no antialias).

    Two constant-matrix products; with `slices`, integer factors (XFeat's x2 and x4 at
    any input that is a multiple of 32) are per-phase blends of shifted slices instead
    (`_upsample_axis`), 5x faster under XLA on CPU. Neither needs the batch size as a
    constant (symbolic-batch ONNX/StableHLO export).
    """
    _, h, w, _ = x.shape
    if slices and size[0] % h == 0:
        x = _upsample_axis(x, size[0] // h, 1)
    else:
        x = jnp.einsum("Hh,bhwc->bHwc", interp_matrix(size[0], h), x)
    if slices and size[1] % w == 0:
        return _upsample_axis(x, size[1] // w, 2)
    return jnp.einsum("Ww,bhwc->bhWc", interp_matrix(size[1], w), x)


class BasicLayer(nn.Module):
    features: int
    kernel: int = 3
    stride: int = 1
    shifted_small_convs: bool = True
    native_convs: str = "auto"
    fast_glue: bool = False

    @nn.compact
    def __call__(self, x, train=False):
        pad = 1 if self.kernel == 3 else 0
        # XLA's CPU convolution is slow with few channels: the native kernel for 3x3
        # layers of at most 40 channels (nets/native.py), else shifted-slice sums for
        # 1-4 input channels, else (fast_glue) 1x1 layers as matmuls, else XLA's own.
        fn = None
        if self.kernel == 3 and native.use_kernel(self.native_convs, x.shape[-1],
                                                  self.features):
            fn = native.small_conv
        elif self.shifted_small_convs and x.shape[-1] <= 4:
            fn = shifted_conv
        elif self.kernel == 1 and self.fast_glue:
            fn = pointwise_conv
        x = conv(self.features, self.kernel, self.stride, pad, bias=False, name="conv",
                 conv_fn=fn)(x)
        x = batch_norm(train, affine=False, name="bn")(x)
        return nn.relu(x)


class XFeatNet(nn.Module):
    """Call: images [B, H, W, C] (C = 1 or 3, any scale) ->
    {"feats": [B, H/8, W/8, D] not normalised,
     "descriptors": [B, H/8, W/8, D] L2-normalised,
     "cell_logits": [B, H/8, W/8, 65] (dustbin last),
     "reliability": [B, H/8, W/8] sigmoid heatmap}.
    """

    block1: tuple = (4, 8, 8, 24)
    block2: int = 24
    block3: int = 64
    block5: int = 128
    fusion: int = 64
    head: int = 64
    kpt_head: int = 64
    desc_dim: int = 64
    # shifted-slice sums for the 1-4 channel convolutions (faster on CPU; export turns
    # this off so edge runtimes see plain Conv ops)
    shifted_small_convs: bool = True
    # the compiled few-channel CPU convolution (nets/native.py) for the 3x3 layers of at
    # most 40 input and 8-40 output channels (XFeat's stem and block2, the students'
    # small layers): "auto" (where it builds), "native" (raise where it cannot), "xla"
    # (never; exports and multi-device training use this)
    native_convs: str = "auto"
    # XLA-on-CPU formulations of the glue between the layers, same results up to float
    # reassociation: 1x1 convolutions as matmuls, the stem's 4x4 average pool as slice
    # sums, the fusion's x2 / x4 upsampling as slice blends (exports turn this off, so
    # edge runtimes see Conv / AveragePool and the matrix upsampling they were timed on)
    fast_glue: bool = True
    # "xfeat": the official full-resolution stem (block1: four 3x3 layers at H, H/2, H/2,
    # H/4, 1-8 channels there); "s2d": a latency stem, the image's 4x4 pixel blocks as
    # 16 channels at H/4 (space_to_depth) then `stem_convs` 3x3 layers of block1[-1]
    # channels there (0: none), plus the same linear skip (a 1x1 conv of the 16
    # channels). Nothing runs at H or H/2, where small-channel convolutions are
    # memory-bound on a CPU.
    stem: str = "xfeat"
    stem_convs: int = 2
    # Layer counts (XFeat's: 2, 3, 3, 2, 2, 3). Fewer layers make a student designed
    # for latency: each layer has a cost that does not shrink with its channels on a
    # CPU (benchmarks/README.md), and the small-channel H/4 layers are the slowest per
    # MAC. block4_layers / block5_layers count the 3x3 layers (block5_3, the 1x1
    # projection, always follows); the head counts are the hidden 1x1 layers.
    block2_layers: int = 2
    block4_layers: int = 3
    block5_layers: int = 3
    fusion_layers: int = 2
    head_layers: int = 2
    kpt_layers: int = 3
    # the keypoint branch is the teacher's, frozen: it reads only the image's 8x8 pixel
    # blocks (not the backbone), so with the teacher's widths (kpt_head 64, 3 layers) and
    # variables (copied in at a fresh start, train/trainer.py) the student's cell logits
    # are the teacher's by construction. Run in inference mode (running BatchNorm
    # statistics) under stop_gradient, so no loss or update moves it.
    kpt_frozen: bool = False

    @nn.compact
    def __call__(self, images, train: bool = False):
        counts = {"block2_layers": (self.block2_layers, 0), "block4_layers": (self.block4_layers, 1),
                  "block5_layers": (self.block5_layers, 1), "fusion_layers": (self.fusion_layers, 0),
                  "head_layers": (self.head_layers, 0), "kpt_layers": (self.kpt_layers, 0)}
        for key, (n, least) in counts.items():
            if not isinstance(n, int) or n < least:
                raise ValueError(f"{key} must be an integer >= {least}, got {n!r}")
        # grey images pass as they are (a mean over one channel is an exported no-op
        # that ONNX Runtime still runs over the whole image)
        x = images if images.shape[-1] == 1 else jnp.mean(images, axis=-1, keepdims=True)
        x = jax.lax.stop_gradient(instance_norm(x))
        b1 = self.block1
        native.check_mode(self.native_convs)
        Layer = functools.partial(BasicLayer, shifted_small_convs=self.shifted_small_convs,
                                  native_convs=self.native_convs, fast_glue=self.fast_glue)
        pw = pointwise_conv if self.fast_glue else None
        if self.stem == "xfeat":
            y = x
            for i, (ch, st) in enumerate(zip(b1, (1, 2, 1, 2))):
                y = Layer(ch, 3, st, name=f"block1_{i}")(y, train)
            s = (block_mean(x, 4) if self.fast_glue
                 else nn.avg_pool(x, window_shape=(4, 4), strides=(4, 4)))
        elif self.stem == "s2d":
            if self.stem_convs < 0:
                raise ValueError(f"stem_convs must be >= 0, got {self.stem_convs}")
            y = s = space_to_depth(x, 4)
            for i in range(self.stem_convs):
                y = Layer(b1[-1], 3, 1, name=f"stem_{i}")(y, train)
            y = y if self.stem_convs else 0.0  # 0 layers: the linear skip alone
        else:
            raise ValueError(f"unknown XFeat stem {self.stem!r}; known: xfeat, s2d")
        s = conv(b1[-1], 1, name="skip1", conv_fn=pw)(s)
        x2 = y + s
        for i in range(self.block2_layers):
            x2 = Layer(self.block2, 3, 1, name=f"block2_{i}")(x2, train)
        x3 = Layer(self.block3, 3, 2, name="block3_0")(x2, train)
        x3 = Layer(self.block3, 3, 1, name="block3_1")(x3, train)
        x3 = Layer(self.block3, 1, 1, name="block3_2")(x3, train)
        x4 = Layer(self.block3, 3, 2, name="block4_0")(x3, train)
        for i in range(1, self.block4_layers):
            x4 = Layer(self.block3, 3, 1, name=f"block4_{i}")(x4, train)
        x5 = Layer(self.block5, 3, 2, name="block5_0")(x4, train)
        for i in range(1, self.block5_layers):
            x5 = Layer(self.block5, 3, 1, name=f"block5_{i}")(x5, train)
        x5 = Layer(self.block3, 1, 1, name="block5_3")(x5, train)
        size = x3.shape[1:3]
        up = functools.partial(upsample_bilinear, size=size, slices=self.fast_glue)
        f = x3 + up(x4) + up(x5)
        for i in range(self.fusion_layers):
            f = Layer(self.fusion, 3, 1, name=f"fusion_{i}")(f, train)
        feats = conv(self.desc_dim, 1, name="fusion_2", conv_fn=pw)(f)
        h = feats
        for i in range(self.head_layers):
            h = Layer(self.head, 1, 1, name=f"heatmap_{i}")(h, train)
        reliability = jax.nn.sigmoid(conv(1, 1, name="heatmap_2", conv_fn=pw)(h))
        reliability = jax.lax.index_in_dim(reliability, 0, -1, keepdims=False)
        k = space_to_depth(x, 8)
        kpt_train = train and not self.kpt_frozen
        for i in range(self.kpt_layers):
            k = Layer(self.kpt_head, 1, 1, name=f"keypoint_{i}")(k, kpt_train)
        cell_logits = conv(65, 1, name="keypoint_3", conv_fn=pw)(k)
        if self.kpt_frozen:
            cell_logits = jax.lax.stop_gradient(cell_logits)
        desc = l2_normalize(feats)
        return {"feats": feats, "descriptors": desc, "cell_logits": cell_logits,
                "reliability": reliability}


# torch state-dict prefix -> (flax module path, kind); see docs/xfeat.md 5.
def torch_key_map(net: XFeatNet):
    """[(torch_prefix, flax_name, kind)] with kind 'basic' (conv+BN) or 'conv' (biased)."""
    m = [("skip1.1", "skip1", "conv")]
    m += [(f"block1.{i}", f"block1_{i}", "basic") for i in range(4)]
    m += [(f"block2.{i}", f"block2_{i}", "basic") for i in range(2)]
    m += [(f"block3.{i}", f"block3_{i}", "basic") for i in range(3)]
    m += [(f"block4.{i}", f"block4_{i}", "basic") for i in range(3)]
    m += [(f"block5.{i}", f"block5_{i}", "basic") for i in range(4)]
    m += [(f"block_fusion.{i}", f"fusion_{i}", "basic") for i in range(2)]
    m += [("block_fusion.2", "fusion_2", "conv")]
    m += [(f"heatmap_head.{i}", f"heatmap_{i}", "basic") for i in range(2)]
    m += [("heatmap_head.2", "heatmap_2", "conv")]
    m += [(f"keypoint_head.{i}", f"keypoint_{i}", "basic") for i in range(3)]
    m += [("keypoint_head.3", "keypoint_3", "conv")]
    return m


def variables_from_state_dict(sd, net: XFeatNet | None = None):
    """numpy state dict (torch layout) -> Flax variables {'params', 'batch_stats'}."""
    import numpy as np

    net = net or XFeatNet()
    params, stats = {}, {}
    for tkey, fname, kind in torch_key_map(net):
        if kind == "conv":
            params[fname] = {"kernel": np.transpose(sd[f"{tkey}.weight"], (2, 3, 1, 0)),
                             "bias": sd[f"{tkey}.bias"]}
        else:
            params[fname] = {"conv": {"kernel": np.transpose(
                sd[f"{tkey}.layer.0.weight"], (2, 3, 1, 0))}}
            stats[fname] = {"bn": {"mean": sd[f"{tkey}.layer.1.running_mean"],
                                   "var": sd[f"{tkey}.layer.1.running_var"]}}
    def to_j(t):
        return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), t)

    return {"params": to_j(params), "batch_stats": to_j(stats)}
