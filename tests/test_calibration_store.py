"""The calibration store: one file per site, keyed by serial and role; mounts for RobotEnv; age warnings."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationFileError
from calibration.store import FORMAT, CalibrationEntry, CalibrationStore
from robot import Action, CameraRole
from robot.geometry import cartesian_position_from_pose, make_pose

T_BASE_THIRD = make_pose(Rotation.from_euler("xyz", [-2.1, 0.0, 2.4]).as_matrix(), [1.0, 0.65, 0.65])
T_FLANGE_WRIST = make_pose(Rotation.from_euler("xyz", [-0.22, 0.0, 1.5708]).as_matrix(), [0.085, 0.0, 0.03])
K = np.array([[640.0, 0, 639.5], [0, 640.0, 359.5], [0, 0, 1]])


def _entry(serial: str, role: CameraRole, T: np.ndarray, timestamp: float | None = None) -> CalibrationEntry:
    return CalibrationEntry(
        serial=serial,
        role=role,
        T_parent_cam=T,
        method="daniilidis+refine",
        n_views=24,
        n_inliers=23,
        residuals={
            "validation": {
                "n": 7,
                "translation_rms_mm": 0.4,
                "rotation_rms_deg": 0.05,
                "reprojection_rms_px": 0.2,
            }
        },
        K=K,
        image_size=(1280, 720),
        timestamp=time.time() if timestamp is None else timestamp,
        duration_s=80.0,
    )


def test_round_trip_keeps_every_field_and_writes_droid_pose(tmp_path):
    store = CalibrationStore()
    store.put(_entry("22222222", CameraRole.THIRD_PERSON, T_BASE_THIRD))
    store.put(_entry("11111111", CameraRole.WRIST, T_FLANGE_WRIST))
    path = store.save(tmp_path / "calibration.json")
    data = json.loads(path.read_text())
    assert data["format"] == FORMAT and set(data["cameras"]) == {"11111111", "22222222"}
    third = data["cameras"]["22222222"]
    assert third["role"] == "third_person" and third["parent"] == "base"
    assert data["cameras"]["11111111"]["parent"] == "flange"
    np.testing.assert_allclose(third["pose"], cartesian_position_from_pose(T_BASE_THIRD))
    assert third["n_views"] == 24 and third["method"] == "daniilidis+refine" and third["duration_s"] == 80.0

    back = CalibrationStore.load(path)
    e = back.entry(CameraRole.WRIST)
    assert e.serial == "11111111" and e.n_inliers == 23 and e.image_size == (1280, 720)
    np.testing.assert_allclose(e.T_parent_cam, T_FLANGE_WRIST)
    np.testing.assert_allclose(e.K, K)
    assert e.residuals["validation"]["translation_rms_mm"] == pytest.approx(0.4)


def test_mounts_per_role_and_serial(tmp_path):
    store = CalibrationStore()
    store.put(_entry("22222222", CameraRole.THIRD_PERSON, T_BASE_THIRD))
    store.put(_entry("11111111", CameraRole.WRIST, T_FLANGE_WRIST))
    mounts = store.mounts(serials={CameraRole.WRIST: "11111111"})
    assert set(mounts) == {CameraRole.THIRD_PERSON, CameraRole.WRIST}
    T_base_flange = make_pose(np.diag([1.0, -1, -1]), [0.4, 0.1, 0.3])
    np.testing.assert_allclose(
        mounts[CameraRole.WRIST].T_base_cam(T_base_flange), T_base_flange @ T_FLANGE_WRIST
    )
    np.testing.assert_allclose(mounts[CameraRole.THIRD_PERSON].T_base_cam(T_base_flange), T_BASE_THIRD)
    with pytest.raises(CalibrationFileError, match="wrist camera 999"):
        store.mounts(serials={CameraRole.WRIST: "999"})


def test_a_new_camera_in_a_role_replaces_the_old_one():
    store = CalibrationStore()
    store.put(_entry("A", CameraRole.WRIST, T_FLANGE_WRIST))
    store.put(_entry("B", CameraRole.WRIST, T_FLANGE_WRIST))
    assert set(store.entries) == {"B"}


def test_old_calibrations_warn(caplog):
    now = time.time()
    store = CalibrationStore()
    store.put(_entry("22222222", CameraRole.THIRD_PERSON, T_BASE_THIRD, timestamp=now - 2 * 3600))
    store.put(_entry("11111111", CameraRole.WRIST, T_FLANGE_WRIST, timestamp=now - 60))
    stale = store.stale(max_age_s=3600, now=now)
    assert len(stale) == 1 and "third_person" in stale[0] and "2.0 h old" in stale[0]
    assert store.stale(max_age_s=3 * 3600, now=now) == []
    with caplog.at_level(logging.WARNING, logger="calibration.store"):
        store.mounts(max_age_s=3600, now=now)
    assert any("third_person" in r.message and "old" in r.message for r in caplog.records)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("not json", "not readable as JSON"),
        (json.dumps({"cameras": {}}), "'format'"),
        (json.dumps({"format": FORMAT, "cameras": {"1": {"role": "wrist", "timestamp": 0}}}), "T_parent_cam"),
        (
            json.dumps(
                {
                    "format": FORMAT,
                    "cameras": {"1": {"role": "top", "T_parent_cam": np.eye(4).tolist(), "timestamp": 0}},
                }
            ),
            "role 'top'",
        ),
        (
            json.dumps(
                {
                    "format": FORMAT,
                    "cameras": {
                        "1": {"role": "wrist", "T_parent_cam": (2 * np.eye(4)).tolist(), "timestamp": 0}
                    },
                }
            ),
            "not a 4x4 rigid pose",
        ),
    ],
)
def test_malformed_files_name_the_file_and_the_field(tmp_path, content, match):
    path = tmp_path / "calibration.json"
    path.write_text(content)
    with pytest.raises(CalibrationFileError, match=match) as info:
        CalibrationStore.load(path)
    assert str(path) in str(info.value)


def _saved(tmp_path) -> tuple:
    store = CalibrationStore()
    store.put(_entry("22222222", CameraRole.THIRD_PERSON, T_BASE_THIRD))
    path = store.save(tmp_path / "calibration.json")
    return path, json.loads(path.read_text())


def _write(path, data) -> None:
    path.write_text(json.dumps(data))


def test_an_edited_pose_is_never_ignored(tmp_path):
    """The file holds the pose twice (T_parent_cam and DROID's 6 numbers). Issue 26: an edit of "pose" was
    ignored on load (only T_parent_cam was read) and verify still passed. Now the two must agree, or the
    file is refused naming both; either one alone is the pose."""
    path, data = _saved(tmp_path)
    cam = data["cameras"]["22222222"]
    edited = list(cam["pose"])
    edited[0] += 0.01  # 1 cm along x
    cam["pose"] = edited
    _write(path, data)
    with pytest.raises(CalibrationFileError, match=r"'pose' and 'T_parent_cam' are two different poses") as e:
        CalibrationStore.load(path)
    assert str(path) in str(e.value) and "10.00 mm" in str(e.value) and "delete one" in str(e.value)
    # the pose alone is the pose
    del cam["T_parent_cam"]
    _write(path, data)
    T = CalibrationStore.load(path).entry(CameraRole.THIRD_PERSON).T_parent_cam
    np.testing.assert_allclose(T[:3, 3], T_BASE_THIRD[:3, 3] + [0.01, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], T_BASE_THIRD[:3, :3], atol=1e-12)
    # T_parent_cam alone too, and the two as written agree (a save then a load changes nothing)
    path, data = _saved(tmp_path)
    del data["cameras"]["22222222"]["pose"]
    _write(path, data)
    np.testing.assert_allclose(
        CalibrationStore.load(path).entry(CameraRole.THIRD_PERSON).T_parent_cam, T_BASE_THIRD
    )
    # an edit of the rotation only is seen as well
    path, data = _saved(tmp_path)
    data["cameras"]["22222222"]["pose"][5] += 0.01
    _write(path, data)
    with pytest.raises(CalibrationFileError, match="0.573 deg apart"):
        CalibrationStore.load(path)


@pytest.mark.parametrize(
    ("name", "value", "words"),
    [
        ("pose", [1, 2, 3], "pose must be 6 numbers"),
        ("pose", "x", "pose must be 6 numbers"),
        ("parent", "flange", "field 'parent' is 'flange'"),
        ("n_views", "many", "field 'n_views' must be a whole number"),
        ("n_inliers", None, "field 'n_inliers' must be a whole number"),
        ("image_size", 1280, "field 'image_size' must be [width, height]"),
        ("duration_s", "long", "field 'duration_s' must be a number of seconds"),
        ("residuals", [1, 2], "field 'residuals' must be an object"),
        ("forced", "false", "field 'forced' must be true or false"),
        ("refusals", 3, "field 'refusals' must be a list"),
        ("K", "eye", "field 'K' must be a 3x3 matrix"),
        ("T_parent_cam", "identity", "T_parent_cam is not a 4x4 rigid pose"),
    ],
)
def test_each_edited_field_is_checked_and_named(tmp_path, name, value, words):
    """Every field of an entry, edited to something of the wrong kind, is one CalibrationFileError naming the
    file, the camera and the field (was: a ValueError or TypeError traceback for the counts, the sizes, the
    residuals; "false" read as forced)."""
    path, data = _saved(tmp_path)
    data["cameras"]["22222222"][name] = value
    _write(path, data)
    with pytest.raises(CalibrationFileError) as e:
        CalibrationStore.load(path)
    assert words in str(e.value) and str(path) in str(e.value) and "'22222222'" in str(e.value)


def test_missing_file_says_how_to_make_one(tmp_path):
    with pytest.raises(CalibrationFileError, match="fp3 calibrate run"):
        CalibrationStore.load(tmp_path / "none.json")


@pytest.mark.slow
def test_robot_env_applies_the_stored_extrinsics_to_every_observation(tmp_path):
    from robot.sim import Twin, TwinConfig

    store = CalibrationStore()
    store.put(_entry("sim_third_person", CameraRole.THIRD_PERSON, T_BASE_THIRD))
    store.put(_entry("sim_wrist", CameraRole.WRIST, T_FLANGE_WRIST))
    store.save(tmp_path / "calibration.json")
    mounts = CalibrationStore.load(tmp_path / "calibration.json").mounts()
    with Twin(TwinConfig(width=64, height=36)) as twin, twin.env(mounts=mounts) as env:
        for _ in range(2):
            obs = env.observe()
            np.testing.assert_allclose(obs.T_base_cam[CameraRole.THIRD_PERSON], T_BASE_THIRD)
            np.testing.assert_allclose(
                obs.T_base_cam[CameraRole.WRIST], obs.robot.T_base_flange @ T_FLANGE_WRIST
            )
            target = obs.robot.T_base_flange.copy()
            target[2, 3] -= 0.05
            env.step(Action(target, 0.0))
    assert "calibration:" in mounts[CameraRole.WRIST].source
