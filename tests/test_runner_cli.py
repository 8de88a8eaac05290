"""``fp3 run`` end to end on the twin: the scripted policy with the viewer and a recording, a tiny random FP3
checkpoint, and (in headless Chromium) the live page showing the clouds and the chunk of a running loop."""

from __future__ import annotations

import io
import os
import re
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_run_without_checkpoint_says_what_to_do(capsys: pytest.CaptureFixture[str]) -> None:
    from fp3.commands.run import Config, main

    assert main(Config()) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert main(Config(checkpoint="/nonexistent/ckpt")) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(Config(robot="franka", scripted=True)) == 2
    assert "--site-config" in capsys.readouterr().err


def test_fp3_run_scripted_prints_the_url_and_records_exact_sync_indices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from fp3.commands.run import Config, main
    from fp3.runner import read_rollout

    port = free_port()
    config = Config(
        scripted=True,
        instruction="trace a circle",
        max_steps=24,
        port=port,
        linger=False,
        realtime=False,
        width=64,
        height=36,
        record_dir=str(tmp_path),
        home=False,
    )
    assert main(config) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert f"viewer: http://127.0.0.1:{port}" in out
    assert "episode: done, 24 ticks, 3 chunks" in out
    # the status line's summary (stderr is no terminal here, so only the summary is printed)
    assert re.search(
        r"^\[run\] episode 1: done, 24 ticks at [\d.]+ Hz, 3 chunks, 0 held ticks, ", captured.err, re.M
    )
    (folder,) = (tmp_path / "failure").glob("*/*")
    data = read_rollout(folder)
    np.testing.assert_array_equal(data["policy/chunk_index"], list(range(1, 9)) * 3)
    np.testing.assert_array_equal(data["policy/chunk_id"], np.repeat([1, 2, 3], 8))
    np.testing.assert_array_equal(data["policy/chunk_obs_step"], np.repeat([0, 8, 16], 8))
    chunks = data["policy/chunk_T_base_flange"]
    assert chunks.shape == (24, 16, 4, 4)
    # What ran on tick t is index 1 + t - 8k of chunk k, as recorded (no clipping on a smooth circle).
    from robot.geometry import cartesian_position_from_pose

    expected = np.stack([cartesian_position_from_pose(chunks[t, 1 + t % 8]) for t in range(24)])
    np.testing.assert_allclose(data["action/target_cartesian_position"], expected, atol=1e-9)
    np.testing.assert_allclose(data["action/cartesian_position"], expected, atol=1e-9)  # nothing clipped
    # The shared raw-episode reader (fp3 convert's) reads the rollout like a demonstration.
    from fp3.data.raw import RawEpisode

    episode = RawEpisode(folder)
    assert episode.instruction == "trace a circle" and episode.length == 24
    np.testing.assert_allclose(episode.action_cartesian_position, expected, atol=1e-9)
    assert data["observation/robot_state/joint_positions"].shape == (24, 7)
    import h5py

    frame_files = sorted((folder / "recordings" / "RGBD").glob("*.h5"))
    assert len(frame_files) == 2
    for path in frame_files:
        with h5py.File(path) as f:
            assert f["rgb"].shape == (24, 36, 64, 3)


def _tiny_checkpoint(path: Path) -> Path:
    torch = pytest.importorskip("torch")
    try:
        from fp3.model.checkpoint import save_checkpoint
        from fp3.model.config import get_config
        from fp3.model.model import FP3Model
        from fp3.model.normalization import NormStats
    except ImportError as exc:  # the network lands separately
        pytest.skip(f"fp3.model is not importable yet: {exc}")
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny"))
    # Stats that keep the random network's targets in a box in front of the robot.
    stats = NormStats(
        action_min=(0.35, -0.2, 0.25, -1, -1, -1, -1, -1, -1, 0.0),
        action_max=(0.6, 0.2, 0.5, 1, 1, 1, 1, 1, 1, 1.0),
        proprio_min=(0.3, -0.3, 0.15, -3.2, -3.2, -3.2, 0.0),
        proprio_max=(0.7, 0.3, 0.6, 3.2, 3.2, 3.2, 1.0),
    )
    return save_checkpoint(path, model, stats)


