"""The one way ``fp3 demo``, ``fp3 eval`` and ``fp3 run`` turn their options into an FP3 chunk policy.

It resolves the checkpoint path (the shipped one when the command has it as its default), checks the device,
chooses how the instruction is embedded (a zero embedding, or the CLIP language cache) and loads the
checkpoint into a :class:`fp3.runner.policies.FP3ChunkPolicy`. Every refusal is a
:class:`CheckpointOptionError` whose message is the command's one error line and whose ``status`` is the
exit status: 2 for a bad option or file, 3 for a policy that cannot be built on this installation.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any, Literal, TextIO

#: exit status of an option or file the user can fix (as for a usage error)
BAD_INPUT = 2
#: exit status of a policy this installation cannot build (a missing package, no way to embed language)
UNAVAILABLE = 3

ZERO_LANGUAGE_WARNING = (
    "WARNING: no --language-cache given: the policy gets a zero language embedding and ignores the "
    "instruction (fine for a random or language-free checkpoint; not for a trained one)."
)


class CheckpointOptionError(Exception):
    """A checkpoint option that cannot give a policy; ``str(e)`` is the ``fp3 <command>: ...`` line."""

    def __init__(self, message: str, *, status: int) -> None:
        super().__init__(message)
        self.status = status


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """A checkpoint loaded for a command.

    Attributes:
        policy: the ``FP3ChunkPolicy``.
        path: the checkpoint it came from.
        language: ``"zero"`` (a zero embedding; the instruction is ignored) or ``"cache"`` (CLIP, cached).
    """

    policy: Any
    path: Path
    language: Literal["zero", "cache"]

    @property
    def name(self) -> str:
        """How tables and logs name the policy."""
        return f"FP3 {self.path.name}"


def checkpoint_path(
    checkpoint: str, *, command: str, shipped_default: bool = False, otherwise: str = ""
) -> Path:
    """The checkpoint folder or file that ``--checkpoint`` names, checked to exist.

    Args:
        checkpoint: the option's value; empty means the command's default.
        command: the command's name, for the error line.
        shipped_default: an empty ``checkpoint`` means the shipped one (``fp3 demo``); else it is an error.
        otherwise: what else the command takes instead of a checkpoint, for that error (e.g. ``--scripted``).
    """
    if not checkpoint:
        if shipped_default:
            from fp3.checkpoints import ShippedCheckpointMissing, shipped_checkpoint

            try:
                return shipped_checkpoint()
            except ShippedCheckpointMissing as e:
                raise CheckpointOptionError(f"fp3 {command}: {e}", status=BAD_INPUT) from e
        hint = f" (or {otherwise})" if otherwise else ""
        raise CheckpointOptionError(f"fp3 {command}: give --checkpoint PATH{hint}", status=BAD_INPUT)
    path = Path(checkpoint)
    if not path.exists():
        raise CheckpointOptionError(
            f"fp3 {command}: checkpoint {path}: no such file or folder", status=BAD_INPUT
        )
    return path


def load_checkpoint_policy(
    path: Path,
    *,
    command: str,
    device: str | None = None,
    language_cache: str = "",
    clip_weights: str = "",
    zero_language: bool = False,
    zero_language_fallback: bool = True,
    seed: int | None = 0,
    stderr: TextIO | None = None,
) -> LoadedPolicy:
    """Load ``path`` (from :func:`checkpoint_path`) as an ``FP3ChunkPolicy``.

    Args:
        path: our checkpoint folder or a released FP3 ``.pth``.
        command: the command's name, for the messages.
        device: torch device (checked before the load; None: cuda if available, else cpu).
        language_cache: folder of cached CLIP instruction embeddings ("" for none).
        clip_weights: CLIP weights that fill the cache on a miss ("" for none).
        zero_language: feed a zero language embedding (a checkpoint trained without language).
        zero_language_fallback: with neither ``zero_language`` nor a cache, fall back to the zero embedding
            with a warning (the twin) instead of refusing (the real robot: a trained policy must hear its
            instruction).
        seed: seeds the diffusion noise of each chunk (None: fresh noise).
        stderr: where the warning and the loading line go (default ``sys.stderr``).
    """
    from fp3.model.checkpoint import CheckpointError
    from fp3.model.device import check_device
    from fp3.runner.policies import FP3ChunkPolicy, PolicyUnavailableError

    err = stderr if stderr is not None else sys.stderr
    check_device(device)
    zero = zero_language or (zero_language_fallback and not language_cache)
    if zero and not zero_language:
        print(ZERO_LANGUAGE_WARNING, file=err)
    print(f"[{command}] loading the checkpoint {path} ...", file=err, flush=True)
    try:
        policy = FP3ChunkPolicy.from_checkpoint(
            path,
            device=device,
            language_cache=language_cache or None,
            clip_weights=clip_weights or None,
            zero_language=zero,
            seed=seed,
        )
    except PolicyUnavailableError as e:
        raise CheckpointOptionError(f"fp3 {command}: {e}", status=UNAVAILABLE) from e
    except CheckpointError as e:  # its message names the checkpoint and the file at fault
        raise CheckpointOptionError(f"fp3 {command}: {e}", status=BAD_INPUT) from e
    except (OSError, ValueError, KeyError) as e:
        raise CheckpointOptionError(
            f"fp3 {command}: could not load checkpoint {path}: {e}", status=BAD_INPUT
        ) from e
    return LoadedPolicy(policy=policy, path=path, language="zero" if zero else "cache")
