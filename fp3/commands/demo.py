"""fp3 demo: the MuJoCo twin of the DROID setup picking up a ball with a scripted motion.

This is the first thing to run. It builds the twin (Panda + Robotiq 2F-85, a ZED 2 stand-in in front-left
of the table and a ZED mini stand-in on the wrist), then runs a scripted pick through the same contract,
safety layer and 15 Hz loop that teleoperation and the policy use, printing each phase.
"""

from __future__ import annotations

import dataclasses
import time


@dataclasses.dataclass(frozen=True)
class Config:
    headless: bool = False
    """run without the browser viewer (for machines with no browser)"""
    episodes: int = 2
    """how many scripted picks to run"""
    seed: int = 0
    """seeds the ball's placement"""
    realtime: bool | None = None
    """pace the loop to wall time (15 Hz); default: yes with the viewer, no when headless"""
    host: str = "127.0.0.1"
    """viewer interface to bind (0.0.0.0 exposes it to the network, with a warning)"""
    port: int = 8080
    """viewer port"""
    wait_for_browser: float = 30.0
    """with the viewer: seconds to wait for a browser to connect before the first episode"""
    linger: float | None = None
    """with the viewer: seconds to keep it open after the last episode (default: until Ctrl-C)"""


def main(config: Config) -> int:
    import numpy as np

    from robot import run_episode
    from robot.geometry import invert_pose, make_pose
    from robot.sim import Twin, TwinConfig
    from teleop.scripted import Waypoint, WaypointAgent

    realtime = (not config.headless) if config.realtime is None else config.realtime
    viewer = None
    if not config.headless:
        from viewer.server import LiveViewer, ViewerConfig, ViewerFrame, ViewerStatus

        viewer = LiveViewer(ViewerConfig(host=config.host, port=config.port))
        viewer.start()
        print(f"[demo] open {viewer.url} in a browser to watch the clouds and the robot; waiting up to "
              f"{config.wait_for_browser:.0f} s for it to connect")
        deadline = time.monotonic() + config.wait_for_browser
        while time.monotonic() < deadline and not viewer.server.get_clients():
            time.sleep(0.2)
    rng = np.random.default_rng(config.seed)
    t0 = time.perf_counter()
    twin = Twin(TwinConfig(realtime=realtime))
    print(f"[demo] built the twin in {time.perf_counter() - t0:.1f} s: Panda + Robotiq 2F-85, cameras "
          f"{', '.join(f'{c.role.value} ({c.serial}, {c.config.width}x{c.config.height})' for c in twin.cameras)}")
    R_down = np.diag([1.0, -1.0, -1.0])
    pinch = twin.model.site("pinch").id
    successes = 0
    with twin, twin.env() as env:
        T_flange_pinch = invert_pose(twin.world.T_base_flange()) @ twin.world.site_pose(pinch)
        for episode in range(1, config.episodes + 1):
            twin.reset()
            ball_xy = np.array([rng.uniform(0.45, 0.62), rng.uniform(-0.15, 0.15)])
            ball_qadr = twin.model.joint("ball").qposadr[0]
            twin.data.qpos[ball_qadr : ball_qadr + 3] = [*ball_xy, twin.config.ball_radius]
            twin.world.advance(0.2)
            ball = twin.data.body("ball").xpos.copy()

            def flange_for_pinch_at(p):
                return make_pose(R_down, p) @ invert_pose(make_pose(np.eye(3), T_flange_pinch[:3, 3]))

            waypoints = [
                Waypoint(flange_for_pinch_at(ball + [0, 0, 0.12]), 0.0, 1.5, label="approach above the ball"),
                Waypoint(flange_for_pinch_at(ball + [0, 0, 0.005]), 0.0, 1.0, hold=0.2, label="descend"),
                Waypoint(flange_for_pinch_at(ball + [0, 0, 0.005]), 1.0, 0.1, hold=0.8, label="close the gripper"),
                Waypoint(flange_for_pinch_at(ball + [0, 0, 0.20]), 1.0, 1.2, hold=0.3, label="lift"),
            ]
            agent = WaypointAgent(waypoints, control_hz=twin.config.control_hz)
            agent.reset()
            print(f"[demo] episode {episode}/{config.episodes}: ball at "
                  f"({ball[0]:.3f}, {ball[1]:.3f}, {ball[2]:.3f}) m in the base frame")
            last_phase = ""
            clipped = refused = 0
            wall0, sim0 = time.perf_counter(), twin.world.time_ns

            def on_step(step, obs, action, report):
                nonlocal last_phase, clipped, refused
                if viewer is not None:
                    stats = env.stats()
                    viewer.publish(ViewerFrame(observation=obs, status=ViewerStatus(
                        state="running", control_hz=stats.achieved_hz, tick=step,
                        message=f"episode {episode}: {agent.phase}", mode="scripted")))
                clipped += bool(report.clipped)
                refused += report.refused is not None
                if agent.phase != last_phase:
                    last_phase = agent.phase
                    p = obs.robot.T_base_flange[:3, 3]
                    print(f"[demo]   t={(obs.timestamp_ns - sim0) / 1e9:5.2f} s  {agent.phase:<26} flange "
                          f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, gripper {obs.robot.gripper_position:.2f}")
                return agent.done

            steps = run_episode(env, agent, max_steps=agent.total_ticks + 1, on_step=on_step)
            lift = float(twin.data.body("ball").xpos[2] - ball[2])
            ok = lift > 0.1
            successes += ok
            wall = time.perf_counter() - wall0
            sim = (twin.world.time_ns - sim0) / 1e9
            print(f"[demo]   {'lifted' if ok else 'missed'} the ball by {lift * 100:.1f} cm; {steps} ticks, "
                  f"{sim:.1f} s of sim time in {wall:.1f} s wall ({sim / wall:.1f}x real time); "
                  f"safety clipped {clipped} and refused {refused} commands")
        print(f"[demo] loop timing: {env.stats()}")
    print(f"[demo] success: {successes}/{config.episodes} picks")
    if viewer is not None:
        try:
            if config.linger is None:
                print("[demo] the viewer stays open; Ctrl-C to quit")
                while True:
                    time.sleep(1.0)
            elif config.linger > 0:
                print(f"[demo] the viewer stays open for {config.linger:.0f} s")
                time.sleep(config.linger)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.close()
    return 0 if successes == config.episodes else 1
