"""What the hub tests share besides fixtures: the repos' names, running ``featcache`` as a user would, and the guard
that keeps every connection on this machine."""

from __future__ import annotations

import errno
import ipaddress
import socket
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result

DATASET = "lab/tabletop"
WEIGHTS = "lab/vggt-tiny"
CAMERA = "observation.images.image"  # the libero preset's camera: the same release can stand in for its repo
README = b"---\nlicense: cc-by-4.0\n---\n# A small tabletop dataset for featcache's tests\n"


def extract_args(out: Path, *source: str, weights: str = WEIGHTS) -> list[str]:
    """``featcache extract`` of ``source`` (default: the test dataset) with the tiny teacher from ``weights``."""
    source = source or ("--repo-id", DATASET)
    return ["extract", *source, "--teacher", "vggt-tiny", "--teacher-weights", weights, "--grid", "4x4",
            "--frames-per-shard", "4", "--out", str(out)]  # fmt: skip


def featcache(*args: str) -> Result:
    from featcache.cli import main

    return CliRunner().invoke(main, list(args))


def error_line(result: Result) -> str:
    """The one line ``featcache`` printed for its error (and nothing of a traceback)."""
    assert result.exception is not None and isinstance(result.exception, SystemExit), result.output
    lines = [line for line in result.output.splitlines() if line.startswith("Error: ")]
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output
    return lines[0].removeprefix("Error: ")


def _loopback(host: str | bytes | None) -> bool:
    if host is None:
        return True
    if isinstance(host, bytes):
        host = host.decode()
    if host == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host.split("%")[0])
    except ValueError:
        return False
    return address.is_loopback or address.is_unspecified  # connecting to 0.0.0.0 reaches this machine


class RemoteGuard:
    """Wraps ``socket.socket.connect``/``connect_ex`` and ``socket.getaddrinfo``: what is not loopback is refused
    before anything is sent, and recorded. ``real_*`` are what a permitted call goes on to."""

    def __init__(self) -> None:
        self.refused: list[str] = []
        self.real_connect = socket.socket.connect
        self.real_connect_ex = socket.socket.connect_ex
        self.real_getaddrinfo = socket.getaddrinfo

    def _check(self, what: str, host: Any) -> None:
        if not _loopback(host):
            self.refused.append(f"{what} {host}")
            raise OSError(errno.ENETUNREACH, f"test guard: {host} is not this machine")

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        guard = self

        def connect(sock: socket.socket, address: Any) -> None:
            if sock.family in (socket.AF_INET, socket.AF_INET6):
                guard._check("connect", address[0])
            return guard.real_connect(sock, address)

        def connect_ex(sock: socket.socket, address: Any) -> int:
            if sock.family in (socket.AF_INET, socket.AF_INET6):
                guard._check("connect", address[0])
            return guard.real_connect_ex(sock, address)

        def getaddrinfo(host: Any, *args: Any, **kwargs: Any) -> Any:
            guard._check("resolve", host)
            return guard.real_getaddrinfo(host, *args, **kwargs)

        monkeypatch.setattr(socket.socket, "connect", connect)
        monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)
        monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
