"""A stand-in for ``polymetis`` (facebookresearch/fairo) with the calls the Franka driver makes.

Names and signatures follow fairo's ``polymetis/python/polymetis/{robot_interface,gripper_interface}.py``:
``RobotInterface(time_to_go_default=2.0, use_grav_comp=True, *, ip_address="localhost", port=50051,
enforce_version=True)`` whose constructor fetches the server's metadata (so an absent server fails there),
``get_robot_state()`` (a ``RobotState`` with ``joint_positions``, ``joint_velocities``, ``timestamp``...),
``get_joint_positions()``, ``start_joint_impedance(Kq=None, Kqd=None, adaptive=True, **kwargs)``,
``update_desired_joint_positions(torch.Tensor)``, ``move_to_joint_positions(positions, time_to_go=None, ...)``,
``is_running_policy()``, ``terminate_current_policy(return_log=True, timeout=None)``; and
``GripperInterface(ip_address="localhost", port=50052)`` with ``metadata.max_width``, ``get_state()`` and
``goto(width, speed, force, blocking=True)``.

The "servers" are in-process :class:`FakeRobotServer` / :class:`FakeGripperServer` objects registered under a
host and port; no socket is opened. Fault switches: an unregistered address refuses the connection, ``kill()``
makes every later call fail as a dead gRPC channel does, ``stop_controller()`` ends the running policy as a
Franka reflex does, ``fail_after(n)`` raises on the n-th next call, ``hang()`` makes calls block as over a pulled
cable. Every command that would move hardware is
appended to ``server.commands``, so tests can check what was (and was not) sent.
"""

from __future__ import annotations

import dataclasses
import enum
import threading
import time
from typing import Any

import numpy as np
import torch

__version__ = "0.2.0-fake"

_HOME = [0.0, -np.pi / 5, 0.0, -4 * np.pi / 5, 0.0, 3 * np.pi / 5, 0.0]


class StatusCode(enum.Enum):
    """The gRPC status codes the fakes use (grpc.StatusCode names)."""

    UNAVAILABLE = "unavailable"
    CANCELLED = "cancelled"
    UNKNOWN = "unknown"


class RpcError(Exception):
    """Mimics ``grpc.RpcError`` (really ``grpc._channel._InactiveRpcError``): ``code()`` and ``details()``."""

    def __init__(self, code: StatusCode, details: str) -> None:
        super().__init__(f"<_InactiveRpcError of RPC that terminated with: status = {code.name}, details = \"{details}\">")
        self._code = code
        self._details = details

    def code(self) -> StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


# The servers --------------------------------------------------------------------------------------

_SERVERS: dict[tuple[str, int], Any] = {}


def _normalise_host(host: str) -> str:
    return "127.0.0.1" if host in ("localhost", "127.0.0.1") else host


def register(server: Any) -> Any:
    """Make ``server`` answer at its (host, port)."""
    _SERVERS[(_normalise_host(server.host), server.port)] = server
    return server


def reset() -> None:
    """Forget every server (fixtures call this between tests)."""
    _SERVERS.clear()


def _lookup(host: str, port: int, kind: type) -> Any:
    server = _SERVERS.get((_normalise_host(host), port))
    if server is None or not isinstance(server, kind) or server.refuse:
        raise RpcError(
            StatusCode.UNAVAILABLE,
            f"failed to connect to all addresses; last error: UNKNOWN: ipv4:{host}:{port}: Failed to connect to "
            "remote host: Connection refused",
        )
    return server


class _FaultSwitches:
    """Shared fault switches of the fake servers."""

    host: str
    port: int
    alive: bool
    refuse: bool
    _fail_in: int | None
    calls: list[str]

    def _init_faults(self) -> None:
        self.alive = True
        self.refuse = False
        self._fail_in = None
        self.calls = []
        self._answering = threading.Event()
        self._answering.set()

    def hang(self) -> None:
        """Calls stop returning (a pulled cable: gRPC waits instead of failing) until :meth:`unhang`, or 5 s."""
        self._answering.clear()

    def unhang(self) -> None:
        self._answering.set()

    def kill(self) -> None:
        """The server process dies: every later call fails as on a dead gRPC channel."""
        self.alive = False

    def fail_after(self, n: int) -> None:
        """The n-th next call (1 = the next one) raises, and so does every call after it."""
        self._fail_in = n

    def _rpc(self, name: str) -> None:
        self.calls.append(name)
        if not self._answering.wait(timeout=5.0):
            raise RpcError(StatusCode.UNAVAILABLE, "Deadline Exceeded")
        if self._fail_in is not None:
            self._fail_in -= 1
            if self._fail_in <= 0:
                self.alive = False
        if not self.alive:
            raise RpcError(StatusCode.UNAVAILABLE, "Socket closed")


