"""Values a robot cannot have: an episode holding any of them is refused whole, before it is converted or
counted in the normalisation statistics, with the episode, key and step named.

The bounds are loose on purpose: they catch corrupt files, unit mistakes (mm for m) and random bytes, never a
real episode. A Panda reaches 0.855 m from its base and moves its flange at 1.7 m/s at most (Franka's
datasheet), so 0.11 m per 15 Hz tick; the bounds below are three times the reach and over four times that step.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from fp3.data.errors import ImplausibleEpisodeError

#: farthest a flange position (or a target) may lie from the base (m)
MAX_REACH_M = 3.0
#: largest change of the flange position (or of the target) between two consecutive ticks (m)
MAX_STEP_M = 0.5
#: gripper positions are in [0, 1]; a little either side is sensor noise
GRIPPER_RANGE = (-0.1, 1.1)
#: Euler angles (rad) from any converter lie in [-pi, pi]; past 2 pi something else was stored
MAX_ANGLE_RAD = 2 * np.pi


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])


def check_values(source: str, arrays: dict[str, npt.ArrayLike], *, positions: tuple[str, ...] = ()) -> None:
    """Refuse ``arrays`` (key -> (T, ...) values of one episode) holding a non-finite value; for the keys in
    ``positions`` (whose first three columns are xyz in m, base frame), a point beyond :data:`MAX_REACH_M` or a
    step beyond :data:`MAX_STEP_M`. Raises :class:`ImplausibleEpisodeError` naming ``source``, the key and step."""
    for key, value in arrays.items():
        a = np.asarray(value, dtype=np.float64)
        if a.ndim == 1:
            a = a[:, None]
        if a.size == 0:
            continue
        bad = ~np.isfinite(a)
        if bad.any():
            raise ImplausibleEpisodeError(
                f"{source}: {key} holds NaN or inf (first at step {_first_bad(bad)})"
            )
        if key in positions:
            xyz = a[:, :3]
            with np.errstate(over="ignore"):  # random bytes reach 1e308: their norm is inf, and refused
                dist = np.linalg.norm(xyz, axis=1)
            if (far := dist > MAX_REACH_M).any():
                t = int(np.flatnonzero(far)[0])
                raise ImplausibleEpisodeError(
                    f"{source}: {key} is {dist[t]:.3g} m from the robot base at step {t} (more than "
                    f"{MAX_REACH_M:g} m: not a position a robot reaches; metres expected)"
                )
            if len(xyz) > 1:
                with np.errstate(over="ignore", invalid="ignore"):
                    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
                if (jump := step > MAX_STEP_M).any():
                    t = int(np.flatnonzero(jump)[0])
                    raise ImplausibleEpisodeError(
                        f"{source}: {key} jumps {step[t]:.3g} m between steps {t} and {t + 1} (more than "
                        f"{MAX_STEP_M:g} m in one tick: no robot moves so fast)"
                    )


def check_raw_episode(
    source: str,
    *,
    cartesian_position: npt.ArrayLike,
    gripper_position: npt.ArrayLike,
    action_cartesian_position: npt.ArrayLike,
    action_gripper_position: npt.ArrayLike,
) -> None:
    """The checks of :func:`check_values` on a raw episode's proprio and actions, plus the gripper's range and
    the Euler angles' (DROID ``cartesian_position``: xyz m then extrinsic Euler xyz rad)."""
    arrays = {
        "observation/robot_state/cartesian_position": cartesian_position,
        "observation/robot_state/gripper_position": gripper_position,
        "action/cartesian_position": action_cartesian_position,
        "action/gripper_position": action_gripper_position,
    }
    check_values(
        source,
        arrays,
        positions=("observation/robot_state/cartesian_position", "action/cartesian_position"),
    )
    lo, hi = GRIPPER_RANGE
    for key in ("observation/robot_state/gripper_position", "action/gripper_position"):
        g = np.asarray(arrays[key], np.float64).reshape(-1)
        if ((g < lo) | (g > hi)).any():
            t = int(np.flatnonzero((g < lo) | (g > hi))[0])
            raise ImplausibleEpisodeError(
                f"{source}: {key} is {g[t]:.3g} at step {t}; gripper positions are in [0, 1]"
            )
    for key in ("observation/robot_state/cartesian_position", "action/cartesian_position"):
        ang = np.asarray(arrays[key], np.float64).reshape(-1, 6)[:, 3:6]
        if (np.abs(ang) > MAX_ANGLE_RAD).any():
            t = _first_bad(np.abs(ang) > MAX_ANGLE_RAD)
            raise ImplausibleEpisodeError(
                f"{source}: {key} holds an Euler angle of {np.abs(ang[t]).max():.3g} rad at step {t} (radians "
                "in [-pi, pi] expected)"
            )
