r"""Extract features for a folder of images into an hloc-format HDF5 file.

    python -m asymloc_jax.extract --model xfeat --images db/ --out feats-teacher.h5 \
        [--resize-max 1024] [--max-keypoints 4096] [--batch-size 8]

Batched (same-size images share one jitted call), with a progress bar; images already
in the output file are skipped, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import os
import sys

import h5py

from asymloc_jax import data
from asymloc_jax.deploy import hloc_io


def run(model, images, out, *, resize_max=None, max_keypoints=4096, batch_size=8,
        progress=True):
    import asymloc_jax
    from tqdm import tqdm

    ext = asymloc_jax.load_extractor(model, max_num_keypoints=max_keypoints,
                                     resize_max=resize_max)
    paths = data.list_images(images)
    if not paths:
        raise ValueError(f"no images below {images!r}")
    names = [os.path.relpath(p, images) for p in paths]
    done = set(hloc_io.list_names(out)) if os.path.exists(out) else set()
    todo = [(n, p) for n, p in zip(names, paths) if n not in done]
    with h5py.File(out, "a") as f, tqdm(total=len(todo), desc=f"extract {model}",
                                         unit="img", disable=not progress) as bar:
        for i in range(0, len(todo), batch_size):
            chunk = todo[i:i + batch_size]
            imgs = [data.read_image(p) for _, p in chunk]
            for (n, _), feats in zip(chunk, ext.extract_batch(imgs)):
                hloc_io.write_features(f, n, feats)
            f.flush()
            bar.update(len(chunk))
    return len(todo)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.extract")
    ap.add_argument("--model", required=True, help="preset, shipped name or workdir")
    ap.add_argument("--images", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--resize-max", type=int, default=None)
    ap.add_argument("--max-keypoints", type=int, default=4096)
    ap.add_argument("--batch-size", type=int, default=8)
    a = ap.parse_args(argv)
    n = run(a.model, a.images, a.out, resize_max=a.resize_max,
            max_keypoints=a.max_keypoints, batch_size=a.batch_size)
    print(f"wrote {n} images to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
