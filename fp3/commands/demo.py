"""fp3 demo: the shipped FP3 checkpoint cleaning the table in the MuJoCo twin, watched in the browser.

This is the first thing to run. It builds the twin of the DROID setup (Panda + Robotiq 2F-85, a ZED 2
stand-in in front of the table and a ZED mini stand-in on the wrist) in the ``clean_table`` task's training
scenes, loads the checkpoint that ships with the package (``twin``, trained with ``fp3 train`` on 80 twin
demos: fp3/checkpoints/clean_table_twin/README.md), and runs it as ``fp3 run`` does on the robot: async
chunk execution at 15 Hz, through the same contract, safety layer and watchdog. Each episode places the
paper ball anew and ends on the task's success check or after 30 s (a failure says how far it got: reached,
grasped, lifted, over the bin); the success count comes at the end.
The viewer (http://127.0.0.1:8080, printed) shows both cameras' clouds, the robot and the predicted chunk.

Examples::

    fp3 demo                      # with the viewer; stays open until Ctrl-C
    fp3 demo --headless           # no browser: prints each episode and the count
    fp3 demo --policy expert      # the privileged scripted expert instead of the network
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Literal


@dataclasses.dataclass(frozen=True)
class Config:
    headless: bool = False
    """run without the browser viewer (for machines with no browser)"""
    episodes: int = 3
    """how many episodes to run, each in the next training scene (spread over the task's 8)"""
    policy: Literal["checkpoint", "expert"] = "checkpoint"
    """checkpoint: the FP3 network; expert: the task's scripted expert (reads the ball's true pose)"""
    checkpoint: str = ""
    """checkpoint folder (default: the shipped clean_table_twin)"""
    mode: Literal["sync", "async"] = "async"
    """chunk execution (fp3 run's --mode): async predicts the next chunk while the current one runs"""
    seed: int = 0
    """seeds the placements and the policy's diffusion noise"""
    realtime: bool = True
    """pace the twin to wall time (15 Hz) as on the robot; off runs as fast as the machine can"""
    device: str | None = None
    """torch device for the policy (default: cuda if available, else cpu)"""
    host: str = "127.0.0.1"
    """viewer interface to bind (0.0.0.0 exposes it to the network, with a warning)"""
    port: int = 8080
    """viewer port (viser takes the next free one if it is taken; the printed URL is the real one)"""
    wait_for_browser: float = 30.0
    """with the viewer: seconds to wait for a browser to connect before the first episode"""
    linger: float | None = None
    """with the viewer: seconds to keep it open after the last episode (default: until Ctrl-C)"""
    progress: bool = True
    """a status line (episodes done, successes, ETA) on a terminal; --no-progress: none"""


TASK = "clean_table"
#: a failure's furthest phase (robot.sim.tasks.PHASES), as the episode line says it
_PHASE_WORDS = {
    "none": "nothing: the gripper never reached the ball",
    "reached": "reaching the ball",
    "grasped": "grasping the ball",
    "lifted": "lifting the ball",
    "over_target": "holding the ball over the bin",
}


def main(config: Config) -> int:
    import logging

    from fp3.evaluation import EvalConfig, Evaluation
    from robot.errors import RobotError

    if config.episodes < 1:
        print("fp3 demo: --episodes must be at least 1", file=sys.stderr)
        return 2
    factory, name = _policy(config)
    if factory is None:
        return name
    # every early end (a success ends its episode) is logged by the runner; the demo prints its own lines
    logging.getLogger("fp3.runner.loop").setLevel(logging.ERROR)
    logging.getLogger("robot.safety").setLevel(logging.WARNING)
    eval_config = EvalConfig(
        task=TASK,
        trials=config.episodes,
        trials_per_scene=1,
        settings=("in_domain",),
        seed=config.seed,
        mode=config.mode,
        realtime=config.realtime,
        cameras=("third_person", "wrist") if config.policy == "checkpoint" or not config.headless else (),
    )
    viewer = None if config.headless else _start_viewer(config)
    on_tick = None
    if viewer is not None:
        from fp3.runner.session import viewer_frame

        def on_tick(spec, runner, record, obs, current) -> None:
            viewer.publish(viewer_frame(runner, record, obs, current))

    evaluation = Evaluation(eval_config, factory, policy_name=name, on_tick=on_tick)
    print(
        f"[demo] {TASK}: {config.episodes} episode(s) in the training scenes, policy {name}, "
        f"{config.mode} chunks, {'real time (15 Hz)' if config.realtime else 'as fast as possible'}"
    )
    t0 = time.perf_counter()
    from robot.progress import Progress

    bar = Progress(label="demo", total=config.episodes, unit="episodes", enabled=config.progress)
    successes = 0

    def progress(r, i, total) -> None:
        nonlocal successes
        successes += bool(r.success)
        secs = f"{r.sim_seconds:.1f} s" + ("" if config.realtime else f" in {r.wall_seconds:.1f} s wall")
        if r.success:
            why = ""
        elif r.no_chunk:
            why = " (no chunk: the policy never produced one" + (f"; {r.message})" if r.message else ")")
        else:
            if r.end_state == "done":
                why = f" (the task's {evaluation.task.max_seconds:.0f} s limit"
            else:
                why = f" ({r.end_state}: {r.message}" if r.message else f" ({r.end_state}"
            why += f"; got as far as {_PHASE_WORDS.get(r.furthest_phase, r.furthest_phase)})"
        bar.write(
            f"[demo] episode {i}/{total} {r.scene_id} / {r.object_id}: "
            f"{'SUCCESS' if r.success else 'failure'}, {r.ticks} ticks, {secs}{why}"
        )
        bar.set(i, note=f"{successes} succeeded")

    try:
        results = evaluation.run(progress=progress)
    except RobotError as e:
        print(f"fp3 demo: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        results = evaluation.results
        print("\n[demo] interrupted", file=sys.stderr)
    bar.close(f"{len(results)}/{config.episodes} episodes run")
    successes = sum(r.success for r in results)
    print(
        f"[demo] success: {successes}/{len(results)} episodes ({TASK}, policy {name}, "
        f"{time.perf_counter() - t0:.0f} s)"
    )
    if viewer is not None:
        _linger(viewer, config.linger)
    return 0


def _policy(config: Config):
    """(factory, name) of the policy, or (None, exit status) after printing why it cannot be built."""
    if config.policy == "expert":
        from teleop.experts import expert_policy_factory

        return expert_policy_factory(TASK), "scripted expert (privileged)"
    from fp3.commands._checkpoint import CheckpointOptionError, checkpoint_path, load_checkpoint_policy

    try:
        path = checkpoint_path(config.checkpoint, command="demo", shipped_default=True)
        # the shipped checkpoint was trained without language (its README says why): the instruction is
        # shown only
        loaded = load_checkpoint_policy(
            path, command="demo", device=config.device, zero_language=True, seed=config.seed
        )
    except CheckpointOptionError as e:
        print(e, file=sys.stderr)
        return None, e.status
    return (lambda twin, rng: loaded.policy), loaded.name


def _start_viewer(config: Config):  # noqa: ANN202 - viewer.server.LiveViewer
    from robot.sim.tasks import get_task
    from viewer.server import LiveViewer, ViewerConfig

    viewer = LiveViewer(
        ViewerConfig(host=config.host, port=config.port, instruction=get_task(TASK).instruction)
    )
    viewer.start()
    print(
        f"[demo] open {viewer.url} in a browser to watch the clouds, the robot and the predicted chunk; "
        f"waiting up to {config.wait_for_browser:.0f} s for it to connect",
        flush=True,
    )
    deadline = time.monotonic() + config.wait_for_browser
    while time.monotonic() < deadline and not viewer.server.get_clients():
        time.sleep(0.2)
    return viewer


def _linger(viewer, linger: float | None) -> None:
    try:
        if linger is None:
            print("[demo] the viewer stays open; Ctrl-C to quit")
            while True:
                time.sleep(1.0)
        elif linger > 0:
            print(f"[demo] the viewer stays open for {linger:.0f} s")
            time.sleep(linger)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
