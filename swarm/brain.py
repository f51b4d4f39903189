"""The ASiCo brain with Embryo Based Reproduction, for a bank of robots held as arrays.

A bank holds one robot (the distributed runtime: one process, one robot) or many (the embedded
engine); every row is an independent robot with its own random stream, and no row ever reads
another row. A robot sees only its own sensor frame, its own reward and, through `judge`, the
public state (genome, utility, individual) of a peer it met.

Per tick, in this order (the lockstep tick: docs/algorithm.md, "The tick (lockstep)"):
1. `judge` once per peer met, with that peer's public state as of the end of the previous tick:
   the candidate (the crossover of the two) replaces the embryo when the parents' mean utility,
   times affinity ** k, beats the embryo's pre-utility;
2. `advance`: energy, age and utility are stepped; a robot that died is replaced by its embryo and
   gets a new embryo, a mutation of the new body; then each robot computes its action.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.controller import decode_centres, rbf_turn, rbf_turn_one
from swarm.genome import GenomeLayout, Genomes
from swarm.lineage import Birth, Lineage
from swarm.operators import affinity, bipolar_crossover, mutate
from swarm.params import BrainParams
from worldsim.portable_math import power, sincos, uniform
from worldsim.scenario import ZONE_SWEEP, ZONE_VACUUM, Scenario

# the zone input: sweep 0, vacuum 1, no zone (single task) 0.5
ZONE_INPUT = np.array([0.5, 0.0, 1.0])
ZONE_INPUT[ZONE_SWEEP], ZONE_INPUT[ZONE_VACUUM] = 0.0, 1.0
ZONE_INPUT_LIST = ZONE_INPUT.tolist()
RANDOM_BLOCK = 256  # random-policy turns drawn per refill of a robot's buffer


def robot_rng(seed: int, index: int) -> np.random.Generator:
    """A robot's own random stream, derived from the master seed and its index."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, index)))


@dataclass(frozen=True)
class Body:
    """What the brain needs to know of the world it lives in (from the scenario)."""

    width: float
    height: float
    omega_max: float
    d_max: float

    @classmethod
    def of(cls, scenario: Scenario) -> Body:
        return cls(width=float(scenario.width), height=float(scenario.height), omega_max=scenario.omega_max,
                   d_max=scenario.d_max)


def births_of(state: dict[str, np.ndarray], meta: dict[str, Any]) -> list[list[Any]]:
    """A saved bank's births (tick, robot, generation, parent_a, parent_b); `meta` is its state's
    decoded "meta", where a save of an earlier version kept them."""
    if "births" not in state:
        if "births" not in meta:  # a robot's save names its births in its births.log instead
            raise ValueError("this state holds no births (a robot's save: its births are in its births.log)")
        return meta["births"]
    return json.loads(np.asarray(state["births"], dtype=np.uint8).tobytes())


