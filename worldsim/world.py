"""The world: arena, dirt and bodies, stepped one tick at a time for all robots at once.

Each tick the world holds what every robot senses (row i is robot i: pose, quadrant counts
relative to the heading, counted anticlockwise from ahead as front-left, back-left, back-right,
front-right; the dirt of its cell before this tick's cleaning; the collision flag; its zone; the
dirt it cleaned on its last move; the robots it met) and takes back one turn rate and one tool per
robot. It never sees a genome, a utility or an embryo. The per-tick loops are in `kernels`.
"""

from __future__ import annotations

import numpy as np

from worldsim import kernels
from worldsim.dirt import DirtField
from worldsim.portable_math import uniform
from worldsim.scenario import ZONE_ANY, ZONE_NAMES, ZONE_SWEEP, ZONE_VACUUM, Scenario


def world_rng(seed: int) -> np.random.Generator:
    """The world's own random stream, derived from the master seed alone."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))


class World:
    def __init__(self, scenario: Scenario, seed: int, robots: int | None = None):
        self.scenario = s = scenario
        self.n = n = robots if robots is not None else s.robots
        rng = world_rng(seed)
        self.width, self.height = s.width, s.height
        wall = np.zeros((s.height, s.width), dtype=bool)
        for w in s.walls:
            wall[w.y0 : w.y1, w.x0 : w.x1] = True
        self.wall = wall
        zone = np.full((s.height, s.width), ZONE_ANY, dtype=np.int64)
        for z in s.zones:
            zone[z.y0 : z.y1, z.x0 : z.x1] = ZONE_NAMES[z.kind]
        # cell index (y * width + x) -> free-cell index, -1 for walls
        free = np.flatnonzero(~wall.ravel())
        self.free_cells = free
        self.free_index = np.full(s.width * s.height, -1, dtype=np.int64)
        self.free_index[free] = np.arange(free.size)
        self.cells = int(free.size)
        self.zone_of_free = zone.ravel()[free].copy()
        self.dirt = DirtField(self.cells, s.d_max, s.tau_c, s.initial_age_max, rng)
        self.tick = 0
        self.pos, self.heading = self._place_bodies(rng)
        self.active = np.ones(n, dtype=bool)
        self.cell = np.array([self._cell(p) for p in self.pos], dtype=np.int64)
        self.collision = np.zeros(n, dtype=bool)
        self.moving = np.zeros(n, dtype=bool)
        self.reward = np.zeros(n)
        self.dirt_here = self.dirt.at(self.cell, 0)
        self.quadrants = np.zeros((n, 4), dtype=np.int64)
        self.near = np.zeros((n, n), dtype=bool)
        self.met_pairs = np.zeros((n * max(n - 1, 1), 2), dtype=np.int64)
        self.met_count = 0
        self._target = np.zeros((n, 2))
        self.stats_from = -1
        self.window_cleanings = np.zeros(self.cells, dtype=np.int64)
        self.window_interval_sum = np.zeros(self.cells, dtype=np.float64)
        self.window_interval_n = np.zeros(self.cells, dtype=np.int64)
        self._sense()

    # ----------------------------------------------------------------- bodies
    def _place_bodies(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Distinct random free cells, a little jitter around their centres, random headings."""
        if self.n > self.cells:
            raise ValueError(f"{self.n} robots do not fit in {self.cells} free cells")
        picks = self.free_cells[rng.choice(self.cells, size=self.n, replace=False)]
        xs, ys = picks % self.width, picks // self.width
        jitter = uniform(rng, -0.05, 0.05, size=(self.n, 2))
        pos = np.column_stack([xs + 0.5, ys + 0.5]).astype(np.float64) + jitter
        heading = uniform(rng, -np.pi, np.pi, size=self.n)
        return pos, heading

    def _cell(self, p: np.ndarray) -> int:
        return kernels.cell_of(float(p[0]), float(p[1]), self.width, self.height, self.free_index)

    def set_bodies(self, pos: np.ndarray, heading: np.ndarray) -> None:
        """Put the bodies at given poses (tests: a checkpoint restores them with `load_state`) and sense again;
        cells are not cleaned."""
        self.pos[:] = pos
        self.heading[:] = heading
        self.cell[:] = [self._cell(p) for p in self.pos]
        self.near[:] = False
        self.dirt_here = self.dirt.at(self.cell, self.tick)
        self._sense()

    def set_active(self, index: int, active: bool) -> None:
        """Park a robot (it stops, is not sensed by others and blocks no one) or bring it back."""
        self.active[index] = active
        if not active:
            self.near[index, :] = False
            self.near[:, index] = False

    @property
    def zone_here(self) -> np.ndarray:
        return self.zone_of_free[self.cell]

    @property
    def met(self) -> list[list[int]]:
        out: list[list[int]] = [[] for _ in range(self.n)]
        for i, j in self.met_pairs[: self.met_count].tolist():
            out[i].append(j)
        return out

    # ----------------------------------------------------------------- tick
    def step(self, turn: np.ndarray, tool: np.ndarray) -> None:
        """Apply one turn rate and tool per robot (ignored for parked robots), then advance a tick."""
        s = self.scenario
        turn = np.ascontiguousarray(turn, dtype=np.float64)
        tool = np.ascontiguousarray(tool, dtype=np.int64)
        kernels.move_bodies(self.pos, self.heading, turn, self.active, s.omega_max, s.speed, s.radius,
                            self.width, self.height, self.free_index, self._target, self.collision)
        np.logical_and(self.active, ~self.collision, out=self.moving)
        self.tick += 1
        if self.tick == s.zone_switch_at:
            self._switch_zones()
        counting = 0 <= self.stats_from <= self.tick
        d = self.dirt
        kernels.clean_cells(self.pos, self.moving, tool, self.cell, self.tick, self.width, self.height,
                            self.free_index, self.zone_of_free, d.last_clean, d.cleaned_ever, d.table, d.cap,
                            self.dirt_here, self.reward, counting, self.window_cleanings,
                            self.window_interval_sum, self.window_interval_n)
        self._sense()

    def _switch_zones(self) -> None:
        z = self.zone_of_free
        sweep, vacuum = z == ZONE_SWEEP, z == ZONE_VACUUM
        z[sweep], z[vacuum] = ZONE_VACUUM, ZONE_SWEEP

    def _sense(self) -> None:
        s = self.scenario
        self.met_count = kernels.sense(self.pos, self.heading, self.active, s.meet_range, s.sense_range,
                                       self.near, self.quadrants, self.met_pairs)

    # ----------------------------------------------------------------- checkpoints
    STATE_ARRAYS = ("pos", "heading", "active", "cell", "collision", "moving", "reward", "dirt_here", "quadrants",
                    "near", "met_pairs", "zone_of_free", "window_cleanings", "window_interval_sum",
                    "window_interval_n")

    def state(self) -> dict[str, np.ndarray]:
        """The world's whole state as arrays: a world built from the same scenario and given this with
        `load_state` continues bit for bit like this one (a checkpoint)."""
        out = {f"world.{name}": getattr(self, name).copy() for name in self.STATE_ARRAYS}
        out["world.last_clean"] = self.dirt.last_clean.copy()
        out["world.cleaned_ever"] = self.dirt.cleaned_ever.copy()
        out["world.scalars"] = np.array([self.tick, self.met_count, self.stats_from, self.n], dtype=np.int64)
        return out

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        tick, met_count, stats_from, n = (int(v) for v in state["world.scalars"])
        if n != self.n:
            raise ValueError(f"a checkpoint of {n} robots loaded into a world of {self.n}")
        for name in self.STATE_ARRAYS:
            value = np.asarray(state[f"world.{name}"])
            target = getattr(self, name)
            if value.shape != target.shape:
                raise ValueError(f"checkpoint field {name} has shape {value.shape}, expected {target.shape}")
            target[...] = value
        self.dirt.last_clean[...] = state["world.last_clean"]
        self.dirt.cleaned_ever[...] = state["world.cleaned_ever"]
        self.tick, self.met_count, self.stats_from = tick, met_count, stats_from

    # ----------------------------------------------------------------- measures
    def total_dirt(self) -> float:
        d = self.dirt
        return kernels.total_dirt(d.last_clean, self.tick, d.table, d.cap)

    def zone_dirt(self) -> dict[str, float]:
        levels = self.dirt.levels(self.tick)
        sums = np.bincount(self.zone_of_free, weights=levels, minlength=3)
        return {"any": float(sums[ZONE_ANY]), "sweep": float(sums[ZONE_SWEEP]), "vacuum": float(sums[ZONE_VACUUM])}

    def dirt_grid(self) -> np.ndarray:
        """Dirt of every cell as a height x width grid (NaN on walls), for pictures."""
        grid = np.full(self.width * self.height, np.nan)
        grid[self.free_cells] = self.dirt.levels(self.tick)
        return grid.reshape(self.height, self.width)

    def start_revisit_window(self) -> None:
        """From the next tick on, count cleanings and the intervals between them, per cell."""
        self.stats_from = self.tick + 1

    def revisit_stats(self) -> dict[str, float]:
        n = self.window_interval_n
        have = n > 0
        per_cell = self.window_interval_sum[have] / n[have]
        return {
            "revisit_interval": float(per_cell.mean()) if per_cell.size else float("inf"),
            "never_cleaned_fraction": float((self.window_cleanings == 0).mean()),
        }
