"""A stand-in for ``polymetis`` (facebookresearch/fairo) with the calls the Franka driver makes.

It follows the SOURCE at fairo ``0a01a7fa`` (the commit DROID pins), not the docs:

- ``polymetis/python/polymetis/robot_interface.py``: ``RobotInterface(time_to_go_default=1.0, use_grav_comp=True,
  *, ip_address="localhost", port=50051, enforce_version=True)`` whose constructor fetches the server's metadata
  (so an absent server fails there), ``get_robot_state()``, ``get_joint_positions()``,
  ``start_joint_impedance(Kq=None, Kqd=None, adaptive=True, **kwargs)`` (builds ``HybridJointImpedanceControl``
  or ``JointImpedanceControl`` around the client's robot model, ``torch.jit.script``s the whole policy and streams
  it to ``SetController``, whose libtorch loads it: the fake does the same with torchcontrol's module tree and a
  TorchScript stand-in for the Pinocchio model, see ``_torchscript.py``), ``update_desired_joint_positions``
  (``update_current_policy``: ``torch.jit.script(ParamDictContainer(param_dict))`` then ``torch.jit.save`` into
  the bytes that are streamed, so what cannot be scripted fails here as there), ``move_to_joint_positions``,
  ``is_running_policy()`` (``GetEpisodeInterval``: start != -1 and end == -1), ``terminate_current_policy``.
  Errors: a failed call on the channel is a ``grpc._channel._InactiveRpcError`` (``code()``, ``details()``), but
  ``update_current_policy`` and ``send_torch_policy`` (so ``start_joint_impedance`` and
  ``move_to_joint_positions``) re-raise it as a bare ``grpc.RpcError("POLYMETIS SERVER ERROR --\n<details>")``
  without ``details()``.
- ``polymetis/src/polymetis_server.cpp``: ``GetRobotState`` returns the last state the robot client sent (the
  same timestamp again while that client sends nothing); ``UpdateController`` is accepted while the controller
  is RUNNING (even if the robot client is not updating); the controller is ended by the first ``ControlUpdate``
  that comes more than ``THRESHOLD_NS`` (1 s) after the previous one.
- ``polymetis/src/clients/franka_panda_client/franka_panda_client.cpp``: after a libfranka exception (a reflex)
  the client waits ``RECOVERY_WAIT_SECS`` (1 s), calls ``automaticErrorRecovery()`` and resumes its loop, up to
  ``RECOVERY_MAX_TRIES`` (3) times; then it gives up and sends nothing more. ``checkStateLimits`` throws (a
  reflex) when the end effector leaves ``limits.cartesian_pos_*`` or a joint passes ``limits.joint_vel`` of
  ``franka_hardware.yaml`` (:meth:`FakeRobotServer.enforce_limits`).
- ``polymetis/python/polymetis/gripper_interface.py``, ``robot_servers/gripper_server.py`` and
  ``robot_client/robotiq_gripper/robotiq_gripper_client.py``: the gripper server only caches: ``GetState``
  returns the last state the Robotiq client pushed with ``ControlUpdate``, ``Goto`` overwrites the command cache
  and returns at once, whether or not a client is there to apply it. The client (a separate process, 60 Hz)
  stamps each state with the current time; when a Modbus read fails it sets ``error_code = 1`` and sends the last
  width it read. The server has metadata only once its client has called ``InitRobotClient`` (after activating
  the gripper); ``GripperInterface`` then asks for it once, in its constructor, and only logs a warning when it
  gets none. ``goto`` / ``grasp`` go through a one-slot queue served by one daemon thread, which dies with the
  first RPC error (:class:`GripperInterface`).

The "servers" are in-process :class:`FakeRobotServer` / :class:`FakeGripperServer` objects registered under a
host and port; no socket is opened. Both take a ``clock`` (``time.time_ns`` by default, the NUC's clock); tests
pass a :class:`fakes.clock.FakeClock` to move time themselves. Fault switches: an unregistered address refuses
the connection, ``kill()`` makes every later call fail as a dead gRPC channel does, ``stop_controller()`` ends
the running policy at once (a limit of the server, the user stop), ``reflex(recoverable=...)`` is a Franka reflex
as the client and server above handle it, ``fail_after(n)`` raises on the n-th next call, ``hang()`` makes calls
block as over a pulled cable; on the gripper server ``kill_client()`` (the Robotiq client died: stale cache,
commands cached and never applied), ``fail_reads()`` (Modbus reads fail: ``error_code`` 1, width frozen; with
``cycles=n`` only the next n client cycles), ``fail_gotos(n)`` (the next n Goto RPCs fail), ``jam()`` (reads
work, the fingers ignore commands), and ``client_started=False`` / ``start_client()`` (no Robotiq client has
registered yet, or ever: ``gripper=none``, a client that could not open or activate the gripper). Timing as the
SDK has it: ``controller_start_delay_s`` (a slow ``SetController``), ``moving=True`` (fingers at the commanded
speed), ``external_torque`` (the move home ends tau / Kq short of its goal).
Every command that would move hardware is appended to ``server.commands``, so tests can check what was (and was
not) sent.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from fakes._torchscript import PandaModel as _PandaModel
from fakes._torchscript import impedance_policy_archive as _impedance_policy_archive
from fakes._torchscript import load_params as _load_params
from fakes._torchscript import load_policy as _load_policy
from fakes._torchscript import script as _script

log = logging.getLogger(__name__)

__version__ = "0.2.0-fake"

_HOME = [0.0, -np.pi / 5, 0.0, -4 * np.pi / 5, 0.0, 3 * np.pi / 5, 0.0]


class StatusCode(enum.Enum):
    """The gRPC status codes the fakes use (grpc.StatusCode names)."""

    UNAVAILABLE = "unavailable"
    CANCELLED = "cancelled"
    UNKNOWN = "unknown"


class RpcError(Exception):
    """``grpc.RpcError``: a bare exception; only the channel's own errors (below) have ``code()``/``details()``."""


