"""Benchmark of the Franka driver's per-tick cost on the workstation, against the fake Polymetis servers.

The fake client does what fairo's does per joint update (``torch.jit.script`` of the parameter container and
``torch.jit.save``), so the TorchScript cost is real; the fake server's ``torch.jit.load`` (the NUC's work) is
timed separately and taken out. Each tick runs at 15 Hz in real time: read the state, filter, IK, send.

Rows: ``sync`` is the driver with its command I/O on the control thread (``send_in_thread = false``, the
baseline); ``thread`` is the default, with the command I/O on the sender thread. Columns: the control thread's
time per tick (p50, p99, ms, the fake server's load time excluded), its ratio to the baseline, and for
reference the parts: the TorchScript scripting and saving per update, the IK per tick.

Run: python bench/hardware.py [--ticks 150]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout before any installed copy
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))  # the fakes
import numpy as np  # noqa: E402
from _common import print_table  # noqa: E402

warnings.filterwarnings("ignore", category=FutureWarning)  # torch.jit.script's deprecation notice


def run(mode: str, ticks: int) -> dict[str, float]:
    from fakes import polymetis as fake

    from robot import Action
    from robot.franka import FrankaConfig, FrankaRobot
    from robot.kinematics import default_kinematics

    fake.reset()
    sys.modules["polymetis"] = fake
    server = fake.register(fake.FakeRobotServer())
    fake.register(fake.FakeGripperServer())

    loads: list[float] = []
    scripts: list[float] = []
    real_load, real_script = fake._load_params, fake._script_and_save

    def timed_load(blob: bytes):  # noqa: ANN202 - the server's part, measured to be taken out
        t = time.perf_counter()
        try:
            return real_load(blob)
        finally:
            loads.append(time.perf_counter() - t)

    def timed_script(params):  # noqa: ANN001, ANN202
        t = time.perf_counter()
        try:
            return real_script(params)
        finally:
            scripts.append(time.perf_counter() - t)

    fake._load_params, fake._script_and_save = timed_load, timed_script
    kin = default_kinematics()
    robot = FrankaRobot(FrankaConfig(host="127.0.0.1", send_in_thread=(mode == "thread")), kinematics=kin)
    per_tick: list[float] = []
    ik: list[float] = []
    try:
        with robot:
            period = 1 / 15
            start = robot.state().T_base_flange.copy()
            next_tick = time.perf_counter()
            for k in range(ticks):
                target = start.copy()  # a slow circle, as a policy's small per-tick steps
                target[:3, 3] += 0.04 * np.array([np.cos(k / 15) - 1, np.sin(k / 15), 0.0])
                n_loads = len(loads)
                t0 = time.perf_counter()
                robot.command(Action(T_base_flange=target, gripper_position=0.0))
                t1 = time.perf_counter()
                # In sync mode the fake server's load ran inside command(): it is the NUC's work, not ours.
                server_s = sum(loads[n_loads:]) if mode == "sync" else 0.0
                per_tick.append(t1 - t0 - server_s)
                if robot.last_ik is not None:
                    ik.append(robot.last_ik.iterations)
                next_tick += period
                time.sleep(max(0.0, next_tick - time.perf_counter()))
            robot.wait_sent()
    finally:
        fake._load_params, fake._script_and_save = real_load, real_script
    sent = sum(1 for c in server.commands if c[0] == "update_desired_joint_positions")
    ms = np.array(per_tick[5:]) * 1e3  # the first ticks warm TorchScript's caches
    return {
        "p50": float(np.median(ms)),
        "p99": float(np.percentile(ms, 99)),
        "script_p50": float(np.median(scripts[5:]) * 1e3),
        "ik_iters": float(np.median(ik)),
        "sent": sent,
        "replaced": robot.n_replaced,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=150)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    results = {mode: run(mode, args.ticks) for mode in ("sync", "thread")}
    base = results["sync"]["p99"]
    rows = []
    for mode, r in results.items():
        rows.append(
            (
                mode,
                f"{r['p50']:.2f}",
                f"{r['p99']:.2f}",
                f"{r['p99'] / base:.2f}",
                f"{r['script_p50']:.2f}",
                f"{r['ik_iters']:.0f}",
                f"{r['sent']}",
                f"{r['replaced']}",
            )
        )
    print(
        f"torch {torch.__version__}, {os.cpu_count()} CPUs, {args.ticks} ticks at 15 Hz "
        "(tick 66.7 ms, quarter 16.7 ms)"
    )
    print_table(
        rows,
        (
            "mode",
            "tick p50 ms",
            "tick p99 ms",
            "p99 / sync",
            "script+save p50 ms",
            "IK iters p50",
            "updates sent",
            "replaced",
        ),
    )


if __name__ == "__main__":
    main()
