"""fp3 export: write a plain checkpoint (ours) from a training checkpoint; ``--merge-lora`` folds adapters in.

From a LoRA checkpoint (``fp3 finetune``): loads its base (``--base``, or the path it recorded; the base's
content hash must match), applies the adapters, merges them (``W += alpha / r * B A``) and writes a checkpoint
that ``fp3 run`` and any loader of our format take, with outputs equal to the unmerged model's. From a full
checkpoint: copies it, with the EMA weights when ``--use-ema``.
"""

from __future__ import annotations

import dataclasses
import sys


@dataclasses.dataclass(frozen=True)
class Config:
    checkpoint: str = ""
    """a checkpoint folder (runs/<name>/checkpoints/step_...); a run folder means its newest checkpoint"""
    out: str = ""
    """folder to write the plain checkpoint into"""
    merge_lora: bool = False
    """merge a LoRA checkpoint's adapters into its base (required for a LoRA checkpoint)"""
    base: str = ""
    """where the LoRA checkpoint's base is now (default: the path it recorded)"""
    use_ema: bool = False
    """export the EMA weights (the run must have had --ema)"""
    allow_pickle: bool = False
    """allow a fully pickled released base checkpoint (only for a file you trust)"""
    overwrite: bool = False
    """replace what --out holds already (without it, a non-empty --out is refused)"""


def export(config: Config) -> str:
    """Do the export; returns the folder written. Raises the training layer's errors."""
    from pathlib import Path

    import torch
    from safetensors.torch import load_file

    from fp3.model.checkpoint import load_checkpoint, load_extra, save_checkpoint
    from fp3.training import lora as tlora
    from fp3.training import state as tstate
    from fp3.training.errors import CheckpointStateError

    if not config.checkpoint or not config.out:
        raise CheckpointStateError("give --checkpoint and --out")
    src = Path(config.checkpoint)
    if (src / "checkpoints").is_dir():
        last = tstate.latest_checkpoint(src)
        if last is None:
            raise CheckpointStateError(f"{src}: no complete checkpoint in {src / 'checkpoints'}")
        src = last
    dest = Path(config.out)
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        if dest.resolve() == src.resolve() or src.resolve() in dest.resolve().parents:
            raise CheckpointStateError(f"--out {dest} is the checkpoint being exported; choose another")
        if not dest.is_dir():
            raise CheckpointStateError(f"--out {dest} is a file; a checkpoint is a folder")
        if not config.overwrite:
            raise CheckpointStateError(
                f"--out {dest} already exists and is not empty; pass --overwrite to replace it, or choose "
                "another folder"
            )
    ema_file = src / tstate.EMA_FILE
    if config.use_ema and not ema_file.is_file():
        raise CheckpointStateError(f"{src}: no {tstate.EMA_FILE} (the run had no --ema)")
    extra = {"exported_from": str(src.resolve())}
    if tlora.is_adapter_checkpoint(src):
        if not config.merge_lora:
            raise CheckpointStateError(
                f"{src} is a LoRA checkpoint: pass --merge-lora to fold the adapters into its base"
            )
        model, stats, meta = tlora.load_lora_checkpoint(
            src, base=config.base or None, allow_pickle=config.allow_pickle
        )
        if config.use_ema:
            _copy_ema(model, load_file(str(ema_file)))
        tlora.merge_lora(model)
        extra.update(base_sha256=meta.base_sha256, lora=meta.lora, step=meta.step)
        extra.update(perception=load_extra(src).get("perception"))
    else:
        model, stats, saved_extra = load_checkpoint(src)
        if config.use_ema:
            _copy_ema(model, load_file(str(ema_file)))
        extra.update(step=saved_extra.get("step"), perception=saved_extra.get("perception"))
    with torch.no_grad():
        save_checkpoint(config.out, model, stats, extra=extra)
    return config.out


def _copy_ema(model, shadow) -> None:
    import torch

    params = dict(model.named_parameters())
    with torch.no_grad():
        for k, v in shadow.items():
            params[k].copy_(v.to(params[k].dtype))


def main(config: Config) -> int:
    from fp3.model.checkpoint import CheckpointError
    from fp3.training.errors import TrainingError

    try:
        out = export(config)
    except (TrainingError, CheckpointError, ValueError) as e:
        print(f"fp3 export: {e}", file=sys.stderr)
        return 2
    import json
    from pathlib import Path

    extra = json.loads((Path(out) / "extra.json").read_text())
    step = extra.get("step")
    print(
        f"fp3 export: wrote {out} from {extra['exported_from']}"
        + (f" (step {step})" if step is not None else " (no step recorded)")
    )
    return 0
