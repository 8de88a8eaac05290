"""fp3 info: a model config's parameter count, by component (built on the meta device: instant, no memory)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Config:
    model: str = "large"
    """config name (large, base, tiny) or a checkpoint folder whose config.json to read"""
    show_config: bool = False
    """also print the config as JSON"""


def main(config: Config) -> int:
    from pathlib import Path

    import torch

    from fp3.model import FP3Model, count_parameters, get_config
    from fp3.model.checkpoint import CheckpointError, load_config
    from fp3.model.config import ConfigError

    try:
        cfg = load_config(config.model) if Path(config.model).is_dir() else get_config(config.model)
    except (ConfigError, CheckpointError) as e:
        import sys

        print(f"fp3 info: {e}", file=sys.stderr)
        return 2
    with torch.device("meta"):
        model = FP3Model(cfg)
    counts = count_parameters(model)
    width = max(len(k) for k in counts)
    print(
        f"model {cfg.name}: {len(cfg.views)} views {list(cfg.views)}, width {cfg.width}, "
        f"{cfg.n_enc_layers} fusion + {cfg.n_dec_layers} decoder layers, point trunk {cfg.point_encoder.timm_model}"
    )
    for k, v in counts.items():
        if k == "total":
            print("-" * (width + 16))
        print(f"  {k.ljust(width)}  {v:>13,}")
    if config.show_config:
        print(cfg.to_json())
    return 0
