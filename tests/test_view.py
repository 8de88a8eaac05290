"""fp3 view: the episodes of each kind of input load with the policy's clouds (the converter's for demos, the
running policy's own input for rollouts), and in headless Chromium the page shows the clouds, plays the
timeline and steps through the episode list."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from test_raw_episode import build_droid_episode, svo_pyzed  # noqa: F401 - svo_pyzed is a fixture
from test_viewer import free_port

from fp3.data.raw import EpisodeMetadata, RawEpisodeWriter
from fp3.perception import PerceptionConfig

SMALL = PerceptionConfig(n_points=128, crop_min=(-1.0, -1.0, 0.01))
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demos(twin, tmp_path_factory):
    """Two twin demos (a success of 6 steps with the arm moving, a failure of 3), written as fp3 collect
    writes them."""
    from robot import Action

    root = tmp_path_factory.mktemp("view_raw")
    paths = []
    for success, n, task in ((True, 6, "push the red ball"), (False, 3, "push it again")):
        twin.reset()
        with twin.env() as env:
            w = RawEpisodeWriter.for_env(
                root, env, metadata=EpisodeMetadata(current_task=task, robot_serial_number="sim")
            )
            for t in range(n):
                obs = env.observe()
                T = obs.robot.T_base_flange.copy()
                T[:3, 3] += [0.0, 0.01 * t, -0.005 * t]
                action = Action(T_base_flange=T, gripper_position=0.1 * t)
                w.add_step(observation=obs, action=action)
                env.step(action)
            paths.append(w.close(success=success))
            time.sleep(1.1)  # episode folders are named by the second
    return root, paths


def test_raw_demo_shows_what_fp3_convert_writes(demos, tmp_path) -> None:
    """Clouds, proprio and actions of a raw demo are the converted file's; the converted file's joints come
    back from its raw episode."""
    from fp3.data.convert import ConvertSettings, convert_episode
    from fp3.data.raw import RawEpisode, droid6_to_pose
    from fp3.data.replay import ProcessedEpisodeReplay, RawEpisodeReplay

    _, (path, _) = demos
    out = tmp_path / "trajectory_pcd.h5"
    convert_episode(path, out, settings=ConvertSettings(perception=SMALL))
    raw = RawEpisodeReplay(path, perception=SMALL, perception_origin="test")
    done = ProcessedEpisodeReplay(out)
    with RawEpisode(path) as ep:
        q = ep.array("observation/robot_state/joint_positions")
        action = droid6_to_pose(ep.action_cartesian_position)
    try:
        assert raw.length == done.length == 6 and not raw.rollout
        assert raw.instruction == done.instruction == "push the red ball"
        assert raw.success is True and done.success is True
        assert "128 points per view" in raw.summary and "(test)" in raw.summary
        for t in (0, 5):
            a, b = raw.step(t), done.step(t)
            assert set(a.clouds) == set(b.clouds) == {"wrist", "third_person"}
            for role in a.clouds:
                assert a.clouds[role].shape == (128, 6)
                # the converter's FPS seed is seed + t: the same points, stored as float16
                np.testing.assert_allclose(
                    a.clouds[role], b.clouds[role], atol=2e-3, err_msg=f"{role} step {t}"
                )
                assert a.clouds[role][:, 2].min() >= 0.01 - 1e-6  # the checkpoint-style crop box
            np.testing.assert_allclose(a.joint_positions, q[t])
            np.testing.assert_allclose(b.joint_positions, q[t])
            np.testing.assert_allclose(a.action_T_base_flange, action[t], atol=1e-9)
            np.testing.assert_allclose(b.action_T_base_flange, action[t], atol=1e-6)
            assert a.action_gripper == pytest.approx(0.1 * t)
            assert a.chunk is None and b.chunk is None
            for role, cam in a.cameras.items():
                np.testing.assert_allclose(cam.T_base_cam, b.cameras[role].T_base_cam, atol=1e-6)
                # the converted file has no image size: it is estimated from the principal point
                assert (
                    abs(cam.width - b.cameras[role].width) <= 1
                    and abs(cam.height - b.cameras[role].height) <= 1
                )
        # the arm moved between the steps, and the wrist cloud moved with it
        assert np.linalg.norm(raw.step(5).T_base_flange[:3, 3] - raw.step(0).T_base_flange[:3, 3]) > 0.02
        with pytest.raises(IndexError):
            raw.step(6)
    finally:
        raw.close()
        done.close()


def test_save_clouds_writes_what_the_viewer_shows(demos, tmp_path) -> None:
    """``fp3 view --save-clouds`` writes one PLY per step and view, equal to the step's clouds as shown."""
    from fp3.commands.view import Config, main
    from fp3.data.replay import RawEpisodeReplay
    from robot.cloud_io import read_cloud

    root, (success_path, _) = demos
    out = tmp_path / "clouds"
    config = Config(
        path=str(root), n_points=128, crop_min=(-1.0, -1.0, 0.01), save_clouds=str(out), save_clouds_every=5
    )
    assert main(config) == 0
    files = sorted(out.rglob("*.ply"))
    # the 6-step demo at steps 0 and 5, the 3-step one at step 0; two views each
    assert len(files) == 2 * (2 + 1), files
    (longer,) = [d for d in {f.parent for f in files} if len(list(d.glob("*.ply"))) == 4]  # the 6-step demo
    raw = RawEpisodeReplay(success_path, perception=SMALL, perception_origin="test")
    try:
        for t in (0, 5):
            shown = raw.step(t).clouds
            for view, cloud in shown.items():
                xyz, rgb = read_cloud(longer / f"step{t:06d}_{view}.ply")
                np.testing.assert_array_equal(xyz, cloud[:, :3])
                np.testing.assert_allclose(rgb, cloud[:, 3:], atol=1 / 255)
    finally:
        raw.close()


