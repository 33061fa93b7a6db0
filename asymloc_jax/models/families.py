"""Network families: how each one's raw output becomes a score map and a descriptor map.

Every family exposes the same view of a forward pass (`dense`), which is what extraction,
the losses and evaluation use:
    score   [B, Hs, Ws] keypoint score used for detection, cell (r, c) at image pixel
            (c + score_offset, r + score_offset) (stride 1 for all families);
    conf    [B, Hs, Ws] the detector confidence w in (0, 1) of the AsymLoc equations:
            SiLK: the sigmoid probability; cell families: 1 - p(dustbin) of the pixel's
            8x8 cell (the probability that the cell holds a keypoint), times XFeat's
            reliability (so the student's reliability head is distilled too);
    logits  the detector logits in the family's own form (SiLK: [B, Hs, Ws] sigmoid
            logits; cell families: [B, Hs/8, Ws/8, 65] softmax logits, dustbin last);
    desc    [B, Hd, Wd, D] L2-normalised, cell (r, c) at image pixel
            (desc_stride * c + desc_offset, ...), pixel-centre convention (geometry.py).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from asymloc_jax.nets import layers
from asymloc_jax.nets.silk import SiLKNet
from asymloc_jax.nets.superpoint import SuperPointNet
from asymloc_jax.nets.xfeat import XFeatNet


@dataclasses.dataclass(frozen=True)
class Family:
    name: str
    make: Callable
    input_multiple: int  # H and W must be multiples of this
    detector: str  # "sigmoid" or "cell"
    desc_stride: int
    desc_sampling: str  # default sampler for descriptors
    nms_radius: int
    threshold: float | None
    border: int
    # the extractor's default keypoint mode (subpixel=False is XFeat's exact-parity
    # mode). XFeat: chosen by measurement on the 328 `val` pairs, where refinement
    # raised the teacher pair's AUC@5 by 0.049 +- 0.019 (paired) and the 0.17M
    # student's query against the teacher's map by more. SiLK and SuperPoint keep
    # refinement on: no official weights here to measure with.
    subpixel: bool = True

    def offsets(self, net):
        """(score_offset, desc_offset) in image pixels."""
        if self.name == "silk":
            return float(net.offset), float(net.offset)
        return 0.0, (self.desc_stride - 1) / 2.0

    def dense(self, net, out):
        score_off, desc_off = self.offsets(net)
        extra = {}
        if self.detector == "sigmoid":
            score, logits = jax.nn.sigmoid(out["logits"]), out["logits"]
            conf = score
        else:
            logits = out["cell_logits"]
            score = layers.cell_scores(logits)
            dust = jax.lax.index_in_dim(jax.nn.softmax(logits, axis=-1), logits.shape[-1] - 1,
                                        -1, keepdims=False)
            cell_conf = 1.0 - dust
            if "reliability" in out:  # XFeat: keypoint probability x reliability
                cell_conf = cell_conf * out["reliability"]
                score = score * _up8(out["reliability"])
                extra["reliability"] = out["reliability"]
            conf = _up8(cell_conf)
        return {"score": score, "conf": conf, "logits": logits, "desc": out["descriptors"],
                "score_offset": score_off, "desc_offset": desc_off,
                "desc_stride": float(self.desc_stride), **extra}


def _up8(x):
    """[B, h, w] cell values -> [B, 8h, 8w] (nearest)."""
    return jnp.repeat(jnp.repeat(x, 8, axis=1), 8, axis=2)


FAMILIES = {
    "silk": Family("silk", SiLKNet, 1, "sigmoid", 1, "bilinear", 0, None, 0),
    "superpoint": Family("superpoint", SuperPointNet, 8, "cell", 8, "bilinear", 4, 0.005, 4),
    "xfeat": Family("xfeat", XFeatNet, 32, "cell", 8, "bicubic", 2, 0.05, 0),
}
