"""The validation protocols behind RESULTS.md's tables, as the experiments/ scripts run
them (each script regenerates one table by calling this module; none imports another).

* **Pair sets:** synthetic HPatches-format pairs of photos (`eval_sets`: the 328 `val`
  photos of ../shared/data/photos at 240x320, the built-in held-out or training photos
  at 384x512), plus the real boat pair and, with the val photos, the two real HPatches
  sequences. The real-pair benchmark (`evaluate compare --bench real`) lives in
  evaluation/sets.py, paired.py and compare.py.
* **One student's evaluation:** tt / st / ss per set with per-pair records
  (`evaluate_pairing`, `evaluate_student`), cached per workdir in `heldout_eval.json`
  under a protocol key (`cached_eval`, `protocol_key`; shipped students through a
  workdir copy, `shipped_folder`).
* **Paired comparison of two students' per-pair records** (`compare`) and the
  detector / descriptor swap (`hybrid`).
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

import asymloc_jax
from asymloc_jax import data
from asymloc_jax.deploy.feature_cache import CachedExtractor
from asymloc_jax.evaluation import hpatches, metrics, sets
from asymloc_jax.evaluation.sets import VAL_SIZE, val_photos  # noqa: F401 (scripts)
from asymloc_jax.evaluation.cli import hpatches_eval
from asymloc_jax.models import shipped, xfeat


# the repository's ../shared (data/photos, data/hpatches-sample, data/boat)
DEFAULT_SHARED = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), "..", "shared")


BOAT = "boat (real, 1 pair)"


HPATCHES_SAMPLE = "HPatches sample (real, 10 pairs)"


# synthetic sets: "heldout" = the three held-out photos (every reported table);
# "train" = the 23 training photos of data.builtin=wheels, for decisions that must not
# look at the held-out photos (other crops and homographies than training saw);
# "val" = one pair from each of the 328 `val` photos of ../shared/data/photos (never
# trained on), at 240x320: the corpus students' validation set
PHOTOS = {"heldout": ("held-out synthetic", None), "train": ("training-photo synthetic",
                                                              "wheels"),
          "val": ("validation-photo synthetic", "val")}


def heldout_set(root, seqs_per_image, seed=0, photos="heldout", shared=DEFAULT_SHARED):
    label, builtin = PHOTOS[photos]
    if photos == "val":  # one pair per photo, whatever seqs_per_image says
        return sets.write_val_pairs(root, shared, seed)
    imgs, names = (data.builtin_images("heldout") if builtin is None
                   else data.builtin_images("train", builtin))
    return hpatches.write_synthetic(root, imgs, names, pairs_per_seq=5, seed=seed,
                                    size=(384, 512), seqs_per_image=seqs_per_image)


def boat_set(root, shared):
    d = os.path.join(shared, "data", "boat")
    if not os.path.isdir(d):
        return None
    seq = os.path.join(root, "v_boat")
    os.makedirs(seq, exist_ok=True)
    shutil.copy(os.path.join(d, "img1.pgm"), os.path.join(seq, "1.pgm"))
    shutil.copy(os.path.join(d, "img2.pgm"), os.path.join(seq, "2.pgm"))
    shutil.copy(os.path.join(d, "H1to2p"), os.path.join(seq, "H_1_2"))
    return root


def heldout_name(seqs_per_image, photos="heldout"):
    label, builtin = PHOTOS[photos]
    if photos == "val":
        return f"{label} (328 pairs, {VAL_SIZE[0]}x{VAL_SIZE[1]})"
    n = len(data.BUILTIN_HELDOUT if builtin is None else data.BUILTIN_SETS[builtin])
    return f"{label} ({5 * n * seqs_per_image} pairs, 384x512)"


def eval_sets(seqs_per_image, shared, photos="heldout"):
    """{set name: HPatches-format root} in a fresh temporary folder (boat only when
    `shared` holds it; with photos="val" also the two real HPatches sequences of
    shared/data/hpatches-sample)."""
    tmp = tempfile.mkdtemp()
    sets = {heldout_name(seqs_per_image, photos): heldout_set(
        os.path.join(tmp, "h"), seqs_per_image, photos=photos, shared=shared)}
    b = boat_set(os.path.join(tmp, "b"), shared)
    if b:
        sets[BOAT] = b
    hp = os.path.join(shared, "data", "hpatches-sample")
    if photos == "val" and os.path.isdir(hp):  # the corpus protocol adds the real pairs
        sets[HPATCHES_SAMPLE] = hp
    return sets


def evaluate_pairing(query, db, root, max_keypoints, assign="random", db_keypoints=None,
                     ransac_orders=1):
    """Overall metrics of one pairing, with its per-pair records under "pairs" ({"seq",
    "k", "error", "matches", "correct"}, and "errors" with ransac_orders > 1: what
    experiments/paired_xfeat.py compares). The map side extracts `db_keypoints`
    (default `max_keypoints`)."""
    out = hpatches_eval(query, db, root, assign=assign, resize="none",
                        max_keypoints=max_keypoints, progress=False,
                        db_keypoints=db_keypoints, ransac_orders=ransac_orders)
    keep = ("seq", "k", "error", "errors", "matches", "correct")
    return {**out["overall"],
            "pairs": [{n: r[n] for n in keep if n in r} for r in out["pairs"]]}


def evaluate_student(student, teacher, sets, max_keypoints, pairings=("st", "ss"),
                     ransac_orders=1):
    """{set name: {pairing: overall metrics}} for pairings among st (student query,
    teacher map, random assignment) and ss. Each image's features are computed once
    per model (pass the teacher as a CachedExtractor to share it across students).
    `ransac_orders`: see evaluate_pairing."""
    student = CachedExtractor(student)
    out = {}
    for set_name, root in sets.items():
        rows = {}
        if "st" in pairings:
            rows["st"] = evaluate_pairing(student, teacher, root, max_keypoints,
                                          ransac_orders=ransac_orders)
        if "ss" in pairings:
            rows["ss"] = evaluate_pairing(student, student, root, max_keypoints,
                                          ransac_orders=ransac_orders)
        out[set_name] = rows
    return out


def release_compiled():
    """Drop JAX's compiled functions after a student is done. Each student compiles its
    own XLA executables; a dozen in one process exhausted this VM's memory-map limit
    (LLVM "Cannot allocate memory") (seen 2026-12-15). Cached features are kept."""
    import jax

    jax.clear_caches()


def emit(md, out=None):
    """Print a markdown table and, when `out` names a file, write it there too."""
    print(md)
    if out:
        with open(out, "w") as f:
            f.write(md + "\n")


def acc3_se(r):
    """Standard error of acc@3 over the set's pairs: the population standard deviation
    of the pairs' acc@3 (each averaged over its RANSAC orders, "errors") over sqrt(N).
    At one order per pair that is the binomial sqrt(p (1 - p) / N), which is used when
    the record holds no per-pair records; over several orders it is smaller when a
    pair's orders disagree (a pair's mean is not one Bernoulli draw)."""
    if r.get("pairs"):
        v = metrics.per_pair_values(r["pairs"], "acc@3")
        return float(np.std(v) / np.sqrt(len(v)))
    return (r["acc@3"] * (1 - r["acc@3"]) / r["num_pairs"]) ** 0.5


def fmt_mma(r):
    """MMA@3 with its standard error over pairs when the record has one."""
    if "mma@3" not in r:
        return ""
    return f"{r['mma@3']:.3f}" + (f" +- {r['mma@3_se']:.3f}" if "mma@3_se" in r else "")


def protocol_key(seqs_per_image, max_keypoints, sets, subpixel=False, ransac_orders=1):
    """The `heldout_eval.json` key of one evaluation protocol (integer keypoints keep
    the key they had before sub-pixel keypoints were the default, and one RANSAC order
    the key it had before ransac_orders, so those entries stay valid)."""
    return f"seqs_per_image={seqs_per_image},max_keypoints={max_keypoints}," \
           f"sets={'+'.join(sets)}" + (",keypoints=subpixel" if subpixel else "") + \
           (f",ransac_orders={ransac_orders}" if ransac_orders != 1 else "")


def add_keypoints_arg(ap):
    """--keypoints subpixel|integer (default: sub-pixel, the XFeat family's default;
    integer: XFeat's exact-parity keypoints, the protocol of rows before 2026-12-18)."""
    ap.add_argument("--keypoints", choices=("subpixel", "integer"), default="subpixel",
                    help="keypoint mode of every model (integer: the protocol of the "
                         "rows recorded before 2026-12-18)")


def _orders(text):
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def add_ransac_orders_arg(ap):
    """--ransac-orders T (default 1, the protocol's single RANSAC estimate): average each
    pair's homography metrics over T seeded orders of its matches (metrics.pair_eval:
    OpenCV's RANSAC draws its samples by the order, and on the val pairs that noise is
    most of the paired AUC@5 s.e.)."""
    ap.add_argument("--ransac-orders", type=_orders, default=1, metavar="T",
                    help="average each pair's homography metrics over T orders of its "
                         "matches (OpenCV RANSAC's sampling follows the order; 1 = the "
                         "protocol's single estimate)")


# where shipped students' evaluations are cached (experiments/pareto_xfeat.py and
# paired_xfeat.py), one folder per shipped name
SHIPPED_CACHE = os.path.join("runs", "shipped_eval")


def shipped_folder(name, cache=SHIPPED_CACHE):
    """A folder that `load_extractor` reads as a workdir holding shipped student `name`
    (a copy of its weights and card under export/), so its evaluation can be cached
    beside it. A workdir is returned as it is. When the shipped weights differ from the
    copy (a student re-shipped under the same name), the folder and its cached
    evaluations are replaced."""
    if not shipped.has_weights(name):
        if os.path.exists(os.path.join(name, "export", "student.json")):
            return name
        raise ValueError(f"{name!r} is neither a shipped student ({', '.join(shipped.names())}) "
                         "nor a finished training workdir (no export/student.json)")
    src = os.path.join(shipped.WEIGHTS_DIR, name)
    with open(src + ".msgpack", "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    wd = os.path.join(cache, name)
    stamp = os.path.join(wd, "weights.sha256")
    if os.path.exists(stamp) and open(stamp).read().strip() == digest:
        return wd
    shutil.rmtree(wd, ignore_errors=True)
    os.makedirs(os.path.join(wd, "export"))
    shutil.copy(src + ".msgpack", os.path.join(wd, "export", "student.msgpack"))
    shutil.copy(src + ".json", os.path.join(wd, "export", "student.json"))
    with open(stamp, "w") as f:
        f.write(digest + "\n")
    return wd


def cached_eval(wd, teacher, sets, key, max_keypoints, need_pairs=False, subpixel=True,
                ransac_orders=1):
    """st/ss metrics of the student in `wd`, from `heldout_eval.json` when it holds
    this protocol's `key` (entries written before MMA had a standard error, or before
    per-pair records were kept when `need_pairs`, are redone). A shipped student's
    name (no folder) is evaluated without a cache; pass it through shipped_folder
    first to cache it (paired_xfeat.py and pareto_xfeat.py do). `subpixel` (the
    student's keypoint mode) and `ransac_orders` must be the ones `key` names
    (protocol_key)."""
    if (f",ransac_orders={ransac_orders}" in key) != (ransac_orders != 1):
        raise ValueError(f"cached_eval: key {key!r} is not the protocol of "
                         f"ransac_orders={ransac_orders} (protocol_key)")
    if not os.path.isdir(wd):
        out = evaluate_student(asymloc_jax.load_extractor(wd, subpixel=subpixel),
                                  teacher, sets, max_keypoints, ransac_orders=ransac_orders)
        release_compiled()
        return out
    path = os.path.join(wd, "heldout_eval.json")
    cache = json.load(open(path)) if os.path.exists(path) else {}
    needed = ("mma@3_se", "pairs") if need_pairs else ("mma@3_se",)
    stale = key in cache and any(n not in r for rows in cache[key].values()
                                 for r in rows.values() for n in needed)
    if key not in cache or stale:
        cache[key] = evaluate_student(asymloc_jax.load_extractor(wd, subpixel=subpixel),
                                         teacher, sets, max_keypoints,
                                         ransac_orders=ransac_orders)
        release_compiled()
        write_cache_entry(path, key, cache[key])
    return cache[key]


def write_cache_entry(path, key, value):
    """Sets cache[key] = value in the JSON file at `path`, re-read under an exclusive
    lock so that another process evaluating a different protocol of the same student
    meanwhile (two paired_xfeat runs side by side) keeps its entry; written through a
    private temporary file and os.replace, so a reader never sees half a file."""
    with open(path + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cache = {}
        if os.path.exists(path):
            with open(path) as f:
                cache = json.load(f)
        cache[key] = value
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(cache, f, indent=1)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise


def photo_of(seq):
    """'v_coffee-3' -> 'coffee' (write_synthetic's sequence names)."""
    name = seq[2:] if seq[:2] in ("v_", "i_") else seq
    head, _, tail = name.rpartition("-")
    return head if head and tail.isdigit() else name


def compare(a, b, thresholds=(3, 5)):
    """Per-pair records a and b (same pairs, same order) -> {"acc@T" / "mma@3": paired
    difference, "values": {metric: (a's mean, b's mean)}, "photos": {photo: mean MMA@3
    difference}}."""
    if [(r["seq"], r["k"]) for r in a] != [(r["seq"], r["k"]) for r in b]:
        raise ValueError("the two evaluations are not on the same pairs; evaluate both "
                         "with the same --seqs-per-image and --max-keypoints")
    names = [f"acc@{t}" for t in thresholds] + ["mma@3", "auc@5"]
    vals = {m: (metrics.per_pair_values(a, m), metrics.per_pair_values(b, m))
            for m in names}
    out = {m: metrics.paired_difference(va, vb) for m, (va, vb) in vals.items()}
    out["values"] = {m: (float(va.mean()), float(vb.mean())) for m, (va, vb) in vals.items()}
    d = vals["mma@3"][0] - vals["mma@3"][1]
    photos = np.array([photo_of(r["seq"]) for r in a])
    out["photos"] = {p: float(d[photos == p].mean()) for p in dict.fromkeys(photos)}
    return out


def hybrid(det, desc, k=2048, subpixel=False):
    """jitted image [H, W] -> features with det's keypoints and desc's descriptors
    (xfeat.sparse on the image resized to multiples of 32, keypoints mapped back to the
    input pixels with the package's pixel-centre convention, as the extractors do)."""

    def one(img):
        x, (rh, rw) = xfeat.preprocess(img[..., None])
        o1 = jax.tree.map(lambda a: a[0], det.net.apply(det.variables, x[None]))
        o2 = jax.tree.map(lambda a: a[0], desc.net.apply(desc.variables, x[None]))
        xy, _, mask, d = xfeat.sparse(o1, o2, x.shape[:2], top_k=k, threshold=0.05,
                                      subpixel=subpixel)
        r = jnp.array([rw, rh], jnp.float32)
        return (xy.astype(jnp.float32) + 0.5) * r - 0.5, d, mask

    fn = jax.jit(one)

    def run(img):
        xy, d, m = jax.device_get(fn(jnp.asarray(img, jnp.float32)))
        return {"keypoints": xy[m], "descriptors": d[m]}

    return run


def parse_students(specs):
    """['label=workdir' or 'workdir', ...] -> {label: workdir}. A bare path (an existing
    one, or one whose text before the first '=' holds a '/': sweep folders are named
    'method=csd') is labelled by its last folder name; repeated labels are an error."""
    out = {}
    for s in specs:
        label, sep, wd = s.partition("=")
        if not sep or "/" in label or os.path.exists(s):
            label, wd = os.path.basename(os.path.normpath(s)), s
        if label in out:
            raise ValueError(f"student label {label!r} given twice; name them label=workdir")
        out[label] = wd
    return out
