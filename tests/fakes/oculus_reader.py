"""A fake of rail-berkeley's ``oculus_reader`` (test code only): ``OculusReader`` replays a recorded sequence.

It follows ``oculus_reader/reader.py`` and ``oculus_reader/buttons_parser.py`` at rail-berkeley/oculus_reader
``c52b4b6`` (DROID pins ``de73f3d2``, the same code): ``OculusReader(ip_address=None, port=5555, APK_name=...,
print_FPS=False, run=True)``, ``get_transformations_and_buttons()`` returning the latest ``(transforms,
buttons)`` (both ``{}`` before the first message; the *same* objects until the next message, as the real
reader's logcat thread does), ``stop()`` (which joins the logcat thread with no timeout: ``stop_blocks`` makes it
block as when adb delivers no more lines), and the static ``process_data(string)`` parser of the APK's wire
format ``"r:<16 floats>|l:<16 floats>&R,A,RG,...,rightJS x y,rightTrig v,rightGrip v"``. The button parser skips
items of a single token, as ``parse_buttons`` does. Finding no headset: over USB the real reader calls
``exit(1)`` (``headset_missing``: SystemExit), over Wi-Fi its retry calls ``get_device(client=..., retry=...)``,
which takes no arguments (``headset_missing`` with an ``ip_address``: that TypeError).

A recording is a list of wire-format strings (what the APK logs). Install one with :func:`load` before the
agent constructs its reader; then :meth:`OculusReader.advance` delivers the next message (tests step it), or
``auto_advance`` delivers one per ``get_transformations_and_buttons()`` call. When the recording runs out, or
:meth:`OculusReader.go_silent` is called, no new message arrives: the headset is "lost".

``load(..., live=True)`` runs the reader as the real one does instead: ``run()`` starts the activity with
``device.shell("am start ...")`` and a (non-daemon) thread that runs ``device.shell("logcat -T 0",
read_logcat_by_line)``, and ``read_logcat_by_line`` is the real loop, line for line: ``while self.running:
line = file_obj.readline().strip()``, the tag, ``process_data``, the lock. The device is the module's
:data:`adb` (:class:`FakeAdbDevice`): each logcat is a local socket pair whose other end :func:`send` writes the
APK's log lines into. :meth:`FakeAdbDevice.unplug` is the USB cable pulled: adb closes the shell's connection
(the reader's ``readline()`` returns "" at once, for ever: the real loop then spins, and never ends by itself)
and every later ``shell()`` raises ``RuntimeError`` as ppadb's does for a device adb no longer has;
:meth:`FakeAdbDevice.plug` brings it back. The reader counts its ``readline()`` calls (``readlines``).
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Sequence

import numpy as np

_recording: list[str] = []
_auto_advance = False
_headset_missing = False
_live = False
instances: list[OculusReader] = []

#: The logcat tag of the APK's lines (``OculusReader.tag``).
TAG = "wE9ryARX"


class _AdbConnection:
    """What ppadb hands a shell handler: the connection, with its ``socket``."""

    def __init__(self, sock: socket.socket) -> None:
        self.socket = sock

    def close(self) -> None:
        self.socket.close()


class FakeAdbDevice:
    """The Quest as ppadb's ``Device`` sees it over USB: ``shell(cmd, handler=None)``."""

    def __init__(self) -> None:
        self.online = True
        self.shells: list[str] = []
        self._cond = threading.Condition()
        self._writer: socket.socket | None = None  # the APK's end of the current logcat
        self.logcats = 0  # logcat connections opened so far

    def shell(self, cmd: str, handler: Callable[[_AdbConnection], object] | None = None) -> object:
        if not self.online:
            raise RuntimeError("ERROR: 'FAIL' 0016device not found")  # ppadb: adb's FAIL reply
        self.shells.append(cmd)
        if handler is None:
            return ""
        reader_end, writer_end = socket.socketpair()
        with self._cond:
            if self._writer is not None:
                self._writer.close()
            self._writer = writer_end
            self.logcats += 1
            self._cond.notify_all()
        return handler(_AdbConnection(reader_end))

    def send_line(self, line: str, timeout: float = 10.0) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._writer is not None, timeout=timeout):
                raise RuntimeError("no logcat connection to write to")
            assert self._writer is not None
            self._writer.sendall(line.encode() + b"\n")

    def wait_logcats(self, n: int, timeout: float = 10.0) -> bool:
        """Wait until ``n`` logcat connections have been opened."""
        with self._cond:
            return self._cond.wait_for(lambda: self.logcats >= n, timeout=timeout)

    def unplug(self) -> None:
        """The USB cable pulled: adb closes the shell's connection; later shells fail."""
        self.online = False
        with self._cond:
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    def plug(self) -> None:
        self.online = True


#: The headset the live readers talk to.
adb = FakeAdbDevice()


def send(message: str) -> None:
    """Live readers: the APK logs one wire-format message (a logcat line with its tag)."""
    adb.send_line(f"01-01 12:00:00.000  4242  4273 I {TAG}: {message}")


def load(
    messages: Sequence[str], *, auto_advance: bool = False, headset_missing: bool = False, live: bool = False
) -> None:
    """Install the recording that the next ``OculusReader()`` replays (or make it find no headset), or with
    ``live`` make it read the fake headset :data:`adb` as the real reader does."""
    global _recording, _auto_advance, _headset_missing, _live, adb
    _recording = list(messages)
    _auto_advance = auto_advance
    _headset_missing = headset_missing
    _live = live
    adb = FakeAdbDevice()
    instances.clear()


