"""DROID's data as DROID users hold it: every frame source (stereo MP4, MP4 + depth PNGs, SVO, RGB-D), the
geometry checks (K scaled or refused, depth units from the source, timestamp alignment, out-of-box flag),
metadata and camera choice, extrinsics overrides, joint-space episodes, and our episodes through mirrors of
DROID's own tools (droid/postprocessing/parse.py, droid/trajectory_utils/trajectory_reader.py and misc.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_raw_episode import (  # noqa: F401 - svo_pyzed is a fixture
    EXT1,
    EXT2,
    HAND,
    NATIVE_K,
    T_TP,
    build_droid_episode,
    make_action,
    make_obs,
    svo_pyzed,
)

from fp3.data.convert import ConvertSettings, convert_episode, run_convert
from fp3.data.errors import EpisodeFormatError
from fp3.data.frames import (
    FrameMismatchError,
    align_to_steps,
    scale_intrinsics,
    stereo_depth,
    write_depth_png,
    write_video,
)
from fp3.data.processed import ProcessedFile
from fp3.data.raw import RawEpisode
from fp3.perception import PerceptionConfig
from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter, panda_fk_jacobian, pose_to_droid6

SMALL = ConvertSettings(perception=PerceptionConfig(n_points=64))
K_NATIVE = np.array([[NATIVE_K["fx"], 0, NATIVE_K["cx"]], [0, NATIVE_K["fy"], NATIVE_K["cy"]], [0, 0, 1.0]])
EP = "success/2023-02-16/Thu_Feb_16_16:27:00_2023"


def smooth_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A grey-level texture with structure at several scales (survives mp4v, gives stereo something to match)."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float32)
    for cell in (2, 4, 8):
        small = rng.random((h // cell + 1, w // cell + 1), dtype=np.float32)
        acc += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.min()) / np.ptp(acc)
    return np.repeat((40 + 180 * acc).astype(np.uint8)[..., None], 3, axis=2)


def droid_without_svo(folder: Path, n: int = 5, **kw) -> Path:
    ep = build_droid_episode(folder, n=n, idle=(), **kw)
    shutil.rmtree(ep / "recordings" / "SVO")
    return ep


def pose6_of(T: np.ndarray) -> np.ndarray:
    return np.r_[T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz")]


def set_right_eyes(ep: Path, serial: str, baseline: float, *, left_right6: np.ndarray | None = None) -> None:
    """Give ``serial`` a right eye ``baseline`` m along its left eye's x axis, as DROID's _right extrinsics, or
    at ``left_right6`` (xyz + Euler xyz) in the left eye's frame."""
    T_lr = np.eye(4)
    T_lr[0, 3] = baseline
    if left_right6 is not None:
        T_lr[:3, :3] = Rotation.from_euler("xyz", left_right6[3:]).as_matrix()
        T_lr[:3, 3] = left_right6[:3]
    with h5py.File(ep / "trajectory.h5", "a") as f:
        left = f[f"observation/camera_extrinsics/{serial}_left"][()]
        right = []
        for v in left:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("xyz", v[3:]).as_matrix()
            T[:3, 3] = v[:3]
            right.append(pose_to_droid6(T @ T_lr))
        f[f"observation/camera_extrinsics/{serial}_right"][...] = np.asarray(right)


#: the right eye in the left eye's frame of two cameras in DROID's own droid/calibration/calibration_info.json
#: (each eye calibrated on its own): a ZED 2 (23404442, nominal 120 mm) and a ZED mini (19824535, 63 mm)
DROID_CALIBRATED_RIGHT_EYE = {
    "zed2": np.array([0.11441, -0.00073, -0.00353, 0.0011, 0.00096, 0.01426]),
    "zedmini": np.array([0.06418, 0.00569, -0.00072, 0.00663, -0.00194, 0.01067]),
}


# ------------------------------------------------------------------------------------------------ geometry


def test_k_is_scaled_to_the_frame_or_refused():
    K = scale_intrinsics(K_NATIVE, from_size=(1280, 720), to_size=(320, 180))
    # pixel-centre convention: f scales, c' = (c + 0.5) s - 0.5
    np.testing.assert_allclose(K, [[132.5, 0, 159.625], [0, 132.5, 89.625], [0, 0, 1]])
    with pytest.raises(EpisodeFormatError, match="cannot be a resize"):
        scale_intrinsics(K_NATIVE, from_size=(1280, 720), to_size=(320, 240))
    with pytest.raises(EpisodeFormatError, match="principal point"):
        scale_intrinsics(
            K_NATIVE, from_size=(320, 180), to_size=(320, 180)
        )  # a 1280x720 K said to be for 320x180


def write_rgbd(ep: Path, serial: str, depth: np.ndarray, *, units: str | None, n: int) -> None:
    p = ep / "recordings" / "RGBD" / f"{serial}.h5"
    p.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(p, "w") as f:
        f["rgb"] = np.full((n, *depth.shape, 3), 128, np.uint8)
        d = f.create_dataset("depth", data=np.broadcast_to(depth, (n, *depth.shape)))
        if units is not None:
            d.attrs["units"] = units


def test_droid_k_with_small_frames_gives_the_true_wall(tmp_path):
    """DROID's K is for 1280x720; 320x180 frames of a flat wall 1 m away must span x = +-(w/2)/f, not a
    quarter of it (the issue's [-0.72, -0.36] m)."""
    ep = droid_without_svo(tmp_path / EP)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 1.0, np.float32), units="m", n=5)
    with RawEpisode(ep) as raw:
        fr = raw.frame("third_person", 0)
        assert fr.source == "rgbd"
    from fp3.perception.cloud import backproject

    pts, _ = backproject(fr.depth, fr.K)
    half = 0.5 * 1280 / NATIVE_K["fx"]
    assert pts[:, 0].min() == pytest.approx(-half, abs=0.01) and pts[:, 0].max() == pytest.approx(
        half, abs=0.01
    )


def test_a_k_already_for_the_stored_frames_is_refused_not_scaled_again(tmp_path, capsys):
    """Issue 26: a DROID-layout file whose K is for its stored 320x180 frames (fx 174, principal point at
    their centre) was read as DROID's 1280x720 K and scaled again (fx 43.6), and the cloud came out four
    times too wide, unflagged. It is refused now, naming the option that says what K is for; with that
    option (fp3 convert --intrinsics-resolution 320 180) K is used as it is and the wall is where it is."""
    from fp3.commands.convert import Config, main
    from fp3.perception.cloud import backproject

    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=3)
    K_small = np.array([[174.0, 0.0, 159.5], [0.0, 174.0, 89.5], [0.0, 0.0, 1.0]])
    with h5py.File(ep / "trajectory.h5", "a") as f:
        for serial in (HAND, EXT1, EXT2):
            key = f"observation/camera_intrinsics/{serial}_left"
            f[key][...] = np.broadcast_to(K_small, f[key].shape)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 1.0, np.float32), units="m", n=3)
    with RawEpisode(ep) as r, pytest.raises(EpisodeFormatError) as info:
        r.frame("third_person", 0)
    said = str(info.value)
    assert "principal point (159.5, 89.5) is 38% of the image off the centre of the 1280x720" in said
    assert "--intrinsics-resolution 320 180" in said and "DROID's, K for 1280x720" in said
    with RawEpisode(ep, intrinsics_resolution=(320, 180)) as r:
        fr = r.frame("third_person", 0)
    np.testing.assert_allclose(fr.K, K_small)
    pts, _ = backproject(fr.depth, fr.K)
    assert pts[:, 0].max() == pytest.approx(160 / 174, abs=0.01)  # not 160 / 43.6 = 3.7 m
    # the command: refused (the episode FAILED, with why), then converted with the option
    base = dict(input=str(raw), output=str(tmp_path / "out"), n_points=64, workers=1, progress=False)
    assert main(Config(**base)) == 1
    assert "--intrinsics-resolution 320 180" in capsys.readouterr().out
    assert main(Config(**base, intrinsics_resolution=(320, 180))) == 0
    with ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as pf:
        assert json.loads(pf._f.attrs["fp3_flags"]) == []
    # the field of view tells a K for a smaller image too, when its principal point happens to fit
    with pytest.raises(EpisodeFormatError, match="150 deg horizontal field of view"):
        scale_intrinsics(
            [[174.0, 0, 639.5], [0, 174.0, 359.5], [0, 0, 1]], from_size=(1280, 720), to_size=(320, 180)
        )


