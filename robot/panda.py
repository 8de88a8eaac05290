"""Facts about the Franka Emika Panda shared by the twin and the real driver."""

from __future__ import annotations

import numpy as np

#: Joint limits (rad) of the Panda, as in Franka's datasheet and the MJCF the twin uses.
JOINT_LIMITS: tuple[np.ndarray, np.ndarray] = (
    np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
)

#: DROID's reset pose: [0, -pi/5, 0, -4pi/5, 0, 3pi/5, 0].
HOME_JOINT_POSITIONS: np.ndarray = np.array([0.0, -np.pi / 5, 0.0, -4 * np.pi / 5, 0.0, 3 * np.pi / 5, 0.0])

#: Distance (m) from joint 7's frame to the flange (``panda_link8``) along its z axis.
FLANGE_OFFSET: float = 0.107
