"""Conformance checks shipped with the package (and used by its own tests), in the spirit of
PettingZoo's seed test: two runs built from one seed must give identical trajectories, a bank
of robots must behave exactly like the same robots each in a bank of their own (which is what
the distributed runtime runs), and this machine must give the reference runs' traces (every
machine gives the same bits: docs/algorithm.md, "Arithmetic"). `swarm check` runs all three."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from swarm.brain import Body, Brains
from swarm.engine import Embedded
from swarm.params import BrainParams
from swarm.stats import trace_sha256
from worldsim.scenario import Scenario


def dirt_trace(scenario: Scenario, params: BrainParams, seed: int, steps: int) -> np.ndarray:
    sim = Embedded(scenario, params, seed)
    trace = np.empty(steps)
    for t in range(steps):
        sim.step()
        trace[t] = sim.world.total_dirt()
    return trace


def _trace_hash(scenario: Scenario, params: BrainParams, seed: int, steps: int) -> str:
    return trace_sha256(dirt_trace(scenario, params, seed, steps))


def check_seed_determinism(scenario: Scenario, params: BrainParams, seed: int, steps: int) -> str:
    """Two runs from one seed give the same trace; returns its hash.

    The second run is in a fresh interpreter with another PYTHONHASHSEED (a spawned process), since
    what users compare are runs of separate processes: one in the same process would not see a
    result that hangs on string hashing, set order or anything else a process picks at start."""
    a = _trace_hash(scenario, params, seed, steps)
    b = _trace_hash(scenario, params, seed, steps)
    if a != b:
        raise AssertionError(f"seed {seed}: two runs in one process differ ({a[:12]} vs {b[:12]})")
    before = os.environ.get("PYTHONHASHSEED")
    ours = int(before) if before and before.isascii() and before.isdigit() else 0  # "random" or unset: 0
    os.environ["PYTHONHASHSEED"] = str((ours + 12345) % 2**32)  # another valid seed, read when the child starts
    try:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            c = pool.submit(_trace_hash, scenario, params, seed, steps).result()
    finally:
        if before is None:
            del os.environ["PYTHONHASHSEED"]
        else:
            os.environ["PYTHONHASHSEED"] = before
    if a != c:
        raise AssertionError(f"seed {seed}: a run in another process differs ({a[:12]} vs {c[:12]})")
    return a


def check_bank_equivalence(scenario: Scenario, params: BrainParams, seed: int, steps: int) -> int:
    """Run the embedded engine and, beside it, one single-robot bank per robot fed the same frames
    and the same peers; every turn, tool, genome and embryo must match bit for bit. Returns the
    number of embryo updates seen (so a caller can make sure evolution actually happened)."""
    sim = Embedded(scenario, params, seed)
    w, bank = sim.world, sim.brains
    solo = [Brains([i], params, Body.of(scenario), seed) for i in range(w.n)]
    for _ in range(steps):
        tick = w.tick
        pairs = w.met_pairs[: w.met_count].tolist()
        for i, j in pairs:
            bank.judge(i, bank.genome[j], bank.public_utility(j), bank.individual_name(j))
            g, u, name = solo[j].public(0)
            solo[i].judge(0, g, u, name)
        args = (w.pos[:, 0], w.pos[:, 1], w.heading, w.quadrants, w.dirt_here, w.collision, w.zone_here, w.reward)
        turn, tool = bank.advance(tick, *args)
        for i, b in enumerate(solo):
            # what a robot process gets from its sense frame: Python scalars
            frame = (float(w.pos[i, 0]), float(w.pos[i, 1]), float(w.heading[i]), tuple(w.quadrants[i].tolist()),
                     float(w.dirt_here[i]), bool(w.collision[i]), int(w.zone_here[i]), float(w.reward[i]))
            t1, tool1 = b.advance_one(tick, *frame)
            if t1 != turn[i] or tool1 != tool[i]:
                raise AssertionError(f"tick {tick} robot {i}: bank turn {turn[i]!r}, alone {t1!r}")
            if not (np.array_equal(b.genome[0], bank.genome[i]) and np.array_equal(b.embryo[0], bank.embryo[i])):
                raise AssertionError(f"tick {tick} robot {i}: genome or embryo differ")
        w.step(turn, tool)
    return bank.embryo_updates


REFERENCE_TICKS = 3000
# (scenario, policy, seed) -> trace_sha256 of REFERENCE_TICKS ticks, the same on every machine. An intended change
# of the algorithm changes them, says so in its commit, and raises swarm.runconfig.TRACE_VERSION.
REFERENCE_TRACES = {
    ("clean", "evolve", 1): "b13bfa41ef5e3912be30b1e41fa4c785277504ae6b721a628756266f9bcffd90",
    ("two-zones-adjacent", "evolve", 2): "700874f04629d5350c643e1b34585f305cdf6ae52b9fdcfe88601f045cb286f7",
    ("clean", "random", 3): "72f78cc76f7eb65e9fc75b8effbb4aabddb9bcc6949d589e079bec14f7c38c46",
}


def check_reference_traces() -> dict[tuple[str, str, int], tuple[str, str]]:
    """The reference runs whose trace differs on this machine: {(scenario, policy, seed): (expected, got)}."""
    from worldsim.scenario import load_scenario

    wrong = {}
    for (name, policy, seed), expected in REFERENCE_TRACES.items():
        got = _trace_hash(load_scenario(name), BrainParams(policy=policy), seed, REFERENCE_TICKS)
        if got != expected:
            wrong[(name, policy, seed)] = (expected, got)
    return wrong


def run_checks() -> int:
    """`swarm check`: each check's line, then status 0 if all passed, else 1."""
    from worldsim.scenario import load_scenario

    failed = 0
    wrong = check_reference_traces()
    for (name, policy, seed), (expected, got) in wrong.items():
        print(f"FAILED: {name} {policy} seed {seed}: trace {got[:12]}..., the reference {expected[:12]}...: this "
              "machine gives other runs for a seed (please report its CPU, OS and numpy build)")
    print(f"{'FAILED' if wrong else 'ok'}: {len(REFERENCE_TRACES) - len(wrong)} of {len(REFERENCE_TRACES)} "
          f"reference runs ({REFERENCE_TICKS} ticks each) give their trace here")
    failed += bool(wrong)
    clean = load_scenario("clean")
    for what, check, seed, steps in (
            ("one seed, one trace, in this process and another", check_seed_determinism, 1, 400),
            ("a bank of robots steps as each robot alone does (a robot process)", check_bank_equivalence, 11, 600)):
        try:
            check(clean, BrainParams(), seed, steps)
            print(f"ok: {what}")
        except AssertionError as exc:
            print(f"FAILED: {what}: {exc}")
            failed += 1
    return 1 if failed else 0
