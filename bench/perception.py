"""Benchmark of per-tick perception: two RGB-D views from the twin to two N-point base-frame clouds.

Ours (fp3.perception: invalid and out-of-box points removed, exact FPS with fpsample over what remains)
against the released FP3 robot-time pipeline (fp3.perception.released: every pixel kept, NaN and out-of-box
points zero-filled, FPS over all H*W points with h=7), on the same frames, in the same run, alternating.
Coverage radius = the largest distance from any valid in-box point to its nearest sample (lower is better).

Then the optional statistical outlier removal (open3d, ``PerceptionConfig.outlier_removal``) on twin frames
with the ZED-like depth-noise model: per-tick cost without and with it (alternating, same frames) and the
share of the policy's points further than 10 / 20 mm from the true surface (the twin's exact depth).

Run: python bench/perception.py [--ticks 12] [--hd-ticks 3] [--outlier-ticks 8] [--only-outliers]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
from _common import print_table
from scipy.spatial import cKDTree


def record_frames(width: int, height: int, ticks: int, *, depth_noise=None, exact: list | None = None):
    """Observations from the twin while the flange moves along a small arc (so the wrist view changes).

    With ``depth_noise`` the frames carry the noise model; ``exact`` (a list) then gets, per observation,
    ``{role: exact depth}`` of the same instant (the ground truth the noise was applied to)."""
    from robot import Action
    from robot.sim import Twin, TwinConfig

    twin = Twin(TwinConfig(width=width, height=height, depth_noise=depth_noise))
    out = []
    with twin.env() as env:
        obs = env.observe()
        T0 = obs.robot.T_base_flange.copy()
        for k in range(ticks):
            T = T0.copy()
            T[:3, 3] += [0.004 * k, 0.006 * np.sin(k / 3), -0.003 * k]
            env.step(Action(T_base_flange=T, gripper_position=0.0))
            out.append(env.observe())
            if exact is not None:
                exact.append({c.role: twin.world.render(c.camera, width, height)[1] for c in twin.cameras})
    twin.close()
    return out


def outlier_effect(ticks: int, n_points: int) -> dict:
    """Per-tick ms without / with the outlier removal and the share of points off the true surface."""
    from fp3.perception import (
        PerceptionConfig,
        StatisticalOutlierConfig,
        backproject,
        clouds_from_observation,
        transform_points,
    )
    from robot.sim import DepthNoiseConfig

    exact: list = []
    obs_list = record_frames(320, 180, ticks, depth_noise=DepthNoiseConfig(), exact=exact)
    plain = PerceptionConfig(n_points=n_points)
    sor = PerceptionConfig(n_points=n_points, outlier_removal=StatisticalOutlierConfig())
    clouds_from_observation(obs_list[0], sor)  # warm-up: the open3d import is not a tick's cost
    t_plain, t_sor, off = [], [], {"plain": [], "sor": []}
    for i, (obs, truth) in enumerate(zip(obs_list, exact)):
        for name, cfg, times in (("plain", plain, t_plain), ("sor", sor, t_sor)):
            t = time.perf_counter()
            clouds = clouds_from_observation(obs, cfg, seed=i)
            times.append(time.perf_counter() - t)
            for r, f in obs.frames.items():
                p, _ = backproject(truth[r], f.K)
                d = cKDTree(transform_points(obs.T_base_cam[r], p)).query(clouds[r.value][:, :3])[0]
                off[name].append(((d > 0.01).mean(), (d > 0.02).mean()))
    share = {k: np.mean(v, axis=0) for k, v in off.items()}
    return {
        "plain_ms": float(np.median(t_plain) * 1e3),
        "sor_ms": float(np.median(t_sor) * 1e3),
        "plain_off": share["plain"],
        "sor_off": share["sor"],
    }


def print_outliers(o: dict, ticks: int, n_points: int) -> None:
    print(
        f"\noutlier removal (open3d statistical, 20 neighbours, 2.0 std): 2 noisy views 320x180 -> 2 x "
        f"{n_points} points, {ticks} ticks (medians; share of points off the true surface, both views)"
    )
    rows = [
        (name, f"{o[k + '_ms']:.1f}", f"{100 * o[k + '_off'][0]:.2f}", f"{100 * o[k + '_off'][1]:.2f}")
        for name, k in (("without", "plain"), ("with", "sor"))
    ]
    print_table(rows, ("outlier removal", "ms per tick", "% > 10 mm", "% > 20 mm"))


def in_box_points(frame, T):
    from fp3.perception import backproject, crop_mask, transform_points

    p, _ = backproject(frame.depth, frame.K)
    p = transform_points(T, p)
    return p[crop_mask(p, (-1, -1, -1), (1, 1, 1))]


_RELEASED: dict = {}


def run(obs_list, n_points: int, *, voxel: float = 0.0, stride: int = 1, parallel=None, label: str = ""):
    from fp3.perception import PerceptionConfig, clouds_from_observation
    from fp3.perception.released import released_cloud

    cfg = PerceptionConfig(n_points=n_points, voxel_size=voxel, pixel_stride=stride)
    t_ours, t_rel, cov_ours, cov_rel, n_in = [], [], [], [], []
    # warm-up (imports, caches, worker start) is not timed
    (parallel(obs_list[0]) if parallel is not None else clouds_from_observation(obs_list[0], cfg))
    f0 = next(iter(obs_list[0].frames.values()))
    released_cloud(depth=f0.depth, rgb=f0.rgb, K=f0.K, T_base_cam=np.eye(4), n_points=n_points)
    for i, obs in enumerate(obs_list):
        t = time.perf_counter()
        ours = parallel(obs, seed=i) if parallel is not None else clouds_from_observation(obs, cfg, seed=i)
        t_ours.append(time.perf_counter() - t)
        key = (id(obs), n_points)
        if key not in _RELEASED:  # the baseline is the same for every variant of ours on these frames
            t = time.perf_counter()
            rel = {
                r.value: released_cloud(
                    depth=f.depth, rgb=f.rgb, K=f.K, T_base_cam=obs.T_base_cam[r], n_points=n_points, seed=i
                )
                for r, f in obs.frames.items()
            }
            _RELEASED[key] = (rel, time.perf_counter() - t)
        rel, dt = _RELEASED[key]
        t_rel.append(dt)
        for r, f in obs.frames.items():
            pts = in_box_points(f, obs.T_base_cam[r])
            n_in.append(len(pts))
            cov_ours.append(cKDTree(ours[r.value][:, :3]).query(pts)[0].max())
            cov_rel.append(cKDTree(rel[r.value][:, :3]).query(pts)[0].max())
    return {
        "label": label,
        "ours_ms": float(np.median(t_ours) * 1e3),
        "released_ms": float(np.median(t_rel) * 1e3),
        "cov_ours_mm": float(np.median(cov_ours) * 1e3),
        "cov_rel_mm": float(np.median(cov_rel) * 1e3),
        "cov_ratio": float(np.median(np.array(cov_ours) / np.array(cov_rel))),
        "in_box": int(np.median(n_in)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=12, help="control ticks at 320x180")
    ap.add_argument("--hd-ticks", type=int, default=3, help="control ticks at 1280x720 (0 to skip)")
    ap.add_argument("--n-points", type=int, default=4000)
    ap.add_argument(
        "--outlier-ticks", type=int, default=8, help="noisy ticks for the outlier removal (0: skip)"
    )
    ap.add_argument("--only-outliers", action="store_true", help="only the outlier removal section")
    args = ap.parse_args()

    outliers = outlier_effect(args.outlier_ticks, args.n_points) if args.outlier_ticks > 0 else None
    if args.only_outliers:
        if outliers is None:
            ap.error("--only-outliers needs --outlier-ticks > 0")
        print_outliers(outliers, args.outlier_ticks, args.n_points)
        o = outliers
        print(
            f"headline: outlier removal costs {o['sor_ms'] - o['plain_ms']:.1f} ms per tick "
            f"({o['sor_ms'] / o['plain_ms']:.2f}x) and cuts points > 20 mm off the surface from "
            f"{100 * o['plain_off'][1]:.2f}% to {100 * o['sor_off'][1]:.2f}%"
        )
        return
    results = []
    sd = record_frames(320, 180, args.ticks)
    results.append(run(sd, args.n_points, label="320x180"))
    from fp3.perception import ParallelPerception, PerceptionConfig

    with ParallelPerception(PerceptionConfig(n_points=args.n_points), workers=1) as par:
        results.append(run(sd, args.n_points, parallel=par, label="320x180, ours with views in 2 processes"))
    if args.hd_ticks > 0:
        hd = record_frames(1280, 720, args.hd_ticks)
        results.append(run(hd, args.n_points, label="1280x720"))
        results.append(run(hd, args.n_points, stride=2, label="1280x720, ours with pixel_stride 2"))
        results.append(run(hd, args.n_points, stride=4, label="1280x720, ours with pixel_stride 4"))
    rows = [
        (
            r["label"],
            f"{r['ours_ms']:.1f}",
            f"{r['released_ms']:.1f}",
            f"{r['released_ms'] / r['ours_ms']:.2f}x",
            f"{r['cov_ours_mm']:.2f}",
            f"{r['cov_rel_mm']:.2f}",
            f"{r['cov_ratio']:.3f}",
            str(r["in_box"]),
        )
        for r in results
    ]
    print(
        f"per control tick: 2 views -> 2 x {args.n_points} points (medians; twin frames; same frames for both)"
    )
    print_table(
        rows,
        (
            "frames",
            "ours ms",
            "released ms",
            "speed-up",
            "cov ours mm",
            "cov released mm",
            "cov ratio",
            "in-box pts/view",
        ),
    )
    if outliers is not None:
        print_outliers(outliers, args.outlier_ticks, args.n_points)
    r = results[0]
    print(
        f"headline: 2 views 320x180 -> 2x{args.n_points} points per tick: ours {r['ours_ms']:.1f} ms, released "
        f"{r['released_ms']:.1f} ms ({r['released_ms'] / r['ours_ms']:.2f}x faster), coverage ratio {r['cov_ratio']:.3f} (<= 1 is as good or better)"
    )


if __name__ == "__main__":
    main()
