"""The host input pipeline on a COCO-sized folder: crops/s and peak memory.

    python -m benchmarks.pipeline [--images 20000] [--steps 300] [--batch 8] [--crop 256]
                                  [--folder DIR]

Generates (once, into --folder or a temporary folder) `--images` random-texture JPEGs of
640x480, then reads `--steps` batches of crops (data.make_crops: random photo, decode,
uint8 crop; the pairs themselves are made on the device) with each loader in a fresh
process, so that each peak RSS is its own:

    threads        data.Prefetcher (the trainer's loader), 2 threads, cache 512 MB
    threads-nocache  the same with data.cache_mb = 0
    grain-threads  grain.MapDataset -> to_iter_dataset(ReadOptions(num_threads=2))
    grain-procs    the same -> mp_prefetch(2 worker processes)   (the workers' peak RSS
                   is added: the largest worker times the number of workers)

grain is optional (pip install grain); its rows are skipped when it is not installed.
"""

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import header, peak_rss_mb

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

LOADERS = ("threads", "threads-nocache", "grain-threads", "grain-procs")


def generate(folder, n, size=(480, 640)):
    import cv2

    os.makedirs(folder, exist_ok=True)
    have = len([f for f in os.listdir(folder) if f.endswith(".jpg")])
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (60, 80), dtype=np.uint8), size[::-1])
    for i in range(have, n):
        noise = rng.integers(0, 40, size, dtype=np.uint8)
        img = np.roll(base, (i * 7) % size[0], axis=0) // 2 + noise
        cv2.imwrite(os.path.join(folder, f"{i:06d}.jpg"), img)
    return folder


def child(loader, folder, steps, batch, crop):
    from asymloc_jax import data

    src = data.ImageSource(folder, cache_mb=0 if loader == "threads-nocache" else 512)
    crop = (crop, crop)
    t = time.perf_counter()
    n = 0
    if loader.startswith("threads"):
        pf = data.Prefetcher(src, 0, batch, crop, 0, steps, workers=2)
        for _, b in pf:
            n += len(b["crop"])
    else:
        import grain

        ds = grain.MapDataset.range(steps * batch).map(
            lambda g: data.crop_of(src, 0, g // batch, g % batch, crop)).batch(batch)
        if loader == "grain-threads":
            it = ds.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=8))
        else:
            it = ds.to_iter_dataset().mp_prefetch(grain.MultiprocessingOptions(
                num_workers=2))
        for b in it:
            n += len(b)
    rate = n / (time.perf_counter() - t)
    workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    extra = 2 * workers if loader == "grain-procs" else 0.0
    return rate, peak_rss_mb() + extra


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--folder", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(*child(a.child, a.folder, a.steps, a.batch, a.crop))
        return
    folder = a.folder or os.path.join(tempfile.gettempdir(), f"asymloc_bench_{a.images}")
    t = time.perf_counter()
    generate(folder, a.images)
    print(header())
    print(f"{a.images} JPEGs of 640x480 in {folder} ({time.perf_counter() - t:.0f} s to "
          f"make or find); {a.steps} batches of {a.batch} crops of {a.crop}^2")
    try:
        import grain  # noqa: F401

        loaders = LOADERS
    except ImportError:
        loaders = LOADERS[:2]
    print("| loader | crops/s | peak RSS MB |\n|---|---|---|")
    for name in loaders:
        out = subprocess.run([sys.executable, __file__, "--child", name, "--folder", folder,
                              "--steps", str(a.steps), "--batch", str(a.batch), "--crop",
                              str(a.crop)], capture_output=True, text=True, cwd=ROOT)
        if out.returncode:
            print(f"| {name} | failed: {out.stderr.strip().splitlines()[-1][:120]} | |")
            continue
        rate, mem = map(float, out.stdout.split()[-2:])
        print(f"| {name} | {rate:.0f} | {mem:.0f} |", flush=True)


if __name__ == "__main__":
    main()
