"""What a `swarm chaos` run reads back from its swarm's files to judge it (swarm.chaos gathers the facts,
swarm.chaos_verdicts judges them): the genomes its killed robots resumed with, the lineage the run handed
over, the world's checkpoint."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from swarm.births_log import BirthsLog
from swarm.persist import StateError
from swarm.world_files import CHECKPOINT


def genome_sha(genome: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(genome, dtype="<f8").tobytes()).hexdigest()


def world_checkpoint_tick(out: Path) -> int | None:
    """The tick of the world checkpoint in `out` (None: none, or unreadable): a killed world resumes from it."""
    try:
        with np.load(out / CHECKPOINT) as state:  # one small array of it
            return int(state["world.scalars"][0])
    except (OSError, EOFError, zipfile.BadZipFile, KeyError, ValueError, TypeError, IndexError):
        return None


def last_birth(folder: Path, state: dict[str, np.ndarray]) -> list[int] | None:
    """[tick, generation] of the last birth a robot's save names, from its births.log (None: no birth, a save
    of a version that kept its births itself, or a log that lacks it): the run's lineage must still hold it."""
    log = BirthsLog(folder)
    try:
        found = log.read(state, [])
    except StateError:
        return None
    finally:
        log.close()
    if not found or not found[0]:
        return None
    return [int(found[0][-1].tick), int(found[0][-1].generation)]


def genome_checks(out: Path, kills: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The k-th kill of a robot against the k-th time it resumed (status.jsonl rows marked resumed)."""
    checks = []
    for rid in sorted({k["target"] for k in kills}):
        resumed = [r for r in read_jsonl(out / "robots" / rid / "status.jsonl") if r.get("resumed")]
        mine = [k for k in kills if k["target"] == rid and k["saved"]]
        for n, k in enumerate(mine):
            row = resumed[n] if n < len(resumed) else None
            got = genome_sha(np.array(row["genome"])) if row else None
            checks.append({"robot": rid, "kill_t": k["t"], "saved": k["saved"]["genome_sha256"], "resumed": got,
                           "same": got == k["saved"]["genome_sha256"]})
    return checks


def read_lineage(out: Path) -> dict[int, list[tuple[int, int, str]]]:
    """The run's lineage.csv (what its merge hands over), by robot index: (tick, generation, mother) of each birth
    in order; a row that does not read is left out, so its robot's generations skip one: a break the check sees."""
    try:
        text = (out / "lineage.csv").read_text(errors="replace")  # damaged bytes: their row is left out
    except OSError:
        return {}
    births: dict[int, list[tuple[int, int, str]]] = {}
    for row in csv.DictReader(io.StringIO(text)):
        try:
            index, birth = int(row["robot"]), (int(row["tick"]), int(row["generation"]), str(row["parent_a"]))
        except (KeyError, TypeError, ValueError):
            continue
        births.setdefault(index, []).append(birth)
    return births


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        lines = path.read_text(errors="replace").splitlines()  # damaged bytes: their lines are left out
    except OSError:
        return []
    rows = []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):  # a line that is JSON but no row (a number left by damage) is left out too
            rows.append(row)
    return rows