def parse_buttons(text: str) -> dict:
    """The APK's button list as oculus_reader's ``buttons_parser.parse_buttons`` returns it."""
    items = [t for t in text.split(",") if t]
    buttons: dict = {}
    if "R" in items:
        items.remove("R")
        buttons.update({"A": False, "B": False, "RThU": False, "RJ": False, "RG": False, "RTr": False})
    if "L" in items:
        items.remove("L")
        buttons.update({"X": False, "Y": False, "LThU": False, "LJ": False, "LG": False, "LTr": False})
    for key in list(buttons):
        if key in items:
            buttons[key] = True
            items.remove(key)
    for item in items:
        parts = item.split(" ")
        if len(parts) < 2:  # a lone token that is no known button: skipped, as parse_buttons does
            continue
        buttons[parts[0]] = tuple(float(x) for x in parts[1:])
    return buttons


def format_message(transforms: dict[str, np.ndarray], buttons: dict) -> str:
    """The wire-format line for ``transforms`` ({'r': 4x4, 'l': 4x4}) and ``buttons`` (parser's dict).

    The APK sends a hand's buttons only with that hand's pose: without ``'l'`` there is no left-hand part.
    """
    t = "|".join(
        f"{k}:" + " ".join(f"{v:.9g}" for v in np.asarray(T, float).reshape(16))
        for k, T in transforms.items()
    )
    right = ["R"] + [k for k in ("A", "B", "RThU", "RJ", "RG", "RTr") if buttons.get(k)]
    for k in ("rightJS", "rightTrig", "rightGrip"):
        if k in buttons:
            right.append(k + " " + " ".join(f"{float(x):.6g}" for x in buttons[k]))
    left: list[str] = []
    if "l" in transforms:
        left = ["L"] + [k for k in ("X", "Y", "LThU", "LJ", "LG", "LTr") if buttons.get(k)]
        for k in ("leftJS", "leftTrig", "leftGrip"):
            default = (0.0, 0.0) if k == "leftJS" else (0.0,)
            left.append(k + " " + " ".join(f"{float(x):.6g}" for x in buttons.get(k, default)))
    return t + "&" + ",".join(right + left)


class OculusReader:
    """Replays the installed recording. Opens no socket and needs no adb."""

    def __init__(
        self,
        ip_address: str | None = None,
        port: int = 5555,
        APK_name: str = "com.rail.oculus.teleop",  # noqa: N803 - the real signature
        print_FPS: bool = False,  # noqa: N803
        run: bool = True,
    ) -> None:
        self.ip_address = ip_address
        self.port = port
        self.live = _live
        self.tag = TAG
        self._lock = threading.Lock()
        self.readlines = 0
        self.messages = list(_recording)
        self.auto_advance = _auto_advance
        self.index = -1
        self.last_transforms: dict = {}
        self.last_buttons: dict = {}
        self.silent = False
        self.running = run and not self.live
        self.calls = 0
        self.stop_blocks = False
        self.unblock = threading.Event()
        instances.append(self)
        if _headset_missing:
            if ip_address is not None:
                raise TypeError("OculusReader.get_device() got an unexpected keyword argument 'client'")
            raise SystemExit(1)
        if self.live:
            self.device = adb
            if run:
                self.run()

    # The real reader's run / logcat loop (live readers) -----------------------------------------------

    def run(self) -> None:
        self.running = True
        self.device.shell(
            'am start -n "com.rail.oculus.teleop/com.rail.oculus.teleop.MainActivity" -a '
            "android.intent.action.MAIN -c android.intent.category.LAUNCHER"
        )
        self.thread = threading.Thread(
            target=self.device.shell, args=("logcat -T 0", self.read_logcat_by_line)
        )
        self.thread.start()

    def extract_data(self, line: str) -> str:
        output = ""
        if self.tag in line:
            try:
                output += line.split(self.tag + ": ")[1]
            except ValueError:
                pass
        return output

    def read_logcat_by_line(self, connection: _AdbConnection) -> None:
        file_obj = connection.socket.makefile()
        while self.running:
            try:
                line = file_obj.readline().strip()
                self.readlines += 1
                data = self.extract_data(line)
                if data:
                    transforms, buttons = OculusReader.process_data(data)
                    with self._lock:
                        self.last_transforms, self.last_buttons = transforms, buttons
            except UnicodeDecodeError:
                pass
        file_obj.close()
        connection.close()

    @staticmethod
    def process_data(string: str) -> tuple[dict | None, dict | None]:
        try:
            transforms_string, buttons_string = string.split("&")
        except ValueError:
            return None, None
        transforms = {}
        for pair in transforms_string.split("|"):
            parts = pair.split(":")
            if len(parts) != 2:
                continue
            values = [float(v) for v in parts[1].split(" ") if v]
            if len(values) == 16:
                transforms[parts[0]] = np.array(values).reshape(4, 4)
        return transforms, parse_buttons(buttons_string)

    def advance(self, n: int = 1) -> bool:
        """Deliver the next ``n`` messages; False when the recording has run out (or the headset went silent)."""
        for _ in range(n):
            if self.silent or self.index + 1 >= len(self.messages):
                return False
            self.index += 1
            # fresh objects per message, as the real logcat thread builds them
            self.last_transforms, self.last_buttons = self.process_data(self.messages[self.index])
        return True

    def go_silent(self) -> None:
        """The headset stops sending (taken off, asleep, cable out)."""
        self.silent = True

    def get_transformations_and_buttons(self) -> tuple[dict, dict]:
        self.calls += 1
        if self.auto_advance:
            self.advance()
        with self._lock:
            return self.last_transforms, self.last_buttons

    def stop(self) -> None:
        self.running = False
        if self.stop_blocks:  # thread.join() on a logcat thread stuck in readline()
            self.unblock.wait(timeout=30.0)
        if self.live and hasattr(self, "thread"):
            self.thread.join(timeout=30.0)  # the real one joins with no timeout