class _InactiveRpcError(RpcError):
    """``grpc._channel._InactiveRpcError``, what a failed call on a channel raises: ``code()`` and ``details()``."""

    def __init__(self, code: StatusCode, details: str) -> None:
        super().__init__(
            f'<_InactiveRpcError of RPC that terminated with: status = {code.name}, details = "{details}">'
        )
        self._code = code
        self._details = details

    def code(self) -> StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def _server_error(exc: _InactiveRpcError) -> RpcError:
    """What robot_interface.py's ``update_current_policy`` / ``send_torch_policy`` re-raise."""
    return RpcError(f"POLYMETIS SERVER ERROR --\n{exc.details()}")


#: robot_interface.py MAX_BYTES_PER_MSG: the size of the chunks a TorchScript archive is streamed in.
MAX_BYTES_PER_MSG = 1024

#: polymetis_server.hpp THRESHOLD_NS and franka_panda_client.hpp RECOVERY_WAIT_SECS / RECOVERY_MAX_TRIES.
THRESHOLD_NS = 1_000_000_000
RECOVERY_WAIT_NS = 1_000_000_000
RECOVERY_MAX_TRIES = 3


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
        raise _InactiveRpcError(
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

    def _init_faults(self, clock: Callable[[], int] | None) -> None:
        self.clock: Callable[[], int] = clock or time.time_ns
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
        self._advance()
        if not self._answering.wait(timeout=5.0):
            raise _InactiveRpcError(StatusCode.UNAVAILABLE, "Deadline Exceeded")
        if self._fail_in is not None:
            self._fail_in -= 1
            if self._fail_in <= 0:
                self.alive = False
        if not self.alive:
            raise _InactiveRpcError(StatusCode.UNAVAILABLE, "Socket closed")

    def _advance(self) -> None:
        """Bring the simulated processes behind the server up to ``clock()``."""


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
        commands: (name, payload) of every call that would move the arm, in order. An update that the server
            accepted while the robot client was in a reflex (and so ignored) is ``ignored_update``.
        client_gave_up: the robot client exhausted its recovery attempts and sends nothing more.
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 50051,
        q0: Any = None,
        version: str = __version__,
        clock: Callable[[], int] | None = None,
    ) -> None:
        self.host, self.port = host, port
        self._init_faults(clock)
        self.metadata = RobotClientMetadata(polymetis_version=version)
        self.q = np.array(_HOME if q0 is None else q0, dtype=np.float64)
        self.dq = np.zeros(7)
        self.policy: str | None = None
        self.policy_gains: dict[str, Any] = {}
        self.commands: list[tuple[str, Any]] = []
        self.loaded_blobs = 0
        #: every TorchScript archive streamed to UpdateController, as the server received it
        self.streamed_bytes: list[bytes] = []
        self.episode_begin = 0
        self._reflex_at: int | None = None
        self._reflex_recoverable = True
        self._frozen_state: RobotState | None = None
        self.client_gave_up = False
        #: extra seconds (wall clock) that SetController takes on top of loading the policy: a loaded NUC, or
        #: the libtorch load of a policy that embeds a URDF (tests of the driver's controller-start deadline)
        self.controller_start_delay_s = 0.0
        #: how many policies SetController loaded (each is the archive the client scripted), and the last one
        self.loaded_policies = 0
        self.loaded_policy: Any = None
        #: an unmodelled torque (Nm) on each joint (the wrist camera's cable, friction): a joint controller of
        #: stiffness K settles tau / K rad short of its target, so the move home ends that far from the goal
        self.external_torque = np.zeros(7)
        self._limits: dict[str, Any] | None = None
        self._last_update: tuple[np.ndarray, int] | None = None
        #: the hard limits the robot client tripped on (franka_panda_client.cpp checkStateLimits), in order
        self.limit_violations: list[str] = []

    def enforce_limits(
        self,
        *,
        joint_vel: Any = (2.075, 2.075, 2.075, 2.075, 2.51, 2.51, 2.51),
        cartesian_pos_lower: Any = (0.1, -0.4, -0.05),
        cartesian_pos_upper: Any = (1.0, 0.4, 1.0),
    ) -> None:
        """Check the limits of ``franka_hardware.yaml`` as ``franka_panda_client.cpp``'s ``checkStateLimits``
        does (the defaults are fairo's stock file): a joint velocity or an end-effector position (``O_T_EE``: the
        flange, with DROID's Desk end-effector configuration, whose transformation is the identity) past a limit
        throws in the robot client, which is a reflex (:meth:`reflex`: frozen 1 s, then the controller ends).

        The fake arm reaches each joint target at once, so the velocity is judged as the real arm would move
        between two updates: the step from the previous target over the time since the previous update
        (server clock). The position is the flange of the new target (the DH chain of the Panda)."""
        self._limits = {
            "joint_vel": np.asarray(joint_vel, dtype=np.float64),
            "lower": np.asarray(cartesian_pos_lower, dtype=np.float64),
            "upper": np.asarray(cartesian_pos_upper, dtype=np.float64),
            "model": _PandaModel(),
        }

    def _check_limits(self, q: np.ndarray) -> str | None:
        """The hard limit a move to ``q`` (now) would trip, or None."""
        limits, now = self._limits, self.clock()
        if limits is None:
            return None
        last = self._last_update
        self._last_update = (q.copy(), now)
        if last is not None and now > last[1]:
            velocity = np.abs(q - last[0]) / ((now - last[1]) / 1e9)
            over = np.flatnonzero(velocity > limits["joint_vel"])
            if over.size:
                i = int(over[0])
                return f"Joint velocity dim {i}: {velocity[i]:.3f} rad/s, limit {limits['joint_vel'][i]}"
        position, _ = limits["model"].forward_kinematics(torch.tensor(q, dtype=torch.float64))
        p = position.numpy()
        outside = np.flatnonzero((p < limits["lower"]) | (p > limits["upper"]))
        if outside.size:
            i = int(outside[0])
            return f"EE position dim {i}: {p[i]:.3f} m, limits {limits['lower'][i]}, {limits['upper'][i]}"
        return None

    def stop_controller(self) -> None:
        """The running policy ends at once (a limit check of the server, the user stop): the server keeps
        answering but ``is_running_policy()`` turns False and updates are rejected."""
        self.policy = None

    def reflex(self, *, recoverable: bool = True) -> None:
        """A Franka reflex now: libfranka throws in the robot client, which stops sending states and waits 1 s
        before ``automaticErrorRecovery``. Meanwhile the server repeats the last state, reports the controller as
        running and accepts (and ignores) updates; the client's first state after recovery comes more than 1 s
        after its last, so the server ends the controller. ``recoverable=False``: the three recovery attempts fail
        and the client gives up (the state stays frozen and the controller "running" for good)."""
        self._frozen_state = self.state()
        self._reflex_at = self.clock()
        self._reflex_recoverable = recoverable

    @property
    def in_reflex(self) -> bool:
        self._advance()
        return self._reflex_at is not None

    def _advance(self) -> None:
        if self._reflex_at is None:
            return
        elapsed = self.clock() - self._reflex_at
        if self._reflex_recoverable and elapsed >= RECOVERY_WAIT_NS:
            # The recovered client's first ControlUpdate: more than THRESHOLD_NS since the last one.
            if elapsed >= THRESHOLD_NS:
                self.policy = None
            self._reflex_at = None
            self._frozen_state = None
        elif not self._reflex_recoverable and elapsed >= RECOVERY_MAX_TRIES * RECOVERY_WAIT_NS:
            self.client_gave_up = True

    def state(self) -> RobotState:
        if self._frozen_state is not None:
            return self._frozen_state
        now = self.clock()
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
    """polymetis_pb2.GripperMetadata, as the Robotiq client sends it with ``InitRobotClient`` (``max_width`` is
    the gripper's stroke, 0.085 m for the 2F-85)."""

    max_width: float = 0.085
    polymetis_version: str = __version__
    hz: int = 60


