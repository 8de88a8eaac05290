"""The Quest 2 teleoperator: rail-berkeley's ``oculus_reader`` read in its own thread, DROID's mapping per tick.

``oculus_reader`` (git + adb, not on PyPI) is imported only when :meth:`OculusAgent.start` runs without a reader
given; its absence is a :class:`~robot.errors.MissingDependencyError` that says how to install it. The reader
thread polls ``get_transformations_and_buttons()`` at 50 Hz, as DROID's ``VRPolicy`` does, and feeds
:class:`teleop.mapping.ControllerMapping`; :meth:`OculusAgent.act` turns the latest state into this tick's
absolute flange target (base frame, metres) and gripper position ([0, 1], 0 open).

A "new message" is a new object from the reader: oculus_reader builds fresh dicts for every logcat line and
returns the same ones until the next, so a headset that stopped sending (asleep, unplugged, out of range)
shows up as the same object returned again, and after ``headset_timeout_s`` the robot stops.

A USB unplug: adb closes oculus_reader's logcat connection, and its loop (``reader.py``,
``read_logcat_by_line``: ``while self.running: line = file_obj.readline().strip()``) then reads "" at once,
for ever: a thread spinning at full speed on one core and competing for the GIL with the control loop, until
the process ends. So the reader thread watches oculus_reader's logcat thread while the headset is silent (for
``logcat_check_s``): a thread that burns CPU without delivering a message, or that has ended, is a dead
connection; it is stopped (``running = False``: the spinning loop ends at once, where one blocked on a quiet
headset is never disturbed) and the connection reopened with oculus_reader's own ``run()`` every
``logcat_check_s`` until the headset is back.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

from robot.errors import ConfigError, MissingDependencyError
from robot.types import Action, Observation
from teleop.mapping import ControllerMapping, MappingConfig, TeleopCommand

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the Quest 2 teleoperator needs rail-berkeley's oculus_reader: `sudo apt install android-tools-adb git-lfs`, "
    "`git lfs install`, `git clone https://github.com/rail-berkeley/oculus_reader && pip install -e oculus_reader` "
    "in this environment (the clone must fetch the APK through Git LFS); see docs/collect.md"
)


def import_oculus_reader() -> type:
    """The ``OculusReader`` class, imported now (the package is optional)."""
    try:
        import oculus_reader  # noqa: PLC0415 - optional SDK, imported on use only
    except ImportError as e:
        raise MissingDependencyError(INSTALL_HINT) from e
    cls = getattr(oculus_reader, "OculusReader", None)
    if cls is None:
        try:
            from oculus_reader.reader import OculusReader as cls  # noqa: PLC0415, N813 - the upstream layout
        except ImportError as e:
            raise MissingDependencyError(
                f"oculus_reader is installed but has no OculusReader ({e}); {INSTALL_HINT}"
            ) from e
    return cls


@dataclasses.dataclass(frozen=True)
class OculusConfig:
    """The Quest 2 teleoperator.

    Attributes:
        mapping: DROID's controller -> robot mapping (gains, per-tick limits, which controller, timeout).
        ip_address: the headset's IP for adb over Wi-Fi; None: the headset on USB (DROID's default).
        poll_hz: how often the reader thread polls oculus_reader (DROID: 50 Hz).
        stop_timeout_s: how long :meth:`OculusAgent.close` waits for ``OculusReader.stop()``, which joins
            oculus_reader's logcat thread with no timeout (that thread blocks until adb delivers another line).
        logcat_check_s: after this long without a new message, oculus_reader's logcat thread is checked: one
            that spins on a closed connection (a USB unplug) or has ended is stopped and its connection
            reopened, every ``logcat_check_s`` until the headset answers again.
    """

    mapping: MappingConfig = dataclasses.field(default_factory=MappingConfig)
    ip_address: str | None = None
    poll_hz: float = 50.0
    stop_timeout_s: float = 2.0
    logcat_check_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.poll_hz <= 1000:
            raise ConfigError(f"teleop.poll_hz must be in (0, 1000], got {self.poll_hz}")
        if not 0 < self.stop_timeout_s <= 60:
            raise ConfigError(f"teleop.stop_timeout_s must be in (0, 60] s, got {self.stop_timeout_s}")
        if not 0 < self.logcat_check_s <= 60:
            raise ConfigError(f"teleop.logcat_check_s must be in (0, 60] s, got {self.logcat_check_s}")


def _thread_cpu_s(thread: threading.Thread) -> float | None:
    """The CPU time (s) ``thread`` has used, or None where this platform cannot say (Linux can)."""
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))  # type: ignore[arg-type]
    except (AttributeError, OSError, TypeError, OverflowError):
        return None


class OculusAgent:
    """An agent (``act(observation) -> Action``) driven by a Quest 2 controller.

    Args:
        config: the mapping and the reader's settings.
        reader: an object with ``get_transformations_and_buttons()`` (oculus_reader's ``OculusReader`` or a
            test double); None: :meth:`start` constructs ``oculus_reader.OculusReader``.
        clock: monotonic seconds (tests pass a fake clock).
    """

    def __init__(
        self,
        config: OculusConfig | None = None,
        *,
        reader: Any | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or OculusConfig()
        self.mapping = ControllerMapping(self.config.mapping)
        self.reader = reader
        self.clock = clock
        self._lock = threading.Lock()
        self._last_obj: object | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.last_command: TeleopCommand | None = None
        self.reads = 0
        self.messages = 0
        self._last_logged = ""
        #: whether the last :meth:`close` saw oculus_reader stop (None before any close).
        self.reader_stopped: bool | None = None
        # The logcat watchdog (real time: the mapping's clock may be a test's).
        self._last_message_mono = time.monotonic()
        self._watch: tuple[float, float] | None = None  # (monotonic s, logcat thread CPU s) at the last look
        self._next_reconnect = 0.0
        #: times the watchdog found oculus_reader's logcat connection dead, and reopened it
        self.logcat_dead = 0
        self.logcat_reopened = 0

    # Lifecycle ----------------------------------------------------------------------------------

    def start(self, *, thread: bool = True) -> OculusAgent:
        """Open the reader (imports oculus_reader if none was given) and start the 50 Hz reader thread."""
        if self.reader is None:
            cls = import_oculus_reader()
            kwargs = {} if self.config.ip_address is None else {"ip_address": self.config.ip_address}
            try:
                self.reader = cls(**kwargs)
            except SystemExit as e:  # oculus_reader calls exit(1) when no headset is found
                raise ConfigError(
                    "oculus_reader found no Quest: check `adb devices` lists it (USB debugging allowed in the "
                    "headset), or give --oculus-ip for Wi-Fi; see docs/collect.md"
                ) from e
            except TypeError as e:
                # oculus_reader's get_network_device retries with get_device(client=..., retry=...), which takes
                # no arguments: a headset that is not at the address fails there with this TypeError.
                if self.config.ip_address is None or "get_device" not in str(e):
                    raise
                raise ConfigError(
                    f"headset not found: oculus_reader found no Quest at {self.config.ip_address}:5555 over Wi-Fi. "
                    f"Check that the headset is on and on this network (`adb shell ip route` over USB shows its "
                    f"address), that adb over TCP is enabled (`adb tcpip 5555` with the headset on USB), and "
                    f"`adb connect {self.config.ip_address}:5555`; see docs/collect.md"
                ) from e
        if thread and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="oculus-reader", daemon=True)
            self._thread.start()
        return self

    def close(self) -> bool:
        """Stop the reader thread and the reader; False (and a warning) if oculus_reader did not stop in time.

        ``OculusReader.stop()`` joins its (non-daemon) logcat thread without a timeout, and that thread sits in
        a blocking read until adb delivers another line: a headset that went quiet makes it wait for ever. So it
        runs on a daemon helper bounded by ``stop_timeout_s``.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        stop = getattr(self.reader, "stop", None)
        if not callable(stop):
            return True
        failed: list[BaseException] = []

        def run_stop() -> None:
            try:
                stop()
            except Exception as e:  # noqa: BLE001 - closing must not raise over the real error
                failed.append(e)

        helper = threading.Thread(target=run_stop, name="oculus-reader-stop", daemon=True)
        helper.start()
        helper.join(timeout=self.config.stop_timeout_s)
        if helper.is_alive():
            self.reader_stopped = False
            log.warning(
                "oculus_reader did not stop within %.1f s: its logcat thread is still blocked reading from adb "
                "(the headset sends nothing). It is not a daemon thread, so this process may not exit until adb "
                "delivers a line; `adb kill-server` ends it.",
                self.config.stop_timeout_s,
            )
            return False
        if failed:
            log.error("error while stopping oculus_reader: %s", failed[0])
        self.reader_stopped = True
        return True

    def __enter__(self) -> OculusAgent:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _run(self) -> None:
        period = 1.0 / self.config.poll_hz
        while not self._stop.is_set():
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - a bad message must not kill the thread; the timeout stops motion
                log.exception("oculus_reader read failed")
            try:
                self.watch_logcat()
            except Exception:  # noqa: BLE001 - the watchdog must not kill the reader thread
                log.exception("checking oculus_reader's logcat thread failed")
            self._stop.wait(period)

    def watch_logcat(self) -> bool | None:
        """While the headset is silent, check oculus_reader's logcat thread: stop one that spins on a closed
        adb connection, reopen a dead connection. Returns True when it found the connection dead this call,
        False when it checked and found it alive, None when it did not look. The reader thread calls it."""
        reader, cfg = self.reader, self.config
        thread = getattr(reader, "thread", None)
        if thread is None or not hasattr(reader, "running") or not callable(getattr(reader, "run", None)):
            return None  # not oculus_reader's layout (a reader without a logcat thread)
        now = time.monotonic()
        if now - self._last_message_mono < cfg.logcat_check_s:
            self._watch = None
            return None
        if thread.is_alive():
            cpu = _thread_cpu_s(thread)
            if cpu is None:
                return None  # cannot tell a spin from a quiet headset: leave it
            if self._watch is None or now - self._watch[0] < cfg.logcat_check_s:
                if self._watch is None:
                    self._watch = (now, cpu)
                return None
            t0, cpu0 = self._watch
            self._watch = (now, cpu)
            if (cpu - cpu0) < 0.1 * (now - t0):
                return False  # blocked in readline: a quiet headset (asleep, taken off); it wakes by itself
            # Spinning: readline() returns "" at once, for ever (adb closed the connection). Stop the loop.
            self.logcat_dead += 1
            log.warning(
                "teleop: oculus_reader's logcat connection is closed (USB unplugged?): its thread spun on it, "
                "using %.0f%% of a core; stopped it, reopening it every %.1f s until the headset answers",
                100 * (cpu - cpu0) / (now - t0),
                cfg.logcat_check_s,
            )
            reader.running = False
            thread.join(timeout=1.0)
            self._next_reconnect = now + cfg.logcat_check_s
            return True
        # The thread has ended (stopped above, or its shell failed): reopen the connection, at most every
        # logcat_check_s.
        if now < self._next_reconnect:
            return None
        self._next_reconnect = now + cfg.logcat_check_s
        self._watch = None
        try:
            reader.run()  # oculus_reader's own: `am start`, then a new logcat thread
        except Exception as exc:  # noqa: BLE001 - the headset is not back yet (ppadb: RuntimeError)
            log.info("teleop: reopening oculus_reader's logcat failed (%s); retrying", exc)
            return None
        self.logcat_reopened += 1
        log.warning("teleop: oculus_reader's logcat connection reopened")
        return None

    # Reading ------------------------------------------------------------------------------------

    def poll(self) -> bool:
        """Read the reader once and feed the mapping; returns whether it was a new message.

        The reader thread calls this at ``poll_hz``; tests call it directly to replay a recording step by step.
        """
        if self.reader is None:
            raise ConfigError("OculusAgent.poll() before start(): no reader")
        transforms, buttons = self.reader.get_transformations_and_buttons()
        now = self.clock()
        with self._lock:
            self.reads += 1
            new = bool(transforms) and transforms is not self._last_obj
            if new:
                self._last_obj = transforms
                self.messages += 1
                self._last_message_mono = time.monotonic()
            self.mapping.update(transforms or {}, buttons or {}, now, new=new)
        return new

    # Agent --------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Before each episode: forget origins, clutch and episode buttons (DROID's ``reset_state``)."""
        with self._lock:
            self.mapping.reset()
            self.last_command = None

    def act(self, observation: Observation) -> Action:
        """This tick's absolute flange target (base frame) and gripper position."""
        if self.reader is not None:
            # read now too: the headset's freshness must not depend on when the reader thread last ran
            self.poll()
        with self._lock:
            cmd = self.mapping.command(observation.robot, self.clock())
            self.last_command = cmd
        if cmd.message != self._last_logged:
            self._last_logged = cmd.message
            if cmd.message:
                (log.warning if not cmd.controller_on else log.info)("teleop: %s", cmd.message)
        return cmd.action

    def episode_end(self) -> bool | None:
        """True after A (success), False after B (failure), None while the episode goes on."""
        with self._lock:
            return self.mapping.episode_end()

    @property
    def movement_enabled(self) -> bool:
        cmd = self.last_command
        return bool(cmd and cmd.movement_enabled)

    @property
    def controller_on(self) -> bool:
        with self._lock:
            return self.mapping.controller_on(self.clock())

    @property
    def status_message(self) -> str:
        cmd = self.last_command
        return cmd.message if cmd else ""

    def step_info(self) -> dict[str, Any]:
        """DROID's per-step controller info and targets of the last tick, for the episode file."""
        cmd = self.last_command
        return {
            "movement_enabled": bool(cmd and cmd.movement_enabled),
            "controller_on": bool(cmd and cmd.controller_on),
            "target_T_base_flange": None if cmd is None else cmd.target_T_base_flange,
            "target_gripper_position": None if cmd is None else cmd.target_gripper_position,
        }
