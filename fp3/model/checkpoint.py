"""Weights on disk: our checkpoint format, Uni3D's ``model.pt`` and the released FP3 checkpoint.

Our format is a folder:

* ``model.safetensors``: the state dict (parameters and BatchNorm buffers), exactly as in memory;
* ``config.json``: the :class:`~fp3.model.config.ModelConfig` (the architecture is data, not code);
* ``normalization.json``: the :class:`~fp3.model.normalization.NormStats` (absent for an untrained model);
* ``extra.json``: optional free-form metadata (training step, source checkpoint, ...).

Loaders for the other two layouts map every tensor explicitly and fail with a listing of what did not match.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from fp3.model.config import ConfigError, ModelConfig, get_config
from fp3.model.model import FP3Model
from fp3.model.normalization import NormStats
from fp3.model.release_layout import KeyMapError, from_release, mismatch_listing, to_release
from fp3.model.uni3d import Uni3DPointEncoder

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
STATS = "normalization.json"
EXTRA = "extra.json"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read (names the file and what is wrong)."""


# ------------------------------------------------------------------------------------------------ our format
def save_checkpoint(
    path: str | Path,
    model: FP3Model,
    stats: NormStats | None = None,
    *,
    extra: Mapping[str, Any] | None = None,
    state_dict: Mapping[str, torch.Tensor] | None = None,
) -> Path:
    """Write ``model`` (and its normalisation stats) as our checkpoint folder ``path``; returns the folder.

    ``state_dict`` replaces ``model.state_dict()`` (a training run passes the full state gathered from FSDP
    shards); ``model`` still gives the config.
    """
    from safetensors.torch import save_file

    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().contiguous().cpu() for k, v in (state_dict or model.state_dict()).items()}
    save_file(sd, str(out / WEIGHTS), metadata={"format": "fp3", "config": model.cfg.name})
    (out / CONFIG).write_text(model.cfg.to_json())
    save_stats(out, stats)
    if extra is not None:
        (out / EXTRA).write_text(json.dumps(dict(extra), indent=2, default=str))
    return out


def _checkpoint_dir(path: str | Path, required: tuple[str, ...] = (WEIGHTS, CONFIG)) -> Path:
    """The checkpoint folder of ``path`` (a folder, or a ``.safetensors`` file in it) holding ``required``."""
    p = Path(path)
    if p.is_file() and p.suffix == ".safetensors":
        p = p.parent
    if not p.is_dir():
        raise CheckpointError(
            f"checkpoint {p}: not a folder (our checkpoints are folders with {WEIGHTS} and {CONFIG})"
        )
    for name in required:
        if not (p / name).is_file():
            raise CheckpointError(f"checkpoint {p}: missing {name}")
    return p


def load_config(path: str | Path) -> ModelConfig:
    """The :class:`ModelConfig` of a checkpoint folder (ours, or a LoRA one: both hold ``config.json``)."""
    p = _checkpoint_dir(path, (CONFIG,))
    try:
        text = (p / CONFIG).read_text()
    except UnicodeDecodeError as e:
        raise CheckpointError(f"{p / CONFIG}: not a text (JSON) file ({e})") from None
    return ModelConfig.from_json(text, source=str(p / CONFIG))


def save_stats(folder: str | Path, stats: NormStats | None) -> None:
    """Write ``normalization.json`` into a checkpoint folder (ours or LoRA); None removes a stale one."""
    f = Path(folder) / STATS
    if stats is not None:
        stats.save(f)
    elif f.exists():
        f.unlink()


def load_stats(path: str | Path) -> NormStats | None:
    """The stats of a checkpoint folder (ours or a LoRA one), or None when it has no ``normalization.json``."""
    f = _checkpoint_dir(path, ()) / STATS
    if not f.is_file():
        return None
    return NormStats.load(f)


def load_checkpoint(
    path: str | Path, *, device: str | torch.device = "cpu", config: ModelConfig | None = None
) -> tuple[FP3Model, NormStats | None, dict[str, Any]]:
    """(model in eval mode, stats or None, extra) from our checkpoint folder; strict: every tensor must match.

    ``config`` overrides the saved one (for example to switch ``augment_at_inference``); it must describe the
    same architecture.
    """
    p = _checkpoint_dir(path)
    cfg = config or load_config(p)
    extra = load_extra(p)
    sd = _load_safetensors(p / WEIGHTS)
    with torch.device("meta"):
        model = FP3Model(cfg)
    _load_strict(model, sd, str(p / WEIGHTS))
    return model.to(device).eval(), load_stats(p), extra


