"""fp3 convert-checkpoint: write our checkpoint folder from a released FP3 checkpoint or a Uni3D model.pt.

* released FP3 (``torch.save`` of ``{model: {nets, ema}, action_normalization_stats, config, ...}``, plain or
  LoRA-fine-tuned): every tensor is mapped by the explicit key map and shape-checked; the action stats come along.
* Uni3D ``model.pt`` (``{'module': state dict}``, keys ``point_encoder.*``): loaded strictly into every view's
  point encoder; the rest of the network keeps its fresh (seeded) init, and the folder has no stats yet, so it
  is a starting point for training, not a policy.

The layout is told by the file's keys before any model is built (``fp3.model.checkpoint.checkpoint_layout``);
a file that is neither is refused at once, naming its top-level keys.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal


@dataclasses.dataclass(frozen=True)
class Config:
    input: str
    """the released FP3 .pth or the Uni3D model.pt"""
    output: str
    """our checkpoint folder to write (model.safetensors, config.json, normalization.json)"""
    kind: Literal["auto", "release", "uni3d"] = "auto"
    """input layout; auto tells them apart by their top-level keys"""
    model: str = "large"
    """model config to build (large for the released FP3; the Uni3D size must match its point encoder)"""
    ema: bool = False
    """take the EMA weights of a released checkpoint (model.ema) instead of model.nets"""
    allow_pickle: bool = False
    """unpickle arbitrary objects (only for files you trust) when the weights-only loader refuses the file"""
    seed: int = 0
    """seed of the fresh init of the layers a Uni3D file does not cover"""


def main(config: Config) -> int:
    import torch

    from fp3.model import FP3Model, get_config
    from fp3.model.checkpoint import (
        CheckpointError,
        _torch_load,
        checkpoint_layout,
        load_release_checkpoint,
        load_uni3d_into,
        save_checkpoint,
    )
    from fp3.model.config import ConfigError
    from robot.errors import ConfigError as PathError
    from robot.paths import check_input_file, check_output_dir

    # the paths first: a mistake there must not wait for a large file and a large model
    try:
        check_input_file(config.input, option="--input")
        check_output_dir(config.output, option="--output")
    except PathError as e:
        print(f"fp3 convert-checkpoint: {e}", file=sys.stderr)
        return 2

    def say(text: str) -> None:
        print(f"fp3 convert-checkpoint: {text}", file=sys.stderr, flush=True)

    try:
        cfg = get_config(config.model)
        kind = config.kind
        obj = None
        say(f"reading {config.input} ...")
        if kind != "release":
            # told by the keys before the model is built: an unknown dict is refused at once (was: taken
            # for Uni3D, a large model built for 37 s, then 486 missing keys listed)
            obj = _torch_load(config.input, allow_pickle=config.allow_pickle)
            found = checkpoint_layout(obj, source=config.input)
            if kind == "uni3d" and found != "uni3d":
                raise CheckpointError(
                    f"{config.input}: --kind uni3d, but the file is a released FP3 checkpoint (its 'model' holds "
                    "'nets' / 'ema'); use --kind release or auto"
                )
            kind = found
        say(f"building the {cfg.name} model and matching the file's tensors (large: a minute on CPU) ...")
        if kind == "release":
            model, stats, info = load_release_checkpoint(
                config.input, config=cfg, use_ema=config.ema, allow_pickle=config.allow_pickle
            )
            ignored: list[str] = []
        else:
            torch.manual_seed(config.seed)
            model = FP3Model(cfg)
            ignored = load_uni3d_into(
                model, obj if obj is not None else config.input, allow_pickle=config.allow_pickle
            )
            stats = None
            info = {"source": config.input, "layout": "uni3d", "seed": config.seed}
    except (CheckpointError, ConfigError) as e:
        print(f"fp3 convert-checkpoint: {e}", file=sys.stderr)
        return 2
    out = save_checkpoint(config.output, model, stats, extra=info)
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {out} ({cfg.name}, {n:,} parameters, {'with' if stats else 'without'} normalisation stats)")
    if ignored:
        print(
            f"ignored {len(ignored)} Uni3D tensors FP3 does not use: {', '.join(ignored[:8])}{' ...' if len(ignored) > 8 else ''}"
        )
    return 0
