"""SuperPoint family: VGG encoder with three 2x max-poolings, 65-way cell detector, D-dim
descriptor head at 1/8 resolution.

Layout of the released model (DeTone et al. 2018): conv1a/b 64, pool, conv2a/b 64, pool,
conv3a/b 128, pool, conv4a/b 128, then convPa 3x3 -> 256, convPb 1x1 -> 65 (64 cells +
dustbin, last) and convDa 3x3 -> 256, convDb 1x1 -> D. 3x3 convs are padded by 1 and
followed by ReLU (no BatchNorm in the released weights; `batch_norm=True` adds it for
training small students). Map cell (r, c) covers pixels 8c..8c+7, so its centre is the
image point (8c + 3.5, 8r + 3.5).
"""

from __future__ import annotations

import flax.linen as nn

from asymloc_jax.sampling import l2_normalize
from asymloc_jax.nets.layers import batch_norm, conv


class SuperPointNet(nn.Module):
    """Call: images [B, H, W, 1] in [0, 1], H and W multiples of 8 ->
    {"cell_logits": [B, H/8, W/8, 65], "descriptors": [B, H/8, W/8, D] L2-normalised}.
    """

    widths: tuple = (64, 64, 128, 128)
    head_channels: int = 256
    desc_dim: int = 256
    use_batch_norm: bool = False

    @nn.compact
    def __call__(self, images, train: bool = False):
        x = images
        names = "1234"
        for i, ch in enumerate(self.widths):
            for s in "ab":
                x = conv(ch, 3, padding=1, name=f"conv{names[i]}{s}")(x)
                x = nn.relu(x)
                if self.use_batch_norm:
                    x = batch_norm(train, name=f"bn{names[i]}{s}")(x)
            if i < 3:
                x = nn.max_pool(x, window_shape=(2, 2), strides=(2, 2))
        p = nn.relu(conv(self.head_channels, 3, padding=1, name="convPa")(x))
        cell_logits = conv(65, 1, name="convPb")(p)
        d = nn.relu(conv(self.head_channels, 3, padding=1, name="convDa")(x))
        d = conv(self.desc_dim, 1, name="convDb")(d)
        desc = l2_normalize(d)
        return {"cell_logits": cell_logits, "descriptors": desc}
