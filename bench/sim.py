"""Benchmark of the MuJoCo twin: physics rate, render time per camera and resolution, observe() and a tick.

Run: python bench/sim.py   (medians over repeated runs; the baseline is mujoco.Renderer's two-pass RGB + depth)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mujoco  # noqa: E402
from _common import median_ms, print_table  # noqa: E402

from robot import Action  # noqa: E402
from robot.sim import CAMERA_NAMES, SceneConfig, Twin, TwinConfig  # noqa: E402


def two_pass_baseline(twin: Twin, camera: str, width: int, height: int) -> None:
    renderer = twin.world._renderer(width, height)  # noqa: SLF001 - the same GL context, stock API
    renderer.update_scene(twin.data, camera=camera)
    for flag in (
        mujoco.mjtRndFlag.mjRND_SHADOW,
        mujoco.mjtRndFlag.mjRND_REFLECTION,
        mujoco.mjtRndFlag.mjRND_SKYBOX,
    ):
        renderer.scene.flags[flag] = 0
    renderer.render()
    renderer.enable_depth_rendering()
    renderer.render()
    renderer.disable_depth_rendering()


def tick_ms(twin: Twin) -> float:
    with twin.env() as env:
        hold = Action.hold(env.robot.state())
        return median_ms(lambda: (env.observe(), env.step(hold)), repeats=20)


def main() -> None:
    with Twin(TwinConfig(scene=SceneConfig(visual_mesh_cell=None))) as full:
        full_tick = tick_ms(full)
    twin = Twin(TwinConfig())
    rows = []
    with twin:
        n = 2000
        t = time.perf_counter()
        mujoco.mj_step(twin.model, twin.data, nstep=n)
        steps_per_s = n / (time.perf_counter() - t)
        rows.append(
            (
                "physics",
                f"dt={twin.model.opt.timestep * 1000:.1f} ms",
                f"{1000 / steps_per_s:.3f}",
                "",
                f"{steps_per_s:,.0f} steps/s = {steps_per_s * twin.model.opt.timestep:.0f}x real time",
            )
        )
        twin.reset()
        for width, height in [(320, 180), (640, 360), (1280, 720)]:
            for role, cam in CAMERA_NAMES.items():
                ours = median_ms(lambda c=cam, w=width, h=height: twin.world.render(c, w, h), repeats=10)
                base = median_ms(
                    lambda c=cam, w=width, h=height: two_pass_baseline(twin, c, w, h), repeats=10
                )
                rows.append(
                    (
                        f"render RGB-D {role.value}",
                        f"{width}x{height}",
                        f"{ours:.1f}",
                        f"{base:.1f}",
                        f"{base / ours:.2f}x faster than two passes",
                    )
                )
        with twin.env() as env:
            hold = Action.hold(env.robot.state())
            observe = median_ms(env.observe, repeats=20)
            step = median_ms(lambda: env.step(hold), repeats=20)
            tick = median_ms(lambda: (env.observe(), env.step(hold)), repeats=20)
        period_ms = 1000 / twin.config.control_hz
        rows.append(("observe() (2 cameras)", "320x180", f"{observe:.1f}", "", ""))
        rows.append(("step() (safety+IK+physics)", "1/15 s", f"{step:.1f}", "", ""))
        rows.append(
            (
                "tick = observe + step",
                "320x180",
                f"{tick:.1f}",
                f"{period_ms:.1f}",
                f"{period_ms / tick:.2f}x real time",
            )
        )
        rows.append(
            (
                "tick with the full visual meshes",
                "320x180",
                f"{full_tick:.1f}",
                f"{tick:.1f}",
                f"simplified meshes {full_tick / tick:.2f}x faster",
            )
        )
    print_table(rows, ("what", "setting", "median ms", "baseline ms", "ratio"))
    print(
        f"headline: a 15 Hz twin tick with two 320x180 RGB-D cameras takes {tick:.1f} ms, "
        f"{period_ms / tick:.2f}x faster than real time"
    )


if __name__ == "__main__":
    main()