@pytest.mark.slow
def test_fp3_run_with_a_tiny_random_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fp3.commands.run import Config, main
    from fp3.runner import read_rollout

    ckpt = _tiny_checkpoint(tmp_path / "tiny")
    config = Config(
        checkpoint=str(ckpt),
        instruction="pick up the ball",
        max_steps=16,
        viewer=False,
        realtime=False,
        width=96,
        height=54,
        record_dir=str(tmp_path / "rec"),
        record_frames=False,
        device="cpu",
        inference_timeout_s=30.0,
        save_clouds=str(tmp_path / "clouds"),
        progress=False,
    )
    assert main(config) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert "zero language embedding" in captured.err
    assert "[run] episode" not in captured.err  # --no-progress
    assert f"saved 4 clouds under {tmp_path / 'clouds'}" in captured.out
    (folder,) = (tmp_path / "rec" / "failure").glob("*/*")
    data = read_rollout(folder)
    np.testing.assert_array_equal(data["policy/chunk_index"], list(range(1, 9)) * 2)
    T = data["policy/chunk_T_base_flange"][[0, 8]]
    assert T.shape == (2, 16, 4, 4) and np.all(np.isfinite(T))
    # The network's targets are un-normalised into the stats' box.
    assert np.all((T[:, :, 0, 3] > 0.35 - 1e-3) & (T[:, :, 0, 3] < 0.6 + 1e-3))
    # --save-clouds: the two chunks' input clouds (ticks 0 and 8) per camera, as PLY files; the first is the
    # cloud of the twin at home, as perception makes it from a fresh twin's observation there
    saved = sorted(p.name for p in (tmp_path / "clouds" / "episode_000").iterdir())
    assert saved == [f"tick{t:06d}_{r}.ply" for t in (0, 8) for r in ("third_person", "wrist")]
    from fp3.perception import clouds_from_observation
    from robot.cloud_io import read_cloud
    from robot.sim import Twin, TwinConfig

    twin_config = TwinConfig(width=96, height=54, realtime=False, scene=config.scene_config())
    with Twin(twin_config) as twin, twin.env() as env:
        env.reset()
        expected = clouds_from_observation(env.observe())
    for role, cloud in expected.items():
        xyz, rgb = read_cloud(tmp_path / "clouds" / "episode_000" / f"tick000000_{role}.ply")
        assert xyz.shape == (4000, 3) and rgb is not None
        np.testing.assert_allclose(xyz, cloud[:, :3], atol=1e-6)
        np.testing.assert_allclose(rgb, cloud[:, 3:], atol=0.5 / 255 + 1e-6)


def test_fp3_run_save_clouds_refuses_what_it_cannot_save(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from fp3.commands.run import Config, main

    assert main(Config(scripted=True, save_clouds=str(tmp_path / "c"), viewer=False)) == 2
    assert "the scripted policy is fed none" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    from robot.paths import OutputPathError

    with pytest.raises(OutputPathError, match="--save-clouds"):
        main(Config(checkpoint=str(ckpt), save_clouds=str(tmp_path / "file"), viewer=False))
    assert not (tmp_path / "c").exists()


@pytest.mark.browser
@pytest.mark.slow
def test_browser_shows_the_live_loop(tmp_path: Path) -> None:
    """The wiring of ``fp3 run --robot sim``: the page shows the clouds and a chunk of the running loop."""
    from PIL import Image

    from fp3.runner import RunnerConfig, RunSession, ScriptedCirclePolicy
    from robot.sim import Twin, TwinConfig
    from viewer.browser import HeadlessBrowser, find_chromium
    from viewer.server import LiveViewer, ViewerConfig

    if find_chromium() is None:
        pytest.skip("chromium is not installed (scripts/test.sh installs it)")
    viewer = LiveViewer(ViewerConfig(port=free_port()))
    viewer.start()
    with Twin(TwinConfig(width=160, height=90, realtime=True)) as twin, twin.env() as env:
        session = RunSession(
            env,
            ScriptedCirclePolicy(),
            RunnerConfig(mode="async", max_steps=100_000),
            viewer=viewer,
            home_on_start=False,
        )
        loop = threading.Thread(target=session.serve, args=("trace a circle",), kwargs={"linger": False})
        loop.start()
        try:
            with HeadlessBrowser(viewer.url) as browser:
                deadline = time.monotonic() + 60
                while (
                    viewer.chunks_applied < 3 or viewer.clouds_applied < 3 or not viewer.server.get_clients()
                ) and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert viewer.chunks_applied >= 3 and viewer.clouds_applied >= 3
                viewer.wait_until_ready()
                time.sleep(3.0)
                png = browser.screenshot()
                if os.environ.get("FP3_VIEWER_SHOTS"):  # keep the screenshot for a look
                    Path(os.environ["FP3_VIEWER_SHOTS"], "viewer_live_loop.png").write_bytes(png)
                shot = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
                browser.click_button("EMERGENCY STOP")
                loop.join(timeout=30)
                assert not loop.is_alive(), "the page's emergency stop must end the episode"
                assert env.robot.safety.stopped
        finally:
            session.quit()
            loop.join(timeout=30)
            viewer.close()
    assert session.results and session.results[-1].state == "estopped"
    h, w = shot.shape[:2]
    scene = shot[:, : w - 360]  # left of the control panel
    # Coloured pixels: the table cloud (brown) and the chunk (the robot is grey, like the background).
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    saturated = (np.max(scene, -1) - np.min(scene, -1)) > 60
    assert saturated.mean() > 0.02, f"only {saturated.mean():.3%} coloured pixels: no cloud?"
    chunk_colour = (r > 200) & (g > 100) & (b < 80)  # the pending chunk's yellow-orange
    assert chunk_colour.sum() > 20, "no pending-chunk colour on the page"
