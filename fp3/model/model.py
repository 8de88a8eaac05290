"""The FP3 network: per-view Uni3D encoders, observation tokens, the denoiser, the diffusion loss and sampler.

Observation batch (a dict; tensors on the model's device, cast to the model's dtype: float32, or float64 for
the exactness tests):

* ``point_clouds``: (B, To, V, N, 6) in ``cfg.views`` order, or a dict ``view -> (B, To, N, 6)``; xyz in metres
  in the robot base frame, rgb in [0, 1]; NaN/inf are set to 0 as the release does;
* ``proprio``: (B, To, 7): DROID ``cartesian_position`` (xyz m, extrinsic Euler "xyz" rad) then gripper [0, 1],
  raw as released (``cfg.normalize_proprio`` False) or normalised by the caller;
* ``lang``: (B, lang_dim) frozen CLIP text embedding (pooled ``encode_text``, not normalised);
* for :meth:`FP3Model.loss` also ``actions``: (B, Tp, 10) normalised to [-1, 1].

Tokens into the fusion encoder, in the released order: ``[lang, state(t-1), state(t), view0(t-1), view1(t-1),
view0(t), view1(t)]`` with view0 the hand (wrist) camera.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from fp3.model.config import ModelConfig
from fp3.model.diffusion import DDIMSampler, make_scheduler
from fp3.model.transformer import Denoiser
from fp3.model.uni3d import Uni3DPointEncoder

SHARED_VIEW = "shared"


def proprio_features(cfg: ModelConfig) -> int:
    """Inputs of the state embedding: the proprio's numbers, with each Euler angle as two under "sincos"."""
    return cfg.proprio_dim + (3 if cfg.proprio_angles == "sincos" else 0)


