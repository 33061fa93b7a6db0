"""OpenCV interop: cv2.KeyPoint lists and a cv2.Feature2D-like detectAndCompute object."""

from __future__ import annotations

import cv2
import numpy as np


def to_cv2(features, size=8.0):
    """features dict (api) -> (list[cv2.KeyPoint], float32 [N, D])."""
    kps = [cv2.KeyPoint(float(x), float(y), size, -1, float(s))
           for (x, y), s in zip(features["keypoints"], features["keypoint_scores"])]
    return kps, np.ascontiguousarray(features["descriptors"], np.float32)


class CV2Feature2D:
    """Duck-typed cv2.SIFT stand-in: detectAndCompute(image, mask) -> (kps, desc)."""

    def __init__(self, extractor, max_num_keypoints=None):
        self.extractor = extractor
        self.max_num_keypoints = max_num_keypoints

    def detectAndCompute(self, image, mask=None, *args, **kwargs):  # noqa: N802
        f = self.extractor.extract(image, self.max_num_keypoints)
        if mask is not None:
            k = np.round(f["keypoints"]).astype(int)
            h, w = mask.shape[:2]
            k[:, 0] = np.clip(k[:, 0], 0, w - 1)
            k[:, 1] = np.clip(k[:, 1], 0, h - 1)
            keep = mask[k[:, 1], k[:, 0]] > 0
            f = {**f, "keypoints": f["keypoints"][keep],
                 "keypoint_scores": f["keypoint_scores"][keep],
                 "descriptors": f["descriptors"][keep]}
        return to_cv2(f)

    def detect(self, image, mask=None):
        return self.detectAndCompute(image, mask)[0]

    def descriptorSize(self):  # noqa: N802
        return self.extractor.descriptor_dim

    def descriptorType(self):  # noqa: N802
        return cv2.CV_32F

    def defaultNorm(self):  # noqa: N802
        return cv2.NORM_L2
