"""The chunk-quality figures of saved checkpoints on a manifest's held-out windows, each beside the demos'.

Run: python scripts/chunk_quality.py --manifest M --checkpoint C [--checkpoint C2 ...] [--raw] [--json]

Each ``--checkpoint`` is a checkpoint folder (ours, a LoRA one, or a training run's ``checkpoints/step_*``) or
a run folder, which stands for every checkpoint it holds, in step order (a curve after the fact). A training
checkpoint's EMA weights are used when it has them (``--raw``: the trained weights, which is what the training
log's ``val/chunk_*`` figures measure: then the figures of a step are the log's). The figures and their
maths are :mod:`fp3.training.chunk_quality`'s: the within-chunk jerk (mm), the mean distance between chunks of
two noise seeds (mm), the position (mm) and rotation (deg) error over the executed steps, the gripper crossings
of 0.5 per chunk; each beside the same figure of the recorded windows. The held-out windows, the noise seeds
and the seed are the run's own (its train config) unless ``--windows`` / ``--seeds`` / ``--seed`` say.
"""

from __future__ import annotations

import argparse
import json
import sys

COLUMNS = (
    ("chunk_jerk_mm", "jerk mm"),
    ("chunk_seed_spread_mm", "spread mm"),
    ("chunk_pos_err_mm", "pos err mm"),
    ("chunk_rot_err_deg", "rot err deg"),
    ("chunk_gripper_crossings", "crossings"),
)


def _cell(row: dict, key: str) -> str:
    if key not in row:
        return "-"
    return f"{row[key]:.3g} ({row[key + '_demos']:.3g})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--manifest", required=True, help="manifest.json; its entries with train false are held out"
    )
    ap.add_argument(
        "--checkpoint", action="append", required=True, help="checkpoint or run folder (repeat for more)"
    )
    ap.add_argument("--raw", action="store_true", help="the trained weights even where EMA weights are saved")
    ap.add_argument(
        "--windows", type=int, default=None, help="held-out windows (default: the run's, else 16)"
    )
    ap.add_argument(
        "--seeds", type=int, default=None, help="noise seeds per window (default: the run's, else 3)"
    )
    ap.add_argument(
        "--seed", type=int, default=None, help="the run seed the noise derives from (default: the run's)"
    )
    ap.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true", help="one JSON object per checkpoint instead of the table")
    args = ap.parse_args(argv)

    import torch

    from fp3.data.errors import DataError
    from fp3.model.checkpoint import CheckpointError
    from fp3.training.chunk_quality import checkpoint_chunk_quality, checkpoint_folders
    from fp3.training.errors import TrainingError

    torch.set_num_threads(max(1, args.threads))
    rows = []
    try:
        folders = [f for c in args.checkpoint for f in checkpoint_folders(c)]
        if not args.json:
            print(f"held-out windows of {args.manifest}; each figure (the demos' in brackets)")
            print(
                f"{'checkpoint':56s} {'step':>8s} {'weights':>7s} "
                + " ".join(f"{name:>16s}" for _, name in COLUMNS)
            )
        for folder in folders:
            row = checkpoint_chunk_quality(
                folder,
                args.manifest,
                ema=not args.raw,
                items=args.windows,
                seeds=args.seeds,
                seed=args.seed,
                device=args.device,
            )
            row = {"checkpoint": str(folder), **row}
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                step = "-" if row["step"] is None else str(row["step"])
                print(
                    f"{str(folder)[-56:]:56s} {step:>8s} {row['weights']:>7s} "
                    + " ".join(f"{_cell(row, key):>16s}" for key, _ in COLUMNS),
                    flush=True,
                )
    except (OSError, ValueError, DataError, CheckpointError, TrainingError) as e:
        print(f"chunk_quality: {e}", file=sys.stderr)
        return 2
    if rows and not args.json:
        print(
            f"{rows[0]['windows']} windows x {rows[0]['seeds']} noise seeds; spread: mean distance between seeds"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
