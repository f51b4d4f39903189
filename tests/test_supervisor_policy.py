"""The supervisor's restart policy with fake children and a clock moved by hand: deterministic, no processes."""

from pathlib import Path

import pytest

from swarm.supervisor import RestartPolicy, Supervisor


class _FakeProc:
    """A child process whose exit the test decides: `code` None while it runs."""

    def __init__(self) -> None:
        self.code: int | None = None
        self.pid = 0
        self.returncode = None

    def poll(self) -> int | None:
        return self.code


class _Clock:
    """supervisor's `time`, moved by hand: the backoffs below are checked to the second, not raced."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:
        return self.now


@pytest.fixture
def fake_children(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    from swarm import supervisor

    clock = _Clock()
    monkeypatch.setattr(supervisor, "time", clock)
    monkeypatch.setattr(Supervisor, "_popen", staticmethod(lambda *args, **kw: _FakeProc()))
    return clock


def test_the_backoff_doubles_with_the_restarts_within_the_window_and_starts_over_after_it(
        tmp_path: Path, fake_children: _Clock) -> None:
    clock = fake_children
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=10, window=10.0, backoff=1.0, backoff_max=1000.0))
    child = sup.spawn("flaky", ["flaky"])

    def fail_at(t: float) -> float:
        """The child fails at `t`; how long until its restart is due."""
        clock.now = t
        child.proc.code = 1
        sup.supervise()
        assert child.due is not None
        wait = child.due - t
        clock.now = child.due
        sup.supervise()  # restarted
        assert child.due is None and child.proc.poll() is None
        return wait

    assert [fail_at(0.0), fail_at(1.0), fail_at(3.0)] == [1.0, 2.0, 4.0]  # restarts at 1, 3 and 7 s
    assert fail_at(12.0) == 4.0  # the restart at 1 s has left the 10 s window: 2 recent ones, not all 3
    assert fail_at(100.0) == 1.0  # none within the window: back to the first backoff


def test_exits_holds_one_entry_per_exit_however_often_it_is_polled(tmp_path: Path, fake_children: _Clock) -> None:
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=5, window=60.0, backoff=1.0))
    child = sup.spawn("world", ["world"])
    child.proc.code = 1
    sup.supervise()
    sup.supervise()  # its restart not yet due: the same exit
    fake_children.now = child.due
    sup.supervise()  # restarted
    child.proc.code = 0
    for _ in range(3):
        sup.supervise()  # done: polled on, it stays one exit
    assert child.exits == [1, 0] and child.done
    never = Supervisor(tmp_path / "logs2")  # no restarts: a failure is polled on for ever
    failed = never.spawn("robot", ["robot"])
    failed.proc.code = 3
    for _ in range(3):
        never.supervise()
    assert failed.exits == [3]
