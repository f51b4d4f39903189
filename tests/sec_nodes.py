"""A child process of the secured-network tests (tests/sec_peer.py or `swarm`) and the JSON events it
prints, with the predicates that pick events out; tests/test_security.py uses them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# A sample crosses loopback in well under 10 ms on an idle machine (measured when the tests were written);
# this is for 2 busy shared cores.
DELIVERY_S = 10.0  # the positive control: first sample, reply or link


class Node:
    """One child process and the JSON events it prints, read by a thread as they come."""

    def __init__(self, name: str, argv: list[str]) -> None:
        self.name = name
        self.events: list[dict[str, Any]] = []
        self._cv = threading.Condition()
        self.started = time.monotonic()
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True, cwd=ROOT)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                event = {"ev": "text", "line": line.rstrip()}
            if not isinstance(event, dict):
                event = {"ev": "text", "line": line.rstrip()}
            with self._cv:
                self.events.append(event)
                self._cv.notify_all()

    def count(self, pred: Callable[[dict[str, Any]], bool]) -> int:
        with self._cv:
            return sum(1 for e in self.events if pred(e))

    def wait(self, pred: Callable[[dict[str, Any]], bool], what: str, timeout: float = DELIVERY_S,
             n: int = 1) -> list[dict[str, Any]]:
        """The first n events that match, or an AssertionError that shows what the child said."""
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                hits = [e for e in self.events if pred(e)]
                if len(hits) >= n:
                    return hits[:n]
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{self.name}: no {what} after {timeout}s; it said {self.events[-8:]}")
                self._cv.wait(left)

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(5)


def ready(e: dict[str, Any]) -> bool:
    return e["ev"] == "ready"


def sample(key: str, sender: str) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e["ev"] == "sample" and e["key"] == key and e["payload"].split("#")[0] == sender


def reply(key: str, sender: str) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e["ev"] == "reply" and e["key"] == key and e["payload"] == sender


def matching(key: str) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e["ev"] == "matching" and e["key"] == key and e["on"]


def linked(e: dict[str, Any]) -> bool:
    return e["ev"] == "peers" and e["n"] > 0