@dataclasses.dataclass
class GripperCommand:
    """polymetis_pb2.GripperCommand (the fields GripperInterface sets; ``timestamp`` from GetCurrentTime)."""

    width: float = 0.0
    speed: float = 0.0
    force: float = 0.0
    grasp: bool = False
    epsilon_inner: float = -1.0
    epsilon_outer: float = -1.0
    timestamp: int = 0


@dataclasses.dataclass
class GripperState:
    """polymetis_pb2.GripperState at fairo 0a01a7fa (``prev_command_successful`` is never set by the Robotiq
    client; ``error_code`` is 1 after a failed Modbus read)."""

    timestamp: Timestamp
    width: float
    is_grasped: bool = False
    is_moving: bool = False
    prev_command_successful: bool = False
    error_code: int = 0


class FakeGripperServer(_FaultSwitches):
    """The gripper server (a cache) with the Robotiq 2F-85 client behind it; the fingers reach each commanded
    width at once (or, with ``moving=True``, at the commanded speed on the server's clock, reporting
    ``is_moving``), or stop on an object of ``object_width`` (then ``is_grasped``).

    ``client_started=False`` is a server whose Robotiq client never registered (``launch_gripper.py
    gripper=none``, or a client that failed to open or activate the gripper, or one still activating it): the
    server's metadata is unset, so ``GetRobotClientMetadata`` fails and fairo's ``GripperInterface`` only logs
    "Metadata unavailable from server." and has no ``metadata``; :meth:`start_client` registers it later.
    ``width`` is where the fingers really are; the state the server returns is the client's last report,
    refreshed at every call while the client runs (one client cycle per call).
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 50052,
        max_width: float = 0.085,
        clock: Callable[[], int] | None = None,
        client_started: bool = True,
        moving: bool = False,
    ) -> None:
        self.host, self.port = host, port
        self._init_faults(clock)
        self._max_width = max_width
        self.metadata: GripperMetadata | None = (
            GripperMetadata(max_width=max_width) if client_started else None
        )
        self.moving = moving
        self._move: tuple[float, float, float, int] | None = None  # (from, to, speed, start ns)
        self._goto_fail_in = 0
        self._read_failures_left: int | None = None
        self.width = max_width
        self.object_width: float | None = None
        self.commands: list[tuple[str, Any]] = []
        self.client_alive = client_started
        self.reads_fail = False
        self._jammed = False
        self._read_width = max_width
        self._cmd: dict[str, Any] | None = None
        self._applied_cmd: dict[str, Any] | None = None
        self._cache = GripperState(timestamp=Timestamp(), width=0.0)  # empty until the client's first report

    def kill_client(self) -> None:
        """The Robotiq client process dies: the server keeps answering with the last state it cached and keeps
        accepting commands that nothing applies (killed before any call: it never reported, the cache is empty)."""
        self.client_alive = False

    def jam(self) -> None:
        """The gripper ignores commands while its reads still work (deactivated by a power blip, or a fault in
        its gFLT register): the client keeps reporting fresh states of fingers that do not move."""
        self._jammed = True

    def start_client(self) -> None:
        """The Robotiq client registers now (``InitRobotClient`` with its metadata) and starts its loop."""
        self.metadata = GripperMetadata(max_width=self._max_width)
        self.client_alive = True

    def fail_reads(self, failing: bool = True, *, cycles: int | None = None) -> None:
        """Modbus reads of the gripper fail: the client reports ``error_code = 1`` and the last width it read;
        with ``cycles``, only that many client cycles fail (a transient miss), then reads work again."""
        self.reads_fail = failing
        self._read_failures_left = cycles if failing else None

    def fail_gotos(self, n: int = 1) -> None:
        """The next ``n`` Goto RPCs fail on the channel (a dropped RPC) while every other call still works."""
        self._goto_fail_in = n

    def _grasped(self) -> bool:
        return (
            self.object_width is not None
            and self.width <= self.object_width + 1e-9
            and (self._applied_cmd is not None and self._applied_cmd["width"] < self.object_width)
        )

    def _advance(self) -> None:
        """One cycle of the Robotiq client: apply a new command, read the gripper, push the state."""
        if not self.client_alive:
            return
        now = self.clock()
        if self._cmd is not None and self._cmd is not self._applied_cmd and not self._jammed:
            self._applied_cmd = self._cmd
            target = float(min(max(self._cmd["width"], 0.0), self._max_width))
            if self.object_width is not None and target < self.object_width:
                target = max(target, self.object_width)
            if self.moving:
                self._move = (self.width, target, max(float(self._cmd["speed"]), 1e-3), now)
            else:
                self.width = target
        moving = False
        if self._move is not None:
            start, target, speed, t0 = self._move
            travelled = speed * (now - t0) / 1e9
            if travelled >= abs(target - start):
                self.width, self._move = target, None
            else:
                self.width = start + travelled * (1.0 if target > start else -1.0)
                moving = True
        failing = self.reads_fail
        if failing and self._read_failures_left is not None:
            self._read_failures_left -= 1
            if self._read_failures_left < 0:
                self.reads_fail = failing = False
                self._read_failures_left = None
        if not failing:
            self._read_width = self.width
        self._cache = GripperState(
            timestamp=Timestamp(seconds=now // 1_000_000_000, nanos=now % 1_000_000_000),
            width=self._read_width,
            is_grasped=self._grasped() and not moving,
            is_moving=moving,
            error_code=1 if failing else 0,
        )


@dataclasses.dataclass
class ControllerChunk:
    """polymetis_pb2.ControllerChunk: one piece of a streamed TorchScript archive."""

    torchscript_binary_chunk: bytes


@dataclasses.dataclass
class LogInterval:
    """polymetis_pb2.LogInterval (-1: not set)."""

    start: int = -1
    end: int = -1


#: robot_interface.py's EMPTY (polymetis_pb2.Empty()).
EMPTY = None


class _ControllerServerStub:
    """The client's ``grpc_connection`` (polymetis_pb2_grpc.PolymetisControllerServerStub): the RPCs of
    polymetis_server.cpp, answered by the in-process server; a failed call raises ``_InactiveRpcError``."""

    def __init__(self, server: FakeRobotServer) -> None:
        self._server = server

    def GetEpisodeInterval(self, _: Any) -> LogInterval:  # noqa: N802 - the RPC's name
        self._server._rpc("GetEpisodeInterval")
        if self._server.policy is None:
            return LogInterval(start=self._server.episode_begin, end=len(self._server.commands))
        return LogInterval(start=self._server.episode_begin, end=-1)

    def UpdateController(self, chunks: Any) -> LogInterval:  # noqa: N802 - the RPC's name
        """polymetis_server.cpp: read every chunk, ``param_dict_load`` them, then update the controller if it is
        RUNNING (else CANCELLED "... with no controller running.")."""
        server = self._server
        server._rpc("UpdateController")
        blob = b"".join(chunk.torchscript_binary_chunk for chunk in chunks)
        try:
            params = _load_params(blob)
        except Exception:  # noqa: BLE001 - libtorch's load error, as the server reports it
            raise _InactiveRpcError(StatusCode.CANCELLED, "Failed to load new controller params.") from None
        server.loaded_blobs += 1
        server.streamed_bytes.append(blob)
        if server.policy is None:
            raise _InactiveRpcError(
                StatusCode.CANCELLED, "Tried to perform a controller update with no controller running."
            )
        if "joint_pos_desired" in params:
            q = params["joint_pos_desired"].detach().cpu().numpy().astype(np.float64)
            if q.shape != (7,):
                raise _InactiveRpcError(
                    StatusCode.CANCELLED,
                    f"Failed to update controller: joint_pos_desired has shape {q.shape}",
                )
            if server._reflex_at is not None:
                # The server accepts it (the controller is RUNNING) but no robot client runs it.
                server.commands.append(("ignored_update", q.copy()))
            else:
                server.commands.append(("update_desired_joint_positions", q.copy()))
                violation = server._check_limits(q)
                if violation is not None:
                    # checkStateLimits throws in the robot client's control callback: a reflex, the arm stops.
                    server.limit_violations.append(violation)
                    server.reflex()
                else:
                    server.q = q.copy()
        return LogInterval(start=len(server.commands), end=-1)

    def SetController(self, chunks: Any) -> LogInterval:  # noqa: N802 - the RPC's name
        """polymetis_server.cpp: read every chunk, load the TorchScript policy (libtorch), swap it in, then spin
        until the robot client's next ControlUpdate runs it (during a reflex no ControlUpdate comes: the fake
        answers CANCELLED instead of spinning)."""
        server = self._server
        server._rpc("SetController")
        blob = b"".join(chunk.torchscript_binary_chunk for chunk in chunks)
        try:
            policy = _load_policy(blob)
            policy({"joint_positions": torch.zeros(7), "joint_velocities": torch.zeros(7)})
        except Exception as exc:  # noqa: BLE001 - libtorch's load error, as the server reports it
            raise _InactiveRpcError(StatusCode.CANCELLED, f"Failed to load new controller: {exc}") from None
        if server.controller_start_delay_s > 0:
            time.sleep(server.controller_start_delay_s)
        server.loaded_policies += 1
        server.loaded_policy = policy
        if server._reflex_at is not None:
            raise _InactiveRpcError(StatusCode.CANCELLED, "the robot client sends no ControlUpdate (reflex)")
        server._last_update = (server.q.copy(), server.clock())
        return LogInterval(start=len(server.commands), end=-1)


# The client API ----------------------------------------------------------------------------------


class BaseRobotInterface:
    """As fairo's: connects and fetches the metadata in the constructor."""

    def __init__(
        self, ip_address: str = "localhost", port: int = 50051, enforce_version: bool = True
    ) -> None:
        self._server: FakeRobotServer = _lookup(ip_address, port, FakeRobotServer)
        self.grpc_connection = _ControllerServerStub(self._server)
        self._server._rpc("GetRobotClientMetadata")
        if self._server.client_gave_up:
            raise _InactiveRpcError(
                StatusCode.CANCELLED, "Robot context not valid when calling GetRobotClientMetadata!"
            )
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

    def terminate_current_policy(
        self, return_log: bool = True, timeout: float | None = None
    ) -> list[RobotState]:
        self._server._rpc("TerminateController")
        if self._server.policy is None:
            raise _InactiveRpcError(
                StatusCode.CANCELLED, "Tried to terminate controller with no controller running."
            )
        self._server.policy = None
        self._server.commands.append(("terminate_current_policy", None))
        return [] if return_log else None  # type: ignore[return-value]

    @staticmethod
    def _get_msg_generator(scripted_module: Any) -> Callable[[], Any]:
        """As fairo's: ``torch.jit.save`` the scripted module now, and return a generator (function) of its bytes
        in ``ControllerChunk``s of at most ``MAX_BYTES_PER_MSG``."""
        buffer = io.BytesIO()
        torch.jit.save(scripted_module, buffer)
        buffer.seek(0)

        def msg_generator() -> Any:
            while True:
                chunk = buffer.read(MAX_BYTES_PER_MSG)
                if not chunk:
                    break
                yield ControllerChunk(torchscript_binary_chunk=chunk)

        return msg_generator

    def update_current_policy(self, param_dict: dict[str, torch.Tensor]) -> int:
        """As fairo's: script a new ``ParamDictContainer`` (what cannot be scripted raises here, before any RPC),
        stream it to ``UpdateController`` (a failure re-raised as a bare ``RpcError``), then ``GetEpisodeInterval``."""
        scripted_params = _script(param_dict)
        msg_generator = self._get_msg_generator(scripted_params)
        try:
            update_interval = self.grpc_connection.UpdateController(msg_generator())
        except _InactiveRpcError as exc:
            raise _server_error(exc) from None
        episode_interval = self.grpc_connection.GetEpisodeInterval(EMPTY)
        return update_interval.start - episode_interval.start


