"""A one-line progress status for long commands (collection over a plan, conversion, training, eval).

On a terminal it redraws one line on stderr: ``[convert] 12/80 episodes 15% | 1.2 min, ETA 6.3 min | 1500
frames``; at the end it prints one summary line (``[convert] 80/80 episodes converted, 10160 frames, 4.3
min``). It is quiet when the stream is not a terminal (a log file, a pipe: the summary line still comes,
since it is a result) and silent, summary too, when the command's ``--no-progress`` turned it off. It lives
in ``robot`` because ``teleop`` (collection) uses it, and ``teleop`` imports nothing of ``fp3``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

#: seconds between two redraws of the line (the last update is always drawn)
REDRAW_S = 0.2


def format_duration(seconds: float) -> str:
    """``12 s``, ``4.3 min``, ``1.2 h``: a duration as people read it in a status line."""
    s = max(0.0, float(seconds))
    if s < 90:
        return f"{s:.0f} s"
    if s < 90 * 60:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is an interactive terminal (a closed or odd stream is not)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class Progress:
    """Counts of ``total`` things done, the elapsed time, an ETA and a note, on one redrawn line.

    Args:
        label: what runs, shown as ``[label]`` (e.g. ``convert``, ``eval``, ``collect``).
        total: how many things the run will do; None when unknown (no percentage, no ETA).
        unit: what is counted (``episodes``, ``steps``, ``trials``, ``demos``).
        enabled: False (``--no-progress``) prints nothing at all, not even the summary.
        stream: where the line goes (default: ``sys.stderr``); not a terminal: only the summary.
        initial: already done when the run starts (a resumed training run); the ETA counts only this run's
            rate.
        redraw: True redraws one line in place (throttled); False prints each update as its own line, for
            a loop that prints its own text between updates (collection's prompts and tables).
        clock: seconds, monotonic (tests pass a fake).
    """

    def __init__(
        self,
        *,
        label: str,
        total: int | None,
        unit: str,
        enabled: bool = True,
        stream: TextIO | None = None,
        initial: int = 0,
        redraw: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.label = label
        self.total = total
        self.unit = unit
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.live = enabled and is_terminal(self.stream)
        self.initial = initial
        self.redraw = redraw
        self.done = initial
        self.note = ""
        self._clock = clock
        self._t0 = clock()
        self._last_draw = -float("inf")
        self._width = 0
        self._closed = False

    # -------------------------------------------------------------------------------------------- updates
    @property
    def elapsed_s(self) -> float:
        return self._clock() - self._t0

    def eta_s(self) -> float | None:
        """Seconds left at this run's rate so far; None before the first thing is done or without a total."""
        ran = self.done - self.initial
        if self.total is None or ran <= 0:
            return None
        return self.elapsed_s / ran * max(0, self.total - self.done)

    def update(self, advance: int = 1, *, note: str | None = None) -> None:
        """``advance`` more things done; ``note`` replaces the line's tail (a loss, a success count)."""
        self.set(self.done + advance, note=note)

    def set(self, done: int, *, note: str | None = None) -> None:
        """``done`` things done so far."""
        self.done = done
        if note is not None:
            self.note = note
        if not self.live:
            return
        if not self.redraw:
            print(self.status(), file=self.stream, flush=True)
            return
        finished = self.total is not None and done >= self.total
        if finished or self._clock() - self._last_draw >= REDRAW_S:
            self._draw()

    def status(self) -> str:
        """The status line as drawn (without the carriage return)."""
        count = f"{self.done}/{self.total}" if self.total is not None else f"{self.done}"
        parts = [f"[{self.label}] {count} {self.unit}"]
        if self.total:
            parts[0] += f" {100 * self.done / self.total:.0f}%"
        timing = format_duration(self.elapsed_s)
        eta = self.eta_s()
        if eta is not None and (self.total is None or self.done < self.total):
            timing += f", ETA {format_duration(eta)}"
        parts.append(timing)
        if self.note:
            parts.append(self.note)
        return " | ".join(parts)

    def write(self, line: str, *, file: TextIO | None = None) -> None:
        """Print a line of the command's own output without tearing the status line (cleared, redrawn)."""
        out = file if file is not None else sys.stdout
        redrawn = self.live and self.redraw
        if redrawn:
            self._clear()
        print(line, file=out, flush=True)
        if redrawn and not self._closed:
            self._draw()

    def close(self, summary: str | None = None) -> str:
        """End the line; print ``[label] <summary>, <elapsed>`` (default summary: the counts). Returns it."""
        said = summary if summary is not None else self._counts()
        text = f"[{self.label}] {said}, {format_duration(self.elapsed_s)}"
        if self._closed:
            return text
        self._closed = True
        if self.live:
            self._clear()
        if self.enabled:
            print(text, file=self.stream, flush=True)
        return text

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- drawing
    def _counts(self) -> str:
        count = f"{self.done}/{self.total}" if self.total is not None else f"{self.done}"
        return f"{count} {self.unit}"

    def _draw(self) -> None:
        line = self.status()
        pad = max(0, self._width - len(line))
        self.stream.write("\r" + line + " " * pad)
        self.stream.flush()
        self._width = len(line)
        self._last_draw = self._clock()

    def _clear(self) -> None:
        if self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0
