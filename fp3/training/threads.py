"""How many CPU threads a training process uses.

PyTorch's default (one thread per core) is the fastest on an idle machine and the slowest on a shared one: its
OpenMP threads spin at every barrier, so two threads on a 2-core machine that also runs another job were
measured 6x slower per step than one thread. ``fp3 train`` therefore looks at what else is running before it
starts and leaves a core to each task that is already runnable.

"What else is running" is sampled now (:func:`busy_cores`: the kernel's count of runnable tasks, less this
one, the median over half a second), not read from the 1-minute load average: that average still counts a job
for a minute after it ended, and on an idle 2-core machine just after a run it gave one thread, 15.1 samples/s
against 22.4 with two (``bench/train.py --recipe``). The load average is the fallback where ``/proc/stat``
cannot be read.
"""

from __future__ import annotations

import logging
import os
import statistics
import time
from pathlib import Path

log = logging.getLogger(__name__)

PROC_STAT = Path("/proc/stat")


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, which a scheduler such as Slurm narrows)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def busy_cores(*, samples: int = 11, interval_s: float = 0.05, stat_path: Path = PROC_STAT) -> float | None:
    """Runnable tasks other than this one, right now: the median of ``samples`` readings of ``procs_running``
    in ``/proc/stat`` (which counts the reader itself), ``interval_s`` apart. None where it cannot be read."""
    counts = []
    for i in range(samples):
        try:
            text = stat_path.read_text()
        except OSError:
            return None
        running = next((line.split() for line in text.splitlines() if line.startswith("procs_running")), None)
        if running is None or len(running) < 2 or not running[1].isdigit():
            return None
        counts.append(max(0, int(running[1]) - 1))
        if i + 1 < samples:
            time.sleep(interval_s)
    return float(statistics.median(counts))


def pick_cpu_threads(requested: int = 0, *, cores: int | None = None, load: float | None = None) -> int:
    """``requested`` when > 0; else the cores not busy with other work, at least 1.

    ``load``: how many cores other work keeps busy (default: :func:`busy_cores`, else the 1-minute load
    average). ``OMP_NUM_THREADS`` set in the environment counts as a request (it is what the user asked torch
    for).
    """
    if requested < 0:
        raise ValueError(f"threads must be >= 0 (0: pick from the load), got {requested}")
    if requested:
        return requested
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    cores = usable_cores() if cores is None else cores
    if load is None:
        load = busy_cores()
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
    return max(1, min(cores, int(cores - load + 0.5)))


def set_cpu_threads(requested: int = 0) -> int:
    """Pick (:func:`pick_cpu_threads`), apply to torch, log, and return the thread count."""
    import torch

    n = pick_cpu_threads(requested)
    torch.set_num_threads(n)
    how = "as asked" if requested or os.environ.get("OMP_NUM_THREADS") else "from the tasks running now"
    log.info(
        "training on %d CPU thread(s) (%s; %d usable cores; --threads N to choose)", n, how, usable_cores()
    )
    return n
