"""fp3.perception.gpu (the device path) against the CPU path on the same frames, run on the CPU (torch FPS):
the same in-box points, the same fill rule, and coverage equal to the CPU path's within a few per cent."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fp3.perception import PerceptionConfig, backproject, cloud_from_depth, crop_mask, transform_points
from fp3.perception.gpu import DevicePerception, partitioned_fps

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _view(seed, w=64, h=48):
    """A small depth image of a tilted plane with a box on it, some invalid pixels, and a pose."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    depth = (0.6 + 0.004 * v + 0.002 * u).astype(np.float32)
    depth[10:25, 20:40] -= 0.08
    depth[rng.random((h, w)) < 0.05] = np.nan
    depth[0, :5] = 0.0
    depth[1, :5] = np.inf
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]])
    T[:3, 3] = [0.5, 0.1, 0.8 + 0.01 * seed]
    return depth, rng.integers(0, 255, (h, w, 3), dtype=np.uint8), K, T


def _in_box(d, K, T, cfg):
    p = transform_points(T, backproject(d, K)[0])
    return p[crop_mask(p, cfg.crop_min, cfg.crop_max)]


def test_device_clouds_cover_as_well_as_the_cpu_path():
    cfg = PerceptionConfig(n_points=300)
    views = [_view(0), _view(1)]
    dev = DevicePerception(cfg, device="cpu", fps="torch")
    cloud, n_valid, n_in = dev.clouds(*[[v[i] for v in views] for i in range(4)], seed=3)
    assert cloud.shape == (2, 300, 6) and cloud.dtype == torch.float32
    ratios = []
    for j, (d, rgb, K, T) in enumerate(views):
        cpu = cloud_from_depth(depth=d, rgb=rgb, K=K, T_base_cam=T, config=cfg, seed=3)
        pts = _in_box(d, K, T, cfg)
        assert int(n_in[j]) == cpu.n_in_box == len(pts) and int(n_valid[j]) == 300
        g = cloud[j].numpy()
        # every sample is one of the in-box points, with that pixel's colour; all distinct
        assert cKDTree(pts).query(g[:, :3])[0].max() < 1e-6
        assert len(np.unique(g[:, :3], axis=0)) == 300
        assert g[:, 3:].min() >= 0 and g[:, 3:].max() <= 1
        ratios.append(cKDTree(g[:, :3]).query(pts)[0].max() / cKDTree(cpu.points[:, :3]).query(pts)[0].max())
    assert max(ratios) <= 1.1, ratios


def test_parts_cover_like_one_fps_and_keep_the_fill_rule():
    """Forcing 8 parts of <= 300 points gives nearly the coverage of one exact FPS; fewer points than N are all
    kept and repeated cyclically; an empty view is zeros."""
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 2000, 3, generator=g)
    counts = torch.tensor([2000, 50, 0])
    one, _ = partitioned_fps(pts, counts, 200, seed=1, backend="torch")
    parts, nv = partitioned_fps(pts, counts, 200, seed=1, backend="torch", max_part=300)
    assert nv.tolist() == [200, 50, 0]

    def radius(idx):
        return cKDTree(pts[0, idx].numpy()).query(pts[0].numpy())[0].max()

    assert len(set(parts[0].tolist())) == 200
    assert radius(parts[0]) <= 1.15 * radius(one[0])
    assert sorted(set(parts[1].tolist())) == list(range(50))
    assert torch.equal(parts[1, 50:100], parts[1, :50])  # row i is pick i mod 50
    assert torch.equal(parts[2], torch.zeros(200, dtype=torch.long))


def test_no_valid_pixel_gives_the_zero_cloud():
    cfg = PerceptionConfig(n_points=50)
    d, rgb, K, T = _view(0)
    d[:] = np.nan
    cloud, n_valid, _ = DevicePerception(cfg, device="cpu", fps="torch").clouds([d], [rgb], [K], [T])
    assert int(n_valid[0]) == 0 and torch.count_nonzero(cloud) == 0


def test_short_first_round_gives_the_full_rounds_result():
    """A part that gives all its first-round picks runs again to n: the result equals running every part to n
    (pick_factor large enough that no rerun happens)."""
    g = torch.Generator().manual_seed(5)
    pts = torch.cat([torch.rand(1, 1500, 3, generator=g), torch.rand(1, 1500, 3, generator=g) * 0.05], dim=1)
    counts = torch.tensor([3000])
    # 600 picks from 8 parts: the spread-out parts need far more than the first round's 64 each
    short, _ = partitioned_fps(pts, counts, 600, seed=2, backend="torch", max_part=400, pick_factor=0.01)
    full, _ = partitioned_fps(pts, counts, 600, seed=2, backend="torch", max_part=400, pick_factor=100.0)
    assert torch.equal(short, full)
    assert len(set(short[0].tolist())) == 600
