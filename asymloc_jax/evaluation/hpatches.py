"""HPatches-format data: loader (with the SiLK/SuperPoint resize protocols) and a generator
of synthetic HPatches-format sequences from photos with known homographies.

Layout: one folder per sequence holding 1.<ext> ... N.<ext> (ppm, pgm, png, jpg) and the
text files H_1_k (3x3, maps image-1 pixels to image k), as in HPatches and the Oxford
affine sets (the boat pair: 1.pgm, 2.pgm, H_1_2).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from asymloc_jax import data, geometry

EXTS = (".ppm", ".pgm", ".png", ".jpg", ".jpeg")


def _find_image(seq_dir, idx):
    for e in EXTS:
        p = os.path.join(seq_dir, f"{idx}{e}")
        if os.path.exists(p):
            return p
    return None


def list_pairs(root, alteration="all"):
    """[(seq, k, path1, pathk, H_1_k path)] for every sequence folder below root."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"HPatches folder {root!r} does not exist")
    out = []
    for seq in sorted(os.listdir(root)):
        d = os.path.join(root, seq)
        if not os.path.isdir(d):
            continue
        if alteration != "all" and not seq.startswith(alteration + "_"):
            continue
        p1 = _find_image(d, 1)
        if p1 is None:
            raise FileNotFoundError(f"sequence {d}: image 1 (1.ppm / 1.png ...) is missing")
        ks = sorted(int(f[4:]) for f in os.listdir(d) if f.startswith("H_1_") and
                    f[4:].isdigit())
        if not ks:
            raise FileNotFoundError(f"sequence {d}: no H_1_k ground-truth files")
        imgs = sorted(int(os.path.splitext(f)[0]) for f in os.listdir(d)
                      if os.path.splitext(f)[1].lower() in EXTS
                      and os.path.splitext(f)[0].isdigit())
        orphans = [k for k in imgs if k > 1 and k not in ks]
        if orphans:
            raise FileNotFoundError(
                f"sequence {d}: image(s) {orphans} have no H_1_k ground truth "
                f"(H_1_{orphans[0]} is missing)")
        for k in ks:
            pk = _find_image(d, k)
            if pk is None:
                raise FileNotFoundError(f"sequence {d}: image {k} is missing but H_1_{k} "
                                        "exists")
            out.append((seq, k, p1, pk, os.path.join(d, f"H_1_{k}")))
    if not out:
        raise ValueError(f"no HPatches-format sequences below {root!r}")
    return out


def check_pairs(pairs):
    """Reads and checks every pair's ground truth before any image is matched; raises
    ValueError naming every bad H file (unreadable, not 3x3, non-finite, degenerate)."""
    sizes, bad = {}, []
    for seq, k, p1, pk, hp in pairs:
        if p1 not in sizes:
            img = cv2.imread(p1, cv2.IMREAD_GRAYSCALE)
            if img is None:
                bad.append(f"{p1}: unreadable image")
                sizes[p1] = None
                continue
            sizes[p1] = (img.shape[1], img.shape[0])
        if sizes[p1] is None:
            continue
        try:
            read_homography(hp, image_size=sizes[p1])
        except ValueError as e:
            bad.append(str(e))
    if bad:
        raise ValueError(f"{len(bad)} bad ground-truth file(s): " + "; ".join(bad))


def read_homography(h_path, image_size=None):
    """The 3x3 homography of a text file (HPatches / Oxford layout), checked by
    geometry.check_homography for an image of `image_size` (width, height)."""
    try:
        H = np.loadtxt(h_path)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read homography {h_path}: {e}") from e
    if H.size != 9:
        raise ValueError(f"homography {h_path} holds {H.size} numbers, not 3x3")
    return geometry.check_homography(H.reshape(3, 3), name=h_path, image_size=image_size)


def _resize_factor(h, w, resize):
    if resize == "short480":
        s = 480.0 / min(h, w)
        return s, s, int(round(h * s)), int(round(w * s))
    if resize == "none":
        return 1.0, 1.0, h, w
    if resize == "480x640":
        return 640.0 / w, 480.0 / h, 480, 640
    raise ValueError(f"unknown resize {resize!r} (short480, 480x640, none)")


def load_pair(p1, pk, h_path, resize="short480"):
    """(img1 [H, W] float, imgk, H_1_k adapted to the resized images, (W, H) of img1)."""
    i1, ik = data.read_image(p1), data.read_image(pk)
    H = read_homography(h_path, image_size=(i1.shape[1], i1.shape[0]))

    def rs(img):
        h, w = img.shape
        sx, sy, h2, w2 = _resize_factor(h, w, resize)
        if (h2, w2) != (h, w):
            img = cv2.resize(img, (w2, h2), interpolation=cv2.INTER_AREA)
        return img, (w2 / w, h2 / h)

    i1, s1 = rs(i1)
    ik, sk = rs(ik)
    H = np.asarray(geometry.resize_homography(H, s1, sk), np.float64)
    return i1, ik, H, (i1.shape[1], i1.shape[0])


def write_synthetic(root, images, names, *, pairs_per_seq=5, seed=0, size=(480, 640),
                    homography=None, seqs_per_image=1):
    """Writes HPatches-format sequences v_<name> from photos under known homographies.

    With seqs_per_image > 1 each photo gives that many sequences v_<name>-<k> (a new random
    crop and new homographies each), so a few photos give a larger evaluation set.
    """
    import jax

    homography = homography or dict(scale=(0.7, 1.0), tilt=0.3, rotation=0.3)
    rng = np.random.default_rng(seed)
    jobs = [(img, name if seqs_per_image == 1 else f"{name}-{k}")
            for img, name in zip(images, names) for k in range(seqs_per_image)]
    for img, name in jobs:
        d = os.path.join(root, f"v_{name}")
        os.makedirs(d, exist_ok=True)
        base = data.random_crop(rng, img, size)
        cv2.imwrite(os.path.join(d, "1.png"), np.round(base * 255).astype(np.uint8))
        for k in range(2, pairs_per_seq + 2):
            key = jax.random.key(int(rng.integers(1 << 30)))
            H = np.asarray(geometry.sample_homography(key, size, **homography), np.float64)
            warped = cv2.warpPerspective(base, H, (size[1], size[0]), flags=cv2.INTER_LINEAR)
            cv2.imwrite(os.path.join(d, f"{k}.png"), np.round(warped * 255).astype(np.uint8))
            np.savetxt(os.path.join(d, f"H_1_{k}"), H)
    return root
