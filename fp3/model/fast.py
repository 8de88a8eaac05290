"""The fast inference path of FP3 (``large`` and ``base`` on a GPU; every config on the CPU, for its tests).

Same maths as the eager path (:meth:`fp3.model.FP3Model.sample` with the encoders once per chunk), arranged
for speed at batch 1:

* bf16 weights and activations (``InferenceConfig.dtype = "bf16"``): a packed decoder whose 6 big matmuls per
  layer are bf16, and (``encoder_dtype = "bf16"``; by default they stay fp32, since their rounding was most of
  the bf16 error) a bf16 copy of the observation encoders run under bf16 autocast. Kept in fp32 where
  accuracy needs it (each measured on ``tiny``: they cut the largest bf16-vs-fp32 action difference from 0.016
  to 0.0015 in normalised units): the point clouds and their grouping (FPS + kNN on bf16 xyz would pick other
  neighbours), the fusion encoder (7 tokens), the adaLN modulations (once per chunk), the timestep MLP, the
  action embedding and the head (their rounding goes straight into the predicted noise), every LayerNorm, the
  decoder's residual stream, the DDIM update and the sample itself;
* the decoder's weights packed per layer (q/k/v as one matmul) and its adaLN modulations for all DDIM steps
  computed up front in one matmul per chunk: the condition of step i is ``context + MLP(sin(t_i))`` with the
  t_i fixed, so the 6 D x D modulation weights of every layer are read once per chunk instead of once per step
  (at batch 1 the decoder is bound by reading its weights);
* attention through ``F.scaled_dot_product_attention`` (the eager trunks use it too) with the backend chosen
  by ``InferenceConfig.sdpa`` (flash, memory-efficient or math);
* ``torch.compile`` of one decoder layer as a function of its weights (``compile``): one compiled graph serves
  all layers, so compiling costs seconds, not minutes;
* the whole chunk (encoders, FPS, modulations and the 10-step DDIM loop) captured as one CUDA graph
  (``cuda_graph``): static input buffers, the noise drawn into a static buffer, replayed per chunk. On the CPU
  the same static-buffer code runs eagerly, so its logic is tested without a GPU.

Inputs and output of :meth:`ChunkRunner.__call__` are those of the policy's ``_run``: point clouds
(1, To, V, N, 6) xyz metres base frame + rgb [0, 1], proprio (1, To, 7), lang (1, lang_dim); out the
normalised chunk (1, Tp, A) in [-1, 1], float32 (float64 for a float64 model in fp32 mode).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from contextlib import nullcontext
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from fp3.model.model import FP3Model

SDPA_BACKENDS = ("auto", "flash", "efficient", "math")


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """How :class:`ChunkRunner` runs a chunk.

    Attributes:
        dtype: "bf16" (weights and activations, fp32 where accuracy needs it, see the module doc) or "fp32"
            (the parameters' own dtype: float32 as trained, float64 in the exactness tests).
        sdpa: attention backend: "auto" (torch picks), "flash" (flash, else memory-efficient where flash has
            no kernel, e.g. fp32 on CUDA), "efficient" (memory-efficient) or "math".
        compile: ``torch.compile`` the decoder layer (one graph for all layers).
        cuda_graph: capture the whole chunk in one CUDA graph (CUDA only; needs deterministic encoders).
        fast_fps: the model's FPS by one Triton kernel on CUDA (:mod:`fp3.model.fps_kernel`), same picks as
            the per-point torch loop; ignored on the CPU.
        encoder_dtype: with ``dtype`` "bf16", the observation encoders' (point encoders, state / camera /
            language embeddings) precision: "fp32" keeps them in the model's dtype (they run once per chunk,
            the decoder ten times), "bf16" runs them under bf16 autocast too. ``bench/bf16_error.py`` on
            ``clean_table_tiny`` (shipped before issue 24) with twin clouds, bf16 vs fp32 chunk on the same
            noise (worst of 3 seeds): all bf16 1.41 mm / 0.31 deg; encoders fp32 (the default) 0.40 mm / 0.10 deg; encoders
            alone in bf16 1.28 mm / 0.24 deg. In a one-seed probe, keeping only the point positions' or the
            proprio's embedding in fp32 did not help (1.15-1.42 mm): the rounding is spread over the point
            encoders' transformer blocks.
    """

    dtype: Literal["bf16", "fp32"] = "bf16"
    sdpa: Literal["auto", "flash", "efficient", "math"] = "auto"
    compile: bool = False
    cuda_graph: bool = False
    fast_fps: bool = True
    encoder_dtype: Literal["bf16", "fp32"] = "fp32"

    def __post_init__(self) -> None:
        if self.dtype not in ("bf16", "fp32"):
            raise ValueError(f"InferenceConfig.dtype must be 'bf16' or 'fp32', got {self.dtype!r}")
        if self.encoder_dtype not in ("bf16", "fp32"):
            raise ValueError(
                f"InferenceConfig.encoder_dtype must be 'bf16' or 'fp32', got {self.encoder_dtype!r}"
            )
        if self.sdpa not in SDPA_BACKENDS:
            raise ValueError(f"InferenceConfig.sdpa must be one of {SDPA_BACKENDS}, got {self.sdpa!r}")

    @classmethod
    def fastest(cls, device: str | torch.device) -> InferenceConfig:
        """bf16 + flash + compile + CUDA graph on a CUDA device; bf16 eager with torch's SDPA pick elsewhere."""
        if torch.device(device).type == "cuda":
            return cls(dtype="bf16", sdpa="flash", compile=True, cuda_graph=True)
        return cls(dtype="bf16")


