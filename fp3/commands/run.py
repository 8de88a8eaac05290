"""fp3 run: run a policy in closed loop on the twin or the robot at 15 Hz, with the live viewer.

The browser shows both cameras' clouds, the robot and the predicted 16-step chunk; its controls start, pause
and stop episodes and latch an emergency stop. ``--mode sync`` executes 8 actions per chunk as released;
``--mode async`` predicts the next chunk while the current one runs. See docs/viewer.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import sys
from typing import Literal

from fp3.commands._placement import TwinPlacement

log = logging.getLogger("fp3.run")


@dataclasses.dataclass(frozen=True)
class Config(TwinPlacement):
    robot: Literal["sim", "franka"] = "sim"
    """sim: the MuJoCo twin; franka: the real robot (needs a site config)"""
    checkpoint: str = ""
    """policy checkpoint: our checkpoint folder or a released FP3 .pth"""
    instruction: str = ""
    """language instruction of the episode"""
    mode: Literal["sync", "async"] = "sync"
    """sync: wait for each chunk and execute its action horizon (the checkpoint's: 8 of 16 as released);
    async: predict the next chunk while the current one executes"""
    action_horizon: int | None = None
    """actions executed per chunk (default: the checkpoint's; fewer replans sooner, more is refused). The
    observation and prediction horizons are always the checkpoint's"""
    scripted: bool = False
    """ignore --checkpoint and run a scripted circle-tracing chunk policy (to try the loop and the viewer
    without a trained model)"""
    max_steps: int = 600
    """control ticks per episode (15 Hz: 600 is 40 s)"""
    device: str | None = None
    """torch device for the policy (default: cuda if available, else cpu)"""
    language_cache: str = ""
    """folder of cached CLIP instruction embeddings (fp3.model.language.EmbeddingCache)"""
    clip_weights: str = ""
    """CLIP weights file used to fill the language cache on a miss"""
    zero_language: bool = False
    """feed a zero language embedding (the instruction is ignored): for checkpoints trained without language.
    On the twin this is the fallback when no --language-cache is given."""
    seed: int = 0
    """seeds the diffusion noise of each chunk"""
    inference_timeout_s: float = 2.0
    """the watchdog holds the pose when a needed chunk is this late (s)"""
    viewer: bool = True
    """serve the live viewer"""
    host: str = "127.0.0.1"
    """viewer interface; 0.0.0.0 exposes it (and its robot controls) to the network"""
    port: int = 8080
    """viewer port"""
    point_size_mm: float = 3.0
    """viewer point size (mm)"""
    autostart: bool = True
    """start the first episode at once; off: wait for Start in the viewer"""
    linger: bool = True
    """with the viewer: after an episode, keep serving (Start runs another; Ctrl-C quits)"""
    home: bool = True
    """home the robot before each episode"""
    record_dir: str = ""
    """record each rollout here in the raw episode layout, with the predicted chunks (empty: no recording)"""
    record_frames: bool = True
    """with --record-dir: also store the camera frames"""
    save_clouds: str = ""
    """write the point clouds the policy was fed (each chunk's newest tick, per camera, base frame, m) here
    as PLY or PCD files, episode_NNN/tickTTTTTT_ROLE.ply (empty: none)"""
    save_clouds_format: Literal["ply", "pcd"] = "ply"
    """with --save-clouds: the file type"""
    save_clouds_every: int = 1
    """with --save-clouds: save the clouds of every this-many-th chunk"""
    realtime: bool = True
    """sim: pace the loop to wall time (off: as fast as the machine allows)"""
    width: int = 320
    """sim: camera width (px)"""
    height: int = 180
    """sim: camera height (px)"""
    site_config: str = ""
    """franka: the site config (TOML) naming the robot host and the cameras"""
    progress: bool = True
    """a status line per episode (ticks, the loop's rate, chunks, held ticks) and its summary; --no-progress:
    neither"""


def main(config: Config) -> int:
    from fp3.runner import RunnerConfig, RunSession, ScriptedCirclePolicy
    from robot.errors import RobotError

    if config.robot == "franka" and not config.site_config:
        print(
            "fp3 run --robot franka needs --site-config site.toml (the robot host, the cameras and their "
            "calibration file)",
            file=sys.stderr,
        )
        return 2
    placement_error = config.placement_problem("fp3 run", sim=config.robot == "sim")
    if placement_error:
        print(placement_error, file=sys.stderr)
        return 2
    from fp3.commands._checkpoint import CheckpointOptionError, checkpoint_path, load_checkpoint_policy

    path = None
    if not config.scripted:
        try:
            path = checkpoint_path(
                config.checkpoint, command="run", otherwise="--scripted to try the loop without a model"
            )
        except CheckpointOptionError as exc:
            print(exc, file=sys.stderr)
            return exc.status
    try:
        runner_config = RunnerConfig(
            mode=config.mode, max_steps=config.max_steps, inference_timeout_s=config.inference_timeout_s
        )
    except ValueError as exc:
        print(f"fp3 run: {exc}", file=sys.stderr)
        return 2

    # the cheap inputs first (site config, calibration, device): a mistake must not wait for a model load
    if config.record_dir:
        from robot.paths import check_output_dir

        check_output_dir(config.record_dir, option="--record-dir")
    if config.save_clouds:
        problem = _save_clouds_problem(config)
        if problem:
            print(f"fp3 run: {problem}", file=sys.stderr)
            return 2
    franka_env = None
    if config.robot == "franka":
        franka_env = _franka_env(config)
        if franka_env is None:
            return 2
    if path is None:
        policy = ScriptedCirclePolicy()
    else:
        try:
            policy = load_checkpoint_policy(
                path,
                command="run",
                device=config.device,
                language_cache=config.language_cache,
                clip_weights=config.clip_weights,
                zero_language=config.zero_language,
                # on the robot a trained policy must hear its instruction: no silent zero embedding
                zero_language_fallback=config.robot == "sim",
                seed=config.seed,
            ).policy
        except CheckpointOptionError as exc:
            print(exc, file=sys.stderr)
            return exc.status
    from fp3.runner.policies import runner_horizons

    try:
        # the horizons the network was trained with (a scripted policy keeps the runner's defaults)
        runner_config = dataclasses.replace(
            runner_config, **runner_horizons(policy, action_horizon=config.action_horizon)
        )
    except ValueError as exc:
        print(f"fp3 run: {exc}", file=sys.stderr)
        return 2

    viewer = None
    try:
        with contextlib.ExitStack() as stack:
            env = franka_env if config.robot == "franka" else _sim_env(config, stack)
            if env is None:
                return 2
            if config.viewer:
                from viewer.server import LiveViewer, ViewerConfig

                viewer = LiveViewer(
                    ViewerConfig(
                        host=config.host,
                        port=config.port,
                        point_size_mm=config.point_size_mm,
                        instruction=config.instruction,
                    )
                )
                viewer.start()
            stack.enter_context(env)
            session = RunSession(
                env,
                policy,
                runner_config,
                viewer=viewer,
                record_dir=config.record_dir or None,
                record_frames=config.record_frames,
                home_on_start=config.home,
                robot_serial="sim" if config.robot == "sim" else f"panda-{config.site_config}",
                save_clouds=config.save_clouds or None,
                save_clouds_format=config.save_clouds_format,
                save_clouds_every=config.save_clouds_every,
                progress=config.progress,
            )
            try:
                session.serve(config.instruction, autostart=config.autostart, linger=config.linger)
            except KeyboardInterrupt:
                print("fp3 run: interrupted; holding pose and shutting down", file=sys.stderr)
            for path in session.recordings:
                print(f"recorded: {path}")
            if config.save_clouds:
                print(f"saved {len(session.saved_clouds)} clouds under {config.save_clouds}")
            last = session.results[-1] if session.results else None
            if last is not None:
                print(
                    f"episode: {last.state}, {last.ticks} ticks, {last.chunks} chunks, "
                    f"{last.holds} held ticks" + (f" ({last.message})" if last.message else "")
                )
            return 0 if last is None or last.state in ("done", "stopped") else 1
    except RobotError as exc:
        print(f"fp3 run: {exc}", file=sys.stderr)
        return 1
    finally:
        if viewer is not None:
            viewer.close()


def _save_clouds_problem(config: Config) -> str:
    """Why --save-clouds cannot work (empty: it can); open3d is imported here, not on the first tick."""
    from robot.cloud_io import require_open3d
    from robot.errors import MissingDependencyError
    from robot.paths import check_output_dir

    if config.scripted:
        return "--save-clouds saves the clouds a policy is fed; the scripted policy is fed none"
    if config.save_clouds_every < 1:
        return f"--save-clouds-every must be >= 1, got {config.save_clouds_every}"
    check_output_dir(config.save_clouds, option="--save-clouds")
    try:
        require_open3d()
    except MissingDependencyError as exc:
        return f"--save-clouds: {exc}"
    return ""


def _sim_env(config: Config, stack: contextlib.ExitStack):  # noqa: ANN202 - robot.env.RobotEnv
    from robot.sim import Twin, TwinConfig

    twin = stack.enter_context(
        Twin(
            TwinConfig(
                width=config.width,
                height=config.height,
                realtime=config.realtime,
                seed=config.seed,
                scene=config.scene_config(),
            )
        )
    )
    return twin.env()


def _franka_env(config: Config):  # noqa: ANN202 - robot.env.RobotEnv | None
    """The real robot and cameras of the site config, with the calibration's extrinsics (not connected)."""
    from robot.env import RobotEnv
    from robot.site_config import load_site_config

    site = load_site_config(config.site_config)
    if site.calibration_file is None:
        print(
            f"fp3 run: {config.site_config} names no calibration file; run `fp3 calibrate` first",
            file=sys.stderr,
        )
        return None
    from calibration.store import CalibrationStore

    mounts = CalibrationStore.load(site.calibration_file).mounts(serials=site.serials)
    return RobotEnv(robot=site.make_robot(), cameras=site.make_cameras(), mounts=mounts)
