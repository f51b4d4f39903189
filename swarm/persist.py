"""Crash-safe files: written to a temporary file, fsynced, renamed over the old one, and the folder
fsynced, so a reader (or a restarted process) finds either the old version or the new, never a torn
one. Used for robot brain states and world checkpoints."""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np


class StateError(ValueError):
    """A state file that cannot be read back (missing, torn or of another format)."""


def write_atomic(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """`write` fills a temporary file (per process: parts of a run may share a folder), which then
    replaces `path`; the file and its folder are fsynced."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """The .npz is built in memory and written in one go: into a file, zipfile's seeks and small
    writes cost a robot more CPU a save than the fsyncs do."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    data = buffer.getbuffer()
    write_atomic(path, lambda fh: fh.write(data))


def load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(Path(path), allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise StateError(f"{path} does not exist") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise StateError(f"{path} is not a readable state file: {exc}") from None
