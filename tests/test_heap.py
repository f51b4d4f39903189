"""Giving freed heap memory back (swarm/heap.py), and the counters the nodes report being documented."""

from __future__ import annotations

import asyncio
import re
import threading
from pathlib import Path

import pytest
from memnodes import lone_robot
from test_node_rules import world_node

from swarm import heap
from worldsim.scenario import Scenario

PROTOCOL = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
needs_trim = pytest.mark.skipif(not heap.can_trim(), reason="this C library has no malloc_trim")


def churn_in_a_thread(keep: list[bytearray]) -> None:
    """About 48 MB of 60 KB blocks in a thread's heap, each followed by a small block that stays: freed,
    the big ones are holes in the middle of the heap, which free() keeps resident and a trim gives back."""
    def work() -> None:
        fill = b"\x01" * 60_000
        big = []
        for _ in range(800):
            big.append(bytearray(fill))  # written, so resident (a calloc'd block could stay untouched)
            keep.append(bytearray(b"\x02" * 200))
        del big

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()


@needs_trim
def test_a_trim_gives_back_the_memory_freed_in_the_middle_of_the_heap() -> None:
    keep: list[bytearray] = []
    churn_in_a_thread(keep)
    freed = heap.trim()
    assert freed is not None and freed > 20, f"a trim gave back {freed} MB of about 48 freed"
    assert heap.trim() < 5  # a second one finds next to nothing
    assert len(keep) == 800  # what was kept is still there


@needs_trim
def test_keep_trimmed_reports_each_trim_until_cancelled() -> None:
    trims: list[float] = []

    async def go() -> None:
        task = asyncio.create_task(heap.keep_trimmed(every=0.01, on_trim=trims.append))
        await asyncio.sleep(0.2)  # about 20 periods of 0.01 s; a loaded machine makes fewer, never none
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        count = len(trims)
        await asyncio.sleep(0.05)
        assert len(trims) == count  # none after the cancel

    asyncio.run(go())
    assert len(trims) >= 2 and all(t >= 0.0 for t in trims)


def test_a_robot_and_a_world_count_what_their_trims_gave_back(clean: Scenario) -> None:
    robot, _ = lone_robot(clean, world_timeout=60)
    world = world_node(clean, robots=1)
    robot._count_trimmed(1.5)
    world._count_trimmed(0.25)
    robot._count_trimmed(0.0)
    assert robot.counters["heap_trimmed_kb"] == 1536 and world.counters["heap_trimmed_kb"] == 256


def test_every_counter_of_a_robot_and_of_the_world_has_a_line_in_the_protocol(clean: Scenario) -> None:
    documented = set(re.findall(r"^\| `([a-z_]+)`(?:, `([a-z_]+)`)?", PROTOCOL.read_text(), re.M))
    names = {name for pair in documented for name in pair if name}
    robot, _ = lone_robot(clean, world_timeout=60)
    world = world_node(clean, robots=1)
    assert set(robot.counters) - names == set()
    assert set(world.counters) - names == set()
