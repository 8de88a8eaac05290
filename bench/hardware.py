"""Benchmark of the Franka driver's per-tick cost on the workstation, against the fake Polymetis servers.

The fake client does what fairo's does per joint update (``update_current_policy``: ``torch.jit.script`` of a new
parameter container, ``torch.jit.save``, the chunks streamed to ``UpdateController``), so the TorchScript cost is
real; the fake server's ``torch.jit.load`` (the NUC's work) is timed separately and taken out. Each tick runs at
15 Hz in real time: read the state, filter, IK, send.

Rows, in one run: ``sync client`` (command I/O on the control thread, each update scripted by the client) and
``thread client`` (a sender thread, as the driver was before ``script_updates_once``) are the baselines;
``sync once`` and ``thread once`` (the default) script the container once and only save it per update.
Columns: the control thread's time per tick, p50 and p99 (ms; the fake server's load time excluded), its p99 ratio
to ``thread client``; the process's CPU time per tick (all threads, the fake server's loads excluded: the driver's
own work, which the scheduler of a loaded machine does not inflate); the sender thread's time per update (controller check, update, gripper; ms); the client's
scripting per update; the IK per tick.

Run: python bench/hardware.py [--ticks 150] [--rounds 5]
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

warnings.filterwarnings("ignore", category=FutureWarning)  # torch.jit's deprecation notices

MODES = {  # name: (send_in_thread, script_updates_once)
    "sync client": (False, False),
    "thread client": (True, False),
    "sync once": (False, True),
    "thread once": (True, True),
}
BASELINE = "thread client"


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, q)) if values else float("nan")


def run(mode: str, ticks: int) -> dict[str, float]:
    from fakes import polymetis as fake

    from robot import Action
    from robot.franka import FrankaConfig, FrankaRobot
    from robot.kinematics import default_kinematics

    in_thread, once = MODES[mode]
    fake.reset()
    sys.modules["polymetis"] = fake
    server = fake.register(fake.FakeRobotServer())
    fake.register(fake.FakeGripperServer())

    loads: list[float] = []
    scripts: list[float] = []
    real_load, real_script = fake._load_params, fake._script

    load_cpu: list[float] = []

    def timed(fn, into: list[float], cpu_into: list[float] | None = None):  # noqa: ANN001, ANN202
        def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            t, c = time.perf_counter(), time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                into.append(time.perf_counter() - t)
                if cpu_into is not None:
                    cpu_into.append(time.thread_time() - c)

        return wrapper

    fake._load_params, fake._script = timed(real_load, loads, load_cpu), timed(real_script, scripts)
    kin = default_kinematics()
    robot = FrankaRobot(
        FrankaConfig(host="127.0.0.1", send_in_thread=in_thread, script_updates_once=once), kinematics=kin
    )
    per_tick: list[float] = []
    cpu_tick: list[float] = []
    sender: list[float] = []
    ik: list[float] = []
    real_send_now, real_inverse = robot._send_now, kin.inverse

    def send_now(q, gripper):  # noqa: ANN001, ANN202 - the command I/O of one tick, less the server's load
        n, t = len(loads), time.perf_counter()
        try:
            return real_send_now(q, gripper)
        finally:
            sender.append(time.perf_counter() - t - sum(loads[n:]))

    robot._send_now = send_now  # type: ignore[method-assign]
    kin.inverse = timed(real_inverse, ik)  # type: ignore[method-assign]
    try:
        with robot:
            period = 1 / 15
            start = robot.state().T_base_flange.copy()
            next_tick = time.perf_counter()
            cpu0, n_load_cpu = time.process_time(), 0
            for k in range(ticks):
                target = start.copy()  # a slow circle, as a policy's small per-tick steps
                target[:3, 3] += 0.04 * np.array([np.cos(k / 15) - 1, np.sin(k / 15), 0.0])
                n_loads = len(loads)
                t0 = time.perf_counter()
                robot.command(Action(T_base_flange=target, gripper_position=0.0))
                t1 = time.perf_counter()
                # In sync mode the fake server's load ran inside command(): it is the NUC's work, not ours.
                server_s = sum(loads[n_loads:]) if not in_thread else 0.0
                per_tick.append(t1 - t0 - server_s)
                next_tick += period
                time.sleep(max(0.0, next_tick - time.perf_counter()))
                # The process's CPU time over the whole tick (control thread, sender, SDK workers), less the
                # fake server's loads: the driver's own work, whatever the scheduler did to its wall time.
                cpu1 = time.process_time()
                cpu_tick.append(cpu1 - cpu0 - sum(load_cpu[n_load_cpu:]))
                cpu0, n_load_cpu = cpu1, len(load_cpu)
            robot.wait_sent()
    finally:
        fake._load_params, fake._script = real_load, real_script
        del kin.inverse
    warm = 5  # the first ticks of a connection warm TorchScript's caches
    return {
        "tick": per_tick[warm:],
        "cpu": cpu_tick[warm:],
        "sender": sender[warm:],
        "script": scripts[warm:],
        "ik": ik[warm:],
        "sent": sum(1 for c in server.commands if c[0] == "update_desired_joint_positions"),
        "replaced": robot.n_replaced,
    }


def _summary(blocks: list[dict]) -> dict[str, float]:
    joined = {key: [v for b in blocks for v in b[key]] for key in ("tick", "cpu", "sender", "script", "ik")}
    out = {f"{key}_p{q}": _p(values, q) for key, values in joined.items() for q in (50, 99)}
    out["sent"] = sum(b["sent"] for b in blocks)
    out["replaced"] = sum(b["replaced"] for b in blocks)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=150, help="ticks per mode")
    parser.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="the modes take turns in this many blocks, so that a change of the "
        "machine's load falls on every mode alike",
    )
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    load_before = os.getloadavg()
    blocks: dict[str, list[dict]] = {mode: [] for mode in MODES}
    per_block = max(args.ticks // args.rounds, 10)
    for _ in range(args.rounds):
        for mode in MODES:
            blocks[mode].append(run(mode, per_block + 5))
    results = {mode: _summary(b) for mode, b in blocks.items()}
    base = results[BASELINE]["tick_p99"]
    rows = []
    for mode, r in results.items():
        script = "-" if np.isnan(r["script_p50"]) else f"{r['script_p50']:.2f}"
        rows.append(
            (
                mode,
                f"{r['tick_p50']:.2f}",
                f"{r['tick_p99']:.2f}",
                f"{r['tick_p99'] / base:.2f}",
                f"{r['cpu_p50']:.2f} / {r['cpu_p99']:.2f}",
                f"{r['sender_p50']:.2f} / {r['sender_p99']:.2f}",
                script,
                f"{r['ik_p50']:.2f} / {r['ik_p99']:.2f}",
                f"{r['sent']}",
                f"{r['replaced']}",
            )
        )
    print(
        f"torch {torch.__version__}, {os.cpu_count()} CPUs, {per_block * args.rounds} ticks per mode at 15 Hz "
        f"(tick 66.7 ms) in {args.rounds} rounds; load "
        f"average {load_before[0]:.2f} before, {os.getloadavg()[0]:.2f} after"
    )
    print_table(
        rows,
        (
            "mode",
            "tick p50 ms",
            "tick p99 ms",
            f"p99 / {BASELINE}",
            "CPU per tick p50 / p99 ms",
            "I/O per update p50 / p99 ms",
            "client script p50 ms",
            "IK p50 / p99 ms",
            "updates sent",
            "replaced",
        ),
    )


if __name__ == "__main__":
    main()
