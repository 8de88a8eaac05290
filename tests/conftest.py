"""Shared fixtures. Rendering is headless (EGL) in every test."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture
def one_torch_thread():
    """Tiny-model tests are op-overhead bound: one thread is as fast on an idle 2-core machine and far faster
    on a busy one, and it keeps float reductions in one order within a test."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def twin():
    """One twin for the read-only tests of a session (tests reset it before use)."""
    from robot.sim import Twin

    with Twin() as t:
        yield t


def _guard_sockets() -> None:
    """Tests talk only to the loopback interface: any other destination fails loudly, naming it."""
    import ipaddress
    import socket

    original_connect = socket.socket.connect
    original_connect_ex = socket.socket.connect_ex

    def check(sock: socket.socket, address: object) -> None:
        if sock.family not in (socket.AF_INET, socket.AF_INET6):
            return
        host = address[0] if isinstance(address, tuple) else address
        if host in ("localhost",):
            return
        try:
            if ipaddress.ip_address(host).is_loopback:
                return
        except ValueError:
            pass
        raise ConnectionRefusedError(
            f"tests may only connect to 127.0.0.1; blocked a connection to {address!r}"
        )

    def connect(self, address):  # type: ignore[no-untyped-def]
        check(self, address)
        return original_connect(self, address)

    def connect_ex(self, address):  # type: ignore[no-untyped-def]
        check(self, address)
        return original_connect_ex(self, address)

    socket.socket.connect = connect  # type: ignore[method-assign]
    socket.socket.connect_ex = connect_ex  # type: ignore[method-assign]


_guard_sockets()
