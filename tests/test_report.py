"""`swarm report`: a damaged folder is one line naming the bad file (exit 2); a sweep folder gets its
sweep plot and each seed's plots redrawn."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarm.cli import main
from swarm.params import BrainParams
from swarm.report import draw_report
from swarm.sweep import sweep
from worldsim.scenario import Scenario, load_scenario

STEPS = 120  # enough for a metrics row or two (one a 100 ticks), short enough to take a fraction of a second


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real, finished two-seed sweep (run in this process), copied by each test that changes it."""
    out = tmp_path_factory.mktemp("made") / "sweep"
    sweep(load_scenario("clean"), BrainParams(), [1, 2], STEPS, out, jobs=1)
    return out


@pytest.fixture
def sweep_copy(sweep_dir: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(sweep_dir, tmp_path / "sweep"))


@pytest.fixture
def run_dir(sweep_copy: Path) -> Path:
    return sweep_copy / "seed-1"


def _report_error(folder: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """`swarm report folder` must fail with status 2 and a single line."""
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_run_folder_is_redrawn(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (run_dir / "dirt.png").unlink()
    assert main(["report", str(run_dir)]) == 0
    assert (run_dir / "dirt.png").stat().st_size > 0
    assert str(run_dir / "arena_end.png") in capsys.readouterr().out


def test_no_metrics_names_the_missing_file(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (run_dir / "metrics.csv").unlink()
    assert "metrics.csv is missing" in _report_error(run_dir, capsys)


@pytest.mark.parametrize("damage", ["objects", "truncated", "empty", "text", "2-D"])
def test_a_corrupt_trace_names_the_file(run_dir: Path, capsys: pytest.CaptureFixture[str], damage: str) -> None:
    trace = run_dir / "trace.npy"
    if damage == "objects":
        np.save(trace, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif damage == "truncated":
        trace.write_bytes(trace.read_bytes()[:100])
    elif damage == "2-D":
        np.save(trace, np.zeros((3, 3)))
    else:
        trace.write_text("" if damage == "empty" else "not an array\n")
    assert f"{trace} is damaged" in _report_error(run_dir, capsys)


@pytest.mark.parametrize("name, content", [("arena_end.npz", b"junk"), ("metrics.csv", b"tick,dirt\nfoo,1\n"),
                                           ("summary.json", b"{")])
def test_other_damaged_files_are_named(run_dir: Path, capsys: pytest.CaptureFixture[str], name: str,
                                       content: bytes) -> None:
    (run_dir / name).write_bytes(content)
    assert f"{run_dir / name} is damaged" in _report_error(run_dir, capsys)


def test_an_empty_folder_says_what_to_give(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "holds no finished run" in _report_error(tmp_path, capsys)


def test_a_sweep_folder_redraws_its_plot_and_each_seed(sweep_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for png in [sweep_copy / "sweep_dirt.png", *sweep_copy.glob("seed-*/*.png")]:
        png.unlink()
    assert main(["report", str(sweep_copy)]) == 0
    printed = capsys.readouterr().out.split()
    expected = [sweep_copy / "sweep_dirt.png"] + [sweep_copy / f"seed-{s}" / f for s in (1, 2)
                                                  for f in ("dirt.png", "arena_start.png", "arena_end.png")]
    assert printed == [str(p) for p in expected]
    assert all(p.stat().st_size > 0 for p in expected)
    assert draw_report(sweep_copy, seeds=False) == [sweep_copy / "sweep_dirt.png"]


def test_a_stopped_sweep_leaves_out_its_unfinished_seed(sweep_copy: Path) -> None:
    """A stopped sweep has no sweep.json or sweep.csv yet, and its last seed folder no trace.npy."""
    for name in ("sweep.json", "sweep.csv", "seed-2/trace.npy"):
        (sweep_copy / name).unlink()
    paths = draw_report(sweep_copy)
    assert paths[0] == sweep_copy / "sweep_dirt.png"
    assert {p.parent.name for p in paths[1:]} == {"seed-1"}


def test_a_damaged_seed_of_a_sweep_is_named(sweep_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (sweep_copy / "seed-2" / "trace.npy").write_text("junk")
    assert f"{sweep_copy / 'seed-2' / 'trace.npy'} is damaged" in _report_error(sweep_copy, capsys)


def test_a_sweep_without_finished_seeds_says_so(sweep_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for trace in sweep_copy.glob("seed-*/trace.npy"):
        trace.unlink()
    assert "none of its seed-*/ folders holds a finished run" in _report_error(sweep_copy, capsys)


def test_matplotlib_without_a_writable_home_is_quiet(tmp_path: Path) -> None:
    """Another user of the install, no $HOME: matplotlib used to warn on every plot and make a new temp folder."""
    (tmp_path / "home").write_text("a file: no ~/.config")
    (tmp_path / "tmp").mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_CACHE_HOME")}
    env.update(HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"))
    code = "import os; from swarm.report import _plt; _plt(); print(os.environ['MPLCONFIGDIR'])"
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)  # seconds: a first matplotlib import builds its font list
    assert done.returncode == 0 and not done.stderr, done.stderr[-3000:]
    assert done.stdout.strip() == str(tmp_path / "tmp" / f"asico-matplotlib-{os.getuid()}")


def test_a_two_zone_arena_without_its_robots_tools_is_drawn(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A distributed world writes its arena pictures' data with no species and no tools (it reads no genome);
    the merge fills them in only once every robot's folder is there. Robots elsewhere, or a robot of
    another codebase that writes no folder, left the tools empty, and the report failed to broadcast them."""
    for which in ("start", "end"):
        path = run_dir / f"arena_{which}.npz"
        snap = dict(np.load(path))
        snap.update(two_task=np.array(True), tool=np.zeros(0, dtype=np.int64), species=np.zeros(0, dtype=np.int64))
        np.savez_compressed(path, **snap)
        (run_dir / f"arena_{which}.png").unlink()
    assert main(["report", str(run_dir)]) == 0, capsys.readouterr().err
    assert (run_dir / "arena_start.png").exists() and (run_dir / "arena_end.png").exists()


def test_a_picture_stopped_mid_write_leaves_no_truncated_png(tmp_path: Path, clean: Scenario,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """A Ctrl-C while swarm run drew its pictures (seen: `swarm run --router` stopped 3.5 s in left an
    arena_start.png cut short, no IEND) left a PNG no viewer opens. The one drawn before stays whole now."""
    import io

    from matplotlib.figure import Figure

    from swarm.engine import simulate

    out = tmp_path / "run"
    simulate(clean.with_overrides(robots=3), BrainParams(), 1, 30, out=out, log_every=10)
    draw_report(out)
    before = (out / "dirt.png").read_bytes()
    real = Figure.savefig

    def stopped_mid_write(self: Figure, target: object, **kwargs: object) -> None:
        whole = io.BytesIO()
        real(self, whole, **{"format": "png", **kwargs})
        if isinstance(target, str | os.PathLike):
            with open(target, "wb") as fh:
                fh.write(whole.getvalue()[:1000])
        else:
            target.write(whole.getvalue()[:1000])  # type: ignore[attr-defined]
        raise KeyboardInterrupt  # Ctrl-C, half way

    monkeypatch.setattr(Figure, "savefig", stopped_mid_write)
    with pytest.raises(KeyboardInterrupt):
        draw_report(out)
    assert (out / "dirt.png").read_bytes() == before  # the earlier drawing, whole
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))


SIGTERM_MID_PICTURE = """
import os, signal, sys
import matplotlib.figure
real = matplotlib.figure.Figure.savefig
def savefig(self, fh, **kwargs):
    fh.write(b"half a picture")
    os.kill(os.getpid(), signal.SIGTERM)  # a service stop, a kill, while the picture is written
    return real(self, fh, **kwargs)
matplotlib.figure.Figure.savefig = savefig
from swarm.cli import main
sys.exit(main(["report", sys.argv[1]]))
"""


def test_a_sigterm_while_a_picture_is_drawn_is_one_line_and_leaves_no_temporary_file(run_dir: Path) -> None:
    """With the default SIGTERM, `swarm report` (and `swarm run` drawing its pictures once its launcher has
    given its handlers back) died by the signal with the picture's temporary file left beside it."""
    for png in run_dir.glob("*.png"):
        png.unlink()
    done = subprocess.run([sys.executable, "-c", SIGTERM_MID_PICTURE, str(run_dir)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 143, done.stderr
    assert done.stderr.strip() == "swarm: stopped by SIGTERM", done.stderr
    assert not list(run_dir.glob(".*.tmp")) and not list(run_dir.glob("*.png"))


def test_a_seed_stopped_while_its_arrays_are_written_leaves_none_half_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run's last arrays (trace.npy, arena_*.npz, genomes_end.npz) were written in place: a seed stopped among
    them (Ctrl-C, a sweep's worker terminated) left an arena file that looked present, and `swarm report` refused
    the whole sweep as damaged. Here the stop comes in the middle of arena_start.npz, its first array written."""
    from numpy.lib import format as npy_format

    real_write, calls = npy_format.write_array, []

    def stopped_at_the_third_array(*args: object, **kwargs: object) -> object:
        calls.append(1)
        if len(calls) == 3:  # trace.npy, then arena_start.npz's first array ("tick"), then the stop
            raise KeyboardInterrupt
        return real_write(*args, **kwargs)

    monkeypatch.setattr(npy_format, "write_array", stopped_at_the_third_array)
    out = tmp_path / "sweep"
    with pytest.raises(KeyboardInterrupt):
        sweep(load_scenario("clean").with_overrides(robots=2), BrainParams(), [1, 2], 30, out, jobs=1)
    monkeypatch.undo()
    assert len(calls) == 3
    seed = out / "seed-1"
    assert np.load(seed / "trace.npy").size == 30  # written whole before the stop
    assert not (seed / "arena_start.npz").exists() and not list(seed.glob(".*.tmp"))  # the one stopped: not there
    assert (out / "sweep_dirt.png") in draw_report(out)  # the seed's trace is whole: drawn, not refused


@pytest.mark.parametrize("damage", ["d_max of three numbers", "species as text", "active of another length",
                                    "an empty grid"])
def test_an_arena_of_arrays_it_cannot_draw_is_named(run_dir: Path, capsys: pytest.CaptureFixture[str],
                                                    damage: str) -> None:
    """An arena_end.npz that reads as a zip of the right names, but whose arrays are of the wrong shape or kind,
    was a traceback from the drawing (TypeError, ValueError, IndexError, ZeroDivisionError), not one line."""
    path = run_dir / "arena_end.npz"
    with np.load(path) as snap:
        arena = {k: snap[k] for k in snap.files}
    if damage == "d_max of three numbers":
        arena["d_max"] = np.zeros(3)
    elif damage == "species as text":
        arena["species"] = np.array(["a"] * len(arena["pos"]))
    elif damage == "active of another length":
        arena["active"] = np.ones(len(arena["pos"]) + 3, dtype=bool)
    else:
        arena["dirt"], arena["pos"] = np.zeros((0, 0)), np.zeros((0, 2))
    np.savez(path, **arena)
    assert f"{path} is damaged" in _report_error(run_dir, capsys)


@pytest.mark.parametrize("affinity, said", [(False, "off"), ("off", "off"), (True, "on"), ("on", "on")])
def test_a_sweeps_title_reads_its_affinity_as_written(affinity: object, said: str, tmp_path: Path) -> None:
    """A sweep.json edited by hand to "affinity": "off" was titled affinity on (bool("off") is true)."""
    import json

    from swarm.report import _sweep_info

    (tmp_path / "sweep.json").write_text(json.dumps({"scenario": "clean", "policy": "evolve", "affinity": affinity,
                                                     "seeds": [1, 2]}))
    assert _sweep_info(tmp_path) == ([1, 2], f"clean, evolve, affinity {said}")
