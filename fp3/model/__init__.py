"""The FP3 network: config, Uni3D point encoders, fusion encoder + causal adaLN decoder, DDIM, weights I/O.

``from fp3.model import FP3Model, ModelConfig, get_config``; the inference API is
:class:`fp3.model.policy.FP3Policy`. See docs/model.md.
"""

from fp3.model.config import ModelConfig, PointEncoderConfig, get_config
from fp3.model.model import FP3Model, count_parameters
from fp3.model.normalization import NormStats

__all__ = ["FP3Model", "ModelConfig", "NormStats", "PointEncoderConfig", "count_parameters", "get_config"]
