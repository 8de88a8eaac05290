"""Perception on a torch device (the GPU when there is one): both views' back-projection, crop and FPS batched.

Same frames, units and rules as :mod:`fp3.perception.cloud` (depth metres planar z in the OpenCV camera frame,
``T_base_cam`` to the base frame, invalid and out-of-box points removed, fewer than N valid points filled by
repeating the FPS order, N zero rows for none), and the same :class:`ViewCloud` out. The CPU path stays the
default; this one is for a machine with a GPU (:class:`DevicePerception`, ``device="cuda"``).

FPS over tens of thousands of points cannot keep a whole view in one GPU program, and a grid-wide sync per
pick would cost more than the picks. So each view is cut into balanced spatial parts of at most
:data:`fp3.model.fps_kernel.MAX_RESIDENT` points (median splits along the longest box axis), every part runs
exact FPS in its own program (one Triton launch for all parts of both views, or the torch loop on the CPU),
recording each pick's priority (the part's squared covering radius just before it), and the N picks of largest
priority are kept, each part contributing a prefix of its own FPS order. Global FPS takes the point of largest
distance at every step, so this is the same rule applied part by part; only points near a cut are covered
from one side, which costs a few per cent of covering radius (tests/test_perception_gpu.py and
bench/gpu.py measure it against the CPU path).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from fp3.model.fps_kernel import MAX_RESIDENT, fps_torch_priorities, fps_triton_priorities, triton_available
from fp3.perception.cloud import PerceptionConfig, ViewCloud


def _rays(h: int, w: int, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, H*W) per-pixel (u - cx) / fx and (v - cy) / fy in float32, as :func:`fp3.perception.cloud._ray_grid`."""
    dev = K.device
    fx, fy, cx, cy = (K[:, i, j].float()[:, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    u = (torch.arange(w, device=dev, dtype=torch.float32)[None] - cx) / fx  # (V, W)
    v = (torch.arange(h, device=dev, dtype=torch.float32)[None] - cy) / fy  # (V, H)
    V = K.shape[0]
    return u[:, None, :].expand(V, h, w).reshape(V, -1), v[:, :, None].expand(V, h, w).reshape(V, -1)


def points_in_box(
    depth: torch.Tensor, K: torch.Tensor, T_base_cam: torch.Tensor, config: PerceptionConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Base-frame points (V, H*W, 3) float32 of (V, H, W) depth images and the (V, H*W) mask of the valid,
    in-box ones (pixel order, row-major), for (V, 3, 3) intrinsics and (V, 4, 4) ``T_base_cam``."""
    V, h, w = depth.shape
    xr, yr = _rays(h, w, K)
    z = depth.reshape(V, -1).float()
    valid = torch.isfinite(z) & (z > 0)
    z = torch.where(valid, z, 0.0)
    cam = torch.stack([xr * z, yr * z, z], dim=-1)
    T = T_base_cam.float()
    pts = cam @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    lo = torch.tensor(config.crop_min, device=depth.device, dtype=torch.float32)
    hi = torch.tensor(config.crop_max, device=depth.device, dtype=torch.float32)
    inside = ((pts >= lo) & (pts <= hi)).all(-1)
    return pts, valid & inside


def _split(pts: torch.Tensor, group: torch.Tensor, n_groups: int) -> torch.Tensor:
    """One level of median splits: each group of ``pts`` (M, 3) cut in two halves along its longest box axis;
    returns the new group ids (2 * group + side), for ``group`` (M,) in [0, n_groups)."""
    idx = group[:, None].expand(-1, 3)
    big = torch.full((n_groups, 3), float("inf"), device=pts.device)
    lo = big.scatter_reduce(0, idx, pts, "amin")
    hi = (-big).scatter_reduce(0, idx, pts, "amax")
    axis = (hi - lo).argmax(-1)  # (G,)
    coord = pts.gather(1, axis[group][:, None])[:, 0]
    order = torch.argsort(coord, stable=True)
    order = order[torch.argsort(group[order], stable=True)]  # grouped, each group sorted along its axis
    size = torch.bincount(group, minlength=n_groups)
    first = torch.cumsum(size, 0) - size
    rank = torch.empty_like(group)
    rank[order] = torch.arange(group.numel(), device=pts.device) - first[group[order]]
    return 2 * group + (rank >= (size[group] + 1) // 2).long()


def partitioned_fps(
    pts: torch.Tensor,
    counts: torch.Tensor,
    n: int,
    *,
    seed: int = 0,
    backend: str = "auto",
    max_part: int = 4096,
    pick_factor: float = 3.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """FPS of ``n`` points from each view (see the module doc): ``pts`` (V, L, 3) with each view's ``counts[v]``
    valid points first. Returns (V, n) int64 indices into each view's points, in priority (FPS-like) order,
    and (V,) the number of distinct picks (min(n, count)); rows past that repeat the earlier picks
    cyclically (the fill rule of :mod:`fp3.perception.cloud`), and rows of an empty view are 0.

    ``max_part`` (<= MAX_RESIDENT) bounds a part: smaller parts run more programs with fewer picks each
    (faster), at the cost of more cuts (a little coverage); bench/gpu.py measures both."""
    if not 1 <= max_part <= MAX_RESIDENT:
        raise ValueError(f"max_part must be in 1..{MAX_RESIDENT}, got {max_part}")
    V = pts.shape[0]
    dev = pts.device
    counts_h = [int(c) for c in counts.tolist()]
    m_max = max(counts_h) if counts_h else 0
    n_valid = torch.tensor([min(n, c) for c in counts_h], device=dev)
    if m_max == 0:
        return torch.zeros((V, n), device=dev, dtype=torch.long), n_valid
    levels = max(0, math.ceil(math.log2(max(1, math.ceil(m_max / max_part)))))
    P = 2**levels
    view = torch.repeat_interleave(torch.arange(V, device=dev), counts.to(dev))
    local = torch.cat([torch.arange(c, device=dev) for c in counts_h])  # index within the view
    flat = pts[view, local]  # (M, 3) every valid point
    group = view * 1  # view v starts as group v; after the levels, group = v * P + part
    for lev in range(levels):
        group = _split(flat, group, V * 2**lev)
    S = V * P
    size = torch.bincount(group, minlength=S)
    order = torch.argsort(group, stable=True)
    first = torch.cumsum(size, 0) - size
    slot = torch.empty_like(group)
    slot[order] = torch.arange(group.numel(), device=dev) - first[group[order]]
    width = int(size.max())
    part_pts = torch.zeros((S, width, 3), device=dev)
    part_pts[group, slot] = flat
    part_idx = torch.zeros((S, width), device=dev, dtype=torch.long)
    part_idx[group, slot] = local
    g = torch.Generator(device="cpu").manual_seed(int(seed))
    start = (torch.rand(S, generator=g).to(dev) * size.clamp(min=1)).long().clamp(max=width - 1)
    use_triton = backend == "triton" or (backend == "auto" and dev.type == "cuda" and triton_available())
    fps = fps_triton_priorities if use_triton else fps_torch_priorities
    # each part first runs only about pick_factor times its share of the picks; if a part then gives all of
    # its picks it might have given more, and the parts run again to the full n (rare): otherwise the result
    # is the one of running every part to n picks, since a part's later picks have lower priorities
    K_full = min(n, width)
    K = min(K_full, max(64, math.ceil(pick_factor * n / P)))
    while True:
        picks, pri = fps(part_pts, K, counts=size, start=start)  # (S, K)
        k = torch.arange(K, device=dev)
        pri = torch.where(k[None] < size[:, None], pri, -1.0).view(V, P * K)
        # how many picks each part gives: its count among the view's n largest priorities
        top = pri.topk(min(n, P * K), dim=1)
        chosen = torch.zeros((V, P * K), device=dev).scatter_(1, top.indices, (top.values >= 0).float())
        take = chosen.view(V, P, K).sum(-1).long()  # (V, P)
        saturated = (take >= K) & (size.view(V, P) > K)
        if K == K_full or not bool(saturated.any()):
            break
        K = K_full
    keep = k[None, None] < take[:, :, None]
    pri = torch.where(keep.view(V, P * K), pri, -2.0)
    ranked = torch.sort(pri, dim=1, descending=True, stable=True).indices[:, :n]  # (V, <=n)
    part = ranked // K
    flat_pick = picks.view(V, P * K).gather(1, ranked)  # index within the part's padded slots
    sidx = torch.arange(V, device=dev)[:, None] * P + part
    out = part_idx[sidx, flat_pick]  # (V, <=n) index within the view
    if out.shape[1] < n:
        out = torch.cat([out, out.new_zeros((V, n - out.shape[1]))], dim=1)
    # the fill rule: row i of a view with m < n distinct picks is pick i mod m
    rows = torch.arange(n, device=dev)[None]
    src = torch.where(rows < n_valid[:, None], rows, rows % n_valid.clamp(min=1)[:, None])
    out = out.gather(1, src)
    return torch.where(n_valid[:, None] > 0, out, 0), n_valid


class DevicePerception:
    """Both views of a tick to FP3 clouds on a torch ``device`` (back-projection, crop and FPS batched).

    Views of one image size are processed together; FPS as described in the module doc (``fps`` "auto":
    the Triton kernel on CUDA, the torch loop elsewhere). ``config.pixel_stride`` is honoured;
    ``config.voxel_size`` and ``config.fps_h`` (CPU FPS settings) are not used here.
    """

    def __init__(
        self,
        config: PerceptionConfig | None = None,
        *,
        device: str | torch.device = "cuda",
        fps: str = "auto",
    ) -> None:
        if fps not in ("auto", "triton", "torch"):
            raise ValueError(f"fps must be 'auto', 'triton' or 'torch', got {fps!r}")
        self.config = config or PerceptionConfig()
        self.device = torch.device(device)
        self.fps = fps

    def clouds(
        self,
        depths: Sequence[np.ndarray],
        rgbs: Sequence[np.ndarray],
        Ks: Sequence[np.ndarray],
        T_base_cams: Sequence[np.ndarray],
        *,
        seed: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(V, N, 6) float32 clouds on the device, (V,) distinct points, (V,) in-box points, for V views of
        one size: depth (H, W) metres, rgb (H, W, 3) uint8 or float [0, 1], K (3, 3), T_base_cam (4, 4)."""
        cfg = self.config
        s = cfg.pixel_stride
        d = np.stack([np.asarray(x)[::s, ::s] for x in depths])
        rgb = np.stack([np.asarray(x)[::s, ::s] for x in rgbs])
        if rgb.shape[:3] != d.shape or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be (H, W, 3) matching depth {d.shape[1:]}, got {rgb.shape[1:]}")
        Kscale = np.diag([1.0 / s, 1.0 / s, 1.0])
        K = torch.as_tensor(
            np.stack([Kscale @ np.asarray(k, dtype=np.float64) for k in Ks]), device=self.device
        )
        T = torch.as_tensor(
            np.stack([np.asarray(t, dtype=np.float64) for t in T_base_cams]), device=self.device
        )
        dev_d = torch.as_tensor(d, device=self.device)
        pts, mask = points_in_box(dev_d, K, T, cfg)
        V = pts.shape[0]
        counts = mask.sum(1)
        order = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)  # in-box pixels first, in order
        pts_c = pts.gather(1, order[..., None].expand(-1, -1, 3))
        sd = cfg.seed if seed is None else seed
        idx, n_valid = partitioned_fps(pts_c, counts, cfg.n_points, seed=sd, backend=self.fps)
        pix = order.gather(1, idx)
        xyz = pts.gather(1, pix[..., None].expand(-1, -1, 3))
        col = torch.as_tensor(rgb, device=self.device).reshape(V, -1, 3)
        col = col.gather(1, pix[..., None].expand(-1, -1, 3))
        col = col.float() * (1.0 / 255.0) if col.dtype == torch.uint8 else col.float().clamp(0.0, 1.0)
        cloud = torch.cat([xyz, col], dim=-1)
        cloud = torch.where((n_valid > 0)[:, None, None], cloud, 0.0)
        return cloud, n_valid, counts

    def views(self, observation, *, seed: int | None = None) -> dict[str, ViewCloud]:
        """``{role name: ViewCloud}`` for a ``robot.Observation``, like :func:`~fp3.perception.clouds_from_frames`."""
        return self.views_from_frames(observation.frames, observation.T_base_cam, seed=seed)

    def views_from_frames(self, frames: Mapping, T_base_cam: Mapping, *, seed: int | None = None) -> dict:
        by_size: dict[tuple, list] = {}
        for role, frame in frames.items():
            if role not in T_base_cam:
                raise KeyError(f"no T_base_cam for camera role {getattr(role, 'value', role)!r}")
            by_size.setdefault(np.asarray(frame.depth).shape, []).append((role, frame))
        out: dict[str, ViewCloud] = {}
        for items in by_size.values():
            cloud, n_valid, n_in = self.clouds(
                [f.depth for _, f in items],
                [f.rgb for _, f in items],
                [f.K for _, f in items],
                [T_base_cam[r] for r, _ in items],
                seed=seed,
            )
            c, nv, ni = cloud.cpu().numpy(), n_valid.tolist(), n_in.tolist()
            for i, (role, _) in enumerate(items):
                out[str(getattr(role, "value", role))] = ViewCloud(
                    points=c[i], n_valid=int(nv[i]), n_in_box=int(ni[i]), padded=nv[i] < self.config.n_points
                )
        return {str(getattr(r, "value", r)): out[str(getattr(r, "value", r))] for r in frames}

    def __call__(self, observation, *, seed: int | None = None) -> dict[str, np.ndarray]:
        """``{role name: (N, 6) float32}``, what :func:`~fp3.perception.clouds_from_observation` returns."""
        return {r: v.points for r, v in self.views(observation, seed=seed).items()}
