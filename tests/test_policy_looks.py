"""The policy looks at its clouds: a task that only the clouds can solve is learnt from batched training.

Every item has the same proprio and language; only the cloud says where the object is (one of four places on
a table), and the action chunk points at it. A network trained on batches of such items must predict the
object's place from a single item's cloud at inference, as the robot runs it. A network whose training mixes
clouds across the items of a batch (as ``encode_points`` once did) learns the mean of the four places: the
cloud-blind baseline this test beats by a wide margin.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fp3.model import FP3Model, get_config

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]

#: object places, as the normalised action's (x, y): the four corners of a square
PLACES = torch.tensor([[0.6, 0.6], [0.6, -0.6], [-0.6, 0.6], [-0.6, -0.6]])
N_TABLE, N_OBJECT = 32, 32


def _config():
    """``tiny`` narrowed for speed (one block everywhere, 8 groups of 8 points); augmentation off, so that the
    only thing that differs between items is the object's place. The from-scratch initialisation is the
    default one (``cls_pos_init_std``, ``pos_embed_init_gain``)."""
    return get_config("tiny").replace(
        noise_samples=8,
        width=32,
        n_heads=2,
        n_enc_layers=1,
        n_dec_layers=1,
        state_hidden=32,
        mlp_size=64,
        point_encoder={
            "depth": 1,
            "num_group": 8,
            "group_size": 8,
            "max_points": None,
            "pointnet_dims": (16, 32, 32, 32),
            "pos_hidden": 32,
            "patch_dropout": 0.0,
            "point_dropout_max": 0.0,
        },
    )


def _batch(cfg, places: torch.Tensor, g: torch.Generator) -> dict[str, torch.Tensor]:
    """One item per row of ``places`` (indices into PLACES): a fresh table + object cloud in each view and frame."""
    B = len(places)
    V, To = len(cfg.views), cfg.obs_horizon
    xy = PLACES[places] * 0.25  # metres: the object sits at (+-0.15, +-0.15) on the table
    # a grey bin that never moves, at the middle of the four places
    table = (torch.rand(B, To, V, N_TABLE, 3, generator=g) - 0.5) * 0.1 + torch.tensor([0.0, 0.0, 0.05])
    obj = torch.cat(
        [
            xy.view(B, 1, 1, 1, 2) + (torch.rand(B, To, V, N_OBJECT, 2, generator=g) - 0.5) * 0.06,
            0.02 + torch.rand(B, To, V, N_OBJECT, 1, generator=g) * 0.06,
        ],
        -1,
    )
    rgb = torch.cat(
        [
            torch.full((B, To, V, N_TABLE, 3), 0.5),
            torch.tensor([0.9, 0.1, 0.1]).expand(B, To, V, N_OBJECT, 3),
        ],
        3,
    )
    actions = torch.zeros(B, cfg.pred_horizon, cfg.action_dim)
    actions[..., :2] = PLACES[places].unsqueeze(1)
    return {
        "point_clouds": torch.cat([torch.cat([table, obj], 3), rgb], -1),
        "proprio": torch.tensor([0.45, 0.0, 0.4, np.pi, 0.0, 0.0, 0.0]).expand(B, To, 7).contiguous(),
        "lang": torch.zeros(B, cfg.lang_dim),
        "actions": actions,
    }


def _train(cfg, steps: int = 300, batch: int = 16) -> FP3Model:
    torch.manual_seed(0)
    model = FP3Model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        places = torch.randint(0, len(PLACES), (batch,), generator=g)
        loss = model.loss(_batch(cfg, places, g), generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return model.eval()


def _place_error(model: FP3Model, cfg) -> tuple[float, float]:
    """(mean |predicted xy - true xy| over single-item predictions, the same for the best cloud-blind guess)."""
    g = torch.Generator().manual_seed(123)
    errors = []
    for place in range(len(PLACES)):
        for _ in range(3):
            item = _batch(cfg, torch.tensor([place]), g)
            noise = torch.randn(1, cfg.pred_horizon, cfg.action_dim, generator=g)
            with torch.no_grad():
                chunk = model.sample(item, noise=noise)
            errors.append(float((chunk[0, :, :2] - PLACES[place]).norm(dim=-1).mean()))
    blind = float(
        PLACES.norm(dim=-1).mean()
    )  # predicting the mean place (0, 0), the best guess without looking
    return float(np.mean(errors)), blind


def test_a_policy_trained_on_batches_finds_the_object_in_its_cloud():
    cfg = _config()
    model = _train(cfg)
    err, blind = _place_error(model, cfg)
    assert err < 0.4 * blind, (
        f"predicted place off by {err:.3f} (normalised units); a blind guess: {blind:.3f}"
    )