def sdpa_context(backend: str):
    """The ``sdpa_kernel`` context for a backend name ("auto": no restriction)."""
    if backend == "auto":
        return nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel

    # "flash" allows the memory-efficient kernel where flash has none (fp32: the fusion encoder, fp32 mode)
    names = {
        "flash": [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION],
        "efficient": [SDPBackend.EFFICIENT_ATTENTION],
        "math": [SDPBackend.MATH],
    }
    return sdpa_kernel(names[backend])


def _decoder_layer(
    x: torch.Tensor,
    mod: torch.Tensor,
    ln1: torch.Tensor,
    ln2: torch.Tensor,
    w_qkv: torch.Tensor,
    b_qkv: torch.Tensor,
    w_o: torch.Tensor,
    w_fc: torch.Tensor,
    w_proj: torch.Tensor,
    n_heads: int,
) -> torch.Tensor:
    """One :class:`fp3.model.transformer.ConditionedBlock` in eval mode, as a function of its weights.

    ``x`` (B, T, D) is the residual stream (fp32, or float64), ``mod`` (B, 6, D) its six modulation vectors
    (shift1, scale1, gate1, shift2, scale2, gate2); the matmuls run in the weights' dtype."""
    B, T, D = x.shape
    wdt = w_qkv.dtype
    m = mod.to(x.dtype)
    shift1, scale1, gate1, shift2, scale2, gate2 = (m[:, i : i + 1] for i in range(6))
    h = (shift1 + F.layer_norm(x, (D,), ln1) * scale1).to(wdt)
    q, k, v = F.linear(h, w_qkv, b_qkv).view(B, T, 3, n_heads, D // n_heads).permute(2, 0, 3, 1, 4).unbind(0)
    y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
    y = F.linear(y.transpose(1, 2).reshape(B, T, D), w_o)
    x = x + gate1 * y.to(x.dtype)
    h = (shift2 + F.layer_norm(x, (D,), ln2) * scale2).to(wdt)
    y = F.linear(F.gelu(F.linear(h, w_fc)), w_proj)
    return x + gate2 * y.to(x.dtype)


class PackedDecoder(nn.Module):
    """The denoiser's per-step part (timestep MLP, action embedding, adaLN decoder, head), packed for speed.

    Built from a model's :class:`fp3.model.transformer.Denoiser` (copies; the model is unchanged) in ``dtype``
    for the matmuls; LayerNorm weights and the residual stream stay in ``stream_dtype`` (fp32, or float64)."""

    def __init__(self, model: FP3Model, *, dtype: torch.dtype, stream_dtype: torch.dtype) -> None:
        super().__init__()
        den = model.denoiser
        blocks = den.decoder.blocks
        self.n_heads = model.cfg.n_heads
        self.n_layers = len(blocks)
        self.dtype = dtype
        self.stream_dtype = stream_dtype

        def w(t: torch.Tensor, dt: torch.dtype = dtype) -> torch.Tensor:
            return t.detach().to(dt).contiguous()

        lin = [blk.adaLN_zero.modulation[1] for blk in blocks]
        self.register_buffer("w_mod", w(torch.cat([m.weight for m in lin]), stream_dtype))  # (L * 6D, D)
        self.register_buffer("b_mod", w(torch.cat([m.bias for m in lin]), stream_dtype))
        self.layers: list[tuple[torch.Tensor, ...]] = []
        for i, blk in enumerate(blocks):
            a = blk.attn
            ts = (
                w(blk.ln_1.weight, stream_dtype),
                w(blk.ln_2.weight, stream_dtype),
                w(torch.cat([a.query.weight, a.key.weight, a.value.weight])),
                w(torch.cat([a.query.bias, a.key.bias, a.value.bias])),
                w(a.c_proj.weight),
                w(blk.mlp.c_fc.weight),
                w(blk.mlp.c_proj.weight),
            )
            for j, t in enumerate(ts):
                self.register_buffer(f"l{i}_{j}", t)
        self.register_buffer("ln_f", w(den.decoder.ln.weight, stream_dtype))
        # small and run once per chunk or once per step on 16 tokens: kept in the stream dtype, since their
        # rounding goes straight into the predicted noise (the head) or into every modulation (the time MLP)
        self.time_mlp = copy.deepcopy(den.diffusion_step_encoder).to(stream_dtype)
        self.action_emb = copy.deepcopy(den.action_emb).to(stream_dtype)
        pos = getattr(den, "action_pos", None)
        self.register_buffer("action_pos", None if pos is None else pos.detach().to(stream_dtype).clone())
        self.action_pred = copy.deepcopy(den.action_pred).to(stream_dtype)
        self._layer: Callable[..., torch.Tensor] = _decoder_layer

    def layer_weights(self, i: int) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, f"l{i}_{j}") for j in range(7))

    def compile(self, **kwargs) -> None:  # type: ignore[override]
        """``torch.compile`` the layer function (static shapes): one graph for every layer."""
        self._layer = torch.compile(_decoder_layer, dynamic=False, **kwargs)

    def modulations(self, context: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """(S, B, L, 6, D) modulation vectors of every step and layer from the (B, 1, D) context and the (S,)
        timesteps: ``Linear(SiLU(context + MLP(sin(t))))`` of every layer in one matmul."""
        # the sinusoids in fp32 (float64 for a float64 stream), as the eager SinusoidalPosEmb computes them
        sin = self.time_mlp[0](
            timesteps.to(torch.float64 if self.stream_dtype == torch.float64 else torch.long)
        )
        temb = self.time_mlp[1:](sin.to(self.stream_dtype))  # (S, D)
        cond = context.to(self.stream_dtype)[None, :, 0] + temb[:, None]  # (S, B, D)
        mods = F.linear(F.silu(cond).to(self.w_mod.dtype), self.w_mod, self.b_mod)
        S, B, D = cond.shape
        return mods.view(S, B, self.n_layers, 6, D)

    def eps(self, x: torch.Tensor, mods: torch.Tensor) -> torch.Tensor:
        """Predicted noise (B, Tp, A) for the sample ``x`` under one step's (B, L, 6, D) modulations."""
        h = self.action_emb(x.to(self.stream_dtype))
        if self.action_pos is not None:
            h = h + self.action_pos
        for i in range(self.n_layers):
            h = self._layer(h, mods[:, i], *self.layer_weights(i), self.n_heads)
        return self.action_pred(F.layer_norm(h, (h.shape[-1],), self.ln_f)).to(x.dtype)


class ChunkRunner:
    """One chunk = encoders once + DDIM loop of the packed decoder, with static buffers and an optional CUDA
    graph (see the module doc). ``model`` is not changed (a bf16 copy of its encoders is made for "bf16")."""

    def __init__(self, model: FP3Model, *, config: InferenceConfig, num_inference_steps: int) -> None:
        self.config = config
        self.cfg = model.cfg
        self.device = next(model.parameters()).device
        if config.cuda_graph and self.device.type != "cuda":
            raise ValueError("InferenceConfig.cuda_graph needs a CUDA device")
        if config.cuda_graph and model.cfg.augment_at_inference:
            raise ValueError(
                "InferenceConfig.cuda_graph needs deterministic encoders (augment_at_inference False)"
            )
        self.bf16 = config.dtype == "bf16"
        self.bf16_encoders = self.bf16 and config.encoder_dtype == "bf16"
        stream = torch.promote_types(model.dtype, torch.float32)
        self.out_dtype = stream
        wdt = torch.bfloat16 if self.bf16 else model.dtype
        self.encoders = _encoder_copy(model, torch.bfloat16) if self.bf16_encoders else model
        self.fusion = model.denoiser  # only its fusion encoder runs here, in the model's dtype
        self.decoder = PackedDecoder(model, dtype=wdt, stream_dtype=stream).to(self.device)
        if config.compile:
            self.decoder.compile()
        self.sampler = model.sampler(num_inference_steps)
        self.timesteps = torch.tensor(self.sampler.timesteps, device=self.device)
        self._static: tuple[torch.Tensor, ...] | None = None
        self._out: torch.Tensor | None = None
        self._graph = None

    def _fps_context(self):
        if self.config.fast_fps and self.device.type == "cuda":
            from fp3.model.fps_kernel import triton_fps_enabled

            return triton_fps_enabled()
        return nullcontext()

    def forward(self, pc: torch.Tensor, proprio: torch.Tensor, lang: torch.Tensor, noise: torch.Tensor):
        """The chunk from these tensors (no buffers, no graph): what is captured and what runs on the CPU."""
        with torch.no_grad(), sdpa_context(self.config.sdpa), self._fps_context():
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16_encoders):
                tokens = self.encoders.encode_obs({"point_clouds": pc, "proprio": proprio, "lang": lang})
            # the fusion encoder in fp32: 7 tokens at batch 1 cost little, and its rounding halved the error
            context = self.fusion.context(tokens.to(self.out_dtype))
            mods = self.decoder.modulations(context, self.timesteps)
            x = noise.to(self.out_dtype)
            for i in range(len(self.sampler.timesteps)):
                x = self.sampler.step(i, self.decoder.eps(x, mods[i]), x)
            return x

    def _buffers(
        self, pc: torch.Tensor, proprio: torch.Tensor, lang: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        shapes = (pc.shape, proprio.shape, lang.shape)
        if self._static is None or tuple(t.shape for t in self._static[:3]) != shapes:
            noise = torch.empty(
                (pc.shape[0], self.cfg.pred_horizon, self.cfg.action_dim),
                device=self.device,
                dtype=self.out_dtype,
            )
            self._static = (torch.empty_like(pc), torch.empty_like(proprio), torch.empty_like(lang), noise)
            self._graph = None  # new shapes: capture again
        return self._static

    def _capture(self) -> None:
        static = self._static
        assert static is not None
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(2):  # warm-up outside the graph: cuBLAS handles, compile, autotuning
                self.forward(*static)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self._out = self.forward(*static)
        self._graph = graph

    def __call__(
        self,
        pc: torch.Tensor,
        proprio: torch.Tensor,
        lang: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The (B, Tp, A) chunk. ``noise`` is copied into the static noise buffer; without it the noise is
        drawn into that buffer from ``generator`` (same draw as ``torch.randn`` of the eager path)."""
        spc, spr, sla, snoise = self._buffers(pc, proprio, lang)
        spc.copy_(pc)
        spr.copy_(proprio)
        sla.copy_(lang)
        if noise is not None:
            snoise.copy_(noise)
        elif snoise.dtype == torch.float32:
            torch.randn(snoise.shape, generator=generator, device=self.device, out=snoise)
        else:  # a float64 model: the eager path draws float32 noise from the policy's generator too
            snoise.copy_(torch.randn(snoise.shape, generator=generator, device=self.device))
        if not self.config.cuda_graph:
            return self.forward(spc, spr, sla, snoise)
        if self._graph is None:
            self._capture()
        self._graph.replay()
        assert self._out is not None
        return self._out.clone()


def _encoder_copy(model: FP3Model, dtype: torch.dtype) -> FP3Model:
    """A copy of ``model``'s observation encoders in ``dtype``, without the denoiser's transformers (the fusion
    encoder runs from the model itself, in fp32; the decoder's weights live in the PackedDecoder)."""
    den = model.denoiser
    kept = den.encoder, den.decoder
    den.encoder, den.decoder = nn.Identity(), nn.Identity()
    try:
        enc = copy.deepcopy(model)
    finally:
        den.encoder, den.decoder = kept
    return enc.to(dtype).eval()


def chunk_errors(a: torch.Tensor, b: torch.Tensor, *, stats) -> tuple[float, float]:
    """Largest position (mm) and rotation (degrees) difference between two normalised (Tp, 10) chunks in robot
    units (un-normalised with ``stats``): how far a bf16 chunk lies from the fp32 one on the same noise."""
    # The 6D -> rotation step is robot.geometry's (what FP3Policy.actions_to_robot uses too), called here
    # directly: fp3.model.policy imports this module, so this one must not import it back (issue 26 item 9).
    import numpy as np

    from robot.geometry import rotation_from_6d

    ua = stats.unnormalize_action(np.asarray(a, dtype=np.float64))
    ub = stats.unnormalize_action(np.asarray(b, dtype=np.float64))
    pos = float(np.abs(ua[:, :3] - ub[:, :3]).max() * 1000.0)
    R = np.einsum("tji,tjk->tik", rotation_from_6d(ua[:, 3:9]), rotation_from_6d(ub[:, 3:9]))
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return pos, float(np.degrees(np.arccos(cos)).max())


__all__ = ["ChunkRunner", "InferenceConfig", "PackedDecoder", "chunk_errors", "sdpa_context"]