class FP3Model(nn.Module):
    """FP3 (the release's ``nets.policy``): observation encoder + ``noise_pred_net``, plus the DDIM scheduler."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        pe = cfg.point_encoder
        names = (SHARED_VIEW,) if cfg.share_view_encoder else cfg.views
        self.point_encoders = nn.ModuleDict(
            {n: Uni3DPointEncoder(pe, augment_at_inference=cfg.augment_at_inference) for n in names}
        )
        D = cfg.width
        self.state_emb = nn.Sequential(
            nn.Linear(proprio_features(cfg), cfg.state_hidden), nn.Mish(), nn.Linear(cfg.state_hidden, D)
        )
        self.camera_emb = nn.Linear(pe.embed_dim, D)
        self.lang_emb = nn.Linear(cfg.lang_dim, D)
        self.denoiser = Denoiser(cfg)
        with torch.device("cpu"):  # real tensors even when the model is built on the meta device
            self.scheduler = make_scheduler(cfg)
        self._samplers: dict[int, DDIMSampler] = {}

    def materialize_nonpersistent_buffers(self, device: str | torch.device = "cpu") -> None:
        """After loading a state dict into a model built on the meta device, create the buffers no state dict
        carries. Our trunks are built with separate q/k/v and have none; a fused timm attention would keep a
        constant zero ``k_bias``, rebuilt here."""
        for mod_name, mod in self.named_modules():
            for name in list(getattr(mod, "_non_persistent_buffers_set", ())):
                buf = mod._buffers.get(name)
                if buf is None or not buf.is_meta:
                    continue
                if name != "k_bias":
                    raise RuntimeError(
                        f"non-persistent buffer {mod_name}.{name} has no known value to rebuild"
                    )
                mod._buffers[name] = torch.zeros(buf.shape, dtype=buf.dtype, device=device)

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' floating dtype (float32 as trained; bf16 autocast does not change it)."""
        return self.state_emb[0].weight.dtype

    @property
    def input_dtype(self) -> torch.dtype:
        """The dtype observations are cast to: the parameters', but at least float32, so that a bf16 copy of
        the model (the fast inference path) still groups its points and embeds its proprio from fp32 inputs."""
        return torch.promote_types(self.dtype, torch.float32)

    # ----------------------------------------------------------------------------------------------- encoding
    def _view_clouds(self, point_clouds: torch.Tensor | Mapping[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        if isinstance(point_clouds, Mapping):
            missing = [v for v in cfg.views if v not in point_clouds]
            if missing:
                raise KeyError(
                    f"point_clouds lacks view(s) {missing}; the model's views are {list(cfg.views)}"
                )
            pcs = [torch.as_tensor(point_clouds[v]) for v in cfg.views]
            if len({p.shape for p in pcs}) != 1:
                raise ValueError(
                    f"point clouds of all views must have one shape, got {[tuple(p.shape) for p in pcs]}"
                )
            pcs = torch.stack(pcs, dim=2)
        else:
            pcs = point_clouds
        if (
            pcs.ndim != 5
            or pcs.shape[1] != cfg.obs_horizon
            or pcs.shape[2] != len(cfg.views)
            or pcs.shape[-1] != 6
        ):
            raise ValueError(
                f"point_clouds must be (B, To={cfg.obs_horizon}, V={len(cfg.views)}, N, 6), got {tuple(pcs.shape)}"
            )
        return torch.nan_to_num(pcs.to(self.input_dtype), nan=0.0, posinf=0.0, neginf=0.0)

    def encode_points(self, point_clouds: torch.Tensor | Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, To, V, N, 6) clouds -> (B, To * V, D) camera tokens ordered time-major: [v0(t-1), v1(t-1), v0(t), ...]."""
        pcs = self._view_clouds(point_clouds)
        B, To, V, N, _ = pcs.shape
        if self.cfg.share_view_encoder:
            feats = self.point_encoders[SHARED_VIEW](pcs.reshape(B * To * V, N, 6)).reshape(B, To, V, -1)
        else:
            # grouping (FPS + kNN) has no weights: one batched call for all views, then each view's own encoder
            # view-major (V, B, To) order, so that a reshape to (V, B * To) gives each view its own items' clouds
            first = self.point_encoders[self.cfg.views[0]]
            centre, groups = first.group(pcs.permute(2, 0, 1, 3, 4).reshape(V * B * To, N, 6))
            centre = centre.reshape(V, B * To, *centre.shape[1:])
            groups = groups.reshape(V, B * To, *groups.shape[1:])
            feats = torch.stack(
                [
                    self.point_encoders[v].encode_groups(centre[i], groups[i]).reshape(B, To, -1)
                    for i, v in enumerate(self.cfg.views)
                ],
                dim=2,
            )
        # the release's ObservationEncoder applies its feature activation (ReLU) after each obs net
        return self.camera_emb(F.relu(feats)).reshape(B, To * V, -1)

    def encode_obs(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The (B, 1 + To + To*V, D) fusion-encoder input tokens of an observation batch (see the module doc)."""
        cfg = self.cfg
        for key in ("point_clouds", "proprio", "lang"):
            if key not in obs:
                raise KeyError(f"observation batch lacks {key!r} (has {sorted(obs)})")
        dtype = self.input_dtype
        proprio = torch.nan_to_num(torch.as_tensor(obs["proprio"]).to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
        lang = torch.nan_to_num(torch.as_tensor(obs["lang"]).to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
        if proprio.ndim != 3 or proprio.shape[1:] != (cfg.obs_horizon, cfg.proprio_dim):
            raise ValueError(
                f"proprio must be (B, {cfg.obs_horizon}, {cfg.proprio_dim}), got {tuple(proprio.shape)}"
            )
        if lang.ndim != 2 or lang.shape[1] != cfg.lang_dim:
            raise ValueError(f"lang must be (B, {cfg.lang_dim}), got {tuple(lang.shape)}")
        cams = self.encode_points(obs["point_clouds"])
        if cfg.proprio_angles == "sincos":
            angles = proprio[..., 3:6]
            proprio = torch.cat([proprio[..., :3], angles.sin(), angles.cos(), proprio[..., 6:]], dim=-1)
        state = self.state_emb(proprio)
        return torch.cat([self.lang_emb(lang).unsqueeze(1), state, cams], dim=1)

    def context(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The (B, 1, D) pooled condition of an observation batch (point encoders + fusion encoder, run once)."""
        return self.denoiser.context(self.encode_obs(obs))

    # ----------------------------------------------------------------------------------------------- training
    def loss(
        self,
        batch: Mapping[str, torch.Tensor],
        *,
        k_noise: int | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The release's diffusion MSE: each item noised ``k_noise`` times (default ``cfg.noise_samples``, 8),
        the target the noise (``cfg.prediction_type`` "epsilon", as released) or the clean chunk ("sample").

        The observation is encoded once per item and its tokens repeated K times (the K copies share one
        diffusion timestep, as released); the fusion encoder runs on the copies, so its dropout differs per copy
        exactly as in the release.

        ``noise`` (K, B, Tp, A) and ``timesteps`` (B,) integers in [0, num_train_timesteps), when given, are used
        instead of draws from ``generator`` (noise first, then timesteps, in that order when both are drawn);
        K is then ``noise.shape[0]``. The training loop passes both, drawn per item (:mod:`fp3.training.loss`).
        """
        cfg = self.cfg
        actions = torch.as_tensor(batch["actions"]).to(self.dtype)
        if actions.ndim != 3 or actions.shape[1:] != (cfg.pred_horizon, cfg.action_dim):
            raise ValueError(
                f"actions must be (B, {cfg.pred_horizon}, {cfg.action_dim}), got {tuple(actions.shape)}"
            )
        actions = torch.nan_to_num(actions, nan=0.0, posinf=0.0, neginf=0.0)
        B = actions.shape[0]
        dev = actions.device
        if noise is not None:
            noise = torch.as_tensor(noise).to(dev, actions.dtype)
            if noise.ndim != 4 or noise.shape[1:] != actions.shape:
                raise ValueError(
                    f"noise must be (K, {B}, {cfg.pred_horizon}, {cfg.action_dim}) for these actions, got "
                    f"{tuple(noise.shape)}"
                )
            if k_noise is not None and int(k_noise) != noise.shape[0]:
                raise ValueError(f"k_noise {k_noise} disagrees with the {noise.shape[0]} noise samples given")
            K = noise.shape[0]
        else:
            K = cfg.noise_samples if k_noise is None else int(k_noise)
        if K < 1:
            raise ValueError(f"k_noise must be >= 1, got {K}")
        # encode before drawing: without a generator the draws share the global RNG with the encoders' dropout
        tokens = self.encode_obs(batch)
        if noise is None:
            noise = torch.randn((K, *actions.shape), device=dev, dtype=actions.dtype, generator=generator)
        if timesteps is None:
            t = torch.randint(0, cfg.num_train_timesteps, (B,), device=dev, generator=generator)
        else:
            t = torch.as_tensor(timesteps)
            if t.shape != (B,):
                raise ValueError(f"timesteps must be ({B},), got {tuple(t.shape)}")
            # checked only where it costs no device sync (the training loop draws them on the CPU)
            if t.device.type == "cpu" and bool(((t < 0) | (t >= cfg.num_train_timesteps)).any()):
                raise ValueError(f"timesteps must lie in [0, {cfg.num_train_timesteps})")
            t = t.to(dev, torch.long)
        noisy = torch.cat([self.scheduler.add_noise(actions, noise[i], t) for i in range(K)], dim=0)
        pred = self.denoiser(noisy, t.repeat(K), tokens.repeat(K, 1, 1))
        target = (
            actions.repeat(K, 1, 1)
            if cfg.prediction_type == "sample"
            else noise.reshape(K * B, *actions.shape[1:])
        )
        return F.mse_loss(pred.to(actions.dtype), target)

    # ----------------------------------------------------------------------------------------------- sampling
    def sampler(self, num_inference_steps: int | None = None) -> DDIMSampler:
        n = self.cfg.num_inference_steps if num_inference_steps is None else int(num_inference_steps)
        if n not in self._samplers:
            with torch.device("cpu"):
                self._samplers[n] = DDIMSampler(
                    make_scheduler(self.cfg),
                    n,
                    clip_sample=self.cfg.clip_sample,
                    prediction_type=self.cfg.prediction_type,
                )
        return self._samplers[n]

    def sample_from_context(
        self, context: torch.Tensor, noise: torch.Tensor, *, num_inference_steps: int | None = None
    ) -> torch.Tensor:
        """Denoise ``noise`` (B, Tp, A) under a precomputed (B, 1, D) context: the per-chunk denoising loop."""
        return self.sampler(num_inference_steps).run(lambda x, t: self.denoiser.denoise(x, t, context), noise)

    @torch.no_grad()
    def sample(
        self,
        obs: Mapping[str, torch.Tensor],
        *,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        reencode_each_step: bool = False,
    ) -> torch.Tensor:
        """A normalised action chunk (B, Tp, A) in [-1, 1] by DDIM from Gaussian noise.

        The encoders run once per chunk; ``reencode_each_step`` re-runs the fusion encoder at every step as the
        release does (same result in eval mode; kept for the benchmark and the test that shows it).
        """
        cfg = self.cfg
        if reencode_each_step:
            tokens = self.encode_obs(obs)
            B = tokens.shape[0]
        else:
            context = self.context(obs)
            B = context.shape[0]
        if noise is None:
            dev = next(self.parameters()).device
            noise = torch.randn(
                (B, cfg.pred_horizon, cfg.action_dim), device=dev, dtype=self.dtype, generator=generator
            )
        if reencode_each_step:
            return self.sampler(num_inference_steps).run(lambda x, t: self.denoiser(x, t, tokens), noise)
        return self.sample_from_context(context, noise, num_inference_steps=num_inference_steps)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameters by component (point encoders each, observation glue, fusion encoder, decoder, rest, total)."""
    out: dict[str, int] = {}
    for name, enc in model.point_encoders.items():  # type: ignore[union-attr]
        out[f"point_encoder[{name}]"] = sum(p.numel() for p in enc.parameters())
    out["obs glue (state_emb, camera_emb, lang_emb)"] = sum(
        p.numel() for m in (model.state_emb, model.camera_emb, model.lang_emb) for p in m.parameters()
    )
    d = model.denoiser
    out["fusion encoder"] = sum(p.numel() for p in d.encoder.parameters())
    out["decoder"] = sum(p.numel() for p in d.decoder.parameters())
    out["timestep MLP + action emb + head"] = sum(
        p.numel() for m in (d.diffusion_step_encoder, d.action_emb, d.action_pred) for p in m.parameters()
    )
    out["total"] = sum(p.numel() for p in model.parameters())
    return out
