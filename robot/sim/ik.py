"""Damped least-squares IK on the twin's MuJoCo model, with a null-space pull to the home posture."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from robot import panda
from robot.geometry import FloatArray
from robot.sim.scene import ARM_JOINTS, FLANGE_SITE


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Attributes:
    damping: the DLS damping lambda (larger is steadier near singularities, slower to converge).
    nullspace_gain: how strongly each iteration pulls redundant motion toward ``home``.
    max_iterations: iterations per solve.
    position_tolerance: stop when the position error (m) is below this ...
    rotation_tolerance: ... and the rotation error (rad) below this.
    max_step: largest joint change (rad) per iteration, for stability far from the target.
    """

    damping: float = 0.02
    nullspace_gain: float = 0.2
    max_iterations: int = 60
    position_tolerance: float = 1e-5
    rotation_tolerance: float = 1e-4
    max_step: float = 0.2


@dataclasses.dataclass(frozen=True)
class IKResult:
    q: FloatArray
    converged: bool
    position_error: float
    rotation_error: float
    iterations: int


class FlangeIK:
    """Solves for the 7 arm joints that put the ``flange`` site at a target pose (base frame).

    Works on a private ``MjData`` so the simulation's state is never touched.
    """

    def __init__(self, model: mujoco.MjModel, config: IKConfig | None = None, home: FloatArray | None = None) -> None:
        self.config = config or IKConfig()
        self.model = model
        self._data = mujoco.MjData(model)
        self._site = model.site(FLANGE_SITE).id
        self._qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._dadr = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self._home = panda.HOME_JOINT_POSITIONS.copy() if home is None else np.asarray(home, float)
        self._lo, self._hi = panda.JOINT_LIMITS
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def forward(self, q: FloatArray) -> FloatArray:
        """``T_base_flange`` at joint positions ``q``."""
        self._set(q)
        return self._flange_pose()

    def solve(self, T_base_flange: FloatArray, q_init: FloatArray) -> IKResult:
        cfg = self.config
        q = np.clip(np.asarray(q_init, dtype=np.float64).copy(), self._lo, self._hi)
        lam2 = cfg.damping**2
        err_p = err_r = np.inf
        it = 0
        for it in range(1, cfg.max_iterations + 1):
            self._set(q)
            T = self._flange_pose()
            e = np.concatenate([T_base_flange[:3, 3] - T[:3, 3], _rotation_error(T_base_flange[:3, :3], T[:3, :3])])
            err_p, err_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if err_p < cfg.position_tolerance and err_r < cfg.rotation_tolerance:
                return IKResult(q, True, err_p, err_r, it - 1)
            mujoco.mj_jacSite(self.model, self._data, self._jacp, self._jacr, self._site)
            J = np.vstack([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])
            JJt = J @ J.T + lam2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            # The undamped pseudo-inverse gives an exact null-space projector, so the pull to home never
            # leaks into the flange pose (a damped one would bias the solution).
            null = np.eye(7) - np.linalg.pinv(J, rcond=1e-4) @ J
            dq += null @ (cfg.nullspace_gain * (self._home - q))
            step = float(np.max(np.abs(dq)))
            if step > cfg.max_step:
                dq *= cfg.max_step / step
            q = np.clip(q + dq, self._lo, self._hi)
        self._set(q)
        T = self._flange_pose()
        err_p = float(np.linalg.norm(T_base_flange[:3, 3] - T[:3, 3]))
        err_r = float(np.linalg.norm(_rotation_error(T_base_flange[:3, :3], T[:3, :3])))
        converged = err_p < cfg.position_tolerance and err_r < cfg.rotation_tolerance
        return IKResult(q, converged, err_p, err_r, it)

    def _set(self, q: FloatArray) -> None:
        self._data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self._data)
        mujoco.mj_comPos(self.model, self._data)

    def _flange_pose(self) -> FloatArray:
        T = np.eye(4)
        T[:3, :3] = self._data.site_xmat[self._site].reshape(3, 3)
        T[:3, 3] = self._data.site_xpos[self._site]
        return T


def _rotation_error(R_target: FloatArray, R: FloatArray) -> FloatArray:
    """The rotation vector (base frame) that takes R to R_target."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (R_target @ R.T).reshape(-1))
    if q[0] < 0:
        q = -q
    vec = q[1:]
    s = np.linalg.norm(vec)
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, q[0])
    return vec / s * angle
