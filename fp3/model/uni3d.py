"""The Uni3D point-cloud encoder as FP3 uses it (one per camera view).

Pipeline (``baaivision/Uni3D: models/point_encoder.py``; FP3's copy in ``robomimic/models/base_nets.py``):
farthest-point sampling of ``num_group`` centres, kNN groups of ``group_size`` points with centre-relative xyz
and absolute rgb, a mini-PointNet per group (6 -> 128 -> 256, global max concatenated -> 512 -> 512 -> 512,
max pool), ``encoder2trans``, a centre-MLP position embedding (absolute centre xyz), a CLS token with its own
learned position, patch dropout, the timm EVA02 blocks called *without* RoPE, LayerNorm on CLS and the
``trans2embed`` projection. Only the CLS vector is returned.

Attribute names (``encoder.first_conv``, ``visual_blocks``, ``visual_fc_norm``, ...) are the released FP3's, so
its state-dict keys and Uni3D's (after FP3's ``visual.`` -> ``visual_`` rename) map one to one.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn
from torch.overrides import TorchFunctionMode

from fp3.model.config import ConfigError, PointEncoderConfig


def farthest_point_sample(xyz: torch.Tensor, n: int, *, skip_near_origin: bool = False) -> torch.Tensor:
    """Indices (B, n) of farthest-point samples of ``xyz`` (B, N, 3), starting at index 0 as pointnet2's kernel.

    With ``skip_near_origin`` the points with |p|^2 <= 1e-3 are never picked after the first (the original
    pointnet2 kernel skips them), so zero-filled invalid points do not become centres; without it (the default)
    every point can be picked, as in the openpoints kernel the release calls, whose skip is commented out.
    Exact: same picks as the kernel up to ties. Static shapes only, so it can be captured in a CUDA graph.
    """
    B, N, _ = xyz.shape
    if n > N:
        raise ValueError(f"farthest_point_sample: asked for {n} centres from a cloud of {N} points")
    from fp3.model.fps_kernel import fps_triton, triton_fps_active

    if triton_fps_active(xyz):  # the fast inference path: one kernel instead of ~4 launches per centre
        return fps_triton(xyz, n, skip_near_origin=skip_near_origin)
    xyz = xyz.float()
    # squared distances (same argmax as the kernel's) summed over a (B, 3, N) copy: on CPU this is 2.2x faster
    # than linalg.vector_norm over the last axis of size 3 (bench/train.py: FPS is ~12% of a tiny training step)
    xyz_t = xyz.transpose(1, 2).contiguous()
    dist = torch.full((B, N), 1e10, device=xyz.device, dtype=xyz.dtype)
    if skip_near_origin:
        # -1 is below every real distance, so these points never win the argmax
        dist = torch.where((xyz * xyz).sum(-1) <= 1e-3, torch.full_like(dist, -1.0), dist)
    farthest = torch.zeros(B, 1, 1, dtype=torch.long, device=xyz.device)
    picks = []
    for _ in range(n):
        picks.append(farthest)
        offset = xyz_t - torch.gather(xyz_t, 2, farthest.view(B, 1, 1).expand(B, 3, 1))
        torch.minimum(dist, offset.mul_(offset).sum(1), out=dist)
        farthest = dist.argmax(-1).view(B, 1, 1)
    return torch.cat(picks, dim=1).view(B, n)


def square_distance(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """(B, S, M) squared distances, by the expansion the release uses (|s|^2 + |d|^2 - 2 s.d)."""
    dist = -2 * torch.matmul(src, dst.transpose(1, 2))
    dist = dist + (src**2).sum(-1).unsqueeze(-1)
    return dist + (dst**2).sum(-1).unsqueeze(-2)


def group_points(pc: torch.Tensor, num_group: int, group_size: int, *, skip_near_origin: bool = False):
    """FPS centres (B, G, 3) and kNN groups (B, G, M, 6) of ``pc`` (B, N, 6): xyz relative to the centre, rgb as is."""
    with torch.autocast(pc.device.type, enabled=False):  # bf16 distances would pick the wrong neighbours
        # float32 at least (bf16 in), float64 kept (the exactness tests)
        return _group_points(
            pc.to(torch.promote_types(pc.dtype, torch.float32)), num_group, group_size, skip_near_origin
        )


def _group_points(pc: torch.Tensor, num_group: int, group_size: int, skip_near_origin: bool):
    xyz = pc[..., :3].contiguous()
    B, N, _ = xyz.shape
    if N < group_size:
        raise ValueError(f"point cloud has {N} points, fewer than the group size {group_size}")
    centre_idx = farthest_point_sample(xyz, num_group, skip_near_origin=skip_near_origin)
    centre = torch.gather(xyz, 1, centre_idx.unsqueeze(-1).expand(-1, -1, 3))
    knn = square_distance(centre, xyz).topk(group_size, dim=-1, largest=False, sorted=False).indices
    flat = (knn + torch.arange(B, device=pc.device).view(-1, 1, 1) * N).reshape(-1)
    groups = pc.reshape(B * N, -1)[flat].reshape(B, num_group, group_size, pc.shape[-1])
    groups = torch.cat([groups[..., :3] - centre.unsqueeze(2), groups[..., 3:]], dim=-1)
    return centre, groups


def random_point_dropout(pc: torch.Tensor, max_ratio: float) -> torch.Tensor:
    """Per cloud, drop each point with probability r ~ U(0, max_ratio); dropped points become the cloud's first point."""
    B, N, _ = pc.shape
    ratio = torch.rand(B, 1, device=pc.device) * max_ratio
    drop = torch.rand(B, N, device=pc.device) <= ratio
    return torch.where(drop.unsqueeze(-1), pc[:, :1].expand_as(pc), pc)


