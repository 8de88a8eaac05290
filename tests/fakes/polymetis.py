"""A stand-in for ``polymetis`` (facebookresearch/fairo) with the calls the Franka driver makes.

It follows the SOURCE at fairo ``0a01a7fa`` (the commit DROID pins), not the docs:

- ``polymetis/python/polymetis/robot_interface.py``: ``RobotInterface(time_to_go_default=1.0, use_grav_comp=True,
  *, ip_address="localhost", port=50051, enforce_version=True)`` whose constructor fetches the server's metadata
  (so an absent server fails there), ``get_robot_state()``, ``get_joint_positions()``,
  ``start_joint_impedance(Kq=None, Kqd=None, adaptive=True, **kwargs)``, ``update_desired_joint_positions``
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
  ``RECOVERY_MAX_TRIES`` (3) times; then it gives up and sends nothing more.
- ``polymetis/python/polymetis/gripper_interface.py``, ``robot_servers/gripper_server.py`` and
  ``robot_client/robotiq_gripper/robotiq_gripper_client.py``: the gripper server only caches: ``GetState``
  returns the last state the Robotiq client pushed with ``ControlUpdate``, ``Goto`` overwrites the command cache
  and returns at once, whether or not a client is there to apply it. The client (a separate process, 60 Hz)
  stamps each state with the current time; when a Modbus read fails it sets ``error_code = 1`` and sends the last
  width it read.

The "servers" are in-process :class:`FakeRobotServer` / :class:`FakeGripperServer` objects registered under a
host and port; no socket is opened. Both take a ``clock`` (``time.time_ns`` by default, the NUC's clock); tests
pass a :class:`fakes.clock.FakeClock` to move time themselves. Fault switches: an unregistered address refuses
the connection, ``kill()`` makes every later call fail as a dead gRPC channel does, ``stop_controller()`` ends
the running policy at once (a limit of the server, the user stop), ``reflex(recoverable=...)`` is a Franka reflex
as the client and server above handle it, ``fail_after(n)`` raises on the n-th next call, ``hang()`` makes calls
block as over a pulled cable; on the gripper server ``kill_client()`` (the Robotiq client died: stale cache,
commands cached and never applied), ``fail_reads()`` (Modbus reads fail: ``error_code`` 1, width frozen) and
``jam()`` (reads work, the fingers ignore commands).
Every command that would move hardware is appended to ``server.commands``, so tests can check what was (and was
not) sent.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from fakes._torchscript import load_params as _load_params
from fakes._torchscript import script as _script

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
    """The fields of the gripper server's metadata that clients read (0 without a configured gripper)."""

    max_width: float = 0.085
    polymetis_version: str = __version__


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
    width at once, or stop on an object of ``object_width`` (then ``is_grasped``).

    ``max_width=0`` mimics ``launch_gripper.py gripper=none`` (a server without a gripper). ``width`` is where the
    fingers really are; the state the server returns is the client's last report, refreshed at every call while
    the client runs.
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 50052,
        max_width: float = 0.085,
        clock: Callable[[], int] | None = None,
    ) -> None:
        self.host, self.port = host, port
        self._init_faults(clock)
        self.metadata = GripperMetadata(max_width=max_width)
        self.width = max_width
        self.object_width: float | None = None
        self.commands: list[tuple[str, Any]] = []
        self.client_alive = True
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

    def fail_reads(self, failing: bool = True) -> None:
        """Modbus reads of the gripper fail: the client reports ``error_code = 1`` and the last width it read."""
        self.reads_fail = failing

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
        if self._cmd is not None and self._cmd is not self._applied_cmd and not self._jammed:
            self._applied_cmd = self._cmd
            target = float(min(max(self._cmd["width"], 0.0), self.metadata.max_width))
            if self.object_width is not None and target < self.object_width:
                target = max(target, self.object_width)
            self.width = target
        now = self.clock()
        if not self.reads_fail:
            self._read_width = self.width
        self._cache = GripperState(
            timestamp=Timestamp(seconds=now // 1_000_000_000, nanos=now % 1_000_000_000),
            width=self._read_width,
            is_grasped=self._grasped(),
            error_code=1 if self.reads_fail else 0,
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
                server.q = q.copy()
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
        self.hz = self.metadata.hz

    def get_joint_positions(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_positions)

    def get_joint_velocities(self) -> torch.Tensor:
        return torch.Tensor(self.get_robot_state().joint_velocities)

    def _send_torch_policy(self, name: str) -> None:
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
        self.get_joint_positions()
        gains = {
            "Kq": self.Kq_default if Kq is None else Kq,
            "Kqd": self.Kqd_default if Kqd is None else Kqd,
            "adaptive": adaptive,
        }
        self._send_torch_policy("hybrid_joint_impedance" if adaptive else "joint_impedance")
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
        return dataclasses.replace(self._server._cache)

    def goto(self, width: float, speed: float, force: float, blocking: bool = True) -> None:
        self._server._rpc("Goto")
        cmd = {"width": width, "speed": speed, "force": force, "blocking": blocking}
        self._server.commands.append(("goto", cmd))
        self._server._cmd = dict(cmd)
        self._server._advance()

    def grasp(self, speed: float, force: float, blocking: bool = True) -> None:
        self._server._rpc("Grasp")
        self._server.commands.append(("grasp", {"speed": speed, "force": force, "blocking": blocking}))
        self._server._cmd = {"width": 0.0, "speed": speed, "force": force, "blocking": blocking}
        self._server._advance()