def test_depth_units_come_from_the_source(tmp_path):
    ep = droid_without_svo(tmp_path / EP)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 600, np.uint16), units="mm", n=5)
    with RawEpisode(ep) as raw:
        np.testing.assert_allclose(raw.frame("third_person", 2).depth, 0.6)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 600, np.uint16), units=None, n=5)
    with RawEpisode(ep) as raw, pytest.raises(EpisodeFormatError, match="no 'units' attribute"):
        raw.frame("third_person", 2)
    # refused by the converter too, with the file named, and nothing written
    out = tmp_path / "out.h5"
    with pytest.raises(EpisodeFormatError, match="RGBD"):
        convert_episode(ep, out, settings=SMALL)
    assert not out.exists()


def test_alignment_by_timestamp_drops_and_counts():
    idx, how = align_to_steps([0, 66, 133, 200, 266], [0, 66, 200, 266, 333], n_steps=5, n_frames=5)
    assert how == "timestamps" and idx.tolist() == [0, 1, -1, 2, 3]
    idx, how = align_to_steps(None, None, n_steps=5, n_frames=4)  # DROID issue #54: one frame fewer
    assert how == "index" and idx.tolist() == [0, 1, 2, 3, -1]
    # a repeated stamp serves its steps in turn
    assert align_to_steps([5, 5, 9], [5, 5, 9], n_steps=3, n_frames=3)[0].tolist() == [0, 1, 2]


