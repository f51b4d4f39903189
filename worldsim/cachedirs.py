"""Writable folders for compiled and cached things. numba's `@njit(cache=True)` fails outright ("no
locator available") when neither the package's __pycache__ nor the user's cache folder is writable: a
non-root install run by another user, or a service with no writable $HOME. Then NUMBA_CACHE_DIR must
point at a private folder in the temp dir before numba reads its settings (at its import)."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path


def writable(folder: Path) -> bool:
    """As numba tests a cache folder: create it if need be, then a temporary file in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError:
        return False
    return True


def _private(folder: Path) -> bool:
    """Ours alone: numba unpickles what it finds there, so a folder another user made or can write won't do."""
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022


def private_temp_dir(name: str) -> Path | None:
    """<tmp>/asico-<name>-<uid>, kept across runs; a fresh folder if that name is taken by someone else;
    None when there is no writable temp dir at all."""
    try:
        folder = Path(tempfile.gettempdir()) / f"asico-{name}-{os.getuid()}"
        if _private(folder) and writable(folder):
            return folder
        return Path(tempfile.mkdtemp(prefix=f"asico-{name}-{os.getuid()}-"))
    except OSError:  # gettempdir's "no usable temporary directory" is a FileNotFoundError
        return None


def _user_cache(app: str) -> Path:
    """A user-wide cache folder as numba's appdirs finds it on Linux: $XDG_CACHE_HOME or ~/.cache."""
    return Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / app


def sources_tag(sources: Sequence[Path]) -> str:
    """A name for the contents of `sources`: 16 hex digits of their SHA-256."""
    digest = hashlib.sha256()
    for source in sources:
        digest.update(source.read_bytes())
    return digest.hexdigest()[:16]


def prepare_numba_cache(package_dir: Path, sources: Sequence[Path] = ()) -> bool:
    """Whether numba can cache the kernels of `package_dir`, in a folder named for the contents of
    `sources`, set as NUMBA_CACHE_DIR: under the one the user set, else the package's __pycache__, else
    the user's cache, else a private temp folder. False (compile every run) only when none can be written.

    numba tells a stale cache by the time stamp of the cached function's own source file only, so a
    compiled function that calls one of another file kept that file's old code: an edit of
    worldsim/portable_math.py left the embedded engine's compiled controller as it was, and the two
    engines then disagreed. A folder per content of the files compiled together avoids that."""
    tag = f"asico-{sources_tag(sources)}"
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given and Path(given).name == tag:  # set so by this process's parent: the same sources
        return True
    bases = [Path(given)] if given else [package_dir / "__pycache__", _user_cache("numba")]
    for base in bases:
        if writable(base / tag):
            return _use_cache(base / tag)
    folder = private_temp_dir("numba")
    if folder is None or not (_private(folder / tag) and writable(folder / tag)):
        return False
    return _use_cache(folder / tag)


STALE_AFTER_S = 14 * 24 * 3600  # a cache folder no process of any version used for two weeks: a version gone
_TAG = re.compile(r"asico-[0-9a-f]{16}")


def prune_stale(folder: Path, now: float | None = None) -> list[Path]:
    """Mark `folder` as used now and remove its siblings of other versions unused for STALE_AFTER_S: each
    edit of the kernels' sources leaves a folder of a few MB behind. A sibling still in use by another
    version (a host not yet upgraded sharing the user's cache) is touched at each of its starts, so it stays."""
    now = time.time() if now is None else now
    removed = []
    try:
        os.utime(folder, (now, now))
        siblings = list(folder.parent.iterdir())
    except OSError:
        return removed
    for sibling in siblings:
        if sibling == folder or not _TAG.fullmatch(sibling.name):
            continue
        try:
            st = os.lstat(sibling)
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and now - st.st_mtime > STALE_AFTER_S:
                shutil.rmtree(sibling)
                removed.append(sibling)
        except OSError:  # another process pruned it first, or it is not ours to remove
            continue
    return removed


def _use_cache(folder: Path) -> bool:
    prune_stale(folder)
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba imported already: it read the environment then
        config.CACHE_DIR = str(folder)
    return True
