"""The frozen CLIP text embedding FP3 is conditioned on, with an on-disk cache keyed by instruction string.

As released: open_clip ``EVA02-E-14-plus`` with the ``laion2b_s9b_b144k`` weights, ``model.encode_text`` (the
pooled, projected end-of-text feature, 1024-d), **not** L2-normalised, no gradient. Only the text tower is built
and loaded (the 4.4B-parameter EVA02-E vision tower is never materialised). Weights come from a local file
(``open_clip_pytorch_model.bin`` or ``open_clip_model.safetensors``) or the Hugging Face cache; nothing is
downloaded. Any open_clip model name works, including one registered from a local JSON config.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_MODEL = "EVA02-E-14-plus"
DEFAULT_PRETRAINED = "laion2b_s9b_b144k"
WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")


class LanguageModelError(RuntimeError):
    """The CLIP text encoder cannot be set up (unknown model, weights not found, weights do not fit)."""


def _register_config(config_file: str | Path | None) -> None:
    if config_file is None:
        return
    import open_clip

    p = Path(config_file)
    if not p.is_file():
        raise LanguageModelError(f"open_clip model config {p}: no such file")
    open_clip.add_model_config(p)


def find_weights(model_name: str, pretrained: str | None, *, cache_dir: str | Path | None = None) -> Path:
    """The local weights file of an open_clip (model, pretrained tag) from the Hugging Face cache, or an error."""
    import open_clip

    cfg = open_clip.get_pretrained_cfg(model_name, pretrained) if pretrained else {}
    hub = (cfg or {}).get("hf_hub", "")
    tried: list[str] = []
    if hub:
        from huggingface_hub import try_to_load_from_cache

        repo = hub.rstrip("/")
        for fname in WEIGHT_FILES:
            hit = try_to_load_from_cache(repo, fname, cache_dir=None if cache_dir is None else str(cache_dir))
            tried.append(f"hf cache {repo}/{fname}")
            if isinstance(hit, str) and os.path.isfile(hit):
                return Path(hit)
    raise LanguageModelError(
        f"CLIP weights for {model_name}/{pretrained} are not on this machine (looked in: {', '.join(tried) or 'nothing to look in'}). "
        f"Give the file with --clip-weights PATH (open_clip_pytorch_model.bin from the Hugging Face repo "
        f"{hub.rstrip('/') or '?'}), or download it once with `huggingface-cli download {hub.rstrip('/') or '<repo>'}`."
    )


def _read_weights(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise LanguageModelError(f"CLIP weights {path}: no such file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    import torch

    sd = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "state_dict" in sd:
        sd = sd["state_dict"]
    return {(k.removeprefix("module.")): v for k, v in sd.items()}


class TextEncoder:
    """open_clip's text tower alone; ``encode(texts)`` -> (n, embed_dim) float32 numpy, like ``encode_text``."""

    def __init__(
        self,
        model_name: str = DEFAULT_MODEL,
        pretrained: str | None = DEFAULT_PRETRAINED,
        *,
        weights: str | Path | None = None,
        config_file: str | Path | None = None,
        cache_dir: str | Path | None = None,
        device: str = "cpu",
    ) -> None:
        import open_clip
        import torch
        from open_clip.model import _build_text_tower

        _register_config(config_file)
        cfg = open_clip.get_model_config(model_name)
        if cfg is None:
            raise LanguageModelError(
                f"unknown open_clip model {model_name!r} (give its JSON with config_file)"
            )
        text_cfg = dict(cfg["text_cfg"])
        if text_cfg.get("hf_model_name"):
            raise LanguageModelError(
                f"open_clip model {model_name!r} has a Hugging Face text tower; not supported here"
            )
        path = (
            Path(weights)
            if weights is not None
            else find_weights(model_name, pretrained, cache_dir=cache_dir)
        )
        sd = _read_weights(path)
        custom = bool(cfg.get("custom_text")) or any(k.startswith("text.") for k in sd)
        tower = _build_text_tower(cfg["embed_dim"], text_cfg, quick_gelu=bool(cfg.get("quick_gelu", False)))
        if custom:
            text_sd = {k[len("text.") :]: v for k, v in sd.items() if k.startswith("text.")}
        else:
            parts = (
                "token_embedding.",
                "positional_embedding",
                "transformer.",
                "ln_final.",
                "text_projection",
            )
            text_sd = {k: v for k, v in sd.items() if k.startswith(parts)}
        ours = tower.state_dict()
        missing = sorted(set(ours) - set(text_sd))
        unexpected = sorted(set(text_sd) - set(ours))
        bad = [k for k in ours if k in text_sd and tuple(text_sd[k].shape) != tuple(ours[k].shape)]
        if missing or unexpected or bad:
            raise LanguageModelError(
                f"CLIP weights {path} do not fit the {model_name} text tower: missing {missing[:8]}, "
                f"unexpected {unexpected[:8]}, shape mismatch {bad[:8]}"
            )
        tower.load_state_dict({k: v.float() for k, v in text_sd.items()}, strict=True)
        self.tower = tower.to(device).eval().requires_grad_(False)
        self.tokenizer = open_clip.get_tokenizer(model_name)
        self.model_name = model_name
        self.pretrained = pretrained
        self.weights = path
        self.embed_dim = int(cfg["embed_dim"])
        self.device = device
        self._torch = torch

    def encode(self, texts: str | list[str]) -> np.ndarray:
        """(n, embed_dim) pooled text embeddings, not normalised."""
        if isinstance(texts, str):
            texts = [texts]
        with self._torch.no_grad():
            tokens = self.tokenizer(texts).to(self.device)
            return self.tower(tokens).float().cpu().numpy()