def patch_dropout(x: torch.Tensor, prob: float) -> torch.Tensor:
    """Keep the first (CLS) token and a random ``1 - prob`` of the others (top-k of Gaussian scores)."""
    cls, tokens = x[:, :1], x[:, 1:]
    B, T = tokens.shape[:2]
    keep = max(1, int(T * (1 - prob)))
    idx = torch.randn(B, T, device=x.device).topk(keep, dim=-1).indices
    tokens = torch.gather(tokens, 1, idx.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))
    return torch.cat([cls, tokens], dim=1)


class MiniPointNet(nn.Module):
    """Point-BERT's patch encoder: shared per-point convs, global max concatenated, convs, max over the group."""

    def __init__(self, dims: tuple[int, int, int, int], in_channels: int = 6) -> None:
        super().__init__()
        h1, d1, h2, out = dims
        self.out_dim = out
        self.first_conv = nn.Sequential(
            nn.Conv1d(in_channels, h1, 1), nn.BatchNorm1d(h1), nn.ReLU(inplace=True), nn.Conv1d(h1, d1, 1)
        )
        self.second_conv = nn.Sequential(
            nn.Conv1d(2 * d1, h2, 1), nn.BatchNorm1d(h2), nn.ReLU(inplace=True), nn.Conv1d(h2, out, 1)
        )

    def forward(self, groups: torch.Tensor) -> torch.Tensor:
        """(B, G, M, C) groups -> (B, G, out) tokens."""
        B, G, M, C = groups.shape
        f = _pointwise(self.first_conv, groups.reshape(B * G * M, C)).reshape(B * G, M, -1)
        g = f.max(dim=1).values
        # The first conv of second_conv sees [global max, point feature]: W [g; f] + b = W_g g + W_f f + b. The
        # global half is computed once per group, not once per point, and the (rows, 2 d1) concatenation is
        # never built: the same maths in about 3/4 of the matmul work (bench/train.py, the mini-PointNet table).
        conv, *rest = self.second_conv
        w = conv.weight.squeeze(-1)
        d1 = g.shape[-1]
        f = F.linear(f, w[:, d1:]) + F.linear(g, w[:, :d1], conv.bias).unsqueeze(1)
        f = _pointwise(nn.Sequential(*rest), f.reshape(B * G * M, -1)).reshape(B * G, M, self.out_dim)
        return f.max(dim=1).values.reshape(B, G, self.out_dim)


