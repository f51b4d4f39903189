"""Compiled per-tick loops of the world (numba). Plain loops over robots and cells: for the small
swarms of the paper, numpy's per-call overhead would dominate; for large ones, the pair loops
stay O(n^2) but without temporaries. Each function is deterministic and order-fixed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from worldsim.cachedirs import prepare_numba_cache

# before numba reads NUMBA_CACHE_DIR, at its import; named for the code compiled together (swarm.bank_kernels
# calls these kernels, and numba itself notices an edit of that file)
CACHE = prepare_numba_cache(Path(__file__).parent, [Path(__file__), Path(__file__).with_name("portable_math.py")])

from numba import njit  # noqa: E402
from numba.extending import register_jitable  # noqa: E402

from worldsim import portable_math as pm  # noqa: E402

# worldsim.portable_math compiled: each helper it calls is made callable from compiled code (its Python
# function left as it is, for robot processes, which never import numba), then the functions compiled
# from the same source give the same bits as in Python (no fast-math: IEEE order and rounding kept)
for _helper in (pm._exp_poly, pm._expm1_poly, pm._sin_poly, pm._cos_poly, pm.exp, pm.expm1):
    register_jitable(_helper)
exp = njit(cache=CACHE)(pm.exp)
tanh = njit(cache=CACHE)(pm.tanh)
sincos = njit(cache=CACHE)(pm.sincos)  # the world's, and the brain's (not the C library's sin and cos)

TWO_PI = 2.0 * math.pi


@njit(cache=CACHE)
def cell_of(x: float, y: float, width: int, height: int, free_index: np.ndarray) -> int:
    """Free-cell index under (x, y); -1 outside the arena or on a wall."""
    if x < 0.0 or y < 0.0:
        return -1
    cx, cy = int(x), int(y)
    if cx >= width or cy >= height:
        return -1
    return free_index[cy * width + cx]


@njit(cache=CACHE)
def move_bodies(pos, heading, turn, active, omega_max, speed, radius, width, height, free_index,
                target, blocked):
    """Turn, then move `speed` ahead unless the move leaves the arena, enters a wall, or comes
    within 2*radius of another body's current or proposed position (then stay: a collision)."""
    n = pos.shape[0]
    for i in range(n):
        blocked[i] = False
        target[i, 0], target[i, 1] = pos[i, 0], pos[i, 1]
        if not active[i]:
            continue
        t = turn[i]
        if not math.isfinite(t):
            t = 0.0
        t = min(max(t, -omega_max), omega_max)
        h = heading[i] + t
        h = (h + math.pi) % TWO_PI - math.pi
        heading[i] = h
        sin_h, cos_h = sincos(h)
        px = pos[i, 0] + speed * cos_h
        py = pos[i, 1] + speed * sin_h
        if px < radius or px > width - radius or py < radius or py > height - radius:
            blocked[i] = True
        elif cell_of(px, py, width, height, free_index) < 0:
            blocked[i] = True
        else:
            target[i, 0], target[i, 1] = px, py
    limit = (2.0 * radius) * (2.0 * radius)
    clash = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        if not active[i] or blocked[i]:
            continue
        for j in range(n):
            if j == i or not active[j]:
                continue
            dx, dy = target[i, 0] - pos[j, 0], target[i, 1] - pos[j, 1]
            ex, ey = target[i, 0] - target[j, 0], target[i, 1] - target[j, 1]
            if dx * dx + dy * dy < limit or ex * ex + ey * ey < limit:
                clash[i] = True
                break
    for i in range(n):
        if clash[i]:
            blocked[i] = True
        if not blocked[i]:
            pos[i, 0], pos[i, 1] = target[i, 0], target[i, 1]


@njit(cache=CACHE)
def clean_cells(pos, moving, tool, cell, tick, width, height, free_index, zone_of_free, last_clean,
                cleaned_ever, table, cap, dirt_here, reward, count_revisits, window_cleanings,
                window_interval_sum, window_interval_n):
    """A robot that moved into a new cell cleans it when its tool fits the zone (zone 0: any
    tool); two robots entering one cell in one tick: the lower index cleans it. `dirt_here` is
    the cell's dirt before this tick's cleaning."""
    n = pos.shape[0]
    entered = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        c = cell_of(pos[i, 0], pos[i, 1], width, height, free_index)
        entered[i] = moving[i] and c != cell[i]
        cell[i] = c
        age = tick - last_clean[c]
        dirt_here[i] = table[min(age, cap)]
        reward[i] = 0.0
    for i in range(n):
        if not entered[i]:
            continue
        c = cell[i]
        z = zone_of_free[c]
        if z != 0 and z != tool[i]:
            continue
        if last_clean[c] == tick:
            continue
        reward[i] = dirt_here[i]
        if count_revisits:
            window_cleanings[c] += 1
            if cleaned_ever[c]:
                window_interval_sum[c] += tick - last_clean[c]
                window_interval_n[c] += 1
        last_clean[c] = tick
        cleaned_ever[c] = True


@njit(cache=CACHE)
def sense(pos, heading, active, meet_range, sense_range, near, quadrants, met_pairs):
    """Quadrant counts of robots within sense range (relative to heading, anticlockwise from
    ahead: front-left, back-left, back-right, front-right) and the pairs (i, j) that came within
    meeting range this tick, in row-major order. Returns the number of such pairs."""
    n = pos.shape[0]
    meet2, sense2 = meet_range * meet_range, sense_range * sense_range
    count = 0
    for i in range(n):
        for q in range(4):
            quadrants[i, q] = 0
        if not active[i]:
            for j in range(n):
                near[i, j] = False
            continue
        s, c = sincos(heading[i])
        for j in range(n):
            if j == i or not active[j]:
                near[i, j] = False
                continue
            dx, dy = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1]
            d2 = dx * dx + dy * dy
            is_near = d2 <= meet2
            if is_near and not near[i, j]:
                met_pairs[count, 0], met_pairs[count, 1] = i, j
                count += 1
            near[i, j] = is_near
            if d2 <= sense2:
                ahead = dx * c + dy * s >= 0.0
                left = dy * c - dx * s >= 0.0
                if ahead:
                    quadrants[i, 0 if left else 3] += 1
                else:
                    quadrants[i, 1 if left else 2] += 1
    return count


@njit(cache=CACHE)
def total_dirt(last_clean, tick, table, cap):
    total = 0.0
    for c in range(last_clean.shape[0]):
        total += table[min(tick - last_clean[c], cap)]
    return total
