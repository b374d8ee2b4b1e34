"""One writer per store: an exclusive lock held by a live process, beside the store."""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import stat
import threading
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType

from featcache.errors import LockHeldError, StoreError
from featcache.store.layout import lock_path

__all__ = ["StoreLock", "lock_path", "require_lock"]


log = logging.getLogger("featcache")


class StoreLock:
    """``flock`` on ``STORE.lock``: the kernel releases it when its process dies, however it dies.

    The file also names its holder (pid, host, start time), for the message a second writer gets and for the log
    line of one that takes over a lock file left by a dead one. The file is never removed, so two processes can never
    lock two different files of the same name.

    Re-entrant within a thread (``featcache run`` holds it while it calls ``extract``, which takes it too): a second
    ``flock`` on a new descriptor of the same file would otherwise refuse its own holder. Another thread of the same
    process is refused as another process is. A store is one store whatever path names it: the lock is that of the
    store's real path (symlinks resolved).
    """

    _held: dict[Path, list] = {}  # lock file → [descriptor, depth, took_over, holding thread], in this process

    def __init__(self, store: str | Path) -> None:
        self.path = lock_path(Path(store).resolve())
        self.took_over: dict | None = None
        self._entered = False

    @classmethod
    def held(cls, store: str | Path) -> bool:
        """True where this thread holds the lock of ``store``."""
        entry = cls._held.get(lock_path(Path(store).resolve()))
        return entry is not None and entry[3] == threading.get_ident()

    @staticmethod
    def _holder(fd: int) -> dict:
        try:
            return json.loads(os.pread(fd, 4096, 0) or b"{}")
        except (OSError, ValueError):
            return {}

    def _open(self) -> int:
        """The lock file's descriptor, only where it is a regular file of one name: the lock truncates and writes it,
        so a symbolic link, a hard link or a device planted under its name would make it destroy another file."""
        store = self.path.with_suffix("")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise StoreError(f"refusing the lock {self.path} of store {store}: it is a symbolic link, not a lock "
                                 "file (remove it)") from None  # fmt: skip
            raise StoreError(f"store {store} is not writable: cannot open its lock {self.path}: {err.strerror}") from err
        found = os.fstat(fd)
        if not stat.S_ISREG(found.st_mode) or found.st_nlink != 1:
            os.close(fd)
            what = "a hard link to another file" if stat.S_ISREG(found.st_mode) else "not a regular file"
            raise StoreError(f"refusing the lock {self.path} of store {store}: it is {what}, not a lock file (remove it)")
        return fd

    def acquire(self) -> StoreLock:
        if self._entered:
            raise StoreError(f"lock {self.path} is already acquired by this StoreLock")
        if self.path in self._held:
            entry = self._held[self.path]
            if entry[3] != threading.get_ident():
                raise LockHeldError(f"store {self.path.with_suffix('')} is being written by another thread of this "
                                    f"process (lock {self.path})")  # fmt: skip
            entry[1] += 1
            self.took_over, self._entered = entry[2], True
            return self
        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = self._holder(fd)
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise StoreError(f"cannot lock {self.path}: {err.strerror}") from err
            raise LockHeldError(
                f"store {self.path.with_suffix('')} is being written by another process: pid {holder.get('pid', '?')} "
                f"on {holder.get('host', '?')} since {holder.get('since', '?')} (lock {self.path})"
            ) from None
        previous = self._holder(fd)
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
        self._held[self.path] = [fd, 1, self.took_over, threading.get_ident()]
        self._entered = True
        return self

    def release(self) -> None:
        if not self._entered:
            return
        self._entered = False
        entry = self._held[self.path]
        entry[1] -= 1
        if entry[1]:
            return
        del self._held[self.path]
        os.ftruncate(entry[0], 0)
        fcntl.flock(entry[0], fcntl.LOCK_UN)
        os.close(entry[0])

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None):
        self.release()


def require_lock(store: str | Path) -> None:
    """Refuse a change to ``store`` by a thread that does not hold its lock."""
    if not StoreLock.held(store):
        raise StoreError(f"store {store}: writers must hold its lock ({lock_path(Path(store))}); take it with "
                         "StoreLock")  # fmt: skip
