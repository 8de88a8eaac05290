"""Where base-frame points land in a viser browser client's view (shared by the browser tests)."""

from __future__ import annotations

import numpy as np


def project_to_page(points: np.ndarray, client, width: int, height: int) -> np.ndarray:  # noqa: ANN001
    """Pixel (u, v) of base-frame points in the browser's camera (three.js: vertical fov, +z up)."""
    pos = np.asarray(client.camera.position, dtype=float)
    forward = np.asarray(client.camera.look_at, dtype=float) - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - pos
    z = rel @ forward
    f = 0.5 * height / np.tan(0.5 * float(client.camera.fov))
    return np.stack([width / 2 + f * (rel @ right) / z, height / 2 - f * (rel @ up) / z], axis=1)
