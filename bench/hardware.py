"""Benchmark of the hardware drivers' per-tick cost on the workstation: the Franka driver against the fake
Polymetis servers, then the 15 Hz loop with both ZEDs capturing at 60 fps through the fake pyzed.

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

The camera table: the 15 Hz loop (read the state, read both cameras, send the target; the Franka driver's default,
``thread once``) with two ZEDs at HD720 and 60 fps. The fake pyzed's grab holds the GIL for the frame period and
the depth computation, as pyzed before 5.0.2 does (``sl.pyx`` has no ``with nogil`` before 5.0.2), and releases
it from 5.0.2. Rows: ``no cameras`` (the baseline), ``4.0.8 threads`` (both cameras grabbed by threads of the
loop's process: what the driver did before issue 26), ``4.0.8 processes`` (the default for pyzed 4.x: each camera
grabbed in a child process, frames through shared memory; once more with frames retrieved at 640x360, which
the processes then copy out a quarter of) and ``5.4.0 threads`` (the default from 5.0.2).
Columns: the tick (state + both reads + command) p50 / p99 and the p99's ratio to the baseline; the two reads
per tick; each camera's achieved frame rate; the age of the frames read (exposure to read, p50). The fake
devices are ``copy_to_child``: a capture process grabs its own copy, with no call per grab to the fake's hub in
the loop's process (a cost the real SDK does not have). The fake's retrieve copies each frame into the SDK's
buffers as the SDK's GPU-to-host copy does; the driver's conversion (BGRA to RGB, depth clean-up) is real.
``--burn N`` runs N CPU-bound processes beside it (a loaded machine); the last line is the headline.

Run: python bench/hardware.py [--ticks 150] [--rounds 5] [--only franka|cameras] [--burn N]
"""

from __future__ import annotations

import argparse
import contextlib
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


CAMERA_MODES = {  # name: (the fake pyzed's version, ZedConfig.capture, retrieve_size), None: no cameras
    "no cameras": None,
    "4.0.8 threads": ("4.0.8", "thread", None),
    "4.0.8 processes (default)": ("4.0.8", "auto", None),
    "4.0.8 processes, 640x360": ("4.0.8", "auto", (640, 360)),
    "5.4.0 threads (default)": ("5.4.0", "auto", None),
}
CAMERA_BASELINE = "no cameras"


def run_cameras(mode: str, ticks: int) -> dict:
    """The 15 Hz loop for ``ticks`` ticks: state, both cameras' newest frames, the target."""
    from fakes import polymetis as fake
    from fakes import pyzed as fake_pyzed
    from fakes.pyzed import sl as fake_sl

    from robot import Action, CameraRole
    from robot.franka import FrankaConfig, FrankaRobot
    from robot.zed import ZedCamera, ZedConfig

    fake.reset()
    sys.modules["polymetis"] = fake
    fake.register(fake.FakeRobotServer())
    fake.register(fake.FakeGripperServer())
    fake_sl.reset()
    sys.modules["pyzed"], sys.modules["pyzed.sl"] = fake_pyzed, fake_sl
    spec = CAMERA_MODES[mode]
    cameras = []
    if spec is not None:
        fake_sl.SDK_VERSION, capture, retrieve = spec
        config = ZedConfig(
            resolution="HD720", fps=60, capture=capture, retrieve_size=retrieve, open_timeout_s=30.0
        )
        for serial, role in ((60000001, CameraRole.THIRD_PERSON), (60000002, CameraRole.WRIST)):
            fake_sl.add_device(serial, copy_to_child=True)
            cameras.append(ZedCamera(str(serial), role, config))
    robot = FrankaRobot(FrankaConfig(host="127.0.0.1"))
    tick, reads, ages = [], [], []
    with contextlib.ExitStack() as stack:
        stack.enter_context(robot)
        for cam in cameras:
            stack.enter_context(cam)
        period = 1 / 15
        start = robot.state().T_base_flange.copy()
        counts0 = [cam.frames_captured for cam in cameras]
        t_start = time.perf_counter()
        next_tick = t_start
        for k in range(ticks):
            target = start.copy()
            target[:3, 3] += 0.04 * np.array([np.cos(k / 15) - 1, np.sin(k / 15), 0.0])
            t0 = time.perf_counter()
            robot.state()
            t1 = time.perf_counter()
            frames = [cam.read() for cam in cameras]
            t2 = time.perf_counter()
            robot.command(Action(T_base_flange=target, gripper_position=0.0))
            t3 = time.perf_counter()
            tick.append(t3 - t0)
            reads.append(t2 - t1)
            ages += [f.age_ns / 1e9 for f in frames]
            next_tick += period
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        elapsed = time.perf_counter() - t_start
        fps = [(cam.frames_captured - n0) / elapsed for cam, n0 in zip(cameras, counts0)]
        robot.wait_sent()
    fake_sl.reset()
    warm = 5
    return {"tick": tick[warm:], "read": reads[warm:], "age": ages[2 * warm :], "fps": fps}


