"""Step time of the same training as 1 process x 4 emulated CPU devices and as
2 processes x 2 (gloo collectives between the processes), on one machine.

    python -m benchmarks.distributed [--steps 40] [--crop 128] [--batch 4]

Context only: on one CPU both layouts share the same cores, so the ratio shows the cost
of the cross-process collectives and the per-process input pipelines, not a speed-up.
The steady-state step time is read from metrics.jsonl (its cumulative pairs/s) between
step 10 and the last step, so compilation is left out.
"""

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time

from benchmarks.common import header

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def launch(workdir, processes, devices, args):
    cmd = [sys.executable, "-m", "asymloc_jax.train", "--config",
           os.path.join(ROOT, "experiments", "xfeat.py"), "--workdir", workdir,
           f"--config.train.steps={args.steps}", "--config.eval.num_pairs=0",
           "--config.train.log_every=1", f"--config.train.ckpt_every={args.steps}",
           f"--config.data.crop={args.crop},{args.crop}",
           f"--config.data.batch_size={args.batch}", "--config.progress=False"]
    if processes > 1:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd += [f"--config.dist.coordinator=127.0.0.1:{port}",
                f"--config.dist.num_processes={processes}"]
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    t0 = time.perf_counter()
    procs = [subprocess.Popen(cmd + ([f"--config.dist.process_id={i}"] if processes > 1
                                     else []), env=env, cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(processes)]
    for p in procs:
        _, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"{processes} x {devices} failed:\n{err[-2000:]}")
    wall = time.perf_counter() - t0
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        recs = {r["step"]: r for r in map(json.loads, f) if "pairs_per_s" in r}
    t = {s: s * args.batch / r["pairs_per_s"] for s, r in recs.items()}  # since step 0
    first, last = 10, max(t)
    return (t[last] - t[first]) / (last - first), wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--crop", type=int, default=128)
    ap.add_argument("--batch", type=int, default=4)
    args = ap.parse_args()
    print(header())
    print(f"xfeat -> xfeat-s170k, {args.crop}x{args.crop}, global batch {args.batch}, "
          f"{args.steps} steps")
    out = {}
    tmp = tempfile.mkdtemp()
    try:
        for layout in ((1, 4), (2, 2), (1, 4), (2, 2)):  # interleaved, two rounds
            wd = os.path.join(tmp, f"{layout[0]}x{layout[1]}_{len(out)}")
            out.setdefault(layout, []).append(launch(wd, *layout, args))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("| layout | step ms (two runs) | wall s incl. start-up and compile |")
    print("|---|---|---|")
    for (p, d), runs in out.items():
        print(f"| {p} process x {d} devices | "
              + " / ".join(f"{1e3 * s:.0f}" for s, _ in runs) + " | "
              + " / ".join(f"{w:.0f}" for _, w in runs) + " |")
    a = sorted(s for s, _ in out[(1, 4)])
    b = sorted(s for s, _ in out[(2, 2)])
    print(f"2 x 2 / 1 x 4 step time: {b[0] / a[0]:.2f} (best of each), "
          f"{b[-1] / a[-1]:.2f} (worst of each)")


if __name__ == "__main__":
    main()
