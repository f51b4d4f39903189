"""A full disk, for real: a tiny tmpfs as the output folder (root only; skipped elsewhere). The run
cannot finish, but it must say why in one line, leave no half-written temporary file, and, for a
distributed run, no process behind."""

import contextlib
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from procs import swarm_cmd

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")


@contextlib.contextmanager
def tiny_disk(where: Path, size: str) -> Iterator[Path]:
    where.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _temporaries(folder: Path) -> list[str]:
    return [p.name for p in folder.rglob("*") if p.name.endswith(".tmp")]


def test_sim_on_a_full_disk_says_so_in_one_line(tmp_path: Path) -> None:
    with tiny_disk(tmp_path / "tiny", "64k") as disk:  # 64 KiB: less than one run's pictures
        r = subprocess.run(swarm_cmd("sim", "--steps", "3000", "--out", str(disk / "sim"), "--quiet"),
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("swarm: error: ") and "the disk is full" in r.stderr
        assert _temporaries(disk) == []


@pytest.mark.slow
def test_run_on_a_full_disk_stops_every_process_and_says_so(tmp_path: Path) -> None:
    # 420 KiB: the run's first files fit, and its first world checkpoint (tick 100) fills the disk
    with tiny_disk(tmp_path / "tiny", "420k") as disk:
        out = disk / "run"
        r = subprocess.run(swarm_cmd("run", "--robots", "5", "--steps", "3000", "--out", str(out), "--quiet"),
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert "No space left on device" in r.stderr and _temporaries(disk) == []
        left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
        assert [pid for pid in left if int(pid) != os.getpid()] == []
