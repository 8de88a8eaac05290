"""Facts about the Franka Emika Panda shared by the twin, the IK, the safety layer and the real driver.

Joint limits, from the outside in (rad):

- :data:`DATASHEET_JOINT_LIMITS`: Franka's datasheet, the mechanical range; the twin's MJCF joints use it.
- :data:`JOINT_LIMITS`: the limits the Polymetis Franka client enforces (``limits.joint_pos_lower`` /
  ``joint_pos_upper`` of fairo's ``polymetis/conf/robot_client/franka_hardware.yaml``, which DROID's
  ``config/panda/franka_hardware.yaml`` repeats). They are the datasheet rounded to 0.01 rad after taking 0.1 rad
  off, so they are up to 2.8 mrad tighter than "datasheet less 0.1" on joints 2, 4 and 6 (and 2.7 mrad looser on
  the others). The twin's position servos and the real server clip at these.
- :data:`POLYMETIS_PUSHBACK_MARGIN`: Polymetis's safety controller (``safety_controller.margins.joint_pos``)
  starts pushing a joint back with a spring (stiffness 50) this far inside :data:`JOINT_LIMITS`. A target in that
  zone is not tracked (the arm sags away from it, and near the hard limit the server ends the controller).
- :data:`JOINT_LIMIT_MARGIN`: how far inside :data:`JOINT_LIMITS` the safety layer and the IK keep every joint
  target: outside the push-back zone by 0.05 rad. (DROID's IK keeps 0.3 rad from the datasheet; ours keeps 0.347
  to 0.353 rad from it.)
"""

from __future__ import annotations

import numpy as np

from robot.errors import ConfigError

#: Joint limits (rad) of the Panda in Franka's datasheet (and the MJCF of the twin).
DATASHEET_JOINT_LIMITS: tuple[np.ndarray, np.ndarray] = (
    np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
)

#: Joint limits (rad) that the Polymetis Franka client enforces (fairo franka_hardware.yaml ``limits``).
JOINT_LIMITS: tuple[np.ndarray, np.ndarray] = (
    np.array([-2.80, -1.66, -2.80, -2.97, -2.80, 0.08, -2.80]),
    np.array([2.80, 1.66, 2.80, -0.17, 2.80, 3.65, 2.80]),
)

#: Polymetis's safety controller pushes back from this far (rad) inside :data:`JOINT_LIMITS`.
POLYMETIS_PUSHBACK_MARGIN: float = 0.2

#: Joint targets stay this far (rad) inside :data:`JOINT_LIMITS`: outside the push-back zone.
JOINT_LIMIT_MARGIN: float = 0.25

#: DROID's reset pose: [0, -pi/5, 0, -4pi/5, 0, 3pi/5, 0].
HOME_JOINT_POSITIONS: np.ndarray = np.array([0.0, -np.pi / 5, 0.0, -4 * np.pi / 5, 0.0, 3 * np.pi / 5, 0.0])

#: Distance (m) from joint 7's frame to the flange (``panda_link8``) along its z axis.
FLANGE_OFFSET: float = 0.107


def check_joint_limit_margin(field: str, margin: object) -> None:
    """Raise :class:`~robot.errors.ConfigError` unless ``margin`` keeps targets out of Polymetis's push-back zone."""
    if not isinstance(margin, (int, float)) or not POLYMETIS_PUSHBACK_MARGIN <= margin < 0.5:
        raise ConfigError(
            f"{field} must be in [{POLYMETIS_PUSHBACK_MARGIN}, 0.5) rad, got {margin!r}: it is measured from the "
            f"Polymetis server's joint limits, whose safety controller pushes back from "
            f"{POLYMETIS_PUSHBACK_MARGIN} rad inside them (a target there is not tracked)"
        )