def test_droid_episode_shows_what_fp3_convert_writes(tmp_path, svo_pyzed) -> None:  # noqa: F811
    from fp3.data.convert import ConvertSettings, convert_episode
    from fp3.data.replay import ProcessedEpisodeReplay, browse

    ep_dir = build_droid_episode(
        tmp_path / "droid/success/2023-02-16/Thu_Feb_16_16:27:00_2023", n=5, idle=(1,)
    )
    out = tmp_path / "out.h5"
    convert_episode(ep_dir, out, settings=ConvertSettings(perception=SMALL))
    found = browse(tmp_path / "droid", perception=SMALL)
    (entry,) = found.entries
    assert found.kind == "folder" and entry.success is True
    raw, done = entry.open(), ProcessedEpisodeReplay(out)
    try:
        assert raw.length == 5 and done.length == 4  # the converter dropped the idle step 1
        assert "DROID's layout" in raw.summary and "svo" in raw.summary
        for t_raw, t_done in ((0, 0), (2, 1), (4, 3)):
            a, b = raw.step(t_raw), done.step(t_done)
            for role in ("wrist", "third_person"):
                np.testing.assert_allclose(a.clouds[role], b.clouds[role], atol=2e-3)
            assert a.joint_positions is not None and a.joint_positions.shape == (7,)
    finally:
        raw.close()
        done.close()


