"""The FP3 evaluation protocol in the twin (``fp3 eval``): see :mod:`fp3.evaluation.protocol` and docs/eval.md."""

from fp3.evaluation.protocol import (
    NO_CHUNK,
    EvalConfig,
    Evaluation,
    TrialResult,
    TrialSpec,
    load_trials,
    plan_trials,
)
from fp3.evaluation.report import Cell, cells, markdown_table, write_reports
from fp3.evaluation.stats import wilson_interval

__all__ = [
    "NO_CHUNK",
    "Cell",
    "EvalConfig",
    "Evaluation",
    "TrialResult",
    "TrialSpec",
    "cells",
    "load_trials",
    "markdown_table",
    "plan_trials",
    "wilson_interval",
    "write_reports",
]
