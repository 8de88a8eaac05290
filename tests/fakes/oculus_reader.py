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
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

_recording: list[str] = []
_auto_advance = False
_headset_missing = False
instances: list[OculusReader] = []


def load(messages: Sequence[str], *, auto_advance: bool = False, headset_missing: bool = False) -> None:
    """Install the recording that the next ``OculusReader()`` replays (or make it find no headset)."""
    global _recording, _auto_advance, _headset_missing
    _recording = list(messages)
    _auto_advance = auto_advance
    _headset_missing = headset_missing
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
        self.messages = list(_recording)
        self.auto_advance = _auto_advance
        self.index = -1
        self.last_transforms: dict = {}
        self.last_buttons: dict = {}
        self.silent = False
        self.running = run
        self.calls = 0
        self.stop_blocks = False
        self.unblock = threading.Event()
        instances.append(self)
        if _headset_missing:
            if ip_address is not None:
                raise TypeError("OculusReader.get_device() got an unexpected keyword argument 'client'")
            raise SystemExit(1)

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
        return self.last_transforms, self.last_buttons

    def stop(self) -> None:
        self.running = False
        if self.stop_blocks:  # thread.join() on a logcat thread stuck in readline()
            self.unblock.wait(timeout=30.0)
