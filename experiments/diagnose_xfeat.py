r"""Which half limits student-teacher matching, the detector or the descriptor?

    python experiments/diagnose_xfeat.py runs/x_asym [--seqs-per-image 4]

On the held-out synthetic set of results_xfeat.py (student on image 1, teacher on the
others, 2048 keypoints, MNN + RANSAC 3 px), besides tt / st / ss it swaps one half:
  st_kpT    student descriptors sampled at the TEACHER's keypoints, vs the teacher
  st_descT  TEACHER descriptors sampled at the student's keypoints, vs the teacher
  ss_kpT    student descriptors at the teacher's keypoints on both sides
st_kpT close to tt means the detector is the limit; st_descT close to tt means the
descriptor is.
"""

import argparse
import glob
import os
import sys
import tempfile

import cv2
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import asymloc_jax  # noqa: E402
from asymloc_jax import evaluation, xfeat  # noqa: E402
from results_xfeat import heldout_set  # noqa: E402

COMBOS = {"tt": ("TT", "TT"), "st": ("SS", "TT"), "ss": ("SS", "SS"),
          "st_kpT": ("TS", "TT"), "st_descT": ("ST", "TT"), "ss_kpT": ("TS", "TS")}


def hybrid(det, desc, k=2048):
    """jitted image [H, W] -> features with det's keypoints and desc's descriptors
    (xfeat.sparse; images already multiples of 32, so no rescale)."""

    def one(img):
        x, _ = xfeat.preprocess(img[..., None])
        o1 = jax.tree.map(lambda a: a[0], det.net.apply(det.variables, x[None]))
        o2 = jax.tree.map(lambda a: a[0], desc.net.apply(desc.variables, x[None]))
        xy, _, mask, d = xfeat.sparse(o1, o2, x.shape[:2], top_k=k, threshold=0.05)
        return xy.astype(jnp.float32), d, mask

    fn = jax.jit(one)

    def run(img):
        xy, d, m = jax.device_get(fn(jnp.asarray(img, jnp.float32)))
        return {"keypoints": xy[m], "descriptors": d[m]}

    return run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("student")
    ap.add_argument("--seqs-per-image", type=int, default=4)
    a = ap.parse_args()
    nets = {"T": asymloc_jax.load_extractor("xfeat"),
            "S": asymloc_jax.load_extractor(a.student)}
    fns = {dd: hybrid(nets[dd[0]], nets[dd[1]]) for dd in ("TT", "SS", "TS", "ST")}
    root = heldout_set(tempfile.mkdtemp(), a.seqs_per_image)
    errs = {k: [] for k in COMBOS}
    for seq in sorted(glob.glob(os.path.join(root, "v_*"))):
        im1 = cv2.imread(os.path.join(seq, "1.png"), 0) / 255.0
        f1 = {dd: fn(im1) for dd, fn in fns.items()}
        for j in range(2, 7):
            im2 = cv2.imread(os.path.join(seq, f"{j}.png"), 0) / 255.0
            H = np.loadtxt(os.path.join(seq, f"H_1_{j}"))
            f2 = {dd: fn(im2) for dd, fn in fns.items()}
            for name, (q, d) in COMBOS.items():
                errs[name].append(evaluation.pair_error(
                    f1[q], f2[d], H, (im1.shape[1], im1.shape[0]))[0])
    print(f"| pairing | acc@1 | acc@3 | acc@5 |  ({len(errs['tt'])} pairs, {a.student})")
    print("|---|---|---|---|")
    for name, e in errs.items():
        e = np.asarray(e)
        print(f"| {name} | " + " | ".join(f"{np.mean(e <= t):.2f}" for t in (1, 3, 5)) + " |")


if __name__ == "__main__":
    main()
