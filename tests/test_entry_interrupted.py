"""The `swarm` entry point (swarm.entry:main) turns a stop while a command's modules load into one line."""

import signal
import subprocess
import sys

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
