"""Pytest fixtures that install the fake SDKs into ``sys.modules`` and keep every socket on 127.0.0.1.

Use them by importing into a test module: ``from fakes.fixtures import fake_polymetis, fake_zed, loopback_only``.
"""

from __future__ import annotations

import socket
import sys
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import pytest

from fakes import polymetis as _fake_polymetis
from fakes import pyzed as _fake_pyzed
from fakes.pyzed import sl as _fake_sl

LOOPBACK = {"127.0.0.1", "::1", "localhost"}


class NonLoopbackSocketError(AssertionError):
    """A test tried to reach or bind an address other than 127.0.0.1."""


def _check_address(address: Any) -> None:
    if isinstance(address, (str, bytes)):  # AF_UNIX path
        return
    host = address[0] if isinstance(address, tuple) and address else address
    if host not in LOOPBACK:
        raise NonLoopbackSocketError(
            f"test tried to use the address {address!r}; tests talk only to 127.0.0.1"
        )


@pytest.fixture
def loopback_only(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail any connect/bind/sendto to an address other than 127.0.0.1 for the duration of the test."""
    real_connect, real_connect_ex = socket.socket.connect, socket.socket.connect_ex
    real_bind, real_sendto = socket.socket.bind, socket.socket.sendto
    real_create_connection = socket.create_connection

    def connect(self: socket.socket, address: Any) -> Any:
        _check_address(address)
        return real_connect(self, address)

    def connect_ex(self: socket.socket, address: Any) -> Any:
        _check_address(address)
        return real_connect_ex(self, address)

    def bind(self: socket.socket, address: Any) -> Any:
        if isinstance(address, tuple) and address and address[0] in ("", "0.0.0.0", "::"):
            raise NonLoopbackSocketError(f"test tried to bind all interfaces {address!r}; bind 127.0.0.1")
        _check_address(address)
        return real_bind(self, address)

    def sendto(self: socket.socket, data: Any, *args: Any) -> Any:
        _check_address(args[-1])
        return real_sendto(self, data, *args)

    def create_connection(address: Any, *args: Any, **kwargs: Any) -> Any:
        _check_address(address)
        return real_create_connection(address, *args, **kwargs)

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)
    monkeypatch.setattr(socket.socket, "bind", bind)
    monkeypatch.setattr(socket.socket, "sendto", sendto)
    monkeypatch.setattr(socket, "create_connection", create_connection)
    yield


@pytest.fixture
def fake_polymetis(monkeypatch: pytest.MonkeyPatch, loopback_only: None) -> Iterator[ModuleType]:
    """The fake ``polymetis`` installed as ``polymetis``; register servers with ``fake_polymetis.register``."""
    _fake_polymetis.reset()
    monkeypatch.setitem(sys.modules, "polymetis", _fake_polymetis)
    yield _fake_polymetis
    _fake_polymetis.reset()


@pytest.fixture
def fake_zed(monkeypatch: pytest.MonkeyPatch, loopback_only: None) -> Iterator[ModuleType]:
    """The fake ``pyzed.sl`` installed as ``pyzed.sl``; add cameras with ``fake_zed.add_device(serial)``."""
    _fake_sl.reset()
    monkeypatch.setitem(sys.modules, "pyzed", _fake_pyzed)
    monkeypatch.setitem(sys.modules, "pyzed.sl", _fake_sl)
    monkeypatch.setattr(_fake_pyzed, "sl", _fake_sl, raising=False)
    yield _fake_sl
    _fake_sl.reset()


@pytest.fixture
def no_sdks(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Make ``import polymetis`` and ``import pyzed.sl`` fail as on a machine without the SDKs."""
    for name in ("polymetis", "pyzed", "pyzed.sl"):
        monkeypatch.setitem(sys.modules, name, None)  # None in sys.modules makes import raise ImportError
    yield


#: Serials of the two fake ZEDs the site-config tests use.
FAKE_THIRD_SERIAL, FAKE_WRIST_SERIAL = 40000001, 40000002


def write_fake_site(tmp_path, *, calibration: bool = True, host: str = "127.0.0.1"):  # noqa: ANN001, ANN201
    """A site config naming the fake robot on loopback and the two fake ZEDs (small frames, fast)."""
    text = f"""
[robot]
host = "{host}"

[zed]
resolution = "VGA"
fps = 100
retrieve_size = [168, 94]

[[cameras]]
serial = "{FAKE_THIRD_SERIAL}"
role = "third_person"

[[cameras]]
serial = "{FAKE_WRIST_SERIAL}"
role = "wrist"
"""
    if calibration:
        text += '\n[calibration]\nfile = "calib.json"\n'
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path
