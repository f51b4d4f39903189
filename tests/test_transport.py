"""The transport's queues and key matching (swarm.transport), without a network."""

import asyncio
import threading

import pytest

from swarm.transport import Inbox, ThreadInbox, key_matches


def test_a_full_inbox_drops_its_oldest_item_and_counts_it() -> None:
    """As ThreadInbox does (tests/test_nodes_memory.py): the newest frames are those worth acting on."""
    async def scenario() -> tuple[int, list[int]]:
        inbox = Inbox(asyncio.get_running_loop(), maxsize=3)
        inbox.put_many([0, 1, 2, 3, 4])
        return inbox.dropped, [await inbox.get() for _ in range(3)]

    assert asyncio.run(scenario()) == (2, [2, 3, 4])


def test_an_inbox_hands_items_pushed_from_another_thread_to_a_waiting_get() -> None:
    async def scenario() -> list[str]:
        inbox = Inbox(asyncio.get_running_loop(), maxsize=3)
        pusher = threading.Thread(target=lambda: [inbox.push_threadsafe(x) for x in "ab"])
        pusher.start()
        # 5 s: far past the few ms a thread's push takes to reach the loop; only a lost item waits this long
        got = [await asyncio.wait_for(inbox.get(), 5.0) for _ in range(2)]
        pusher.join(5.0)
        assert inbox.dropped == 0
        return got

    assert asyncio.run(scenario()) == ["a", "b"]


def test_a_thread_inbox_wait_says_true_or_false_not_its_queue() -> None:
    """wait() returned what Condition.wait_for gives, the inbox's own deque: a caller keeping the answer saw it
    turn false once the item was taken (it is the queue), and `is True` / `is False` never held."""
    inbox = ThreadInbox(maxsize=3)
    assert inbox.wait(0.0) is False
    inbox.push_threadsafe("frame")
    ready = inbox.wait(0.0)
    assert inbox.pop() == "frame"
    assert ready is True


@pytest.mark.parametrize("expr,key,matches", [
    ("a/**", "a", True),  # ** is any number of chunks, none too
    ("a/**", "a/b/c", True),
    ("a/*", "a", False),  # * is exactly one
    ("a/*", "a/b", True),
    ("a/*", "a/b/c", False),
    ("**/c", "a/b/c", True),
    ("a/b", "a/c", False),
])
def test_key_matching_follows_zenoh_for_the_forms_used_here(expr: str, key: str, matches: bool) -> None:
    assert key_matches(expr, key) is matches
