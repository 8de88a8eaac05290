"""fp3 convert: a twin episode converts, idle steps drop, corrupt inputs are skipped by path, runs resume,
shards split, DROID-layout (SVO-only) episodes convert, and language embeddings are cached per instruction."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from fakes.terminal import FakeTerminal
from test_raw_episode import build_droid_episode, svo_pyzed, write_episode  # noqa: F401 - svo_pyzed is a fixture

from fp3.data.convert import ConvertSettings, parse_shard, run_convert
from fp3.data.processed import ProcessedFile, cloud_key, read_manifest
from fp3.perception import PerceptionConfig
from robot.episode import EpisodeMetadata, RawEpisodeWriter

SMALL = ConvertSettings(perception=PerceptionConfig(n_points=64))


@pytest.fixture(scope="module")
def twin_episode(twin, tmp_path_factory):
    """Five steps recorded from the twin with the raw writer (the arm holds still, the ball rests)."""
    from robot import Action

    root = tmp_path_factory.mktemp("twin_raw")
    twin.reset()
    with twin.env() as env:
        w = RawEpisodeWriter.for_env(
            root, env, metadata=EpisodeMetadata(current_task="push the red ball", robot_serial_number="sim")
        )
        for _ in range(5):
            obs = env.observe()
            action = Action.hold(obs.robot)
            w.add_step(observation=obs, action=action)
            env.step(action)
        path = w.close(success=True)
    return root, path, twin.data.body("ball").xpos.copy(), twin.config.ball_radius


def test_twin_episode_converts(twin_episode, tmp_path):
    from robot.geometry import rotation_to_6d

    root, ep_path, ball, radius = twin_episode
    s = run_convert(root, tmp_path / "out", workers=1, progress=False)
    assert (s.converted, s.skipped, s.failed, s.frames) == (1, 0, [], 5)
    (entry,) = read_manifest(tmp_path / "out" / "manifest.json")
    from fp3.data.normalize import stats_beside

    stats = stats_beside(tmp_path / "out" / "manifest.json")  # saved with the dataset
    assert entry.lang == "push the red ball" and entry.train
    out = Path(entry.path)
    assert out == tmp_path / "out" / ep_path.relative_to(root) / "trajectory_pcd.h5"
    with h5py.File(out, "r") as f:
        for role in ("wrist", "third_person"):
            d = f[cloud_key(role)]
            assert d.shape == (5, 4000, 6) and d.dtype == np.float16
        tp = f[cloud_key("third_person")][4].astype(np.float32)
        assert (
            np.abs(np.linalg.norm(tp[:, :3] - ball, axis=1) - radius) < 0.005
        ).sum() >= 5  # the ball is in the cloud
        assert np.abs(tp[:, :3]).max() <= 1.0 + 1e-3
        assert f["action/abs_pos"].shape == (5, 3) and f["action/gripper_position"].shape == (5, 1)
        c = f["action/cartesian_position"][()]
        from scipy.spatial.transform import Rotation

        np.testing.assert_allclose(
            f["action/abs_rot_6d"][()], rotation_to_6d(Rotation.from_euler("xyz", c[:, 3:]).as_matrix())
        )
        acts = np.c_[f["action/abs_pos"][()], f["action/abs_rot_6d"][()], f["action/gripper_position"][()]]
        np.testing.assert_allclose(stats.action_min, acts.min(axis=0))
        np.testing.assert_allclose(stats.action_max, acts.max(axis=0))
        assert f["observation/lang_fixed/language_raw"][0] == b"push the red ball"
        assert "language_distilbert" not in f["observation/lang_fixed"]
        assert "raw instruction only" in f.attrs["fp3_language_embedding"]


def test_corrupt_input_is_skipped_by_path_and_the_run_resumes(tmp_path, capsys):
    raw = tmp_path / "raw"
    good = write_episode(raw, 4, idle=(1,), now=1_700_000_000)
    bad = write_episode(raw, 4, now=1_700_000_100)
    bad_frames = write_episode(raw, 4, now=1_700_000_200)
    data = (bad / "trajectory.h5").read_bytes()
    (bad / "trajectory.h5").write_bytes(data[: len(data) // 2])  # a truncated HDF5 file
    frames = bad_frames / "recordings/RGBD/wr01.h5"
    frames.write_bytes(frames.read_bytes()[:4000])
    out = tmp_path / "out"
    s = run_convert(raw, out, settings=SMALL, workers=2, progress=False)
    assert s.converted == 1 and s.frames == 3 and s.idle_dropped == 1
    failed = dict(s.failed)
    assert set(failed) == {str(bad), str(bad_frames)}
    assert "trajectory.h5" in failed[str(bad)] and "wr01.h5" in failed[str(bad_frames)]
    assert not (out / bad.relative_to(raw)).exists() or not any((out / bad.relative_to(raw)).iterdir())
    assert not (out / bad_frames.relative_to(raw) / "trajectory_pcd.h5").exists()
    assert not list(out.rglob(".*.tmp-*"))  # no half-written output
    assert [Path(e.path) for e in read_manifest(out / "manifest.json")] == [
        out / good.relative_to(raw) / "trajectory_pcd.h5"
    ]
    # resume: the good one is skipped, the bad ones are tried again and reported again
    s2 = run_convert(raw, out, settings=SMALL, workers=1, progress=False)
    assert (s2.converted, s2.skipped, len(s2.failed)) == (0, 1, 2)
    # other settings: converted again
    s3 = run_convert(
        raw,
        out,
        settings=ConvertSettings(perception=PerceptionConfig(n_points=32)),
        workers=1,
        progress=False,
    )
    assert (s3.converted, s3.skipped) == (1, 0)
    with ProcessedFile(out / good.relative_to(raw) / "trajectory_pcd.h5") as f:
        assert f.n_points == 32 and f.length == 3
    # the command prints the summary with the failing paths
    from fp3.commands.convert import Config, main

    rc = main(Config(input=str(raw), output=str(out), n_points=32, workers=1, progress=False))
    text = capsys.readouterr().out
    # episodes failed: the run says so in its exit status (1), after converting the rest
    assert rc == 1 and f"FAILED {bad}:" in text and "skipped (already converted) 1" in text


def test_shards_split_the_episodes(tmp_path):
    raw = tmp_path / "raw"
    eps = [write_episode(raw, 2, now=1_700_000_000 + 10 * i) for i in range(5)]
    seen = []
    for i in range(3):
        s = run_convert(
            raw, tmp_path / "out", settings=SMALL, workers=1, shard=(i, 3), progress=False, n_val=1
        )
        seen += [Path(e.path) for e in read_manifest(s.manifest)]
    assert sorted(seen) == sorted(tmp_path / "out" / e.relative_to(raw) / "trajectory_pcd.h5" for e in eps)
    from fp3.data.convert import merge_manifests

    merged = read_manifest(merge_manifests(tmp_path / "out"))
    assert len(merged) == 5 and sum(not e.train for e in merged) == 1
    # the merged statistics are those of the training episodes, computed again from scratch
    from fp3.data.dataset import FP3Dataset
    from fp3.data.normalize import stats_beside

    stats = stats_beside(tmp_path / "out" / "manifest.json")
    fresh = FP3Dataset(tmp_path / "out" / "manifest.json").stats
    np.testing.assert_allclose(stats.action_min, fresh.action_min)
    np.testing.assert_allclose(stats.action_max, fresh.action_max)
    assert parse_shard("3/64") == (3, 64)
    with pytest.raises(ValueError):
        parse_shard("64/64")


def test_droid_layout_episode_converts_dropping_idle_steps(tmp_path, svo_pyzed):  # noqa: F811 - the fixture
    raw = tmp_path / "droid"
    ep = build_droid_episode(raw / "success/2023-02-16/Thu_Feb_16_16:27:00_2023", n=5, idle=(1,))
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert (s.converted, s.frames, s.idle_dropped, s.failed) == (1, 4, 1, [])
    with ProcessedFile(tmp_path / "out" / ep.relative_to(raw) / "trajectory_pcd.h5") as f:
        assert f.length == 4 and f.instruction == "put the marker in the cup"
        assert json.loads(f._f.attrs["fp3_kept_steps"]) == [0, 2, 3, 4]
        tp = f.clouds("third_person", 0, 4)
        # exterior camera looks straight down from z = 0.9 at a wall 0.8 + 0.01 i away: z = 0.1 - 0.01 i
        np.testing.assert_allclose(tp[1, :, 2], 0.9 - 0.82, atol=2e-3)
        np.testing.assert_allclose(
            tp[0, :, 3:], np.broadcast_to([30 / 255, 20 / 255, 10 / 255], (64, 3)), atol=2e-3
        )


def test_language_embedding_is_encoded_once_per_instruction(tmp_path):
    raw = tmp_path / "raw"
    write_episode(raw, 2, task="wipe the table", now=1_700_000_000)
    write_episode(raw, 3, task="wipe the table", now=1_700_000_010)
    write_episode(raw, 2, task="open the drawer", now=1_700_000_020)
    calls = []

    def encode(text: str) -> np.ndarray:
        calls.append(text)
        return np.full(8, len(text), np.float32)

    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=2, text_encoder=encode, progress=False)
    assert s.converted == 3 and sorted(calls) == ["open the drawer", "wipe the table"]
    for e in read_manifest(tmp_path / "out" / "manifest.json"):
        with ProcessedFile(e.path) as f:
            np.testing.assert_array_equal(f.language_embedding(), np.full(8, len(e.lang), np.float32))
            assert f._f["observation/lang_fixed/language_distilbert"].shape == (f.length, 8)


CRASHING_PYZED = """
import os