def test_svo_frames_whose_timestamp_does_not_match_are_dropped(tmp_path, svo_pyzed):  # noqa: F811 - fixture
    ep = build_droid_episode(tmp_path / "raw" / EP, n=5, idle=())
    meta = json.loads((ep / "recordings/SVO" / f"{EXT1}.svo").read_text())
    meta["stamps"] = [0, 66, 140, 198, 264]  # steps 2..4 were recorded at 132, 198, 264 ms: step 2 misses
    (ep / "recordings/SVO" / f"{EXT1}.svo").write_text(json.dumps(meta))
    with RawEpisode(ep) as raw:
        with pytest.raises(FrameMismatchError, match="140"):
            raw.frame("third_person", 2)
    s = run_convert(tmp_path / "raw", tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert (s.converted, s.frames, s.unmatched_dropped) == (1, 4, 1)
    assert s.sources == {"svo": 2}
    with ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as f:
        assert json.loads(f._f.attrs["fp3_kept_steps"]) == [0, 1, 3, 4]
        assert f._f.attrs["fp3_unmatched_steps"] == 1


def test_our_zed_episodes_svo_frames_are_found_by_the_sdks_stamp_between_frames_of_the_camera_rate(
    tmp_path,
    svo_pyzed,  # noqa: F811 - fixture
):
    """Our ZED driver grabs at the camera's rate on its own thread, so its SVO holds frames between the control
    steps. The writer stores the SDK's IMAGE stamp of each step's frame as ``frame_received`` (ms, as DROID does;
    ``estimated_capture`` that less the driver's latency), and the SVO source finds each step's frame by it,
    skipping the frames recorded in between; a step whose frame is missing from the SVO is a mismatch."""
    import dataclasses

    from robot import CameraFrame, CameraRole
    from robot.zed import ZedFrame

    base_ms, period_ms, latency_ns = 1_734_000_000_000, 33, 41_000_000
    n = 4
    w = RawEpisodeWriter(
        tmp_path,
        metadata=EpisodeMetadata(current_task="x"),
        cameras=[CameraSpec("tp01", "third_person"), CameraSpec("wr01", "wrist")],
    )
    for t in range(n):
        obs = make_obs(t)
        tp = obs.frames[CameraRole.THIRD_PERSON]
        # the step read SVO frame 2t + 1 (the camera at 30 fps, the loop at 15 Hz); the SDK stamps in ns
        sdk_ns = (base_ms + period_ms * (2 * t + 1)) * 1_000_000 + 654_321
        zed = ZedFrame(
            **{f.name: getattr(tp, f.name) for f in dataclasses.fields(CameraFrame)},
            received_ns=tp.timestamp_ns + latency_ns,
            sdk_timestamp_ns=sdk_ns,
        )
        frames = {**obs.frames, CameraRole.THIRD_PERSON: zed}
        w.add_step(observation=dataclasses.replace(obs, frames=frames), action=make_action(t))
    ep = w.close(success=True)
    stamps = [base_ms + period_ms * i for i in range(2 * n + 2)]
    stamps.remove(base_ms + period_ms * 5)  # step 2's frame was not recorded
    (ep / "recordings/SVO").mkdir(parents=True, exist_ok=True)
    (ep / "recordings/SVO/tp01.svo").write_text(
        json.dumps({"frames": len(stamps), "depth_m": 0.5, "stamps": stamps})
    )
    with h5py.File(ep / "trajectory.h5", "r") as f:
        received = f["observation/timestamp/cameras/tp01_frame_received"][:]
        capture = f["observation/timestamp/cameras/tp01_estimated_capture"][:]
        wrist = f["observation/timestamp/cameras/wr01_frame_received"][:]
    assert received.tolist() == [base_ms + period_ms * (2 * t + 1) for t in range(n)]
    assert (received - capture).tolist() == [41] * n
    assert wrist.tolist() == [
        make_obs(t).frames[CameraRole.WRIST].timestamp_ns // 1_000_000 for t in range(n)
    ]
    with RawEpisode(ep, frames="svo") as r:
        # the fake SDK's frame i is BGRA (10, 20, 30 + i): step t is frame 2t + 1, step 3 frame 6 (one lost)
        assert r.frame("third_person", 0).rgb[0, 0].tolist() == [31, 20, 10]
        assert r.frame("third_person", 1).rgb[0, 0].tolist() == [33, 20, 10]
        with pytest.raises(FrameMismatchError, match="frame 5 has"):
            r.frame("third_person", 2)
        assert r.frame("third_person", 3).rgb[0, 0].tolist() == [36, 20, 10]
        assert r.frame("third_person", 0).rgb[0, 0].tolist() == [31, 20, 10]  # back again (fp3 view's slider)


def test_svo_frames_in_order_do_not_seek_whatever_get_svo_position_counts(tmp_path, svo_pyzed):  # noqa: F811
    """StereoLabs' export samples (and DROID's svo2depth.py) read get_svo_position() after a grab as that
    frame's index; the fake returns frames read. The reader counts for itself: in order it never seeks, and a
    step back seeks to the right frame, under both readings."""
    from fp3.data.svo import SvoReader

    ep = build_droid_episode(tmp_path / EP, n=5, idle=())
    seeks = []
    cam = svo_pyzed.Camera
    original_seek = cam.set_svo_position
    cam.set_svo_position = lambda self, i: (seeks.append(i), original_seek(self, i))[1]
    for as_index in (False, True):
        if as_index:  # the samples' reading: the index of the frame just grabbed
            cam.get_svo_position = lambda self: max(self.grabbed, 0)
        seeks.clear()
        r = SvoReader(ep / "recordings/SVO" / f"{EXT1}.svo", resolution=(32, 18))
        got = [int(r.read(i)[0][0, 0, 0]) - 30 for i in (0, 1, 2, 3, 4, 2)]
        assert got == [0, 1, 2, 3, 4, 2] and seeks == [2], (as_index, seeks)
        r.close()


# ------------------------------------------------------------------------------------------------ MP4 sources


def stereo_pair(h: int, w: int, disparity: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A rectified pair of a fronto-parallel textured plane: the right image is the left shifted by d."""
    tex = smooth_texture(h, w + disparity, seed)
    return tex[:, :w], tex[:, disparity : disparity + w]


def test_stereo_depth_of_a_plane():
    K = scale_intrinsics(K_NATIVE, from_size=(1280, 720), to_size=(320, 180))
    left, right = stereo_pair(180, 320, 24)
    d = stereo_depth(left, right, K=K, baseline=0.12)
    z = K[0, 0] * 0.12 / 24
    valid = np.isfinite(d[:, 60:])  # the leftmost columns have no match in the right image
    assert valid.mean() > 0.9
    assert np.nanmedian(d) == pytest.approx(z, rel=0.01)


def test_an_mp4_only_droid_episode_converts_with_stereo_depth(tmp_path):
    """Only recordings/MP4/<serial>-stereo.mp4 (DROID's raw release): depth from SGBM with the baseline of the
    _left/_right extrinsics, K scaled from 1280x720, the source named in the summary and the file."""
    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=3)
    for serial, base, d in ((HAND, 0.063, 16), (EXT1, 0.12, 24), (EXT2, 0.12, 24)):
        set_right_eyes(ep, serial, base)
        left, right = stereo_pair(180, 320, d, seed=len(serial))
        write_video(ep / "recordings/MP4" / f"{serial}-stereo.mp4", [np.concatenate([left, right], 1)] * 3)
    with RawEpisode(ep) as r:
        assert r.frame_source("third_person") == "stereo-mp4"
        assert r.stereo_baseline("third_person") == pytest.approx(0.12, abs=1e-9)
        fr = r.frame("third_person", 1)
        np.testing.assert_allclose(fr.K[0, 0], 132.5)
        assert np.nanmedian(fr.depth) == pytest.approx(132.5 * 0.12 / 24, rel=0.02)
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert (s.converted, s.frames, s.failed) == (1, 3, []), s.lines()
    assert s.sources == {"stereo-mp4": 2} and any("stereo-mp4 2" in line for line in s.lines())
    with ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as f:
        assert json.loads(f._f.attrs["fp3_frame_sources"]) == {
            "wrist": "stereo-mp4",
            "third_person": "stereo-mp4",
        }
        tp = f.clouds("third_person", 0, 3)
        # the exterior camera looks straight down from z = 0.9 at the plane 0.6625 m away
        assert np.median(tp[:, :, 2]) == pytest.approx(0.9 - 132.5 * 0.12 / 24, abs=0.01)


def test_droid_stereo_baseline_is_the_cameras_not_its_noisy_eye_calibration(tmp_path):
    """DROID calibrates each eye on its own: its calibration_info.json puts a ZED 2's eyes 114.4 mm apart (120
    mm) and a ZED mini's 64.2 mm (63 mm). Its stereo MP4 is rectified at the factory baseline, so depth uses the
    camera's (4.7 % nearer otherwise); extrinsics too far from it (another camera) are refused unless the
    baseline is given."""
    ep = droid_without_svo(tmp_path / EP, n=2)
    set_right_eyes(ep, EXT1, 0.12, left_right6=DROID_CALIBRATED_RIGHT_EYE["zed2"])
    set_right_eyes(ep, HAND, 0.063, left_right6=DROID_CALIBRATED_RIGHT_EYE["zedmini"])
    left, right = stereo_pair(180, 320, 24)
    write_video(ep / "recordings/MP4" / f"{EXT1}-stereo.mp4", [np.concatenate([left, right], 1)] * 2)
    with RawEpisode(ep) as r:
        assert r.stereo_baseline("third_person") == 0.12 and r.stereo_baseline("wrist") == 0.063
        # the pair was made at 120 mm: the plane is at f B / d
        assert np.nanmedian(r.frame("third_person", 0).depth) == pytest.approx(132.5 * 0.12 / 24, rel=0.01)
    set_right_eyes(ep, EXT1, 0.05)  # a 50 mm camera (a ZED X Mini), not DROID's ZED 2
    with RawEpisode(ep) as r, pytest.raises(EpisodeFormatError, match="50.0 mm apart, not the 120 mm"):
        r.stereo_baseline("third_person")
    with RawEpisode(ep, stereo_baselines={EXT1: 0.0502}) as r:
        assert r.stereo_baseline("third_person") == 0.0502
    # the converter takes it (and keeps it in its settings), fp3 convert --stereo-baseline SERIAL=METRES too
    from fp3.commands.convert import Config, main
    from fp3.data.convert import _settings_from_json

    write_video(ep / "recordings/MP4" / f"{HAND}-stereo.mp4", [np.concatenate([left, right], 1)] * 2)
    with pytest.raises(EpisodeFormatError, match="50.0 mm apart"):
        convert_episode(ep, tmp_path / "a.h5", settings=SMALL)
    given = ConvertSettings(perception=PerceptionConfig(n_points=64), stereo_baselines=((EXT1, 0.05),))
    assert convert_episode(ep, tmp_path / "b.h5", settings=given)["frames"] == 2
    assert _settings_from_json(given.to_json()) == given
    assert "stereo_baselines" not in json.loads(SMALL.to_json())  # files converted before: same settings
    cfg = dict(input=str(ep), output=str(tmp_path / "out"), n_points=64, workers=1, progress=False)
    assert main(Config(**cfg, stereo_baseline=("nope",))) == 2
    assert main(Config(**cfg, stereo_baseline=(f"{EXT1}=0.05",))) == 0


def test_stereo_needs_a_rectified_pair(tmp_path):
    ep = droid_without_svo(tmp_path / EP, n=3)  # build_droid_episode's _right equals _left: no baseline
    left, right = stereo_pair(180, 320, 24)
    write_video(ep / "recordings/MP4" / f"{EXT1}-stereo.mp4", [np.concatenate([left, right], 1)] * 3)
    with RawEpisode(ep) as r, pytest.raises(EpisodeFormatError, match="rectified pair"):
        r.frame("third_person", 0)


def test_mp4_with_depth_pngs(tmp_path):
    """recordings/MP4/<serial>.mp4 (640x360) + recordings/Depth/<serial>/<i>.png (uint16 mm, 320x180): the
    colour is resized to the depth, K scaled twice, 0 is invalid; an 8-bit PNG is refused."""
    ep = droid_without_svo(tmp_path / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_video(ep / "recordings/MP4" / f"{serial}.mp4", [smooth_texture(360, 640)] * 3)
        for i in range(3):
            d = np.full((180, 320), 0.7 + 0.01 * i, np.float32)
            d[0, 0] = np.nan
            write_depth_png(ep / "recordings/Depth" / serial / f"{i}.png", d)
    with RawEpisode(ep, frames="mp4-depth") as r:
        fr = r.frame("third_person", 2)
        assert fr.source == "mp4-depth" and fr.rgb.shape == (180, 320, 3)
        np.testing.assert_allclose(fr.depth[1:], 0.72, atol=5e-4)
        assert np.isnan(fr.depth[0, 0])
        np.testing.assert_allclose(
            fr.K, scale_intrinsics(K_NATIVE, from_size=(1280, 720), to_size=(320, 180))
        )
    import cv2

    cv2.imwrite(str(ep / "recordings/Depth" / EXT1 / "1.png"), np.full((180, 320), 7, np.uint8))
    with RawEpisode(ep, frames="mp4-depth") as r, pytest.raises(EpisodeFormatError, match="16-bit"):
        r.frame("third_person", 1)


def test_a_depth_png_of_metres_is_refused_and_a_cloud_at_the_camera_is_flagged(tmp_path):
    """Issue 26: a uint16 depth PNG holding metres (0.7 m -> 1) read as DROID's millimetres put the whole cloud
    within a few mm of the camera, inside the crop box, so the out-of-box flag (which counts points inside it)
    said nothing. Such a PNG is refused; and any view whose depth lies mostly nearer than any ZED measures
    (here an RGB-D file that says "mm" of metres) is flagged."""
    import cv2

    ep = droid_without_svo(tmp_path / "png" / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_video(ep / "recordings/MP4" / f"{serial}.mp4", [smooth_texture(180, 320)] * 3)
        for i in range(3):
            metres = np.full((180, 320), 0.7 + 0.4 * i, np.float32)
            path = ep / "recordings/Depth" / serial / f"{i}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), np.round(metres).astype(np.uint16))
    with RawEpisode(ep, frames="mp4-depth") as r, pytest.raises(EpisodeFormatError) as info:
        r.frame("third_person", 0)
    assert "the PNG holds metres" in str(info.value) and "99 % of its depths are under 100" in str(info.value)
    raw = tmp_path / "rgbd"
    ep = droid_without_svo(raw / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.7, np.float32), units="mm", n=3)
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert s.converted == 1 and len(s.flagged) == 2, s.lines()
    assert all("within 0.1 m of the camera (median down to 0.7 mm)" in why for _, why in s.flagged)
    assert all("fewer than" not in why for _, why in s.flagged)  # the crop box flag did not see it


def test_mp4_frames_are_matched_by_droids_timestamps_json(tmp_path):
    """DROID's MP4Reader reads ``<video path minus .mp4>_timestamps.json`` (frame i's received time, ms) and
    drops a frame whose stamp is not the step's ``<serial>_frame_received``: ``<serial>_timestamps.json`` beside
    ``<serial>.mp4``, ``<serial>-stereo_timestamps.json`` beside the stereo MP4."""
    ep = droid_without_svo(tmp_path / EP, n=3)  # steps' frame_received: 0, 66, 132 ms
    for serial in (HAND, EXT1, EXT2):
        write_video(ep / "recordings/MP4" / f"{serial}.mp4", [smooth_texture(180, 320)] * 3)
        for i in range(3):
            write_depth_png(ep / "recordings/Depth" / serial / f"{i}.png", np.full((180, 320), 0.7))
        set_right_eyes(ep, serial, 0.063 if serial == HAND else 0.12)
        left, right = stereo_pair(180, 320, 24)
        write_video(ep / "recordings/MP4" / f"{serial}-stereo.mp4", [np.concatenate([left, right], 1)] * 3)
    (ep / "recordings/MP4" / f"{EXT1}_timestamps.json").write_text(json.dumps([0, 66, 140]))
    (ep / "recordings/MP4" / f"{EXT1}-stereo_timestamps.json").write_text(json.dumps([66, 132, 198]))
    with RawEpisode(ep, frames="mp4-depth") as r:
        assert r.alignment("third_person")[0].tolist() == [0, 1, -1]
        assert r.alignment("third_person")[1] == "timestamps"
        with pytest.raises(FrameMismatchError):
            r.frame("third_person", 2)
        assert r.alignment("wrist")[0].tolist() == [0, 1, 2] and r.alignment("wrist")[1] == "index"
    with RawEpisode(ep, frames="stereo-mp4") as r:
        assert r.alignment("third_person")[0].tolist() == [-1, 0, 1]  # the stereo file's own stamps


def test_depth_pngs_every_kth_frame_as_svo2depth_frequency_writes_them(tmp_path):
    """svo2depth.py names each PNG by its SVO frame (``svo_position``) and with ``frequency`` k writes only every
    k-th: the steps between have no depth and are dropped and counted, the others keep their own frame."""
    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=5)
    for serial in (HAND, EXT1, EXT2):
        write_video(ep / "recordings/MP4" / f"{serial}.mp4", [smooth_texture(180, 320)] * 5)
        for i in (0, 2, 4):
            write_depth_png(
                ep / "recordings/Depth" / serial / f"{i}.png", np.full((180, 320), 0.7 + 0.01 * i)
            )
    with RawEpisode(ep, frames="mp4-depth") as r:
        np.testing.assert_allclose(r.frame("third_person", 4).depth, 0.74, atol=5e-4)
        with pytest.raises(FrameMismatchError, match="3.png"):
            r.frame("third_person", 3)
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert (s.converted, s.frames, s.unmatched_dropped) == (1, 3, 2)
    with ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as f:
        assert json.loads(f._f.attrs["fp3_kept_steps"]) == [0, 2, 4]


def test_depth_pngs_as_droids_svo2depth_writes_them_are_refused(tmp_path):
    """DROID's svo2depth.py opens the SVO with coordinate_units = MILLIMETER, then writes
    ``(depth * 1000).astype(np.uint16)``: micrometres wrapped modulo 2**16, which nothing can undo, and which
    can look plausible (0.721 m -> 104 "mm"; the crop-box flag misses such frames). A scene's wrapped depths
    spread over the whole uint16 range, far past a ZED's 40 m: refused, naming the script; the same scene in
    millimetres converts."""
    import cv2

    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=2)
    ramp = np.tile(np.linspace(500.0, 1500.0, 320, dtype=np.float32), (180, 1))  # a tilted plane, 0.5-1.5 m
    for serial in (HAND, EXT1, EXT2):
        write_video(ep / "recordings/MP4" / f"{serial}.mp4", [smooth_texture(180, 320)] * 2)
        for i in range(2):
            with np.errstate(invalid="ignore"):
                png = (ramp * 1000).astype(np.uint16)  # svo2depth.py's line, on the SDK's millimetres
            (ep / "recordings/Depth" / serial).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(ep / "recordings/Depth" / serial / f"{i}.png"), png)
    with RawEpisode(ep, frames="mp4-depth") as r, pytest.raises(EpisodeFormatError, match="svo2depth.py"):
        r.frame("third_person", 0)
    s = run_convert(raw, tmp_path / "bad", settings=SMALL, workers=1, progress=False)
    assert s.converted == 0 and "beyond 40 m" in s.failed[0][1], s.lines()
    for serial in (HAND, EXT1, EXT2):
        for i in range(2):
            write_depth_png(ep / "recordings/Depth" / serial / f"{i}.png", ramp / 1000)
    with RawEpisode(ep, frames="mp4-depth") as r:
        np.testing.assert_allclose(r.frame("third_person", 0).depth, ramp / 1000, atol=5e-4)
    assert run_convert(raw, tmp_path / "good", settings=SMALL, workers=1, progress=False).converted == 1


def test_auto_prefers_the_best_source_and_a_named_source_must_exist(tmp_path):
    ep = droid_without_svo(tmp_path / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.8, np.float32), units="m", n=3)
        left, right = stereo_pair(180, 320, 24)
        write_video(ep / "recordings/MP4" / f"{serial}-stereo.mp4", [np.concatenate([left, right], 1)] * 3)
    with RawEpisode(ep) as r:
        assert r.frame_source("wrist") == "rgbd"
    with RawEpisode(ep, frames="stereo-mp4") as r:
        assert r.frame_source("wrist") == "stereo-mp4"
    with RawEpisode(ep, frames="mp4-depth") as r, pytest.raises(EpisodeFormatError, match="no mp4-depth"):
        r.frame("wrist", 0)


def test_an_episode_without_frames_names_what_it_looked_for(tmp_path):
    ep = droid_without_svo(tmp_path / EP, n=3)
    with RawEpisode(ep) as r:
        assert r.frame_source("wrist") == "none"
        with pytest.raises(EpisodeFormatError, match="stereo.mp4"):
            r.frame("wrist", 0)


# ------------------------------------------------------------------------------------------------ metadata, cameras


def test_metadata_names_the_cameras_and_third_person_picks_ext2(tmp_path):
    ep = droid_without_svo(tmp_path / EP, n=3, task="")
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.8, np.float32), units="m", n=3)
    md = {
        "uuid": "LAB+abc+2023-02-16-16h-27m-00s",
        "lab": "LAB",
        "wrist_cam_serial": HAND,
        "ext1_cam_serial": EXT2,
        "ext2_cam_serial": EXT1,
        "current_task": "open the drawer",
        "success": True,
    }
    (ep / f"metadata_{md['uuid']}.json").write_text(json.dumps(md))
    with RawEpisode(ep) as r:
        assert r.cameras == {"wrist": HAND, "third_person": EXT2}  # ext1 as the metadata says, not by serial
        assert r.instruction == "open the drawer" and r.metadata["lab"] == "LAB"
    with RawEpisode(ep, third_person="ext2") as r:
        assert r.cameras["third_person"] == EXT1
    (ep / f"metadata_{md['uuid']}.json").unlink()
    with RawEpisode(ep, third_person="ext2") as r:
        assert r.cameras["third_person"] == EXT2  # without metadata: exterior serials sorted (parse.py)
    with pytest.raises(EpisodeFormatError, match="no exterior camera"):
        RawEpisode(ep, third_person="nope")


def test_extrinsics_override_replaces_the_files_per_episode_and_serial(tmp_path):
    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.8, np.float32), units="m", n=3)
    moved = T_TP.copy()
    moved[:3, 3] += [0.0, 0.2, 0.0]
    override = tmp_path / "extrinsics.json"
    override.write_text(
        json.dumps({ep.name: {EXT1: pose_to_droid6(moved).tolist()}, "other": {EXT1: [0] * 6}})
    )
    s0 = run_convert(raw, tmp_path / "a", settings=SMALL, workers=1, progress=False)
    s1 = run_convert(
        raw,
        tmp_path / "b",
        settings=ConvertSettings(perception=PerceptionConfig(n_points=64), extrinsics_override=str(override)),
        workers=1,
        progress=False,
    )
    assert s0.converted == s1.converted == 1
    with (
        ProcessedFile(tmp_path / "a" / EP / "trajectory_pcd.h5") as a,
        ProcessedFile(tmp_path / "b" / EP / "trajectory_pcd.h5") as b,
    ):
        from fp3.data.processed import VIEW_NAMES

        key = f"observation/camera/extrinsics/{VIEW_NAMES['third_person']}"
        np.testing.assert_allclose(b._f[key][()], np.tile(pose6_of(moved), (3, 1)), atol=1e-12)
        np.testing.assert_allclose(a._f[key][()], np.tile(pose6_of(T_TP), (3, 1)), atol=1e-12)
        # the wall seen from the moved camera starts 0.2 m further along y (its other edge is cut by the box)
        ya, yb = a.clouds("third_person", 0, 1)[0, :, 1], b.clouds("third_person", 0, 1)[0, :, 1]
        assert yb.min() - ya.min() == pytest.approx(0.2, abs=0.02)
        assert json.loads(b._f.attrs["fp3_extrinsics"]) == {"wrist": "file", "third_person": "override"}
        np.testing.assert_allclose(a.clouds("wrist", 0, 1), b.clouds("wrist", 0, 1))


def test_joint_space_episode_gets_cartesian_actions_from_forward_kinematics(tmp_path):
    ep = droid_without_svo(tmp_path / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.8, np.float32), units="m", n=3)
    q = np.array([[0.0, -0.6, 0.0, -2.4, 0.0, 1.9, 0.7], [0.1, -0.5, 0.1, -2.3, 0.1, 1.8, 0.6], [0.2] * 7])
    with h5py.File(ep / "trajectory.h5", "a") as f:
        del f["action/cartesian_position"]
        f["action/joint_position"][...] = q
    with RawEpisode(ep) as r:
        assert r.action_space == "joint_position"
        np.testing.assert_allclose(r.action_cartesian_position[1], pose_to_droid6(panda_fk_jacobian(q[1])[0]))
    assert convert_episode(ep, tmp_path / "o.h5", settings=SMALL)["frames"] == 3


def test_numpy_panda_kinematics_match_the_twins_model():
    from robot.kinematics import default_kinematics

    kin = default_kinematics()
    for q in np.random.default_rng(0).uniform(-1.5, 1.5, (3, 7)):
        T, J = panda_fk_jacobian(q)
        np.testing.assert_allclose(T, kin.forward(q), atol=1e-6)
        np.testing.assert_allclose(J, kin.jacobian(q), atol=1e-6)


def test_a_cloud_outside_the_box_for_most_frames_is_flagged(tmp_path):
    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        # 600 (mm) read as metres would put the cloud 600 m away: here, a file that says "m" for such values
        write_rgbd(ep, serial, np.full((180, 320), 600.0, np.float32), units="m", n=3)
    s = run_convert(raw, tmp_path / "out", settings=SMALL, workers=1, progress=False)
    assert s.converted == 1 and len(s.flagged) == 2
    assert any(line.startswith("FLAGGED") and "crop box" in line for line in s.lines())
    with ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as f:
        assert len(json.loads(f._f.attrs["fp3_flags"])) == 2


# ------------------------------------------------------------------------------------------------ DROID's tools


def droid_parse_timestamp(trajectory_dir: Path) -> str:
    """droid/postprocessing/parse.py ``parse_timestamp``: the folder name as an asctime, else AssertionError
    (which stages.py does not catch)."""
    from datetime import datetime

    for pattern in (
        "%a_%b__%d_%H:%M:%S_%Y",
        "%a_%b_%d_%H:%M:%S_%Y",
        "%a_%b__%d_%H_%M_%S_%Y",
        "%a_%b_%d_%H_%M_%S_%Y",
    ):
        try:
            return datetime.strptime(trajectory_dir.name, pattern).strftime("%Y-%m-%d-%Hh-%Mm-%Ss")
        except ValueError:
            continue
    raise AssertionError(f"Invalid Directory `{trajectory_dir}` -- check timestamp format!")


def droid_parse_trajectory(
    data_dir: Path,
    trajectory_dir: Path,
    uuid: str = "LAB+abcd1234+2023-02-16-16h-27m-00s",
    lab: str = "LAB",
    user: str = "Jane Doe",
    user_id: str = "abcd1234",
    timestamp: str = "2023-02-16-16h-27m-00s",
    *,
    strict: bool = False,
) -> tuple[bool, dict | None]:
    """droid/postprocessing/parse.py ``parse_trajectory`` with schema.py's ``TRAJECTORY_SCHEMA`` in its order,
    line by line: the reads inside the ``try``, the same caught exceptions (so a ``ValueError`` of
    ``int(scene_id)`` or of ``relative_to``, an ``IndexError`` of a third exterior camera propagates, as
    there), the record's keys (the path placeholders are None until DROID's SVO -> MP4 stage fills them)."""
    try:
        with h5py.File(trajectory_dir / "trajectory.h5", "r") as h5:
            assert "action" in h5.keys(), "Incomplete HDF5 file; no actual trajectory data logged!"
            record, attrs, length = {}, h5.attrs, int(h5["action"]["joint_position"].shape[0])
            exts = ["ext1", "ext2"]
            types, extr = h5["observation"]["camera_type"], h5["observation"]["camera_extrinsics"]
            c2e = {
                "wrist" if types[serial][0] == 0 else exts.pop(0): {
                    "serial": serial,
                    "extrinsics": extr[f"{serial}_left"][0],
                }
                for serial in sorted(types.keys())
            }
            hdf5_path = str(trajectory_dir.relative_to(data_dir) / "trajectory.h5")
            record["uuid"], record["lab"], record["user"], record["user_id"] = uuid, lab, user, user_id
            record["date"], record["timestamp"], record["hdf5_path"] = timestamp[:10], timestamp, hdf5_path
            record["building"] = attrs.get("building", "N/A")
            record["scene_id"] = int(attrs.get("scene_id", -1))
            record["success"] = bool(attrs["success"]) if "success" in attrs else None
            record["robot_serial"] = attrs.get("robot_serial_number", "unknown")
            record["droid_version"] = str(attrs.get("version_number", "-1.0"))
            record["current_task"] = attrs["current_task"]
            record["trajectory_length"] = length
            for k in ("wrist", "ext1", "ext2"):
                record[f"{k}_cam_serial"] = c2e[k]["serial"]
            for k in ("wrist", "ext1", "ext2"):
                record[f"{k}_cam_extrinsics"] = c2e[k]["extrinsics"].tolist()
            for k in (
                "wrist_svo",
                "wrist_mp4",
                "ext1_svo",
                "ext1_mp4",
                "ext2_svo",
                "ext2_mp4",
                "left_mp4",
                "right_mp4",
            ):
                record[f"{k}_path"] = None
            return True, record
    except (AssertionError, KeyError, OSError, RuntimeError):
        if strict:  # the tests' window on where it failed; DROID returns this
            raise
        return False, None


def droid_parse(root: Path, ep: Path) -> tuple[bool, dict | None]:
    """stages.py's order for one episode of the lab folder ``root``: ``parse_timestamp``, then
    ``parse_trajectory`` with the uuid ``<lab>+<user_id>+<timestamp>``."""
    ts = droid_parse_timestamp(ep)
    return droid_parse_trajectory(root, ep, uuid=f"LAB+abcd1234+{ts}", timestamp=ts)


def droid_reader_timesteps(path: Path) -> list[dict]:
    """droid/trajectory_utils/trajectory_reader.py: get_hdf5_length asserts one length, then per-index dicts."""

    def length(g):
        n = None
        for k in g.keys():
            m = length(g[k]) if isinstance(g[k], h5py.Group) else len(g[k])
            assert n is None or m == n, k
            n = m
        return n

    def load(g, i):
        return {k: load(g[k], i) if isinstance(g[k], h5py.Group) else g[k][i] for k in g.keys()}

    with h5py.File(path, "r") as f:
        return [load(f, i) for i in range(length(f))]


def write_droid_rig_episode(root: Path, metadata: EpisodeMetadata, n: int = 4) -> Path:
    """An episode of ours from DROID's rig: a wrist ZED mini and two exterior ZED 2 (the second exterior sees
    what the first does: the frames are not what these tests look at)."""
    from robot import CameraRole

    cams = [
        CameraSpec("tp01", "third_person", baseline=0.12),
        CameraSpec("wr01", "wrist", baseline=0.063),
        CameraSpec("ex02", "exterior_2", baseline=0.12),
    ]
    w = RawEpisodeWriter(root, metadata=metadata, cameras=cams)
    for t in range(n):
        obs = make_obs(t)
        frames = {**obs.frames, "exterior_2": obs.frames[CameraRole.THIRD_PERSON]}
        poses = {**obs.T_base_cam, "exterior_2": T_TP}
        w.add_step(observation=type(obs)(obs.robot, frames, poses, obs.timestamp_ns), action=make_action(t))
    return w.close(success=True)


def test_our_episodes_pass_droids_parser_reader_and_replay(tmp_path):
    """With DROID's rig (wrist + two exterior ZEDs) our episode parses; every action space replay_trajectory
    can ask for is there; the _right eyes sit one baseline to the right."""
    ep = write_droid_rig_episode(
        tmp_path,
        EpisodeMetadata(current_task="stack the cups", scene_id="4242", user="Jane Doe", building="B1"),
    )
    ok, record = droid_parse(tmp_path, ep)
    assert ok, "DROID's parse_trajectory rejected the episode"
    assert record["scene_id"] == 4242 and record["hdf5_path"] == str(
        ep.relative_to(tmp_path) / "trajectory.h5"
    )
    assert (record["wrist_cam_serial"], record["ext1_cam_serial"], record["ext2_cam_serial"]) == (
        "wr01",
        "ex02",
        "tp01",
    )
    assert (
        record["trajectory_length"] == 4 and record["current_task"] == "stack the cups" and record["success"]
    )
    steps = droid_reader_timesteps(ep / "trajectory.h5")
    assert len(steps) == 4
    for step in steps:
        obs = step["observation"]
        for key in ("joint_positions", "gripper_position", "cartesian_position"):
            assert key in obs["robot_state"]
        assert "movement_enabled" in obs["controller_info"]
        for space in ("cartesian_position", "cartesian_velocity", "joint_position", "joint_velocity"):
            gripper = "gripper_velocity" if "velocity" in space else "gripper_position"
            np.concatenate([step["action"][space], [step["action"][gripper]]])  # replay_trajectory's action
    # the values follow DROID's create_action_dict: velocity = delta / DROID's per-step limits
    s1 = steps[1]
    lin = s1["action"]["cartesian_position"][:3] - s1["observation"]["robot_state"]["cartesian_position"][:3]
    np.testing.assert_allclose(s1["action"]["cartesian_velocity"][:3], lin / 0.075)
    grip = s1["action"]["gripper_position"] - s1["observation"]["robot_state"]["gripper_position"]
    assert s1["action"]["gripper_velocity"] == pytest.approx(grip / 0.25)
    # the joint target is one velocity-IK step (DROID's) towards the Cartesian target: to first order the
    # flange moves by the step's twist (here 10 mm and 0.1 rad, under DROID's 75 mm / 0.15 rad per step)
    q, q_next = s1["observation"]["robot_state"]["joint_positions"], s1["action"]["joint_position"]
    R_t = Rotation.from_euler("xyz", s1["action"]["cartesian_position"][3:])
    R_c = Rotation.from_euler("xyz", s1["observation"]["robot_state"]["cartesian_position"][3:])
    twist = np.r_[lin, (R_t * R_c.inv()).as_rotvec()]
    done = panda_fk_jacobian(q)[1] @ (q_next - q)  # damped (as DROID's IK is), so not exactly the twist
    assert np.dot(done, twist) / (np.linalg.norm(done) * np.linalg.norm(twist)) > 0.99
    assert np.linalg.norm(done) == pytest.approx(np.linalg.norm(twist), rel=0.1)
    np.testing.assert_allclose(s1["action"]["joint_velocity"], (q_next - q) / 0.2)
    with RawEpisode(ep) as r:
        assert r.stereo_baseline("third_person") == pytest.approx(0.12)
        assert r.stereo_baseline("wrist") == pytest.approx(0.063)
        assert r.cameras == {"wrist": "wr01", "third_person": "tp01"}
    with RawEpisode(ep, third_person="ext2") as r:
        assert r.cameras["third_person"] == "ex02"


def test_a_named_scene_passes_droids_parser_keeps_its_name_and_old_episodes_still_count(tmp_path):
    """DROID's schema runs int(scene_id) and does not catch its ValueError: our writer stores DROID's integer
    (droid_scene_id: the digits of a numeric name, else a hash of the name) and the name in fp3_scene_name;
    our reader and collection's resume count use the name, and read episodes from before (name in scene_id)."""
    from robot.episode import droid_scene_id
    from teleop.session import count_episodes

    md = dict(current_task="stack the cups", user="Jane Doe", extra={"task": "stack"})
    named = write_droid_rig_episode(tmp_path, EpisodeMetadata(scene_id="kitchen_counter", **md), n=2)
    ok, record = droid_parse(tmp_path, named)
    assert ok and record["scene_id"] == droid_scene_id("kitchen_counter") == 5774975158  # the documented hash
    assert 0 <= record["scene_id"] < 10**10  # DROID's range (np.random.randint(0, 1e10))
    numeric = write_droid_rig_episode(tmp_path, EpisodeMetadata(scene_id="0042", **md), n=2)
    assert droid_parse(tmp_path, numeric)[1]["scene_id"] == 42
    with RawEpisode(named) as a, RawEpisode(numeric) as b:
        assert (a.scene, b.scene) == ("kitchen_counter", "0042")
    # an episode written before: the name in scene_id; DROID's parser crashes on it, ours still reads it
    old = write_droid_rig_episode(tmp_path, EpisodeMetadata(**md), n=2)
    with h5py.File(old / "trajectory.h5", "a") as f:
        f.attrs["scene_id"] = "kitchen_counter"
    with pytest.raises(ValueError, match="invalid literal for int"):
        droid_parse(tmp_path, old)
    with RawEpisode(old) as r:
        assert r.scene == "kitchen_counter"
    # collection's resume counts by name, old and new alike
    assert count_episodes(tmp_path, "stack") == {"kitchen_counter": (2, 0), "0042": (1, 0)}