@dataclasses.dataclass
class RobotClientMetadata:
    """The fields of polymetis_pb2.RobotClientMetadata that clients read."""

    polymetis_version: str = __version__
    hz: int = 1000
    rest_pose: list[float] = dataclasses.field(default_factory=lambda: list(_HOME))
    default_Kq: list[float] = dataclasses.field(default_factory=lambda: [40, 30, 50, 25, 35, 25, 10])
    default_Kqd: list[float] = dataclasses.field(default_factory=lambda: [4, 6, 5, 5, 3, 2, 1])
    default_Kx: list[float] = dataclasses.field(default_factory=lambda: [400, 400, 400, 15, 15, 15])
    default_Kxd: list[float] = dataclasses.field(default_factory=lambda: [37, 37, 37, 2, 2, 2])
    ee_link_name: str = "panda_link8"
    urdf_file: str = ""


@dataclasses.dataclass
class Timestamp:
    """google.protobuf.Timestamp."""

    seconds: int = 0
    nanos: int = 0


@dataclasses.dataclass
class RobotState:
    """The fields of polymetis_pb2.RobotState."""

    timestamp: Timestamp
    joint_positions: list[float]
    joint_velocities: list[float]
    joint_torques_computed: list[float]
    prev_joint_torques_computed: list[float]
    prev_joint_torques_computed_safened: list[float]
    motor_torques_measured: list[float]
    motor_torques_external: list[float]
    motor_torques_desired: list[float]
    prev_controller_latency_ms: float = 0.0
    prev_command_successful: bool = True
    error_code: int = 0


class FakeRobotServer(_FaultSwitches):
    """The Polymetis controller manager server with a Franka that tracks its joint target perfectly.

    Attributes:
        q: the arm's joint positions (rad).
        policy: the running policy's name (``joint_impedance``...), or None (the default controller holds).
        commands: (name, payload) of every call that would move the arm, in order.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 50051, q0: Any = None,
                 version: str = __version__) -> None:
        self.host, self.port = host, port
        self._init_faults()
        self.metadata = RobotClientMetadata(polymetis_version=version)
        self.q = np.array(_HOME if q0 is None else q0, dtype=np.float64)
        self.dq = np.zeros(7)
        self.policy: str | None = None
        self.policy_gains: dict[str, Any] = {}
        self.commands: list[tuple[str, Any]] = []

    def stop_controller(self) -> None:
        """The running policy ends on its own (a Franka reflex or a limit violation): the server keeps answering
        but ``is_running_policy()`` turns False and updates are rejected."""
        self.policy = None

    def state(self) -> RobotState:
        now = time.time_ns()
        zeros = [0.0] * 7
        return RobotState(
            timestamp=Timestamp(seconds=now // 1_000_000_000, nanos=now % 1_000_000_000),
            joint_positions=self.q.tolist(),
            joint_velocities=self.dq.tolist(),
            joint_torques_computed=zeros,
            prev_joint_torques_computed=zeros,
            prev_joint_torques_computed_safened=zeros,
            motor_torques_measured=zeros,
            motor_torques_external=zeros,
            motor_torques_desired=zeros,
        )


@dataclasses.dataclass
class GripperMetadata:
    """The fields of the gripper server's metadata that clients read (0 without a configured gripper)."""

    max_width: float = 0.085
    polymetis_version: str = __version__


@dataclasses.dataclass
class GripperState:
    """polymetis_pb2.GripperState."""

    timestamp: Timestamp
    width: float
    is_grasped: bool = False
    is_moving: bool = False
    prev_command_successful: bool = True
    error_code: int = 0


