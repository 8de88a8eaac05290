"""FP3Policy: observations in robot units in, a chunk of flange poses and gripper positions out."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fp3.model import FP3Model, get_config
from fp3.model.checkpoint import save_checkpoint
from fp3.model.normalization import NormStats
from fp3.model.policy import FP3Policy, PolicyInputError, proprio_from_state
from robot.geometry import rotation_to_6d

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Stats from a synthetic data set whose poses are real rotations, and a tiny checkpoint."""
    rng = np.random.default_rng(0)
    R = Rotation.random(300, random_state=1).as_matrix()
    actions = np.concatenate(
        [
            rng.uniform([0.3, -0.3, 0.1], [0.7, 0.3, 0.6], (300, 3)),
            rotation_to_6d(R),
            rng.uniform(0, 1, (300, 1)),
        ],
        axis=1,
    )
    stats = NormStats.from_data(actions, rng.uniform(-1, 1, (300, 7)))
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny"))
    d = save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", model, stats)
    return d, stats


def _inputs(seed=0, n=1000):
    rng = np.random.default_rng(seed)
    pcs = {
        v: np.concatenate([rng.uniform(-1, 1, (2, n, 3)), rng.uniform(0, 1, (2, n, 3))], -1).astype(
            np.float32
        )
        for v in ("wrist", "third_person")
    }
    return pcs, rng.uniform(-1, 1, (2, 7)), rng.standard_normal(1024).astype(np.float32)


def test_predict_returns_robot_units_inside_the_data_range(trained):
    d, stats = trained
    policy = FP3Policy.from_checkpoint(d, device="cpu")
    pcs, proprio, lang = _inputs()
    chunk = policy.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=3)
    assert chunk.T_base_flange.shape == (16, 4, 4) and chunk.T_base_flange.dtype == np.float64
    assert chunk.gripper.shape == (16,)
    assert chunk.executable == slice(1, 9)
    for T in chunk.T_base_flange:
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    lo, hi = np.array(stats.action_min), np.array(stats.action_max)
    pos = chunk.T_base_flange[:, :3, 3]
    assert np.all(pos >= lo[:3] - 1e-6) and np.all(pos <= hi[:3] + 1e-6)
    assert np.all((chunk.gripper >= 0) & (chunk.gripper <= 1))
    # the normalised output maps back through the stats
    un = stats.unnormalize_action(chunk.normalized)
    np.testing.assert_allclose(pos, un[:, :3], atol=1e-6)


def test_predict_is_seeded(trained):
    d, _ = trained
    policy = FP3Policy.from_checkpoint(d, device="cpu")
    pcs, proprio, lang = _inputs()
    a = policy.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=5)
    b = policy.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=5)
    c = policy.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=6)
    assert np.array_equal(a.normalized, b.normalized) and not np.array_equal(a.normalized, c.normalized)


def test_predict_with_an_instruction_uses_the_cache(trained, tmp_path):
    d, _ = trained
    pcs, proprio, lang = _inputs()

    class FakeCache:
        calls: ClassVar[list[str]] = []

        def get(self, text):
            self.calls.append(text)
            return lang

    policy = FP3Policy.from_checkpoint(d, device="cpu")
    policy.language = FakeCache()
    a = policy.predict(point_clouds=pcs, proprio=proprio, instruction="stand up the cup.", seed=1)
    b = policy.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=1)
    assert np.array_equal(a.normalized, b.normalized) and FakeCache.calls == ["stand up the cup."]


def test_bad_inputs_are_named(trained):
    d, _ = trained
    policy = FP3Policy.from_checkpoint(d, device="cpu")
    pcs, proprio, lang = _inputs()
    with pytest.raises(PolicyInputError, match="third_person"):
        policy.predict(point_clouds={"wrist": pcs["wrist"]}, proprio=proprio, lang_embedding=lang)
    with pytest.raises(PolicyInputError, match="proprio"):
        policy.predict(point_clouds=pcs, proprio=proprio[:, :6], lang_embedding=lang)
    with pytest.raises(PolicyInputError, match="instruction"):
        policy.predict(point_clouds=pcs, proprio=proprio)


def test_proprio_from_state_is_cartesian_position_then_gripper():
    from robot.geometry import make_pose
    from robot.types import RobotState

    R = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    state = RobotState(np.zeros(7), np.zeros(7), make_pose(R, [0.5, 0.1, 0.3]), 0.4, 0)
    np.testing.assert_allclose(proprio_from_state(state), [0.5, 0.1, 0.3, 0.1, -0.2, 0.3, 0.4], atol=1e-12)


def test_bf16_autocast_stays_close_and_keeps_grouping_in_fp32(trained):
    """The GPU path's autocast, exercised on the CPU: same neighbours, chunk within bf16 error of fp32."""
    from fp3.model.uni3d import group_points

    d, _ = trained
    pcs, proprio, lang = _inputs()
    fp32 = FP3Policy.from_checkpoint(d, device="cpu", bf16=False)
    bf16 = FP3Policy.from_checkpoint(d, device="cpu", bf16=True)
    a = fp32.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=2)
    b = bf16.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=2)
    assert 0 < np.abs(a - b).max() < 0.05
    pc = torch.from_numpy(pcs["wrist"])
    c1, g1 = group_points(pc, 64, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        c2, g2 = group_points(pc, 64, 16)
    assert g2.dtype == torch.float32 and torch.equal(c1, c2)
    assert torch.equal(g1.sort(dim=2).values, g2.sort(dim=2).values)
