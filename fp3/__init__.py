"""FP3: the policy (network, diffusion, point clouds, datasets, training, inference) and the ``fp3`` CLI."""

__version__ = "0.1.0"
