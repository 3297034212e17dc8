"""Small file helpers shared by every layer: atomic writes, .npz and image reading with one-line errors."""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .errors import InputError


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Write through `write(file)` into a temporary file beside `path`, fsync, then rename over it.

    A crash at any moment leaves either the old file or the new one, never a torn one.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # what open() would have made, not mkstemp's 0600
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def read_npz(path: str | os.PathLike, what: str = "an .npz file") -> dict[str, np.ndarray]:
    """Every array of a numpy .npz archive, never unpickling; a file that is not one is a one-line InputError
    that says what it is instead (a .npy array, or not a numpy file at all), not numpy's pickle advice."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        with p.open("rb") as f:
            head = f.read(6)
    except OSError as e:
        raise InputError(f"{p}: cannot read it ({e.strerror})") from None
    if head.startswith(b"\x93NUMPY"):
        raise InputError(f"{p}: a single .npy array, not {what} (numpy.savez writes an .npz archive of named arrays)")
    if not head.startswith(b"PK"):
        kind = "empty" if not head else "not a zip archive"
        raise InputError(f"{p}: not {what} ({kind}; an .npz is the zip archive numpy.savez writes)")
    try:  # numpy opens a path itself and leaves it open when the archive is broken: open it here
        with p.open("rb") as f, np.load(f, allow_pickle=False) as z:
            return {key: z[key] for key in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise InputError(f"{p}: not a readable .npz archive ({type(e).__name__}: {str(e).splitlines()[0]})") from None


IMAGE_SUFFIXES = (".tif", ".tiff", ".png")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """One single-channel TIFF or PNG frame (8 or 16 bit, or float TIFF) as an array."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{p}: unsupported image type {suffix!r} (use TIFF or PNG)")
    try:
        if suffix == ".png":
            import cv2

            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError("OpenCV could not decode it")
        else:
            import tifffile

            img = tifffile.imread(p)
    except Exception as e:  # any decoder failure is a bad file
        raise InputError(f"{p}: unreadable image ({e})") from None
    img = np.squeeze(img)
    if img.ndim != 2:
        raise InputError(f"{p}: expected a single-channel image, got shape {img.shape}")
    return img