class Brains:
    def __init__(self, indices: list[int], params: BrainParams, body: Body, seed: int):
        self.indices = list(indices)
        self.n = n = len(self.indices)
        self.params, self.body = params, body
        self.genomes = Genomes(GenomeLayout(centres=params.centres, memory_max=params.memory_max))
        self.rngs = [robot_rng(seed, i) for i in self.indices]
        g = self.genomes
        self.genome = np.stack([g.random(rng) for rng in self.rngs])
        self.embryo = np.stack([self._mutation(k, self.genome[k]) for k in range(n)])
        self.embryo_parents = [(self.individual_name(k, 0), self.individual_name(k, 0)) for k in range(n)]
        self.pre_utility = np.zeros(n)
        self.energy = np.full(n, params.energy_initial)
        self.age = np.zeros(n, dtype=np.int64)
        self.lifespan = np.array([self._draw_lifespan(k) for k in range(n)], dtype=np.int64)
        self.cleaned = np.zeros(n)
        self.generation = np.zeros(n, dtype=np.int64)
        self.hist = np.zeros((n, params.memory_max + 1), dtype=np.complex128)  # positions x + iy, now and past
        self.hist_len = np.zeros(n, dtype=np.int64)
        self.births = Lineage()
        self.deaths = 0
        self.embryo_updates = 0
        self.judgements = 0
        self._x = np.zeros((n, g.layout.inputs))
        self._sin_h, self._cos_h = np.empty(n), np.empty(n)  # of each robot's heading, this tick
        self._rows = np.arange(n)
        self._random_buf = np.zeros((n, RANDOM_BLOCK))
        self._random_pos = RANDOM_BLOCK
        self._decode_all()

    # ----------------------------------------------------------------- genomes
    def individual_name(self, k: int, generation: int | None = None) -> str:
        gen = int(self.generation[k]) if generation is None else generation
        return f"r{self.indices[k]}.{gen}"

    def _mutation(self, k: int, g: np.ndarray) -> np.ndarray:
        p = self.params
        return mutate(g, self.rngs[k], self.genomes, p.mutation_rate, p.mutation_sigma)

    def _draw_lifespan(self, k: int) -> int:
        p = self.params
        factor = float(uniform(self.rngs[k], 1.0 - p.lifespan_jitter, 1.0 + p.lifespan_jitter))
        return max(p.maturity_age + 1, int(round(p.max_age * factor)))

    def _input_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """x_norm = scale * x_raw + offset puts every controller input on [0, 1] (see INPUTS)."""
        b, q = self.body, 1.0 / self.params.quadrant_scale
        scale = np.array([q, q, q, q, 1.0, 0.5, 0.5, 1.0 / b.d_max, 1.0 / b.width, 1.0 / b.height, 1.0, 1.0])
        offset = np.array([0.0] * 5 + [0.5, 0.5] + [0.0] * 5)
        return scale, offset

    def _decode_all(self) -> None:
        g, genome = self.genomes, self.genome
        self._scale, self._offset = self._input_scale()
        self.scale_sq = self._scale**2
        self.c_centres = np.ascontiguousarray(decode_centres(g.centres(genome), self._scale, self._offset))
        self.c_neg_inv_width = -g.inv_width(genome)
        self.c_weights = np.ascontiguousarray(g.weights(genome))
        self.c_bias = g.bias(genome).copy()
        self.memory = g.memory(genome)
        self.tool = g.tool(genome)
        self.affinity_k = g.affinity_exponent(genome).copy()
        # advance_one's copy of robot 0's controller, as Python floats (rbf_turn_one's centres to bias)
        self._solo: tuple[list[list[float]], list[float], list[float], list[float], float] | None = None

    def _decode_row(self, k: int) -> None:
        g, row = self.genomes, self.genome[k]
        self.c_centres[k] = decode_centres(g.centres(row), self._scale, self._offset)
        self.c_neg_inv_width[k] = -g.inv_width(row)
        self.c_weights[k] = g.weights(row)
        self.c_bias[k] = g.bias(row)
        self.memory[k] = g.memory(row)
        self.tool[k] = g.tool(row)
        self.affinity_k[k] = g.affinity_exponent(row)
        self._solo = None

    # ----------------------------------------------------------------- public state
    @property
    def utility(self) -> np.ndarray:
        """Cleaned dirt per step of life, NaN until mature."""
        mature = self.age >= self.params.maturity_age
        return np.where(mature, self.cleaned / np.maximum(self.age, 1), np.nan)

    def public_utility(self, k: int) -> float | None:
        age = int(self.age[k])
        if age < self.params.maturity_age:
            return None
        return float(self.cleaned[k] / np.float64(max(age, 1)))

    def public(self, k: int) -> tuple[np.ndarray, float | None, str]:
        """What a peer may learn of robot k: its genome, its utility (None while immature), its name."""
        return self.genome[k].copy(), self.public_utility(k), self.individual_name(k)

    # ----------------------------------------------------------------- EBR
    def judge(self, k: int, peer_genome: np.ndarray, peer_utility: float | None, peer_name: str) -> bool:
        """Robot k met a peer: keep their crossover as embryo if it beats the current one."""
        own = self.public_utility(k)
        if own is None and self.params.immature_judges:
            own = 0.0
        if self.params.policy != "evolve" or peer_utility is None or own is None:
            return False
        self.judgements += 1
        value = 0.5 * (own + peer_utility)
        if self.params.affinity:
            value *= power(affinity(self.genome[k], peer_genome, self.genomes), float(self.affinity_k[k]))
        if not value > self.pre_utility[k]:
            return False
        mine_better = own >= peer_utility
        better, worse = (self.genome[k], peer_genome) if mine_better else (peer_genome, self.genome[k])
        p = self.params
        self.embryo[k] = bipolar_crossover(
            better, worse, self.rngs[k], self.genomes, bias=p.crossover_bias, spread=p.crossover_spread
        )
        self.pre_utility[k] = value
        self.embryo_parents[k] = (self.individual_name(k), peer_name)
        self.embryo_updates += 1
        return True

    def _birth(self, k: int, tick: int) -> None:
        """The embryo takes over the body; a new embryo is made as a mutation of it."""
        self.deaths += 1
        parents = self.embryo_parents[k]
        self.genome[k] = self.embryo[k]
        self.generation[k] += 1
        self._decode_row(k)
        self.embryo[k] = self._mutation(k, self.genome[k])
        me = self.individual_name(k)
        self.embryo_parents[k] = (me, me)
        self.pre_utility[k] = 0.0
        self.energy[k] = self.params.energy_initial
        self.age[k] = 0
        self.lifespan[k] = self._draw_lifespan(k)
        self.cleaned[k] = 0.0
        self.hist_len[k] = 0
        self.births.append(Birth(tick, self.indices[k], int(self.generation[k]), parents))

    # ----------------------------------------------------------------- persistence
    STATE_ARRAYS = ("genome", "embryo", "pre_utility", "energy", "age", "lifespan", "cleaned", "generation", "hist",
                    "hist_len", "_random_buf")

    def state(self, lineage: bool = True) -> dict[str, np.ndarray]:
        """Everything the bank's future depends on, as arrays (random streams and lineage included):
        a bank rebuilt with `load_state` from it continues bit for bit like this one. Without
        `lineage`, the births are left out: a robot keeps them in its swarm.births_log."""
        out = {name: getattr(self, name).copy() for name in self.STATE_ARRAYS}
        meta = {"indices": self.indices, "embryo_parents": self.embryo_parents, "deaths": self.deaths,
                "embryo_updates": self.embryo_updates, "judgements": self.judgements,
                "random_pos": self._random_pos, "rngs": [r.bit_generator.state for r in self.rngs]}
        out["meta"] = np.array(json.dumps(meta))
        if not lineage:
            return out
        # the lineage grows with the run: as UTF-8 bytes it is a quarter of its size as a numpy string,
        # which takes 4 bytes a character (in meta, 39 KB of a 45 KB save at 150,000 ticks)
        births = json.dumps([[b.tick, b.robot, b.generation, *b.parents] for b in self.births])
        out["births"] = np.frombuffer(births.encode(), dtype=np.uint8)
        return out

    def load_state(self, state: dict[str, np.ndarray], births: Iterable[Birth] | None = None) -> None:
        """All or nothing: a state that does not fit this bank raises before any field of it changes.
        `births`: the lineage of a state saved without it (else the state's own)."""
        meta = json.loads(str(state["meta"]))
        if meta["indices"] != self.indices:
            raise ValueError(f"state of robots {meta['indices']} loaded into a bank of {self.indices}")
        arrays = {}
        for name in self.STATE_ARRAYS:
            value = np.asarray(state[name])
            target = getattr(self, name)
            if value.shape != target.shape or value.dtype != target.dtype:
                raise ValueError(f"state field {name}: {value.dtype}{value.shape}, "
                                 f"expected {target.dtype}{target.shape}")
            arrays[name] = value
        parents = [tuple(p) for p in meta["embryo_parents"]]
        counts = meta["deaths"], meta["embryo_updates"], meta["judgements"]
        random_pos = meta["random_pos"]
        if births is None:
            births = (Birth(b[0], b[1], b[2], (b[3], b[4])) for b in births_of(state, meta))
        births = births if isinstance(births, Lineage) else Lineage(births)
        for rng, st in zip(self.rngs, meta["rngs"], strict=True):
            type(rng.bit_generator)().state = st  # a bad stream state raises here, on a throw-away generator
        for name, value in arrays.items():
            getattr(self, name)[...] = value
        self.embryo_parents, (self.deaths, self.embryo_updates, self.judgements) = parents, counts
        self._random_pos, self.births = random_pos, births
        for rng, st in zip(self.rngs, meta["rngs"], strict=True):
            rng.bit_generator.state = st
        self._decode_all()

    # ----------------------------------------------------------------- tick
    def advance(
        self,
        tick: int,
        x: np.ndarray,
        y: np.ndarray,
        heading: np.ndarray,
        quadrants: np.ndarray,
        dirt_here: np.ndarray,
        collision: np.ndarray,
        zone: np.ndarray,
        reward: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step energy and life with this tick's frame, then return (turn, tool) per robot."""
        p = self.params
        self.age += 1
        self.cleaned += reward
        if p.policy == "evolve":
            e = self.energy
            e += p.energy_gain * reward
            e -= p.energy_cost
            np.minimum(e, p.energy_max, out=e)
            dead = (e <= 0) | (self.age >= self.lifespan)
            if dead.any():
                for k in np.flatnonzero(dead):
                    self._birth(int(k), tick)
        # memory: the vector from the position `memory` ticks ago (a ring indexed by tick)
        m = p.memory_max + 1  # the ring holds this tick's position and the memory_max before it
        z = x + 1j * y
        self.hist[:, tick % m] = z
        hl = self.hist_len
        hl += 1
        np.minimum(hl, m, out=hl)
        lag = np.minimum(self.memory, hl - 1)
        v = z - self.hist[self._rows, (tick - lag) % m]
        vx, vy = v.real, v.imag
        dist = np.sqrt(vx * vx + vy * vy)
        from swarm.bank_kernels import sincos_into  # numba: only a bank loads it, never a robot process

        sh, ch = self._sin_h, self._cos_h
        sincos_into(np.ascontiguousarray(heading, dtype=np.float64), sh, ch)
        moved = dist > 0.0  # not moved: the angle of v is taken as 0, as atan2(0, 0) is
        safe = np.where(moved, dist, 1.0)
        xin = self._x
        xin[:, 0:4] = quadrants
        xin[:, 4] = dist / np.maximum(lag, 1)
        xin[:, 5] = np.where(moved, (vy * ch - vx * sh) / safe, -sh)  # sin(angle of v - heading)
        xin[:, 6] = np.where(moved, (vx * ch + vy * sh) / safe, ch)  # cos(angle of v - heading)
        xin[:, 7] = dirt_here
        xin[:, 8] = x
        xin[:, 9] = y
        xin[:, 10] = collision
        xin[:, 11] = ZONE_INPUT[zone]
        if p.policy == "random":
            return self._random_turns(), self.tool
        turn = rbf_turn(xin, self.c_centres, self.scale_sq, self.c_neg_inv_width, self.c_weights, self.c_bias,
                        self.body.omega_max)
        return turn, self.tool

    def advance_one(self, tick: int, x: float, y: float, heading: float, quadrants: Sequence[float], dirt_here: float,
                    collision: bool, zone: int, reward: float) -> tuple[float, int]:
        """`advance` for a bank of one robot (a robot process), with Python scalars.

        A robot process steps one robot per frame, where numpy's per-call overhead on arrays of
        length 1 is most of the cost. This does the same arithmetic in the same order on floats
        (IEEE-identical), and worldsim.portable_math for every transcendental, the same functions that
        `advance` runs compiled, so its result is bit-identical to `advance`; `swarm.conformance`
        checks it against a bank over a whole run.
        """
        if self.n != 1:
            raise ValueError("advance_one drives a bank of exactly one robot")
        p = self.params
        age = int(self.age[0]) + 1
        self.age[0] = age
        self.cleaned[0] += reward
        if p.policy == "evolve":
            e = float(self.energy[0]) + p.energy_gain * reward
            e = min(e - p.energy_cost, p.energy_max)
            self.energy[0] = e
            if e <= 0 or age >= self.lifespan[0]:
                self._birth(0, tick)
        m = p.memory_max + 1
        z = complex(x, y)
        hist = self.hist[0]
        hist[tick % m] = z
        hl = min(int(self.hist_len[0]) + 1, m)
        self.hist_len[0] = hl
        lag = min(int(self.memory[0]), hl - 1)
        v = z - complex(hist[(tick - lag) % m])
        tool = int(self.tool[0])
        if p.policy == "random":
            return float(self._random_turns()[0]), tool
        vx, vy = v.real, v.imag
        dist = math.sqrt(vx * vx + vy * vy)
        sh, ch = sincos(heading)
        if dist > 0.0:
            sin_rel, cos_rel = (vy * ch - vx * sh) / dist, (vx * ch + vy * sh) / dist
        else:
            sin_rel, cos_rel = -sh, ch
        q0, q1, q2, q3 = quadrants
        inputs = (q0, q1, q2, q3, dist / max(lag, 1), sin_rel, cos_rel, dirt_here, x, y, float(collision),
                  ZONE_INPUT_LIST[zone])
        solo = self._solo
        if solo is None:  # made again after each birth (and load): the controller as Python floats
            solo = self._solo = (self.c_centres[0].tolist(), self.scale_sq.tolist(), self.c_neg_inv_width[0].tolist(),
                                 self.c_weights[0].tolist(), float(self.c_bias[0]))
        return rbf_turn_one(inputs, *solo, self.body.omega_max), tool

    def _random_turns(self) -> np.ndarray:
        if self._random_pos >= RANDOM_BLOCK:
            for k, rng in enumerate(self.rngs):
                self._random_buf[k] = rng.random(RANDOM_BLOCK)
            self._random_pos = 0
        u = self._random_buf[:, self._random_pos]
        self._random_pos += 1
        return self.body.omega_max * (2.0 * u - 1.0)