class RobotInterface(BaseRobotInterface):
    """As fairo's ``RobotInterface``; ``ip_address``/``port``/``enforce_version`` go to the base."""

    def __init__(
        self, time_to_go_default: float = 1.0, use_grav_comp: bool = True, *args: Any, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.time_to_go_default = time_to_go_default
        self.use_grav_comp = use_grav_comp
        self.Kq_default = torch.Tensor(self.metadata.default_Kq)
        self.Kqd_default = torch.Tensor(self.metadata.default_Kqd)
        self.Kx_default = torch.Tensor(self.metadata.default_Kx)
        self.Kxd_default = torch.Tensor(self.metadata.default_Kxd)
        self.hz = self.metadata.hz
        # fairo builds a RobotModelPinocchio from the server's URDF here; the fake's stand-in (see _torchscript.py)
        self.robot_model = _PandaModel()

    def get_joint_positions(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_positions)

    def get_joint_velocities(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_velocities)

    def _send_policy_archive(self, name: str, blob: bytes) -> None:
        """``send_torch_policy(blocking=False)`` after its ``torch.jit.script``: the saved archive streamed in
        chunks to ``SetController`` (a failure re-raised as a bare ``RpcError``)."""
        chunks = [
            ControllerChunk(torchscript_binary_chunk=blob[i : i + MAX_BYTES_PER_MSG])
            for i in range(0, len(blob), MAX_BYTES_PER_MSG)
        ]
        try:
            self.grpc_connection.SetController(iter(chunks))
        except _InactiveRpcError as exc:
            raise _server_error(exc) from None
        self._server.policy = name

    def _send_torch_policy(self, name: str) -> None:
        """SetController for the policies the fake does not script (``move_to_joint_positions``'s
        ``JointTrajectoryExecutor``): the RPC and its reflex behaviour, without a policy archive."""
        try:
            self._server._rpc("SetController")
            if self._server._reflex_at is not None:
                # SetController spins until the robot client's next ControlUpdate runs the new controller.
                raise _InactiveRpcError(
                    StatusCode.CANCELLED, "the robot client sends no ControlUpdate (reflex)"
                )
        except _InactiveRpcError as exc:
            raise _server_error(exc) from None
        self._server.policy = name

    def start_joint_impedance(
        self,
        Kq: torch.Tensor | None = None,
        Kqd: torch.Tensor | None = None,
        adaptive: bool = True,
        **kwargs: Any,
    ) -> list[RobotState] | None:
        """As fairo's: build ``HybridJointImpedanceControl`` (``adaptive``) or ``JointImpedanceControl`` at the
        current joints around the client's robot model, ``torch.jit.script`` and save it, stream it to
        ``SetController`` (which loads it): as long as scripting, saving and loading such a policy takes."""
        joint_pos_current = self.get_joint_positions()
        gains = {
            "Kq": self.Kq_default if Kq is None else Kq,
            "Kqd": self.Kqd_default if Kqd is None else Kqd,
            "adaptive": adaptive,
        }
        blob = _impedance_policy_archive(
            joint_pos_current,
            gains["Kq"],
            gains["Kqd"],
            self.Kx_default,
            self.Kxd_default,
            adaptive,
            self.robot_model,
        )
        self._send_policy_archive("hybrid_joint_impedance" if adaptive else "joint_impedance", blob)
        self._server.policy_gains = gains
        self._server.commands.append(("start_joint_impedance", gains))
        return None

    def update_desired_joint_positions(self, positions: torch.Tensor) -> int:
        return self.update_current_policy({"joint_pos_desired": positions})

    def move_to_joint_positions(
        self,
        positions: torch.Tensor,
        time_to_go: float | None = None,
        delta: bool = False,
        Kq: torch.Tensor | None = None,
        Kqd: torch.Tensor | None = None,
        **kwargs: Any,
    ) -> list[RobotState]:
        current = self.get_joint_positions()
        goal = torch.Tensor(positions) + (current if delta else 0)
        self._send_torch_policy("joint_trajectory")
        self._server.commands.append(
            ("move_to_joint_positions", (goal.numpy().astype(np.float64), time_to_go))
        )
        # Blocking: the trajectory runs to the end, then the default controller holds the goal, short of it by
        # the unmodelled torque over the default joint stiffness (metadata default_Kq, or the Kq given).
        stiffness = (self.Kq_default if Kq is None else torch.Tensor(Kq)).numpy().astype(np.float64)
        self._server.q = goal.numpy().astype(np.float64) - self._server.external_torque / stiffness
        self._server.policy = None
        return []


class _GripperServerStub:
    """The gripper client's ``grpc_connection`` (polymetis_pb2_grpc.GripperServerStub): gripper_server.py's
    RPCs, answered by the in-process server found at each call (a channel connects lazily, so an absent server
    fails the first call, not the constructor)."""

    def __init__(self, host: str, port: int) -> None:
        self._host, self._port = host, port

    def _server(self) -> FakeGripperServer:
        return _lookup(self._host, self._port, FakeGripperServer)

    def GetRobotClientMetadata(self, _: Any) -> GripperMetadata:  # noqa: N802 - the RPC's name
        server = self._server()
        server._rpc("GetRobotClientMetadata")
        if server.metadata is None:
            # gripper_server.py returns its ``self.metadata = None`` until a client's InitRobotClient: gRPC
            # cannot serialise None, and the call fails.
            raise _InactiveRpcError(StatusCode.UNKNOWN, "Exception serializing response!")
        return server.metadata

    def GetState(self, _: Any) -> GripperState:  # noqa: N802 - the RPC's name
        server = self._server()
        server._rpc("GetState")
        return dataclasses.replace(server._cache)

    def Goto(self, cmd: GripperCommand) -> None:  # noqa: N802 - the RPC's name
        """gripper_server.py: overwrite the command cache and return at once (the Robotiq client applies it at
        its next cycle, if it runs)."""
        server = self._server()
        server._rpc("Goto")
        if server._goto_fail_in > 0:
            server._goto_fail_in -= 1
            raise _InactiveRpcError(StatusCode.UNAVAILABLE, "Socket closed")
        entry = {"width": cmd.width, "speed": cmd.speed, "force": cmd.force, "grasp": cmd.grasp}
        server.commands.append(("grasp" if cmd.grasp else "goto", entry))
        server._cmd = {**entry, "width": 0.0 if cmd.grasp else cmd.width}
        server._advance()


class GripperInterface:
    """As fairo's ``GripperInterface`` (gripper_interface.py at 0a01a7fa):

    - the constructor asks for the metadata; when that fails (no Robotiq client has registered with the server,
      or no server answers) it only logs "Metadata unavailable from server." and the object has no ``metadata``;
    - ``goto`` / ``grasp`` put the command into a one-slot ``queue.Queue(maxsize=1)`` served by a daemon thread
      (``_command_thr``) that calls the Goto RPC; ``blocking=True`` joins the queue, i.e. returns once the server
      has cached the command, before the fingers move; a full slot makes ``put`` wait;
    - the thread re-raises the first RPC error as ``RpcError("GRIPPER SERVER ERROR -- ...")`` and dies with it:
      the next command fills the slot for good, the one after waits in ``put`` forever, and a blocking one
      waits in ``join`` forever.
    """

    def __init__(self, ip_address: str = "localhost", port: int = 50052) -> None:
        self.grpc_connection = _GripperServerStub(ip_address, port)
        try:
            self.metadata = self.grpc_connection.GetRobotClientMetadata(EMPTY)
        except RpcError:
            log.warning("Metadata unavailable from server.")
        self._command_thr = threading.Thread(target=self._command_executor, daemon=True)
        self._command_queue: queue.Queue = queue.Queue(maxsize=1)
        self._command_thr.start()

    def _command_executor(self) -> None:
        while True:
            command, msg = self._command_queue.get()
            try:
                command(msg)
            except _InactiveRpcError as e:
                raise RpcError(f"GRIPPER SERVER ERROR --\n{e.details()}") from None
            self._command_queue.task_done()

    def _send_gripper_command(self, command: Callable[[Any], Any], msg: Any, blocking: bool = True) -> None:
        self._command_queue.put((command, msg))
        if blocking:
            self._command_queue.join()

    def get_state(self) -> GripperState:
        return self.grpc_connection.GetState(EMPTY)

    def goto(self, width: float, speed: float, force: float, blocking: bool = True) -> None:
        cmd = GripperCommand(width=width, speed=speed, force=force, grasp=False, timestamp=time.time_ns())
        self._send_gripper_command(self.grpc_connection.Goto, cmd, blocking=blocking)

    def grasp(
        self,
        speed: float,
        force: float,
        grasp_width: float = 0.0,
        epsilon_inner: float = -1.0,
        epsilon_outer: float = -1.0,
        blocking: bool = True,
    ) -> None:
        cmd = GripperCommand(
            width=grasp_width,
            speed=speed,
            force=force,
            grasp=True,
            epsilon_inner=epsilon_inner,
            epsilon_outer=epsilon_outer,
            timestamp=time.time_ns(),
        )
        self._send_gripper_command(self.grpc_connection.Goto, cmd, blocking=blocking)
