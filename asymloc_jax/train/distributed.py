"""Multi-process training on JAX's runtime: start-up, agreement checks, process-0 writes.

`config.dist` says how a run starts:
    num_processes = 1 (default)        one process, nothing to set up
    coordinator = "HOST:PORT", num_processes = N, process_id = I
                                       process I of N; process 0 serves HOST:PORT
    auto = True                        jax.distributed.initialize() with JAX's own
                                       cluster detection (SLURM, Open MPI, Kubernetes,
                                       TPU pods)
    timeout_s                          how long start-up, and the end of the run
                                       (finish), may wait for every process

After start-up every process holds the same mesh over all devices of all processes
(sharding.make_mesh), makes only its rows of each global batch (sharding.local_rows)
and writes nothing to the workdir except through Orbax, which all processes call
together; logs, config.json, exports and tables are written by process 0
(`is_main()`).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import sys
import threading

import jax
import numpy as np

from asymloc_jax.cli import BadInput

log = logging.getLogger(__name__)


class DistributedError(BadInput):
    """The processes of a run disagree (configs, device counts)."""


def parse_coordinator(text):
    """'HOST:PORT' -> (host, port); anything else raises naming it."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"dist.coordinator {text!r} is not HOST:PORT (e.g. "
                         f"10.0.0.1:1234)")
    return host, int(port)


def check_config(dist):
    """Raises naming the key when config.dist is inconsistent; returns the process count
    it asks for (None: auto-detected)."""
    if dist.auto:
        if dist.coordinator or dist.num_processes != 1 or dist.process_id:
            raise ValueError("dist.auto=True detects the coordinator, the process count "
                             "and the process id itself: leave dist.coordinator, "
                             "dist.num_processes and dist.process_id unset")
        return None
    n, i = dist.num_processes, dist.process_id
    if n < 1:
        raise ValueError(f"dist.num_processes must be >= 1, got {n}")
    if not 0 <= i < n:
        raise ValueError(f"dist.process_id {i} is outside 0..{n - 1} "
                         f"(dist.num_processes={n})")
    if n > 1:
        parse_coordinator(dist.coordinator)
    elif dist.coordinator:
        raise ValueError(f"dist.coordinator {dist.coordinator!r} is set but "
                         "dist.num_processes is 1")
    if dist.timeout_s <= 0:
        raise ValueError(f"dist.timeout_s must be positive, got {dist.timeout_s}")
    return n


def _watchdog(seconds, what):
    """Ends the process with a one-line error if start-up has not finished in `seconds`
    (JAX's own timeout aborts with a C++ stack trace instead)."""
    done = threading.Event()

    def fire():
        if not done.wait(seconds):
            print(f"asymloc_jax.train: error: {what}", file=sys.stderr, flush=True)
            os._exit(2)

    threading.Thread(target=fire, daemon=True).start()
    return done


def initialize(dist):
    """Starts JAX's multi-process runtime as `dist` (config.dist) says; a no-op for one
    process. Must run before anything touches a JAX device. Returns the process count."""
    n = check_config(dist)
    if n == 1:
        return 1
    t = int(dist.timeout_s)
    if dist.auto:
        what = (f"dist.auto: the processes of this job did not all start within "
                f"dist.timeout_s={t} s")
        done = _watchdog(t, what)
        jax.distributed.initialize(initialization_timeout=t + 30,
                                   shutdown_timeout_seconds=t + 30)
    else:
        what = (f"process {dist.process_id} of {n}: not every process reached the "
                f"coordinator {dist.coordinator} within dist.timeout_s={t} s (is process "
                f"0 running there, reachable, and started with the same "
                f"dist.num_processes?)")
        done = _watchdog(t, what)
        jax.distributed.initialize(dist.coordinator, n, dist.process_id,
                                   initialization_timeout=t + 30,
                                   shutdown_timeout_seconds=t + 30)
    done.set()
    log.info("process %d of %d; %d local / %d global devices", jax.process_index(),
             jax.process_count(), jax.local_device_count(), jax.device_count())
    return jax.process_count()


def finish(dist):
    """The orderly end of a multi-process run (a no-op for one process): every process
    meets at an end-of-run barrier and leaves JAX's runtime explicitly, while its
    backend is still alive, rather than in the interpreter's exit handlers (where JAX
    tears the backend down first and then waits at its shutdown barrier, ending a
    process whose peer never arrives with SIGABRT and a C++ stack trace).
    Either step not done within dist.timeout_s ends this process with one line naming
    the process and the step, and exit code 2."""
    if jax.process_count() == 1:
        return
    t = int(dist.timeout_s)
    me, n = jax.process_index(), jax.process_count()
    done = _watchdog(t, f"process {me} of {n}: the processes did not all reach the end "
                        f"of the run within dist.timeout_s={t} s (its outputs were "
                        f"written; a peer stopped or hangs: see its log)")
    barrier("end of run")
    done.set()
    done = _watchdog(t, f"process {me} of {n}: leaving JAX's distributed runtime took "
                        f"more than dist.timeout_s={t} s (its outputs were written)")
    jax.distributed.shutdown()
    done.set()


def is_main():
    return jax.process_index() == 0


def barrier(name):
    """Every process waits here until all have arrived (no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def config_digest(record):
    """sha256 of a config record (dict) without the keys that may differ between the
    processes of one run (dist.process_id, progress)."""
    rec = json.loads(json.dumps(record))
    rec.get("dist", {}).pop("process_id", None)
    rec.pop("progress", None)
    return hashlib.sha256(json.dumps(rec, sort_keys=True).encode()).hexdigest()


def check_agreement(record):
    """Raises DistributedError, on every process, when the processes run different
    configs or have different numbers of local devices (no-op for one process)."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    # device counts from the global device list (no collective: a gather over unequal
    # local device counts would itself fail)
    per = collections.Counter(d.process_index for d in jax.devices())
    problems = [f"process {p} has {per[p]} local devices, process 0 has {per[0]}"
                for p in sorted(per) if per[p] != per[0]]
    if problems:
        raise DistributedError("; ".join(problems) + " (every process must have the "
                               "same number of devices)")
    digest = config_digest(record)
    mine = np.array([int(digest[k:k + 6], 16) for k in range(0, 48, 6)], np.int32)
    rows = np.asarray(multihost_utils.process_allgather(mine))  # [processes, 8]
    problems = [f"process {p} runs a different config than process 0 (only "
                f"dist.process_id may differ)" for p in range(rows.shape[0])
                if not np.array_equal(rows[p], rows[0])]
    if problems:
        raise DistributedError("; ".join(problems))
