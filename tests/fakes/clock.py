"""A clock for the fakes and the drivers that moves only when a test moves it, so no test waits on the scheduler."""

from __future__ import annotations

import threading


class FakeClock:
    """Nanoseconds that advance only through :meth:`advance` (or :meth:`sleep`, which advances instead of waiting).

    Pass the instance where a ``clock`` (a ``time.monotonic_ns``-like callable) is expected and its :meth:`sleep`
    where a ``sleep`` is; a fake server and the driver under test then share one timeline.

    Args:
        start_s: the first reading, in seconds (not 0, so that a reading of 0 can mean "never").
        tick_ns: added at every reading: 0 keeps time still between explicit advances; a small value makes two
            readings always differ, as two readings of a real clock do.
    """

    def __init__(self, start_s: float = 1000.0, *, tick_ns: int = 0) -> None:
        self._ns = int(start_s * 1e9)
        self._tick_ns = int(tick_ns)
        self._lock = threading.Lock()

    def __call__(self) -> int:
        with self._lock:
            self._ns += self._tick_ns
            return self._ns

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"a clock does not go back ({seconds} s)")
        with self._lock:
            self._ns += int(round(seconds * 1e9))

    def sleep(self, seconds: float) -> None:
        self.advance(max(float(seconds), 0.0))

    @property
    def seconds(self) -> float:
        return self._ns / 1e9
