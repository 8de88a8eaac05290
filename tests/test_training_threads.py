"""The training thread count: the cores other work leaves free, read from the tasks runnable now."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from fp3.training.threads import busy_cores, pick_cpu_threads


def _stat(tmp_path, running: int):
    p = tmp_path / f"stat{running}"
    p.write_text(f"cpu  1 2 3 4\nctxt 99\nprocs_running {running}\nprocs_blocked 0\n")
    return p


def test_busy_cores_counts_the_runnable_tasks_less_the_reader(tmp_path):
    assert busy_cores(samples=3, interval_s=0, stat_path=_stat(tmp_path, 1)) == 0.0
    assert busy_cores(samples=3, interval_s=0, stat_path=_stat(tmp_path, 3)) == 2.0
    assert busy_cores(samples=1, interval_s=0, stat_path=tmp_path / "absent") is None
    (tmp_path / "odd").write_text("cpu 1 2 3\n")
    assert busy_cores(samples=1, interval_s=0, stat_path=tmp_path / "odd") is None


def test_threads_leave_a_core_to_each_busy_task(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert pick_cpu_threads(cores=2, load=0.0) == 2
    assert pick_cpu_threads(cores=2, load=1.0) == 1
    assert pick_cpu_threads(cores=2, load=5.0) == 1
    assert pick_cpu_threads(cores=16, load=3.0) == 13
    assert pick_cpu_threads(3, cores=2, load=5.0) == 3  # asked for
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert pick_cpu_threads(cores=2, load=0.0) == 4
    with pytest.raises(ValueError, match=">= 0"):
        pick_cpu_threads(-1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/stat is Linux's")
def test_a_cpu_bound_process_beside_is_seen_now():
    """A process that spins is runnable at every sample, whatever else the machine does."""
    hog = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        time.sleep(0.3)
        busy = busy_cores()
        assert busy is not None and busy >= 1.0
        assert pick_cpu_threads(cores=2, load=busy) == 1
    finally:
        hog.kill()
        hog.wait()
