r"""The whole real benchmark (planar + Strecha pose) for three models, empty cache.

    python -m benchmarks.real_bench [--models a=asymloc-xfeat-s170k b=csd-xfeat-s170k \
        c=asymloc-xfeat-s50k] [--shared ../shared]

Runs `evaluate compare --bench real` in-process with a fresh temporary feature cache
(nothing extracted before, as on a fresh machine; JAX's compilation cache off), then
again on the filled cache. Prints wall seconds of both, peak RSS, and as the same-run
baseline the teacher's `extract` of one 1024x683 image (the Strecha size), so the
total reads as a number of teacher extractions. Target (the real-benchmark issue):
at most 600 s with the empty cache on the project's 2-core machine.
"""

import argparse
import shutil
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import header, peak_rss_mb


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", nargs="+", default=[
        "a=asymloc-xfeat-s170k", "b=csd-xfeat-s170k", "c=asymloc-xfeat-s50k"])
    ap.add_argument("--shared", default=None)
    a = ap.parse_args(argv)
    import asymloc_jax
    from asymloc_jax.evaluation import compare
    from asymloc_jax.evaluation.sets import default_shared

    print(header())
    shared = a.shared or default_shared()
    cache = tempfile.mkdtemp(prefix="real_bench_")
    try:
        t0 = time.perf_counter()
        res = compare.run(compare.parse_models(a.models), "real", shared=shared,
                          cache_dir=cache, baseline=a.models[0].split("=")[0],
                          progress=False)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        compare.run(compare.parse_models(a.models), "real", shared=shared, cache_dir=cache,
                    progress=False)
        warm = time.perf_counter() - t0
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    teacher = asymloc_jax.load_extractor("xfeat")
    img = np.random.default_rng(0).random((683, 1024)).astype(np.float32)
    teacher.extract(img, 2048)
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        teacher.extract(img, 2048)
        ts.append(time.perf_counter() - t)
    one = float(np.median(ts))
    pairs = sum(s["pairs"] for s in res["sets"].values())
    print(f"models: {' '.join(a.models)}; {pairs} pairs x {1 + 2 * len(a.models)} pairings")
    print(f"| empty cache s | filled cache s | teacher extract 1024x683 ms | empty / extract "
          f"| peak RSS MB |\n|---|---|---|---|---|\n| {cold:.0f} | {warm:.0f} | "
          f"{1000 * one:.1f} | {cold / one:.0f}x | {peak_rss_mb():.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
