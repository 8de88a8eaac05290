"""LoRA post-training through peft, as the release does it, and LoRA checkpoints that name their base by hash.

:func:`apply_lora` injects peft LoRA layers (r 32, alpha 16, dropout 0, Gaussian init) into every ``nn.Linear``
under the configured prefixes (by default the two point encoders, the observation glue ``state_emb`` /
``camera_emb`` / ``lang_emb`` and the denoiser: the release's obs encoder + noise_pred_net) and freezes
everything else, except the modules named to train in full. One peft ``LoraModel`` over the whole network is
the release's two ``get_peft_model`` calls (one per sub-network) with the same targets.

Every config's point encoders are built with separate q/k/v projections (:func:`fp3.model.uni3d.build_timm_trunk`),
so each projection is a plain ``nn.Linear`` that peft wraps and that the forward pass calls.

A LoRA checkpoint folder holds ``adapter.safetensors`` (the adapters, the fully trained modules and the
BatchNorm running stats, which keep updating in train mode as released), ``adapter.json`` (the LoRA settings
and the base's content hash), ``config.json``, ``normalization.json`` and ``extra.json`` (the step and the
data's perception settings, as a full checkpoint's). The base is found by the path hint or
the path a caller gives, and must have the recorded hash (:func:`state_dict_hash`), so a moved or re-exported
base loads and a different one is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from fp3.training.config import LoRAConfig
from fp3.training.errors import CheckpointStateError

ADAPTER_WEIGHTS = "adapter.safetensors"
ADAPTER_META = "adapter.json"
ADAPTER_NAME = "default"


def state_dict_hash(model_or_sd: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """SHA-256 of a state dict's content: sorted keys, dtypes, shapes and bytes (not of a file, so the same
    weights hash the same whatever file layout they came from)."""
    sd = model_or_sd.state_dict() if isinstance(model_or_sd, nn.Module) else model_or_sd
    h = hashlib.sha256()
    for k in sorted(sd):
        t = sd[k].detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}\n".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def lora_target_names(model: nn.Module, cfg: LoRAConfig) -> list[str]:
    """Full names of every nn.Linear under the configured prefixes."""
    prefixes = tuple(cfg.targets)
    names = [
        n
        for n, m in model.named_modules()
        if isinstance(m, nn.Linear) and any(n == p or n.startswith(p + ".") for p in prefixes)
    ]
    if not names:
        raise ValueError(f"lora.targets {list(prefixes)} name no nn.Linear of the model")
    return names


def apply_lora(model: nn.Module, cfg: LoRAConfig) -> list[str]:
    """Inject LoRA into ``model`` in place, freeze the rest (except ``cfg.train_modules``); returns the targets."""
    from peft import LoraConfig, LoraModel

    targets = lora_target_names(model, cfg)
    lc = LoraConfig(
        r=cfg.rank,
        lora_alpha=cfg.alpha,
        lora_dropout=cfg.dropout,
        target_modules=targets,
        init_lora_weights=True if cfg.init == "default" else cfg.init,
        bias="none",
    )
    LoraModel(model, lc, ADAPTER_NAME)  # injects in place; marks only adapters trainable
    modules = dict(model.named_modules())
    for name in cfg.train_modules:
        if name not in modules:
            raise ValueError(f"lora.train_modules: the model has no module {name!r}")
        for p in modules[name].parameters():
            p.requires_grad_(True)
    return targets


def set_train_mode(model: nn.Module, cfg: LoRAConfig | None) -> None:
    """``model.train()``, keeping BatchNorm in eval mode when ``freeze_batchnorm_stats``."""
    model.train()
    if cfg is not None and cfg.freeze_batchnorm_stats:
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


def adapter_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """What a LoRA checkpoint stores: every trainable parameter and every BatchNorm buffer."""
    out = {n: p.detach().cpu().contiguous() for n, p in model.named_parameters() if p.requires_grad}
    for mname, m in model.named_modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            for bname, b in m.named_buffers(recurse=False):
                out[f"{mname}.{bname}" if mname else bname] = b.detach().cpu().contiguous()
    return out


def load_adapter_state(model: nn.Module, sd: Mapping[str, torch.Tensor], *, source: str) -> None:
    """Load :func:`adapter_state` tensors into a LoRA-injected model; every tensor must have a destination."""
    own = model.state_dict()
    unknown = sorted(set(sd) - set(own))
    shapes = [k for k in sd if k in own and own[k].shape != sd[k].shape]
    if unknown or shapes:
        raise CheckpointStateError(
            f"{source}: {len(unknown)} tensor(s) not in the model (e.g. {unknown[:3]}), shape mismatch: {shapes[:3]}"
        )
    lora_keys = [k for k in own if ".lora_" in k]
    absent = [k for k in lora_keys if k not in sd]
    if absent:
        raise CheckpointStateError(f"{source}: {len(absent)} adapter tensor(s) missing, e.g. {absent[:3]}")
    model.load_state_dict(dict(sd), strict=False)


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every adapter into its base Linear (``W += alpha / r * B A``) and remove the peft layers; in place."""
    from peft.tuners.lora import LoraLayer

    replaced = 0
    for name, mod in list(model.named_modules()):
        if isinstance(mod, LoraLayer):
            mod.merge(safe_merge=True)
            parent_name, _, child = name.rpartition(".")
            parent = model.get_submodule(parent_name) if parent_name else model
            setattr(parent, child, mod.get_base_layer())
            replaced += 1
    if not replaced:
        raise ValueError("the model has no LoRA layers to merge")
    for p in model.parameters():
        p.requires_grad_(True)
    return model


