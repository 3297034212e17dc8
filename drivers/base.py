"""What every device shares: open/close as a context manager and a status report."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from .errors import NotOpen


class Device(ABC):
    """A device that must be opened before use and is closed exactly once."""

    def __init__(self) -> None:
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        if not self._open:
            self._do_open()
            self._open = True

    def close(self) -> None:
        if self._open:
            try:
                self._do_close()
            finally:
                self._open = False

    def _check_open(self) -> None:
        if not self._open:
            raise NotOpen(f"{type(self).__name__} is not open")

    @abstractmethod
    def _do_open(self) -> None: ...

    @abstractmethod
    def _do_close(self) -> None: ...

    @abstractmethod
    def status(self) -> dict[str, Any]:
        """A JSON-serialisable report of the device's state."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
