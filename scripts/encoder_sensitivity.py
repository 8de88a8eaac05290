"""How much a from-scratch point encoder's output depends on its cloud, at initialisation, per init choice.

Run: python scripts/encoder_sensitivity.py --manifest runs/clean_table/processed/manifest.json [--frames 12]
     [--checkpoint CKPT ...]

For frames spread over the held-out episodes of a converted data set, each view's CLS embedding (the encoder's
output, before FP3's ReLU) is computed with the ``tiny`` encoders initialised three ways; the figure is the
spread across frames relative to the size of the output (mean over features of std across frames, over the
mean |f|). An encoder whose output hardly moves between frames starts blind: the policy has nothing to learn
from. For each ``--checkpoint``, the whole network's ``val/cloud_sensitivity`` and ``val/proprio_sensitivity``
on the manifest's held-out windows, as the training loop logs them (:func:`fp3.training.loop.validation_loss`).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

INITS = {
    "release (cls_pos randn, position MLP gain 1)": {"cls_pos_init_std": 1.0, "pos_embed_init_gain": 1.0},
    "cls_pos 0.02, gain 1": {"cls_pos_init_std": 0.02, "pos_embed_init_gain": 1.0},
    "cls_pos 0.02, gain 10 (default)": {"cls_pos_init_std": 0.02, "pos_embed_init_gain": 10.0},
}


def main() -> None:
    from fp3.data.dataset import DatasetConfig, FP3Dataset
    from fp3.model import FP3Model, get_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument(
        "--seeds", type=int, default=3, help="initialisations per choice (the figure is their median)"
    )
    ap.add_argument(
        "--checkpoint", action="append", default=[], help="trained checkpoint(s) to measure as well"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = get_config("tiny")
    ds = FP3Dataset(args.manifest, split="val", config=DatasetConfig(roles=tuple(base.views)))
    idx = np.linspace(0, len(ds) - 1, args.frames).round().astype(int)
    items = [ds[int(i)] for i in idx]
    clouds = {v: torch.stack([it[f"pointcloud/{v}"][-1] for it in items]) for v in base.views}
    print(
        f"{len(items)} frames of {args.manifest} (held-out episodes), {clouds[base.views[0]].shape[1]} points per view"
    )
    print(f"{'init':48s} " + " ".join(f"{v:>14s}" for v in base.views))
    for name, pe in INITS.items():
        cfg = base.replace(point_encoder=pe)
        spread = {v: [] for v in base.views}
        for seed in range(args.seeds):
            torch.manual_seed(seed)
            model = FP3Model(cfg).eval()
            with torch.no_grad():
                for v in base.views:
                    enc = model.point_encoders[v]
                    f = enc(clouds[v])
                    spread[v].append(float(f.std(0).mean() / f.abs().mean()))
        print(f"{name:48s} " + " ".join(f"{100 * np.median(spread[v]):13.2f}%" for v in base.views))
    for ckpt in args.checkpoint:
        print(
            f"{ckpt}: "
            + ", ".join(f"{k} {v:.4g}" for k, v in checkpoint_sensitivity(ckpt, args.manifest).items())
        )


def checkpoint_sensitivity(ckpt: str, manifest: str) -> dict[str, float]:
    """The held-out loss and its rises with clouds / proprio shuffled, for a trained checkpoint."""
    import contextlib

    from fp3.data.dataset import DatasetConfig, FP3Dataset
    from fp3.model.checkpoint import load_checkpoint
    from fp3.training.config import TrainConfig
    from fp3.training.data import make_collate
    from fp3.training.loop import validation_loss
    from fp3.training.loss import LossModule

    model, stats, _ = load_checkpoint(ckpt, device="cpu")
    mc = model.cfg
    cfg = DatasetConfig(obs_horizon=mc.obs_horizon, pred_horizon=mc.pred_horizon, roles=tuple(mc.views))
    val = FP3Dataset(manifest, split="val", stats=stats, config=cfg)
    tc = TrainConfig(manifest=manifest, val_batches=4, seed=1)
    return validation_loss(
        LossModule(model),
        model,
        val,
        tc,
        mc,
        32,
        torch.device("cpu"),
        contextlib.nullcontext,
        make_collate(mc.views),
    )


if __name__ == "__main__":
    main()
