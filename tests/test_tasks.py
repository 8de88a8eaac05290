"""The twin's tasks: success checks on hand-placed states, placements, scenes."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot.sim import TwinConfig
from robot.sim.tasks import (
    BIN_HEIGHT,
    BIN_INNER,
    CLEAN_TABLE,
    STAND_UP_CUP,
    TASKS,
    TaskError,
    TaskObject,
    get_task,
    lying_cup_quat,
    set_free_pose,
)


def _quat(R: Rotation) -> np.ndarray:
    x, y, z, w = R.as_quat()
    return np.array([w, x, y, z])


@pytest.fixture(scope="module")
def clean_twin():
    scene = CLEAN_TABLE.train_scenes[0]
    with CLEAN_TABLE.make_twin(scene, TwinConfig(width=64, height=36)) as twin:
        yield twin, scene


@pytest.fixture(scope="module")
def cup_twin():
    scene = STAND_UP_CUP.train_scenes[0]
    with STAND_UP_CUP.make_twin(scene, TwinConfig(width=64, height=36)) as twin:
        yield twin, scene


def _put_bin(twin, xy):
    twin.model.body_pos[twin.model.body("bin").id] = [xy[0], xy[1], 0.0]


def test_ball_dropped_in_bin_is_a_success(clean_twin):
    twin, _scene = clean_twin
    twin.reset()
    _put_bin(twin, (0.5, -0.3))
    set_free_pose(twin, "obj", [0.52, -0.31, 0.15], [1, 0, 0, 0])  # above the bin: it falls in
    mujoco.mj_forward(twin.model, twin.data)
    assert not CLEAN_TABLE.success(twin)  # in the air above the rim: not yet
    twin.world.advance(1.0)
    p = twin.data.body("obj").xpos
    assert abs(p[0] - 0.52) < BIN_INNER[0] and p[2] < BIN_HEIGHT  # it did land inside
    assert CLEAN_TABLE.success(twin)


def test_ball_on_table_is_not_a_success(clean_twin):
    twin, scene = clean_twin
    twin.reset()
    _put_bin(twin, (0.5, -0.3))
    set_free_pose(twin, "obj", [0.55, 0.05, scene.obj.rest_height + 0.01], [1, 0, 0, 0])
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(0.5)
    assert not CLEAN_TABLE.success(twin)
    # on the table right beside the bin, just outside its outer wall: still not in it
    set_free_pose(twin, "obj", [0.5, -0.3 + BIN_INNER[1] + 0.04, scene.obj.rest_height + 0.01], [1, 0, 0, 0])
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(0.5)
    assert not CLEAN_TABLE.success(twin)


def test_ball_held_in_bin_by_the_gripper_is_not_a_success(clean_twin):
    """Inside the bin but touching a finger is "held", not "dropped into the bin" (a posed state, no steps)."""
    from robot.sim.tasks import gripper_touches, object_in_bin

    twin, scene = clean_twin
    twin.reset()
    pad = twin.data.geom("left_pad1").xpos.copy()
    other = twin.data.geom("right_pad1").xpos
    inward = (other - pad) / np.linalg.norm(other - pad)
    ball = pad + inward * (scene.obj.size * 0.8 + 0.004)  # overlapping the pad by a few millimetres
    twin.model.body_pos[twin.model.body("bin").id] = [ball[0], ball[1], ball[2] - 0.03]  # the bin around it
    set_free_pose(twin, "obj", ball, [1, 0, 0, 0])
    mujoco.mj_forward(twin.model, twin.data)
    assert object_in_bin(twin)
    assert gripper_touches(twin, "obj")
    assert not CLEAN_TABLE.success(twin)
    set_free_pose(twin, "obj", ball + inward * 0.015, [1, 0, 0, 0])  # between the fingers, touching neither
    mujoco.mj_forward(twin.model, twin.data)
    assert object_in_bin(twin) and not gripper_touches(twin, "obj")
    assert CLEAN_TABLE.success(twin)


def test_cup_upright_is_a_success_and_lying_is_not(cup_twin):
    twin, scene = cup_twin
    twin.reset()
    set_free_pose(twin, "obj", [0.5, 0.1, 0.001], [1, 0, 0, 0])
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(0.5)
    assert STAND_UP_CUP.success(twin)
    set_free_pose(twin, "obj", [0.5, 0.1, scene.obj.size + 0.002], lying_cup_quat(0.3))
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(0.5)
    assert abs(twin.data.body("obj").xmat.reshape(3, 3)[2, 2]) < 0.1  # it stays on its side
    assert not STAND_UP_CUP.success(twin)


def test_cup_upside_down_tilted_or_in_the_air_is_not_a_success(cup_twin):
    twin, scene = cup_twin
    twin.reset()
    upside_down = _quat(Rotation.from_euler("x", np.pi))
    set_free_pose(twin, "obj", [0.5, 0.1, scene.obj.height + 0.001], upside_down)
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(0.5)
    assert not STAND_UP_CUP.success(twin)
    # upright but 5 cm above the table (checked before it falls)
    set_free_pose(twin, "obj", [0.5, 0.1, 0.05], [1, 0, 0, 0])
    mujoco.mj_forward(twin.model, twin.data)
    assert not STAND_UP_CUP.success(twin)
    # tilted 30 degrees (beyond the 15 degree tolerance), posed without stepping
    set_free_pose(twin, "obj", [0.5, 0.1, 0.0], _quat(Rotation.from_euler("x", np.deg2rad(30))))
    mujoco.mj_forward(twin.model, twin.data)
    assert not STAND_UP_CUP.success(twin)
    set_free_pose(twin, "obj", [0.5, 0.1, 0.0], _quat(Rotation.from_euler("x", np.deg2rad(10))))
    mujoco.mj_forward(twin.model, twin.data)
    assert STAND_UP_CUP.success(twin)


def test_placements_follow_the_seed_and_stay_in_their_ranges(clean_twin):
    twin, scene = clean_twin
    a = CLEAN_TABLE.place(twin, scene, np.random.default_rng(5))
    b = CLEAN_TABLE.place(twin, scene, np.random.default_rng(5))
    c = CLEAN_TABLE.place(twin, scene, np.random.default_rng(6))
    assert a == b and a != c
    for p in (a, c):
        assert CLEAN_TABLE.object_xy_min[0] <= p["object_xy"][0] <= CLEAN_TABLE.object_xy_max[0]
        assert CLEAN_TABLE.bin_xy_min[1] <= p["bin_xy"][1] <= CLEAN_TABLE.bin_xy_max[1]
        assert np.linalg.norm(np.subtract(p["object_xy"], p["bin_xy"])) >= CLEAN_TABLE.min_separation
    # after placement nothing is in the bin yet and the arm is home
    assert not CLEAN_TABLE.success(twin)


def test_cup_placement_lies_on_its_side(cup_twin):
    twin, scene = cup_twin
    for seed in range(3):
        p = STAND_UP_CUP.place(twin, scene, np.random.default_rng(seed))
        axis = twin.data.body("obj").xmat.reshape(3, 3)[:, 2]
        assert abs(axis[2]) < 0.1  # horizontal
        yaw = np.arctan2(axis[1], axis[0])
        assert abs(yaw - p["object_yaw"]) < 0.05
        assert not STAND_UP_CUP.success(twin)


def test_scenes_eight_training_four_unseen_with_unseen_objects():
    for task in TASKS.values():
        assert len(task.train_scenes) == 8 and len(task.unseen_scenes) == 4
        train = {s.obj for s in task.train_scenes}
        assert len(train) == 8
        assert not train & {s.obj for s in task.unseen_scenes}
        assert not {s.table_rgba for s in task.train_scenes} & {s.table_rgba for s in task.unseen_scenes}
        assert all(s.unseen for s in task.unseen_scenes) and not any(s.unseen for s in task.train_scenes)
        ids = [s.scene_id for s in (*task.train_scenes, *task.unseen_scenes)]
        assert len(set(ids)) == 12


def test_unknown_names_are_clear_errors():
    with pytest.raises(TaskError, match="known tasks"):
        get_task("fold_laundry")
    with pytest.raises(TaskError, match="no scene"):
        CLEAN_TABLE.scene("nowhere")
    with pytest.raises(TaskError, match="shape"):
        TaskObject("x", "torus", 0.02, (1, 1, 1, 1))
