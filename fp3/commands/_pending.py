"""The plain message of a command whose implementation has not landed yet."""

from __future__ import annotations

import sys

#: exit status of a command that is not implemented yet (distinct from usage errors, 2)
NOT_IMPLEMENTED = 3


def not_implemented(command: str, *, issue: int, missing: str) -> int:
    """Say plainly that ``fp3 <command>`` does not work yet, and what is missing; returns the exit status."""
    print(
        f"fp3 {command}: not implemented yet. {missing} It lands with issue #{issue}; nothing was done.",
        file=sys.stderr,
    )
    return NOT_IMPLEMENTED