def _load_safetensors(f: Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file; a truncated or foreign file is a :class:`CheckpointError`."""
    from safetensors.torch import load_file

    try:
        return load_file(str(f), device="cpu")
    except Exception as e:  # noqa: BLE001 - safetensors raises its own (Rust) error type, or OSError
        raise CheckpointError(
            f"{f}: not a readable safetensors file ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from e


def load_extra(path: str | Path) -> dict[str, Any]:
    """``extra.json`` of a checkpoint folder ({} when it has none); a file that is not a JSON object is named."""
    f = Path(path) / EXTRA
    if not f.is_file():
        return {}
    try:
        data = json.loads(f.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{f}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{f}: expected a JSON object, got {type(data).__name__}")
    return data


def _load_strict(model: torch.nn.Module, sd: Mapping[str, torch.Tensor], source: str) -> None:
    ours = model.state_dict()
    missing = sorted(set(ours) - set(sd))
    unexpected = sorted(set(sd) - set(ours))
    shapes = [
        f"{k}: file {tuple(sd[k].shape)} vs model {tuple(v.shape)}"
        for k, v in ours.items()
        if k in sd and sd[k].shape != v.shape
    ]
    if missing or unexpected or shapes:
        raise CheckpointError(_listing(f"{source} does not match the model", missing, unexpected, shapes))
    model.load_state_dict({k: v.to(ours[k].dtype) for k, v in sd.items()}, strict=True, assign=True)
    model.materialize_nonpersistent_buffers()  # type: ignore[operator]


def _listing(title: str, missing: list[str], unexpected: list[str], shapes: list[str]) -> str:
    return mismatch_listing(
        title,
        (("missing from the file", missing), ("not in the model", unexpected), ("shape mismatch", shapes)),
    )


# ------------------------------------------------------------------------------------------------ torch.load
def _torch_load(path: str | Path, *, allow_pickle: bool) -> Any:
    """``torch.load`` on CPU, weights-only (numpy arrays allowed) unless ``allow_pickle``."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such file")
    import numpy as np

    core = getattr(np, "_core", None) or np.core
    rebuild = core.multiarray._reconstruct
    # the released checkpoint was pickled by numpy 1.x, which names the module numpy.core
    safe: list = [rebuild, (rebuild, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype]
    safe += [type(np.dtype(t)) for t in (np.float16, np.float32, np.float64, np.int64, np.int32, np.bool_)]
    try:
        with torch.serialization.safe_globals(safe):
            return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        if not allow_pickle:
            raise CheckpointError(
                f"{p}: cannot be read as plain tensors ({type(e).__name__}: {str(e).splitlines()[0][:200]}). "
                "If you trust the file, pass allow_pickle=True (fp3 convert-checkpoint --allow-pickle)."
            ) from e
        log.warning("%s: loading with full pickle (trusted by the caller)", p)
        return torch.load(p, map_location="cpu", weights_only=False)


# ------------------------------------------------------------------------------------------------ layouts
def checkpoint_layout(obj: Any, *, source: str = "checkpoint") -> str:
    """``"release"`` or ``"uni3d"``: which layout a loaded file has, told by its keys alone (before any model
    is built); anything else raises :class:`CheckpointError` naming its top-level keys and what each layout
    holds.

    Released FP3: a dict whose ``model`` holds ``nets`` (or ``ema``) state dicts. Uni3D: tensors named
    ``point_encoder.*`` (``module.`` prefix allowed), in ``module`` or ``state_dict`` (DeepSpeed, Lightning) or
    at the top level."""
    if isinstance(obj, Mapping):
        model = obj.get("model")
        if isinstance(model, Mapping) and any(isinstance(model.get(k), Mapping) for k in ("nets", "ema")):
            return "release"
        inner = obj.get("module", obj.get("state_dict", obj))
        if isinstance(inner, Mapping) and any(
            isinstance(k, str)
            and k.removeprefix("module.").startswith("point_encoder.")
            and isinstance(v, torch.Tensor)
            for k, v in inner.items()
        ):
            return "uni3d"
        keys = sorted(str(k) for k in obj)
        shown = ", ".join(keys[:8]) + (f" ... ({len(keys)} keys)" if len(keys) > 8 else "")
        what = f"a dict with keys {{{shown}}}" if keys else "an empty dict"
    else:
        what = f"a {type(obj).__name__}"
    raise CheckpointError(
        f"{source}: neither a released FP3 checkpoint (a dict whose 'model' holds 'nets' / 'ema' state dicts) "
        f"nor a Uni3D model.pt ('point_encoder.*' tensors, under 'module'): it is {what}"
    )


# ------------------------------------------------------------------------------------------------ Uni3D
#: parts of Uni3D's timm model (and of the Uni3D wrapper) that FP3 does not use: patch embed, abs pos embed,
#: cls token and head of the 2D ViT, its RoPE, and CLIP's logit scale
UNI3D_UNUSED_VISUAL = ("patch_embed", "pos_embed", "cls_token", "head", "rope", "patch_drop", "norm_pre")
UNI3D_UNUSED_TOP = ("logit_scale",)


def uni3d_state_dict(
    source: str | Path | Mapping[str, Any], *, allow_pickle: bool = False
) -> dict[str, torch.Tensor]:
    """The raw ``module`` state dict of a Uni3D ``model.pt`` (DeepSpeed model states), or of a dict given."""
    obj = _torch_load(source, allow_pickle=allow_pickle) if isinstance(source, (str, Path)) else source
    if isinstance(obj, Mapping) and "module" in obj:
        obj = obj["module"]
    elif isinstance(obj, Mapping) and "state_dict" in obj:
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise CheckpointError(
            f"Uni3D checkpoint {source}: expected a dict with 'module', got {type(obj).__name__}"
        )
    return {(k.removeprefix("module.")): v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def split_fused_qkv(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """timm's fused EVA attention keys (``attn.qkv.weight`` (3W, W), ``attn.q_bias``, ``attn.v_bias``) as the
    separate ``q_proj`` / ``k_proj`` / ``v_proj`` Linears our encoders use (k has no bias: timm's ``k_bias`` is a
    constant zero). The same attention maths; other keys pass through.

    Uni3D-Ti/S checkpoints were saved from timm's fused layout; Uni3D-B/L (and the released FP3) are separate.
    """
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if k.endswith(".attn.qkv.weight"):
            pre = k[: -len("qkv.weight")]
            q, kk, vv = v.chunk(3, dim=0)
            out[pre + "q_proj.weight"], out[pre + "k_proj.weight"], out[pre + "v_proj.weight"] = q, kk, vv
        elif k.endswith(".attn.q_bias"):
            out[k[: -len("q_bias")] + "q_proj.bias"] = v
        elif k.endswith(".attn.v_bias"):
            out[k[: -len("v_bias")] + "v_proj.bias"] = v
        elif not k.endswith(".attn.k_bias"):
            out[k] = v
    return out


def map_uni3d(
    sd: Mapping[str, torch.Tensor], encoder: Uni3DPointEncoder, *, source: str = "Uni3D checkpoint"
) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Uni3D keys -> our encoder's keys (FP3's recipe: drop ``point_encoder.``, ``visual.`` -> ``visual_``;
    a fused qkv is split by :func:`split_fused_qkv`).

    Returns (state dict for ``encoder``, the keys deliberately ignored). Every other key must map; every encoder
    tensor must be present with its shape; otherwise :class:`CheckpointError` lists the differences.
    """
    ours = encoder.state_dict()
    out: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    unknown: list[str] = []
    for k, v in split_fused_qkv(sd).items():
        if k in UNI3D_UNUSED_TOP:
            ignored.append(k)
            continue
        if not k.startswith("point_encoder."):
            unknown.append(k)
            continue
        k2 = k[len("point_encoder.") :]
        if k2.startswith("visual."):
            rest = k2[len("visual.") :]
            if rest.split(".")[0] in UNI3D_UNUSED_VISUAL:
                ignored.append(k)
                continue
            k2 = "visual_" + rest
        if k2 not in ours:
            unknown.append(k)
            continue
        out[k2] = v
    missing = sorted(set(ours) - set(out))
    shapes = [
        f"{k}: file {tuple(v.shape)} vs encoder {tuple(ours[k].shape)}"
        for k, v in out.items()
        if v.shape != ours[k].shape
    ]
    if missing or unknown or shapes:
        raise CheckpointError(
            _listing(
                f"{source} does not fit the {encoder.cfg.timm_model} point encoder",
                missing,
                sorted(unknown),
                shapes,
            )
        )
    # Uni3D trained in DeepSpeed fp16: cast to the encoder's dtypes (fp32), buffers keep int64 counters
    return {k: v.to(ours[k].dtype) for k, v in out.items()}, sorted(ignored)


def load_uni3d_into(
    model: FP3Model,
    source: str | Path | Mapping[str, Any],
    *,
    views: tuple[str, ...] | None = None,
    allow_pickle: bool = False,
) -> list[str]:
    """Load a Uni3D checkpoint into each (or the named) view encoder of ``model``, strictly; returns ignored keys."""
    sd = uni3d_state_dict(source, allow_pickle=allow_pickle)
    names = list(model.point_encoders.keys()) if views is None else list(views)
    ignored: list[str] = []
    for name in names:
        enc = model.point_encoders[name]
        mapped, ignored = map_uni3d(
            sd, enc, source=str(source) if isinstance(source, (str, Path)) else "Uni3D state dict"
        )
        enc.load_state_dict(mapped, strict=True)
    return ignored


# ------------------------------------------------------------------------------------------------ released FP3
def _release_config(ckpt: Mapping[str, Any], base: ModelConfig) -> ModelConfig:
    """Take the diffusion settings the released run recorded in ``ckpt['config']`` (a JSON string), if any."""
    raw = ckpt.get("config")
    try:
        algo = json.loads(raw)["algo"] if isinstance(raw, str) else None
    except (ValueError, KeyError, TypeError):
        algo = None
    if not isinstance(algo, dict):
        return base
    changes: dict[str, Any] = {}
    ddim = algo.get("ddim") or {}
    if ddim.get("enabled"):
        for ours, theirs in (
            ("num_train_timesteps", "num_train_timesteps"),
            ("num_inference_steps", "num_inference_timesteps"),
            ("beta_schedule", "beta_schedule"),
            ("clip_sample", "clip_sample"),
        ):
            if theirs in ddim:
                changes[ours] = ddim[theirs]
    if "noise_samples" in algo:
        changes["noise_samples"] = int(algo["noise_samples"])
    try:
        return base.replace(**changes)
    except (TypeError, ConfigError) as e:
        log.warning("released config not applied (%s); keeping %s", e, base.name)
        return base


def load_release_checkpoint(
    path: str | Path,
    *,
    config: ModelConfig | None = None,
    use_ema: bool = False,
    allow_pickle: bool = False,
    device: str | torch.device = "cpu",
) -> tuple[FP3Model, NormStats | None, dict[str, Any]]:
    """Our model from the released FP3 checkpoint layout (``torch.save`` of ``{model: {nets, ema}, config, ...}``).

    LoRA-fine-tuned checkpoints (peft names) are merged. Every tensor is mapped and shape-checked
    (:func:`fp3.model.release_layout.from_release`); the action stats come from ``action_normalization_stats``.
    """
    ckpt = _torch_load(path, allow_pickle=allow_pickle)
    if not isinstance(ckpt, Mapping) or "model" not in ckpt:
        raise CheckpointError(f"{path}: not a released FP3 checkpoint (no 'model' entry)")
    part = "ema" if use_ema else "nets"
    nets = ckpt["model"].get(part)
    if nets is None:
        raise CheckpointError(f"{path}: checkpoint has no model.{part} state dict")
    cfg = _release_config(ckpt, config or get_config("large"))
    with torch.device("meta"):
        model = FP3Model(cfg)
    try:
        sd = from_release(model, nets)
    except KeyMapError as e:
        raise CheckpointError(f"{path}: {e}") from None
    model.load_state_dict(sd, strict=True, assign=True)
    model.materialize_nonpersistent_buffers()
    stats = (
        NormStats.from_release(ckpt["action_normalization_stats"], source=str(path))
        if ckpt.get("action_normalization_stats")
        else None
    )
    info = {"source": str(path), "layout": "release", "part": part, "algo_name": ckpt.get("algo_name")}
    return model.to(device).eval(), stats, info


def save_release_checkpoint(path: str | Path, model: FP3Model, stats: NormStats | None = None) -> Path:
    """Write ``model`` in the released layout (for tests and for running our weights in the released code)."""
    import numpy as np

    ckpt = {
        "model": {"nets": to_release(model), "ema": None},
        "algo_name": "mdt",
        "config": json.dumps(
            {
                "algo": {
                    "ddim": {
                        "enabled": True,
                        "num_train_timesteps": model.cfg.num_train_timesteps,
                        "num_inference_timesteps": model.cfg.num_inference_steps,
                        "beta_schedule": model.cfg.beta_schedule,
                        "clip_sample": model.cfg.clip_sample,
                    },
                    "noise_samples": model.cfg.noise_samples,
                }
            }
        ),
        "action_normalization_stats": None
        if stats is None
        else {k: {kk: np.asarray(vv) for kk, vv in v.items()} for k, v in stats.to_release().items()},
    }
    torch.save(ckpt, path)
    return Path(path)
