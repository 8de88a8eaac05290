"""How many CPU threads a training process uses.

PyTorch's default (one thread per core) is the fastest on an idle machine and the slowest on a shared one: its
OpenMP threads spin at every barrier, so two threads on a 2-core machine that also runs another job were
measured 6x slower per step than one thread. ``fp3 train`` therefore looks at the load before it starts and
leaves a core to each process that is already running.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, which a scheduler such as Slurm narrows)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def pick_cpu_threads(requested: int = 0, *, cores: int | None = None, load: float | None = None) -> int:
    """``requested`` when > 0; else the cores not busy with other work (1-minute load average), at least 1.

    ``OMP_NUM_THREADS`` set in the environment counts as a request (it is what the user asked torch for).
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
    how = "as asked" if requested or os.environ.get("OMP_NUM_THREADS") else "from the load average"
    log.info(
        "training on %d CPU thread(s) (%s; %d usable cores; --threads N to choose)", n, how, usable_cores()
    )
    return n
