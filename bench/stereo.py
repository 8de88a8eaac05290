"""Depth from a rectified stereo pair (OpenCV semi-global matching), against the twin's true depth.

The twin renders a rectified pair for each camera: the left eye is the twin's camera, the right eye the same
camera moved by the baseline along its x axis (ZED 2: 120 mm, third person; ZED mini: 63 mm, wrist). Table and
floor get a seeded multi-scale noise texture (a bare MuJoCo colour has no texture to match; real tables do).
The pair goes side by side through an ``mp4v`` MP4, as DROID's ``<serial>-stereo.mp4``, and is read back by
the converter's own reader (``fp3.data.frames.StereoMp4Source``); the raw renders are matched too, to show
what the video compression costs.

Reported per camera, over pixels whose true point lies in the released 1 m crop box:
- depth error |Z_stereo - Z_true| (mm): median and 90th percentile, all depths and within 0.8-1.2 m ("at 1 m");
- cloud error: distance (mm) from each stereo point in the box to the nearest true point (the true cloud from
  the same view), median and 90th percentile;
- coverage: the share of true in-box pixels that got a stereo depth;
- time per pair (median).

Run: python bench/stereo.py [--width 1280 --height 720] [--poses 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
from _common import print_table

BASELINES = {"third_person": 0.120, "wrist": 0.063}  # ZED 2, ZED mini (Stereolabs' data sheets)


def noise_texture(size: int, seed: int) -> np.ndarray:
    """(size, size, 3) uint8: sums of smoothed noise at several scales, like wood grain or a printed cloth."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size), np.float32)
    for k, cell in enumerate((2, 4, 8, 16, 32)):
        n = size // cell
        layer = cv2.resize(rng.random((n, n), dtype=np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        acc += layer / (k + 1)
    acc = (acc - acc.min()) / (np.ptp(acc) + 1e-9)
    base = np.array([150, 115, 85], np.float32)
    img = base[None, None, :] * (0.45 + 0.9 * acc[..., None])
    return np.clip(img, 0, 255).astype(np.uint8)


def edit_spec(spec, *, width: int, height: int) -> None:  # noqa: ANN001 - mujoco.MjSpec
    import mujoco
    from scipy.spatial.transform import Rotation

    from robot.sim.scene import THIRD_PERSON_CAMERA, WRIST_CAMERA

    for i, geom in enumerate(("table", "floor")):
        tex = spec.add_texture(
            name=f"{geom}_noise", type=mujoco.mjtTexture.mjTEXTURE_2D, width=512, height=512, nchannel=3
        )
        tex.data = noise_texture(512, seed=11 + i).tobytes()
        mat = spec.add_material(name=f"{geom}_noise")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{geom}_noise"
        mat.texrepeat = [2, 2] if geom == "table" else [8, 8]
        g = spec.geom(geom)
        g.material = f"{geom}_noise"
        g.rgba = [1, 1, 1, 1]
    # the right eye: the same camera, moved by the baseline along its own x axis (MuJoCo's camera x is the
    # image's right, as OpenCV's)
    for cam_name, role in ((THIRD_PERSON_CAMERA, "third_person"), (WRIST_CAMERA, "wrist")):
        cam = spec.camera(cam_name)
        w, x, y, z = cam.quat
        R = Rotation.from_quat([x, y, z, w]).as_matrix()
        parent = cam.parent
        right = parent.add_camera(
            name=f"{cam_name}_right",
            pos=(np.asarray(cam.pos) + R[:, 0] * BASELINES[role]).tolist(),
            quat=list(cam.quat),
            fovy=cam.fovy,
        )
        del right
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, width)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, height)


def true_points(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H*W, 3) base-frame points of a depth image (NaN rows where invalid) and the in-box mask."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = depth.reshape(-1).astype(np.float64)
    x = (u.reshape(-1) - K[0, 2]) / K[0, 0] * z
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1] * z
    p = np.c_[x, y, z] @ T[:3, :3].T + T[:3, 3]
    inbox = np.all(np.abs(p) <= 1.0, axis=1) & np.isfinite(z)
    return p, inbox


def measure(stereo: np.ndarray, truth: np.ndarray, K: np.ndarray, T: np.ndarray) -> dict[str, np.ndarray]:
    from scipy.spatial import cKDTree

    pt, inbox_t = true_points(truth, K, T)
    ps, inbox_s = true_points(stereo, K, T)
    zt, zs = truth.reshape(-1), stereo.reshape(-1)
    both = inbox_t & np.isfinite(zs)
    dz = np.abs(zs[both] - zt[both]) * 1000
    near1m = both & (zt > 0.8) & (zt < 1.2)
    dz1 = np.abs(zs[near1m] - zt[near1m]) * 1000
    tree = cKDTree(pt[inbox_t])
    dc = tree.query(ps[inbox_s], k=1)[0] * 1000 if inbox_s.any() else np.array([])
    return {"dz": dz, "dz1m": dz1, "cloud": dc, "coverage": np.array([both.sum() / max(1, inbox_t.sum())])}


