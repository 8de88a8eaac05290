"""Specific errors of the data layer; each message names the file (and key or step) at fault.

``DataError``, ``EpisodeFormatError`` and ``EpisodeStateError`` are the raw-episode format's
(:mod:`robot.errors`, beside :mod:`robot.episode`), re-exported here: one class each, caught by either name.
"""

from robot.errors import DataError, EpisodeFormatError, EpisodeStateError

__all__ = [
    "DataError",
    "EmptySplitError",
    "EpisodeFormatError",
    "EpisodeStateError",
    "ImplausibleEpisodeError",
    "ManifestError",
    "MissingEpisodeError",
    "NonFiniteSampleError",
    "OptionError",
    "StatsError",
]


class NonFiniteSampleError(DataError, ValueError):
    """A training sample holds NaN or inf; the message names the episode file, the key and the step."""


class ManifestError(EpisodeFormatError):
    """A manifest that is missing, unreadable or malformed (names the manifest file)."""


class EmptySplitError(ManifestError):
    """A manifest (or list of episodes) with no episode in the asked split; names the manifest and the split."""


class MissingEpisodeError(ManifestError):
    """Episode files that a manifest lists but that do not exist; names the manifest and the missing paths."""


class StatsError(DataError, ValueError):
    """Normalisation statistics that are malformed or cannot be read (names the file or field)."""


class ImplausibleEpisodeError(EpisodeFormatError):
    """An episode whose proprio or actions cannot be a real robot's (NaN or inf, a position far outside any
    workspace, a jump no arm makes in one tick); names the episode, the key and the step. It is not converted."""


class OptionError(DataError, ValueError):
    """A data command's option that cannot work (a text encoder that does not import, a negative count)."""
