"""Panda forward and inverse kinematics on the twin's own model (pytorch-kinematics on the gym-hil MJCF).

Frames: the base is ``link0`` (x forward, y left, z up). The end effector is the flange ``panda_link8``:
joint 7's frame (``link7`` in the MJCF) translated by :data:`robot.panda.FLANGE_OFFSET` along its z axis,
with the same orientation as ``link7``. (The MJCF's ``attachment`` body is rotated 135 deg about z and is
*not* the flange.) Units: metres, radians. Poses are 4x4 float64 ``T_base_flange``.

The inverse kinematics is a damped-least-squares iteration warm-started from the measured joints, with the
joint limits (less a margin) enforced at every step and a null-space pull towards the home posture, so the
redundant seventh degree of freedom (the elbow) does not drift over an episode.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import threading
import xml.etree.ElementTree as ET

import numpy as np
import numpy.typing as npt

from robot import panda
from robot.assets import panda_xml_path
from robot.errors import ConfigError
from robot.geometry import FloatArray

#: The MJCF bodies that bound the arm's serial chain.
ROOT_BODY = "link0"
LAST_LINK_BODY = "link7"
JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Damped-least-squares IK settings.

    Attributes:
        damping: lambda (m-equivalent) of the damped pseudo-inverse J^T (J J^T + lambda^2 I)^-1; larger is
            more robust near singularities and slower to converge.
        max_iterations: iterations per solve; each costs one FK + Jacobian (about 1 ms on one CPU core).
        position_tolerance: stop when the flange position error is below this (m).
        rotation_tolerance: ... and the orientation error is below this (rad).
        max_step: largest joint change (rad) in one iteration, per joint.
        nullspace_gain: fraction of the distance to ``home`` taken per iteration in the Jacobian's null space.
        joint_limit_margin: the solution stays this far (rad) inside the Polymetis server's joint limits
            (:data:`robot.panda.JOINT_LIMITS`), as the safety layer's targets do.
        rotation_weight: weight (m/rad) of the orientation error against the position error.
    """

    damping: float = 0.05
    max_iterations: int = 50
    position_tolerance: float = 1e-4
    rotation_tolerance: float = 1e-3
    max_step: float = 0.2
    nullspace_gain: float = 0.05
    joint_limit_margin: float = panda.JOINT_LIMIT_MARGIN
    rotation_weight: float = 0.5

    def __post_init__(self) -> None:
        for name in ("damping", "position_tolerance", "rotation_tolerance", "max_step", "rotation_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"ik.{name} must be a positive number, got {value}")
        if self.max_iterations < 1:
            raise ConfigError(f"ik.max_iterations must be at least 1, got {self.max_iterations}")
        if not 0 <= self.nullspace_gain <= 1:
            raise ConfigError(f"ik.nullspace_gain must be in [0, 1], got {self.nullspace_gain}")
        panda.check_joint_limit_margin("ik.joint_limit_margin", self.joint_limit_margin)


@dataclasses.dataclass(frozen=True)
class IKResult:
    """One IK solve.

    Attributes:
        q: (7,) joint positions (rad), inside the joint limits less the margin.
        position_error: remaining flange position error (m).
        rotation_error: remaining flange orientation error (rad).
        iterations: iterations used.
        converged: whether both errors are within the tolerances.
    """

    q: FloatArray
    position_error: float
    rotation_error: float
    iterations: int
    converged: bool


def _kinematic_mjcf(xml_text: str) -> str:
    """The MJCF with its meshes and mesh geoms removed: the kinematic tree is untouched, and MuJoCo then
    compiles it in milliseconds instead of loading some 70 mesh files."""
    root = ET.fromstring(xml_text)
    for parent in root.iter():
        for child in list(parent):
            if child.tag == "mesh" or (child.tag == "geom" and "mesh" in child.attrib):
                parent.remove(child)
    return ET.tostring(root, encoding="unicode")


@functools.cache
def _serial_chain():  # noqa: ANN202 - pytorch_kinematics.SerialChain, imported lazily
    import torch
    from pytorch_kinematics import chain as pk_chain
    from pytorch_kinematics import mjcf as pk_mjcf

    xml = _kinematic_mjcf(panda_xml_path().read_text())
    if re.search(r'file="', xml):
        raise ConfigError(f"{panda_xml_path()}: unexpected file references left after removing the meshes")
    full = pk_mjcf.build_chain_from_mjcf(xml)
    chain = pk_chain.SerialChain(full, LAST_LINK_BODY, ROOT_BODY).to(dtype=torch.float64)
    names = tuple(chain.get_joint_parameter_names())
    if names != JOINT_NAMES:
        raise ConfigError(f"{panda_xml_path()}: expected the arm joints {JOINT_NAMES}, found {names}")
    return chain


class PandaKinematics:
    """FK, Jacobian and IK of the Panda's flange on the twin's MJCF. Thread-safe; build once and reuse."""

    def __init__(self, config: IKConfig | None = None, *, home: npt.ArrayLike | None = None) -> None:
        import torch

        self._torch = torch
        self.config = config or IKConfig()
        self._chain = _serial_chain()
        self._lock = threading.Lock()
        lower, upper = panda.JOINT_LIMITS
        self.q_min = lower + self.config.joint_limit_margin
        self.q_max = upper - self.config.joint_limit_margin
        self.home = np.asarray(panda.HOME_JOINT_POSITIONS if home is None else home, dtype=np.float64)
        if self.home.shape != (7,):
            raise ConfigError(f"ik home posture must be 7 joint positions, got shape {self.home.shape}")
        # The chain as numbers, read once from pytorch-kinematics' parse of the MJCF: per revolute joint, the
        # fixed transform from its parent (link offset, then joint offset) and its axis. FK and Jacobian are
        # then a few 4x4 products in numpy: about 50x cheaper per IK iteration than through torch, which
        # matters inside the 15 Hz loop (bench/hardware.py).
        self._frames: list[tuple[FloatArray, FloatArray]] = []
        for frame in self._chain._serial_frames:
            if frame.joint.joint_type != "revolute":
                continue
            L = np.eye(4) if frame.link.offset is None else frame.link.offset.get_matrix()[0].numpy()
            J = np.eye(4) if frame.joint.offset is None else frame.joint.offset.get_matrix()[0].numpy()
            axis = frame.joint.axis.numpy().astype(np.float64)
            self._frames.append(
                (np.asarray(L, np.float64) @ np.asarray(J, np.float64), axis / np.linalg.norm(axis))
            )
        if len(self._frames) != 7:
            raise ConfigError(
                f"{panda_xml_path()}: expected 7 revolute arm joints, found {len(self._frames)}"
            )
        self._T_link7_flange = np.eye(4)
        self._T_link7_flange[2, 3] = panda.FLANGE_OFFSET
        #: every joint turns about its own z (the Panda's MJCF): the chain then needs no general rotation
        self._z_axes = all(np.array_equal(axis, [0.0, 0.0, 1.0]) for _, axis in self._frames)

    def _chain_poses(self, q: FloatArray) -> tuple[FloatArray, list[tuple[FloatArray, FloatArray]]]:
        """T_base_flange and, per joint, (its axis, its origin) in the base frame."""
        T = np.eye(4)
        joints = []
        for (F, axis), theta in zip(self._frames, q):
            T = T @ F
            joints.append((T[:3, :3] @ axis, T[:3, 3].copy()))
            if self._z_axes:
                # T @ Rz(theta), written out on T's first two columns: the same product as the general
                # rotation below (to rounding), for a quarter of an IK iteration's cost.
                c, s = math.cos(theta), math.sin(theta)
                x = T[:, 0].copy()
                T[:, 0] = x * c + T[:, 1] * s
                T[:, 1] = T[:, 1] * c - x * s
            else:
                T = T @ _axis_rotation(axis, float(theta))
        return T @ self._T_link7_flange, joints

    def _fk_jacobian(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(T_base_flange (4, 4), geometric Jacobian (6, 7) of the flange in the base frame: [v; w])."""
        T, joints = self._chain_poses(np.asarray(q, dtype=np.float64))
        z = np.array([j[0] for j in joints])
        r = T[:3, 3] - np.array([j[1] for j in joints])
        J = np.empty((6, 7))
        J[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]  # z x r, written out: np.cross costs more than the maths
        J[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
        J[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
        J[3:] = z.T
        return T, J

    def forward(self, q: npt.ArrayLike) -> FloatArray:
        """``T_base_flange`` (4, 4) for joint positions ``q`` (7,) in rad."""
        return self._chain_poses(_as_joints(q))[0]

    def forward_torch(self, q: npt.ArrayLike) -> FloatArray:
        """The same through pytorch-kinematics (the reference the numpy chain is tested against)."""
        torch = self._torch
        with self._lock:
            T_base_link7 = (
                self._chain.forward_kinematics(torch.from_numpy(_as_joints(q))).get_matrix()[0].numpy()
            )
        return T_base_link7 @ self._T_link7_flange

    def jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """The flange's geometric Jacobian (6, 7) in the base frame: rows are linear then angular velocity."""
        return self._fk_jacobian(_as_joints(q))[1]

    def inverse(self, T_base_flange: npt.ArrayLike, q0: npt.ArrayLike) -> IKResult:
        """Joint positions that put the flange at ``T_base_flange``, starting from ``q0`` (the measured joints).

        Never raises for an unreachable target: it returns the best joints found, with ``converged`` False
        and the remaining errors, so the caller decides.
        """
        cfg = self.config
        target = np.asarray(T_base_flange, dtype=np.float64)
        if target.shape != (4, 4) or not np.all(np.isfinite(target)):
            raise ValueError(f"IK target must be a finite (4, 4) pose, got {target.shape}")
        q = np.clip(_as_joints(q0), self.q_min, self.q_max)
        w = np.array([1.0, 1.0, 1.0, cfg.rotation_weight, cfg.rotation_weight, cfg.rotation_weight])
        lam2 = cfg.damping**2
        best: tuple[float, FloatArray, float, float] | None = None
        iterations = 0
        for iterations in range(1, cfg.max_iterations + 1):
            T, J = self._fk_jacobian(q)
            e_p = target[:3, 3] - T[:3, 3]
            e_r = _rotation_error(target[:3, :3], T[:3, :3])
            p_err, r_err = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
            score = p_err + cfg.rotation_weight * r_err
            if best is None or score < best[0]:
                best = (score, q.copy(), p_err, r_err)
            # Even a target already reached gets one step, so the null-space pull keeps working while the
            # arm holds a pose.
            if iterations > 1 and p_err < cfg.position_tolerance and r_err < cfg.rotation_tolerance:
                return IKResult(
                    q=q, position_error=p_err, rotation_error=r_err, iterations=iterations - 1, converged=True
                )
            Jw = J * w[:, None]
            e = np.concatenate([e_p, e_r]) * w
            # J^+ = J^T (J J^T + lambda^2 I)^-1: a 6x6 solve instead of a 7x7 inverse.
            JJt = Jw @ Jw.T + lam2 * np.eye(6)
            dq = Jw.T @ np.linalg.solve(JJt, e)
            # The null-space projector comes from the exact SVD, not the damped inverse: a damped
            # projector leaks the home pull into the flange pose and the solve never converges.
            _, s, vt = np.linalg.svd(Jw)
            V = vt[: int(np.sum(s > 1e-6 * max(s[0], 1e-12)))]
            dq = dq + (cfg.nullspace_gain * (self.home - q)) @ (np.eye(7) - V.T @ V)
            dq = np.clip(dq, -cfg.max_step, cfg.max_step)
            q = np.clip(q + dq, self.q_min, self.q_max)
        T = self.forward(q)
        p_err = float(np.linalg.norm(target[:3, 3] - T[:3, 3]))
        r_err = float(np.linalg.norm(_rotation_error(target[:3, :3], T[:3, :3])))
        converged = p_err < cfg.position_tolerance and r_err < cfg.rotation_tolerance
        if not converged and best is not None and best[0] < p_err + cfg.rotation_weight * r_err:
            _, q, p_err, r_err = best
        return IKResult(
            q=q, position_error=p_err, rotation_error=r_err, iterations=iterations, converged=converged
        )


def _axis_rotation(axis: FloatArray, theta: float) -> FloatArray:
    """The 4x4 rotation by ``theta`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    T = np.eye(4)
    T[:3, :3] += math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)
    return T


def _as_joints(q: npt.ArrayLike) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise ValueError(f"joint positions must be 7 finite numbers (rad), got {q}")
    return q


def _rotation_error(R_target: FloatArray, R: FloatArray) -> FloatArray:
    """The rotation vector (rad, base frame) that takes ``R`` to ``R_target``: log(R_target R^T)."""
    D = R_target @ R.T
    w = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    cos = min(max((D[0, 0] + D[1, 1] + D[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return 0.5 * w  # log of a near-identity rotation: the skew part
    if angle > math.pi - 1e-3:
        from scipy.spatial.transform import Rotation  # near pi the skew part vanishes: the careful way

        return Rotation.from_matrix(D).as_rotvec()
    return w * (angle / (2.0 * math.sin(angle)))


@functools.cache
def default_kinematics() -> PandaKinematics:
    """A shared :class:`PandaKinematics` with the default IK settings (the model is parsed once)."""
    return PandaKinematics()
