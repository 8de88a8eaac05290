"""Checks of user-given output paths, made before any work (before the arm moves or the first file converts),
so that a run never ends with its result unwritable: a file where a folder must be, a folder where a file must
be, or a parent nobody may write to."""

from __future__ import annotations

import os
from pathlib import Path

from robot.errors import ConfigError


class OutputPathError(ConfigError):
    """An output path that cannot be written; the message names the option and the path at fault."""


def _nearest_existing(p: Path) -> Path:
    for parent in p.parents:
        if parent.exists():
            return parent
    return Path(".")


def _check_parent(p: Path, option: str) -> None:
    anc = _nearest_existing(p)
    if not anc.is_dir():
        raise OutputPathError(f"{option} {p}: {anc} is a file, so nothing can be written under it")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputPathError(f"{option} {p}: {anc} is not writable")


def check_output_file(
    path: str | os.PathLike, *, option: str, suffixes: tuple[str, ...] = (), overwrite: bool = True
) -> Path:
    """``path`` as a file that can be written (created with its missing folders, or replaced when
    ``overwrite``); ``suffixes``: the names it may end with (e.g. ``(".pdf",)``)."""
    p = Path(path)
    if not str(path):
        raise OutputPathError(f"{option}: give a file name")
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputPathError(f"{option} {p}: the file name must end in {' or '.join(suffixes)}")
    if p.is_dir():
        raise OutputPathError(f"{option} {p}: is a folder; give a file name")
    if p.exists():
        if not overwrite:
            raise OutputPathError(f"{option} {p}: exists already")
        if not os.access(p, os.W_OK) or not os.access(p.parent, os.W_OK | os.X_OK):
            raise OutputPathError(f"{option} {p}: exists and cannot be replaced (no write permission)")
        return p
    _check_parent(p, option)
    return p


def check_output_dir(path: str | os.PathLike, *, option: str) -> Path:
    """``path`` as a folder that exists and is writable, or that can be created."""
    p = Path(path)
    if not str(path):
        raise OutputPathError(f"{option}: give a folder")
    if p.exists():
        if not p.is_dir():
            raise OutputPathError(f"{option} {p}: is a file, not a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputPathError(f"{option} {p}: is not writable")
        return p
    _check_parent(p, option)
    return p


def check_input_file(path: str | os.PathLike, *, option: str) -> Path:
    """``path`` as an existing regular file (a folder or a missing path named as such)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a folder, not a file")
    if not p.is_file():
        raise ConfigError(f"{option} {p}: no such file")
    return p
