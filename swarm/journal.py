"""An append-only file of checksummed records, for what grows with a run and would otherwise be
rewritten whole at every checkpoint (the world's dirt trace and metrics rows).

A checkpoint appends only what is new since the one before, `fdatasync`s it, then records the
journal's length in the checkpoint itself. Resuming reads the records up to that length; the next
append overwrites whatever follows (appended for a checkpoint that was never written). So a
checkpoint costs the same at tick 10 million as at tick 100: as one file, a world checkpoint at 1.5
million ticks was 30 MB and 0.2 s of the tick loop's time, once a second.
"""

from __future__ import annotations

import errno
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from swarm.persist import StateError, fsync_folder


class JournalDamaged(StateError):
    """A journal that does not hold what its checkpoint counts (said in words that start with its path)."""


HEADER = struct.Struct("<II")  # body length, CRC-32 of the body
WORLD_JOURNAL = "world_journal.bin"  # the trace and rows a world checkpoint counts (not a result: a resume needs it)


class Journal:
    """Records appended to `path`; `length` is the byte length a checkpoint should record."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.length = 0  # what a resume took up (0: a fresh run, which starts the file over)
        self._fd: int | None = None

    def append(self, body: bytes) -> int:
        """Append one record, durable once this returns; returns the journal's new length."""
        fd = self._open()
        record = HEADER.pack(len(body), zlib.crc32(body)) + body
        view, written = memoryview(record), 0
        while written < len(record):  # a full disk writes part of a record and says how much
            n = os.pwrite(fd, view[written:], self.length + written)
            if n <= 0:
                raise OSError(errno.ENOSPC, f"{self.path}: no room for a {len(record)}-byte record")
            written += n
        os.fdatasync(fd)
        self.length += len(record)  # only now: a record cut short is overwritten by the next one
        return self.length

    def read(self, length: int) -> list[bytes]:
        """The records in the first `length` bytes, which must be whole and intact; later appends go
        after them (anything beyond is cut off then)."""
        try:
            with open(self.path, "rb") as fh:
                raw = fh.read(length)
        except FileNotFoundError:
            raise JournalDamaged(f"{self.path} is missing (its checkpoint counts {length} bytes of it)") from None
        except OSError as exc:
            raise JournalDamaged(f"{self.path} cannot be read ({exc.strerror or exc})") from None
        if len(raw) < length:
            raise JournalDamaged(f"{self.path} holds {len(raw)} bytes, its checkpoint counts {length}")
        records, at = [], 0
        while at < length:
            if length - at < HEADER.size:
                raise JournalDamaged(f"{self.path} ends inside a record's header at byte {at}")
            size, crc = HEADER.unpack_from(raw, at)
            body = raw[at + HEADER.size : at + HEADER.size + size]
            if at + HEADER.size + size > length or zlib.crc32(body) != crc:
                raise JournalDamaged(f"{self.path} has a damaged record at byte {at}")
            records.append(bytes(body))
            at += HEADER.size + size
        self.close()
        self.length = length
        return records

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def _open(self) -> int:
        if self._fd is None:
            created = not self.path.exists()
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            os.ftruncate(self._fd, self.length)  # a fresh run's, or the records no checkpoint counts
            if created:
                fsync_folder(self.path.parent)
        return self._fd


# ----------------------------------------------------------------- the world's records
# A world checkpoint holds these three counts of its journal (the recorder's trace and rows)
MARK_KEYS = ("rec.journal_bytes", "rec.journal_ticks", "rec.journal_rows")


def append_world_record(journal: Journal, trace: np.ndarray, rows: list[dict[str, Any]], default: Any) -> int:
    """One record of the dirt trace's new ticks and the new metrics rows; returns the journal's length."""
    body = msgpack.packb({"trace": np.ascontiguousarray(trace, dtype=np.float64).tobytes(), "rows": rows},
                         default=default, use_bin_type=True)
    return journal.append(body)


def read_world_records(journal: Journal, mark: dict[str, np.ndarray]) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The trace and rows a checkpoint's mark counts; JournalDamaged when the journal does not hold
    exactly them, whole and intact."""
    length, ticks, count = (int(mark[k]) for k in MARK_KEYS)
    parts, rows = [], []
    for at, body in enumerate(journal.read(length)):
        try:
            record = msgpack.unpackb(body, raw=False)
            parts.append(np.frombuffer(record["trace"], dtype=np.float64))
            rows += record["rows"]
        except Exception as exc:  # noqa: BLE001 - a record that passed its CRC but is not of this format
            why = str(exc) or type(exc).__name__  # some of msgpack's errors have no text
            raise JournalDamaged(f"{journal.path} has a record that does not decode (record {at + 1}: {why})") from None
    trace = np.concatenate(parts) if parts else np.zeros(0)
    if trace.size != ticks or len(rows) != count:
        raise JournalDamaged(f"{journal.path} holds {trace.size} ticks and {len(rows)} rows, its checkpoint counts "
                         f"{ticks} and {count}")
    return trace, rows
