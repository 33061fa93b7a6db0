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


# -- OpenCV 5's own XFeat detector (cv2.XFeat_create): the contract is in deploy/export.py

def _input_size(image):
    h, w = image.shape[:2]
    h2, w2 = (h // 32) * 32, (w // 32) * 32
    if h2 == 0 or w2 == 0:
        raise ValueError(f"image {h}x{w} is smaller than XFeat's minimum 32x32")
    return h2, w2


class OpenCVXFeat:
    """An extractor that runs a model inside OpenCV's own `cv2.XFeat` (ONNX through
    cv::dnn): what an OpenCV application gets from `export --format opencv`.

    Each image is resized to its size floored to multiples of 32 (the JAX extractors'
    preprocessing) and run by a cv2.XFeat whose inputSize is that size; the model is
    exported once per size into `folder` (atomically, reused). `extract(image, k)`
    returns the package's feature dict: keypoints (x, y) float32, cv2.KeyPoint.pt mapped
    back to the image's pixels (x_in = (x + 0.5) r - 0.5), keypoint_scores (response),
    descriptors [K, 64] float32, image_size (w, h)."""

    def __init__(self, model, folder, *, max_num_keypoints=2048, threshold=0.05):
        import asymloc_jax

        self.name = model
        self.extractor = asymloc_jax.load_extractor(model)
        from asymloc_jax.deploy.export import opencv_fn

        opencv_fn(self.extractor)  # refuses other families now
        self.folder = folder
        self.max_num_keypoints = int(max_num_keypoints)
        self.threshold = float(threshold)
        self.descriptor_dim = self.extractor.descriptor_dim
        self.info = {"runtime": "opencv", **self.extractor.info}
        self._detectors = {}

    def fingerprint(self):
        from asymloc_jax.deploy.feature_cache import extractor_fingerprint

        return f"opencv-{extractor_fingerprint(self.extractor)}-{self.threshold:g}"

    def model_path(self, h, w):
        """The OpenCV-format export of the model at h x w (written on first use)."""
        import os

        from asymloc_jax import outputs
        from asymloc_jax.deploy.export import export_opencv

        path = os.path.join(self.folder, f"{self.fingerprint()}-{h}x{w}.onnx")
        if not os.path.exists(path):
            with outputs.atomic_path(path) as tmp:
                export_opencv(self.extractor, h, w, tmp, batch=1)
        return path

    def _detector(self, h, w, k):
        key = (h, w, k)
        if key not in self._detectors:
            self._detectors[key] = cv2.XFeat_create(self.model_path(h, w), k,
                                                    self.threshold, (w, h))
        return self._detectors[key]

    def extract(self, image, max_num_keypoints=None):
        from asymloc_jax.models.extractor import _to_gray_float

        k = self.max_num_keypoints if max_num_keypoints is None else int(max_num_keypoints)
        x = _to_gray_float(image)
        u8 = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
        h, w = _input_size(u8)
        # resized here to the size the model was exported at (as the JAX extractors do),
        # so OpenCV's own aspect-keeping resize and padding are the identity
        small = u8 if (h, w) == u8.shape else cv2.resize(u8, (w, h),
                                                         interpolation=cv2.INTER_LINEAR)
        kps, desc = self._detector(h, w, k).detectAndCompute(small, None)
        n = len(kps)
        desc = np.zeros((0, self.descriptor_dim), np.float32) if desc is None else desc
        r = np.array([u8.shape[1] / w, u8.shape[0] / h], np.float32)
        xy = np.array([kp.pt for kp in kps], np.float32).reshape(n, 2)
        return {"keypoints": (xy + 0.5) * r - 0.5,  # the pixel-centre convention
                "keypoint_scores": np.array([kp.response for kp in kps], np.float32),
                "descriptors": np.ascontiguousarray(desc, np.float32).reshape(n, -1),
                "image_size": np.array([u8.shape[1], u8.shape[0]], np.int64)}

    def extract_batch(self, images, max_num_keypoints=None):
        return [self.extract(im, max_num_keypoints) for im in images]

    __call__ = extract