def test_episode_folders_are_named_as_droid_names_them(tmp_path):
    """DROID's data collector names the folder (and the ``time`` attribute) time.asctime().replace(" ", "_"),
    keeping asctime's padded day; a second episode started within the same second moves on by a second (a
    suffix would make DROID's parse_timestamp raise)."""
    import time

    now = time.mktime((2023, 2, 6, 16, 27, 0, 0, 0, -1))
    eps = []
    for _ in range(2):
        w = RawEpisodeWriter(tmp_path, metadata=EpisodeMetadata(current_task="x"), cameras=[], now=now)
        w.add_step(observation=type(make_obs(0))(make_obs(0).robot, {}, {}, 0), action=make_action(0))
        eps.append(w.close(success=True))
    assert [e.name for e in eps] == ["Mon_Feb__6_16:27:00_2023", "Mon_Feb__6_16:27:01_2023"]
    assert [droid_parse_timestamp(e) for e in eps] == ["2023-02-06-16h-27m-00s", "2023-02-06-16h-27m-01s"]
    with h5py.File(eps[1] / "trajectory.h5") as f:
        assert f.attrs["time"] == eps[1].name


def test_with_one_exterior_camera_droids_parser_needs_ext2(tmp_path):
    """DROID's schema reads ext1 and ext2 unconditionally: a one-exterior rig (ours) fails at
    ``ctype2extrinsics["ext2"]`` (KeyError, caught: "JSON Metadata Parse Error" in stages.py), whoever wrote
    the file; no honest file passes (camera_type must name two non-wrist cameras with _left extrinsics).
    DROID's reader and replay take the episode. Three exterior cameras crash it (exts.pop: IndexError)."""
    w = RawEpisodeWriter(
        tmp_path,
        metadata=EpisodeMetadata(current_task="x"),
        cameras=[CameraSpec("tp01", "third_person"), CameraSpec("wr01", "wrist")],
    )
    for t in range(2):
        w.add_step(observation=make_obs(t), action=make_action(t))
    ep = w.close(success=True)
    assert droid_parse(tmp_path, ep) == (False, None)
    with pytest.raises(KeyError, match="ext2"):
        droid_parse_trajectory(tmp_path, ep, strict=True)
    steps = droid_reader_timesteps(ep / "trajectory.h5")
    assert len(steps) == 2 and all("joint_position" in st["action"] for st in steps)
    with h5py.File(ep / "trajectory.h5", "r") as f:
        assert "action/joint_position" in f and f["observation/camera_type/tp01"][0] == 1
    # a third exterior camera: DROID's exts.pop(0) raises IndexError, which parse_trajectory does not catch
    ep3 = write_droid_rig_episode(tmp_path, EpisodeMetadata(current_task="x"), n=1)
    with h5py.File(ep3 / "trajectory.h5", "a") as f:
        f["observation/camera_type/ex03"] = f["observation/camera_type/ex02"][()]
        f["observation/camera_extrinsics/ex03_left"] = f["observation/camera_extrinsics/ex02_left"][()]
    with pytest.raises(IndexError):
        droid_parse(tmp_path, ep3)


