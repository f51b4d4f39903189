"""A run's births held compactly (swarm.lineage): the same births back, in order, in a fraction of the memory."""

import tracemalloc

import numpy as np
import pytest

from swarm.lineage import Birth, Lineage


def births(n: int) -> list[Birth]:
    # names as a robot's are, and the odd ones a peer may send (a tab, a newline, non-ASCII): all come back
    return [Birth(10 * i, i % 7, i + 1, (f"r{i % 3}.{i}", f"r{i % 5}.x\t{i}\né")) for i in range(n)]


def test_a_lineage_gives_back_every_birth_in_order() -> None:
    made = births(300)
    lineage = Lineage(made)
    assert len(lineage) == 300 and list(lineage) == made and lineage == made
    assert lineage[0] == made[0] and lineage[-1] == made[-1] and lineage[123] == made[123]
    with pytest.raises(IndexError):
        lineage[300]


@pytest.mark.parametrize("start, stop, step", [(0, 0, None), (0, 5, None), (3, 17, None), (299, 300, None),
                                               (200, 100, None), (-3, None, None), (None, None, 3), (50, 10, -2)])
def test_a_slice_of_a_lineage_is_the_slice_of_its_births(start: int | None, stop: int | None,
                                                         step: int | None) -> None:
    made = births(300)
    part = Lineage(made)[start:stop:step]
    assert isinstance(part, Lineage) and part == made[start:stop:step]
    part.append(made[0])  # a slice is a lineage of its own, to go on from
    assert part == [*made[start:stop:step], made[0]]


def test_a_birth_that_is_not_one_is_refused() -> None:
    lineage = Lineage(births(2))
    for bad in (Birth(1, 0, 1, ("r0.0", 5)), Birth(1.5, 0, 1, ("a", "b")), Birth(1, 0, 1, ("a",))):  # type: ignore
        with pytest.raises(ValueError):
            lineage.append(bad)
    assert lineage == births(2)  # nothing of a refused birth stays
    lineage.append(Birth(np.int64(7), np.int32(1), np.int64(2), ("a", "b")))  # a bank's integers are integers
    assert lineage[-1] == Birth(7, 1, 2, ("a", "b")) and type(lineage[-1].tick) is int


def test_a_lineage_takes_under_a_quarter_of_the_memory_of_a_list_of_births() -> None:
    """A robot keeps every birth of its run: about 310 bytes a birth as objects (365 in a robot), a megabyte a
    day at 20 Hz; here about 60."""
    def made() -> list[Birth]:  # as a robot makes them: new names each
        return [Birth(i, 3, i, (f"r3.{i}", f"r{i % 20}.{i // 7}")) for i in range(20000)]

    tracemalloc.start()
    try:
        as_list = made()
        list_bytes = tracemalloc.get_traced_memory()[0]
        lineage = Lineage(as_list)
        del as_list
        lineage_bytes = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert len(lineage) == 20000 and lineage_bytes / 20000 < 80 and lineage_bytes * 4 < list_bytes, \
        (lineage_bytes / 20000, list_bytes / 20000)
