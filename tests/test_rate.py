"""The rate keeper sleeps to the deadline, counts overruns and reports timing (a fake clock, no real time)."""

from __future__ import annotations

import pytest

from robot import RateKeeper


class FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0
        self.now += int(round(seconds * 1e9))

    def work(self, ms: float) -> None:
        self.now += int(ms * 1e6)


def test_sleeps_to_the_period_and_counts_overruns():
    clock = FakeClock()
    rate = RateKeeper(15.0, clock_ns=clock, sleep=clock.sleep)
    rate.start()
    works = [10, 20, 80, 30, 100, 5]  # ms; the 15 Hz period is 66.7 ms
    for w in works:
        clock.work(w)
        rate.wait()
    stats = rate.stats()
    assert stats.ticks == len(works)
    assert stats.overruns == 2
    # non-overrunning ticks last exactly one period; overruns last their work time, with no catch-up burst
    assert clock.now == pytest.approx((4 * 1e9 / 15) + 80e6 + 100e6, abs=10)
    assert stats.period_ms_p50 == pytest.approx(1000 / 15, abs=1e-3)
    assert stats.work_ms_p50 == pytest.approx(25.0)


def test_non_realtime_never_sleeps_but_measures():
    clock = FakeClock()
    slept = []
    rate = RateKeeper(15.0, realtime=False, clock_ns=clock, sleep=slept.append)
    rate.start()
    for _ in range(5):
        clock.work(2)
        rate.wait()
    assert slept == []
    assert rate.stats().period_ms_p50 == pytest.approx(2.0)
    assert rate.stats().overruns == 0


def test_rejects_nonpositive_rate():
    with pytest.raises(ValueError):
        RateKeeper(0.0)
