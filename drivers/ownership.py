"""One host per device: an exclusive claim on what is physically shared, held until released or death.

A device with a node (a serial port, a USB device's /dev/bus/usb node) is claimed on the node
itself: an advisory `flock` on it, which every process that can open the device can take, the
systemd service and a lab user alike, and which the kernel drops when its holder dies (SIGKILL,
power loss).  Before claiming, the processes this user may inspect that hold the node open are
looked up (/proc/*/fd), so a terminal program left on the port (minicom, screen), which takes no
lock, is refused too.  A device without a node (a camera known by its serial number, a pyserial
URL) is claimed by a lock file named after it in `lock_dir` (/run/lock/aoctl: world-writable
with the sticky bit, like /run/lock itself).

What cannot be refused: a process of another user, or root, that opened the node first without
a lock (its /proc entries are not readable to us); the serial transport adds an exclusive open
(TIOCEXCL) once it holds the port, so later opens by anyone but root fail.  docs/devices.md,
"One host per device".
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import stat
import tempfile
from pathlib import Path

from .errors import DeviceError

DEFAULT_LOCK_DIR = "/run/lock/aoctl"


def _default_lock_dir() -> Path:
    base = Path(DEFAULT_LOCK_DIR)
    if base.is_dir() or os.access(base.parent, os.W_OK):
        return base
    return Path(tempfile.gettempdir()) / "aoctl-locks"  # a machine without /run/lock (not a systemd host)


class DeviceBusy(DeviceError):
    """Another process holds the device."""


def _describe(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        cmd = ""
    return f"pid {pid}" + (f": {cmd[:80]}" if cmd else "")


def holders(node: str | os.PathLike) -> list[int]:
    """Pids of the other processes (those this user may inspect) that hold `node` open."""
    try:
        rdev = os.stat(node).st_rdev
    except OSError:
        return []
    me, out = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:  # gone, or another user's
            continue
        for fd in fds:
            try:
                st = os.stat(fd)
            except OSError:
                continue
            if stat.S_ISCHR(st.st_mode) and st.st_rdev == rdev:
                out.append(int(entry.name))
                break
    return out


class DeviceClaim:
    """This process's exclusive claim on one device; `release()` (or death) gives it back."""

    def __init__(self, fd: int, what: str) -> None:
        self._fd: int | None = fd
        self.what = what

    @classmethod
    def on_node(cls, node: str | os.PathLike, what: str) -> DeviceClaim:
        """Claim a device node (symlinks such as /dev/serial/by-id/... resolved); DeviceBusy if held."""
        path = os.path.realpath(node)
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as e:
            raise DeviceError(f"{what}: cannot open {path}: {e.strerror}") from None
        return cls._locked(fd, what, path)

    @classmethod
    def by_name(cls, key: str, what: str, lock_dir: str | os.PathLike | None = None) -> DeviceClaim:
        """Claim a device that has no node, by a name of its own (a camera's serial number, a URL), in
        `lock_dir` (default /run/lock/aoctl; where /run/lock cannot be written, the temporary folder's)."""
        directory = Path(lock_dir) if lock_dir is not None else _default_lock_dir()
        try:
            if not directory.is_dir():
                directory.mkdir(parents=True, exist_ok=True)
                with contextlib.suppress(OSError):  # shared by the service and lab users, like /run/lock
                    directory.chmod(0o1777)
            path = directory / (re.sub(r"[^A-Za-z0-9_.-]+", "_", key).strip("_") + ".lock")
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
                with contextlib.suppress(OSError):
                    os.fchmod(fd, 0o666)  # whoever made it, the other user must be able to lock it too
            except PermissionError:  # made by another user without write for us: a read-only fd locks as well
                fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as e:
            raise DeviceError(f"{what}: cannot make its lock in {directory}: {e.strerror}") from None
        return cls._locked(fd, what, None)

    @classmethod
    def _locked(cls, fd: int, what: str, node: str | None) -> DeviceClaim:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            others = holders(node) if node else []
            who = f" ({', '.join(map(_describe, others))})" if others else ""
            raise DeviceBusy(
                f"{what} is held by another process{who}: stop it, or send it commands "
                "(aoctl calibrate --daemon, aoctl status)"
            ) from None
        others = holders(node) if node else []
        if others:
            os.close(fd)
            raise DeviceBusy(
                f"{what} is open in another process ({', '.join(map(_describe, others))}), which took no lock: "
                "close it first"
            )
        return cls(fd, what)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __del__(self) -> None:  # a transport dropped without close() (never opened) gives its claim back
        self.release()

    def __enter__(self) -> DeviceClaim:
        return self

    def __exit__(self, *exc) -> None:
        self.release()
