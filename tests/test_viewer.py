"""The viewer: the drop-stale hand-off, the robot model against the twin, display clouds, and (in headless
Chromium) that the page shows the cloud and the chunk and that a button press reaches the server."""

from __future__ import annotations

import io
import os
import socket
import threading
import time

import numpy as np
import pytest
from browser_geometry import project_to_page

from robot.geometry import make_pose
from robot.types import CameraRole
from viewer.queue import LatestQueue


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _returns(fn, what: str) -> None:  # noqa: ANN001
    """``fn()`` returns: run on a thread, whose end is waited for with a deadline that only keeps a ``fn``
    that blocks (for ever: nothing it could wait for ever happens) from hanging the test. Not timed: a loaded
    machine makes a non-blocking ``fn`` slow, never blocking."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout=60.0)
    assert not thread.is_alive(), f"{what} blocked"
    if errors:
        raise errors[0]


def test_latest_queue_keeps_the_newest_and_counts_the_dropped() -> None:
    q: LatestQueue[int] = LatestQueue(maxlen=2)
    # No consumer: a put that waited for room would wait for ever.
    _returns(lambda: [q.put(i) for i in range(1000)], "put on a full queue")
    assert len(q) == 2
    assert q.get_latest(timeout=0) == 999
    assert q.dropped == 999 and q.get_latest(timeout=0) is None
    q.close()
    assert q.get_latest(timeout=1.0) is None


def test_cluster_vertices_merges_within_a_cell() -> None:
    from viewer.robot_model import cluster_vertices

    # Two triangles sharing an edge, plus a sliver whose two corners fall into one 1 cm cell.
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.102, 0.1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [1, 3, 2], [1, 3, 4]])
    nv, nf = cluster_vertices(v, f, 0.01)
    assert len(nv) == 4 and len(nf) == 2
    np.testing.assert_allclose(
        sorted(map(tuple, nv)), sorted(map(tuple, [v[0], v[1], v[2], (v[3] + v[4]) / 2]))
    )


def test_exposure_warning_only_off_loopback() -> None:
    from viewer.server import ViewerConfig, exposure_warning

    assert ViewerConfig().host == "127.0.0.1"
    assert ViewerConfig().point_size_mm == 3.0
    assert exposure_warning("127.0.0.1", 8080) is None
    warning = exposure_warning("0.0.0.0", 8080)
    assert warning is not None and "0.0.0.0:8080" in warning


def test_robot_model_poses_match_the_twin(twin) -> None:  # noqa: ANN001
    """Forward kinematics of the viewer's model equal the twin's MuJoCo state, gripper linkage included."""
    import mujoco

    from robot import panda
    from viewer.robot_model import RobotModel

    model = RobotModel()
    # Away from home on every joint, with the hand still clear of the table and the arm.
    q = panda.HOME_JOINT_POSITIONS + np.array([0.4, 0.25, -0.3, 0.35, 0.5, -0.3, 0.8])
    twin.reset(q)
    world = twin.world
    world.set_arm_targets(q, 1.0)
    world.advance(1.0)  # let the twin close its gripper with its own physics
    mujoco.mj_forward(twin.model, twin.data)
    poses = model.body_poses(world.q_arm, world.gripper_position)
    assert world.gripper_position > 0.5
    for body in ("link3", "link7", "right_pad", "left_pad", "left_follower"):
        T = poses[body]
        np.testing.assert_allclose(T[:3, 3], twin.data.body(body).xpos, atol=3e-3, err_msg=body)
    np.testing.assert_allclose(model.T_base_flange(), world.T_base_flange(), atol=1e-3)
    assert sum(len(m.faces) for m in model.meshes) < 120_000  # thinned for the browser
    twin.reset()


def test_display_cloud_puts_the_ball_where_the_twin_has_it(twin) -> None:  # noqa: ANN001
    from viewer.clouds import display_cloud

    twin.reset()
    with twin.env() as env:
        obs = env.observe()
    frame = obs.frames[CameraRole.THIRD_PERSON]
    cloud = display_cloud(frame, obs.T_base_cam[CameraRole.THIRD_PERSON], max_points=20000)
    assert cloud.dtype == np.float32 and cloud.shape[1] == 6
    red = cloud[(cloud[:, 3] > 0.6) & (cloud[:, 4] < 0.35) & (cloud[:, 5] < 0.35)]
    assert len(red) > 20
    ball = twin.data.body("ball").xpos
    d = np.linalg.norm(red[:, :3] - ball, axis=1)
    assert np.all(np.abs(d - twin.config.ball_radius) < 0.006)
    # The same length every frame (in-place updates in the browser).
    again = display_cloud(frame, obs.T_base_cam[CameraRole.THIRD_PERSON], max_points=20000)
    assert again.shape == cloud.shape


def test_publish_never_blocks_on_a_slow_viewer(twin, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    from viewer.server import LiveViewer, ViewerConfig, ViewerFrame

    viewer = LiveViewer(ViewerConfig(port=free_port(), draw_robot=False))
    # The slowest viewer: its thread, once drawing a frame, is stuck until the test ends. A publish that waited on
    # it would wait for ever.
    drawing, done = threading.Event(), threading.Event()

    def stuck(frame: ViewerFrame) -> None:
        drawing.set()
        done.wait(60.0)

    monkeypatch.setattr(viewer, "_apply", stuck)
    with twin.env() as env:
        obs = env.observe()
    viewer.start()
    try:
        viewer.publish(ViewerFrame(observation=obs))
        assert drawing.wait(60.0), "the viewer thread never took a frame"
        _returns(lambda: [viewer.publish(ViewerFrame(observation=obs)) for _ in range(2000)], "publish")
        # The thread holds the first frame: of the 2000 since, the queue keeps the newest 2.
        assert len(viewer.queue) == 2 and viewer.queue.dropped == 1998
    finally:
        done.set()
        viewer.close()


@pytest.mark.browser
@pytest.mark.slow
def test_browser_shows_the_cloud_and_the_chunk_and_the_buttons_reach_the_server() -> None:
    from PIL import Image

    from viewer.browser import HeadlessBrowser, find_chromium
    from viewer.server import ChunkView, LiveViewer, ViewerConfig, ViewerFrame, ViewerStatus

    if find_chromium() is None:
        pytest.skip("chromium is not installed (scripts/test.sh installs it)")
    received = []
    viewer = LiveViewer(ViewerConfig(port=free_port(), draw_robot=False), on_command=received.append)
    viewer.start()
    try:
        with HeadlessBrowser(viewer.url, width=1280, height=800) as browser:
            deadline = time.monotonic() + 60
            while not viewer.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.1)
            (client,) = viewer.server.get_clients().values()
            browser.wait_for("document.querySelectorAll('canvas').length > 0")
            time.sleep(1.5)
            empty = np.asarray(Image.open(io.BytesIO(browser.screenshot())).convert("RGB")).astype(int)
            h, w = empty.shape[:2]

            # A red 30 x 30 cm patch on the table and a chunk curve above it.
            g = np.linspace(-0.15, 0.15, 60)
            xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
            patch = np.concatenate([xy + [0.45, -0.15], np.full((len(xy), 1), 0.01)], axis=1)
            cloud = np.concatenate([patch, np.tile([1.0, 0.0, 0.0], (len(patch), 1))], axis=1).astype(
                np.float32
            )
            p_chunk = np.stack([np.full(16, 0.45), np.linspace(0.05, 0.35, 16), np.full(16, 0.25)], axis=1)
            chunk = ChunkView(
                np.stack([make_pose(np.eye(3), p) for p in p_chunk]), np.linspace(0, 1, 16), executed=4
            )
            viewer.publish(
                ViewerFrame(clouds={"third_person": cloud}, chunk=chunk, status=ViewerStatus(state="running"))
            )
            deadline = time.monotonic() + 10
            while (viewer.clouds_applied < 1 or viewer.chunks_applied < 1) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.5)
            shot = np.asarray(Image.open(io.BytesIO(browser.screenshot())).convert("RGB")).astype(int)
            assert shot.shape == empty.shape
            if os.environ.get("FP3_VIEWER_SHOTS"):  # keep the screenshots for a look
                out = os.environ["FP3_VIEWER_SHOTS"]
                Image.fromarray(empty.astype(np.uint8)).save(os.path.join(out, "viewer_empty.png"))
                Image.fromarray(shot.astype(np.uint8)).save(os.path.join(out, "viewer_scene.png"))

            def box(points: np.ndarray, pad: int = 6) -> tuple[slice, slice]:
                uv = project_to_page(points, client, w, h)
                u0, v0 = np.floor(uv.min(0)).astype(int) - pad
                u1, v1 = np.ceil(uv.max(0)).astype(int) + pad
                assert 0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h, "the test scene must be in view"
                return slice(v0, v1), slice(u0, u1)

            def reddish(img: np.ndarray) -> np.ndarray:
                return (img[..., 0] > 150) & (img[..., 1] < 90) & (img[..., 2] < 90)

            # Red that the empty scene did not have (the E-STOP button is red in both).
            new_red = reddish(shot) & ~reddish(empty)
            rows, cols = box(patch)
            inside = new_red[rows, cols].sum()
            area = (rows.stop - rows.start) * (cols.stop - cols.start)
            assert inside > 0.3 * area, f"only {inside} red pixels of {area} where the cloud should be"
            outside = new_red.sum() - inside
            assert outside < 0.1 * inside, "red pixels outside the cloud's projected box"

            rows, cols = box(p_chunk, pad=10)
            changed = (np.abs(shot[rows, cols] - empty[rows, cols]).sum(-1) > 60).sum()
            assert changed > 200, f"the chunk curve changed only {changed} pixels in its box"

            browser.click_button("Pause")
            browser.click_button("EMERGENCY STOP")
            deadline = time.monotonic() + 10
            while len(received) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert [c.kind for c in received] == ["pause", "estop"]
    finally:
        viewer.close()
