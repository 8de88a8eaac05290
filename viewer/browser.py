"""Drive Debian's headless Chromium over the DevTools protocol: load a page, click, take a screenshot.

Used by the viewer's tests and by anyone checking a viewer without a display. Chromium runs with the flags
that
work on a GPU-less machine (software WebGL) and a fresh profile; nothing but 127.0.0.1 is contacted.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from types import TracebackType

#: The flags that work headless on a machine without a GPU (shared/reference/feasibility.md section 6).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


class BrowserError(RuntimeError):
    """Chromium could not be started or did not answer."""


def find_chromium() -> str | None:
    """The path of a Chromium binary, or None (``FP3_CHROMIUM`` overrides the search)."""
    override = os.environ.get("FP3_CHROMIUM")
    if override:
        return override if Path(override).exists() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessBrowser:
    """One headless Chromium with one page, controlled through the DevTools protocol.

    Args:
        url: the page to open.
        width, height: the window size (px).
        binary: the Chromium binary (default: :func:`find_chromium`).
    """

    def __init__(self, url: str, *, width: int = 1280, height: int = 800, binary: str | None = None) -> None:
        self.url = url
        self.width = width
        self.height = height
        self.binary = binary or find_chromium()
        if self.binary is None:
            raise BrowserError("no chromium binary found: install Debian's `chromium` (scripts/test.sh does)")
        self._profile: str | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._ws = None
        self._next_id = 0

    def __enter__(self) -> HeadlessBrowser:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def open(self, timeout: float = 30.0) -> None:
        from websockets.sync.client import connect

        self._profile = tempfile.mkdtemp(prefix="fp3-chromium-")
        args = [
            self.binary,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={self._profile}",
            f"--window-size={self.width},{self.height}",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            self.url,
        ]
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while not (port_file.exists() and port_file.read_text().strip()):
            if self._proc.poll() is not None:
                raise BrowserError(f"chromium exited with status {self._proc.returncode} before it was ready")
            if time.monotonic() > deadline:
                raise BrowserError("chromium did not open its DevTools port in time")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        ws_url = None
        while ws_url is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    ws_url = pages[0]["webSocketDebuggerUrl"]
            except OSError:
                pass
            if ws_url is None:
                if time.monotonic() > deadline:
                    raise BrowserError("chromium's DevTools listed no page in time")
                time.sleep(0.1)
        self._ws = connect(ws_url, max_size=64 * 2**20, open_timeout=timeout)

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
            self._ws = None
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None

    def send(self, method: str, params: dict | None = None, *, timeout: float = 30.0) -> dict:
        """One DevTools command; returns its result (events that arrive meanwhile are skipped)."""
        if self._ws is None:
            raise BrowserError("the browser is not open")
        self._next_id += 1
        msg_id = self._next_id
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params or {}}))
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BrowserError(f"no answer to {method} in {timeout} s")
            reply = json.loads(self._ws.recv(timeout=remaining))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise BrowserError(f"{method} failed: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str) -> object:
        """The value of a JavaScript expression in the page."""
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout: float = 30.0, interval: float = 0.2) -> object:
        """Poll a JavaScript expression until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out waiting for {expression!r}")
            time.sleep(interval)

    def click_button(self, label: str, timeout: float = 30.0) -> None:
        """Click the first ``<button>`` whose text is ``label`` (waits for it to appear)."""
        js = (
            "(() => { const b = [...document.querySelectorAll('button')]"
            f".find(b => b.textContent.trim() === {json.dumps(label)});"
            " if (!b) return false; b.click(); return true; })()"
        )
        self.wait_for(js, timeout=timeout)

    def screenshot(self) -> bytes:
        """A PNG of the page as it is now."""
        data = self.send("Page.captureScreenshot", {"format": "png"})["data"]
        return base64.b64decode(data)