def _record_twin(root: Path, scene, n: int = 3) -> Path:
    """A few steps of the twin recorded as `fp3 collect` records them (teleop/session.py: a CameraSpec per env
    camera, serial and role only), the arm holding still."""
    from robot.sim import Twin, TwinConfig
    from robot.types import Action

    with Twin(TwinConfig(scene=scene)) as twin, twin.env() as env:
        cams = [CameraSpec(serial=c.serial, role=c.role.value) for c in env.cameras]
        w = RawEpisodeWriter(
            root, metadata=EpisodeMetadata(current_task="put the ball in the bin"), cameras=cams
        )
        for _ in range(n):
            obs = env.observe()
            action = Action(T_base_flange=obs.robot.T_base_flange, gripper_position=0.0)
            env.step(action)
            w.add_step(observation=obs, action=action)
        truth = twin.world.T_base_cam("exterior_2") if scene.droid_rig else None
        return w.close(success=True), truth


def test_the_twins_droid_rig_episodes_pass_droids_parser(tmp_path):
    """Issue 26: the twin's recorded episodes failed DROID's parse_trajectory: its schema needs ext1 *and*
    ext2, and the twin had one exterior camera and no _right keys. With DROID's rig
    (SceneConfig(droid_rig=True)) the twin has DROID's second exterior ZED 2, rendered with each third-person
    frame and recorded beside it; every twin camera's frames carry the baseline of the ZED it stands in for,
    so the episode has DROID's six _left/_right eyes (its collector refuses fewer). The env and the policy
    still see two cameras."""
    from robot.sim import SceneConfig

    ep, truth = _record_twin(tmp_path / "rig", SceneConfig(droid_rig=True))
    ok, record = droid_parse(tmp_path / "rig", ep)
    assert ok, "DROID's parse_trajectory rejected the twin's episode"
    # DROID names the exterior cameras in serial order
    assert (record["wrist_cam_serial"], record["ext1_cam_serial"], record["ext2_cam_serial"]) == (
        "sim_wrist",
        "sim_exterior_2",
        "sim_third_person",
    )
    np.testing.assert_allclose(record["ext1_cam_extrinsics"], pose_to_droid6(truth), atol=1e-9)
    with h5py.File(ep / "trajectory.h5") as f:
        eyes = sorted(f["observation/camera_intrinsics"].keys())
        assert len(eyes) == 6 and all(k.endswith(("_left", "_right")) for k in eyes), eyes
        for serial, baseline in (("sim_third_person", 0.12), ("sim_exterior_2", 0.12), ("sim_wrist", 0.063)):
            left = f[f"observation/camera_extrinsics/{serial}_left"][0]
            right = f[f"observation/camera_extrinsics/{serial}_right"][0]
            assert np.linalg.norm(left[:3] - right[:3]) == pytest.approx(baseline)
    steps = droid_reader_timesteps(ep / "trajectory.h5")
    assert len(steps) == 3
    with RawEpisode(ep) as r:
        assert r.cameras == {"wrist": "sim_wrist", "third_person": "sim_third_person"}
        assert r.stereo_baseline("third_person") == pytest.approx(0.12)
        main = r.frame("third_person", 0)
        assert np.isfinite(main.depth).mean() > 0.5
    with RawEpisode(ep, third_person="sim_exterior_2") as r:
        fr = r.frame("third_person", 0)
        assert fr.rgb.shape == (180, 320, 3) and np.isfinite(fr.depth).mean() > 0.5
        assert np.abs(fr.rgb.astype(int) - main.rgb.astype(int)).mean() > 5  # its own view, not a copy
    # the default twin: one exterior camera, still refused by DROID's schema (ext2), now with _right keys
    ep1, _ = _record_twin(tmp_path / "one", SceneConfig(), n=1)
    assert droid_parse(tmp_path / "one", ep1) == (False, None)
    with h5py.File(ep1 / "trajectory.h5") as f:
        assert "observation/camera_extrinsics/sim_third_person_right" in f