class EmbeddingCache:
    """Text embeddings cached on disk by instruction string (one ``.npy`` per string, keyed by a hash).

    The encoder is built only on the first miss, so a warm cache needs no CLIP weights at all.
    """

    def __init__(
        self,
        cache_dir: str | Path,
        *,
        model_name: str = DEFAULT_MODEL,
        pretrained: str | None = DEFAULT_PRETRAINED,
        weights: str | Path | None = None,
        config_file: str | Path | None = None,
        encoder: TextEncoder | None = None,
    ) -> None:
        self.dir = Path(cache_dir)
        self.model_name = model_name
        self.pretrained = pretrained
        self._weights = weights
        self._config_file = config_file
        self._encoder = encoder
        self.computed = 0  # how many strings this cache had to encode

    def _path(self, text: str) -> Path:
        key = json.dumps([self.model_name, self.pretrained, text])
        return self.dir / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.npy"

    @property
    def encoder(self) -> TextEncoder:
        if self._encoder is None:
            self._encoder = TextEncoder(
                self.model_name, self.pretrained, weights=self._weights, config_file=self._config_file
            )
        return self._encoder

    def get(self, text: str) -> np.ndarray:
        """The (embed_dim,) float32 embedding of ``text``, from disk if cached, else computed and stored."""
        p = self._path(text)
        if p.is_file():
            return np.load(p)
        emb = self.encoder.encode(text)[0].astype(np.float32)
        self.computed += 1
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.stem + f".tmp{os.getpid()}.npy")
        np.save(tmp, emb)
        os.replace(tmp, p)  # atomic, so a reader never sees half a file
        (p.with_suffix(".txt")).write_text(text)
        return emb


#: width of the released FP3's language input (EVA02-E-14-plus ``encode_text``)
LANG_DIM = 1024


def zero_embedding(instruction: str) -> np.ndarray:
    """A (1024,) zero vector whatever the instruction: the text encoder of a single-task, language-free dataset.

    For ``fp3 convert --text-encoder fp3.model.language:zero_embedding`` when the CLIP weights are not on the
    machine; a policy trained on it is run with ``--zero-language``. The shipped twin checkpoint
    (``checkpoints/``) is one: the CLIP weights (about 10 GB) cannot be fetched where it was trained.
    """
    del instruction
    return np.zeros(LANG_DIM, np.float32)
