"""One process per resource that is a file (the daemon's state directory): an exclusive, advisory
file lock that dies with its holder.  Devices are claimed one by one (drivers/ownership.py)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from .core.errors import InputError


class FileLock:
    """`with FileLock(path, holds):` or InputError naming the process that holds it."""

    def __init__(self, path: str | os.PathLike, holds: str) -> None:
        self.path = Path(path)
        self.holds = holds
        self._fd: int | None = None

    def acquire(self) -> FileLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise InputError(
                f"another aoctl process (pid {holder}) {self.holds} (lock {self.path}); "
                "stop it, or send it commands (aoctl status)"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FileLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
