"""Every model entry point is batch-invariant: a batch of B different items gives what B single-item calls give.

The training loop always runs batches and inference always runs one item, so a path that mixes items inside a
batch trains a network that the robot never runs (the views of different items were once crossed in
``encode_points``, and the token-order tests, at batch 1, could not see it). Eval mode throughout: in training
mode the mini-PointNet's BatchNorm pools statistics over the batch by design (as released) and dropout draws
differ per call.
"""

from __future__ import annotations

import pytest
import torch

from fp3.model import FP3Model, get_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

B = 3
N_POINTS = 320


def _reduced_large(share: bool):
    """The released ``large`` widths (1024, Uni3D-L blocks, 512 x 32 groups) with every stack cut to 1 layer."""
    cfg = get_config("large").replace(
        n_enc_layers=1, n_dec_layers=1, share_view_encoder=share, point_encoder={"depth": 1, "num_group": 64}
    )
    return cfg


CASES = {
    "tiny": lambda: get_config("tiny"),
    "tiny-shared": lambda: get_config("tiny").replace(share_view_encoder=True),
    "tiny-sincos": lambda: get_config("tiny").replace(proprio_angles="sincos"),
    "large-1layer": lambda: _reduced_large(False),
    "large-1layer-shared": lambda: _reduced_large(True),
}


def _items(cfg, dtype: torch.dtype, seed: int = 0) -> dict[str, torch.Tensor]:
    """B clearly different items: each its own cloud (an offset blob per view and frame), proprio, language."""
    g = torch.Generator().manual_seed(seed)
    V, To = len(cfg.views), cfg.obs_horizon
    xyz = torch.rand(B, To, V, N_POINTS, 3, generator=g, dtype=torch.float64) * 0.6
    xyz = xyz + torch.randn(B, To, V, 1, 3, generator=g, dtype=torch.float64) * 0.3
    rgb = torch.rand(B, To, V, N_POINTS, 3, generator=g, dtype=torch.float64)
    return {
        "point_clouds": torch.cat([xyz, rgb], -1).to(dtype),
        "proprio": torch.randn(B, To, cfg.proprio_dim, generator=g, dtype=torch.float64).to(dtype),
        "lang": torch.randn(B, cfg.lang_dim, generator=g, dtype=torch.float64).to(dtype),
        "actions": (
            torch.rand(B, cfg.pred_horizon, cfg.action_dim, generator=g, dtype=torch.float64) * 2 - 1
        ).to(dtype),
    }


def _item(batch: dict[str, torch.Tensor], b: int) -> dict[str, torch.Tensor]:
    return {k: v[b : b + 1] for k, v in batch.items()}


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def case(request):
    name = request.param
    torch.manual_seed(0)
    cfg = CASES[name]()
    with torch.device("cpu"):
        model = FP3Model(cfg).eval()
    # float64 where the whole path allows (every config here), so that any mixing shows far above rounding
    return name, model.double(), cfg


@pytest.mark.parametrize("entry", ["encode_points", "encode_obs", "context"])
def test_encoding_of_a_batch_is_the_encoding_of_each_item(case, entry):
    _, model, cfg = case
    batch = _items(cfg, torch.float64)
    with torch.no_grad():
        if entry == "encode_points":
            run = lambda x: model.encode_points(x["point_clouds"])  # noqa: E731
        else:
            run = getattr(model, entry)
        batched = run(batch)
        singles = torch.cat([run(_item(batch, b)) for b in range(B)])
    assert batched.shape[0] == B
    assert _rel(batched, singles) < 1e-10, entry


def test_loss_and_sampling_with_fixed_noise_are_per_item(case):
    _, model, cfg = case
    batch = _items(cfg, torch.float64)
    g = torch.Generator().manual_seed(1)
    K = 2
    noise = torch.randn(K, B, cfg.pred_horizon, cfg.action_dim, generator=g, dtype=torch.float64)
    t = torch.tensor([3, 50, 97])
    x_T = torch.randn(B, cfg.pred_horizon, cfg.action_dim, generator=g, dtype=torch.float64)
    with torch.no_grad():
        loss = model.loss(batch, noise=noise, timesteps=t)
        # every item has K * Tp * A terms, so the batch mean is the mean of the items' means
        singles = torch.stack(
            [model.loss(_item(batch, b), noise=noise[:, b : b + 1], timesteps=t[b : b + 1]) for b in range(B)]
        ).mean()
        chunk = model.sample(batch, noise=x_T)
        chunks = torch.cat([model.sample(_item(batch, b), noise=x_T[b : b + 1]) for b in range(B)])
    assert loss.dtype == torch.float64
    assert _rel(loss, singles) < 1e-10
    assert _rel(chunk, chunks) < 1e-10


def test_float32_batch_matches_items_within_1e5():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = FP3Model(cfg).eval()
    batch = _items(cfg, torch.float32)
    x_T = torch.randn(B, cfg.pred_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ctx = model.context(batch)
        ctx1 = torch.cat([model.context(_item(batch, b)) for b in range(B)])
        chunk = model.sample(batch, noise=x_T)
        chunk1 = torch.cat([model.sample(_item(batch, b), noise=x_T[b : b + 1]) for b in range(B)])
    assert _rel(ctx, ctx1) < 1e-5
    assert _rel(chunk, chunk1) < 1e-5


@pytest.mark.parametrize("share", [False, True], ids=["own-encoders", "shared-encoder"])
@pytest.mark.parametrize("view", [0, 1], ids=["wrist", "third_person"])
def test_swapping_two_items_clouds_changes_exactly_those_items(share, view):
    torch.manual_seed(0)
    cfg = get_config("tiny").replace(share_view_encoder=share)
    model = FP3Model(cfg).eval().double()
    batch = _items(cfg, torch.float64, seed=3)
    swapped = dict(batch)
    pcs = batch["point_clouds"].clone()
    pcs[[0, 2], :, view] = pcs[[2, 0], :, view]  # items 0 and 2 trade one view's clouds (both frames)
    swapped["point_clouds"] = pcs
    with torch.no_grad():
        before = model.context(batch)
        after = model.context(swapped)
        # and each swapped item now equals that item encoded alone with the other's view
        alone = torch.cat([model.context(_item(swapped, b)) for b in range(B)])
    change = (after - before).flatten(1).abs().amax(1) / before.abs().max()
    assert change[0] > 1e-4 and change[2] > 1e-4, change
    assert change[1] < 1e-12, f"item 1 was not touched but its context moved by {float(change[1]):.2e}"
    assert _rel(after, alone) < 1e-10
