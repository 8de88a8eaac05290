"""The real Franka Panda + Robotiq 2F-85, through Polymetis (the DROID NUC's servers).

On the NUC run the Polymetis robot server (``launch_robot.py robot_client=franka_hardware``, port 50051) and the
gripper server (``launch_gripper.py gripper=robotiq_2f``, port 50052); this driver runs on the workstation and
talks to both over gRPC. ``polymetis`` is imported when the driver connects, never at ``import robot``.

Control, as FP3 and DROID use it: at 15 Hz an absolute flange target (base frame, already filtered by the shared
safety layer in :meth:`robot.Robot.command`) is turned into joint targets by damped-least-squares IK on the
twin's Panda model (:mod:`robot.kinematics`), scaled as a whole to the per-tick bound, clamped to the joint
limits less a margin, and streamed (from a sender thread, by default) to a joint impedance controller started
once at connect: as ``update_desired_joint_positions`` would, but with the client's parameter container scripted
once instead of per update (``FrankaConfig.script_updates_once``).

The Polymetis server's own limits (its Cartesian box, its joint velocity limits: a violation is a reflex that
freezes the arm for 1 s and ends the controller) are kept by the safety layer (:class:`robot.safety.PolymetisLimits`,
``[safety.polymetis]`` in the site config): the workspace is narrowed to the server's box less its push-back margin
and each joint's step per tick to its push-back speed.

Faults: a refused or lost connection, a controller that stopped (a Franka reflex, a limit, the user stop), or an
absent gripper server each become a :class:`~robot.errors.RobotFaultError` that names the host and port and what
to check. From then on the driver sends nothing (every call raises the same error, without contacting the servers)
and the safety stop is latched; there is no retry loop that could hide a dead robot. To resume: fix the cause,
``disconnect()``, ``connect()`` (which restarts the controller), ``release_stop()``, ``home()``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from robot import panda
from robot.errors import ConfigError, MissingDependencyError, RobotFaultError
from robot.geometry import FloatArray
from robot.kinematics import IKConfig, IKResult, PandaKinematics
from robot.robot import Robot
from robot.safety import DEFAULT_POLYMETIS_PRESET, POLYMETIS_PRESETS, SafetyConfig
from robot.types import Action, RobotState

log = logging.getLogger(__name__)

T = TypeVar("T")

#: A value that example files use in place of a real address; it is refused like a missing one.
PLACEHOLDER_HOSTS = frozenset({"ROBOT_HOST_HERE", "GRIPPER_HOST_HERE", "NUC_HOST_HERE"})

POLYMETIS_INSTALL_HINT = (
    "the Franka driver needs the Polymetis client (facebookresearch/fairo), which is not on PyPI: build polymetis "
    "with torchcontrol from the fairo commit your NUC runs, inside this environment (`pip install -e ./polymetis` "
    "in a fairo checkout; the prebuilt `conda install -c fair-robotics polymetis` targets Python 3.8 only). "
    "See docs/hardware.md. Without the robot, the twin stands in (`fp3 run --robot sim`, "
    "`fp3 collect --robot sim`)."
)

#: DROID's per-tick joint bound (relative_max_joint_delta, rad per 1/15 s step).
DROID_MAX_JOINT_DELTA = 0.2

#: The default tolerance (rad) of the move home per joint: 0.05 rad, and on joint 7 the same torque (1.25 Nm at
#: the 25 Nm/rad of joints 4 and 6) at its 10 Nm/rad: the stiffness Polymetis's trajectory executor holds the
#: goal with (``default_Kq`` of franka_hardware.yaml: 40, 30, 50, 25, 35, 25, 10).
HOME_TOLERANCE = (0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.125)


@dataclasses.dataclass(frozen=True)
class FrankaConfig:
    """Where the Polymetis servers are and how the arm and gripper are driven.

    Attributes:
        host: address of the NUC that runs the Polymetis robot server. Required: there is no default, set it
            in the site config (``[robot] host``).
        port: the robot server's port (Polymetis default 50051).
        gripper_host: address of the gripper server; None means the same machine as ``host``.
        gripper_port: the gripper server's port (Polymetis default 50052).
        enforce_version: refuse to connect when the client and server Polymetis versions differ (Polymetis's check).
        Kq: joint stiffness (Nm/rad) of the impedance controller (DROID's franka_hardware.yaml ``default_Kq``).
        Kqd: joint damping (Nm s/rad) (DROID's ``default_Kqd``).
        adaptive_impedance: Polymetis's ``adaptive`` flag: True adds the Cartesian stiffness J^T Kx J of the
            server's ``default_Kx`` to the joint gains (HybridJointImpedanceControl, the controller DROID ran);
            False is plain joint impedance with ``Kq``, ``Kqd``.
        max_joint_delta_per_tick: bound (rad) on each joint target's distance from the measured joint, per tick
            (DROID: 0.2 rad per 1/15 s); a larger step is scaled down as a whole, keeping its direction.
        check_controller_every_tick: ask the server whether the controller still runs before each update, so a
            controller ended by a reflex is reported at once instead of after a rejected update.
        send_in_thread: send the joint targets and gripper commands from a sender thread, as DROID does, so the
            control loop does not wait for them (an update is an RPC and a TorchScript save, see
            ``script_updates_once`` and bench/hardware.py). The newest target
            replaces one not yet sent; a failure of the sender is raised by the next call of the control loop.
            False: everything on the control thread (the baseline of bench/hardware.py).
        script_updates_once: script the client's ``ParamDictContainer`` once at connect and per update only
            replace its parameters and ``torch.jit.save`` it, streamed with the client's own
            ``_get_msg_generator`` to ``grpc_connection.UpdateController``: the archive the server loads is the
            same, byte for byte, as ``update_desired_joint_positions`` makes (it scripts anew per call, 8-20 ms
            of Python holding the GIL; the save is 0.1-0.3 ms). False: ``update_desired_joint_positions``.
        robot_state_stale_s: the server's robot state must get a new timestamp between two readings this far
            apart (s, our clock): the robot client sends one every 1 ms, and stops during a reflex (it waits 1 s
            before recovering, while the server repeats its last state and accepts updates it cannot run).
        reflex_restarts_per_episode: after a reflex (the state froze, or the server ended the controller), wait
            for Polymetis's automatic recovery and restart the impedance controller, up to this many times per
            episode (from one ``home()`` to the next), as DROID does; each restart is logged and kept in
            ``FrankaRobot.controller_restarts``. Each restart holds the control loop in ``command()`` for the
            recovery (Polymetis waits 1 s) plus the controller start. 0 (the default): a reflex, a contact
            reflex at the NUC's collision thresholds included (DROID's franka_hardware.yaml: 40 Nm, 40 N), is a
            fault that ends the episode; see docs/hardware.md ("Contact reflexes").
        reflex_recovery_timeout_s: how long (s) to wait for Polymetis's recovery (3 attempts, 1 s apart) before
            the reflex counts as a fault after all.
        home_joint_positions: the posture of ``home()`` (DROID's reset pose [0, -pi/5, 0, -4pi/5, 0, 3pi/5, 0]).
        home_joint_speed: mean joint speed (rad/s) of the blocking move home; Polymetis's rule is 1/8 of the
            velocity limit (2.175 rad/s / 8).
        home_min_time_s: shortest duration of the move home (Polymetis's ``time_to_go_default``, 1 s).
        home_tolerance: the move home counts as done when every joint is within this (rad) of the target: one
            number for every joint, or 7. The default, :data:`HOME_TOLERANCE`, allows joint 7 (held with 10
            Nm/rad) 0.125 rad, the others 0.05 rad.
        gripper_speed: Robotiq finger speed (m/s) for position commands (DROID: 0.05).
        gripper_force: Robotiq grip force in percent of the force register's range: the Robotiq client sends
            ``int(255 * force / 100)``, so DROID's 0.1 (the default) is register 0, the gripper's minimum force,
            and 100 its maximum (the 2F-85's datasheet range is 20 to 235 N).
        gripper_tolerance: a gripper target (in [0, 1]) within this of the last one sent is not sent again.
        gripper_stale_s: the gripper server only caches what the Robotiq client (a separate process, 60 Hz)
            reports; a state whose timestamp has not advanced for this long (s) means that client is dead.
        gripper_stall_s: a gripper that was commanded to a width, is not there, has not moved and holds no object
            for this long (s) is dead (the server accepts commands that nothing applies).
        gripper_stall_tolerance: the distance (m) from the commanded width that counts as "not there".
        gripper_read_error_s: the Robotiq client reports ``error_code`` 1 (and the last width it read) for a
            Modbus read that failed; a fault only when every state read has said so for this long (s), so that a
            transient miss (one cycle of the client's 60 Hz) is a logged warning, not the end of the episode.
        rpc_timeout_s: a call to a server that has not answered after this long is a fault (a pulled cable makes
            gRPC wait, not fail); a controller start has its own deadline (``controller_start_timeout_s``), the
            move home its duration and that deadline on top, joint updates 0.5 s
            (the client scripts each one with TorchScript first) and the first update after connect 10 s (when
            TorchScript compiles the client's container class).
        connect_timeout_s: the same bound for connecting; also how long connect waits for the gripper server's
            Robotiq client to register (it activates the gripper for 2 s or more after launch_gripper.py starts).
        controller_start_timeout_s: the deadline (s) of starting the joint impedance controller (at connect,
            after ``home()``, at each reflex restart) and, on top of its duration, of the move home: fairo's
            ``start_joint_impedance`` builds the policy around the client's Pinocchio model, TorchScript-scripts it
            whole and streams it to ``SetController``, and the server loads it and waits for the robot client's
            next cycle. Past it the driver faults, saying that the call may still start the controller, and the
            next connect waits for that call to end before it starts a controller of its own.
        ik: the inverse kinematics settings.
    """

    host: str
    port: int = 50051
    gripper_host: str | None = None
    gripper_port: int = 50052
    enforce_version: bool = True
    Kq: tuple[float, ...] = (40.0, 30.0, 50.0, 25.0, 35.0, 25.0, 10.0)
    Kqd: tuple[float, ...] = (4.0, 6.0, 5.0, 5.0, 3.0, 2.0, 1.0)
    adaptive_impedance: bool = True
    max_joint_delta_per_tick: float = DROID_MAX_JOINT_DELTA
    check_controller_every_tick: bool = True
    send_in_thread: bool = True
    script_updates_once: bool = True
    robot_state_stale_s: float = 0.05
    reflex_restarts_per_episode: int = 0
    reflex_recovery_timeout_s: float = 4.0
    home_joint_positions: tuple[float, ...] = tuple(float(v) for v in panda.HOME_JOINT_POSITIONS)
    home_joint_speed: float = 2.175 / 8
    home_min_time_s: float = 1.0
    home_tolerance: float | tuple[float, ...] = HOME_TOLERANCE
    gripper_speed: float = 0.05
    gripper_force: float = 0.1
    gripper_tolerance: float = 0.01
    gripper_stale_s: float = 0.5
    gripper_stall_s: float = 1.0
    gripper_stall_tolerance: float = 0.005
    gripper_read_error_s: float = 0.5
    rpc_timeout_s: float = 1.0
    connect_timeout_s: float = 10.0
    controller_start_timeout_s: float = 10.0
    ik: IKConfig = dataclasses.field(default_factory=IKConfig)

    def __post_init__(self) -> None:
        _check_host("robot.host", self.host)
        if self.gripper_host is not None:
            _check_host("gripper.host", self.gripper_host)
        for name in ("port", "gripper_port"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 < value < 65536:
                raise ConfigError(f"robot.{name} must be a TCP port in 1..65535, got {value!r}")
        for name in ("Kq", "Kqd", "home_joint_positions"):
            value = getattr(self, name)
            if len(value) != 7 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
                raise ConfigError(f"robot.{name} must be 7 finite numbers, got {value!r}")
        if any(v < 0 for v in (*self.Kq, *self.Kqd)):
            raise ConfigError(f"robot.Kq and robot.Kqd must be non-negative, got {self.Kq}, {self.Kqd}")
        lower, upper = panda.JOINT_LIMITS
        home = np.asarray(self.home_joint_positions)
        if np.any(home < lower) or np.any(home > upper):
            raise ConfigError(
                f"robot.home_joint_positions {self.home_joint_positions} are outside the Panda's limits"
            )
        tolerance = self.home_tolerance
        if isinstance(tolerance, (int, float)) and not isinstance(tolerance, bool):
            tolerance = (float(tolerance),) * 7
        if (
            not isinstance(tolerance, (tuple, list))
            or len(tolerance) != 7
            or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                for v in tolerance
            )
        ):
            raise ConfigError(
                f"robot.home_tolerance must be a positive number or 7 of them (rad), got {self.home_tolerance!r}"
            )
        object.__setattr__(self, "home_tolerance", tuple(float(v) for v in tolerance))
        for name in (
            "max_joint_delta_per_tick",
            "home_joint_speed",
            "home_min_time_s",
            "gripper_speed",
            "gripper_force",
            "gripper_tolerance",
            "rpc_timeout_s",
            "connect_timeout_s",
            "robot_state_stale_s",
            "reflex_recovery_timeout_s",
            "gripper_stale_s",
            "gripper_stall_s",
            "gripper_stall_tolerance",
            "gripper_read_error_s",
            "controller_start_timeout_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"robot.{name} must be a positive number, got {value!r}")
        if self.gripper_force > 100:
            raise ConfigError(
                f"gripper.force is in percent of the Robotiq's force range (0.1 = minimum, 100 = maximum), got "
                f"{self.gripper_force!r}"
            )

        restarts = self.reflex_restarts_per_episode
        if not isinstance(restarts, int) or isinstance(restarts, bool) or restarts < 0:
            raise ConfigError(
                f"robot.reflex_restarts_per_episode must be a whole number >= 0, got {restarts!r}"
            )

    @property
    def robot_address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def gripper_address(self) -> str:
        return f"{self.gripper_host or self.host}:{self.gripper_port}"


def _check_host(field: str, host: object) -> None:
    if not isinstance(host, str) or not host.strip():
        raise ConfigError(
            f"{field} is not set: give the address of the NUC that runs the Polymetis servers in the site config "
            f'(`[robot] host = "..."`, see examples/site.example.toml); there is no default'
        )
    if host.strip() in PLACEHOLDER_HOSTS:
        section, key = field.split(".")
        raise ConfigError(
            f"{field} is still the placeholder {host!r}: set `[{section}] {key}` in the site config to your NUC's address"
        )


def gripper_position_from_width(width: float, max_width: float) -> float:
    """DROID's gripper position in [0, 1] (0 open, 1 closed) from the finger width (m): 1 - width / max_width."""
    if not max_width > 0:
        raise ValueError(f"max_width must be positive, got {max_width}")
    return float(min(max(1.0 - float(width) / max_width, 0.0), 1.0))


def gripper_width_from_position(position: float, max_width: float) -> float:
    """The finger width (m) for a gripper position in [0, 1] (0 open = ``max_width``, 1 closed = 0)."""
    if not max_width > 0:
        raise ValueError(f"max_width must be positive, got {max_width}")
    return float(max_width * (1.0 - min(max(float(position), 0.0), 1.0)))


def scale_joint_step(delta: FloatArray, max_delta: float | FloatArray) -> FloatArray:
    """The joint step ``delta`` (rad) scaled as a whole so that no joint moves more than ``max_delta`` (one bound
    for every joint, or one per joint).

    As DROID's ``RobotIKSolver.joint_velocity_to_delta`` does: clipping each joint on its own would turn the step (and so the
    flange's path) towards the joints that happen to be within the bound.
    """
    delta = np.asarray(delta, dtype=np.float64)
    bound = np.broadcast_to(np.asarray(max_delta, dtype=np.float64), delta.shape)
    size = np.abs(delta)
    over = size > bound
    if not np.any(over):
        return delta
    return delta * float(np.min(bound[over] / size[over]))


class _NoController(Exception):
    """The server said no controller runs, and a restart is allowed (handled by ``FrankaRobot._send``)."""


class _GripperThreadDied(Exception):
    """The gripper client's command thread is dead (named by ``FrankaRobot._gripper_failed``)."""


def _stamp_ns(proto: Any) -> int:
    """A ``google.protobuf.Timestamp`` field of a Polymetis state, in ns (0 when never set)."""
    stamp = getattr(proto, "timestamp", None)
    return int(getattr(stamp, "seconds", 0)) * 1_000_000_000 + int(getattr(stamp, "nanos", 0))


def _import_polymetis() -> Any:
    try:
        import polymetis
    except ImportError as exc:
        raise MissingDependencyError(POLYMETIS_INSTALL_HINT) from exc
    return polymetis


def _describe(exc: BaseException) -> str:
    details = getattr(exc, "details", None)
    if callable(details):
        try:
            return f"{type(exc).__name__}: {details()}"
        except Exception:  # noqa: BLE001 - fall back to str()
            pass
    return f"{type(exc).__name__}: {exc}"


class FrankaRobot(Robot):
    """The Panda + Robotiq 2F-85 through the Polymetis robot and gripper servers.

    Args:
        config: where the servers are, gains, gripper settings.
        safety: the limits of the shared safety layer (applied in :meth:`robot.Robot.command`). Its
            ``polymetis`` (the server's Cartesian box and joint velocity limits; the
            :data:`~robot.safety.DEFAULT_POLYMETIS_PRESET` one when None) narrows the workspace box
            (:meth:`~robot.safety.SafetyConfig.within_polymetis`) and bounds each joint's step per tick.
        read_only: connect and read state without starting a controller; commands and ``home()`` are refused.
            ``fp3 check-hardware`` uses this.
        kinematics: the FK/IK model (the twin's Panda); built from ``config.ik`` when omitted.
        clock: our monotonic clock in ns (``time.monotonic_ns``); tests pass a fake one.
        sleep: how the driver waits (``time.sleep``), when it waits for Polymetis's reflex recovery.
    """

    def __init__(
        self,
        config: FrankaConfig,
        *,
        safety: SafetyConfig | None = None,
        read_only: bool = False,
        kinematics: PandaKinematics | None = None,
        clock: Callable[[], int] | None = None,
        sleep: Callable[[float], None] | None = None,
    ) -> None:
        requested = safety or SafetyConfig()
        limits = requested.polymetis or POLYMETIS_PRESETS[DEFAULT_POLYMETIS_PRESET]
        narrowed = requested.within_polymetis(limits)
        super().__init__(name=f"Franka at {config.robot_address}", safety=narrowed)
        if (narrowed.workspace_min, narrowed.workspace_max) != (
            requested.workspace_min,
            requested.workspace_max,
        ):
            log.info(
                "workspace box %s .. %s narrowed to %s .. %s: the Polymetis server's Cartesian box %s .. %s less its "
                "%.2f m push-back margin ([safety.polymetis] in the site config)",
                list(requested.workspace_min),
                list(requested.workspace_max),
                list(narrowed.workspace_min),
                list(narrowed.workspace_max),
                list(limits.cartesian_pos_lower),
                list(limits.cartesian_pos_upper),
                limits.cartesian_pos_margin,
            )
        self._clock = clock or time.monotonic_ns
        self._sleep = sleep or time.sleep
        self.config = config
        self.read_only = read_only
        self._kin = kinematics
        self._robot: Any = None
        self._gripper: Any = None
        self._torch: Any = None
        self._fault: RobotFaultError | None = None
        self.max_width: float = 0.0
        self._last_gripper_target: float | None = None
        self.last_ik: IKResult | None = None
        self.n_sent = 0
        #: One line per impedance-controller restart after a reflex (``reflex_restarts_per_episode``).
        self.controller_restarts: list[str] = []
        self._restarts_this_episode = 0
        # Liveness: (last timestamp seen, our clock when it last changed) of the robot and gripper states,
        # (width, our clock when it last moved) of the fingers, and the last commanded width with its time.
        self._robot_stamp: tuple[int, int] | None = None
        self._gripper_stamp: tuple[int, int] | None = None
        self._finger: tuple[float, int] | None = None
        self._gripper_goal: tuple[float, int] | None = None
        self._reflex_suspected: str | None = None
        # The sender thread (send_in_thread): a one-slot mailbox of (joint targets, gripper position), what it
        # found (a fault to raise, or a stopped controller to handle) and its own SDK worker.
        self._mailbox: tuple[FloatArray, float] | None = None
        self._mail = threading.Condition()
        self._sender: threading.Thread | None = None
        self._sender_stop = False
        self._sender_fault: BaseException | None = None
        self._sender_no_controller: str | None = None
        self._sender_busy = False
        self.n_replaced = 0
        self._first_update = True
        self._scripter: Any = None
        self.sender_executor: concurrent.futures.ThreadPoolExecutor | None = None
        # Every SDK call runs on this worker so that a call that never returns is caught by a timeout; after
        # one, the (stuck) worker is abandoned and a fresh one is made at the next connect.
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        #: Calls that act on the arm or the gripper (a controller start, an update, a move) abandoned at their
        #: deadline: each may still complete (a controller started at an old pose, an old target), so the next
        #: connect waits for them before it starts anything.
        self._abandoned: list[tuple[str, concurrent.futures.Future]] = []
        self._gripper_error_since: int | None = None
        #: Gripper states read with ``error_code`` set (failed Modbus reads of the Robotiq client).
        self.gripper_read_errors = 0

    # Faults --------------------------------------------------------------------------------------

    @property
    def fault(self) -> RobotFaultError | None:
        """The fault that stopped the driver, or None."""
        return self._fault

    def _raise_fault(self, message: str, cause: BaseException | None = None) -> None:
        self._fault = RobotFaultError(message)
        if cause is not None:
            self._fault.__cause__ = cause
        # The latched stop makes the safety layer refuse too, should anyone call command() after catching this.
        self.safety.latch_stop(f"robot fault: {message}")
        log.error("%s", message)
        if threading.current_thread() is self._sender:
            self._sender_fault = self._fault
        raise self._fault from cause

    def _require_healthy(self) -> None:
        if self._fault is not None:
            if threading.current_thread() is not self._sender and self._sender_fault is not None:
                # The sender thread faulted since the last tick: this is the first the control loop hears of it.
                first, self._sender_fault = self._sender_fault, None
                raise first
            raise RobotFaultError(f"{self._fault} (the driver sends nothing until it is reconnected)")

    def _bounded(
        self, fn: Callable[..., T], args: Any, kwargs: Any, timeout_s: float, abandon_as: str | None = None
    ) -> T:
        """``fn(*args, **kwargs)`` on a worker thread; ``TimeoutError`` if it has not returned in time. The sender
        thread has its own worker, so a state read never queues behind an update in flight. ``abandon_as``: the
        call acts on the robot; if it times out it is kept (as that) for the next connect to wait for."""
        sender = threading.current_thread() is self._sender
        executor = self.sender_executor if sender else self._executor
        if executor is None:
            executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="polymetis-send" if sender else "polymetis"
            )
            if sender:
                self.sender_executor = executor
            else:
                self._executor = executor
        future = executor.submit(fn, *args, **kwargs)
        try:
            return future.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            executor.shutdown(wait=False)
            if sender:
                self.sender_executor = None
            else:
                self._executor = None
            if abandon_as is not None:
                self._abandoned.append((abandon_as, future))
            raise TimeoutError(f"no answer within {timeout_s:.1f} s") from None

    def _robot_call(
        self,
        what: str,
        fn: Callable[..., T],
        *args: Any,
        _timeout_s: float | None = None,
        _acts: bool = False,
        **kwargs: Any,
    ) -> T:
        """``fn`` under the deadline, any failure a fault; ``_acts``: the call acts on the arm (see
        ``_abandoned``)."""
        self._require_healthy()
        try:
            return self._bounded(
                fn, args, kwargs, _timeout_s or self.config.rpc_timeout_s, abandon_as=what if _acts else None
            )
        except Exception as exc:  # noqa: BLE001 - any failure of the SDK is a fault of the robot link
            self._robot_failed(what, exc)
            raise AssertionError("unreachable") from exc  # _robot_failed always raises

    def _await_abandoned(self) -> None:
        """Before connecting: wait (up to ``controller_start_timeout_s``) for the calls that acted on the robot and
        were abandoned at their deadline; refuse to connect while one still runs."""
        pending = [(what, future) for what, future in self._abandoned if not future.done()]
        if pending:
            timeout = self.config.controller_start_timeout_s
            log.warning(
                "waiting up to %.1f s for calls to %s abandoned before the last fault to end: %s",
                timeout,
                self.config.robot_address,
                ", ".join(what for what, _ in pending),
            )
            concurrent.futures.wait([future for _, future in pending], timeout=timeout)
            still = [what for what, future in pending if not future.done()]
            if still:
                raise RobotFaultError(
                    f"the call(s) to {self.config.robot_address} abandoned at their deadline before the last fault "
                    f"({', '.join(still)}) have still not returned {timeout:.1f} s later, and each would still act "
                    f"on the robot when it does (start a controller at an old pose, send an old target). Check the "
                    f"NUC's launch_robot.py log and the network to {self.config.host}, then connect again."
                )
        self._abandoned.clear()

    def _robot_failed(self, what: str, exc: BaseException) -> None:
        if "no controller running" in _describe(exc):
            # The server is up, but the policy is gone (a reflex ended it): say that, not "lost".
            if self._restarts_left():
                raise _NoController(_describe(exc)) from exc
            self._controller_stopped(f" ({_describe(exc)})")
        self._raise_fault(
            f"lost the Polymetis robot server at {self.config.robot_address} while {what} ({_describe(exc)}). "
            f"The driver has stopped sending commands. Check on the NUC that launch_robot.py "
            f"(robot_client=franka_hardware) is still running and what its log says, check the Franka in Desk "
            f"(reflex, safety error, e-stop; unlock and clear it), and the network to {self.config.host}; then "
            f"reconnect.",
            exc,
        )

    def _gripper_call(
        self, what: str, fn: Callable[..., T], *args: Any, _timeout_s: float | None = None, **kwargs: Any
    ) -> T:
        self._require_healthy()
        try:
            return self._bounded(fn, args, kwargs, _timeout_s or self.config.rpc_timeout_s)
        except Exception as exc:  # noqa: BLE001 - any failure of the SDK is a fault of the gripper link
            self._gripper_failed(what, exc)
            raise AssertionError("unreachable") from exc

    def _gripper_failed(self, what: str, exc: BaseException) -> None:
        if self._gripper_thread_dead():
            self._gripper_client_thread_died(what)
        self._raise_fault(
            f"lost the Robotiq gripper server at {self.config.gripper_address} while {what} ({_describe(exc)}). "
            f"The driver has stopped sending commands. Check on the NUC that launch_gripper.py "
            f"(gripper=robotiq_2f gripper.comport=/dev/ttyUSB0) is still running, and the gripper's USB/RS-485 "
            f"cable; then reconnect.",
            exc,
        )

    def _gripper_thread_dead(self) -> bool:
        """fairo's GripperInterface sends every command from one thread (``_command_thr``), which dies with the
        first RPC error it meets: from then on the client's commands wait forever."""
        thread = getattr(self._gripper, "_command_thr", None)
        return isinstance(thread, threading.Thread) and not thread.is_alive()

    def _gripper_client_thread_died(self, what: str) -> None:
        self._raise_fault(
            f"the Polymetis gripper client's command thread (GripperInterface._command_thr, in this process) has "
            f"died (found while {what}): a Goto RPC to the gripper server at {self.config.gripper_address} failed, "
            f"and the client's thread re-raises the first such error ('GRIPPER SERVER ERROR', its traceback is "
            f"on this process's stderr) and ends, after which every gripper command of this client waits "
            f"forever. The driver has stopped sending commands. Check launch_gripper.py on the NUC and the "
            f"network, then reconnect (a new client has a new thread)."
        )

    def _read_both(self) -> tuple[Any, Any, int]:
        """The robot and the gripper state in one call of the SDK worker (one thread hand-off per tick instead
        of two: on a loaded CPU each costs a wake-up of that thread), with the time of the robot's reading (the
        middle of its round trip, our clock). A failure or a hang is reported as the server's where it happened."""
        self._require_healthy()
        robot, gripper = self._robot, self._gripper
        at = ["robot"]

        def both() -> tuple[Any, Any, int]:
            t0 = time.monotonic_ns()
            proto = robot.get_robot_state()
            t1 = time.monotonic_ns()
            at[0] = "gripper"
            return proto, gripper.get_state(), (t0 + t1) // 2

        try:
            return self._bounded(both, (), {}, self.config.rpc_timeout_s)
        except Exception as exc:  # noqa: BLE001 - any failure of the SDK is a fault of that link
            if at[0] == "robot":
                self._robot_failed("reading the robot state", exc)
            self._gripper_failed("reading the gripper state", exc)
            raise AssertionError("unreachable") from exc

    # Lifecycle -----------------------------------------------------------------------------------

    def _connect(self) -> None:
        polymetis = _import_polymetis()
        import torch

        self._torch = torch
        cfg = self.config
        self._await_abandoned()
        self._fault = None
        try:
            self._robot = self._bounded(
                polymetis.RobotInterface,
                (),
                dict(ip_address=cfg.host, port=cfg.port, enforce_version=cfg.enforce_version),
                cfg.connect_timeout_s,
            )
        except Exception as exc:  # noqa: BLE001 - connection refused, timeout, version mismatch
            raise RobotFaultError(
                f"cannot connect to the Polymetis robot server at {cfg.robot_address} ({_describe(exc)}). Check that "
                f"the NUC is on and reachable from here (ping {cfg.host}), that launch_robot.py "
                f"robot_client=franka_hardware is running on it and listening on port {cfg.port}, that the Franka is "
                f"unlocked with FCI enabled in Desk, and that this machine's polymetis version equals the NUC's."
            ) from exc
        gripper_kwargs = dict(ip_address=cfg.gripper_host or cfg.host, port=cfg.gripper_port)
        try:
            self._gripper = self._bounded(
                polymetis.GripperInterface, (), gripper_kwargs, cfg.connect_timeout_s
            )
            first_state = self._bounded(self._gripper.get_state, (), {}, cfg.connect_timeout_s)
            # fairo's GripperInterface asks for the metadata once, in its constructor, and only logs a warning
            # when the server has none: the server gets it from its Robotiq client's InitRobotClient, which
            # comes after the client has activated the gripper (2 s or more), or never. Ask again meanwhile.
            t0 = self._clock()
            while getattr(self._gripper, "metadata", None) is None:
                if (self._clock() - t0) / 1e9 >= cfg.connect_timeout_s:
                    break
                self._sleep(1.0)
                self._gripper = self._bounded(
                    polymetis.GripperInterface, (), gripper_kwargs, cfg.connect_timeout_s
                )
            if getattr(self._gripper, "metadata", None) is not None:
                first_state = self._bounded(self._gripper.get_state, (), {}, cfg.connect_timeout_s)
        except Exception as exc:  # noqa: BLE001
            self._robot = None
            raise RobotFaultError(
                f"cannot connect to the Robotiq gripper server at {cfg.gripper_address} ({_describe(exc)}). Check "
                f"that launch_gripper.py gripper=robotiq_2f gripper.comport=/dev/ttyUSB0 is running on the NUC and "
                f"listening on port {cfg.gripper_port}, and that the gripper is powered and its USB adapter is "
                f"/dev/ttyUSB0 (readable by that user)."
            ) from exc
        metadata = getattr(self._gripper, "metadata", None)
        if metadata is None:
            self._robot = self._gripper = None
            raise RobotFaultError(
                f"the gripper server at {cfg.gripper_address} answers, but no Robotiq client has registered with it "
                f"in {cfg.connect_timeout_s:.0f} s (it has no metadata: fairo's gripper server gets it from its "
                f"client's InitRobotClient, after the client has opened the serial port and activated the "
                f"gripper). The Robotiq client of launch_gripper.py did not start: look in its log for 'Unable to "
                f"open comport', 'Failed to contact gripper' or 'Unable to activate!' (check the gripper's power, "
                f"its USB/RS-485 adapter and that /dev/ttyUSB0 is readable), or the server was started with "
                f"gripper=none. Start it with launch_gripper.py gripper=robotiq_2f gripper.comport=/dev/ttyUSB0."
            )
        max_width = float(getattr(metadata, "max_width", 0.0) or 0.0)
        if not max_width > 0:
            self._robot = self._gripper = None
            raise RobotFaultError(
                f"the gripper server at {cfg.gripper_address} reports a gripper of max_width {max_width} m: its "
                f"client is not the Robotiq 2F-85's (whose stroke is 0.085 m). Start it with launch_gripper.py "
                f"gripper=robotiq_2f."
            )
        if _stamp_ns(first_state) == 0:
            self._robot = self._gripper = None
            raise RobotFaultError(
                f"the gripper server at {cfg.gripper_address} has never received a state from a Robotiq client (its "
                f"cached state is empty): the client part of launch_gripper.py failed to start or to open the "
                f"gripper's serial port. Check the launch_gripper.py log on the NUC and /dev/ttyUSB0."
            )
        self.max_width = max_width
        if self._kin is None:
            self._kin = PandaKinematics(cfg.ik, home=cfg.home_joint_positions)
        self._last_gripper_target = None
        self._robot_stamp = self._gripper_stamp = self._finger = self._gripper_goal = None
        self._gripper_error_since = None
        self._reflex_suspected = None
        self._restarts_this_episode = 0
        self._check_torchscript()
        self._first_update = True
        if not self.read_only:
            self._start_controller()
            if cfg.send_in_thread:
                self._start_sender()
        log.info(
            "connected to the Franka at %s and the gripper at %s (max width %.4f m)",
            cfg.robot_address,
            cfg.gripper_address,
            max_width,
        )

    def _start_controller(self) -> None:
        torch = self._torch
        cfg = self.config
        if self._robot_call("asking whether a controller runs", self._robot.is_running_policy):
            self._robot_call(
                "ending the controller already running",
                self._robot.terminate_current_policy,
                return_log=False,
                _acts=True,
            )
        what = "starting the joint impedance controller"
        self._require_healthy()
        t0 = time.monotonic()
        try:
            self._bounded(
                self._robot.start_joint_impedance,
                (),
                dict(
                    Kq=torch.tensor(cfg.Kq, dtype=torch.float32),
                    Kqd=torch.tensor(cfg.Kqd, dtype=torch.float32),
                    adaptive=cfg.adaptive_impedance,
                ),
                cfg.controller_start_timeout_s,
                abandon_as=what,
            )
        except TimeoutError as exc:
            self._raise_fault(
                f"the joint impedance controller on the Polymetis server at {cfg.robot_address} did not start within "
                f"{cfg.controller_start_timeout_s:.1f} s ([robot] controller_start_timeout_s): the client scripts the "
                f"whole impedance policy (with its Pinocchio model) with TorchScript and streams it, the server loads "
                f"it. The server answers otherwise, and the call is still running: it may yet start the controller, "
                f"which would hold the arm where it was. The driver has stopped sending commands. The next connect "
                f"waits for that call to end, then starts a controller of its own; if this machine is loaded, raise "
                f"controller_start_timeout_s.",
                exc,
            )
        except Exception as exc:  # noqa: BLE001 - any failure of the SDK is a fault of the robot link
            self._robot_failed(what, exc)
        log.info("started the joint impedance controller in %.2f s", time.monotonic() - t0)
        if not self._robot_call("checking the new controller", self._robot.is_running_policy):
            self._raise_fault(
                f"the joint impedance controller did not start on the Polymetis server at {self.config.robot_address}. "
                f"Check the NUC's launch_robot.py log and Desk for a Franka error."
            )

    def _disconnect(self) -> None:
        timeout = self.config.rpc_timeout_s
        self._stop_sender()
        try:
            if self._fault is None and not self.read_only and self._robot is not None:
                # Hand the arm back to Polymetis's default controller, which holds the current pose.
                if self._bounded(self._robot.is_running_policy, (), {}, timeout):
                    self._bounded(self._robot.terminate_current_policy, (), {"return_log": False}, timeout)
        except Exception as exc:  # noqa: BLE001 - disconnecting must not raise over a dead link
            log.warning("while disconnecting from %s: %s", self.config.robot_address, _describe(exc))
        finally:
            self._robot = self._gripper = None
            for name in ("_executor", "sender_executor"):
                executor = getattr(self, name)
                if executor is not None:
                    executor.shutdown(wait=False)
                    setattr(self, name, None)

    # State ---------------------------------------------------------------------------------------

    def _read_state(self) -> RobotState:
        proto, gripper, stamp_ns = self._read_both()
        q = np.asarray(proto.joint_positions, dtype=np.float64)
        dq = np.asarray(proto.joint_velocities, dtype=np.float64)
        if q.shape != (7,) or dq.shape != (7,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            self._raise_fault(
                f"the Polymetis server at {self.config.robot_address} sent a malformed state (joint positions "
                f"{q.tolist()}); check that it drives a 7-joint Panda (robot_client=franka_hardware)."
            )
        now = self._clock()
        self._check_robot_state_advances(_stamp_ns(proto), now)
        self._check_gripper_alive(gripper, now)
        assert self._kin is not None
        return RobotState(
            joint_positions=q,
            joint_velocities=dq,
            T_base_flange=self._kin.forward(q),
            gripper_position=gripper_position_from_width(gripper.width, self.max_width),
            # The NUC's clock is not ours; the reading is dated by the middle of the round trip.
            timestamp_ns=stamp_ns,
        )

    # Commands ------------------------------------------------------------------------------------

    def joint_targets(self, T_base_flange: FloatArray, state: RobotState) -> FloatArray:
        """The joint targets (rad) this driver would send for a flange target, given the measured state:
        IK from the measured joints, bounded per tick, clamped to the joint limits less the safety margin."""
        assert self._kin is not None
        result = self._kin.inverse(T_base_flange, state.joint_positions)
        self.last_ik = result
        if not result.converged:
            log.warning(
                "IK did not converge (%.1f mm, %.2f deg off); sending the closest joints found",
                result.position_error * 1e3,
                math.degrees(result.rotation_error),
            )
        step = result.q - state.joint_positions
        velocity_bounds = self.safety.joint_step_bounds()
        bounds = np.minimum(self.config.max_joint_delta_per_tick, velocity_bounds)
        if np.any(np.abs(step) > velocity_bounds):
            self.safety.note_joint_step_bounded()
        q = state.joint_positions + scale_joint_step(step, bounds)
        q, _ = self.safety.clamp_joint_targets(q)
        return q

    def _send(self, action: Action, state: RobotState) -> None:
        self._require_writable("send commands")
        q = self.joint_targets(action.T_base_flange, state)
        if self._reflex_suspected is not None:
            self._recover_from_reflex(self._reflex_suspected)
            return
        if self._sender is not None:
            gone, self._sender_no_controller = self._sender_no_controller, None
            if gone is not None:
                if self._restarts_left():
                    self._recover_from_reflex(gone)
                    return
                self._controller_stopped(f" ({gone})" if gone.startswith("the server rejected") else "")
            self._post(q, action.gripper_position)
            return
        self._send_now(q, action.gripper_position)

    def _send_now(self, q: FloatArray, gripper_position: float) -> None:
        """The command I/O of one tick: controller check, joint targets, gripper (control or sender thread)."""
        if self.config.check_controller_every_tick and not self._robot_call(
            "checking the controller", self._robot.is_running_policy
        ):
            if self._restarts_left():
                self._handle_no_controller("the server reports that the controller is no longer running")
                return
            self._controller_stopped()
        try:
            self._update_joints("sending joint targets", q)
        except _NoController as exc:
            self._handle_no_controller(f"the server rejected the update ({exc})")
            return
        self.n_sent += 1
        self._command_gripper(gripper_position)

    def _update_joints(self, what: str, q: FloatArray) -> None:
        """``update_desired_joint_positions(q)``, through the scripted-once container when the client allows it
        (see :class:`robot._torchscript.UpdateScripter`): the same archive to the same RPC, without the 8-20 ms
        of scripting per call. The errors are then the channel's own (with ``details()``), not re-raised bare."""
        positions = self._torch.tensor(q, dtype=self._torch.float32)
        scripter = self._scripter
        if scripter is None:
            self._robot_call(
                what,
                self._robot.update_desired_joint_positions,
                positions,
                _timeout_s=self._update_timeout_s(),
                _acts=True,
            )
            return
        self._robot_call(
            what,
            scripter.send,
            {"joint_pos_desired": positions},
            self._robot._get_msg_generator,
            self._robot.grpc_connection.UpdateController,
            _timeout_s=self._update_timeout_s(),
            _acts=True,
        )

    def _update_timeout_s(self) -> float:
        """The deadline of an update: the client may script it locally before the RPC, and the first time in a
        process TorchScript compiles the container class (seconds on a loaded CPU), which is no server fault."""
        first, self._first_update = self._first_update, False
        return self.config.rpc_timeout_s + (10.0 if first else 0.5)

    def _handle_no_controller(self, reason: str) -> None:
        if threading.current_thread() is self._sender:
            self._sender_no_controller = reason  # the control thread restarts it (or faults) at its next tick
        else:
            self._recover_from_reflex(reason)

    # The sender thread ---------------------------------------------------------------------------

    def _start_sender(self) -> None:
        self._sender_stop = False
        self._sender_fault = None
        self._sender_no_controller = None
        self._mailbox = None
        self._sender = threading.Thread(target=self._sender_loop, name="franka-sender", daemon=True)
        self._sender.start()

    def _stop_sender(self) -> None:
        sender = self._sender
        if sender is None:
            return
        if self._fault is None:
            self.wait_sent(self.config.rpc_timeout_s + 1.0)  # the last target posted still goes out
        with self._mail:
            self._sender_stop = True
            self._mail.notify_all()
        sender.join(timeout=self.config.rpc_timeout_s + 1.0)
        if sender.is_alive():
            log.warning(
                "the Franka sender thread did not stop (an RPC to %s hangs)", self.config.robot_address
            )
        self._sender = None

    def _post(self, q: FloatArray, gripper_position: float) -> None:
        with self._mail:
            if self._mailbox is not None:
                self.n_replaced += 1  # the sender is behind: the newest target wins
            self._mailbox = (q, float(gripper_position))
            self._mail.notify_all()

    def wait_sent(self, timeout_s: float = 5.0) -> bool:
        """Block until the sender thread has sent everything posted (tests, ``home()``, ``stop()``)."""
        end = time.monotonic() + timeout_s
        with self._mail:
            while (self._mailbox is not None or self._sender_busy) and self._sender is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._mail.wait(timeout=left)
        return True

    def _sender_loop(self) -> None:
        while True:
            with self._mail:
                while self._mailbox is None and not self._sender_stop:
                    self._mail.wait()
                if self._sender_stop:
                    return
                q, gripper = self._mailbox  # type: ignore[misc]
                self._mailbox = None
                self._sender_busy = True
            try:
                if self._fault is None and self._sender_no_controller is None:
                    self._send_now(q, gripper)
            except RobotFaultError:
                pass  # kept in _sender_fault; the control loop raises it at its next call
            except Exception as exc:  # noqa: BLE001 - anything else of the sender is a fault too
                try:
                    self._raise_fault(f"the Franka sender thread failed: {exc!r}", exc)
                except RobotFaultError:
                    pass
            finally:
                with self._mail:
                    self._sender_busy = False
                    self._mail.notify_all()

    def _check_torchscript(self) -> None:
        """Every update is a TorchScript archive made here and loaded by the NUC's libtorch: check that this
        torch still makes one, in a file format that libtorch reads."""
        from robot import _torchscript

        torch = self._torch
        try:
            version = _torchscript.update_file_format()
        except Exception as exc:  # noqa: BLE001 - a torch without (working) torch.jit.script
            raise RobotFaultError(
                f"this torch ({torch.__version__}) cannot TorchScript-script a joint update ({exc!r}), and the "
                f"Polymetis client sends every update that way (robot_interface.update_current_policy). Use a "
                f"torch that still has torch.jit.script (see docs/hardware.md, 'torch on both sides')."
            ) from exc
        if version > _torchscript.SERVER_MAX_FILE_FORMAT:
            raise RobotFaultError(
                f"this torch ({torch.__version__}) writes TorchScript file format {version}, newer than the "
                f"{_torchscript.SERVER_MAX_FILE_FORMAT} the NUC's libtorch 1.13 reads: the server would refuse "
                f"every update. See docs/hardware.md, 'torch on both sides'."
            )
        log.info(
            "torch %s writes TorchScript file format %d (the NUC's libtorch 1.13 reads up to %d)",
            torch.__version__,
            version,
            _torchscript.SERVER_MAX_FILE_FORMAT,
        )
        self._scripter = None
        stub = getattr(self._robot, "grpc_connection", None)
        if (
            self.config.script_updates_once
            and callable(getattr(self._robot, "_get_msg_generator", None))
            and callable(getattr(stub, "UpdateController", None))
        ):
            self._scripter = _torchscript.UpdateScripter()
        elif self.config.script_updates_once:
            log.warning(
                "this polymetis client has no _get_msg_generator / grpc_connection.UpdateController (fairo's "
                "robot_interface.py): each update is scripted anew by update_desired_joint_positions (8-20 ms)"
            )

    # Liveness and reflexes -----------------------------------------------------------------------

    def _check_robot_state_advances(self, stamp: int, now: int) -> None:
        """The robot client sends a state every 1 ms; one that repeats means it stopped (a reflex, or dead)."""
        last = self._robot_stamp
        if last is None or stamp != last[0]:
            self._robot_stamp = (stamp, now)
            return
        frozen_s = (now - last[1]) / 1e9
        if frozen_s < self.config.robot_state_stale_s:
            return
        reason = (
            f"the robot state from {self.config.robot_address} has not changed for {frozen_s:.2f} s (the "
            f"Franka client on the NUC sends one every 1 ms)"
        )
        if not self.read_only and self._restarts_left():
            self._reflex_suspected = reason
            return
        self._raise_fault(
            f"{reason}: the Franka stopped (a reflex: Polymetis waits 1 s, recovers, then ends the controller) or "
            f"franka_panda_client died. The driver has stopped sending commands (the server would have accepted "
            f"and ignored them). Look in Desk and the NUC's launch_robot.py log for the reason, clear it, then "
            f"reconnect and home.{self._restart_hint()}"
        )

    def _restart_hint(self) -> str:
        if self.config.reflex_restarts_per_episode:
            return (
                f" (All {self.config.reflex_restarts_per_episode} controller restarts of this episode, "
                f"[robot] reflex_restarts_per_episode, were used.)"
            )
        return (
            " A contact at the NUC's collision thresholds (DROID's franka_hardware.yaml: 40 Nm, 40 N) is such a "
            "reflex too: [robot] reflex_restarts_per_episode = N lets the driver restart the controller after up to "
            "N of them per episode, each holding the control loop for Polymetis's 1 s recovery plus the "
            "controller start (default 0: a reflex ends the episode; see docs/hardware.md, 'Contact reflexes')."
        )

    def _restarts_left(self) -> bool:
        return self._restarts_this_episode < self.config.reflex_restarts_per_episode

    def _recover_from_reflex(self, reason: str) -> None:
        """DROID's behaviour: wait for Polymetis's automatic recovery (which ends the controller), then start the
        impedance controller again at the arm's current pose. Nothing else is sent this tick."""
        cfg = self.config
        self._reflex_suspected = None
        t0 = self._clock()
        # The server keeps the controller "running" until the recovered client's first update; only then does a
        # new controller start (one started before would wait for that update, or be ended by it).
        while self._robot_call("waiting for the reflex recovery", self._robot.is_running_policy):
            if (self._clock() - t0) / 1e9 > cfg.reflex_recovery_timeout_s:
                self._raise_fault(
                    f"{reason}, and Polymetis did not recover within {cfg.reflex_recovery_timeout_s:.1f} s "
                    f"(franka_panda_client tries 3 times, 1 s apart). The driver has stopped sending commands. "
                    f"Look in Desk and the NUC's launch_robot.py log, clear the error, then reconnect and home."
                )
            self._sleep(0.05)
        self._robot_stamp = None
        self._restarts_this_episode += 1
        self._start_controller()
        line = (
            f"restarted the impedance controller on {cfg.robot_address} after a reflex ({reason}); restart "
            f"{self._restarts_this_episode} of {cfg.reflex_restarts_per_episode} this episode"
        )
        self.controller_restarts.append(line)
        log.warning("%s", line)

    def _check_gripper_alive(self, gripper: Any, now: int) -> None:
        """The gripper server answers from its cache even when the Robotiq client behind it is gone."""
        cfg = self.config
        where = (
            f"the Robotiq client behind the gripper server at {cfg.gripper_address} (launch_gripper.py "
            f"gripper=robotiq_2f on the NUC)"
        )
        if self._gripper_thread_dead():
            self._gripper_client_thread_died("reading the gripper state")
        error_code = int(getattr(gripper, "error_code", 0) or 0)
        if not error_code:
            self._gripper_error_since = None
        else:
            self.gripper_read_errors += 1
            since = self._gripper_error_since
            if since is None:
                self._gripper_error_since = since = now
                log.warning(
                    "%s reports error_code %d (a failed Modbus read; the width is the last one read): a fault if "
                    "it persists for %.2f s",
                    where,
                    error_code,
                    cfg.gripper_read_error_s,
                )
            if (now - since) / 1e9 >= cfg.gripper_read_error_s:
                self._raise_fault(
                    f"{where} has reported error_code {error_code} for {(now - since) / 1e9:.2f} s: its Modbus "
                    f"reads of the gripper fail, so the width it reports is stale. Check the gripper's power and "
                    f"its USB/RS-485 adapter (/dev/ttyUSB0) and the launch_gripper.py log; then reconnect."
                )
        stamp = _stamp_ns(gripper)
        last = self._gripper_stamp
        if last is None or stamp != last[0]:
            self._gripper_stamp = (stamp, now)
        elif (now - last[1]) / 1e9 >= cfg.gripper_stale_s:
            self._raise_fault(
                f"{where} has not updated the gripper state for {(now - last[1]) / 1e9:.2f} s (it reports at "
                f"60 Hz; the server keeps answering with its cached state and accepting commands): the client "
                f"process died or lost the gripper. Restart launch_gripper.py on the NUC and check the gripper's "
                f"cable; then reconnect."
            )
        width = float(gripper.width)
        if self._finger is None or abs(width - self._finger[0]) > 5e-4:
            self._finger = (width, now)
        goal = self._gripper_goal
        if goal is None or abs(width - goal[0]) <= cfg.gripper_stall_tolerance or bool(gripper.is_grasped):
            return
        still_s = (now - max(self._finger[1], goal[1])) / 1e9
        if still_s >= cfg.gripper_stall_s:
            self._raise_fault(
                f"the gripper was commanded to {goal[0] * 1e3:.1f} mm but has stayed at {width * 1e3:.1f} mm for "
                f"{still_s:.1f} s without holding an object: {where} accepts commands but nothing moves the "
                f"fingers. Check the launch_gripper.py log, the gripper's power and cable; then reconnect."
            )

    def _controller_stopped(self, detail: str = "") -> None:
        self._raise_fault(
            f"the joint impedance controller on the Polymetis server at {self.config.robot_address} is no longer "
            f"running{detail}: a Franka reflex, a joint or Cartesian limit of the server, or the user stop ended it. The "
            f"driver has stopped sending commands. Look in Desk and the NUC's launch_robot.py log for the reason, "
            f"clear it, then reconnect (which restarts the controller) and home.{self._restart_hint()}"
        )

    def _command_gripper(self, position: float) -> None:
        """``goto`` the width for ``position``, unless it is within the tolerance of the last one sent.

        fairo's ``goto`` hands the command to its client's one-slot queue and command thread; this returns once
        that thread's Goto RPC has returned, i.e. the server has cached the command (not when the fingers have
        moved: see :meth:`_wait_for_fingers`), and a dead command thread is named (:meth:`_send_goto`)."""
        last = self._last_gripper_target
        if last is not None and abs(position - last) < self.config.gripper_tolerance:
            return
        width = gripper_width_from_position(position, self.max_width)
        self._gripper_call("commanding the gripper", self._send_goto, self._gripper, width)
        self._last_gripper_target = float(position)
        self._gripper_goal = (width, self._clock())

    def _send_goto(self, gripper: Any, width: float) -> None:
        """``gripper.goto(width)``, returning once the client's command thread has sent it (its Goto RPC returned).

        fairo's ``blocking=True`` would ``join()`` the client's queue, which never returns once that thread is
        dead (and a worker stuck there would also hold up the process's exit); so the command is queued without
        blocking and the queue's ``all_tasks_done`` is waited on here, while the thread lives, for at most the RPC
        deadline. A client without that queue (not fairo's) gets ``blocking=True``."""
        cfg = self.config
        kwargs = dict(width=width, speed=cfg.gripper_speed, force=cfg.gripper_force)
        pending = getattr(gripper, "_command_queue", None)
        thread = getattr(gripper, "_command_thr", None)
        if not (isinstance(thread, threading.Thread) and hasattr(pending, "all_tasks_done")):
            gripper.goto(**kwargs, blocking=True)
            return
        if not thread.is_alive():
            raise _GripperThreadDied()
        gripper.goto(**kwargs, blocking=False)
        end = time.monotonic() + cfg.rpc_timeout_s
        with pending.all_tasks_done:
            while pending.unfinished_tasks:
                if not thread.is_alive():
                    raise _GripperThreadDied()
                if time.monotonic() > end:
                    raise TimeoutError(
                        f"the gripper client did not send the command within {cfg.rpc_timeout_s} s"
                    )
                pending.all_tasks_done.wait(0.005)

    def _wait_for_fingers(self, what: str) -> None:
        """Block until the fingers are at the last commanded width (within ``gripper_stall_tolerance``) or hold an
        object, reading the gripper state: the gripper server only caches a command, so nothing else says when
        the fingers got there. At most a full stroke at the commanded speed plus ``gripper_stall_s``."""
        cfg = self.config
        goal = self._gripper_goal
        if goal is None:
            return
        timeout_s = self.max_width / cfg.gripper_speed + cfg.gripper_stall_s
        t0 = self._clock()
        while True:
            state = self._gripper_call("reading the gripper state", self._gripper.get_state)
            now = self._clock()
            self._check_gripper_alive(state, now)
            width = float(state.width)
            if not int(getattr(state, "error_code", 0) or 0) and (
                abs(width - goal[0]) <= cfg.gripper_stall_tolerance or bool(state.is_grasped)
            ):
                return
            waited = (now - t0) / 1e9
            if waited >= timeout_s:
                self._raise_fault(
                    f"the gripper at {cfg.gripper_address} was commanded to {goal[0] * 1e3:.1f} mm {what} but is at "
                    f"{width * 1e3:.1f} mm after {waited:.1f} s (a full stroke at {cfg.gripper_speed} m/s takes "
                    f"{self.max_width / cfg.gripper_speed:.1f} s). Check the gripper and the launch_gripper.py log; "
                    f"then reconnect."
                )
            self._sleep(0.05)

    def _home(self) -> None:
        self._require_writable("home")
        self.wait_sent(self.config.rpc_timeout_s + 1.0)
        self._require_healthy()
        torch = self._torch
        cfg = self.config
        self._command_gripper(0.0)
        # The arm must not move while the fingers still open (a goto returns once the server cached it).
        self._wait_for_fingers("(opening before the move home)")
        q_now = np.asarray(
            self._robot_call("reading the joints", self._robot.get_robot_state).joint_positions,
            dtype=np.float64,
        )
        home = np.asarray(cfg.home_joint_positions, dtype=np.float64)
        time_to_go = max(cfg.home_min_time_s, float(np.max(np.abs(home - q_now))) / cfg.home_joint_speed)
        if self._robot_call("asking whether a controller runs", self._robot.is_running_policy):
            self._robot_call(
                "ending the impedance controller before homing",
                self._robot.terminate_current_policy,
                return_log=False,
                _acts=True,
            )
        log.info("homing: %.1f s to %s", time_to_go, np.round(home, 3).tolist())
        self._robot_call(
            "moving home",
            self._robot.move_to_joint_positions,
            torch.tensor(home, dtype=torch.float32),
            time_to_go=time_to_go,
            # the client scripts and sends the trajectory policy first, as it does the impedance controller
            _timeout_s=time_to_go + cfg.controller_start_timeout_s + cfg.rpc_timeout_s,
            _acts=True,
        )
        q_end = np.asarray(
            self._robot_call("reading the joints", self._robot.get_robot_state).joint_positions,
            dtype=np.float64,
        )
        off = np.abs(q_end - home)
        tolerance = np.asarray(cfg.home_tolerance, dtype=np.float64)
        if np.any(off > tolerance):
            joints = ", ".join(
                f"joint {i + 1} {off[i]:.3f} rad (tolerance {tolerance[i]:.3f})"
                for i in np.flatnonzero(off > tolerance)
            )
            self._raise_fault(
                f"the move home on {cfg.robot_address} ended away from the home posture: {joints}. The trajectory "
                f"was cut short (a reflex or a collision?), or a joint is held off by a torque its stiffness cannot "
                f"overcome (a cable; [robot] home_tolerance). Check Desk and the NUC's log."
            )
        self._start_controller()
        self._restarts_this_episode = 0  # home() starts an episode
        self._robot_stamp = None

    def _halt(self) -> None:
        if self._fault is not None or self.read_only or self._robot is None:
            return
        with self._mail:
            self._mailbox = None  # a target not yet sent must not follow the hold
        self.wait_sent(self.config.rpc_timeout_s + 1.0)
        if self._fault is not None:
            return
        # Hold where the arm is now: the measured joints become the impedance controller's target.
        proto = self._robot_call("reading the joints to hold them", self._robot.get_robot_state)
        q = np.asarray(proto.joint_positions, dtype=np.float64)
        if self._robot_call("checking the controller", self._robot.is_running_policy):
            self._update_joints("holding the pose", q)

    def _require_writable(self, what: str) -> None:
        self._require_healthy()
        if self.read_only:
            raise RobotFaultError(f"{self.name} was connected read-only; it does not {what}")
