"""The explicit key map between our state dict and the released FP3 checkpoint (``ckpt["model"]["nets"]``).

Released names (shared/reference/fp3-release-state-dict.tsv, 1,502 keys) are ``policy.obs_encoder.nets.obs.
obs_nets.camera/pointcloud/<view>_pcd_4000.<uni3d key>``, ``policy.obs_encoder.nets.obs.{state_emb,camera_emb,
lang_emb}.*`` and ``policy.noise_pred_net.*``. Our module names below those prefixes are the release's, so the
map is a prefix rename per key; it is still built key by key from our model, so every released tensor must
have exactly one destination of the same shape, and anything left over on either side is listed in the error.

LoRA-fine-tuned releases (peft, shared/reference/fp3-release-lora-keys.tsv) put ``base_model.model.`` after
``policy.obs_encoder.`` / ``policy.noise_pred_net.``, move each wrapped Linear's weight/bias to
``.base_layer.*`` and add ``.lora_A.default.weight`` (r x in) and ``.lora_B.default.weight`` (out x r). We merge
them: ``W = W0 + (alpha / r) * B @ A`` (r = 32, alpha = 16 as released; both read from the shapes and given).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import torch

from fp3.model.config import ModelConfig
from fp3.model.model import SHARED_VIEW

OBS = "policy.obs_encoder.nets.obs."
NOISE = "policy.noise_pred_net."
#: our view names -> the released observation keys of their point clouds
RELEASE_VIEW_KEYS: dict[str, str] = {
    "wrist": "camera/pointcloud/hand_camera_left_pcd_4000",
    "third_person": "camera/pointcloud/varied_camera_2_left_pcd_4000",
}
RELEASE_LORA_ALPHA = 16.0


class KeyMapError(KeyError):
    """A state dict that does not match the layout; the message lists every key that did not match."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


def our_to_release_name(key: str, cfg: ModelConfig) -> str:
    """The released checkpoint's name for one of our state-dict keys."""
    if key.startswith("point_encoders."):
        view, rest = key[len("point_encoders.") :].split(".", 1)
        if view == SHARED_VIEW:
            raise KeyMapError(
                "the released layout has one encoder per view; a shared-encoder model has no map"
            )
        try:
            rkey = RELEASE_VIEW_KEYS[view]
        except KeyError:
            raise KeyMapError(
                f"view {view!r} has no released name (known: {sorted(RELEASE_VIEW_KEYS)})"
            ) from None
        return f"{OBS}obs_nets.{rkey}.{rest}"
    for glue in ("state_emb.", "camera_emb.", "lang_emb."):
        if key.startswith(glue):
            return OBS + key
    if key.startswith("denoiser."):
        return NOISE + key[len("denoiser.") :]
    raise KeyMapError(f"no released name for our key {key!r}")


def key_map(model: torch.nn.Module) -> dict[str, str]:
    """Our key -> released key, for every tensor (parameters and buffers) of ``model``."""
    cfg: ModelConfig = model.cfg  # type: ignore[assignment]
    return {k: our_to_release_name(k, cfg) for k in model.state_dict()}


def to_release(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Our weights under the released names (a ``ckpt["model"]["nets"]`` state dict)."""
    sd = model.state_dict()
    return {r: sd[k] for k, r in key_map(model).items()}


def is_lora_layout(sd: Mapping[str, torch.Tensor]) -> bool:
    return any(".lora_A." in k or ".base_layer." in k for k in sd)


def merge_lora(
    sd: Mapping[str, torch.Tensor], *, alpha: float = RELEASE_LORA_ALPHA
) -> dict[str, torch.Tensor]:
    """Fold peft LoRA adapters into plain weights and strip peft's names (``base_model.model.``, ``base_layer``)."""
    out: dict[str, torch.Tensor] = {}
    lora_a: dict[str, torch.Tensor] = {}
    lora_b: dict[str, torch.Tensor] = {}
    pat = re.compile(r"^(.*)\.lora_([AB])\.[^.]+\.weight$")
    for k, v in sd.items():
        k2 = k.replace("base_model.model.", "")
        m = pat.match(k2)
        if m:
            (lora_a if m.group(2) == "A" else lora_b)[m.group(1)] = v
            continue
        out[k2.replace(".base_layer.", ".")] = v
    unpaired = sorted(set(lora_a) ^ set(lora_b))
    if unpaired:
        raise KeyMapError(f"LoRA adapters without their A/B partner: {unpaired[:10]}")
    for mod, A in lora_a.items():
        B = lora_b[mod]
        wkey = mod + ".weight"
        if wkey not in out:
            raise KeyMapError(f"LoRA adapter {mod!r} has no base weight {wkey!r}")
        W = out[wkey]
        r = A.shape[0]
        if A.shape != (r, W.shape[1]) or B.shape != (W.shape[0], r):
            raise KeyMapError(
                f"LoRA adapter {mod!r}: A {tuple(A.shape)} / B {tuple(B.shape)} do not fit weight {tuple(W.shape)}"
            )
        out[wkey] = (W.float() + (alpha / r) * (B.float() @ A.float())).to(W.dtype)
    return out


def from_release(
    model: torch.nn.Module, release_sd: Mapping[str, torch.Tensor], *, lora_alpha: float = RELEASE_LORA_ALPHA
) -> dict[str, torch.Tensor]:
    """Our state dict from a released one (LoRA merged if present): every key mapped, every shape checked.

    Raises :class:`KeyMapError` listing the released keys with no destination, our keys with no source and the
    shape mismatches. Values are cast to our dtypes (the release is fp32; fp16 copies are accepted).
    """
    if is_lora_layout(release_sd):
        release_sd = merge_lora(release_sd, alpha=lora_alpha)
    ours = model.state_dict()
    kmap = key_map(model)
    inverse = {r: k for k, r in kmap.items()}
    missing = sorted(r for r in inverse if r not in release_sd)
    unexpected = sorted(k for k in release_sd if k not in inverse)
    shapes = []
    out: dict[str, torch.Tensor] = {}
    for r, k in inverse.items():
        if r not in release_sd:
            continue
        v = release_sd[r]
        if tuple(v.shape) != tuple(ours[k].shape):
            shapes.append(f"{r}: checkpoint {tuple(v.shape)} vs model {tuple(ours[k].shape)}")
            continue
        out[k] = v.to(ours[k].dtype)
    if missing or unexpected or shapes:
        raise KeyMapError(
            mismatch_listing(
                "the released FP3 state dict does not match this model's layout",
                (
                    ("missing from the checkpoint", missing),
                    ("not in the model", unexpected),
                    ("shape mismatch", shapes),
                ),
            )
        )
    return out


def mismatch_listing(title: str, sections: Sequence[tuple[str, Sequence[str]]], limit: int = 50) -> str:
    """``title:`` then each non-empty section as ``  name (n):`` and up to ``limit`` of its items."""
    lines = [title + ":"]
    for name, items in sections:
        if items:
            lines.append(f"  {name} ({len(items)}):")
            lines += [f"    {x}" for x in items[:limit]]
            if len(items) > limit:
                lines.append(f"    ... and {len(items) - limit} more")
    return "\n".join(lines)
