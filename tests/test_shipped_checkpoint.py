"""The checkpoint that ships with the package (what ``fp3 demo`` runs): its files, and that it drives the twin.

The last test tells trained weights from initial ones: its chunk must be nearer the demonstrator's than an
untrained network's.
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
    assert json.loads((folder / "config.json").read_text())["name"] == "twin"
    readme = (folder / "README.md").read_text()
    for step in ("fp3 collect", "fp3 convert", "fp3 train", "fp3 export", "fp3 eval"):
        assert step in readme, f"the recipe in {folder / 'README.md'} has no `{step}` step"


def test_a_missing_checkpoint_is_named():
    with pytest.raises(ShippedCheckpointMissing, match="no_such_checkpoint"):
        shipped_checkpoint("no_such_checkpoint")


@pytest.fixture(scope="module")
def first_chunks():
    """The first chunks, with the arm at home in training scene 1, of the shipped policy, of the same network
    untrained (same config and normalisation), and of the scripted expert that made the demos."""
    import torch

    from fp3.model import FP3Model
    from fp3.model.policy import FP3Policy
    from fp3.runner import FP3ChunkPolicy
    from robot.sim import TwinConfig
    from robot.sim.tasks import get_task
    from teleop.experts import ExpertChunkPolicy, make_expert

    task = get_task("clean_table")
    scene = task.train_scenes[0]
    twin = task.make_twin(scene, TwinConfig(seed=0))
    shipped = FP3ChunkPolicy.from_checkpoint(shipped_checkpoint(), device="cpu", zero_language=True, seed=0)
    torch.manual_seed(0)
    untrained = FP3ChunkPolicy(
        FP3Policy(FP3Model(shipped.policy.cfg).eval(), shipped.policy.stats, device="cpu"),
        lang_embedding=np.zeros(shipped.policy.cfg.lang_dim, np.float32),
        seed=0,
    )
    to = shipped.policy.cfg.obs_horizon  # the history every policy gets, and where its chunk's "now" is
    chunks = {"obs_horizon": to}
    with twin, twin.env() as env:
        for placement in (5, 6):
            rng = np.random.default_rng(placement)
            task.place(twin, scene, rng)
            env.reset()
            obs = env.observe(task.instruction)
            expert = ExpertChunkPolicy(make_expert("clean_table", twin, rng), obs_horizon=to)
            for name, policy in (("shipped", shipped), ("untrained", untrained), ("expert", expert)):
                policy.reset()
                chunks[name, placement] = policy.predict_chunk([obs] * to, task.instruction)
    return chunks


def test_predicts_a_finite_valid_chunk(first_chunks):
    for placement in (5, 6):
        chunk = first_chunks["shipped", placement]
        T = chunk.T_base_flange
        assert T.shape == (16, 4, 4) and chunk.gripper.shape == (16,)
        assert np.isfinite(T).all() and np.isfinite(chunk.gripper).all()
        R = T[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)
        assert np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
        assert ((chunk.gripper >= 0) & (chunk.gripper <= 1)).all()


def test_the_trained_chunk_is_nearer_the_experts_than_the_untrained_networks(first_chunks):
    """Over the 8 executed actions, the shipped weights must be nearer the demonstrator's path (mean position
    error) than the same network with its initial weights, by a margin (20%) that a second random
    initialisation would not clear. The policy is short of its target (its README's table), so this checks that the file holds
    trained weights, not that it performs well."""

    executed = slice(first_chunks["obs_horizon"] - 1, first_chunks["obs_horizon"] - 1 + 8)

    def err(name, placement):
        a = first_chunks[name, placement].T_base_flange[executed, :3, 3]
        b = first_chunks["expert", placement].T_base_flange[executed, :3, 3]
        return float(np.linalg.norm(a - b, axis=1).mean())

    for placement in (5, 6):
        trained, untrained = err("shipped", placement), err("untrained", placement)
        assert trained < 0.8 * untrained, (placement, trained, untrained)