def test_browse_lists_each_kind_of_input(demos, tmp_path) -> None:
    from fp3.data.convert import run_convert
    from fp3.data.errors import EpisodeFormatError
    from fp3.data.replay import browse

    root, (good, _) = demos
    one = browse(good, perception=SMALL)
    assert one.kind == "raw" and [e.success for e in one.entries] == [True]
    folder = browse(root, perception=SMALL)
    assert folder.kind == "folder" and [e.success for e in folder.entries] == [False, True]  # sorted paths
    assert all(not e.name.startswith("/") for e in folder.entries)
    assert browse(good / "trajectory.h5", perception=SMALL).kind == "raw"

    s = run_convert(root, tmp_path / "out", workers=1, progress=False, include_failure=True)
    assert s.converted == 2, s.failed
    manifest = browse(tmp_path / "out" / "manifest.json", perception=SMALL)
    assert manifest.kind == "processed" and len(manifest.entries) == 2
    assert browse(tmp_path / "out", perception=SMALL).kind == "processed"
    (file,) = (tmp_path / "out").rglob("success/*/*/trajectory_pcd.h5")
    single = browse(file, perception=SMALL)
    ep = single.entries[0].open()
    try:
        assert single.kind == "processed" and ep.length == 6 and ep.step(0).clouds["wrist"].shape == (4000, 6)
    finally:
        ep.close()

    # an eval folder: the trials' rollouts with their success flags, found again after the folder moved
    ev = tmp_path / "ev"
    shutil.copytree(root, ev / "rollouts")
    moved = sorted(p for p in (ev / "rollouts").rglob("trajectory.h5"))
    records = [
        {
            "setting": "in_domain",
            "scene_id": "s0",
            "trial": i,
            "success": i == 0,
            "rollout": f"/gone/rollouts/{rel}",
        }
        for i, rel in enumerate(str(p.parent.relative_to(ev / "rollouts")) for p in moved)
    ]
    (ev / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    found = browse(ev, perception=SMALL)
    assert found.kind == "eval" and [e.name for e in found.entries] == [
        "in_domain s0 trial 0",
        "in_domain s0 trial 1",
    ]
    assert [e.success for e in found.entries] == [True, False]  # the trial's flag, not the folder's
    ep = found.entries[0].open()
    try:
        assert ep.success is True and "eval trial" in ep.summary
    finally:
        ep.close()

    (tmp_path / "empty").mkdir()
    with pytest.raises(EpisodeFormatError, match="no episodes"):
        browse(tmp_path / "empty", perception=SMALL)
    (tmp_path / "bare_eval").mkdir()
    (tmp_path / "bare_eval" / "trials.jsonl").write_text(json.dumps({"rollout": ""}) + "\n")
    with pytest.raises(EpisodeFormatError, match="record-rollouts"):
        browse(tmp_path / "bare_eval", perception=SMALL)
    with pytest.raises(FileNotFoundError):
        browse(tmp_path / "missing", perception=SMALL)


def test_perception_comes_from_the_checkpoint_the_eval_record_or_the_flags(tmp_path) -> None:
    from fp3.checkpoints import shipped_checkpoint
    from fp3.commands.view import Config, perception_for

    assert perception_for(Config(path=str(tmp_path)))[0] == PerceptionConfig()
    shipped = perception_for(Config(path=str(tmp_path), checkpoint=str(shipped_checkpoint())))[0]
    assert shipped.n_points == 256 and shipped.crop_min == (-1.0, -1.0, 0.01)  # its extra.json
    (tmp_path / "policy.json").write_text(json.dumps({"checkpoint": "c", "perception": {"n_points": 99}}))
    cfg, origin = perception_for(Config(path=str(tmp_path), crop_max=(0.9, 0.9, 0.9)))
    assert (cfg.n_points, cfg.crop_max) == (99, (0.9, 0.9, 0.9)) and "--crop-max given" in origin


def test_fp3_view_serves_the_page_and_exits(demos) -> None:
    root, _ = demos
    port = free_port()
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "fp3.cli", "view", str(root), "--port", str(port), "--max-seconds", "600"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env
    )
    try:
        lines = []
        while not any(line.startswith("viewer: ") for line in lines):
            line = proc.stdout.readline()
            assert line, "fp3 view exited before printing its URL:\n" + "".join(lines)
            lines.append(line)
        assert f"viewer: http://127.0.0.1:{port}" in "".join(lines)
        assert "2 episode(s) (folder; 1 success, 1 failure)" in "".join(lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=120) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        proc.terminate()  # SIGTERM: a clean exit
        assert proc.wait(timeout=120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    bad = subprocess.run(
        [sys.executable, "-m", "fp3.cli", "view", str(root / "missing")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=600,
        check=False,
    )
    assert bad.returncode == 2 and bad.stderr.strip().startswith("fp3 view: ") and "missing" in bad.stderr


@pytest.fixture(scope="module")
def shipped_eval(tmp_path_factory):
    """``fp3 eval`` of the shipped checkpoint, 2 trials of 1 s with their rollouts recorded, and every chunk
    the policy returned (with the clouds it was given)."""
    from fp3.checkpoints import shipped_checkpoint
    from fp3.commands.eval import Config, main
    from fp3.runner import FP3ChunkPolicy

    out = tmp_path_factory.mktemp("view_eval") / "ev"
    chunks = []
    original = FP3ChunkPolicy.predict_chunk

    def recording(self, history, instruction):
        chunk = original(self, history, instruction)
        chunks.append(chunk)
        return chunk

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(FP3ChunkPolicy, "predict_chunk", recording)
        rc = main(
            Config(
                checkpoint=str(shipped_checkpoint()),
                zero_language=True,
                trials=2,
                trials_per_scene=2,
                settings=("in_domain",),
                max_seconds=1.0,
                record_rollouts=True,
                device="cpu",
                out=str(out),
            )
        )
    assert rc == 0
    return out, chunks


@pytest.mark.slow
def test_rollout_clouds_and_chunks_are_the_policys(shipped_eval) -> None:
    """At each step a chunk was predicted from, the viewer's clouds are the policy's input, exactly; the chunk
    drawn is the one it returned."""
    from fp3.checkpoints import shipped_checkpoint
    from fp3.commands.view import Config, perception_for
    from fp3.data.replay import browse
    from fp3.model.config import ModelConfig

    out, chunks = shipped_eval
    perception, origin = perception_for(Config(path=str(out)))
    assert perception.n_points == 256 and "clean_table_twin" in origin
    found = browse(out, perception=perception, perception_origin=origin)
    assert found.kind == "eval" and len(found.entries) == 2
    to = ModelConfig.from_json((shipped_checkpoint() / "config.json").read_text()).obs_horizon
    k = 0
    for entry in found.entries:
        ep = entry.open()
        try:
            assert ep.rollout and ep.length == 15 and ep.instruction == "put the paper ball into the bin"
            obs_steps = sorted(set(ep._policy["chunk_obs_step"].tolist()))
            assert obs_steps == [0, 8]  # sync: a chunk every 8 ticks
            for s in obs_steps:
                policy_chunk = chunks[k]
                k += 1
                step = ep.step(s)
                assert set(step.clouds) == set(policy_chunk.clouds) == {"wrist", "third_person"}
                for role, cloud in policy_chunk.clouds.items():
                    np.testing.assert_array_equal(
                        step.clouds[role], cloud, err_msg=f"{entry.name} {role} {s}"
                    )
                np.testing.assert_allclose(step.chunk.T_base_flange, policy_chunk.T_base_flange, atol=1e-12)
                np.testing.assert_allclose(step.chunk.gripper, policy_chunk.gripper, atol=1e-12)
            later = ep.step(5)
            assert later.chunk.executed == to - 1 + 5 and later.chunk.chunk_id == 1  # index To-1+5 of chunk 1
        finally:
            ep.close()
    assert k == len(chunks) == 4


@pytest.mark.browser
@pytest.mark.slow
def test_browser_plays_a_shipped_checkpoint_rollout(shipped_eval) -> None:
    from browser_geometry import project_to_page
    from PIL import Image

    from fp3.commands.view import Config, build_viewer
    from viewer.browser import HeadlessBrowser, find_chromium

    if find_chromium() is None:
        pytest.skip("chromium is not installed (scripts/test.sh installs it)")
    out, _ = shipped_eval
    viewer = build_viewer(Config(path=str(out), port=free_port()))
    viewer.start()
    shots = os.environ.get("FP3_VIEWER_SHOTS")

    def shot(name: str) -> np.ndarray:
        img = Image.open(io.BytesIO(browser.screenshot())).convert("RGB")
        if shots:
            img.save(os.path.join(shots, f"view_{name}.png"))
        return np.asarray(img).astype(int)

    try:
        with HeadlessBrowser(viewer.url, width=1280, height=800) as browser:
            deadline = time.monotonic() + 60
            while not viewer.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.1)
            (client,) = viewer.server.get_clients().values()
            browser.wait_for("document.querySelectorAll('canvas').length > 0")
            assert viewer.wait_until_ready(120) and viewer.wait_shown(0, 0, 60)
            text = browser.wait_for(
                "document.body.innerText.includes('put the paper ball') && "
                "document.body.innerText.includes('Step 0 / 14') && document.body.innerText"
            )
            assert "FAILURE" in text or "SUCCESS" in text
            time.sleep(2.0)
            first = shot("step0")
            h, w = first.shape[:2]

            # the clouds: hide both and the pixels that change are where the clouds project
            step0 = viewer._step(0)
            for box in viewer._camera_boxes.values():
                box.value = False
            time.sleep(2.0)
            bare = shot("step0_no_clouds")
            changed = np.abs(first - bare).sum(-1) > 60
            pts = np.concatenate([c[:, :3] for c in step0.clouds.values()])
            uv = project_to_page(pts, client, w, h)
            uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
            assert len(uv) > 0.5 * len(pts), "the clouds must be in view"
            near = np.zeros((h, w), bool)  # within 6 px of a projected cloud point
            iu, iv = np.round(uv).astype(int).T
            for du in range(-6, 7):
                for dv in range(-6, 7):
                    near[np.clip(iv + dv, 0, h - 1), np.clip(iu + du, 0, w - 1)] = True
            inside = (changed & near).sum()
            assert inside > 0.5 * len(uv), (
                f"hiding {len(uv)} cloud points changed only {inside} pixels near them"
            )
            assert (changed & ~near).sum() < 0.05 * inside, "pixels changed away from the clouds' points"
            for box in viewer._camera_boxes.values():
                box.value = True

            # the timeline: Play (clicked in the page) runs to the last step at 15 Hz; the robot moved
            drawn = viewer.steps_drawn
            t0 = time.monotonic()
            browser.click_button("Play")
            assert viewer.wait_shown(0, 14, 60), f"playback stopped at {viewer.shown}"
            elapsed = time.monotonic() - t0
            assert not viewer.playing
            assert elapsed > 14 / 15 - 0.1, f"15 steps played in {elapsed:.2f} s, faster than 15 Hz"
            assert viewer.steps_drawn - drawn >= 2  # steps are skipped when drawing is slower than 15 Hz
            time.sleep(2.0)
            last = shot("step14")
            T0, T14 = viewer._step(0).T_base_flange, viewer._step(14).T_base_flange
            assert np.linalg.norm(T14[:3, 3] - T0[:3, 3]) > 0.05  # the policy moved the arm
            box_pts = np.stack([T0[:3, 3], T14[:3, 3]])
            uv = project_to_page(box_pts, client, w, h)
            u0, v0 = np.floor(uv.min(0)).astype(int) - 40
            u1, v1 = np.ceil(uv.max(0)).astype(int) + 40
            moved = (np.abs(last - first).sum(-1) > 60)[max(v0, 0) : v1, max(u0, 0) : u1].sum()
            assert moved > 1500, f"only {moved} pixels changed around the flange between steps 0 and 14"
            browser.wait_for("document.body.innerText.includes('Step 14 / 14')")

            # the episode list: Next episode opens trial 1 at its first step
            browser.click_button("Next episode")
            assert viewer.wait_shown(1, 0, 60)
            seed = json.loads((out / "trials.jsonl").read_text().splitlines()[1])["seed"]
            browser.wait_for(f"document.body.innerText.includes('seed {seed},')")  # trial 1's record
    finally:
        viewer.close()
