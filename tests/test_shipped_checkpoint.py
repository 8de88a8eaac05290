"""The checkpoint that ships with the package (what ``fp3 demo`` runs): its files, and that it drives the twin.

The checkpoint is trained, so a random network would fail these: its first action must continue from where the
arm is, and its chunk must head for the ball the twin placed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fp3.checkpoints import ShippedCheckpointMissing, shipped_checkpoint


def test_files_size_and_recipe():
    folder = shipped_checkpoint()
    size = sum(f.stat().st_size for f in folder.iterdir() if f.is_file())
    assert size <= 30 * 2**20, f"{folder}: {size / 2**20:.1f} MiB, over the 30 MB the issue allows"
    assert json.loads((folder / "config.json").read_text())["name"] == "tiny"
    readme = (folder / "README.md").read_text()
    for step in ("fp3 collect", "fp3 convert", "fp3 train", "fp3 export", "fp3 eval"):
        assert step in readme, f"the recipe in {folder / 'README.md'} has no `{step}` step"


def test_a_missing_checkpoint_is_named():
    with pytest.raises(ShippedCheckpointMissing, match="no_such_checkpoint"):
        shipped_checkpoint("no_such_checkpoint")


@pytest.fixture(scope="module")
def first_chunk():
    """The shipped policy's first chunk in training scene 1, with the arm at home: (chunk, obs, ball xyz)."""
    from fp3.runner import FP3ChunkPolicy
    from robot.sim import TwinConfig
    from robot.sim.tasks import get_task

    task = get_task("clean_table")
    scene = task.train_scenes[0]
    twin = task.make_twin(scene, TwinConfig(seed=0))
    policy = FP3ChunkPolicy.from_checkpoint(shipped_checkpoint(), device="cpu", zero_language=True, seed=0)
    with twin, twin.env() as env:
        task.place(twin, scene, np.random.default_rng(5))
        env.reset()
        obs = env.observe(task.instruction)
        ball = twin.data.body("obj").xpos.copy()
        chunk = policy.predict_chunk([obs, obs], task.instruction)
    return chunk, obs, ball


def test_predicts_a_finite_valid_chunk(first_chunk):
    chunk, _, _ = first_chunk
    T = chunk.T_base_flange
    assert T.shape == (16, 4, 4) and chunk.gripper.shape == (16,)
    assert np.isfinite(T).all() and np.isfinite(chunk.gripper).all()
    R = T[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
    assert ((chunk.gripper >= 0) & (chunk.gripper <= 1)).all()


def test_the_chunk_starts_at_the_arm_and_heads_for_the_ball(first_chunk):
    chunk, obs, ball = first_chunk
    here = obs.robot.T_base_flange[:3, 3]
    path = chunk.T_base_flange[:, :3, 3]
    assert np.linalg.norm(path[1] - here) < 0.05, f"first executed target {path[1]} is far from the flange {here}"
    # over the chunk the flange gets closer to the ball in the table plane
    before = np.linalg.norm(here[:2] - ball[:2])
    after = np.linalg.norm(path[-1, :2] - ball[:2])
    assert after < before - 0.02, f"the chunk does not head for the ball: {before:.3f} m -> {after:.3f} m"
    assert chunk.gripper[:8].max() < 0.5, "the gripper closes before reaching the ball"
