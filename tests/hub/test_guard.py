"""Nothing the hub tests do leaves the machine: the server binds 127.0.0.1 only, every test's requests are checked to
have reached it (the ``hub`` fixture), and a guard refuses any other connection or name lookup (``remote_guard``)."""

from __future__ import annotations

import socket

import pytest

from tests.hub.helpers import RemoteGuard


def test_the_guard_refuses_what_would_leave_the_machine(monkeypatch):
    # The guard's own check, with what a permitted call goes on to replaced: no packet is sent either way.
    guard = RemoteGuard()
    passed: list[object] = []
    guard.real_connect = lambda sock, address: passed.append(address)
    guard.real_getaddrinfo = lambda host, *args, **kwargs: passed.append(host) or []
    guard.install(monkeypatch)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        with pytest.raises(OSError, match="not this machine"):
            sock.connect(("192.0.2.1", 443))  # TEST-NET-1
        sock.connect(("127.0.0.1", 9))
    with pytest.raises(OSError, match="not this machine"):
        socket.getaddrinfo("huggingface.co", 443)
    socket.getaddrinfo("localhost", 443)
    assert passed == [("127.0.0.1", 9), "localhost"]
    assert guard.refused == ["connect 192.0.2.1", "resolve huggingface.co"]


def test_the_hub_listens_on_loopback_only(hub):
    assert hub._server.server_address[0] == "127.0.0.1"
    assert hub.url.startswith("http://127.0.0.1:")
