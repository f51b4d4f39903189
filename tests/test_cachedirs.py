"""The world's numba kernels load for any user: with no writable cache folder beside the source or in
$HOME, a private temp folder holds the cache, and a planted one is not trusted."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

import worldsim
from worldsim import cachedirs
from worldsim.cachedirs import IN_USE, STALE_AFTER_S, private_temp_dir, prune_stale

# Every sweep worker (and `swarm sim`, `swarm world`) loads the world's numba kernels, cached on disk.

def test_the_kernels_load_with_no_writable_cache_folder(tmp_path: Path) -> None:
    """Another user of a root-owned install, with no $HOME: numba's in-tree __pycache__ and its user cache are
    both unwritable (made regular files here, which even root cannot write into); without NUMBA_CACHE_DIR
    set for it, @njit(cache=True) failed with "no locator available"."""
    src = tmp_path / "src"
    shutil.copytree(Path(worldsim.__file__).parent, src / "worldsim", ignore=shutil.ignore_patterns("__pycache__"))
    (src / "worldsim" / "__pycache__").write_text("a file: no cache beside the source")
    (tmp_path / "home").write_text("a file: no ~/.cache")
    (tmp_path / "tmp").mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(PYTHONPATH=str(src), HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"))
    code = ("import numpy as np; from worldsim import kernels; "
            "print(kernels.__file__, kernels.cell_of(0.5, 0.5, 1, 1, np.zeros(1, np.int64)))")
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)  # seconds: importing numba and compiling one kernel take a few
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == [str(src / "worldsim" / "kernels.py"), "0"]  # the copy, not the installed tree
    assert list((tmp_path / "tmp" / f"asico-numba-{os.getuid()}").rglob("*.nbi"))  # cached, for the next run


@pytest.mark.parametrize("taken", ["open to all", "a symlink"])
def test_a_temp_cache_folder_someone_else_could_write_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  taken: str) -> None:
    """numba unpickles its cache: a planted <tmp>/asico-numba-<uid> must not be trusted."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    planted = tmp_path / f"asico-numba-{os.getuid()}"
    if taken == "a symlink":
        (tmp_path / "elsewhere").mkdir()
        planted.symlink_to(tmp_path / "elsewhere")
    else:
        planted.mkdir()
        planted.chmod(0o777)
    folder = private_temp_dir("numba")
    assert folder is not None and folder != planted and folder.parent == tmp_path
    assert folder.stat().st_mode & 0o077 == 0
    if planted.is_symlink():
        planted.unlink()
    else:
        planted.rmdir()
    assert private_temp_dir("numba") == planted  # free again: the lasting name is used


def test_an_edit_of_the_portable_math_reaches_the_cached_code_that_calls_it(tmp_path: Path) -> None:
    """numba tells a stale cache by its function's own file only: the bank's compiled loop (swarm/bank_kernels.py)
    kept the old worldsim/portable_math.py it was compiled with, and the embedded engine then disagreed with a
    robot process's plain Python. The cache folder is named for the sources compiled together."""
    src = tmp_path / "src"
    for package in ("worldsim", "swarm"):
        shutil.copytree(Path(worldsim.__file__).parent.parent / package, src / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(src))
    code = ("import numpy as np; from worldsim import kernels; from swarm.bank_kernels import sincos_of\n"
            "s, c = np.empty(1), np.empty(1); sincos_of(np.array([0.3]), s, c)\n"
            "print(kernels.sincos(0.3)[0].hex(), s[0].hex())")

    def run() -> list[str]:
        done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)  # seconds: compiling the kernels anew takes several
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stdout.split()

    direct, through_the_bank = run()
    assert direct == through_the_bank and run() == [direct, through_the_bank]  # the second run: from the cache
    math_file = src / "worldsim" / "portable_math.py"
    math_file.write_text(math_file.read_text().replace("= (-_F[3], _F[5]", "= (-_F[3] * 1.001, _F[5]"))
    edited, edited_through_the_bank = run()
    assert edited != direct and edited_through_the_bank == edited



def test_cache_folders_of_other_versions_unused_for_two_weeks_are_removed(tmp_path: Path) -> None:
    """Each edit of the kernels' sources names a new cache folder; the old ones went unremoved for ever.
    One that a running process holds stays, however long ago that process started."""
    now = 1_000_000_000.0
    current, stale, recent, held = (tmp_path / f"asico-{c * 16}" for c in "abcd")
    other = tmp_path / "not-ours-0123456789abcdef"
    for folder in (current, stale, recent, held, other):
        (folder / "sub").mkdir(parents=True)
        os.utime(folder, (now - STALE_AFTER_S - 60,) * 2)
    os.utime(recent, (now - STALE_AFTER_S + 60,) * 2)  # another version, started from within the two weeks
    hold = ("import fcntl, sys, time\nfh = open(sys.argv[1], 'a')\nfcntl.flock(fh, fcntl.LOCK_SH)\n"
            "print('held', flush=True)\ntime.sleep(60)")  # s: far longer than the prune takes; killed after it
    holder = subprocess.Popen([sys.executable, "-c", hold, str(held / IN_USE)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert prune_stale(current, now=now) == [stale]
    finally:
        holder.kill()
        holder.wait(10)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in (current, recent, held, other))


def test_a_process_using_a_cache_folder_marks_it_started_from_and_holds_it(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Also a child given the folder by its parent (NUMBA_CACHE_DIR set for the same sources): a world
    restarted by its supervisor started from it too."""
    source = tmp_path / "k.py"
    source.write_text("x = 1")
    folder = tmp_path / f"{cachedirs.TAG_PREFIX}{cachedirs.sources_tag([source])}"
    folder.mkdir()
    os.utime(folder, (1.0, 1.0))
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(folder))
    monkeypatch.setattr(cachedirs, "_held", [])
    assert cachedirs.prepare_numba_cache(tmp_path, [source])
    assert folder.stat().st_mtime > 1.0 and len(cachedirs._held) == 1
    fd = os.open(folder / cachedirs.IN_USE, os.O_RDWR)
    try:  # flock locks are per open file: another open of it cannot take it whole while this process holds it
        with pytest.raises(BlockingIOError):
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)
        for held in cachedirs._held:
            os.close(held)
