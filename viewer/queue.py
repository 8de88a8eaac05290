"""A bounded, drop-stale hand-off from the control loop to the viewer thread.

The control loop must never wait on the viewer: :meth:`LatestQueue.put` never blocks and, when the queue is
full, drops the oldest item. The viewer thread takes the newest item and discards anything older, so a slow or
absent browser costs the loop one ``deque.append`` per tick.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestQueue(Generic[T]):
    """A bounded queue whose consumer only ever wants the newest item.

    Args:
        maxlen: items kept at most; a ``put`` on a full queue drops the oldest (counted in :attr:`dropped`).
    """

    def __init__(self, maxlen: int = 2) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self._items: deque[T] = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.put_count = 0
        self.dropped = 0
        self._closed = False

    def put(self, item: T) -> None:
        """Add ``item`` without ever blocking; the oldest item goes when the queue is full."""
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self.put_count += 1
            self._cond.notify()

    def get_latest(self, timeout: float | None = None) -> T | None:
        """The newest item (older ones are dropped), waiting up to ``timeout`` s; None on timeout or close."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            if not self._items:
                return None
            item = self._items.pop()
            self.dropped += len(self._items)
            self._items.clear()
            return item

    def close(self) -> None:
        """Wake any waiting consumer; later ``get_latest`` calls return what is left, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
