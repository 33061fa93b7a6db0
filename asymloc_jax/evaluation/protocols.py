"""The homography protocols `evaluate compare` and `evaluate hpatches` run, by name
(`--protocol`): what a pair's images go through and which numbers are reported.

| name | images | keypoints | estimator | reported | source |
|---|---|---|---|---|---|
| `asymloc` | each at its own size | 2,048 | OpenCV RANSAC 3 px | acc@1/3/5, AUC@5, MMA@3 | this project's real benchmark |
| `xfeat` | each at its own size | 4,096 | OpenCV MAGSAC++ (`USAC_MAGSAC`) 3 px | MHA@3/5/7 (acc@3/5/7), MMA@3 | XFeat (Potje et al., CVPR 2024), its HPatches evaluation (docs/xfeat.md) |
| `silk` | short side resized to 480 (area-averaged) | 2,048 | OpenCV RANSAC 3 px | AUC@1/3/5 px, MMA@3 | SiLK (Gleize et al., ICCV 2023) and glue-factory's HPatches: short side 480, AUC of the mean corner error (shared docs/evaluation.md 3.2) |

Every protocol matches by mutual nearest neighbours and scores the mean corner error
over the four image corners (the SuperPoint convention, (w - 1, h - 1)); `--keypoints`
overrides a protocol's budget (for budget sweeps). Pose pairs keep the
project's pose protocol (essential matrix, RANSAC, AUC of max(rotation, translation)
error) under every name; only their keypoint budget follows the protocol.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from asymloc_jax.cli import BadInput


@dataclasses.dataclass(frozen=True)
class Protocol:
    name: str
    keypoints: int
    short_side: int | None    # None: each image at its own size
    estimator: str            # "ransac" | "magsac"
    ransac_px: float
    metrics: tuple            # the planar metrics reported (stats.values names)
    headline: tuple           # the planar metrics of the headline table
    source: str

    def describe(self):
        size = "each image at its own size" if self.short_side is None else \
            f"short side resized to {self.short_side}"
        est = {"ransac": "OpenCV RANSAC", "magsac": "OpenCV MAGSAC++"}[self.estimator]
        return (f"protocol `{self.name}`: {size}; MNN; {est} {self.ransac_px:g} px; "
                f"mean corner error; source: {self.source}")


PROTOCOLS = {p.name: p for p in [
    Protocol("asymloc", 2048, None, "ransac", 3.0,
             ("acc@1", "acc@3", "acc@5", "auc@5", "mma@3"), ("auc@5", "acc@3", "mma@3"),
             "this project's real benchmark"),
    Protocol("xfeat", 4096, None, "magsac", 3.0, ("acc@3", "acc@5", "acc@7", "mma@3"),
             ("acc@3", "acc@5", "acc@7"), "XFeat (Potje et al. 2024), HPatches MHA@3/5/7"),
    Protocol("silk", 2048, 480, "ransac", 3.0, ("auc@1", "auc@3", "auc@5", "mma@3"),
             ("auc@1", "auc@3", "auc@5"),
             "SiLK (Gleize et al. 2023) / glue-factory, HPatches AUC@1/3/5 at short side 480"),
]}

def get(name):
    if name not in PROTOCOLS:
        raise BadInput(f"unknown --protocol {name!r}; choose from {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def scale_matrix(sx, sy):
    """Pixel coordinates of an image resized by (sx, sy), pixel-centre convention:
    x' = (x + 0.5) sx - 0.5."""
    return np.array([[sx, 0, 0.5 * (sx - 1)], [0, sy, 0.5 * (sy - 1)], [0, 0, 1]],
                    np.float64)


def resize_short_side(img, short):
    """(image with its short side resized to `short`, aspect kept and area-averaged when
    shrinking, S [3, 3] mapping the original's pixels to the resized one's)."""
    h, w = img.shape[:2]
    s = short / min(h, w)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(img, (nw, nh), interpolation=interp)
    return out, scale_matrix(nw / w, nh / h)


def resize_to(img, size):
    """(image resized to size = (w, h), area-averaged; S [3, 3] as resize_short_side)."""
    h, w = img.shape[:2]
    out = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    return out, scale_matrix(size[0] / w, size[1] / h)


def resizer(spec):
    """What a protocol does to each image before extraction, as img -> (img', S): None
    (each image at its own size), an int (the short side resized to it, resize_short_side)
    or (w, h) (every image resized to that size, resize_to)."""
    if spec is None:
        return None
    if isinstance(spec, int):
        return lambda img: resize_short_side(img, spec)
    return lambda img: resize_to(img, spec)
