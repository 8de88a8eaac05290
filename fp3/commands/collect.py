"""fp3 collect: record teleoperated demonstrations across the scenes of a collection plan (FP3: 8 x 10).

The session walks the plan (``--plan plan.toml``, see examples/plan.example.toml): for each scene it says what
to set up, then per demo resets the robot to home, records at 15 Hz (RGB-D of both cameras, robot state, the
commanded absolute flange targets, timestamps, intrinsics and extrinsics, scene and object ids, instruction,
operator) until the operator ends it as success or failure, and lets the operator keep or discard it.
Episodes go to ``<root>/success`` and ``<root>/failure`` in DROID's layout; an interrupted session resumes
from what is on disk. Ctrl-C never loses a saved episode. Keys, buttons and the Quest set-up: docs/collect.md.

Examples::

    fp3 collect --robot sim --teleop scripted --plan examples/plan.example.toml --root data/raw
    fp3 collect --robot sim --teleop oculus --plan plan.toml --operator "Ada Lovelace"
    fp3 collect --robot sim --teleop browser --plan plan.toml      # no headset: the viewer's gizmo (URL printed)
    fp3 collect --robot franka --site site.toml --teleop oculus --plan plan.toml --operator "Ada Lovelace"
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal


@dataclasses.dataclass(frozen=True)
class Config:
    plan: str
    """collection plan (TOML): task, instruction, scenes, demos per scene (examples/plan.example.toml)"""
    robot: Literal["sim", "franka"] = "sim"
    """sim (the MuJoCo twin, one variation per scene) or franka (the site config's robot and cameras)"""
    teleop: Literal["oculus", "browser", "scripted"] = "oculus"
    """oculus (Quest 2 through oculus_reader), browser (the viewer's gizmo) or scripted (a twin pick, no operator)"""
    root: str = "data/raw"
    """data folder: episodes go to ROOT/success and ROOT/failure; a session resumes from what is there"""
    operator: str = ""
    """the operator's name (DROID's `user`); default: the login name"""
    site: str | None = None
    """site config (TOML) with the robot host and cameras, for --robot franka"""
    yes: bool = False
    """answer every prompt with its default (start, keep): no keyboard needed"""
    realtime: bool | None = None
    """pace the twin to wall time (default: on for a human operator, off for scripted)"""
    width: int = 320
    """twin render width (FP3: 320)"""
    height: int = 180
    """twin render height (FP3: 180)"""
    seed: int = 0
    """seeds the twin's per-demo object placements"""
    droid_rig: bool = False
    """sim: DROID's rig, with a second exterior ZED 2 rendered and recorded (camera exterior_2), so that the
    episodes pass DROID's own parse_trajectory (its schema needs two exterior cameras); the policy still sees
    two cameras"""
    oculus_ip: str | None = None
    """the Quest's IP for adb over Wi-Fi (default: USB)"""
    left_controller: bool = False
    """teleoperate with the left controller (grip LG, trigger, X success, Y failure)"""
    scripted_speed: float = 1.0
    """speed of the scripted pick (2 = twice as fast)"""
    max_attempts_per_scene: int | None = None
    """stop a scene after this many attempts (default: unlimited; scripted: 3 x demos_per_scene)"""
    viewer: bool = False
    """show the session in the live browser viewer (always on for --teleop browser)"""
    viewer_port: int = 8080
    """the viewer's port (viser takes the next free one if it is taken; the printed URL is the real one)"""
    viewer_host: str = "127.0.0.1"
    """the viewer's interface; 0.0.0.0 exposes it (and its robot controls) to the network, with a warning"""
    progress: bool = True
    """after each demo, a status line on stderr (demos kept, ETA) on a terminal; a summary at the end"""


def main(config: Config) -> int:
    import getpass
    import logging
    import signal
    import sys
    import threading
    from pathlib import Path

    from robot.errors import RobotError
    from teleop.plan import PlanError, load_plan
    from teleop.session import AutoUI, CollectionSession, ConsoleUI, SessionConfig, TwinBackend

    try:
        plan = load_plan(config.plan)
    except PlanError as e:
        print(f"fp3 collect: {e}", file=sys.stderr)
        return 2
    # before the twin or the robot starts: a speed that cannot move, a root that cannot hold an episode
    import math

    from robot.paths import check_output_dir

    if not (math.isfinite(config.scripted_speed) and config.scripted_speed > 0):
        print(
            f"fp3 collect: --scripted-speed must be > 0 (2 = twice as fast), got {config.scripted_speed}",
            file=sys.stderr,
        )
        return 2
    if config.max_attempts_per_scene is not None and config.max_attempts_per_scene < 1:
        print(
            f"fp3 collect: --max-attempts-per-scene must be >= 1, got {config.max_attempts_per_scene}",
            file=sys.stderr,
        )
        return 2
    check_output_dir(config.root, option="--root")
    if config.teleop == "scripted" and config.robot != "sim":
        print(
            "fp3 collect: --teleop scripted picks the twin's object from ground truth; use it with --robot sim",
            file=sys.stderr,
        )
        return 2
    operator = config.operator or getpass.getuser()
    # every clip is recorded per step (action/safety_clipped); one log line per tick would bury the prompts
    logging.getLogger("robot.safety").setLevel(logging.WARNING)

    # Ctrl-C and SIGTERM while a demo records only raise a flag, checked after each tick: an exception raised
    # inside a GL or HDF5 call would come out as some other error. Outside recording (prompts, set-up), or on
    # a second Ctrl-C, they interrupt at once. Either way the demo in progress stays recoverable in .incomplete.
    stop_requested = threading.Event()
    session_ref: list = []

    def _interrupt(signum, frame):
        recording = bool(session_ref) and session_ref[0].recording
        if recording and not stop_requested.is_set():
            stop_requested.set()
            return
        raise KeyboardInterrupt

    previous = {s: signal.signal(s, _interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    stack = []
    try:
        task_pair = None
        if config.robot == "sim":
            realtime = config.realtime if config.realtime is not None else config.teleop != "scripted"
            if config.teleop == "scripted":
                # the twin's tasks (clean_table, stand_up_cup) have their own scenes and expert
                from teleop.experts import task_backend_and_expert

                task_pair = task_backend_and_expert(
                    plan,
                    width=config.width,
                    height=config.height,
                    seed=config.seed,
                    realtime=realtime,
                    speed=config.scripted_speed,
                    droid_rig=config.droid_rig,
                )
            if task_pair is not None:
                backend = task_pair[0]
            else:
                backend = TwinBackend(
                    width=config.width,
                    height=config.height,
                    seed=config.seed,
                    realtime=realtime,
                    droid_rig=config.droid_rig,
                )
        else:
            backend = _franka_backend(config)
            if backend is None:
                return 3
            stack.append(backend.env.disconnect)
        agent, closer = (task_pair[1], None) if task_pair is not None else _make_agent(config, backend)
        if agent is None:
            return 3
        if closer is not None:
            stack.append(closer)
        on_tick = None
        if config.viewer or config.teleop == "browser":
            viewer = _start_viewer(config, agent, backend, plan.instruction)
            if viewer is None:
                return 3
            stack.append(viewer.close)
            on_tick = _viewer_tick(viewer)
        scripted = config.teleop == "scripted"
        ui = AutoUI(stdout=sys.stdout) if (config.yes or scripted) else ConsoleUI()
        max_attempts = config.max_attempts_per_scene
        if max_attempts is None:
            max_attempts = 3 * plan.demos_per_scene if scripted else 0
        session = CollectionSession(
            plan,
            backend=backend,
            agent=agent,
            ui=ui,
            config=SessionConfig(
                root=Path(config.root),
                operator=operator,
                teleop=config.teleop,
                max_attempts_per_scene=max_attempts,
                progress=config.progress,
            ),
            on_tick=on_tick,
            should_stop=stop_requested.is_set,
        )
        session_ref.append(session)
        print(
            f"[collect] {plan.task}: {plan.instruction!r}; {len(plan.scenes)} scenes x {plan.demos_per_scene} demos "
            f"into {config.root} ({config.robot}, {config.teleop}, operator {operator})",
            flush=True,
        )
        try:
            results = session.run()
        except KeyboardInterrupt:
            signal.signal(
                signal.SIGINT, signal.SIG_DFL
            )  # a further Ctrl-C while reporting just ends the process
            session.refresh_progress()
            print(
                "\n[collect] interrupted: every saved episode is intact; the demo in progress (if any) stays in "
                f"{Path(config.root) / '.incomplete'} and is recovered as a failure on the next run.",
                flush=True,
            )
            print(session.progress_table(), flush=True)
            return 130
        kept = [r for r in results if not r.discarded]
        print(
            f"[collect] this session: {len(kept)} saved ({sum(r.success for r in kept)} successes), "
            f"{len(results) - len(kept)} discarded",
            flush=True,
        )
        complete = all(p.done for p in session.progress.values())
        print(
            f"[collect] plan {'complete' if complete else 'not complete yet: run the same command to resume'}"
        )
        return 0
    except RobotError as e:
        print(f"fp3 collect: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\n[collect] interrupted before recording started; nothing was written", flush=True)
        return 130
    finally:
        for close in reversed(stack):
            try:
                close()
            except Exception as e:  # noqa: BLE001 - do not hide the real outcome
                print(f"[collect] while closing: {e}", file=sys.stderr)
        for s, handler in previous.items():
            signal.signal(s, handler)


def _make_agent(config: Config, backend):
    from teleop.mapping import MappingConfig

    if config.teleop == "scripted":
        from teleop.session import ScriptedPick

        return ScriptedPick(backend, speed=config.scripted_speed), None
    mapping = MappingConfig(right_controller=not config.left_controller)
    if config.teleop == "oculus":
        from teleop.oculus import OculusAgent, OculusConfig

        agent = OculusAgent(OculusConfig(mapping=mapping, ip_address=config.oculus_ip)).start()
        return agent, agent.close
    from teleop.browser import BrowserTeleop

    return BrowserTeleop(mapping), None


def _start_viewer(config: Config, agent: Any, backend: Any, instruction: str) -> Any:
    """The live viewer; with --teleop browser, with the teleop widgets wired to the agent."""
    import sys

    from teleop.browser import BrowserTeleop

    try:
        from viewer.server import LiveViewer, ViewerConfig
    except ImportError as e:
        print(f"fp3 collect: the live viewer is not available ({e})", file=sys.stderr)
        return None

    def on_command(command: Any) -> None:  # in viser's thread; only E-STOP is shown in collection
        if command.kind != "estop":
            return
        env = getattr(backend, "env", None)
        if env is not None:
            # latched at once: every later command is refused (the arm holds) and homing fails, so the
            # session ends at the next demo with the reason; only a restart releases it (as in fp3 run)
            env.robot.safety.latch_stop("emergency stop pressed in the viewer")
        if isinstance(agent, BrowserTeleop):
            agent.end_episode(False)
        print(
            "[collect] EMERGENCY STOP pressed in the viewer: commands are refused until restart", flush=True
        )

    viewer = LiveViewer(
        ViewerConfig(host=config.viewer_host, port=config.viewer_port, instruction=instruction),
        on_command=on_command,
    )
    if isinstance(agent, BrowserTeleop):
        viewer.attach_teleop(agent)
    viewer.start()
    if isinstance(agent, BrowserTeleop):
        print(
            "[collect] browser teleop: open the viewer, drag the gizmo to move the gripper, the slider to "
            "close it; end each demo with Success, Failure or Discard",
            flush=True,
        )
    return viewer


def _viewer_tick(viewer):
    """Publish each tick to the viewer (never blocks): the observation, the demo's tick, the control rate, and
    what the operator should know (the agent's hint, or what the safety layer did to the command)."""
    import collections
    import time

    from viewer.server import ViewerFrame, ViewerStatus

    state = {"tick": 0, "resets": None}
    stamps: collections.deque[int] = collections.deque(maxlen=30)

    def on_tick(obs, action, report, agent):
        resets = getattr(agent, "resets", None)
        if resets != state["resets"]:  # a new demo (browser teleop counts its resets)
            state["resets"], state["tick"] = resets, 0
            stamps.clear()
        state["tick"] += 1
        stamps.append(time.monotonic_ns())  # the achieved wall-clock rate
        hz = (
            (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)
            if len(stamps) > 1 and stamps[-1] > stamps[0]
            else 0.0
        )
        message = getattr(agent, "status_message", "")
        if report.refused:
            message = f"safety: command refused ({report.refused}); holding"
        elif report.clipped and not message:
            message = f"safety: target clipped ({', '.join(report.clipped)})"
        viewer.publish(
            ViewerFrame(
                observation=obs,
                status=ViewerStatus(state="recording", control_hz=hz, tick=state["tick"], message=message),
            )
        )

    return on_tick


def _franka_backend(config: Config):
    import sys

    from robot.env import RobotEnv
    from teleop.session import EnvBackend

    if not config.site:
        print(
            "fp3 collect --robot franka needs --site site.toml (the robot host and the cameras)",
            file=sys.stderr,
        )
        return None
    from robot.site_config import load_site_config

    site = load_site_config(config.site)
    if site.calibration_file is None:
        print(
            f"fp3 collect: {config.site} names no calibration file; run `fp3 calibrate` first",
            file=sys.stderr,
        )
        return None
    try:
        from calibration.store import CalibrationStore
    except ImportError as e:
        print(
            f"fp3 collect --robot franka: not available yet: the calibration store ({e}) that gives the "
            "cameras' extrinsics is missing; nothing was done.",
            file=sys.stderr,
        )
        return None
    mounts = CalibrationStore.load(site.calibration_file).mounts(serials=site.serials)
    env = RobotEnv(robot=site.make_robot(), cameras=site.make_cameras(), mounts=mounts)
    env.connect()
    serial = f"panda-{site.robot.host}"
    backend = EnvBackend(env, robot_serial=serial)
    return backend
