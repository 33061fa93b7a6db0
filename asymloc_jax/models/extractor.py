"""Public API: `load_extractor(name_or_workdir, **options).extract(image)`.

Output dict (NumPy; LightGlue-style keys):
    keypoints        [K, 2] float32 (x, y) in INPUT-image pixels, pixel-centre convention
                     (centre of the top-left pixel = (0, 0))
    keypoint_scores  [K] float32
    descriptors      [K, D] float32, L2-normalised
    image_size       [2] int64 (w, h) of the input image
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from asymloc_jax import extraction
from asymloc_jax.models import multiscale
from asymloc_jax.extraction import split_dense
from asymloc_jax.models import presets
from asymloc_jax.models import registry
from asymloc_jax.models import xfeat as xfeat_lib

_RAISE = registry.RAISE


def _to_gray_float(image, name="image"):
    """HxW / HxWx{1,3,4} uint8|uint16|float -> HxW float32 in [0, 1] (host)."""
    if not isinstance(image, np.ndarray):
        image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ValueError(f"{name} must be HxW or HxWx3 (got shape {image.shape})")
    if image.size == 0 or min(image.shape[:2]) < 1:
        raise ValueError(f"{name} is empty (shape {image.shape})")
    if image.dtype == np.uint8:
        x = image.astype(np.float32) / 255.0
    elif image.dtype == np.uint16:
        x = image.astype(np.float32) / 65535.0
    elif np.issubdtype(image.dtype, np.floating):
        x = image.astype(np.float32)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains NaN or Inf values")
    else:
        raise ValueError(f"{name} has unsupported dtype {image.dtype}; use uint8 or float")
    if x.ndim == 3:
        x = x[..., :3] @ np.array([0.2125, 0.7154, 0.0721], np.float32)
    return x


def _keypoint_budget(k):
    """max_num_keypoints as a positive int; 1.5, True, 0 or -3 are refused, not cast."""
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"max_num_keypoints must be a positive integer, got {k!r} "
                         f"({type(k).__name__})")
    if k <= 0:
        raise ValueError(f"max_num_keypoints must be positive, got {k}")
    return int(k)


class Extractor:
    """Keypoints + descriptors for any preset, shipped student or trained workdir."""

    def __init__(self, name, variables, *, max_num_keypoints=4096, resize=None,
                 resize_max=None,
                 nms_radius=None, border=None, threshold=_RAISE, subpixel=None,
                 dense_fn=None, info=None, max_compiled_shapes=64, scales=(1.0,),
                 scale_budget="score", scale_nms=0.0, rotations=(0.0,)):
        self.name = name
        self.scales = check_scales(scales)
        self.rotations = check_rotations(rotations)
        self.scale_budget = multiscale.check_budget(scale_budget)
        self.scale_nms = multiscale.check_radius(scale_nms)
        self.preset = presets.get_preset(name) if name in presets.PRESETS else None
        self.net, self.family = presets.build(info["preset"] if info else name)
        self.variables = variables
        self.max_num_keypoints = _keypoint_budget(max_num_keypoints)
        self.resize = resize  # scale the longer side to exactly this
        self.resize_max = resize_max  # only shrink images whose longer side exceeds it
        fam = self.family
        self.nms_radius = fam.nms_radius if nms_radius is None else nms_radius
        self.border = fam.border if border is None else border
        self.threshold = fam.threshold if threshold is _RAISE else threshold
        self.subpixel = fam.subpixel if subpixel is None else bool(subpixel)
        self.info = info or {}
        self._dense_fn = dense_fn
        self._fns = {}
        # Each new (keypoint budget, batch shape) compiles once. A long run over photos
        # of many sizes would otherwise accumulate executables without bound (about 165
        # memory maps each on CPU; Linux's vm.max_map_count is often 65530, past which
        # LLVM fails with "Cannot allocate memory"). Past this many, the compiled
        # functions are dropped (jax.clear_caches(), process-wide) and rebuilt on demand.
        self.max_compiled_shapes = int(max_compiled_shapes)
        if self.max_compiled_shapes < 1:
            raise ValueError(f"max_compiled_shapes must be >= 1, got {max_compiled_shapes}")
        self._shapes = set()

    @property
    def _official_xfeat(self):
        """XFeat-family models go through XFeat's own detectAndCompute path (exact parity
        with subpixel=False; refined keypoints with subpixel=True)."""
        return self.family.name == "xfeat" and self._dense_fn is None

    @property
    def descriptor_dim(self):
        return self.net.desc_dim

    # -- the jitted per-shape batch function ----------------------------------------
    def _batch_fn(self, k):
        if k in self._fns:
            return self._fns[k]
        fam, net = self.family, self.net
        if self._official_xfeat:
            def one(v, img):
                return xfeat_lib.detect_and_compute(v, img[..., None], top_k=k,
                                                    threshold=self.threshold, net=net,
                                                    pixel_centre=True,
                                                    subpixel=self.subpixel)

            fn = jax.jit(jax.vmap(one, in_axes=(None, 0)))
        else:
            dense_fn = self._dense_fn or (lambda v, x: fam.dense(net, net.apply(v, x)))

            def batch(v, imgs):
                per, consts = split_dense(dense_fn(v, imgs[..., None]))

                def one(d):
                    return extraction.sparse_from_dense(
                        {**d, **consts}, k=k, nms_radius=self.nms_radius,
                        border=self.border, threshold=self.threshold,
                        desc_sampling=fam.desc_sampling, subpixel=self.subpixel)

                return jax.vmap(one)(per)

            fn = jax.jit(batch)
        self._fns[k] = fn
        return fn

    def _note_shape(self, key):
        if key in self._shapes:
            return
        if len(self._shapes) >= self.max_compiled_shapes:
            self._fns.clear()
            self._shapes.clear()
            jax.clear_caches()
        self._shapes.add(key)

    def _resize_factor(self, h, w):
        """The factor `resize` / `resize_max` apply to an h x w input (1 when unset)."""
        if self.resize:
            return self.resize / max(h, w)
        if self.resize_max and max(h, w) > self.resize_max:
            return self.resize_max / max(h, w)
        return 1.0

    def _prepare(self, image, apply_resize=True):
        x = _to_gray_float(image)
        h, w = x.shape
        s = self._resize_factor(h, w) if apply_resize else 1.0
        m = self.family.input_multiple
        if self._official_xfeat:
            m = 1  # XFeat resizes to multiples of 32 itself (bilinear, floor), as upstream
        # Floor to the family's multiple, as XFeat itself does (400x600 -> 384x576).
        h2 = max(m, int(h * s) // m * m) if m > 1 else max(1, int(round(h * s)))
        w2 = max(m, int(w * s) // m * m) if m > 1 else max(1, int(round(w * s)))
        if self.family.name == "silk":
            min_side = 2 * self.net.offset + 1
            if min(h2, w2) < min_side:
                raise ValueError(f"image {h}x{w} is too small for {self.name} (needs at "
                                 f"least {min_side}x{min_side} pixels)")
        if (h2, w2) != (h, w):
            interp = cv2.INTER_AREA if h2 < h else cv2.INTER_LINEAR
            x = cv2.resize(x, (w2, h2), interpolation=interp)
        return x, (w / w2, h / h2), (w, h)

    def check(self, image, name=None):
        """Raises ValueError naming `name` if this model cannot extract from `image`
        (bad shape / dtype / values, or smaller than the network's minimum after
        resizing); returns None. Lets a folder run skip one bad image instead of
        failing a whole batch."""
        pre = f"{name}: " if name else ""
        try:
            x, _, (w, h) = self._prepare(image)
        except ValueError as e:
            raise ValueError(f"{pre}{e}") from None
        if self.family.name == "xfeat" and min(x.shape) < 32:
            raise ValueError(f"{pre}image {h}x{w} is smaller than XFeat's minimum 32x32 "
                             f"(after resizing: {x.shape[0]}x{x.shape[1]})")
        small = min(self.scales)
        if self.family.name == "xfeat" and round(min(x.shape) * small) < 32:
            raise ValueError(f"{pre}image {h}x{w} at scale {small} is smaller than "
                             f"XFeat's minimum 32x32")

    def extract_batch(self, images, max_num_keypoints=None):
        """Several images (any sizes; same-size ones share one compiled call). With
        several `scales`, see _multi_scale."""
        k = _keypoint_budget(self.max_num_keypoints if max_num_keypoints is None
                             else max_num_keypoints)
        if self.scales != (1.0,) or self.rotations != (0.0,):
            return self._multi_scale(images, k)
        return self._single_scale(images, k)

    def _multi_scale(self, images, k):
        """Features from every view (s, a), s in self.scales, a in self.rotations: the
        image resized by s (area interpolation down, bilinear up), then rotated by a
        degrees (rotate_view), extracted by the jitted single-scale path, its keypoints
        mapped back to the input's pixels (pixel-centre convention: x_in = (x_s + 0.5) *
        w_in / w_s - 0.5 after undoing the rotation; a rotated view keeps only keypoints
        that fall at least ROTATION_MARGIN px inside the image), then merged by
        deploy/multiscale.merge: scale_budget "score" extracts every view with budget k
        and keeps the k best scores of the union, "equal" gives each view k / V;
        scale_nms r > 0 drops a keypoint within r input pixels of a stronger one of
        another view (0 keeps every duplicate, each with its view's descriptor)."""
        grey = [_to_gray_float(im, f"image {i}") for i, im in enumerate(images)]
        views = [(s, a) for s in self.scales for a in self.rotations]
        budgets = multiscale.per_scale_budgets(k, len(views), self.scale_budget)
        per_view = []
        for (s, a), ks in zip(views, budgets):
            scaled, backs = [], []
            for x in grey:
                h, w = x.shape
                f = s * self._resize_factor(h, w)  # resize / resize_max, then the scale
                hs, ws = max(1, int(round(h * f))), max(1, int(round(w * f)))
                interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
                xs = x if (hs, ws) == (h, w) else cv2.resize(x, (ws, hs),
                                                             interpolation=interp)
                xr, back = rotate_view(xs, a)
                scaled.append(xr)
                backs.append((back, ws, hs))
            per_view.append((self._single_scale(scaled, ks, apply_resize=False), backs))
        out = []
        for i, x in enumerate(grey):
            h, w = x.shape
            kps, scores, descs = [], [], []
            for feats, backs in per_view:
                f = feats[i]
                back, ws, hs = backs[i]
                kp, keep = f["keypoints"], slice(None)
                if back is not None:
                    kp = kp @ back[:, :2].T.astype(np.float32) + back[:, 2].astype(np.float32)
                    m = ROTATION_MARGIN
                    keep = ((kp[:, 0] >= m) & (kp[:, 0] <= ws - 1 - m) & (kp[:, 1] >= m)
                            & (kp[:, 1] <= hs - 1 - m))
                    kp = kp[keep]
                kps.append((kp + 0.5) * np.array([w / ws, h / hs], np.float32) - 0.5)
                scores.append(f["keypoint_scores"][keep])
                descs.append(f["descriptors"][keep])
            kp, sc, de = multiscale.merge(kps, scores, descs, k, budget=self.scale_budget,
                                          nms_radius=self.scale_nms)
            out.append({"keypoints": kp, "keypoint_scores": sc, "descriptors": de,
                        "image_size": np.array([w, h], np.int64)})
        return out

    def _single_scale(self, images, k, apply_resize=True):
        prepared = [self._prepare(im, apply_resize) for im in images]
        results = [None] * len(images)
        groups = {}
        for i, (x, _, _) in enumerate(prepared):
            groups.setdefault(x.shape, []).append(i)
        for shape, idx in groups.items():
            batch = jnp.asarray(np.stack([prepared[i][0] for i in idx]))
            self._note_shape((k, batch.shape))
            out = jax.device_get(self._batch_fn(k)(self.variables, batch))
            for j, i in enumerate(idx):
                _, (sx, sy), (w, h) = prepared[i]
                m = out["mask"][j]
                kp = out["keypoints"][j][m]
                # pixel-centre rescale back to the input image
                kp = (kp + 0.5) * np.array([sx, sy], np.float32) - 0.5
                results[i] = {"keypoints": kp.astype(np.float32),
                              "keypoint_scores": out["scores"][j][m].astype(np.float32),
                              "descriptors": out["descriptors"][j][m].astype(np.float32),
                              "image_size": np.array([w, h], np.int64)}
        return results

    def extract(self, image, max_num_keypoints=None):
        """One HxW or HxWx3 NumPy image -> features dict (see module docstring)."""
        return self.extract_batch([image], max_num_keypoints)[0]

    __call__ = extract


ROTATION_MARGIN = 4.0  # px: a rotated view's keypoints nearer the image edge are dropped


def rotate_view(x, degrees):
    """x [H, W] float32 rotated by `degrees` (counter-clockwise as displayed) about
    its centre onto a canvas that holds all of it (zeros outside) -> (rotated [H', W'],
    back [2, 3] float64 affine mapping rotated pixels to x's pixels, pixel-centre
    convention), or (x, None) for 0 degrees. Multiples of 90 degrees are exact
    (np.rot90); others interpolate bilinearly."""
    a = float(degrees) % 360.0
    if a == 0.0:
        return x, None
    h, w = x.shape
    if a in (90.0, 180.0, 270.0):
        q = int(a // 90)
        xr = np.ascontiguousarray(np.rot90(x, q))
        # np.rot90 k=1: out[i, j] = x[j, W-1-i]; as (x, y): rotated (u, v) -> (W-1-v, u)
        back = {1: [[0, -1, w - 1], [1, 0, 0]],
                2: [[-1, 0, w - 1], [0, -1, h - 1]],
                3: [[0, 1, 0], [-1, 0, h - 1]]}[q]
        return xr, np.array(back, np.float64)
    fwd = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), a, 1.0)
    c, s = abs(fwd[0, 0]), abs(fwd[0, 1])
    w2, h2 = int(np.ceil(w * c + h * s)), int(np.ceil(w * s + h * c))
    fwd[0, 2] += (w2 - 1) / 2.0 - (w - 1) / 2.0
    fwd[1, 2] += (h2 - 1) / 2.0 - (h - 1) / 2.0
    xr = cv2.warpAffine(x, fwd, (w2, h2), flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return xr, cv2.invertAffineTransform(fwd)


def _numbers(values, name, what):
    """'1,0.5' or a sequence -> a non-empty tuple of floats; else ValueError naming it."""
    if isinstance(values, str):
        values = [t for t in values.replace(" ", "").split(",") if t]
    try:
        vals = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of {what}, got {values!r}") from None
    if not vals:
        raise ValueError(f"{name} is empty")
    return vals


def check_rotations(rotations):
    """A tuple of finite angles in degrees, no two equal modulo 360; anything else is
    refused naming the value."""
    vals = _numbers(rotations, "rotations", "angles in degrees")
    if not all(np.isfinite(v) for v in vals):
        raise ValueError(f"rotations must be finite, got {list(vals)}")
    if len({v % 360.0 for v in vals}) != len(vals):
        raise ValueError(f"rotations has a repeated angle (modulo 360): {list(vals)}")
    return vals


def check_scales(scales):
    """A tuple of positive finite floats (the first need not be 1); anything else is
    refused naming the value."""
    vals = _numbers(scales, "scales", "numbers")
    bad = [v for v in vals if not (np.isfinite(v) and v > 0)]
    if bad:
        raise ValueError(f"scales must be positive and finite, got {bad[0]!r} in "
                         f"{list(vals)}")
    if len(set(vals)) != len(vals):
        raise ValueError(f"scales has a repeated value: {list(vals)}")
    return vals


def load_extractor(name_or_workdir, weights=_RAISE, **options):
    """Returns an `Extractor`.

    Args:
      name_or_workdir: a preset name (`python -m asymloc_jax.models`), a shipped student
        name, or a training workdir.
      weights: for presets without shipped weights: a path to official weights
        (SiLK .ckpt, SuperPoint .pth, XFeat .pt) or None for RANDOM weights (explicit
        only, never silent).
      **options: max_num_keypoints, resize, resize_max, nms_radius, border, threshold,
        subpixel, max_compiled_shapes, scales (e.g. (1, 0.7071, 0.5, 1.4142): a
        multi-scale map, see Extractor._multi_scale), rotations (degrees, e.g. (0, 45,
        -45): a map extracted at several in-plane rotations as well, one view per
        scale and rotation), scale_budget ("score" or "equal") and scale_nms (pixels;
        0 keeps duplicates across views).
    """
    preset, variables, info = registry.resolve(name_or_workdir, weights)
    return Extractor(preset, variables, info=info, **options)
