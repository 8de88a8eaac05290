"""The results table in the paper's layout: one row per task, in-domain and in-the-wild columns, each cell
the success rate over its trials with the 95% Wilson interval; per-scene rows below."""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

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
    """Successes over trials, with the rate and its 95% Wilson interval (fractions)."""

    successes: int
    trials: int

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)

    def markdown(self) -> str:
        lo, hi = self.ci
        return f"{100 * self.rate:.0f}% ({self.successes}/{self.trials}) [{100 * lo:.0f}, {100 * hi:.0f}]"


def cells(results: Sequence[Any], key: str = "setting") -> dict[tuple[str, str], Cell]:
    """(task, ``key`` value) -> Cell over the results (``key``: ``setting`` or ``scene_id``)."""
    counts: dict[tuple[str, str], list[int]] = {}
    for r in results:
        c = counts.setdefault((r.task, getattr(r, key)), [0, 0])
        c[0] += int(bool(r.success))
        c[1] += 1
    return {k: Cell(v[0], v[1]) for k, v in counts.items()}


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
    lines += [
        "",
        "Cells: success rate (successes/trials) [95% Wilson interval, %].",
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
    return "\n".join(lines) + "\n"


def write_reports(results: Sequence[Any], out: str | Path, *, policy: str = "policy") -> dict[str, Path]:
    """Writes ``results.md``, ``results.csv`` (one row per task and setting) and ``trials.csv``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "results.md", "csv": out / "results.csv", "trials": out / "trials.csv"}
    paths["markdown"].write_text(markdown_table(results, policy=policy))
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["task", "setting", "policy", "successes", "trials", "success_rate", "ci95_low", "ci95_high"]
        )
        for (task, setting), c in cells(results).items():
            lo, hi = c.ci
            w.writerow(
                [task, setting, policy, c.successes, c.trials, f"{c.rate:.4f}", f"{lo:.4f}", f"{hi:.4f}"]
            )
    if results:
        names = [f.name for f in dataclasses.fields(results[0])]
        with open(paths["trials"], "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=names)
            w.writeheader()
            for r in results:
                w.writerow(dataclasses.asdict(r))
    return paths
