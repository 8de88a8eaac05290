"""Training checkpoints: written atomically, found again after any crash, resumed bit-for-bit.

Layout of a run folder::

    <out>/checkpoints/step_00001000/     one complete checkpoint (the rename into this name is the commit)
        model.safetensors config.json normalization.json extra.json   (full training: a plain, loadable checkpoint)
        adapter.safetensors adapter.json config.json normalization.json (LoRA: adapters + the base's hash)
        ema.safetensors                  (when EMA is on)
        training_state.pt                optimiser, scheduler, step, RNG states of every rank, train config
    <out>/checkpoints/LATEST             the newest folder's name (for people; the loader scans the folders),
                                         replaced atomically after each checkpoint is committed

Everything is first written into ``.tmp-step_...`` beside it, flushed to disk, then renamed, so a run killed at
any moment leaves the previous checkpoint whole, and a half-written one is never mistaken for a checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fp3.training.errors import CheckpointStateError


def data_digest(manifest: str | os.PathLike) -> str:
    """SHA-256 of what a run trains on, whatever its files are called: for each manifest entry in order, its
    split, its instruction and its proprio and actions. A resume compares it, so the same data named by
    another path (absolute, relative, moved, or collected again under new timestamps) resumes, and other data
    under the same path does not."""
    from fp3.data.processed import ProcessedFile, read_manifest

    h = hashlib.sha256()
    for entry in read_manifest(manifest):
        h.update(json.dumps([entry.train, entry.lang]).encode())
        with ProcessedFile(entry.path) as f:
            for key, array in sorted(f.low_dim().items()):
                h.update(key.encode())
                h.update(np.ascontiguousarray(array, np.float64).tobytes())
    return h.hexdigest()


STATE_FILE = "training_state.pt"
EMA_FILE = "ema.safetensors"
_STEP_DIR = re.compile(r"^step_(\d{8,})$")


def checkpoint_root(out: str | os.PathLike) -> Path:
    return Path(out) / "checkpoints"


def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


def _fsync_tree(folder: Path) -> None:
    for f in folder.iterdir():
        if f.is_file():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
    try:
        fd = os.open(folder, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:  # some filesystems do not fsync directories
        pass


def commit(tmp: Path, final: Path) -> None:
    """Move a completely written ``tmp`` folder to ``final`` (replacing an older one of that name)."""
    _fsync_tree(tmp)
    if final.exists():
        old = final.with_name(f".old-{final.name}-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    write_latest(final.parent, final.name)


def write_latest(root: Path, name: str) -> None:
    """Point ``root/LATEST`` at ``name`` atomically (written beside it, flushed, renamed)."""
    lt = root / f".LATEST.tmp-{os.getpid()}"
    with open(lt, "w") as fh:
        fh.write(name + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(lt, root / "LATEST")


def tmp_dir(root: Path, step: int) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    t = root / f".tmp-{step_dir_name(step)}-{os.getpid()}"
    if t.exists():
        shutil.rmtree(t)
    t.mkdir()
    return t


def list_checkpoints(out: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, oldest first."""
    root = checkpoint_root(out)
    if not root.is_dir():
        return []
    found = []
    for d in root.iterdir():
        m = _STEP_DIR.match(d.name)
        if m and d.is_dir() and (d / STATE_FILE).is_file():
            found.append((int(m.group(1)), d))
    return sorted(found)


def latest_checkpoint(out: str | os.PathLike) -> Path | None:
    found = list_checkpoints(out)
    return found[-1][1] if found else None


#: what makes a folder a run's (``fp3 train`` refuses to start a new run over one)
RUN_MARKERS = ("checkpoints", "metrics.jsonl", "base", "tensorboard")


def existing_run(out: str | os.PathLike) -> list[str]:
    """The names in ``out`` that belong to an earlier run (empty for a new or empty folder)."""
    p = Path(out)
    if not p.is_dir():
        return []
    return [n for n in RUN_MARKERS if _holds_something(p / n)]


def _holds_something(p: Path) -> bool:
    """A non-empty file, or a folder with anything in it (empty ones left by a failed start are not a run)."""
    return (p.is_file() and p.stat().st_size > 0) or (p.is_dir() and any(p.iterdir()))


def check_out(out: str | os.PathLike, *, resume: bool, overwrite: bool) -> None:
    """Refuse an ``out`` that cannot hold this run, before any work: a file (or a file above it), or the folder of
    an earlier run when neither ``resume`` nor ``overwrite`` says what to do with it."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise CheckpointStateError(f"--out {p}: is a file, not a run folder")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise CheckpointStateError(
                    f"--out {p}: {parent} is a file, so no folder can be made under it"
                )
            if not os.access(parent, os.W_OK | os.X_OK):
                raise CheckpointStateError(f"--out {p}: {parent} is not writable")
            break
    if resume or overwrite:
        return
    found = existing_run(p)
    if found:
        raise CheckpointStateError(
            f"--out {p} already holds a run ({', '.join(found)}); pass --resume to continue it, --overwrite to "
            "replace it, or choose another --out"
        )


def clear_run(out: str | os.PathLike) -> list[str]:
    """Delete an earlier run's files from ``out`` (``--overwrite``); returns what was deleted."""
    p = Path(out)
    gone = existing_run(p)
    for n in gone:
        q = p / n
        shutil.rmtree(q) if q.is_dir() else q.unlink()
    return gone


def prune(out: str | os.PathLike, keep_last: int, *, newest: Path | None = None) -> None:
    """Delete all but the newest ``keep_last`` checkpoints, and leftovers of interrupted writes.

    ``newest`` (the checkpoint just committed) is never deleted, and any checkpoint of a higher step is: it
    can only be left by another run, and keeping it would make it the one a resume or an export picks."""
    root = checkpoint_root(out)
    found = list_checkpoints(out)
    if newest is not None:
        newest = Path(newest)
        step = next((s for s, d in found if d.name == newest.name), None)
        if step is not None:
            for _, d in [(s, d) for s, d in found if s > step]:
                shutil.rmtree(d, ignore_errors=True)
            found = [(s, d) for s, d in found if s <= step]
    if keep_last > 0:
        for _, d in found[:-keep_last]:
            if newest is None or d.name != newest.name:
                shutil.rmtree(d, ignore_errors=True)
    if newest is not None and (root / newest.name).is_dir():
        write_latest(root, newest.name)
    for d in root.glob(".tmp-step_*"):
        if not d.name.endswith(f"-{os.getpid()}"):
            shutil.rmtree(d, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- RNG states
def rng_state(device: torch.device) -> dict[str, Any]:
    """This process's RNG states in plain containers (loadable with ``weights_only=True``)."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [
            np_state[0],
            torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": [int(py_state[0]), list(py_state[1]), py_state[2]],
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def load_training_state(folder: Path) -> dict[str, Any]:
    f = folder / STATE_FILE
    if not f.is_file():
        raise CheckpointStateError(f"{folder}: no {STATE_FILE}; not a training checkpoint")
    try:
        return torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointStateError(f"{f}: cannot be read ({type(e).__name__}: {e})") from e


def describe_mismatch(saved: dict[str, Any], now: dict[str, Any]) -> str:
    keys = sorted(set(saved) | set(now))
    diffs = [
        f"{k}: checkpoint {json.dumps(saved.get(k))} vs now {json.dumps(now.get(k))}"
        for k in keys
        if saved.get(k) != now.get(k)
    ]
    return "; ".join(diffs[:6])