def _camera_summary(blocks: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key in ("tick", "read", "age"):
        values = [v for b in blocks for v in b[key]]
        for q in (50, 99):
            out[f"{key}_p{q}"] = _p(values, q)
    fps = [f for b in blocks for f in b["fps"]]
    out["fps"] = float(np.mean(fps)) if fps else float("nan")
    return out


def _burn() -> None:
    while True:
        pass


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
    parser.add_argument("--only", choices=("franka", "cameras"), default=None, help="run one table only")
    parser.add_argument("--burn", type=int, default=0, help="CPU-bound processes to run beside the benchmark")
    args = parser.parse_args()
    import multiprocessing

    import torch

    torch.set_num_threads(1)
    burners = [
        multiprocessing.get_context("spawn").Process(target=_burn, daemon=True) for _ in range(args.burn)
    ]
    for b in burners:
        b.start()
    try:
        load_before = os.getloadavg()
        per_block = max(args.ticks // args.rounds, 10)
        headline = ""
        if args.only in (None, "franka"):
            franka_table(args, per_block, load_before, torch.__version__)
        if args.only in (None, "cameras"):
            headline = camera_table(args, per_block)
    finally:
        for b in burners:
            b.terminate()
    if headline:
        print(headline)


def franka_table(args: argparse.Namespace, per_block: int, load_before: tuple, torch_version: str) -> None:
    blocks: dict[str, list[dict]] = {mode: [] for mode in MODES}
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
        f"torch {torch_version}, {os.cpu_count()} CPUs, {per_block * args.rounds} ticks per mode at 15 Hz "
        f"(tick 66.7 ms) in {args.rounds} rounds; {args.burn} CPU burners; load "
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
    print()


def camera_table(args: argparse.Namespace, per_block: int) -> str:
    """The 15 Hz loop with two ZEDs at 60 fps; returns the headline."""
    load_before = os.getloadavg()
    blocks: dict[str, list[dict]] = {mode: [] for mode in CAMERA_MODES}
    for _ in range(args.rounds):
        for mode in CAMERA_MODES:
            blocks[mode].append(run_cameras(mode, per_block + 5))
    results = {mode: _camera_summary(b) for mode, b in blocks.items()}
    base = results[CAMERA_BASELINE]
    rows = []
    for mode, r in results.items():
        cams = CAMERA_MODES[mode] is not None
        rows.append(
            (
                mode,
                f"{r['tick_p50']:.2f}",
                f"{r['tick_p99']:.2f}",
                f"{r['tick_p50'] / base['tick_p50']:.2f} / {r['tick_p99'] / base['tick_p99']:.2f}",
                f"{r['read_p50']:.2f} / {r['read_p99']:.2f}" if cams else "-",
                f"{r['fps']:.1f}" if cams else "-",
                f"{r['age_p50']:.0f}" if cams else "-",
            )
        )
    print(
        f"15 Hz loop (state, 2 camera reads, command) with two fake ZEDs at HD720 / 60 fps, "
        f"{per_block * args.rounds} ticks per mode in {args.rounds} rounds; {os.cpu_count()} CPUs, {args.burn} CPU "
        f"burners; load average {load_before[0]:.2f} before, {os.getloadavg()[0]:.2f} after"
    )
    print_table(
        rows,
        (
            "pyzed, capture",
            "tick p50 ms",
            "tick p99 ms",
            f"p50 / p99 vs {CAMERA_BASELINE}",
            "2 reads p50 / p99 ms",
            "fps per camera",
            "frame age p50 ms",
        ),
    )
    d, t, b = results["4.0.8 processes (default)"], results["4.0.8 threads"], base
    q = results["4.0.8 processes, 640x360"]
    return (
        f"headline: 15 Hz loop, two ZEDs at 60 fps through pyzed 4.0.8's GIL-holding grab: tick p99 "
        f"{d['tick_p99']:.1f} ms with the default (capture processes; {q['tick_p99']:.1f} ms retrieving 640x360), "
        f"{t['tick_p99']:.1f} ms with capture threads, {b['tick_p99']:.1f} ms without cameras (p50 "
        f"{d['tick_p50']:.1f} / {q['tick_p50']:.1f} / {t['tick_p50']:.1f} / {b['tick_p50']:.1f} ms)"
    )


if __name__ == "__main__":
    main()
