"""The TorchScript part of the fake Polymetis client (no ``from __future__ import annotations`` here: TorchScript
reads these annotations as objects)."""

import io

import torch


class ParamDictContainer(torch.nn.Module):
    """fairo robot_interface.py's container that lets TorchScript script a parameter dictionary."""

    param_dict: dict[str, torch.Tensor]

    def __init__(self, param_dict: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.param_dict = param_dict

    def forward(self) -> dict[str, torch.Tensor]:
        return self.param_dict


def script(param_dict: dict[str, torch.Tensor]) -> torch.jit.ScriptModule:
    """What ``update_current_policy`` does first, every call: ``torch.jit.script(ParamDictContainer(param_dict))``
    (raises as TorchScript does for what it cannot script)."""
    return torch.jit.script(ParamDictContainer(param_dict))


def load_params(blob: bytes) -> dict[str, torch.Tensor]:
    """What the server's libtorch does with the streamed bytes (``param_dict_load``): load the module, call it."""
    return dict(torch.jit.load(io.BytesIO(blob))())


# The joint impedance policy that ``start_joint_impedance`` scripts ------------------------------------------------
#
# fairo's torchcontrol at 0a01a7fa: ``RobotInterface.start_joint_impedance`` builds
# ``toco.policies.HybridJointImpedanceControl`` (``adaptive=True``) or ``JointImpedanceControl`` around the client's
# ``RobotModelPinocchio`` and hands it to ``send_torch_policy``, which ``torch.jit.script``s the whole module tree
# (policy, ``InverseDynamics``, ``HybridJointSpacePD`` / ``JointSpacePD``, the robot model) and streams the saved
# archive to ``SetController``. Below is the same tree, with the same classes, attributes, exported methods and
# forward code (torchcontrol/_module.py, policies/impedance.py, modules/feedback.py, modules/feedforward.py). The
# one stand-in is the robot model: Pinocchio's C++ class (``torch.classes.torchscript_pinocchio``) is replaced by
# the Panda's DH chain in TorchScript (forward kinematics, Jacobian, a gravity-only inverse dynamics), so scripting
# compiles a comparable amount of code: the fake's start takes as long as scripting such a policy takes here.

# Franka's modified (Craig) DH parameters of the Panda (a, d, alpha), then the flange 0.107 m along joint 7's z.
_PANDA_DH = [
    [0.0, 0.333, 0.0],
    [0.0, 0.0, -1.5707963267948966],
    [0.0, 0.316, 1.5707963267948966],
    [0.0825, 0.0, 1.5707963267948966],
    [-0.0825, 0.384, -1.5707963267948966],
    [0.0, 0.0, 1.5707963267948966],
    [0.088, 0.0, 1.5707963267948966],
]
_FLANGE_D = 0.107
#: Rough link masses (kg) for the stand-in's gravity term (Franka's published inertial estimates, rounded).
_PANDA_MASSES = [4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74]


def _to_tensor(value) -> torch.Tensor:  # noqa: ANN001 - torchcontrol.utils.to_tensor
    if torch.is_tensor(value):
        return value.to(torch.Tensor())
    return torch.tensor(value).to(torch.Tensor())


def _diagonalize_gain(value: torch.Tensor) -> torch.Tensor:
    assert value.ndim == 1 or value.ndim == 2, "Input gain has to be 1 or 2 dimensional tensor!"
    return torch.diag(value) if value.ndim == 1 else value


class ControlModule(torch.nn.Module):
    """torchcontrol/_module.py ``ControlModule``: parameters recorded in a dict, updated by an exported method."""

    _param_dict: dict[str, torch.Tensor]

    def __init__(self) -> None:
        self._param_dict = {"_": torch.Tensor()}
        super().__init__()

    def register_parameter(self, name: str, param) -> None:  # noqa: ANN001
        super().register_parameter(name, param)
        self._param_dict[name] = param

    @torch.jit.export
    def update(self, update_dict: dict[str, torch.Tensor]) -> None:
        for name in update_dict.keys():
            self._param_dict[name].data.copy_(update_dict[name])


class PolicyModule(ControlModule):
    """torchcontrol/_module.py ``PolicyModule``: a ``ControlModule`` with a termination flag."""

    _terminated: bool
    _log_info: bool

    def __init__(self) -> None:
        super().__init__()
        self._terminated = False
        self._log_info = False

    @torch.jit.export
    def is_terminated(self) -> bool:
        return self._terminated

    @torch.jit.export
    def set_terminated(self) -> None:
        if self._log_info:
            print("Setting Torch policy to terminated.")
        self._terminated = True


class PandaModel(torch.nn.Module):
    """Stands in for ``toco.models.RobotModelPinocchio`` (same method names and signatures)."""

    def __init__(self) -> None:
        super().__init__()
        self.dh = torch.tensor(_PANDA_DH, dtype=torch.float64)
        self.masses = torch.tensor(_PANDA_MASSES, dtype=torch.float64)
        self.flange_d = _FLANGE_D
        self.ee_link_idx = 8

    def _link(self, a: float, d: float, alpha: float, theta: torch.Tensor) -> torch.Tensor:
        ca, sa = torch.cos(torch.tensor(alpha)), torch.sin(torch.tensor(alpha))
        ct, st = torch.cos(theta), torch.sin(theta)
        T = torch.eye(4, dtype=torch.float64)
        T[0, 0], T[0, 1], T[0, 3] = ct, -st, a
        T[1, 0], T[1, 1], T[1, 2], T[1, 3] = st * ca, ct * ca, -sa, -d * sa
        T[2, 0], T[2, 1], T[2, 2], T[2, 3] = st * sa, ct * sa, ca, d * ca
        return T

    def _frames(self, joint_positions: torch.Tensor) -> list[torch.Tensor]:
        q = joint_positions.to(torch.float64)
        frames: list[torch.Tensor] = []
        T = torch.eye(4, dtype=torch.float64)
        for i in range(7):
            T = T @ self._link(float(self.dh[i, 0]), float(self.dh[i, 1]), float(self.dh[i, 2]), q[i])
            frames.append(T)
        flange = torch.eye(4, dtype=torch.float64)
        flange[2, 3] = self.flange_d
        frames.append(T @ flange)
        return frames

    def get_link_name_from_idx(self, link_idx: int) -> str:
        return "panda_link" + str(link_idx)

    def forward_kinematics(
        self, joint_positions: torch.Tensor, link_name: str = ""
    ) -> tuple[torch.Tensor, torch.Tensor]:
        T = self._frames(joint_positions)[-1]
        R = T[:3, :3]
        # The rotation as a quaternion (x, y, z, w), from the largest of its four squared components.
        q2 = torch.stack(
            [
                1.0 + R[0, 0] - R[1, 1] - R[2, 2],
                1.0 - R[0, 0] + R[1, 1] - R[2, 2],
                1.0 - R[0, 0] - R[1, 1] + R[2, 2],
                1.0 + R[0, 0] + R[1, 1] + R[2, 2],
            ]
        )
        k = int(torch.argmax(q2))
        s = 2.0 * torch.sqrt(q2[k])
        if k == 3:
            quat = torch.stack(
                [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
            )
        elif k == 0:
            quat = torch.stack(
                [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
            )
        elif k == 1:
            quat = torch.stack(
                [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
            )
        else:
            quat = torch.stack(
                [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
            )
        return T[:3, 3].to(joint_positions), quat.to(joint_positions)

    def compute_jacobian(self, joint_positions: torch.Tensor, link_name: str = "") -> torch.Tensor:
        frames = self._frames(joint_positions)
        p_ee = frames[-1][:3, 3]
        J = torch.zeros(6, 7, dtype=torch.float64)
        for i in range(7):
            z = frames[i][:3, 2]
            J[:3, i] = torch.linalg.cross(z, p_ee - frames[i][:3, 3])
            J[3:, i] = z
        return J.to(joint_positions)

    def inverse_dynamics(
        self,
        joint_positions: torch.Tensor,
        joint_velocities: torch.Tensor,
        joint_accelerations: torch.Tensor,
    ) -> torch.Tensor:
        frames = self._frames(joint_positions)
        tau = torch.zeros(7, dtype=torch.float64)
        g = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)
        for k in range(7):
            p_k = frames[k][:3, 3]
            for i in range(k + 1):
                z = frames[i][:3, 2]
                tau[i] = tau[i] - torch.dot(torch.linalg.cross(z, p_k - frames[i][:3, 3]), self.masses[k] * g)
        tau = tau + 0.1 * joint_velocities.to(torch.float64) + 0.5 * joint_accelerations.to(torch.float64)
        return tau.to(joint_positions)


class InverseDynamics(ControlModule):
    """torchcontrol/modules/feedforward.py ``InverseDynamics``."""

    def __init__(self, robot_model: torch.nn.Module, ignore_gravity: bool = True) -> None:
        super().__init__()
        self.robot_model = robot_model
        self.ignore_gravity = ignore_gravity

    def forward(
        self, q_current: torch.Tensor, qd_current: torch.Tensor, qdd_desired: torch.Tensor
    ) -> torch.Tensor:
        result = self.robot_model.inverse_dynamics(q_current, qd_current, qdd_desired)
        if self.ignore_gravity:
            result -= self.robot_model.inverse_dynamics(
                q_current, torch.zeros_like(q_current), torch.zeros_like(q_current)
            )
        return result


class JointSpacePD(ControlModule):
    """torchcontrol/modules/feedback.py ``JointSpacePD``."""

    def __init__(self, Kp: torch.Tensor, Kd: torch.Tensor) -> None:  # noqa: N803
        super().__init__()
        Kp = _diagonalize_gain(_to_tensor(Kp))
        Kd = _diagonalize_gain(_to_tensor(Kd))
        assert Kp.shape == Kd.shape
        self.Kp = torch.nn.Parameter(Kp)
        self.Kd = torch.nn.Parameter(Kd)

    def forward(
        self,
        joint_pos_current: torch.Tensor,
        joint_vel_current: torch.Tensor,
        joint_pos_desired: torch.Tensor,
        joint_vel_desired: torch.Tensor,
    ) -> torch.Tensor:
        return self.Kp @ (joint_pos_desired - joint_pos_current) + self.Kd @ (
            joint_vel_desired - joint_vel_current
        )


class HybridJointSpacePD(ControlModule):
    """torchcontrol/modules/feedback.py ``HybridJointSpacePD``."""

    def __init__(self, Kq: torch.Tensor, Kqd: torch.Tensor, Kx: torch.Tensor, Kxd: torch.Tensor) -> None:  # noqa: N803
        super().__init__()
        Kq = _diagonalize_gain(_to_tensor(Kq))
        Kqd = _diagonalize_gain(_to_tensor(Kqd))
        assert Kq.shape == Kqd.shape
        Kx = _diagonalize_gain(_to_tensor(Kx))
        Kxd = _diagonalize_gain(_to_tensor(Kxd))
        assert Kx.shape == torch.Size([6, 6])
        assert Kxd.shape == torch.Size([6, 6])
        self.Kq = torch.nn.Parameter(Kq)
        self.Kqd = torch.nn.Parameter(Kqd)
        self.Kx = torch.nn.Parameter(Kx)
        self.Kxd = torch.nn.Parameter(Kxd)

    def forward(
        self,
        joint_pos_current: torch.Tensor,
        joint_vel_current: torch.Tensor,
        joint_pos_desired: torch.Tensor,
        joint_vel_desired: torch.Tensor,
        jacobian: torch.Tensor,
    ) -> torch.Tensor:
        Kp = jacobian.T @ self.Kx @ jacobian + self.Kq
        Kd = jacobian.T @ self.Kxd @ jacobian + self.Kqd
        return Kp @ (joint_pos_desired - joint_pos_current) + Kd @ (joint_vel_desired - joint_vel_current)


class JointImpedanceControl(PolicyModule):
    """torchcontrol/policies/impedance.py ``JointImpedanceControl``."""

    def __init__(self, joint_pos_current, Kp, Kd, robot_model, ignore_gravity=True) -> None:  # noqa: ANN001, N803
        super().__init__()
        self.robot_model = robot_model
        self.invdyn = InverseDynamics(self.robot_model, ignore_gravity=ignore_gravity)
        self.joint_pd = JointSpacePD(Kp, Kd)
        self.joint_pos_desired = torch.nn.Parameter(_to_tensor(joint_pos_current))
        self.joint_vel_desired = torch.zeros_like(self.joint_pos_desired)

    def forward(self, state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        joint_pos_current = state_dict["joint_positions"]
        joint_vel_current = state_dict["joint_velocities"]
        torque_feedback = self.joint_pd(
            joint_pos_current, joint_vel_current, self.joint_pos_desired, self.joint_vel_desired
        )
        torque_feedforward = self.invdyn(
            joint_pos_current, joint_vel_current, torch.zeros_like(joint_pos_current)
        )
        return {"joint_torques": torque_feedback + torque_feedforward}


class HybridJointImpedanceControl(PolicyModule):
    """torchcontrol/policies/impedance.py ``HybridJointImpedanceControl`` (``adaptive=True``)."""

    def __init__(self, joint_pos_current, Kq, Kqd, Kx, Kxd, robot_model, ignore_gravity=True) -> None:  # noqa: ANN001, N803
        super().__init__()
        self.robot_model = robot_model
        self.invdyn = InverseDynamics(self.robot_model, ignore_gravity=ignore_gravity)
        self.joint_pd = HybridJointSpacePD(Kq, Kqd, Kx, Kxd)
        self.joint_pos_desired = torch.nn.Parameter(_to_tensor(joint_pos_current))
        self.joint_vel_desired = torch.zeros_like(self.joint_pos_desired)

    def forward(self, state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        joint_pos_current = state_dict["joint_positions"]
        joint_vel_current = state_dict["joint_velocities"]
        torque_feedback = self.joint_pd(
            joint_pos_current,
            joint_vel_current,
            self.joint_pos_desired,
            self.joint_vel_desired,
            self.robot_model.compute_jacobian(joint_pos_current),
        )
        torque_feedforward = self.invdyn(
            joint_pos_current, joint_vel_current, torch.zeros_like(joint_pos_current)
        )
        return {"joint_torques": torque_feedback + torque_feedforward}


def impedance_policy_archive(
    joint_pos_current: torch.Tensor,
    Kq: torch.Tensor,  # noqa: N803
    Kqd: torch.Tensor,  # noqa: N803
    Kx: torch.Tensor,  # noqa: N803
    Kxd: torch.Tensor,  # noqa: N803
    adaptive: bool,
    robot_model: torch.nn.Module,
) -> bytes:
    """What ``start_joint_impedance`` + ``send_torch_policy`` do before ``SetController``: build the policy,
    ``torch.jit.script`` it, ``torch.jit.save`` it (the bytes that are streamed)."""
    if adaptive:
        policy = HybridJointImpedanceControl(joint_pos_current, Kq, Kqd, Kx, Kxd, robot_model)
    else:
        policy = JointImpedanceControl(joint_pos_current, Kq, Kqd, robot_model)
    buffer = io.BytesIO()
    torch.jit.save(torch.jit.script(policy), buffer)
    return buffer.getvalue()


def load_policy(blob: bytes) -> torch.jit.ScriptModule:
    """What the server's libtorch does with a streamed policy: load it (and it must run on a state)."""
    return torch.jit.load(io.BytesIO(blob))
