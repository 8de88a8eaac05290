"""The FP3 denoiser (the release's ``MDTTransformer``): fusion encoder, mean pooling, causal adaLN decoder, head.

From ``robomimic/algo/mdt.py`` and ``robomimic/algo/transformers/transformer_blocks.py`` of the released code:

* pre-LN blocks, LayerNorms without bias (eps 1e-5), q/k/v Linears with bias, the attention output projection
  and the 4x GELU MLP without bias; SDPA attention; dropouts only in training mode;
* fusion encoder: non-causal blocks over the observation tokens, a final LayerNorm, then the mean over tokens;
* condition ``c = mean(encoder(tokens)) + MLP(sinusoidal(t))``, shape (B, 1, D); no positional embeddings
  anywhere, no cross-attention: the pooled vector is the decoder's only view of the observation;
* decoder blocks: ``shift, scale, gate`` x 2 from ``SiLU -> Linear(D, 6D)`` (PyTorch default init, not
  zero-init), ``x += gate1 * attn(shift1 + LN(x) * scale1)`` with a causal mask (token i sees 0..i),
  ``x += gate2 * mlp(shift2 + LN(x) * scale2)``; a final LayerNorm; head ``D -> mlp_size -> GELU -> action_dim``
  predicting the noise.

The split :meth:`Denoiser.context` / :meth:`Denoiser.denoise` lets the sampler run the fusion encoder once per
chunk instead of once per denoising step (exact: the encoder never sees the noisy actions).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from fp3.model.config import ModelConfig


class Attention(nn.Module):
    """Multi-head self-attention with the release's key names (``key``, ``query``, ``value``, ``c_proj``)."""

    def __init__(
        self, dim: int, n_heads: int, attn_pdrop: float, resid_pdrop: float, *, causal: bool
    ) -> None:
        super().__init__()
        self.key = nn.Linear(dim, dim)
        self.query = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.c_proj = nn.Linear(dim, dim, bias=False)
        self.attn_pdrop = attn_pdrop
        self.resid_dropout = nn.Dropout(resid_pdrop)
        self.n_heads = n_heads
        self.causal = causal

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        h = self.n_heads

        def split(t: torch.Tensor) -> torch.Tensor:
            return t.view(B, T, h, C // h).transpose(1, 2)

        y = F.scaled_dot_product_attention(
            split(self.query(x)),
            split(self.key(x)),
            split(self.value(x)),
            dropout_p=self.attn_pdrop if self.training else 0.0,
            is_causal=self.causal,
        )
        return self.resid_dropout(self.c_proj(y.transpose(1, 2).reshape(B, T, C)))


class MLP(nn.Module):
    def __init__(self, dim: int, dropout: float) -> None:
        super().__init__()
        self.c_fc = nn.Linear(dim, 4 * dim, bias=False)
        self.gelu = nn.GELU()
        self.c_proj = nn.Linear(4 * dim, dim, bias=False)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(self.gelu(self.c_fc(x))))


class Block(nn.Module):
    """Pre-LN transformer block: ``x += attn(LN(x))``, ``x += mlp(LN(x))``."""

    def __init__(self, cfg: ModelConfig, *, causal: bool) -> None:
        super().__init__()
        D = cfg.width
        self.ln_1 = nn.LayerNorm(D, bias=False)
        self.attn = Attention(D, cfg.n_heads, cfg.attn_pdrop, cfg.resid_pdrop, causal=causal)
        self.ln_2 = nn.LayerNorm(D, bias=False)
        self.mlp = MLP(D, cfg.mlp_pdrop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class AdaLNZero(nn.Module):
    """``SiLU -> Linear(D, 6D)``; named after adaLN-Zero but, as released, not zero-initialised."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim, bias=True))

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.modulation(c).chunk(6, dim=-1)


class ConditionedBlock(Block):
    """Causal decoder block modulated by the condition ``c`` (B, 1, D): ``shift + LN(x) * scale``, gated residuals."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg, causal=True)
        self.adaLN_zero = AdaLNZero(cfg.width)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaLN_zero(c)
        x = x + gate1 * self.attn(shift1 + self.ln_1(x) * scale1)
        return x + gate2 * self.mlp(shift2 + self.ln_2(x) * scale2)


class TransformerEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.blocks = nn.Sequential(*[Block(cfg, causal=False) for _ in range(cfg.n_enc_layers)])
        self.ln = nn.LayerNorm(cfg.width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ln(self.blocks(x))


class TransformerFiLMDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([ConditionedBlock(cfg) for _ in range(cfg.n_dec_layers)])
        self.ln = nn.LayerNorm(cfg.width, bias=False)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x, c)
        return self.ln(x)


class SinusoidalPosEmb(nn.Module):
    """diffusion_policy's timestep embedding: [sin(t w), cos(t w)], w = 10000^(-i/(half-1))."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        # float32 for integer or low-precision t (as released); float64 t stays float64 (the exactness tests)
        dtype = torch.float64 if t.dtype == torch.float64 else torch.float32
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=dtype) * -(math.log(10000) / (half - 1)))
        arg = t.to(dtype).unsqueeze(-1) * freqs
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Denoiser(nn.Module):
    """The release's ``noise_pred_net``: (noisy actions, timestep, observation tokens) -> predicted noise."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D = cfg.width
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(D), nn.Linear(D, 4 * D), nn.Mish(), nn.Linear(4 * D, D)
        )
        self.action_emb = nn.Linear(cfg.action_dim, D)
        if cfg.action_pos_embed:  # a departure (ModelConfig.action_pos_embed); the release has no such key
            self.action_pos = nn.Parameter(torch.randn(1, cfg.pred_horizon, D) * 0.02)
        self.action_pred = nn.Sequential(
            nn.Linear(D, cfg.mlp_size), nn.GELU(), nn.Linear(cfg.mlp_size, cfg.action_dim)
        )
        self.encoder = TransformerEncoder(cfg)
        self.decoder = TransformerFiLMDecoder(cfg)

    def context(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """(B, n_tokens, D) observation tokens -> (B, 1, D) mean-pooled fusion-encoder output."""
        return self.encoder(obs_tokens).mean(dim=1, keepdim=True)

    def denoise(self, sample: torch.Tensor, timestep: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Predicted noise (B, Tp, A) for ``sample`` (B, Tp, A) at diffusion ``timestep`` (B,) or scalar."""
        t = torch.as_tensor(timestep, device=sample.device)
        t = t.reshape(-1).expand(sample.shape[0])
        if context.dtype == torch.float64:
            t = t.double()
        cond = context + self.diffusion_step_encoder(t).unsqueeze(1)
        return self.action_pred(self.decoder(self.embed_actions(sample), cond))

    def embed_actions(self, sample: torch.Tensor) -> torch.Tensor:
        """(B, Tp, A) actions -> (B, Tp, D) decoder tokens (with the step's position embedding when the config
        has one)."""
        h = self.action_emb(sample)
        pos = getattr(self, "action_pos", None)
        return h if pos is None else h + pos.to(h.dtype)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, obs_tokens: torch.Tensor) -> torch.Tensor:
        return self.denoise(sample, timestep, self.context(obs_tokens))
