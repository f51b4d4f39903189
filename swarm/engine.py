"""The embedded engine: the world and every robot's brain in one process, no network.

It runs exactly the lockstep tick of the distributed runtime (docs/protocol.md, "The lockstep tick"): at tick t
every robot first judges the peers it met, as they were at the end of tick t-1, then steps its
life and acts; then the world moves. Judging touches only the judge's embryo, and public state
(genome, utility) changes only in `advance`, so reading peers before anyone advances is exactly
"as of the end of the previous tick".
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarm.brain import Body, Brains
from swarm.params import BrainParams
from swarm.recorder import Recorder, RobotsView, write_lineage
from swarm.runconfig import RunSpec
from worldsim.scenario import Scenario
from worldsim.world import World

Progress = Callable[[int, int, dict[str, Any]], None]




def robots_view(brains: Brains) -> RobotsView:
    return RobotsView(genome=brains.genome, utility=brains.utility, energy=brains.energy, tool=brains.tool,
                      deaths=brains.deaths, embryo_updates=brains.embryo_updates)


class Embedded:
    """A world and a bank of brains stepped together; `step` is one lockstep tick."""

    def __init__(self, scenario: Scenario, params: BrainParams, seed: int, robots: int | None = None):
        self.scenario, self.params, self.seed = scenario, params, seed
        self.world = World(scenario, seed, robots)
        self.brains = Brains(list(range(self.world.n)), params, Body.of(scenario), seed)

    def step(self) -> None:
        w, b = self.world, self.brains
        if w.met_count:
            for i, j in w.met_pairs[: w.met_count].tolist():
                b.judge(i, b.genome[j], b.public_utility(j), b.individual_name(j))
        turn, tool = b.advance(
            w.tick, w.pos[:, 0], w.pos[:, 1], w.heading, w.quadrants, w.dirt_here, w.collision,
            w.zone_here, w.reward,
        )
        w.step(turn, tool)


class StoppedRun(KeyboardInterrupt):
    """A run stopped early (Ctrl-C, or a stop signal turned into one) whose results so far are written: `summary`
    is its summary.json, over the ticks that ran, with `interrupted`. `stop` is the interrupt itself."""

    def __init__(self, stop: KeyboardInterrupt, summary: dict[str, Any]) -> None:
        super().__init__(*stop.args)
        self.stop, self.summary = stop, summary
        self.signum = getattr(stop, "signum", signal.SIGINT)  # as swarm.stop_signals.say_stopped reads it


def simulate(scenario: Scenario, params: BrainParams, seed: int, steps: int, robots: int | None = None,
             out: Path | None = None, log_every: int = 100, progress: Progress | None = None,
             keep_on_stop: bool = False) -> dict[str, Any]:
    """Run `steps` ticks and return summary.json's contents (and write the folder if `out`). `keep_on_stop`: a stop
    writes the results of the ticks that ran, marked `interrupted`, and raises StoppedRun (swarm sim's; a sweep's
    seed stopped must not look finished)."""
    sim = Embedded(scenario, params, seed, robots)
    spec = RunSpec(scenario.with_overrides(robots=sim.world.n), params, seed, steps, log_every)
    config = spec.to_config("embedded")
    rec = Recorder(out, sim.world, steps, log_every, config, sim.brains.genomes)
    rec.begin(robots_view(sim.brains))
    recorded = 0  # ticks whose dirt is in the trace: a stop inside a step leaves that tick out
    try:
        for index in range(steps):
            sim.step()
            rec.record_tick(index)
            recorded = index + 1
            if rec.wants_interval(index):
                row = rec.record_interval(index, robots_view(sim.brains))
                if progress is not None:
                    progress(index + 1, steps, row)
    except KeyboardInterrupt as stop:
        if out is None or not keep_on_stop:
            raise
        raise StoppedRun(stop, _results(rec, sim, out, recorded, {"interrupted": True})) from None
    return _results(rec, sim, out, steps)


def _results(rec: Recorder, sim: Embedded, out: Path | None, ran: int,
             extra: dict[str, Any] | None = None) -> dict[str, Any]:
    summary = rec.finish(robots_view(sim.brains), extra, ran=ran)
    if out is not None:
        write_lineage(out / "lineage.csv", [(b.tick, b.robot, b.generation, *b.parents) for b in sim.brains.births])
    return summary
