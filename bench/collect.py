"""Benchmark of a collection tick in the twin: what recording a demo adds to the 15 Hz loop.

Run: python bench/collect.py   (medians over repeated ticks at 320 x 180; the baseline is the bare tick,
observe + agent + step, without the episode writer)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
from _common import print_table  # noqa: E402

from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter  # noqa: E402
from robot.types import RobotState  # noqa: E402
from teleop.browser import BrowserTeleop  # noqa: E402
from teleop.mapping import ControllerMapping  # noqa: E402
from teleop.plan import DEFAULT_TWIN_VARIATIONS, Scene  # noqa: E402
from teleop.session import TwinBackend  # noqa: E402

TICKS = 40


def _median_ms(times: list[float]) -> float:
    return float(np.median(times) * 1000)


def main() -> None:
    rows = []
    # the pure mapping: one controller reading and one command, no twin
    mapping = ControllerMapping()
    T = np.eye(4)
    T[:3, 3] = [0.2, -0.3, -0.4]
    state = RobotState(np.zeros(7), np.zeros(7), np.diag([1.0, -1.0, -1.0, 1.0]), 0.0, 0)
    buttons = {"RG": True, "RJ": False, "A": False, "B": False, "rightTrig": (0.3,)}
    times = []
    for k in range(2000):
        T[0, 3] = 0.2 + 1e-4 * k
        t = time.perf_counter()
        mapping.update({"r": T.copy()}, buttons, k / 50)
        mapping.command(state, k / 50)
        times.append(time.perf_counter() - t)
    mapping_ms = _median_ms(times)
    rows.append(("Quest mapping: update + command", f"{mapping_ms * 1000:.0f} us", "", ""))

    backend = TwinBackend(width=320, height=180)
    scene = Scene("bench", "ball", twin=DEFAULT_TWIN_VARIATIONS[1])
    agent = BrowserTeleop()
    with tempfile.TemporaryDirectory() as root, backend.open_scene(scene, 0) as env:
        backend.prepare_demo(env, scene, 0)
        goal = env.robot.state().T_base_flange.copy()
        goal[:3, 3] += [0.05, 0.05, -0.05]
        agent.set_target(goal)

        cameras = [CameraSpec(c.serial, c.role.value) for c in env.cameras]
        writers = {
            c: RawEpisodeWriter(
                Path(root) / str(c),
                metadata=EpisodeMetadata(current_task="bench"),
                cameras=cameras,
                compression=c,
            )
            for c in ("lzf", None)
        }
        # interleaved per tick, so the load of a shared machine hits every column alike
        loop, write = [], {c: [] for c in writers}
        for k in range(TICKS + 3):
            t = time.perf_counter()
            obs = env.observe("bench")
            action = agent.act(obs)
            env.step(action)
            dt = time.perf_counter() - t
            for c, w in writers.items():
                t = time.perf_counter()
                w.add_step(observation=obs, action=action)
                if k >= 3:
                    write[c].append(time.perf_counter() - t)
            if k >= 3:
                loop.append(dt)
        for w in writers.values():
            w.discard()
    base = _median_ms(loop)
    period = 1000 / 15
    rows.append(
        ("tick: observe + act + step (baseline)", f"{base:.1f} ms", "1.00x", f"{100 * base / period:.0f} %")
    )
    for c, times in write.items():
        ms = _median_ms(times)
        rows.append(
            (
                f"  + add_step (frames {c or 'raw'})",
                f"{ms:.1f} ms",
                f"{(base + ms) / base:.2f}x",
                f"{100 * (base + ms) / period:.0f} %",
            )
        )
    extra = _median_ms(write["lzf"])
    print_table(rows, ("what", "median", "tick vs baseline", "of the 66.7 ms tick"))
    print(
        f"recording a demo adds {extra:.1f} ms per tick ({100 * extra / period:.0f} % of the 15 Hz budget) in the twin at 320x180"
    )


if __name__ == "__main__":
    main()
