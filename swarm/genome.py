"""The genome: one flat float vector, every gene with its own range.

Layout (K RBF centres over D inputs): centres K*D, log inverse widths K, output weights K, output
bias 1, memory length 1, tool 1, affinity exponent 1. Every gene is real-valued so that crossover,
mutation and affinity treat them alike; the integer and categorical genes are read by rounding
(memory length) or thresholding (tool) when the genome is decoded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldsim.portable_math import exp_array, log, uniform
from worldsim.scenario import TOOL_SWEEP, TOOL_VACUUM

INPUTS = (
    "robots_front_left", "robots_back_left", "robots_back_right", "robots_front_right",
    "memory_module", "memory_angle_sin", "memory_angle_cos",
    "dirt", "x", "y", "collision", "zone",
)


@dataclass(frozen=True)
class GenomeLayout:
    centres: int = 6
    memory_max: int = 32
    inputs: int = len(INPUTS)

    @property
    def size(self) -> int:
        return self.centres * self.inputs + 2 * self.centres + 4

    def _offsets(self) -> dict[str, slice]:
        k, d = self.centres, self.inputs
        o = {"centres": slice(0, k * d)}
        o["log_inv_width"] = slice(k * d, k * d + k)
        o["weights"] = slice(k * d + k, k * d + 2 * k)
        base = k * d + 2 * k
        o["bias"], o["memory"] = slice(base, base + 1), slice(base + 1, base + 2)
        o["tool"], o["affinity"] = slice(base + 2, base + 3), slice(base + 3, base + 4)
        return o

    @property
    def slices(self) -> dict[str, slice]:
        return self._offsets()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.empty(self.size), np.empty(self.size)
        ranges = {
            "centres": (-0.2, 1.2),  # inputs are normalised to [0, 1]
            "log_inv_width": (log(0.5), log(50.0)),
            "weights": (-3.0, 3.0),
            "bias": (-3.0, 3.0),
            "memory": (1.0, float(self.memory_max)),
            "tool": (0.0, 1.0),
            "affinity": (0.0, 10.0),
        }
        for name, sl in self.slices.items():
            lo[sl], hi[sl] = ranges[name]
        return lo, hi


class Genomes:
    """Bounds and decoding for a layout; decoded parameters are arrays with one row per robot."""

    def __init__(self, layout: GenomeLayout):
        self.layout = layout
        self.lo, self.hi = layout.bounds()
        self.span = self.hi - self.lo
        self.sl = layout.slices

    def random(self, rng: np.random.Generator) -> np.ndarray:
        return uniform(rng, self.lo, self.hi)

    def clip(self, g: np.ndarray) -> np.ndarray:
        return np.clip(g, self.lo, self.hi)

    def centres(self, g: np.ndarray) -> np.ndarray:
        return g[..., self.sl["centres"]].reshape(*g.shape[:-1], self.layout.centres, self.layout.inputs)

    def inv_width(self, g: np.ndarray) -> np.ndarray:
        return exp_array(g[..., self.sl["log_inv_width"]])

    def weights(self, g: np.ndarray) -> np.ndarray:
        return g[..., self.sl["weights"]]

    def bias(self, g: np.ndarray) -> np.ndarray:
        return g[..., self.sl["bias"]][..., 0]

    def memory(self, g: np.ndarray) -> np.ndarray:
        return np.rint(g[..., self.sl["memory"]][..., 0]).astype(np.int64)

    def tool(self, g: np.ndarray) -> np.ndarray:
        return np.where(g[..., self.sl["tool"]][..., 0] < 0.5, TOOL_SWEEP, TOOL_VACUUM)

    def affinity_exponent(self, g: np.ndarray) -> np.ndarray:
        return g[..., self.sl["affinity"]][..., 0]