class Camera:
    def open(self, init):
        os._exit(11)  # what a segfault in the ZED SDK looks like to the pool


class InitParameters:
    def set_from_svo_file(self, path):
        pass


class _Any:
    def __getattr__(self, name):
        return name


FLIP_MODE = DEPTH_MODE = UNIT = _Any()
"""


@pytest.mark.slow
def test_a_worker_that_dies_fails_only_its_episode(tmp_path, monkeypatch):
    fake = tmp_path / "fake_sdk" / "pyzed"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "sl.py").write_text(CRASHING_PYZED)
    monkeypatch.syspath_prepend(str(tmp_path / "fake_sdk"))  # the workers inherit sys.path
    monkeypatch.delitem(sys.modules, "pyzed", raising=False)
    monkeypatch.delitem(sys.modules, "pyzed.sl", raising=False)
    raw = tmp_path / "raw"
    good = [write_episode(raw, 2, now=1_700_000_000 + 10 * i) for i in range(3)]
    crasher = build_droid_episode(raw / "success/2023-02-16/Thu_Feb_16_16:27:00_2023", n=3)
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=2, progress=False)
    assert s.converted == 3
    assert [p for p, _ in s.failed] == [str(crasher)] and "worker process died" in s.failed[0][1]
    assert len(read_manifest(tmp_path / "out" / "manifest.json")) == len(good)


def test_progress_counts_episodes_on_a_terminal_and_is_quiet_elsewhere(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    for k in range(3):
        write_episode(raw, 4, idle=(1,), now=1_700_000_000 + 100 * k)
    term = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", term)
    s = run_convert(raw, tmp_path / "a", settings=SMALL, workers=1)
    assert (s.converted, s.frames) == (3, 9)
    drawn = [x.strip() for x in term.text.split("\r") if x.strip()]
    assert drawn[0].startswith("[convert] 1/3 episodes 33% | ") and ", ETA " in drawn[0]
    assert drawn[0].endswith("| 3 frames")
    assert drawn[-2].startswith("[convert] 3/3 episodes 100% | ") and drawn[-2].endswith("| 9 frames")
    assert drawn[-1].startswith("[convert] 3/3 episodes converted, 9 frames, ") and term.text.endswith("\n")
    # --no-progress: nothing at all; not a terminal (capsys's stderr): the summary line only
    term.text = ""
    run_convert(raw, tmp_path / "b", settings=SMALL, workers=1, progress=False)
    assert term.text == ""
    monkeypatch.undo()
    capsys.readouterr()
    run_convert(raw, tmp_path / "b", settings=SMALL, workers=1)
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("[convert] 0/0 episodes converted, 0 frames, 3 already converted, ")


def test_settings_record_the_outlier_removal_only_when_it_is_on():
    """Off (the default), the recorded settings are those of files converted before the option existed, so
    old and new files pass the dataset's same-settings check together; on, they round-trip."""
    from fp3.data.convert import _settings_from_json
    from fp3.perception import StatisticalOutlierConfig

    assert "outlier_removal" not in json.loads(SMALL.to_json())["perception"]
    assert _settings_from_json(SMALL.to_json()) == SMALL
    on = ConvertSettings(perception=PerceptionConfig(n_points=64, outlier_removal=StatisticalOutlierConfig()))
    assert json.loads(on.to_json())["perception"]["outlier_removal"] == {"nb_neighbors": 20, "std_ratio": 2.0}
    assert _settings_from_json(on.to_json()) == on
