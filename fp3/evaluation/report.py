"""The results table in the paper's layout: one row per task, in-domain and in-the-wild columns, each cell
the success rate over its trials with the 95% Wilson interval; per-scene rows below; then the phase funnel
(how many trials got at least to each phase, per setting) and the per-trial measures of the policy.

A trial whose policy never produced a chunk (``end_state`` ``no_chunk``) is an error, not a failure: it is
left out of every rate and interval (and of the funnel) and counted in its own column, so a checkpoint that
cannot run here never reads as a bad policy."""

from __future__ import annotations

import csv
import dataclasses
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fp3.evaluation.protocol import NO_CHUNK
from fp3.evaluation.stats import wilson_interval

#: the FP3 paper's success rates (%), 20 trials each: (in-domain, in the wild)
PAPER_FP3: dict[str, tuple[float, float]] = {
    "clean_table": (100.0, 95.0),
    "stand_up_cup": (95.0, 75.0),
    "fold_towel": (90.0, 85.0),
    "pour_water": (95.0, 75.0),
}
TASK_TITLES = {
    "clean_table": "Clean Table",
    "stand_up_cup": "Stand up Cup",
    "fold_towel": "Fold Towel",
    "pour_water": "Pour Water",
}
SETTING_TITLES = {"in_domain": "In-domain", "in_the_wild": "In-the-wild"}


@dataclasses.dataclass(frozen=True)
class Cell:
    """Successes over the scored trials, with the rate and its 95% Wilson interval (fractions).

    Attributes:
        successes: trials that succeeded.
        trials: scored trials (successes and failures; the no-chunk errors are not among them).
        no_chunk: trials whose policy never produced a chunk: errors, counted apart.
    """

    successes: int
    trials: int
    no_chunk: int = 0

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else math.nan

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials) if self.trials else (math.nan, math.nan)

    def markdown(self) -> str:
        errors = f"{self.no_chunk} no-chunk error{'s' if self.no_chunk > 1 else ''}"
        if not self.trials:
            return f"no scored trial ({errors})"
        lo, hi = self.ci
        text = f"{100 * self.rate:.0f}% ({self.successes}/{self.trials}) [{100 * lo:.0f}, {100 * hi:.0f}]"
        return text + (f" + {errors}" if self.no_chunk else "")


def is_no_chunk(result: Any) -> bool:
    """Whether a trial ended without a single chunk from its policy (an error, not a failure)."""
    return getattr(result, "end_state", "") == NO_CHUNK


def cells(results: Sequence[Any], key: str = "setting") -> dict[tuple[str, str], Cell]:
    """(task, ``key`` value) -> Cell over the results (``key``: ``setting`` or ``scene_id``); the no-chunk
    errors are counted apart, not as trials."""
    counts: dict[tuple[str, str], list[int]] = {}
    for r in results:
        c = counts.setdefault((r.task, getattr(r, key)), [0, 0, 0])
        if is_no_chunk(r):
            c[2] += 1
            continue
        c[0] += int(bool(r.success))
        c[1] += 1
    return {k: Cell(*v) for k, v in counts.items()}


def markdown_table(results: Sequence[Any], *, policy: str = "policy", paper: bool = True) -> str:
    """The paper's table (tasks x settings), then the per-scene breakdown."""
    by_setting = cells(results)
    tasks = list(dict.fromkeys(r.task for r in results))
    settings = [s for s in SETTING_TITLES if any(k[1] == s for k in by_setting)]
    head = "| Task | Policy | " + " | ".join(SETTING_TITLES[s] for s in settings) + " |"
    lines = [head, "|" + "---|" * (2 + len(settings))]
    for t in tasks:
        row = [by_setting[(t, s)].markdown() if (t, s) in by_setting else "-" for s in settings]
        lines.append(f"| {TASK_TITLES.get(t, t)} | {policy} | " + " | ".join(row) + " |")
        if paper and t in PAPER_FP3:
            ref = dict(zip(SETTING_TITLES, PAPER_FP3[t]))
            lines.append(
                f"| {TASK_TITLES.get(t, t)} | FP3 (paper, real robot) | "
                + " | ".join(f"{ref[s]:.0f}% (20 trials)" for s in settings)
                + " |"
            )
    errors = sum(map(is_no_chunk, results))
    lines += [
        "",
        "Cells: success rate (successes/trials) [95% Wilson interval, %].",
    ]
    if errors:
        lines.append(
            f"{errors} of {len(results)} trials ended without a single chunk from the policy (end_state "
            f"{NO_CHUNK}): errors, not failures; they are left out of the rates and intervals and counted apart "
            '("+ N no-chunk errors"); see trials.csv for why.'
        )
    lines += [
        "",
        "| Task | Setting | Scene | Object | Success |",
        "|---|---|---|---|---|",
    ]
    by_scene = cells(results, key="scene_id")
    seen: set[tuple[str, str]] = set()
    for r in results:
        k = (r.task, r.scene_id)
        if k in seen:
            continue
        seen.add(k)
        lines.append(
            f"| {TASK_TITLES.get(r.task, r.task)} | {SETTING_TITLES.get(r.setting, r.setting)} | "
            f"{r.scene_id} | {r.object_id} | {by_scene[k].markdown()} |"
        )
    lines += ["", *funnel_table(results), "", *measures_table(results)]
    return "\n".join(lines) + "\n"


#: the funnel's column titles, per phase (robot.sim.tasks.PHASES)
PHASE_TITLES = {
    "reached": "Reached",
    "grasped": "Grasped",
    "lifted": "Lifted",
    "over_target": "Over the target",
    "success": "Success",
}
#: what "over the target" is in each task
OVER_TARGET = {"clean_table": "above the bin's opening", "stand_up_cup": "turned upright"}


