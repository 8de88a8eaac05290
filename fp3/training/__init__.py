"""Training FP3: pre-training (``fp3 train``), LoRA post-training (``fp3 finetune``), merging (``fp3 export``).

Modules (import what you need; only :mod:`fp3.training.config` is light, the rest pull in torch):

- :mod:`fp3.training.config`: frozen dataclass configs with the paper's values as defaults.
- :mod:`fp3.training.optim`: AdamW parameter groups (no weight decay on norms and biases), cosine + warm-up.
- :mod:`fp3.training.sampler`: the world-size-independent global-batch sampler (a distributed sampler).
- :mod:`fp3.training.loss`: the epsilon-MSE with per-item noise, so 1 and N processes see the same noise.
- :mod:`fp3.training.lora`: LoRA through peft (r 32, alpha 16, Gaussian init), content hashes, merging.
- :mod:`fp3.training.state`: atomic checkpoints and resume.
- :mod:`fp3.training.loop`: :func:`run_training`, the loop (DDP/FSDP under torchrun).
- :mod:`fp3.training.chunk_quality`: the chunk-quality figures (jerk, spread across noise seeds, errors over
  the executed steps, gripper crossings) beside the demos', at every validation and for saved checkpoints.
- :mod:`fp3.training.synthetic`: small processed episodes for tests and benchmarks.

See docs/training.md.
"""
