"""A ZED-like depth noise model for the twin: range limits, holes, edge flying pixels, range-growing noise."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import numpy.typing as npt


@dataclasses.dataclass(frozen=True)
class DepthNoiseConfig:
    """Attributes:
    hole_probability: chance that a pixel seeds a hole (a small square of NaN).
    hole_size: side (pixels) of each hole.
    edge_threshold: a depth jump (m) within a 3x3 window that marks a depth edge.
    flying_pixel_probability: chance that an edge pixel takes a depth between the near and far side.
    edge_invalid_probability: chance that an edge pixel is NaN instead.
    noise_at_1m: standard deviation (m) of the depth noise at 1 m; it grows with the square of range,
        as stereo depth error does.
    """

    hole_probability: float = 0.002
    hole_size: int = 3
    edge_threshold: float = 0.05
    flying_pixel_probability: float = 0.5
    edge_invalid_probability: float = 0.3
    noise_at_1m: float = 0.004


def apply_depth_noise(
    depth: npt.NDArray[np.float32], config: DepthNoiseConfig, rng: np.random.Generator
) -> npt.NDArray[np.float32]:
    """A noisy copy of ``depth`` (metres, NaN invalid)."""
    out = depth.astype(np.float32).copy()
    h, w = out.shape
    padded = np.pad(out, 1, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3))
    with warnings.catch_warnings():  # all-NaN windows (inside holes) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        near = np.nanmin(windows, axis=(2, 3))
        far = np.nanmax(windows, axis=(2, 3))
    with np.errstate(invalid="ignore"):
        edges = (far - near) > config.edge_threshold
    u = rng.random((h, w))
    flying = edges & (u < config.flying_pixel_probability)
    blend = rng.random((h, w)).astype(np.float32)
    out[flying] = (near + blend * (far - near))[flying]
    out[edges & ~flying & (u > 1.0 - config.edge_invalid_probability)] = np.nan
    out += (rng.standard_normal((h, w)) * config.noise_at_1m * out**2).astype(np.float32)
    seeds = np.argwhere(rng.random((h, w)) < config.hole_probability)
    for r, c in seeds:
        out[r : r + config.hole_size, c : c + config.hole_size] = np.nan
    return out