def test_convert_command_frames_third_person_and_override_options(tmp_path, capsys):
    from fp3.commands.convert import Config, main
    from fp3.data.processed import VIEW_NAMES

    raw = tmp_path / "raw"
    ep = droid_without_svo(raw / EP, n=3)
    for serial in (HAND, EXT1, EXT2):
        write_rgbd(ep, serial, np.full((180, 320), 0.8, np.float32), units="m", n=3)
    base = dict(input=str(raw), output=str(tmp_path / "out"), n_points=64, workers=1, progress=False)
    assert main(Config(**base, frames="jpeg")) == 2
    assert "--frames must be one of auto, rgbd, svo, mp4-depth, stereo-mp4" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert main(Config(**base, extrinsics_override=str(tmp_path / "bad.json"))) == 2
    assert "must be a JSON object" in capsys.readouterr().err
    assert main(Config(**base, frames="rgbd", third_person="ext2")) == 0
    assert "frame sources (camera views): rgbd 2" in capsys.readouterr().out
    with (
        ProcessedFile(tmp_path / "out" / EP / "trajectory_pcd.h5") as f,
        h5py.File(ep / "trajectory.h5") as h,
    ):
        key = f"observation/camera/extrinsics/{VIEW_NAMES['third_person']}"
        got, want = f._f[key][()], h[f"observation/camera_extrinsics/{EXT2}_left"][()]
        np.testing.assert_allclose(
            got[:, :3], want[:, :3]
        )  # ext2's position; its Euler angles come back wrapped
        np.testing.assert_allclose(
            Rotation.from_euler("xyz", got[:, 3:]).as_matrix(),
            Rotation.from_euler("xyz", want[:, 3:]).as_matrix(),
            atol=1e-12,
        )


@pytest.mark.slow
def test_fp3_collect_with_droids_rig_writes_episodes_droids_parser_takes(tmp_path):
    """`fp3 collect --droid-rig`: the scripted twin demo is recorded with DROID's second exterior ZED 2 and
    passes DROID's parse_trajectory; without the switch the same collection does not (its schema needs ext2)."""
    from fp3.cli import main

    plan = tmp_path / "plan.toml"
    plan.write_text(
        'task = "clean_table"\ninstruction = "put the paper ball into the bin"\nn_scenes = 1\ndemos_per_scene = 1\n'
    )
    results = {}
    for name, extra in (("rig", ["--droid-rig"]), ("one", [])):
        root = tmp_path / name
        argv = ["collect", "--robot", "sim", "--teleop", "scripted", "--plan", str(plan), "--root", str(root)]
        assert main([*argv, "--yes", "--no-progress", *extra]) == 0
        (ep,) = [p.parent for p in (root / "success").rglob("trajectory.h5")]
        results[name] = droid_parse(root, ep)
    ok, record = results["rig"]
    assert (
        ok
        and record["ext2_cam_serial"] == "sim_third_person"
        and record["ext1_cam_serial"] == "sim_exterior_2"
    )
    assert results["one"] == (False, None)
