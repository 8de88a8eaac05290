"""Errors of the training layer; each message names the file, step or setting at fault."""

from __future__ import annotations


class TrainingError(RuntimeError):
    """Base class of the training layer's errors."""


class TrainingDataError(TrainingError, ValueError):
    """A batch cannot be formed (no language embedding, mixed point counts). Manifest and missing-file errors
    are the data layer's (:mod:`fp3.data.errors`)."""


class ActionRangeError(TrainingDataError):
    """A normalised action lies outside [-1, 1] (the stats do not cover this data); names episode and step."""


class NonFiniteLossError(TrainingError):
    """The loss became NaN or inf; names the step and the samples of the batch, and where the dump is."""


class ConfigMismatchError(TrainingError):
    """The ranks of a distributed run were started with different configs."""


class CheckpointStateError(TrainingError):
    """A training checkpoint (or a LoRA checkpoint and its base) cannot be used as asked."""
