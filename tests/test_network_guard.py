"""The suite's socket guard: loopback works, any other address is refused before a packet leaves."""

from __future__ import annotations

import socket

import pytest


def test_loopback_connections_are_allowed():
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    client = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        client.connect(server.getsockname())
    finally:
        client.close()
        server.close()


@pytest.mark.parametrize("address", [("192.0.2.1", 50051), ("10.0.0.2", 50052), ("example.org", 80)])
def test_other_destinations_are_blocked(address):
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        with pytest.raises(ConnectionRefusedError, match="127.0.0.1"):
            sock.connect(address)
    finally:
        sock.close()
