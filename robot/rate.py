"""A rate keeper for fixed-rate control loops that counts overruns and reports loop timing."""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class LoopStats:
    """Loop timing over the recent window.

    Attributes:
        ticks: ticks since start.
        overruns: ticks whose work took longer than the period.
        work_ms_p50 / work_ms_p99: time spent between ``wait()`` calls (the loop's own work).
        period_ms_p50 / period_ms_p99: time from one tick's start to the next (the achieved period).
        achieved_hz: 1000 / period_ms_p50 (0 before two ticks).
    """

    ticks: int
    overruns: int
    work_ms_p50: float
    work_ms_p99: float
    period_ms_p50: float
    period_ms_p99: float
    achieved_hz: float

    def __str__(self) -> str:
        return (
            f"{self.ticks} ticks, {self.overruns} overruns, work p50 {self.work_ms_p50:.1f} ms "
            f"p99 {self.work_ms_p99:.1f} ms, period p50 {self.period_ms_p50:.1f} ms "
            f"p99 {self.period_ms_p99:.1f} ms ({self.achieved_hz:.1f} Hz)"
        )


class RateKeeper:
    """Call :meth:`wait` once at the end of every tick.

    With ``realtime`` it sleeps until the next deadline; a tick whose work overran the period counts as an
    overrun, and the schedule restarts from now instead of bursting to catch up. Without ``realtime``
    (the twin, whose time advances with the loop) it never sleeps but still measures.
    """

    def __init__(
        self,
        hz: float,
        *,
        realtime: bool = True,
        window: int = 1000,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not hz > 0:
            raise ValueError(f"rate must be positive, got {hz} Hz")
        self.hz = hz
        self.period_ns = int(round(1e9 / hz))
        self.realtime = realtime
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._work_ns: deque[int] = deque(maxlen=window)
        self._period_ns: deque[int] = deque(maxlen=window)
        self.ticks = 0
        self.overruns = 0
        self._tick_start: int | None = None
        self._deadline: int | None = None

    def start(self) -> None:
        now = self._clock_ns()
        self._tick_start = now
        self._deadline = now + self.period_ns

    def wait(self) -> None:
        """End the current tick: record its work time, sleep to the deadline if realtime."""
        if self._tick_start is None or self._deadline is None:
            self.start()
            return
        now = self._clock_ns()
        self._work_ns.append(now - self._tick_start)
        if now > self._deadline:
            self.overruns += 1
            next_start = now
        elif self.realtime:
            self._sleep((self._deadline - now) / 1e9)
            next_start = max(self._clock_ns(), self._deadline)
        else:
            next_start = now
        self._period_ns.append(next_start - self._tick_start)
        self.ticks += 1
        self._tick_start = next_start
        self._deadline = next_start + self.period_ns

    def stats(self) -> LoopStats:
        def pct(values: deque[int], q: float) -> float:
            return float(np.percentile(np.asarray(values), q) / 1e6) if values else 0.0

        p50 = pct(self._period_ns, 50)
        return LoopStats(
            ticks=self.ticks,
            overruns=self.overruns,
            work_ms_p50=pct(self._work_ns, 50),
            work_ms_p99=pct(self._work_ns, 99),
            period_ms_p50=p50,
            period_ms_p99=pct(self._period_ns, 99),
            achieved_hz=1000.0 / p50 if p50 > 0 else 0.0,
        )
