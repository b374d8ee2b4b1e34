"""One job per store: an exclusive lock held by a live process, beside the store."""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType

from featcache.errors import LockHeldError, StoreError

__all__ = ["StoreLock", "lock_path"]

log = logging.getLogger("featcache")


def lock_path(store: str | Path) -> Path:
    store = Path(store)
    return store.with_name(store.name + ".lock")


class StoreLock:
    """``flock`` on ``STORE.lock``: the kernel releases it when its process dies, however it dies.

    The file also names its holder (pid, host, start time), for the message a second job gets and for the log line
    of a job that takes over a lock file left by a dead one. The file is never removed, so two processes can never
    lock two different files of the same name.
    """

    def __init__(self, store: str | Path) -> None:
        self.path = lock_path(store)
        self._fd: int | None = None
        self.took_over: dict | None = None

    def _holder(self) -> dict:
        try:
            return json.loads(self.path.read_text() or "{}")
        except (OSError, json.JSONDecodeError):
            return {}

    def acquire(self) -> StoreLock:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise StoreError(f"cannot create lock file {self.path}: {err.strerror}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise StoreError(f"cannot lock {self.path}: {err.strerror}") from err
            holder = self._holder()
            raise LockHeldError(
                f"store {self.path.with_suffix('')} is being updated by another job: pid {holder.get('pid', '?')} "
                f"on {holder.get('host', '?')} since {holder.get('since', '?')} (lock {self.path})"
            ) from None
        previous = self._holder()
        if previous.get("pid"):
            self.took_over = previous
            log.warning(
                "taking over the stale lock %s left by pid %s on %s (started %s), which no longer holds it",
                self.path, previous.get("pid"), previous.get("host"), previous.get("since"),
            )  # fmt: skip
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": datetime.now(UTC).isoformat(timespec="seconds")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        os.ftruncate(self._fd, 0)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None):
        self.release()
