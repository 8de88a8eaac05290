"""The progress line of long commands (robot/progress.py): counts and ETA on a terminal, quiet elsewhere."""

from __future__ import annotations

import io

import pytest
from fakes.terminal import FakeTerminal

from robot.progress import Progress, format_duration


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def last_line(text: str) -> str:
    return text.split("\r")[-1].rstrip()


def test_on_a_terminal_it_shows_counts_and_an_eta_from_the_rate_so_far():
    term, clock = FakeTerminal(), Clock()
    p = Progress(label="convert", total=80, unit="episodes", stream=term, clock=clock)
    clock.t += 30.0
    p.update(20, note="2540 frames")
    # 20 episodes in 30 s: the 60 left take 90 s (1.5 min)
    assert last_line(term.getvalue()) == "[convert] 20/80 episodes 25% | 30 s, ETA 1.5 min | 2540 frames"
    clock.t += 0.05  # within the redraw interval: not redrawn
    p.update(1)
    assert last_line(term.getvalue()).startswith("[convert] 20/80")
    clock.t += 270.0  # 300.05 s for 22: the 58 left take 58 * 300.05 / 22 s
    p.update(1)
    assert last_line(term.getvalue()) == (
        f"[convert] 22/80 episodes 28% | 5.0 min, ETA {format_duration(58 * 300.05 / 22)} | 2540 frames"
    )
    p.set(80, note="10160 frames")  # the last update is always drawn
    assert last_line(term.getvalue()).startswith("[convert] 80/80 episodes 100% | 5.0 min |")
    summary = "[convert] 80/80 episodes converted, 10160 frames, 5.0 min"
    assert p.close("80/80 episodes converted, 10160 frames") == summary
    out = term.getvalue()
    assert out.endswith("\r" + summary + "\n")
    assert "\n" not in out[: -len(summary) - 1]  # the status was one redrawn line


def test_the_eta_of_a_resumed_run_counts_only_this_runs_rate():
    term, clock = FakeTerminal(), Clock()
    p = Progress(label="train", total=1000, unit="steps", stream=term, initial=900, clock=clock)
    assert p.eta_s() is None
    clock.t += 10.0
    p.update(10)
    assert p.eta_s() == pytest.approx(90.0)
    assert last_line(term.getvalue()) == "[train] 910/1000 steps 91% | 10 s, ETA 1.5 min"


def test_not_on_a_terminal_only_the_summary_is_printed():
    pipe, clock = io.StringIO(), Clock()
    p = Progress(label="eval", total=3, unit="trials", stream=pipe, clock=clock)
    for _ in range(3):
        clock.t += 5.0
        p.update(1, note="1 success")
    assert pipe.getvalue() == ""
    p.close("1/3 trials succeeded")
    assert pipe.getvalue() == "[eval] 1/3 trials succeeded, 15 s\n"


def test_no_progress_prints_nothing_even_on_a_terminal():
    term, clock = FakeTerminal(), Clock()
    with Progress(label="collect", total=4, unit="demos", stream=term, enabled=False, clock=clock) as p:
        clock.t += 1.0
        p.update(4)
        p.write("a line of the command's own", file=io.StringIO())
    assert term.getvalue() == ""


def test_a_commands_own_line_does_not_tear_the_status_line():
    term, out, clock = FakeTerminal(), FakeTerminal(), Clock()
    p = Progress(label="eval", total=2, unit="trials", stream=term, clock=clock)
    clock.t += 4.0
    p.update(1)
    p.write("trial 1 SUCCESS", file=out)
    assert out.getvalue() == "trial 1 SUCCESS\n"
    # cleared (blanks over the old line) before the line, redrawn after it
    drawn = "[eval] 1/2 trials 50% | 4 s, ETA 4 s"
    assert term.getvalue() == "\r" + drawn + "\r" + " " * len(drawn) + "\r" + "\r" + drawn


def test_without_a_total_it_counts_with_no_eta_and_durations_read_well():
    term, clock = FakeTerminal(), Clock()
    p = Progress(label="collect", total=None, unit="demos", stream=term, clock=clock)
    clock.t += 3.0
    p.update(2)
    assert last_line(term.getvalue()) == "[collect] 2 demos | 3 s"
    said = [format_duration(s) for s in (0.4, 89, 258, 5399, 7200)]
    assert said == ["0 s", "89 s", "4.3 min", "90.0 min", "2.0 h"]
