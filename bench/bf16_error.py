"""Where the bf16 inference path's error comes from, on a trained checkpoint and the twin's clouds (CPU).

Prints the largest position (mm) and rotation (degrees) difference between the fast path's chunk and the fp32
chunk on the same noise, for: the whole path in bf16 with the observation encoders in bf16 too; the default
(decoder bf16, encoders fp32); and the encoders alone in bf16 (decoder fp32). The split chose
``InferenceConfig.encoder_dtype``'s default. Accuracy only: the speed of each is bench/gpu.py's.

    python bench/bf16_error.py [--checkpoint fp3/checkpoints/clean_table_twin] [--seeds 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(ROOT / "fp3/checkpoints/clean_table_twin"))
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds (the worst is printed)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from fp3.model.fast import ChunkRunner, InferenceConfig, PackedDecoder, chunk_errors
    from fp3.model.policy import FP3Policy, proprio_from_state
    from fp3.perception import clouds_from_observation
    from fp3.runner.policies import checkpoint_perception
    from robot.sim import Twin, TwinConfig

    perception = checkpoint_perception(args.checkpoint)
    with Twin(TwinConfig(width=320, height=180, realtime=False)) as twin, twin.env() as env:
        env.reset()
        history = [env.observe(), env.observe()]
    clouds = [clouds_from_observation(o, perception) for o in history]
    pcs = {v: np.stack([c[v] for c in clouds]).astype(np.float32) for v in clouds[0]}
    proprio = np.stack([proprio_from_state(o.robot) for o in history])
    policy = FP3Policy.from_checkpoint(args.checkpoint, device="cpu", bf16=False)
    model, stats = policy.model, policy.stats
    lang = np.zeros(policy.cfg.lang_dim, np.float32)
    pc, pr, la = policy._inputs(pcs, proprio, None, lang)
    reference = ChunkRunner(model, config=InferenceConfig(dtype="fp32"), num_inference_steps=10)

    encoders_only = ChunkRunner(
        model, config=InferenceConfig(dtype="bf16", encoder_dtype="bf16"), num_inference_steps=10
    )
    encoders_only.decoder = PackedDecoder(model, dtype=model.dtype, stream_dtype=model.dtype)
    variants = {
        "all bf16 (encoder_dtype='bf16')": ChunkRunner(
            model, config=InferenceConfig(dtype="bf16", encoder_dtype="bf16"), num_inference_steps=10
        ),
        "decoder bf16, encoders fp32 (default)": ChunkRunner(
            model, config=InferenceConfig(dtype="bf16"), num_inference_steps=10
        ),
        "encoders bf16, decoder fp32": encoders_only,
    }
    print(f"{args.checkpoint}: bf16 vs fp32 chunk on the same noise, worst of {args.seeds} seeds")
    print("| variant | mm | deg |\n|---|---|---|")
    for name, runner in variants.items():
        worst = [0.0, 0.0]
        for seed in range(args.seeds):
            g = torch.Generator().manual_seed(seed)
            noise = torch.randn(1, model.cfg.pred_horizon, model.cfg.action_dim, generator=g)
            mm, deg = chunk_errors(
                reference(pc, pr, la, noise=noise)[0], runner(pc, pr, la, noise=noise)[0], stats=stats
            )
            worst = [max(worst[0], mm), max(worst[1], deg)]
        print(f"| {name} | {worst[0]:.2f} | {worst[1]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