def pct(a: np.ndarray, q: float) -> str:
    return f"{np.percentile(a, q):.1f}" if a.size else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--poses", type=int, default=3, help="arm poses (the wrist view changes with them)")
    ap.add_argument("--block-size", type=int, default=None)
    ap.add_argument("--mode", default=None)
    args = ap.parse_args()

    from fp3.data.frames import StereoConfig, VideoReader, stereo_depth, write_video
    from robot import Action, CameraRole
    from robot.sim import Twin, TwinConfig
    from robot.sim.scene import THIRD_PERSON_CAMERA, WRIST_CAMERA

    kw = {}
    if args.block_size:
        kw["block_size"] = args.block_size
    if args.mode:
        kw["mode"] = args.mode
    config = StereoConfig(**kw)
    w, h = args.width, args.height
    twin = Twin(TwinConfig(width=w, height=h), edit_spec=lambda s: edit_spec(s, width=w, height=h))
    world = twin.world
    names = {"third_person": THIRD_PERSON_CAMERA, "wrist": WRIST_CAMERA}
    roles = {"third_person": CameraRole.THIRD_PERSON, "wrist": CameraRole.WRIST}
    acc: dict[tuple[str, str], dict[str, list]] = {}
    times: dict[str, list[float]] = {r: [] for r in names}
    tmp = Path(tempfile.mkdtemp(prefix="fp3_bench_stereo_"))
    with twin.env() as env:
        obs = env.observe()
        T0 = obs.robot.T_base_flange.copy()
        for k in range(args.poses):
            T = T0.copy()
            T[:3, 3] += [0.04 * k, -0.05 * k, -0.06 * k]
            for _ in range(8):
                env.step(Action(T_base_flange=T, gripper_position=0.0))
            for role, cam in names.items():
                left, truth = world.render(cam, w, h)
                right, _ = world.render(f"{cam}_right", w, h)
                truth = truth.copy()
                truth[(truth < 0.1) | (truth > 0.99 * world.far_plane())] = np.nan
                K = world.intrinsics(cam, w, h)
                T_cam = twin.true_T_base_cam(roles[role])
                # the measured rig: right eye offset in the left's frame, as _left/_right extrinsics give it
                T_r = world.T_base_cam(f"{cam}_right")
                baseline = float((np.linalg.inv(T_cam) @ T_r)[0, 3])
                t0 = time.perf_counter()
                raw = stereo_depth(left, right, K=K, baseline=baseline, config=config)
                times[role].append(time.perf_counter() - t0)
                mp4 = tmp / f"{role}-{k}-stereo.mp4"
                write_video(mp4, [np.concatenate([left, right], axis=1)])
                sbs = VideoReader(mp4).read(0)
                dec = stereo_depth(sbs[:, :w], sbs[:, w:], K=K, baseline=baseline, config=config)
                for kind, d in (("raw render", raw), ("through mp4v", dec)):
                    m = measure(d, truth, K, T_cam)
                    slot = acc.setdefault((role, kind), {})
                    for key, v in m.items():
                        slot.setdefault(key, []).append(v)
    twin.close()
    rows = []
    headline = {}
    for (role, kind), slot in acc.items():
        dz, dz1, cl = (np.concatenate(slot[k]) for k in ("dz", "dz1m", "cloud"))
        cov = float(np.mean(np.concatenate(slot["coverage"])))
        rows.append(
            (
                f"{role} ({BASELINES[role] * 1000:.0f} mm)",
                kind,
                pct(dz, 50),
                pct(dz, 90),
                pct(dz1, 50),
                pct(dz1, 90),
                pct(cl, 50),
                pct(cl, 90),
                f"{cov:.2f}",
                f"{np.median(times[role]) * 1000:.0f}",
            )
        )
        headline[(role, kind)] = (np.percentile(cl, 50), np.percentile(cl, 90), pct(dz1, 50), pct(dz1, 90))
    print(f"stereo depth at {w}x{h}, {args.poses} arm poses, OpenCV SGBM {config}")
    print_table(
        rows,
        (
            "camera (baseline)",
            "images",
            "dZ med",
            "dZ p90",
            "dZ@1m med",
            "dZ@1m p90",
            "cloud med",
            "cloud p90",
            "coverage",
            "ms/pair",
        ),
    )
    print("(errors in mm over pixels whose true point is in the 1 m box; @1m: true depth 0.8-1.2 m)")
    c50, c90, d50, d90 = headline[("third_person", "through mp4v")]
    print(
        f"headline: ZED 2 baseline, {w}x{h} through mp4v: cloud error median {c50:.1f} mm, p90 {c90:.1f} mm; "
        f"depth error at 1 m median {d50} mm, p90 {d90} mm"
    )


if __name__ == "__main__":
    main()
