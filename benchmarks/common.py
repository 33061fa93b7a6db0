"""Timing helpers shared by the benchmarks (median of repeated runs, peak RSS)."""

import datetime
import platform
import resource
import statistics
import time

import jax


def timeit(fn, *args, repeat=10, warmup=2):
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def peak_rss_mb():
    """Peak resident memory of this process (VmHWM; ru_maxrss would include the parent's
    high-water mark inherited across fork+exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def header():
    return (f"{datetime.date.today()} | {platform.processor() or platform.machine()} | "
            f"{jax.devices()[0].device_kind} x{jax.device_count()} | jax {jax.__version__}")
