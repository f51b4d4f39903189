"""The faults of a `swarm chaos` run: a pure function of its seed and settings, so the same seed gives
the same schedule (swarm/chaos.py carries it out against a running swarm).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from swarm.params import ParamsError

PAUSE_LATE = 3.0  # s: a pause begins up to this long after its slot (off the kill grid)
MAX_FAULTS = 100_000  # a day's soak with a robot killed every second is 86,400


class ScheduleError(ParamsError):
    """Chaos settings that cannot be carried out (a ParamsError, so the CLI prints it as one line)."""


@dataclass(frozen=True)
class Fault:
    at: float  # seconds after the swarm started working
    kind: str  # kill-robot | pause-robot | kill-world | partition-host | packet-loss
    target: str  # a robot id, "world" or a host name
    seconds: float = 0.0  # how long a pause, partition or loss lasts
    amount: float = 0.0  # the fraction of packets lost


def make_schedule(seed: int, duration: float, robots: list[str], kill_every: float = 0.0, pause_every: float = 0.0,
                  pause_seconds: float = 15.0, kill_world_at: tuple[float, ...] = (), hosts: tuple[str, ...] = (),
                  partition_every: float = 0.0, partition_seconds: float = 15.0, loss_every: float = 0.0,
                  loss: float = 0.1, loss_seconds: float = 10.0) -> list[Fault]:
    """The faults of one chaos run, from its seed alone."""
    _check_world_kills(kill_world_at, duration)
    _check_size(duration, (kill_every, pause_every, *((partition_every, loss_every) if hosts else ())))
    rng = random.Random(seed)
    faults: list[Fault] = []

    def every(period: float, make: Callable[[float], Fault | None]) -> None:
        if period > 0:
            t = period
            while t < duration:
                fault = make(t)
                if fault is not None:
                    faults.append(fault)
                t += period

    every(kill_every, lambda t: Fault(round(t, 3), "kill-robot", rng.choice(robots)))
    paused: list[Fault] = []

    def pause(t: float) -> Fault | None:
        if t + PAUSE_LATE + pause_seconds > duration:  # it could outlast the faults: not drawn (nor its numbers)
            return None
        at = round(t + rng.uniform(1.0, PAUSE_LATE), 3)  # a little off the kill grid: one fault never hides another
        # a robot not paused then (while there is one): the SIGCONT of an earlier pause would end a later one early
        paused[:] = [p for p in paused if p.at + p.seconds > at]
        free = [r for r in robots if r not in {p.target for p in paused}] or robots
        paused.append(Fault(at, "pause-robot", rng.choice(free), pause_seconds))
        return paused[-1]

    every(pause_every, pause)
    if pause_every > 0 and not paused and pause_every < duration:
        end = pause_every + PAUSE_LATE + pause_seconds
        raise ScheduleError(f"--pause-seconds {pause_seconds:g} does not fit in the {duration:g} s of --duration: the "
                            f"first pause, {pause_every:g} s in, could last until {end:g} s; give a longer --duration "
                            "or shorter pauses")
    faults += [Fault(float(t), "kill-world", "world") for t in kill_world_at]
    if hosts:
        every(partition_every, lambda t: Fault(round(t, 3), "partition-host", rng.choice(hosts), partition_seconds))
        every(loss_every, lambda t: Fault(round(t, 3), "packet-loss", rng.choice(hosts), loss_seconds, loss))
    return sorted(faults, key=lambda f: (f.at, f.kind, f.target))


def _check_world_kills(kill_world_at: tuple[float, ...], duration: float) -> None:
    """A world kill at or after the end of the faults would never happen: refuse it, not drop it."""
    late = [t for t in kill_world_at if not 0 <= t < duration]
    if late:
        raise ScheduleError(f"--kill-world-at {late[0]:g} is not within the {duration:g} s of --duration: "
                            "that world kill would never happen")


def _check_size(duration: float, periods: tuple[float, ...]) -> None:
    """A schedule of more than MAX_FAULTS faults is refused before it is drawn: `--duration 1e300` drew faults for
    ever (at 1e300 s, t + 10 is t), its memory growing, and a microsecond's period the same."""
    faults = sum(duration / p for p in periods if p > 0)  # about as many as each `every` draws; inf at worst
    if faults > MAX_FAULTS:
        raise ScheduleError(f"the schedule would hold {faults:.3g} faults over the {duration:g} s of --duration (at "
                            f"most {MAX_FAULTS:,}): give longer --kill-every or --pause-every, or a shorter --duration")