class FakeGripperServer(_FaultSwitches):
    """The Robotiq 2F-85 gripper server; the fingers reach each commanded width at once.

    ``max_width=0`` mimics ``launch_gripper.py gripper=none`` (a server without a gripper).
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 50052, max_width: float = 0.085) -> None:
        self.host, self.port = host, port
        self._init_faults()
        self.metadata = GripperMetadata(max_width=max_width)
        self.width = max_width
        self.commands: list[tuple[str, Any]] = []


# The client API ----------------------------------------------------------------------------------


class BaseRobotInterface:
    """As fairo's: connects and fetches the metadata in the constructor."""

    def __init__(self, ip_address: str = "localhost", port: int = 50051, enforce_version: bool = True) -> None:
        self._server: FakeRobotServer = _lookup(ip_address, port, FakeRobotServer)
        self._server._rpc("GetRobotClientMetadata")
        self.metadata = self._server.metadata
        if enforce_version:
            assert __version__ == self.metadata.polymetis_version, (
                "Version mismatch between client & server detected! Set enforce_version=False to bypass this error."
            )

    def get_robot_state(self) -> RobotState:
        self._server._rpc("GetRobotState")
        return self._server.state()

    def is_running_policy(self) -> bool:
        self._server._rpc("GetEpisodeInterval")
        return self._server.policy is not None

    def terminate_current_policy(self, return_log: bool = True, timeout: float | None = None) -> list[RobotState]:
        self._server._rpc("TerminateController")
        if self._server.policy is None:
            raise RpcError(StatusCode.CANCELLED, "Tried to terminate controller with no controller running.")
        self._server.policy = None
        self._server.commands.append(("terminate_current_policy", None))
        return [] if return_log else None  # type: ignore[return-value]

    def update_current_policy(self, param_dict: dict[str, torch.Tensor]) -> int:
        for key, value in param_dict.items():
            if not isinstance(value, torch.Tensor):
                # The real client torch.jit.scripts a Dict[str, Tensor]: anything else fails there.
                raise TypeError(f"param {key!r} must be a torch.Tensor, got {type(value).__name__}")
        self._server._rpc("UpdateController")
        if self._server.policy is None:
            raise RpcError(StatusCode.CANCELLED, "Tried to perform a controller update with no controller running.")
        if "joint_pos_desired" in param_dict:
            q = param_dict["joint_pos_desired"].detach().cpu().numpy().astype(np.float64)
            if q.shape != (7,):
                raise RpcError(StatusCode.UNKNOWN, f"joint_pos_desired has shape {q.shape}")
            self._server.commands.append(("update_desired_joint_positions", q.copy()))
            self._server.q = q.copy()
        return len(self._server.commands)


class RobotInterface(BaseRobotInterface):
    """As fairo's ``RobotInterface``; ``ip_address``/``port``/``enforce_version`` go to the base."""

    def __init__(self, time_to_go_default: float = 2.0, use_grav_comp: bool = True, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.time_to_go_default = time_to_go_default
        self.use_grav_comp = use_grav_comp
        self.Kq_default = torch.Tensor(self.metadata.default_Kq)
        self.Kqd_default = torch.Tensor(self.metadata.default_Kqd)
        self.hz = self.metadata.hz

    def get_joint_positions(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_positions)

    def get_joint_velocities(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_velocities)

    def start_joint_impedance(self, Kq: torch.Tensor | None = None, Kqd: torch.Tensor | None = None,
                              adaptive: bool = True, **kwargs: Any) -> list[RobotState] | None:
        self.get_joint_positions()
        self._server._rpc("SetController")
        self._server.policy = "hybrid_joint_impedance" if adaptive else "joint_impedance"
        gains = {"Kq": self.Kq_default if Kq is None else Kq, "Kqd": self.Kqd_default if Kqd is None else Kqd,
                 "adaptive": adaptive}
        self._server.policy_gains = gains
        self._server.commands.append(("start_joint_impedance", gains))
        return None

    def update_desired_joint_positions(self, positions: torch.Tensor) -> int:
        return self.update_current_policy({"joint_pos_desired": positions})

    def move_to_joint_positions(self, positions: torch.Tensor, time_to_go: float | None = None, delta: bool = False,
                                Kq: torch.Tensor | None = None, Kqd: torch.Tensor | None = None,
                                **kwargs: Any) -> list[RobotState]:
        current = self.get_joint_positions()
        goal = torch.Tensor(positions) + (current if delta else 0)
        self._server._rpc("SetController")
        self._server.policy = "joint_trajectory"
        self._server.commands.append(("move_to_joint_positions", (goal.numpy().astype(np.float64), time_to_go)))
        # Blocking: the trajectory runs to the end, then the default controller holds the goal.
        self._server.q = goal.numpy().astype(np.float64)
        self._server.policy = None
        return []


class GripperInterface:
    """As fairo's ``GripperInterface`` (the version DROID pins, which exposes ``metadata``)."""

    def __init__(self, ip_address: str = "localhost", port: int = 50052) -> None:
        self._server: FakeGripperServer = _lookup(ip_address, port, FakeGripperServer)
        self._server._rpc("GetRobotClientMetadata")
        self.metadata = self._server.metadata

    def get_state(self) -> GripperState:
        self._server._rpc("GetState")
        now = time.time_ns()
        return GripperState(timestamp=Timestamp(seconds=now // 1_000_000_000, nanos=now % 1_000_000_000),
                            width=self._server.width)

    def goto(self, width: float, speed: float, force: float, blocking: bool = True) -> None:
        self._server._rpc("Goto")
        self._server.commands.append(("goto", {"width": width, "speed": speed, "force": force, "blocking": blocking}))
        self._server.width = float(min(max(width, 0.0), self._server.metadata.max_width))

    def grasp(self, speed: float, force: float, blocking: bool = True) -> None:
        self._server._rpc("Grasp")
        self._server.commands.append(("grasp", {"speed": speed, "force": force, "blocking": blocking}))
        self._server.width = 0.0
