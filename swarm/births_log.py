"""A robot's lineage beside its saves: a chain of records, appended once and never rewritten.

A robot's brain state (swarm.brain.Brains.state) holds every birth of its run, and a robot saves it
every 50 ticks, at every birth and at every world checkpoint: after a day at 20 Hz each save would
be about 110 KB, some 65 KB/s to a robot's flash, and more every day. Here each birth is a line
appended once, and a save keeps only its chain's head (how many births, and the hash of the last),
the same few bytes however long the run.

Each line holds its index, its hash and its predecessor's hash, so a save's lineage is found by
walking back from its head, and a line that does not hash to what it says is not taken. Nothing is
overwritten: a robot that returns to an older state (its world replays from a checkpoint) chains its
next births from that state's head, and every save, older or newer, still finds its own. A line cut
short by a crash is the file's last and no save names it (a save comes after the append's
fdatasync); it is cut off before the next append.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from swarm.brain import Birth, births_of
from swarm.persist import StateError, fsync_folder

BIRTHS_LOG = "births.log"  # in a robot's state folder
LINEAGE_KEY = "lineage"  # a save's mark of its births in the log: {"count": n, "head": hash of the last}


def _hash(previous: str, birth: list[Any]) -> str:
    return hashlib.blake2b(f"{previous}{json.dumps(birth)}".encode(), digest_size=8).hexdigest()


class BirthsLog:
    """`births.log` of a robot's state folder, and the chain this process writes on (count and head)."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / BIRTHS_LOG
        self.count, self.head = 0, ""  # births already in the log, and the last one's hash ("": none)
        self._fd: int | None = None
        self._size = 0

    def mark(self, births: list[Birth]) -> np.ndarray:
        """Append the births beyond those already chained, durable once this returns; what a save keeps."""
        if len(births) > self.count:
            lines, head = [], self.head
            for i, b in enumerate(births[self.count:], start=self.count):
                birth = [b.tick, b.robot, b.generation, *b.parents]
                h = _hash(head, birth)
                lines.append(json.dumps({"i": i, "h": h, "p": head, "b": birth}) + "\n")
                head = h
            self._append("".join(lines).encode())
            self.count, self.head = len(births), head
        return np.array(json.dumps({"count": self.count, "head": self.head}))

    def read(self, state: dict[str, np.ndarray]) -> tuple[list[Birth], dict[str, Any]] | None:
        """The births a save names and its mark, for `take_up` once the save has loaded; None for a save
        of an earlier version, which holds its births itself. StateError when the log lacks one."""
        if LINEAGE_KEY not in state:
            return None
        try:
            mark = json.loads(str(state[LINEAGE_KEY]))
            count, head = int(mark["count"]), str(mark["head"])
        except (KeyError, ValueError, TypeError):
            raise StateError(f"its save's lineage mark {str(state[LINEAGE_KEY])[:80]!r} is not one") from None
        records = self._records()
        chain, h = [], head
        while len(chain) < count:
            record = records.get(h)
            if record is None or record["i"] != count - 1 - len(chain):
                raise StateError(f"{self.path} lacks birth {count - len(chain)} of the {count} its save names")
            chain.append(record["b"])
            h = record["p"]
        if h != "":
            raise StateError(f"{self.path}: the chain of the {count} births its save names does not start at the first")
        births = [Birth(int(b[0]), int(b[1]), int(b[2]), (str(b[3]), str(b[4]))) for b in reversed(chain)]
        return births, {"count": count, "head": head}

    def take_up(self, mark: dict[str, Any] | None) -> None:
        """Chain the next births after a loaded save's (None: a save of an earlier version, whose births
        go into the log whole at the next save)."""
        self.count, self.head = (mark["count"], mark["head"]) if mark is not None else (0, "")

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def _records(self) -> dict[str, dict[str, Any]]:
        """hash -> record, of every whole line that hashes to what it says."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise StateError(f"{self.path} cannot be read ({exc.strerror or exc})") from None
        records = {}
        for line in raw.split(b"\n")[:-1]:  # the last piece is empty, or a line cut short
            try:
                record = json.loads(line)
                if isinstance(record, dict) and _hash(record["p"], record["b"]) == record["h"] \
                        and isinstance(record["i"], int) and len(record["b"]) == 5:
                    records[record["h"]] = record
            except (ValueError, KeyError, TypeError):
                continue  # damaged: a save whose chain needs it says so
        return records

    def _append(self, data: bytes) -> None:
        if self._fd is None:
            created = not self.path.exists()
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            raw = os.pread(self._fd, os.fstat(self._fd).st_size, 0)
            self._size = raw.rfind(b"\n") + 1  # a line cut short by a crash goes
            os.ftruncate(self._fd, self._size)
            if created:
                fsync_folder(self.path.parent)
        view, written = memoryview(data), 0
        try:
            while written < len(data):  # a full disk writes part of it and says how much
                n = os.pwrite(self._fd, view[written:], self._size + written)
                if n <= 0:
                    raise OSError(errno.ENOSPC, f"{self.path}: no room for {len(data)} bytes of births")
                written += n
            os.fdatasync(self._fd)
        except OSError:
            os.ftruncate(self._fd, self._size)  # no part of a failed append stays to mix with the next
            raise
        self._size += len(data)


def births_count(state: dict[str, np.ndarray]) -> int:
    """How many births a robot's save holds or names, without the log."""
    if LINEAGE_KEY in state:
        return int(json.loads(str(state[LINEAGE_KEY]))["count"])
    return len(births_of(state, json.loads(str(state["meta"]))))
