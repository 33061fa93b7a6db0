"""The benchmark sets `evaluate compare` runs: which pairs, with which ground truth.

    sets.load("real", shared)  -> [PlanarSet(hpatches-sample), PlanarSet(oxford-affine),
                                   PlanarSet(boat), PoseSet(strecha)]
    sets.load("val", shared, cache_dir) -> [PlanarSet(val)]

* **real planar** (homographies): `data/hpatches-sample` (2 HPatches sequences, 10 pairs),
  `data/oxford-affine` (bark, trees, ubc, wall; 20 pairs), `data/boat` (1 pair): image 1
  of a sequence against each image k, ground truth `H_1_k` (image-1 pixels -> image k).
* **real pose** (Strecha fountain-P11, Herz-Jesus-P25, castle-P30; 180 pairs):
  `data/strecha/pairs_with_gt.txt`, the SuperGlue 38-field format (name0 name1 rot0 rot1
  K0 K1 T_0to1, T_0to1 mapping camera-0 to camera-1 coordinates).
* **val** (the fast, low-noise check): one synthetic pair per `val` photo of
  `data/photos` (328 pairs, 240x320 crops under homographies of scale 0.7-1.0, tilt and
  rotation +-0.3 rad, seed 0), written once into `<cache_dir>/val-pairs`.
* **images** (`--images DIR`): the val protocol on a folder of the user's own photos,
  one pair per image file (`images_set`); `synthetic_set` does it for any photo list.

The HPatches layout (`list_pairs`, `read_homography`, `write_synthetic`): one folder per
sequence holding 1.<ext> ... N.<ext> (ppm, pgm, png, jpg) and the text files H_1_k (3x3,
image-1 pixels -> image k), as in HPatches and the Oxford affine sets.

Every image and ground-truth file is opened and checked when a set is loaded, before any
model runs: a missing or unreadable image, a malformed pairs line or an unusable
homography / pose is refused as `BadInput` naming the file (and line).
Images are evaluated at their own resolution (keypoints in input pixels, the
pixel-centre convention of `asymloc_jax.geometry`).
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import numpy as np

from asymloc_jax import data, geometry
from asymloc_jax.cli import BadInput

BENCHES = ("real", "val", "planar", "pose")  # real = planar + pose


@dataclasses.dataclass(frozen=True)
class PlanarPair:
    seq: str        # sequence folder name, e.g. "v_churchill", "bark"
    k: int          # image k of the sequence against image 1
    path1: str
    pathk: str
    H: np.ndarray   # [3, 3] float64, image-1 pixels -> image-k pixels


@dataclasses.dataclass(frozen=True)
class PosePair:
    scene: str      # e.g. "fountain-P11"
    name0: str      # as in the pairs file (relative to the set's root)
    name1: str
    path0: str
    path1: str
    K0: np.ndarray  # [3, 3] intrinsics of image 0 at its stored resolution
    K1: np.ndarray
    T_0to1: np.ndarray  # [4, 4] camera-0 -> camera-1 coordinates


@dataclasses.dataclass(frozen=True)
class PlanarSet:
    name: str
    pairs: tuple    # PlanarPair
    kind: str = "planar"


@dataclasses.dataclass(frozen=True)
class PoseSet:
    name: str
    pairs: tuple    # PosePair
    kind: str = "pose"

    def scenes(self):
        return list(dict.fromkeys(p.scene for p in self.pairs))


# ----------------------------------------------------------------------------- the HPatches layout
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


# ----------------------------------------------------------------------------- sets
def _check_image(path, what):
    if not os.path.isfile(path):
        raise BadInput(f"{what}: image {path} does not exist")
    if cv2.imread(path, cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
        raise BadInput(f"{what}: image {path} cannot be decoded")


def planar_set(name, root):
    """Every (1, k) pair of the HPatches-layout sequences below `root`, ground truth read
    and checked (hpatches.check_pairs)."""
    try:
        listed = list_pairs(root)
        check_pairs(listed)
    except (OSError, ValueError) as e:
        raise BadInput(f"{name} set {root}: {e}") from None
    pairs = []
    for seq, k, p1, pk, hp in listed:
        _check_image(pk, f"{name} set")
        w, h = _size(p1)
        pairs.append(PlanarPair(seq, k, p1, pk, read_homography(hp, (w, h))))
    return PlanarSet(name, tuple(pairs))


def _size(path):
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise BadInput(f"image {path} cannot be decoded")
    return img.shape[1], img.shape[0]


def boat_set(folder):
    """The Oxford boat pair (img1.pgm, img2.pgm, H1to2p) as a one-pair planar set."""
    p1, p2, hp = (os.path.join(folder, f) for f in ("img1.pgm", "img2.pgm", "H1to2p"))
    for p in (p1, p2):
        _check_image(p, "boat set")
    if not os.path.isfile(hp):
        raise BadInput(f"boat set: ground truth {hp} does not exist")
    try:
        H = read_homography(hp, _size(p1))
    except ValueError as e:
        raise BadInput(f"boat set: {e}") from None
    return PlanarSet("boat", (PlanarPair("boat", 2, p1, p2, H),))


def read_pose_pairs(path, root):
    """SuperGlue 38-field pairs file -> [PosePair]; a malformed line is refused naming
    `path:line` (field count, a non-number, non-finite values, K not an upper-triangular
    intrinsic matrix with positive focal lengths, T_0to1 not a rigid transform)."""
    if not os.path.isfile(path):
        raise BadInput(f"pairs file {path} does not exist")
    out = []
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        where = f"{path}:{i + 1}"
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 38:
            raise BadInput(f"{where}: expected 38 fields (name0 name1 rot0 rot1 K0 K1 "
                           f"T_0to1), got {len(fields)}")
        try:
            v = np.array(fields[4:], np.float64)
            rots = int(fields[2]), int(fields[3])
        except ValueError:
            raise BadInput(f"{where}: fields 3-38 must be numbers") from None
        if not np.all(np.isfinite(v)):
            raise BadInput(f"{where}: non-finite value")
        if rots != (0, 0):
            raise BadInput(f"{where}: rot0 / rot1 {rots} are not supported (0 0 only)")
        K0, K1, T = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:].reshape(4, 4)
        for name, K in (("K0", K0), ("K1", K1)):
            if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0) \
                    or K[2, 2] != 1:
                raise BadInput(f"{where}: {name} is not an intrinsic matrix "
                               f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {K.ravel().tolist()}")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(R) - 1) > 1e-4 \
                or np.any(T[3] != [0, 0, 0, 1]):
            raise BadInput(f"{where}: T_0to1 is not a rigid transform (rotation not "
                           "orthonormal or last row not 0 0 0 1)")
        p0, p1 = os.path.join(root, fields[0]), os.path.join(root, fields[1])
        for p in (p0, p1):
            _check_image(p, where)
        scene = fields[0].split("/")[0] if "/" in fields[0] else os.path.basename(root)
        out.append(PosePair(scene, fields[0], fields[1], p0, p1, K0, K1, T))
    if not out:
        raise BadInput(f"pairs file {path} lists no pairs")
    return out


def strecha_set(folder):
    return PoseSet("strecha", tuple(read_pose_pairs(
        os.path.join(folder, "pairs_with_gt.txt"), folder)))


VAL_SIZE = (240, 320)


def _written_once(root, write):
    """`write(tmp)` into a temporary folder renamed to `root` when complete; a complete
    `root` is kept as it is (an interrupted write is redone)."""
    import shutil

    if not os.path.exists(os.path.join(root, "COMPLETE")):
        tmp = root + f".tmp{os.getpid()}"
        try:
            write(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        with open(os.path.join(tmp, "COMPLETE"), "w") as f:
            f.write("complete\n")
        if os.path.exists(root):  # an interrupted earlier write
            shutil.rmtree(root)
        os.replace(tmp, root)
    return root


def synthetic_set(name, files, root, seed=0):
    """The val protocol on any photo list: one synthetic HPatches-format pair per file
    (240x320 crops under homographies of scale 0.7-1.0, tilt and rotation +-0.3 rad,
    `seed`), pair i named f"{i:03d}_{stem}", written once into `root`; a file that does
    not decode is refused naming it, before any model runs."""
    def write(tmp):
        imgs = []
        for f in files:
            try:
                imgs.append(data.read_image(f))
            except (ValueError, OSError) as e:
                raise BadInput(f"{name} set: {f} cannot be read ({e})") from None
        names = [f"{i:03d}_{os.path.splitext(os.path.basename(f))[0]}"
                 for i, f in enumerate(files)]
        write_synthetic(tmp, imgs, names, pairs_per_seq=1, seed=seed,
                                 size=VAL_SIZE, seqs_per_image=1)
    return planar_set(name, _written_once(root, write))


def val_set(shared, cache_dir):
    """The 328 synthetic validation pairs: synthetic_set of the `val` split of
    shared/data/photos, in <cache_dir>/val-pairs."""
    folder = os.path.join(shared, "data", "photos")
    manifest = os.path.join(folder, "MANIFEST.tsv")
    if not os.path.isfile(manifest):
        raise BadInput(f"val set: {manifest} does not exist (the shared photo corpus)")
    files = data.select_files(folder, manifest, "val", what="eval")
    return synthetic_set("val", [os.path.join(folder, f) for f in files],
                         os.path.join(cache_dir, "val-pairs"))


def images_set(folder, cache_dir, seed=0):
    """synthetic_set of every image file below a user's `folder`, in
    `<cache_dir>/images-<hash of the files' names, sizes and times>`; a missing or empty
    folder is refused naming it."""
    import hashlib

    if not os.path.isdir(folder):
        raise BadInput(f"--images {folder}: not a folder")
    files = data.list_images(folder)
    if not files:
        raise BadInput(f"--images {folder}: no image files ({', '.join(data.IMAGE_EXTS)})")
    h = hashlib.sha256()
    for f in files:
        st = os.stat(f)
        h.update(f"{os.path.relpath(f, folder)}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return synthetic_set("images", files,
                         os.path.join(cache_dir, f"images-{h.hexdigest()[:16]}"), seed)


def default_shared():
    """The folder holding data/: ../shared beside the repository, else ../shared or
    ./shared of the working directory (the first that exists)."""
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for cand in (os.path.join(here, "..", "shared"), os.path.join(os.getcwd(), "..", "shared"),
                 os.path.join(os.getcwd(), "shared")):
        if os.path.isdir(os.path.join(cand, "data")):
            return os.path.normpath(cand)
    return os.path.normpath(os.path.join(here, "..", "shared"))


def load(bench, shared, cache_dir=None, images=None):
    """The sets of one bench ("real" = "planar" + "pose", or "val") from the folder
    `shared` (the project's ../shared); a missing folder is refused by name. `images`: a
    folder of the user's photos, whose synthetic pairs replace val's (`images_set`)."""
    if bench not in BENCHES:
        raise BadInput(f"unknown --bench {bench!r}; choose from {', '.join(BENCHES)}")
    if images is not None:
        if bench != "val":
            raise BadInput(f"--images builds val-protocol pairs; it needs --bench val, "
                           f"not {bench}")
        if cache_dir is None:
            raise BadInput("--images needs a cache folder for its synthetic pairs")
        return [images_set(images, cache_dir)]
    d = os.path.join(shared, "data")
    if not os.path.isdir(d):
        raise BadInput(f"--shared {shared}: no data/ folder (the real pairs live in "
                       "../shared/data)")
    out = []
    if bench == "val":
        if cache_dir is None:
            raise BadInput("the val bench needs a cache folder for its synthetic pairs")
        return [val_set(shared, cache_dir)]
    if bench in ("real", "planar"):
        for name in ("hpatches-sample", "oxford-affine"):
            root = os.path.join(d, name)
            if not os.path.isdir(root):
                raise BadInput(f"real planar set {root} does not exist")
            out.append(planar_set(name, root))
        out.append(boat_set(os.path.join(d, "boat")))
    if bench in ("real", "pose"):
        root = os.path.join(d, "strecha")
        if not os.path.isdir(root):
            raise BadInput(f"real pose set {root} does not exist")
        out.append(strecha_set(root))
    return out
