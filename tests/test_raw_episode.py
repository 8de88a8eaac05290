"""Raw episodes: DROID's layout and keys, success/failure placement, crash safety (a killed writer), and
reading an episode written by DROID itself (keys from reference/droid-stack.md 5.1, SVO-only frames)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fp3.data.raw import RawEpisode
from robot.episode import (
    CameraSpec,
    EpisodeMetadata,
    RawEpisodeWriter,
    find_episodes,
    incomplete_episodes,
    recover_episode,
)
from robot.errors import EpisodeFormatError, EpisodeStateError

REPO = Path(__file__).resolve().parents[1]
H, W = 24, 32
K_SMALL = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
T_TP = np.array([[0.0, -1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0.0, 0.0, 0.0, 1.0]])
T_FLANGE_CAM = np.array([[1.0, 0, 0, 0.05], [0, 1.0, 0, 0], [0, 0, 1.0, 0.02], [0, 0, 0, 1.0]])


def flange_pose(t: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [np.pi, 0.1 * t, 0.05]).as_matrix()
    T[:3, 3] = [0.4 + 0.01 * t, -0.05, 0.35]
    return T


def make_obs(t: int, *, h: int = H, w: int = W):
    """A synthetic observation at step t: depth 0.5 + 0.01 t (third person) and 0.2 + 0.01 t (wrist)."""
    from robot import CameraFrame, CameraRole, Observation, RobotState

    T = flange_pose(t)
    # K_SMALL at another size is K_SMALL scaled: a K must be one for the frames it comes with (fp3.data.frames
    # refuses a principal point far off the image's centre)
    K = K_SMALL if (h, w) == (H, W) else np.diag([w / W, h / H, 1.0]) @ K_SMALL
    state = RobotState(np.full(7, 0.1 * t), np.zeros(7), T, min(1.0, 0.1 * t), 1_000_000_000 + t * 66_666_667)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = t % 256
    rgb[..., 1] = np.arange(w, dtype=np.uint8)[None, :]
    frames = {
        CameraRole.THIRD_PERSON: CameraFrame(
            "tp01",
            CameraRole.THIRD_PERSON,
            rgb,
            np.full((h, w), 0.5 + 0.01 * t, np.float32),
            K,
            state.timestamp_ns,
        ),
        CameraRole.WRIST: CameraFrame(
            "wr01",
            CameraRole.WRIST,
            rgb,
            np.full((h, w), 0.2 + 0.01 * t, np.float32),
            K,
            state.timestamp_ns,
        ),
    }
    return Observation(
        state,
        frames,
        {CameraRole.THIRD_PERSON: T_TP, CameraRole.WRIST: T @ T_FLANGE_CAM},
        state.timestamp_ns,
        "stack the cups",
    )


def make_action(t: int):
    from robot import Action

    return Action(flange_pose(t + 1), min(1.0, 0.1 * (t + 1)))


CAMERAS = [CameraSpec("tp01", "third_person"), CameraSpec("wr01", "wrist")]


def write_episode(
    root: Path,
    n: int,
    *,
    success: bool = True,
    task: str = "stack the cups",
    idle: tuple[int, ...] = (),
    now: float | None = None,
) -> Path:
    w = RawEpisodeWriter(
        root,
        metadata=EpisodeMetadata(current_task=task, scene_id="7", user="tester"),
        cameras=CAMERAS,
        now=now,
    )
    for t in range(n):
        w.add_step(observation=make_obs(t), action=make_action(t), movement_enabled=t not in idle)
    return w.close(success=success)


def test_writer_keys_values_and_placement(tmp_path):
    path = write_episode(tmp_path, 6, idle=(2,))
    assert path.parent.parent.name == "success" and (path / "trajectory.h5").is_file()
    assert (path / "recordings/RGBD/tp01.h5").is_file() and (path / "recordings/RGBD/wr01.h5").is_file()
    with h5py.File(path / "trajectory.h5", "r") as f:
        for key in [
            "action/cartesian_position",
            "action/gripper_position",
            "observation/robot_state/cartesian_position",
            "observation/robot_state/gripper_position",
            "observation/robot_state/joint_positions",
            "observation/robot_state/joint_velocities",
            "observation/camera_extrinsics/tp01_left",
            "observation/camera_extrinsics/wr01_left",
            "observation/camera_extrinsics/wr01_left_gripper_offset",
            "observation/camera_intrinsics/tp01_left",
            "observation/camera_type/tp01",
            "observation/controller_info/movement_enabled",
            "observation/timestamp/robot_state/robot_timestamp_seconds",
            "observation/timestamp/cameras/tp01_frame_received",
        ]:
            assert key in f and f[key].shape[0] == 6, key
        assert (
            f.attrs["current_task"] == "stack the cups"
            and bool(f.attrs["success"])
            and not bool(f.attrs["failure"])
        )
        # DROID's cartesian_position: xyz + scipy extrinsic "xyz" Euler
        c = f["observation/robot_state/cartesian_position"][3]
        np.testing.assert_allclose(
            Rotation.from_euler("xyz", c[3:]).as_matrix(), flange_pose(3)[:3, :3], atol=1e-12
        )
        np.testing.assert_allclose(c[:3], flange_pose(3)[:3, 3])
        assert f["observation/camera_type/wr01"][0] == 0 and f["observation/camera_type/tp01"][0] == 1
        np.testing.assert_array_equal(
            f["observation/controller_info/movement_enabled"][()], [1, 1, 0, 1, 1, 1]
        )
    with RawEpisode(path) as ep:
        assert (
            ep.length == 6
            and ep.cameras == {"third_person": "tp01", "wrist": "wr01"}
            and ep.instruction == "stack the cups"
        )
        np.testing.assert_allclose(ep.T_base_cam("wrist")[4], flange_pose(4) @ T_FLANGE_CAM, atol=1e-12)
        np.testing.assert_allclose(ep.T_base_cam("third_person")[0], T_TP, atol=1e-12)
        fr = ep.frame("third_person", 5)
        np.testing.assert_allclose(fr.depth, 0.55, atol=1e-6)
        np.testing.assert_array_equal(fr.rgb, make_obs(5).frames[next(iter(make_obs(5).frames))].rgb)
        np.testing.assert_allclose(fr.K, K_SMALL)
        np.testing.assert_allclose(ep.action_gripper_position, [min(1.0, 0.1 * (t + 1)) for t in range(6)])
        assert ep.movement_enabled.tolist() == [True, True, False, True, True, True]


def test_failure_discard_and_closed_writer(tmp_path):
    p = write_episode(tmp_path, 2, success=False)
    assert "failure" in p.parts
    w = RawEpisodeWriter(tmp_path, metadata=EpisodeMetadata(), cameras=CAMERAS)
    w.add_step(observation=make_obs(0), action=make_action(0))
    w.discard()
    assert not w.path.exists()
    with pytest.raises(EpisodeStateError):
        w.add_step(observation=make_obs(1), action=make_action(1))
    assert find_episodes(tmp_path) == [] and find_episodes(tmp_path, include_failure=True) == [p]


def test_unclosed_episode_is_never_listed_and_recovers(tmp_path):
    with pytest.raises(RuntimeError):
        with RawEpisodeWriter(tmp_path, metadata=EpisodeMetadata(current_task="x"), cameras=CAMERAS) as w:
            for t in range(3):
                w.add_step(observation=make_obs(t), action=make_action(t))
            raise RuntimeError("operator pressed the stop button")
    assert find_episodes(tmp_path, include_failure=True) == []
    (inc,) = incomplete_episodes(tmp_path)
    dest, n = recover_episode(inc)
    assert n == 3 and "failure" in dest.parts
    with RawEpisode(dest) as ep:
        assert ep.length == 3 and ep.attrs["fp3_recovered"]


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_raw_episode import make_obs, make_action, CAMERAS
    from robot.episode import RawEpisodeWriter, EpisodeMetadata
    w = RawEpisodeWriter({root!r}, metadata=EpisodeMetadata(current_task="killed"), cameras=CAMERAS, compression="lzf")
    for t in range(100000):
        w.add_step(observation=make_obs(t, h=180, w=320), action=make_action(t))
        w.flush()  # step t is on disk (the background thread wrote it)
        print(t, flush=True)
    """
)