def _groups(results: Sequence[Any]) -> list[tuple[str, str, list[Any]]]:
    """(task, setting, its results) in the table's order."""
    out: dict[tuple[str, str], list[Any]] = {}
    for r in results:
        out.setdefault((r.task, r.setting), []).append(r)
    order = list(SETTING_TITLES)
    tasks = list(dict.fromkeys(r.task for r in results))
    return [
        (t, s, out[(t, s)])
        for t, s in sorted(out, key=lambda k: (tasks.index(k[0]), order.index(k[1]) if k[1] in order else 9))
    ]


def funnel_table(results: Sequence[Any]) -> list[str]:
    """The phase funnel (Markdown lines): per task and setting, how many scored trials got at least to each
    phase (robot.sim.tasks.PhaseTracker), and the no-chunk errors apart."""
    from robot.sim.tasks import PHASES, TASKS, phase_rank

    lines = [
        "Phase funnel: scored trials that got at least to each phase (no-chunk errors apart).",
        "",
        "| Task | Setting | Trials | " + " | ".join(PHASE_TITLES[p] for p in PHASES) + " | No chunk |",
        "|" + "---|" * (4 + len(PHASES)),
    ]
    for task, setting, group in _groups(results):
        scored = [r for r in group if not is_no_chunk(r)]
        ranks = [phase_rank(getattr(r, "furthest_phase", "")) for r in scored]
        known = [k for k in ranks if k >= 0]
        if known:
            row = [
                f"{n} ({100 * n / len(known):.0f}%)"
                for n in (sum(k >= i + 1 for k in known) for i in range(5))
            ]
        else:
            row = ["-"] * len(PHASES)
        trials = f"{len(known)}" if len(known) == len(scored) else f"{len(known)} of {len(scored)} recorded"
        lines.append(
            f"| {TASK_TITLES.get(task, task)} | {SETTING_TITLES.get(setting, setting)} | {trials} | "
            + " | ".join(row)
            + f" | {len(group) - len(scored)} |"
        )
    tasks = list(dict.fromkeys(r.task for r in results))
    over = "; ".join(f"{TASK_TITLES.get(t, t)}: {OVER_TARGET[t]}" for t in tasks if t in OVER_TARGET)
    known = [TASKS[t] for t in tasks if t in TASKS]
    reach = "/".join(dict.fromkeys(f"{100 * t.reach_distance:g}" for t in known)) or "2.5"
    lift = "/".join(dict.fromkeys(f"{100 * t.lift_height:g}" for t in known)) or "3"
    lines += [
        "",
        f"Phases (from the twin's true state; docs/eval.md): reached, some part of the gripper within {reach} cm "
        f"of the object; grasped, both fingers on it, closed; lifted, grasped and {lift} cm up; over the target"
        + (f" ({over})" if over else "")
        + "; success, the task's check held. Each counts once the one before it was reached.",
    ]
    return lines


def _median(values: Sequence[float]) -> str:
    return f"{statistics.median(values):.1f}" if values else "-"


def measures_table(results: Sequence[Any]) -> list[str]:
    """The per-trial measures of the policy (Markdown lines), medians over each setting's scored trials."""
    lines = [
        "Per-trial measures, medians over the scored trials: the closest gripper-object distance (mm), the tick "
        "of the first close (over the trials that closed), how often the gripper command crossed 0.5, and the "
        "mean within-chunk jerk (mm).",
        "",
        "| Task | Setting | Closest (mm) | First close (tick) | Closed | Gripper crossings | Chunk jerk (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, setting, group in _groups(results):
        scored = [r for r in group if not is_no_chunk(r)]

        def values(name: str, scored: list[Any] = scored) -> list[float]:
            return [v for v in (getattr(r, name, None) for r in scored) if v is not None]

        closes = values("first_close_tick")
        closed = [v for v in closes if v >= 0]
        lines.append(
            f"| {TASK_TITLES.get(task, task)} | {SETTING_TITLES.get(setting, setting)} | "
            f"{_median(values('closest_distance_mm'))} | {_median(closed)} | "
            f"{f'{len(closed)}/{len(closes)}' if closes else '-'} | {_median(values('gripper_crossings'))} | "
            f"{_median(values('chunk_jerk_mm'))} |"
        )
    return lines


def write_reports(results: Sequence[Any], out: str | Path, *, policy: str = "policy") -> dict[str, Path]:
    """Writes ``results.md``, ``results.csv`` (one row per task and setting; ``trials`` counts the scored
    trials, ``no_chunk`` the errors apart) and ``trials.csv``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "results.md", "csv": out / "results.csv", "trials": out / "trials.csv"}
    paths["markdown"].write_text(markdown_table(results, policy=policy))
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "task",
                "setting",
                "policy",
                "successes",
                "trials",
                "success_rate",
                "ci95_low",
                "ci95_high",
                "no_chunk",
            ]
        )
        for (task, setting), c in cells(results).items():
            lo, hi = c.ci
            rates = [f"{v:.4f}" if c.trials else "" for v in (c.rate, lo, hi)]
            w.writerow([task, setting, policy, c.successes, c.trials, *rates, c.no_chunk])
    if results:
        names = [f.name for f in dataclasses.fields(results[0])]
        with open(paths["trials"], "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=names)
            w.writeheader()
            for r in results:
                w.writerow(dataclasses.asdict(r))
    return paths
