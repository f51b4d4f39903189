"""The `swarm` entry point (swarm.entry:main) turns a stop while a command's modules load into one line."""

import signal
import subprocess
import sys
from pathlib import Path

import pytest

import swarm.cli
from swarm import entry
from swarm.stop_signals import Stopped


def _importing_a_class_stopped_by(stop: KeyboardInterrupt) -> int:
    """What a Ctrl-C does to a module being imported while a class body's descriptor is named (numba's
    CFGraph and its cached_property, seen with `swarm sweep` stopped 0.33 s in)."""
    class Descriptor:
        def __set_name__(self, owner: type, name: str) -> None:
            raise stop

    class Owner:  # noqa: F841 (its creation is what is stopped)
        attr = Descriptor()

    return 0


@pytest.mark.skipif(sys.version_info >= (3, 12), reason="3.12 lets the exception of __set_name__ through as it is")
@pytest.mark.parametrize(("stop", "status", "line"), [(KeyboardInterrupt(), 130, "swarm: interrupted"),
                                                      (Stopped(signal.SIGTERM), 143, "swarm: stopped by SIGTERM")])
def test_a_stop_while_a_class_of_an_imported_module_is_made_is_one_line(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], stop: KeyboardInterrupt, status: int,
        line: str) -> None:
    """Python 3.11 wraps it in a RuntimeError ("Error calling __set_name__"), which no handler took: a
    traceback and status 1."""
    monkeypatch.setattr(swarm.cli, "main", lambda: _importing_a_class_stopped_by(stop))
    assert entry.main() == status
    assert capsys.readouterr().err.strip() == line


def test_another_runtime_error_is_not_taken_for_a_stop(monkeypatch: pytest.MonkeyPatch) -> None:
    def fails() -> int:
        raise RuntimeError("a bug")

    monkeypatch.setattr(swarm.cli, "main", fails)
    with pytest.raises(RuntimeError, match="a bug"):
        entry.main()


def test_python_dash_m_swarm_cli_goes_through_the_entry_point() -> None:
    """`python -m swarm.cli` called cli.main itself, without the entry point's handling of a stop while modules
    load (a traceback and status 1 where `swarm` says one line)."""
    probe = ("import runpy, sys, swarm.entry; swarm.entry.main = lambda: print('through the entry') or 7; "
             "sys.argv = ['swarm', '--version']; runpy.run_module('swarm.cli', run_name='__main__')")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout.strip()) == (7, "through the entry"), done.stderr


def test_a_stop_while_a_banks_kernel_runs_is_the_stop_not_a_system_error() -> None:
    """A Ctrl-C during `swarm sim` ended about one time in 16 in a traceback and status 1: the signal's handler ran
    in the call numba's compiled brain kernel makes back into Python, and numba raised SystemError ("returned a
    result with an exception set") caused by the KeyboardInterrupt. Signals here come at random moments of steps."""
    import random

    from swarm.engine import Embedded
    from swarm.params import BrainParams
    from worldsim.scenario import load_scenario

    sim = Embedded(load_scenario("clean"), BrainParams(), 1)
    for _ in range(20):  # compiled and warm, as in a run
        sim.step()

    def stop(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    # about 6% of the stops fell in the kernel's call back (19 of 300 measured): 150 all miss it 1 time in 10,000
    stops, draw, caught = 150, random.Random(1), []
    old = signal.signal(signal.SIGALRM, stop)
    try:
        for _ in range(stops):
            try:  # the timer set inside: one that fires as setitimer returns (a loaded machine) is caught too
                # 0.5-5 ms: from a few to about a hundred steps of 20 robots (50-100 µs each), anywhere in a step
                signal.setitimer(signal.ITIMER_REAL, draw.uniform(0.0005, 0.005))
                while True:
                    sim.step()
            except KeyboardInterrupt as exc:
                caught.append(exc)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert len(caught) == stops


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_stopped_sim_keeps_the_results_of_the_ticks_that_ran(tmp_path: Path, sig: str) -> None:
    """A stopped `swarm sim` left config.json and metrics.csv alone: the trace, the summary and the lineage of
    a long run were lost, where `swarm run` sums up an interrupted run. Now they are written, marked."""
    import json
    import time

    import numpy as np

    out = tmp_path / "sim"
    proc = subprocess.Popen([sys.executable, "-m", "swarm.cli", "sim", "--robots", "5", "--steps", "1000000",
                             "--log-every", "50", "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        for _ in range(1200):  # 120 s at most for numba's first compile and two rows of 50 ticks
            if (out / "metrics.csv").exists() and len((out / "metrics.csv").read_text().splitlines()) >= 3:
                break
            time.sleep(0.1)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=60)  # s: it writes a few files and leaves
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert "Traceback" not in err and "note: stopped at tick" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and 100 <= summary["steps_run"] < 1_000_000
    assert np.load(out / "trace.npy").size == summary["steps_run"]
    assert (out / "lineage.csv").exists() and (out / "arena_end.npz").exists()