def test_killed_writer_leaves_a_recoverable_episode(tmp_path):
    root = tmp_path / "data"
    script = WRITER_SCRIPT.format(tests=str(REPO / "tests"), root=str(root))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
    )
    seen = -1
    try:
        while seen < 15:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"writer died early: {proc.stderr.read()}")
            seen = int(line)
        os.kill(proc.pid, signal.SIGKILL)  # mid-episode, possibly mid-write
    finally:
        proc.wait(timeout=30)
    assert find_episodes(root, include_failure=True) == []  # never appears as a finished episode
    (inc,) = incomplete_episodes(root)
    dest, n = recover_episode(inc)
    assert n >= seen + 1  # every step reported as written survived
    with RawEpisode(dest) as ep:
        assert ep.length == n and ep.success is False
        for t in (0, n - 1):
            fr = ep.frame("wrist", t)
            np.testing.assert_allclose(fr.depth, 0.2 + 0.01 * t, atol=1e-6)
            assert int(fr.rgb[0, 0, 0]) == t % 256
        np.testing.assert_allclose(ep.cartesian_position[n - 1, :3], flange_pose(n - 1)[:3, 3])


# -------------------------------------------------------------------------------- an episode DROID wrote

HAND, EXT1, EXT2 = "13062452", "24259877", "29838012"
NATIVE = (1280, 720)
NATIVE_K = {"fx": 530.0, "fy": 530.0, "cx": 640.0, "cy": 360.0}