def _pointwise(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """A Sequential of kernel-1 Conv1d / BatchNorm1d / ReLU run on (rows, channels): the same maths as on (N, C, L),
    but the convolutions become plain matmuls, whose backward is several times faster on CPU than mkldnn's conv
    backward. The modules (and so the state dict: the release's Conv1d weights (out, in, 1)) are unchanged."""
    for layer in layers:
        if isinstance(layer, nn.Conv1d):
            x = F.linear(x, layer.weight.squeeze(-1), layer.bias)
        else:  # BatchNorm1d takes (N, C) with the same per-channel statistics as (N, C, L); ReLU is elementwise
            x = layer(x)
    return x


class _linspace_on_cpu(TorchFunctionMode):
    """``torch.linspace`` on the CPU inside a ``torch.device("meta")`` build: timm's EVA up to at least 1.0.19
    turns its stochastic-depth rates into floats with ``Tensor.item()``, which a meta tensor cannot give (1.0.8,
    1.0.12, 1.0.15 and 1.0.19 were seen to fail; 1.0.31 does not call it). Every other tensor stays on meta."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func is torch.linspace:
            kwargs["device"] = "cpu"
        return func(*args, **kwargs)


def build_timm_trunk(cfg: PointEncoderConfig) -> nn.Module:
    """The timm EVA/EVA02 model whose blocks and norms Uni3D uses (built without 2D weights).

    Always with separate q/k/v projections (``qkv_fused=False``), the layout of Uni3D-B/L and the released FP3:
    timm's fused variant (the default of its tiny/small EVA02) calls ``F.linear(x, qkv.weight, bias)``, which
    would bypass a LoRA adapter on ``qkv``, so every config is LoRA-compatible as built. Fused Uni3D-Ti/S
    checkpoints are split on loading (:func:`fp3.model.checkpoint.split_fused_qkv`).
    """
    import timm

    kwargs: dict = {"pretrained": False, "drop_path_rate": cfg.drop_path_rate, "qkv_fused": False}
    if cfg.depth is not None:
        kwargs["depth"] = cfg.depth
    try:
        with _linspace_on_cpu() if torch.empty(()).device.type == "meta" else contextlib.nullcontext():
            trunk = timm.create_model(cfg.timm_model, **kwargs)
    except TypeError as e:  # an unexpected keyword: not an EVA model
        raise ConfigError(
            f"point_encoder.timm_model {cfg.timm_model!r} is not a timm EVA/EVA02 model ({e})"
        ) from e
    except RuntimeError as e:
        raise ConfigError(f"point_encoder.timm_model {cfg.timm_model!r}: {e}") from e
    if trunk.embed_dim != cfg.width:
        raise ConfigError(
            f"point_encoder.width is {cfg.width} but timm model {cfg.timm_model!r} is {trunk.embed_dim} wide"
        )
    return trunk


class Uni3DPointEncoder(nn.Module):
    """One view's encoder: (B, N, 6) point cloud (xyz m base frame, rgb [0, 1]) -> (B, embed_dim) CLS embedding.

    ``augment_at_inference`` False (our default) runs point dropout and patch dropout only in training mode;
    True runs them always, as the release does.
    """

    def __init__(self, cfg: PointEncoderConfig, *, augment_at_inference: bool = False) -> None:
        super().__init__()
        self.cfg = cfg
        self.augment_at_inference = augment_at_inference
        trunk = build_timm_trunk(cfg)
        W = cfg.width
        self.encoder = MiniPointNet(cfg.pointnet_dims)
        self.encoder2trans = nn.Linear(cfg.pointnet_dims[3], W)
        self.trans2embed = nn.Linear(W, cfg.embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, W))
        self.cls_pos = nn.Parameter(torch.randn(1, 1, W) * cfg.cls_pos_init_std)
        self.pos_embed = nn.Sequential(nn.Linear(3, cfg.pos_hidden), nn.GELU(), nn.Linear(cfg.pos_hidden, W))
        with torch.no_grad():
            self.pos_embed[0].weight.mul_(cfg.pos_embed_init_gain)
        self.visual_pos_drop = trunk.pos_drop
        self.visual_blocks = trunk.blocks
        self.visual_norm = trunk.norm
        self.visual_fc_norm = trunk.fc_norm

    def _augment(self) -> bool:
        return self.training or self.augment_at_inference

    def group(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Point dropout (if active) and grouping of (B, N, 6) clouds: centres (B, G, 3), groups (B, G, M, 6).

        Parameter-free, so :class:`fp3.model.FP3Model` groups all views in one batched call.
        """
        if pc.ndim != 3 or pc.shape[-1] != 6:
            raise ValueError(f"point encoder expects (B, N, 6) points, got {tuple(pc.shape)}")
        cfg = self.cfg
        if cfg.max_points is not None and pc.shape[1] > cfg.max_points:
            keep = torch.linspace(0, pc.shape[1] - 1, cfg.max_points, device=pc.device).round().long()
            pc = pc[:, keep]
        if self._augment() and cfg.point_dropout_max > 0:
            pc = random_point_dropout(pc, cfg.point_dropout_max)
        return group_points(pc, cfg.num_group, cfg.group_size, skip_near_origin=cfg.fps_skip_near_origin)

    def encode_groups(self, centre: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
        """(B, G, 3) centres and (B, G, M, 6) groups -> (B, embed_dim) CLS embedding."""
        x = self.encoder2trans(self.encoder(groups))
        B = x.shape[0]
        x = torch.cat([self.cls_token.expand(B, -1, -1), x], dim=1)
        pos = torch.cat([self.cls_pos.expand(B, -1, -1), self.pos_embed(centre)], dim=1)
        x = x + pos
        if self._augment() and self.cfg.patch_dropout > 0:
            x = patch_dropout(x, self.cfg.patch_dropout)
        x = self.visual_pos_drop(x)
        for blk in self.visual_blocks:
            x = blk(x)  # no rope argument: EVA02's rotary embedding is never applied, as in Uni3D
        x = self.visual_fc_norm(self.visual_norm(x[:, 0]))
        return self.trans2embed(x)

    def forward(self, pc: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) cloud (xyz m base frame, rgb [0, 1]) -> (B, embed_dim)."""
        return self.encode_groups(*self.group(pc))
