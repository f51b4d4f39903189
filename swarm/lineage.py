"""A run's births, held in a few flat arrays rather than an object each.

A robot keeps its whole lineage in memory: its saves name births in its births.log (swarm.births_log),
and a log deleted under it is written again whole from here. As a list of `Birth` objects that took
about 365 bytes a birth (an object, its dict, a tuple and two strings): a megabyte a day at 20 Hz, and
more in the allocator's fragments, for as long as the robot runs. Here a birth is three integers, two
offsets and its parents' names as UTF-8, about 60 bytes.
"""

from __future__ import annotations

import operator
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import overload


@dataclass(frozen=True)
class Birth:
    tick: int
    robot: int
    generation: int
    parents: tuple[str, str]


class Lineage(Sequence[Birth]):
    """Births in order, appended one at a time; indexing gives a `Birth`, slicing a `Lineage`."""

    __slots__ = ("_ints", "_names", "_ends")

    def __init__(self, births: Iterable[Birth] = ()) -> None:
        self._ints = array("q")  # tick, robot, generation: three a birth
        self._names = bytearray()  # every birth's two parents' names, one after the other
        self._ends = array("q")  # where each birth's first and second name end in _names: two a birth
        for b in births:
            self.append(b)

    def append(self, birth: Birth) -> None:
        """ValueError for a birth that is not one (names that are not strings, numbers that are not integers)."""
        if not all(isinstance(name, str) for name in birth.parents) or len(birth.parents) != 2:
            raise ValueError(f"a birth's parents are two names, not {birth.parents!r:.80}")
        try:  # numpy's integers too, as a bank's arrays give them
            numbers = [operator.index(n) for n in (birth.tick, birth.robot, birth.generation)]
        except TypeError:
            raise ValueError(f"a birth's tick, robot and generation are integers: {birth!r:.120}") from None
        first, second = (name.encode("utf-8", "surrogatepass") for name in birth.parents)
        self._ints.extend(numbers)
        self._names += first
        middle = len(self._names)
        self._names += second
        self._ends.extend((middle, len(self._names)))

    def __len__(self) -> int:
        return len(self._ints) // 3

    @overload
    def __getitem__(self, index: int) -> Birth: ...
    @overload
    def __getitem__(self, index: slice) -> Lineage: ...

    def __getitem__(self, index: int | slice) -> Birth | Lineage:
        if isinstance(index, slice):
            start, stop, step = index.indices(len(self))
            if step != 1:
                return Lineage(self._birth(i) for i in range(start, stop, step))
            return self._span(start, max(start, stop))
        n = len(self)
        if not -n <= index < n:
            raise IndexError("lineage index out of range")
        return self._birth(index % n)

    def __iter__(self) -> Iterator[Birth]:
        return (self._birth(i) for i in range(len(self)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, str | bytes):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]  # mutable, as a list

    def __repr__(self) -> str:
        return f"Lineage({list(self)!r})"

    def _span(self, start: int, stop: int) -> Lineage:
        """Births start..stop-1, copied array by array."""
        out = Lineage()
        first = self._ends[2 * start - 1] if start else 0
        out._ints = self._ints[3 * start : 3 * stop]
        out._names = self._names[first : self._ends[2 * stop - 1] if stop else 0]
        out._ends = array("q", (end - first for end in self._ends[2 * start : 2 * stop]))
        return out

    def _birth(self, i: int) -> Birth:
        start = self._ends[2 * i - 1] if i else 0
        middle, end = self._ends[2 * i], self._ends[2 * i + 1]
        first = self._names[start:middle].decode("utf-8", "surrogatepass")
        second = self._names[middle:end].decode("utf-8", "surrogatepass")
        tick, robot, generation = self._ints[3 * i : 3 * i + 3]
        return Birth(tick, robot, generation, (first, second))