@dataclasses.dataclass(frozen=True)
class AdapterMeta:
    """``adapter.json``: enough to rebuild the fine-tuned model from its base."""

    base_sha256: str
    """content hash of the base model's state dict (before LoRA)"""
    base_hint: str
    """where the base was when this was written (a hint only; the hash decides)"""
    base_layout: str
    """ours | release"""
    lora: dict[str, Any]
    """the LoRAConfig"""
    targets: list[str]
    """the wrapped Linears"""
    step: int = 0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)


def save_adapter(
    folder: Path,
    model: nn.Module,
    meta: AdapterMeta,
    *,
    stats: Any = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a LoRA checkpoint's files into ``folder`` (the caller renames it into place).

    ``extra``: written as ``extra.json``, as a full checkpoint's (the training step, the data's perception
    settings that ``fp3 run`` / ``fp3 eval`` rebuild the clouds with)."""
    from safetensors.torch import save_file

    from fp3.model.checkpoint import EXTRA, save_stats

    folder.mkdir(parents=True, exist_ok=True)
    save_file(
        adapter_state(model),
        str(folder / ADAPTER_WEIGHTS),
        metadata={"format": "fp3-lora", "base_sha256": meta.base_sha256},
    )
    (folder / ADAPTER_META).write_text(meta.to_json())
    (folder / "config.json").write_text(model.cfg.to_json())  # type: ignore[union-attr]
    save_stats(folder, stats)
    if extra is not None:
        (folder / EXTRA).write_text(json.dumps(dict(extra), indent=2, default=str))


def is_adapter_checkpoint(path: str | Path) -> bool:
    return (Path(path) / ADAPTER_META).is_file()


def load_base(path: str | Path, *, config: Any = None, allow_pickle: bool = False, device: str = "cpu"):
    """(model, stats, layout) of a base checkpoint: our folder or the released ``.pth`` layout."""
    from fp3.model.checkpoint import load_checkpoint, load_release_checkpoint

    p = Path(path)
    if p.is_dir() or p.name == "model.safetensors":
        model, stats, _ = load_checkpoint(p, device=device)
        return model, stats, "ours"
    if p.is_file():
        model, stats, _ = load_release_checkpoint(p, config=config, allow_pickle=allow_pickle, device=device)
        return model, stats, "release"
    raise CheckpointStateError(f"base checkpoint {p}: no such file or folder")


def load_lora_checkpoint(
    path: str | Path, *, base: str | Path | None = None, allow_pickle: bool = False, device: str = "cpu"
):
    """(LoRA-injected model in eval mode, stats, meta) from a LoRA checkpoint and its base.

    ``base`` defaults to the recorded hint; the base's content hash must equal the recorded one.
    """
    from fp3.model.checkpoint import _load_safetensors, load_config, load_stats

    p = Path(path)
    if not is_adapter_checkpoint(p):
        raise CheckpointStateError(f"{p}: not a LoRA checkpoint (no {ADAPTER_META})")
    try:
        meta = AdapterMeta(**json.loads((p / ADAPTER_META).read_text()))
    except (ValueError, TypeError) as e:  # not JSON, not text, or not the fields of an adapter
        raise CheckpointStateError(f"{p / ADAPTER_META}: not a readable adapter description ({e})") from None
    base_path = Path(base) if base else Path(meta.base_hint)
    if not base_path.exists():
        raise CheckpointStateError(
            f"{p}: its base checkpoint (sha256 {meta.base_sha256[:16]}...) is not at {base_path}; give its current "
            "location with --base PATH"
        )
    saved_cfg = load_config(p)
    model, _, _ = load_base(base_path, config=saved_cfg, allow_pickle=allow_pickle)
    got = state_dict_hash(model)
    if got != meta.base_sha256:
        raise CheckpointStateError(
            f"{p}: base {base_path} has content hash {got[:16]}..., but this adapter was trained on "
            f"{meta.base_sha256[:16]}...: not the same weights"
        )
    apply_lora(model, LoRAConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta.lora.items()}))
    load_adapter_state(model, _load_safetensors(p / ADAPTER_WEIGHTS), source=str(p / ADAPTER_WEIGHTS))
    return model.to(device).eval(), load_stats(p), meta
