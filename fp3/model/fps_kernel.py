"""Farthest-point sampling as one GPU kernel (Triton), and the same algorithm as a torch loop.

The torch loop (:func:`fps_torch`) launches a few ops per sampled point: 512 centres of the model's grouping are
about 2000 kernel launches, which dominate a CUDA-graph chunk of ``large``. :func:`fps_triton` is one launch:
one program per cloud holds the whole cloud (xyz and the running distances) in registers and loops over the
picks, with a block-wide argmax per pick. That bounds a cloud to :data:`MAX_RESIDENT` points; perception
reduces its candidates below that first (:mod:`fp3.perception.gpu`).

Both follow pointnet2's kernel: start at ``start`` (index 0 by default), running minimum of the distances to
the picked points, next pick = the first index of the largest (ties to the lowest index, as ``argmax``).
Squared distances: the same order as the distances, so the same picks up to floating-point ties.
``counts`` limits each cloud to its first ``counts[b]`` points (the rest is padding, never picked);
``skip_near_origin`` never picks points with |p|^2 <= 1e-3 after the first, as in
:func:`fp3.model.uni3d.farthest_point_sample`. Frame and units: whatever ``xyz`` is in (metres, base frame).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools

import torch

MAX_RESIDENT = 8192
"""Largest cloud the Triton kernel takes (points kept in one program's registers)."""

LAUNCH_OPTIONS = {"enable_fp_fusion": False}
"""Compile options of every launch: no fused multiply-adds, so the squared distances round as the torch loop's
(``(dx*dx + dy*dy) + dz*dz``, each product rounded) and a near-tie picks the same point on the GPU as there
(with FMAs a 1-ulp difference flips such a tie, and every later pick differs)."""

_TRITON_FPS: contextvars.ContextVar[bool] = contextvars.ContextVar("fp3_triton_fps", default=False)


@contextlib.contextmanager
def triton_fps_enabled(enabled: bool = True):
    """Within this context :func:`fp3.model.uni3d.farthest_point_sample` uses the Triton kernel for CUDA clouds
    of at most :data:`MAX_RESIDENT` points (the fast inference path enters it)."""
    token = _TRITON_FPS.set(enabled)
    try:
        yield
    finally:
        _TRITON_FPS.reset(token)


def triton_fps_active(xyz: torch.Tensor) -> bool:
    return _TRITON_FPS.get() and xyz.is_cuda and xyz.shape[1] <= MAX_RESIDENT and triton_available()


@functools.cache
def triton_available() -> bool:
    """True where Triton imports and can run: a CUDA GPU, or Triton's CPU interpreter (TRITON_INTERPRET=1)."""
    import os

    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available() or os.environ.get("TRITON_INTERPRET") == "1"


def _defaults(xyz: torch.Tensor, counts, start):
    B, N, _ = xyz.shape
    dev = xyz.device
    counts = (
        torch.full((B,), N, device=dev, dtype=torch.int32) if counts is None else counts.to(dev, torch.int32)
    )
    start = torch.zeros(B, device=dev, dtype=torch.int32) if start is None else start.to(dev, torch.int32)
    return counts, start


def fps_torch(
    xyz: torch.Tensor,
    n: int,
    *,
    counts: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    skip_near_origin: bool = False,
) -> torch.Tensor:
    """(B, n) int64 FPS indices of ``xyz`` (B, N, 3) by a torch loop (a few ops per pick): the reference."""
    return fps_torch_priorities(xyz, n, counts=counts, start=start, skip_near_origin=skip_near_origin)[0]


def fps_torch_priorities(
    xyz: torch.Tensor,
    n: int,
    *,
    counts: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    skip_near_origin: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fps_torch` with the priorities of :func:`fps_triton_priorities`."""
    B, N, _ = xyz.shape
    counts, start = _defaults(xyz, counts, start)
    p = xyz.float()
    valid = torch.arange(N, device=xyz.device)[None] < counts[:, None]
    dist = torch.where(valid, 1e10, -1.0)
    if skip_near_origin:
        dist = torch.where((p * p).sum(-1) <= 1e-3, -1.0, dist)
    cur = start.long().view(B, 1)
    best = torch.full((B, 1), 1e10, device=xyz.device)
    picks, pris = [], []
    for _ in range(n):
        picks.append(cur)
        pris.append(best)
        c = torch.gather(p, 1, cur.view(B, 1, 1).expand(B, 1, 3))
        torch.minimum(dist, ((p - c) ** 2).sum(-1), out=dist)
        best, cur = dist.max(-1, keepdim=True)
    return torch.cat(picks, dim=1), torch.cat(pris, dim=1)


@functools.cache
def _kernel():
    import triton
    import triton.language as tl

    # N and n_pick not specialised: perception's part sizes change every tick, and Triton would otherwise compile
    # a new variant whenever one of them changes divisibility by 16 (a second-long stall inside a timed tick)
    @triton.jit(do_not_specialize=["N", "n_pick"])
    def fps_kernel(
        xyz_ptr, counts_ptr, start_ptr, out_ptr, pri_ptr, N, n_pick, SKIP: tl.constexpr, BLOCK: tl.constexpr
    ):
        b = tl.program_id(0)
        offs = tl.arange(0, BLOCK)
        count = tl.load(counts_ptr + b)
        mask = offs < count
        base = xyz_ptr + b.to(tl.int64) * N * 3
        x = tl.load(base + offs * 3 + 0, mask=mask, other=0.0)
        y = tl.load(base + offs * 3 + 1, mask=mask, other=0.0)
        z = tl.load(base + offs * 3 + 2, mask=mask, other=0.0)
        dist = tl.where(mask, 1e10, -1.0)
        if SKIP:
            dist = tl.where(x * x + y * y + z * z <= 1e-3, -1.0, dist)
        cur = tl.load(start_ptr + b)
        best = tl.max(dist, axis=0) * 0.0 + 1e10  # an fp32 scalar, the type the loop carries
        out = out_ptr + b.to(tl.int64) * n_pick
        pri = pri_ptr + b.to(tl.int64) * n_pick
        for i in range(n_pick):
            tl.store(out + i, cur.to(tl.int64))
            tl.store(pri + i, best)
            cx = tl.load(base + cur * 3 + 0)
            cy = tl.load(base + cur * 3 + 1)
            cz = tl.load(base + cur * 3 + 2)
            dx = x - cx
            dy = y - cy
            dz = z - cz
            dist = tl.minimum(dist, dx * dx + dy * dy + dz * dz)
            best, cur = tl.max(dist, axis=0, return_indices=True, return_indices_tie_break_left=True)
            cur = cur.to(tl.int32)

    return fps_kernel


def fps_triton(
    xyz: torch.Tensor,
    n: int,
    *,
    counts: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    skip_near_origin: bool = False,
) -> torch.Tensor:
    """(B, n) int64 FPS indices of ``xyz`` (B, N <= MAX_RESIDENT, 3) by one Triton launch (graph-capturable)."""
    return fps_triton_priorities(xyz, n, counts=counts, start=start, skip_near_origin=skip_near_origin)[0]


def fps_triton_priorities(
    xyz: torch.Tensor,
    n: int,
    *,
    counts: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    skip_near_origin: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fps_triton` and, per pick, its priority: the squared distance of the picked point to the earlier
    picks (1e10 for the first), i.e. the cloud's squared covering radius just before that pick."""
    import triton

    B, N, _ = xyz.shape
    if N > MAX_RESIDENT:
        raise ValueError(f"fps_triton takes clouds of at most {MAX_RESIDENT} points, got {N}")
    counts, start = _defaults(xyz, counts, start)
    p = xyz.float().contiguous()
    out = torch.empty((B, n), device=xyz.device, dtype=torch.int64)
    pri = torch.empty((B, n), device=xyz.device, dtype=torch.float32)
    block = max(16, triton.next_power_of_2(N))
    warps = 4 if block <= 1024 else (8 if block <= 4096 else 16)
    _kernel()[(B,)](
        p,
        counts,
        start,
        out,
        pri,
        N,
        n,
        SKIP=skip_near_origin,
        BLOCK=block,
        num_warps=warps,
        **LAUNCH_OPTIONS,
    )
    return out, pri


def farthest_point_indices(
    xyz: torch.Tensor,
    n: int,
    *,
    counts: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    skip_near_origin: bool = False,
    backend: str = "auto",
) -> torch.Tensor:
    """FPS by ``backend``: "triton", "torch", or "auto" (Triton where it runs and the cloud fits)."""
    if backend not in ("auto", "triton", "torch"):
        raise ValueError(f"FPS backend must be 'auto', 'triton' or 'torch', got {backend!r}")
    use = backend == "triton" or (
        backend == "auto" and xyz.is_cuda and xyz.shape[1] <= MAX_RESIDENT and triton_available()
    )
    fn = fps_triton if use else fps_torch
    return fn(xyz, n, counts=counts, start=start, skip_near_origin=skip_near_origin)