def pose6(T: np.ndarray) -> np.ndarray:
    return np.r_[T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz")]


def build_droid_episode(
    folder: Path, n: int = 5, *, idle: tuple[int, ...] = (1,), task: str = "put the marker in the cup"
) -> Path:
    """A raw episode laid out as DROID writes it (keys of reference/droid-stack.md 5.1), frames only as SVO."""
    folder.mkdir(parents=True)
    f = h5py.File(folder / "trajectory.h5", "w")
    cart = np.stack(
        [
            np.r_[flange_pose(t)[:3, 3], Rotation.from_matrix(flange_pose(t)[:3, :3]).as_euler("xyz")]
            for t in range(n + 1)
        ]
    )
    grip = np.linspace(0, 0.8, n + 1)
    for key, shape in {
        "cartesian_velocity": (6,),
        "joint_position": (7,),
        "joint_velocity": (7,),
        "gripper_velocity": (),
    }.items():
        f.create_dataset(f"action/{key}", data=np.zeros((n, *shape)))
    f.create_dataset("action/cartesian_position", data=cart[1:])
    f.create_dataset("action/gripper_position", data=grip[1:])
    f.create_dataset("action/target_cartesian_position", data=cart[1:])
    f.create_dataset("action/target_gripper_position", data=grip[1:])
    rs = "observation/robot_state/"
    f.create_dataset(rs + "cartesian_position", data=cart[:-1])
    f.create_dataset(rs + "gripper_position", data=grip[:-1])
    for key, shape in {
        "joint_positions": (7,),
        "joint_velocities": (7,),
        "joint_torques_computed": (7,),
        "prev_joint_torques_computed": (7,),
        "prev_joint_torques_computed_safened": (7,),
        "motor_torques_measured": (7,),
        "prev_controller_latency_ms": (),
    }.items():
        f.create_dataset(rs + key, data=np.zeros((n, *shape)))
    f.create_dataset(rs + "prev_command_successful", data=np.ones(n, bool))
    tp = np.r_[T_TP[:3, 3], Rotation.from_matrix(T_TP[:3, :3]).as_euler("xyz")]
    for serial in (HAND, EXT1, EXT2):
        for side in ("left", "right"):
            if serial == HAND:
                ext = np.stack(
                    [
                        np.r_[
                            (flange_pose(t) @ T_FLANGE_CAM)[:3, 3],
                            Rotation.from_matrix((flange_pose(t) @ T_FLANGE_CAM)[:3, :3]).as_euler("xyz"),
                        ]
                        for t in range(n)
                    ]
                )
                f.create_dataset(
                    f"observation/camera_extrinsics/{serial}_{side}_gripper_offset",
                    data=np.tile(pose6(T_FLANGE_CAM), (n, 1)),
                )
            else:
                ext = np.tile(tp + (0 if serial == EXT1 else 0.3), (n, 1))
            f.create_dataset(f"observation/camera_extrinsics/{serial}_{side}", data=ext)
            f.create_dataset(
                f"observation/camera_intrinsics/{serial}_{side}",
                data=np.tile(
                    [[NATIVE_K["fx"], 0, NATIVE_K["cx"]], [0, NATIVE_K["fy"], NATIVE_K["cy"]], [0, 0, 1]],
                    (n, 1, 1),
                ),
            )
        for kind in ("read_start", "read_end", "frame_received", "estimated_capture"):
            f.create_dataset(f"observation/timestamp/cameras/{serial}_{kind}", data=np.arange(n) * 66)
        f.create_dataset(f"observation/camera_type/{serial}", data=np.full(n, 0 if serial == HAND else 1))
    # RobotEnv writes every camera of calibration_info.json, also those no longer on the rig (DROID's
    # scripts/convert/to_tfrecord.py lists 7 serials' extrinsics beside 3 camera_type entries)
    for serial in ("19824535", "23404442"):
        for side in ("left", "right"):
            f.create_dataset(f"observation/camera_extrinsics/{serial}_{side}", data=np.tile(tp, (n, 1)))
    ci = "observation/controller_info/"
    f.create_dataset(ci + "movement_enabled", data=np.array([t not in idle for t in range(n)]))
    f.create_dataset(ci + "controller_on", data=np.ones(n, bool))
    f.create_dataset(ci + "success", data=np.r_[np.zeros(n - 1, bool), True])
    f.create_dataset(ci + "failure", data=np.zeros(n, bool))
    for key in ("step_start", "policy_start", "sleep_start", "control_start", "step_end"):
        f.create_dataset(f"observation/timestamp/control/{key}", data=np.arange(n) * 66)
    for key in ("robot_timestamp_seconds", "robot_timestamp_nanos", "read_start", "read_end"):
        f.create_dataset(f"observation/timestamp/robot_state/{key}", data=np.arange(n))
    f.create_dataset("observation/timestamp/skip_action", data=np.zeros(n, bool))
    for k, v in {
        "user": "Jane Doe",
        "building": "B1",
        "scene_id": 4242,
        "fixed_tasks": "",
        "new_tasks": "",
        "current_task": task,
        "time": "Thu_Feb_16_16:27:00_2023",  # DROID's data_collector.py: time.asctime().replace(" ", "_")
        "robot_serial_number": "panda-123",
        "version_number": "1.3",
        "success": True,
        "failure": False,
        "movement_enabled": True,
        "controller_on": True,
    }.items():
        f.attrs[k] = v
    f.close()
    svo = folder / "recordings" / "SVO"
    svo.mkdir(parents=True)
    for serial, depth in ((HAND, 0.25), (EXT1, 0.8), (EXT2, 0.9)):
        (svo / f"{serial}.svo").write_text(json.dumps({"frames": n, "depth_m": depth}))
    return folder


def fake_svo_pyzed() -> types.ModuleType:
    """A pyzed.sl with only SVO playback (the documented calls, reference/droid-stack.md 2.3-2.4): each fake
    .svo is JSON {frames, depth_m}; frame i sees a wall at depth_m + 0.01 i (in the units asked for), with the SDK's
    invalid values in three pixels; the left image is BGRA (10, 20, 30 + i); calibration is at 1280 x 720; frame i's
    image timestamp is 66 i ms, or ``stamps[i]`` of the JSON."""
    import enum

    sl = types.ModuleType("pyzed.sl")

    class ERROR_CODE(enum.Enum):
        SUCCESS = 0
        END_OF_SVOFILE_REACHED = 14
        INVALID_SVO_FILE = 11

    sl.ERROR_CODE = ERROR_CODE
    sl.FLIP_MODE = enum.Enum("FLIP_MODE", "OFF ON AUTO")
    sl.DEPTH_MODE = enum.Enum("DEPTH_MODE", "NONE PERFORMANCE QUALITY ULTRA NEURAL")
    sl.UNIT = enum.Enum("UNIT", "MILLIMETER CENTIMETER METER INCH FOOT")
    sl.VIEW = enum.Enum("VIEW", "LEFT RIGHT")
    sl.MEASURE = enum.Enum("MEASURE", "DEPTH XYZ XYZRGBA")
    sl.MEM = enum.Enum("MEM", "CPU")
    sl.TIME_REFERENCE = enum.Enum("TIME_REFERENCE", "IMAGE CURRENT")

    class Timestamp:
        def __init__(self, ms):
            self.ms = ms

        def get_milliseconds(self):
            return self.ms

    class Resolution:
        def __init__(self, width=0, height=0):
            self.width, self.height = width, height

    class InitParameters:
        def __init__(self):
            self.svo_real_time_mode = True
            self.camera_image_flip = sl.FLIP_MODE.AUTO
            self.depth_mode = sl.DEPTH_MODE.PERFORMANCE
            self.coordinate_units = sl.UNIT.MILLIMETER
            self.path = None

        def set_from_svo_file(self, path):
            self.path = path

    class Mat:
        def __init__(self):
            self.data = None

        def get_data(self, memory_type=None, deep_copy=False):
            return self.data

    class Camera:
        def open(self, init):
            try:
                self.meta = json.loads(Path(init.path).read_text())
            except (OSError, ValueError):
                return ERROR_CODE.INVALID_SVO_FILE
            self.init, self.pos, self.grabbed = init, 0, -1
            return ERROR_CODE.SUCCESS

        def get_svo_number_of_frames(self):
            return self.meta["frames"]

        def set_svo_position(self, i):
            self.pos = i

        def get_svo_position(self):
            return self.pos

        def grab(self, runtime=None):
            if self.pos >= self.meta["frames"]:
                return ERROR_CODE.END_OF_SVOFILE_REACHED
            self.grabbed, self.pos = self.pos, self.pos + 1
            return ERROR_CODE.SUCCESS

        def get_timestamp(self, reference):
            # frame i was grabbed at 66 i ms (build_droid_episode's frame_received), or at meta["stamps"][i]
            return Timestamp(
                self.meta.get("stamps", [66 * i for i in range(self.meta["frames"])])[self.grabbed]
            )

        def get_camera_information(self):
            left = types.SimpleNamespace(**NATIVE_K)
            calib = types.SimpleNamespace(left_cam=left, right_cam=left)
            conf = types.SimpleNamespace(resolution=Resolution(*NATIVE), calibration_parameters=calib)
            return types.SimpleNamespace(camera_configuration=conf)

        def retrieve_image(self, mat, view, mem, res):
            img = np.zeros((res.height, res.width, 4), np.uint8)
            img[...] = (10, 20, 30 + self.grabbed, 255)
            mat.data = img

        def retrieve_measure(self, mat, measure, mem, res):
            scale = {sl.UNIT.METER: 1.0, sl.UNIT.MILLIMETER: 1000.0}[self.init.coordinate_units]
            d = np.full(
                (res.height, res.width), (self.meta["depth_m"] + 0.01 * self.grabbed) * scale, np.float32
            )
            d[0, 0], d[0, 1], d[0, 2] = np.nan, np.inf, -np.inf
            mat.data = d

        def close(self):
            pass

    sl.Resolution, sl.InitParameters, sl.Mat, sl.Camera = Resolution, InitParameters, Mat, Camera
    sl.RuntimeParameters = lambda: None
    return sl


@pytest.fixture
def svo_pyzed(monkeypatch):
    sl = fake_svo_pyzed()
    pkg = types.ModuleType("pyzed")
    pkg.sl = sl
    monkeypatch.setitem(sys.modules, "pyzed", pkg)
    monkeypatch.setitem(sys.modules, "pyzed.sl", sl)
    return sl


def test_reads_an_episode_droid_wrote_with_svo_only(tmp_path, svo_pyzed):
    ep_dir = build_droid_episode(tmp_path / "droid_raw/1.0.1/LAB/success/2023-02-16/Thu_Feb_16_16:27:00_2023")
    assert find_episodes(tmp_path) == [ep_dir]
    with RawEpisode(ep_dir) as ep:
        assert ep.cameras == {"wrist": HAND, "third_person": EXT1}  # first exterior by serial, as released
        assert ep.length == 5 and ep.instruction == "put the marker in the cup" and ep.success
        assert ep.frame_source("wrist") == "svo"
        assert ep.movement_enabled.tolist() == [True, False, True, True, True]
        fr = ep.frame("third_person", 3)
        assert fr.depth.shape == (180, 320) and fr.rgb.shape == (180, 320, 3)
        np.testing.assert_allclose(fr.depth[1:], 0.83, atol=1e-6)  # metres asked of the SDK
        assert np.isnan(fr.depth[0, :3]).all()  # inf and -inf became NaN
        np.testing.assert_array_equal(fr.rgb[5, 5], [33, 20, 10])  # BGRA -> RGB
        np.testing.assert_allclose(fr.K, [[530 / 4, 0, 160], [0, 530 / 4, 90], [0, 0, 1]])  # native K scaled
        np.testing.assert_allclose(ep.T_base_cam("third_person")[2], T_TP, atol=1e-12)
    with RawEpisode(ep_dir, third_person_serial=EXT2) as ep:
        assert ep.cameras["third_person"] == EXT2


def test_svo_without_pyzed_says_how_to_install(tmp_path, monkeypatch):
    from robot.errors import MissingDependencyError

    ep_dir = build_droid_episode(tmp_path / "success/ep")
    monkeypatch.setitem(sys.modules, "pyzed", None)
    monkeypatch.setitem(sys.modules, "pyzed.sl", None)
    with RawEpisode(ep_dir) as ep, pytest.raises(MissingDependencyError, match="ZED SDK"):
        ep.frame("wrist", 0)


def test_truncated_trajectory_file_is_a_format_error_naming_the_file(tmp_path):
    p = write_episode(tmp_path, 3)
    data = (p / "trajectory.h5").read_bytes()
    (p / "trajectory.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(EpisodeFormatError, match="trajectory.h5"):
        RawEpisode(p)


def test_a_failed_background_write_surfaces_and_foreground_mode_works(tmp_path):
    w = RawEpisodeWriter(tmp_path, metadata=EpisodeMetadata(), cameras=CAMERAS)
    w.add_step(observation=make_obs(0), action=make_action(0))
    w.add_step(
        observation=make_obs(1, h=H + 1), action=make_action(1)
    )  # a frame of another size: the write fails
    with pytest.raises(EpisodeStateError, match="writing a step failed"):
        w.flush()
    with pytest.raises(EpisodeStateError):
        w.close(success=True)
    assert find_episodes(tmp_path, include_failure=True) == []
    w.discard()
    fg = RawEpisodeWriter(
        tmp_path, metadata=EpisodeMetadata(), cameras=CAMERAS, background=False, compression="lzf"
    )
    for t in range(70):  # past the first allocation of 64 rows
        fg.add_step(observation=make_obs(t), action=make_action(t))
    with RawEpisode(fg.close(success=True)) as ep:
        assert ep.length == 70
        np.testing.assert_allclose(ep.frame("wrist", 69).depth, 0.2 + 0.69, atol=1e-6)
        with h5py.File(ep.path / "recordings/RGBD/wr01.h5", "r") as f:
            assert f["depth"].shape[0] == 70
