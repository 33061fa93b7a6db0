"""SiLK family: VGG-style, VALID 3x3 convs at full resolution, sigmoid detector.

Layer order per block conv -> ReLU -> BatchNorm (docs/silk.md 1.2). The shared feature
feeds a detector head (3x3 conv-ReLU-BN, 1x1 conv-BN -> 1 logit) and a descriptor head
(3x3 conv-ReLU-BN, 1x1 conv-BN -> D). Output maps are (H - 2k) x (W - 2k) with k the
number of 3x3 convs on a head's path, and map cell (r, c) sits at image pixel (c + k, r + k)
(pixel-centre convention, see geometry.py): `SiLKNet.offset`.
"""

from __future__ import annotations

import flax.linen as nn
import jax

from asymloc_jax.sampling import l2_normalize
from asymloc_jax.nets.layers import batch_norm, conv


class SiLKNet(nn.Module):
    """Call: images [B, H, W, 1] float in [0, 1] ->
    {"logits": [B, H-2k, W-2k] detector logits,
     "descriptors": [B, H-2k, W-2k, D] L2-normalised}.
    """

    channels: tuple = (64, 64, 128, 128)
    convs_per_block: int = 2
    lat_channels: int = 128
    desc_channels: int = 128
    desc_dim: int = 128
    residual: bool = False
    padding: int = 0  # 0: VALID (released SiLK); 1: same-size maps (the padded variant)

    @property
    def offset(self) -> int:
        return 0 if self.padding else len(self.channels) * self.convs_per_block + 1

    @nn.compact
    def __call__(self, images, train: bool = False):
        x = images
        for bi, ch in enumerate(self.channels):
            block_in = x
            for ci in range(self.convs_per_block):
                x = conv(ch, 3, padding=self.padding, name=f"b{bi}_{ci}_conv")(x)
                x = nn.relu(x)
                x = batch_norm(train, name=f"b{bi}_{ci}_bn")(x)
            if self.residual and block_in.shape[-1] == ch:
                k = 0 if self.padding else self.convs_per_block
                x = x + (block_in[:, k:-k, k:-k] if k else block_in)
        d = conv(self.lat_channels, 3, padding=self.padding, name="det1_conv")(x)
        d = batch_norm(train, name="det1_bn")(nn.relu(d))
        d = batch_norm(train, name="det2_bn")(conv(1, 1, name="det2_conv")(d))
        e = conv(self.desc_channels, 3, padding=self.padding, name="desc1_conv")(x)
        e = batch_norm(train, name="desc1_bn")(nn.relu(e))
        e = batch_norm(train, name="desc2_bn")(conv(self.desc_dim, 1, name="desc2_conv")(e))
        desc = l2_normalize(e)
        return {"logits": jax.lax.index_in_dim(d, 0, -1, keepdims=False), "descriptors": desc}


def scores(out):
    """Detector probability map [B, h, w] from a SiLKNet output."""
    return jax.nn.sigmoid(out["logits"])
