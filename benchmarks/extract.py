"""Images/s of feature extraction over a folder of 480x640 images, batch 1 and 8, for
the teacher, every shipped student, and the student presets given (presets without
shipped weights run with random weights, which only matters through NMS survivors).

    python -m benchmarks.extract [--models xfeat,xfeat-s100k,xfeat-s50k] [--n 16]
"""

import argparse
import os
import time

import numpy as np

import asymloc_jax
from asymloc_jax import data
from asymloc_jax.models import presets
from benchmarks.common import header


def images(n):
    rng = np.random.default_rng(0)
    src = data.ImageSource(None, "train")
    return [data.random_crop(rng, src.get(i), (480, 640)) for i in range(n)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default=None,
                    help="comma-separated (default: xfeat, the shipped students, "
                    "xfeat-s100k, xfeat-s50k)")
    ap.add_argument("--n", type=int, default=16)
    a = ap.parse_args()
    imgs = images(a.n)
    print(header())
    print("| model | params | batch | images/s |")
    print("|---|---|---|---|")
    from asymloc_jax.models import shipped

    names = a.models.split(",") if a.models else (
        ["xfeat"] + shipped.names() + ["xfeat-s100k", "xfeat-s50k"])
    for name in names:
        pretrained = name == "xfeat" or os.path.isdir(name) or shipped.has_weights(name)
        kw = {} if pretrained else {"weights": None}
        ext = asymloc_jax.load_extractor(name, max_num_keypoints=4096, **kw)
        for bs in (1, 8):
            ext.extract_batch(imgs[:bs])  # compile
            t = time.perf_counter()
            for i in range(0, a.n, bs):
                ext.extract_batch(imgs[i:i + bs])
            rate = a.n / (time.perf_counter() - t)
            print(f"| {name} | {presets.stats(ext.info['preset'])['params']:,} | {bs} | "
                  f"{rate:.1f} |")


if __name__ == "__main__":
    main()
