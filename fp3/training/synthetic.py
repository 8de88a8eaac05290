"""Small synthetic processed episodes (the released file format, through the data layer's writer).

Each episode: a tabletop of grey points and a red block at a per-episode position (base frame, metres), seen by
both views; the flange starts above the table and moves in a straight line to above the block while the
gripper closes at the end. The action at step t is the flange pose of step t+1 (DROID's absolute
``cartesian_position`` action), so a policy that sees where the block is can predict the chunk: the data is
learnable, which is what the training tests need. Deterministic given the seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def synthetic_episode(
    rng: np.random.Generator, *, length: int, n_points: int, lang: np.ndarray, instruction: str
):
    from fp3.data.processed import ProcessedEpisode

    block = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), 0.05])
    start = np.array([0.45, 0.0, 0.45]) + rng.normal(0, 0.02, 3)
    goal = block + np.array([0.0, 0.0, 0.12])
    s = np.linspace(0.0, 1.0, length + 1)[:, None]
    pos = start + s * (goal - start)  # (T+1, 3) flange positions
    euler = np.tile(np.array([np.pi, 0.0, 0.0]), (length + 1, 1)) + np.stack(
        [np.zeros(length + 1), 0.2 * s[:, 0], 0.3 * s[:, 0]], 1
    )
    grip = np.clip((s[:, 0] - 0.7) / 0.3, 0.0, 1.0)
    cart = np.concatenate([pos, euler], axis=1)

    n_block = n_points // 4
    table = np.concatenate(
        [
            rng.uniform([0.2, -0.4, 0.0], [0.8, 0.4, 0.0], (n_points - n_block, 3)),
            np.full((n_points - n_block, 3), 0.5),
        ],
        1,
    )
    cube = np.concatenate(
        [block + rng.uniform(-0.03, 0.03, (n_block, 3)), np.tile([0.9, 0.1, 0.1], (n_block, 1))], 1
    )
    cloud = np.concatenate([table, cube], 0).astype(np.float32)
    clouds = {}
    for role in ("wrist", "third_person"):
        per_t = np.repeat(cloud[None], length, 0) + np.concatenate(
            [rng.normal(0, 0.002, (length, n_points, 3)), np.zeros((length, n_points, 3))], 2
        )
        clouds[role] = per_t.astype(np.float32)
    return ProcessedEpisode(
        clouds=clouds,
        cartesian_position=cart[:length],
        gripper_position=grip[:length],
        action_cartesian_position=cart[1:],
        action_gripper_position=grip[1:],
        instruction=instruction,
        language_embedding=lang,
    )


def write_synthetic_dataset(
    folder: str | Path,
    *,
    n_train: int = 4,
    n_val: int = 1,
    length: int = 24,
    n_points: int = 96,
    lang_dim: int = 1024,
    seed: int = 0,
) -> Path:
    """Write ``n_train + n_val`` episodes and their manifest under ``folder``; returns the manifest path."""
    from fp3.data.processed import ManifestEntry, write_manifest, write_processed

    root = Path(folder)
    rng = np.random.default_rng(seed)
    lang = rng.normal(0, 1, lang_dim).astype(np.float32)
    entries = []
    for i in range(n_train + n_val):
        ep = synthetic_episode(
            rng, length=length, n_points=n_points, lang=lang, instruction="pick up the red block"
        )
        path = root / f"ep{i:03d}" / "trajectory_pcd.h5"
        write_processed(path, ep)
        entries.append(
            ManifestEntry(path=str(path.relative_to(root)), lang=ep.instruction, train=i < n_train)
        )
    manifest = root / "manifest.json"
    write_manifest(manifest, entries)
    return manifest
