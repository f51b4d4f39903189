"""`python -m swarm.injector`: malformed input on every key a process reads, paced and counted.

    python -m swarm.injector --swarm NAME --target world --target r00 --count 10000 --seed 1 -e tcp/HOST:PORT

--target world: on every act key the world subscribes to (each live robot's, and a few unknown
robots'), garbage of every kind (swarm.malformed), acts with another robot's id or for a tick no
world sent, good acts for unknown robots; and liveliness tokens on robot keys with a bad id.
--target rNN: garbage on its sense key and on the control key (every robot reads it), genome
queries to its queryable with bad selector parameters, and bad replies to its own genome queries:
a queryable on every other robot's genome key (every robot's, with several robot targets) answers
each robot's query with malformed public states (so every robot asking those peers gets them).

Each key gets --count payloads at --rate a second, with blocking puts, so Zenoh drops nothing and
the bounded inboxes (a robot's frame and control inboxes hold 16) only drop, and count, what
arrives while a process is stalled for longer than 16 / rate seconds. At the end it prints, as
JSON, what it sent on each key and by kind, and the rejections each process should have counted.
"""

from __future__ import annotations

import argparse
import heapq
import json
import queue
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm import malformed, wire
from swarm.argtypes import non_negative_int, positive_float, positive_int, seed, swarm_name
from swarm.zenoh_config import add_zenoh_arguments, config_from_args, tune_runtime
from swarm.zenoh_transport import ZenohTransport

tune_runtime()  # before zenoh is imported: the runtime reads its settings once
import zenoh  # noqa: E402  (the injector talks Zenoh itself: blocking puts, raw queries)

BLOCK = zenoh.CongestionControl.BLOCK  # puts wait for room in Zenoh's queues rather than drop a payload

UNKNOWN_ROBOTS = ("u0", "r9999", "zz_top")  # act keys of robots no swarm of ours has
LIVE_TOKENS = 4  # bad tokens alive at once: each lives ~LIVE_TOKENS / rate seconds, long enough to be seen
QUERY_WINDOW = 16  # bad genome queries in flight at once (a robot answers each on the receive thread it comes in on)
QUERY_TIMEOUT = 5.0  # seconds; a robot answers a bad query with an error reply in milliseconds
LINGER = 1.0  # seconds after the last payload before closing, so nothing in flight is cut off
# seconds with no query at all on the fake queryables before the injector stops waiting for them: the
# robots' meetings drive those replies, and a swarm that ended (or never meets) would leave it waiting for
# --max-seconds; a 20-robot swarm meets several times a second
REPLY_IDLE = 20.0


@dataclass
class Stream:
    """One key's paced stream: `send()` puts one bad payload and names its kind (None: try again later)."""

    key: str
    what: str  # put, query or token
    send: Callable[[], str | None]
    count: int
    sent: int = 0
    kinds: Counter = field(default_factory=Counter)


@dataclass
class Fake:
    """A queryable on a peer's genome key that answers robots' queries with malformed public states."""

    key: str
    maker: malformed.Maker
    count: int
    sent: int = 0
    queries: int = 0
    kinds: Counter = field(default_factory=Counter)


class Injector:
    def __init__(self, transport: ZenohTransport, args: argparse.Namespace):
        self.t, self.args = transport, args
        self.keys = wire.Keys(args.swarm)
        self.rng = np.random.default_rng(args.seed)
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        self.alive: set[str] = set()
        self.world_alive = False
        self.streams: list[Stream] = []
        self.fakes: dict[str, Fake] = {}
        self.query_replies: Counter = Counter()
        self._window = threading.BoundedSemaphore(QUERY_WINDOW)
        self._fake_queries: queue.SimpleQueue = queue.SimpleQueue()
        self._tokens: deque[Any] = deque()
        self._handles: list[Any] = []
        self._queryables: list[Any] = []  # left to the session's close: see close()
        self._publishers: list[Any] = []

    # ----------------------------------------------------------------- discovery
    def discover(self) -> list[str]:
        """The live robots, once every target is up (and --robots of them, when given)."""
        k = self.keys

        def seen(key: str, alive: bool) -> None:
            with self.lock:
                if key == k.alive_world:
                    self.world_alive = alive
                    return
                try:
                    rid = k.robot_of(key)
                except wire.WireError:
                    return
                (self.alive.add if alive else self.alive.discard)(rid)

        self._handles += [self.t.liveliness(k.alive_robots, seen), self.t.liveliness(k.alive_world, seen)]
        end = time.monotonic() + self.args.discover_timeout
        while time.monotonic() < end and not self.stopping.is_set():
            with self.lock:
                robots, world = set(self.alive), self.world_alive
            if all(world if t == "world" else t in robots for t in self.args.target) and \
                    len(robots) >= (self.args.robots or 1):
                return sorted(robots)
            time.sleep(0.05)
        raise SystemExit(f"injector: targets {self.args.target} not all alive after {self.args.discover_timeout}s "
                         f"(robots seen: {sorted(self.alive)}, world: {self.world_alive})")

    def genes_of(self, robots: list[str]) -> int:
        """The genome length, from one robot's public state (asked before any fake answers)."""
        for rid in robots:
            for r in self.t.get(self.keys.genome(rid), 2.0):
                if r.ok is not None:
                    return wire.decode_public(r.ok).genome.size
        from swarm.genome import GenomeLayout

        return GenomeLayout().size

    # ----------------------------------------------------------------- the plan
    def plan(self, robots: list[str]) -> None:
        k, n, rng = self.keys, self.args.count, self.rng
        robot_targets = [t for t in self.args.target if t != "world"]
        if "world" in self.args.target:
            for rid in robots + list(UNKNOWN_ROBOTS):
                self._put_stream(k.act(rid), malformed.act_maker(rng, rid, known=rid in robots))
            self.streams.append(Stream(k.alive_robots, "token", self._token_sender(), n))
        if robot_targets:
            self._put_stream(k.control, malformed.control_maker(rng))
        for rid in robot_targets:
            self._put_stream(k.sense(rid), malformed.sense_maker(rng, rid))
            self.streams.append(Stream(k.genome(rid), "query", self._query_sender(rid), n))
        if robot_targets:
            genes = self.genes = self.genes_of(robots)
            for peer in robots:
                if peer in robot_targets and len(robot_targets) == 1:
                    continue  # the target asks its peers, not itself
                fake = Fake(k.genome(peer), malformed.public_maker(rng, peer, genes), n)
                self.fakes[peer] = fake
                handler = zenoh.handlers.Callback(self._fake_queue(fake), indirect=False)
                # declared complete: Zenoh's default query target would then ask this one alone (robots ask ALL)
                self._queryables.append(self.t.session.declare_queryable(fake.key, handler, complete=True))
            threading.Thread(target=self._answer_fakes, daemon=True).start()

    def _put_stream(self, key: str, maker: malformed.Maker) -> None:
        pub = self.t.session.declare_publisher(key, congestion_control=BLOCK)  # none dropped on our side
        self._publishers.append(pub)
        put = pub.put

        def send() -> str:
            kind, raw = maker.make()
            put(raw)
            return kind

        self.streams.append(Stream(key, "put", send, self.args.count))

    def _token_sender(self) -> Callable[[], str]:
        """Tokens on --token-keys bad keys in turn. Each process keeps about 1 KB for every distinct key
        it has ever seen a token on (eclipse-zenoh 1.10), so unboundedly many keys would measure that, not
        our handling of bad ones. No two live tokens share a key: Zenoh reports one appearance per key."""
        pool = [self.keys.alive_robot(malformed.bad_robot_chunk(self.rng, i)) for i in range(self.args.token_keys)]
        serial = iter(range(10**12))

        def send() -> str:
            self._tokens.append(self.t.token(pool[next(serial) % len(pool)]))
            while len(self._tokens) > LIVE_TOKENS:
                self._tokens.popleft().close()
            return "bad_robot_key"

        return send

    def _query_sender(self, rid: str) -> Callable[[], str | None]:
        key = self.keys.genome(rid)

        def on_reply(r: Any) -> None:
            with self.lock:
                self.query_replies[(rid, "ok" if r.ok is not None else "err")] += 1

        def send() -> str | None:
            if not self._window.acquire(blocking=False):
                return None
            try:
                self.t.query(f"{key}?{malformed.bad_parameters(self.rng)}", QUERY_TIMEOUT, on_reply,
                             self._window.release)
            except Exception:
                self._window.release()
                raise
            return "bad_parameters"

        return send

    # ----------------------------------------------------------------- fake peers
    def _fake_queue(self, fake: Fake) -> Callable[[Any], None]:
        return lambda q: self._fake_queries.put((fake, q))  # on a Zenoh thread: hand it on, nothing more

    def _answer_fakes(self) -> None:
        """Answer every well-formed (robot) query with up to --replies-per-query bad states; ours get none."""
        while True:
            fake, q = self._fake_queries.get()
            try:
                try:
                    tick = wire.parse_query_tick(str(q.parameters))
                except wire.WireError:
                    tick = None
                budget = min(self.args.replies_per_query, fake.count - fake.sent) if tick is not None else 0
                if budget > 0:
                    fake.queries += 1
                for _ in range(budget):
                    kind, raw = fake.maker.make()
                    q.reply(q.key_expr, raw)
                    fake.sent += 1
                    fake.kinds[kind] += 1
            except Exception as exc:  # a query that timed out meanwhile: the asker no longer wants replies
                print(f"injector: reply on {fake.key} failed: {exc}", file=sys.stderr)
            finally:
                q.drop()  # the last reply: the asker's get returns once every queryable is done

    # ----------------------------------------------------------------- run
    def run(self) -> dict[str, Any]:
        started = time.monotonic()
        deadline = started + self.args.max_seconds
        robots = self.discover()
        self.plan(robots)
        interval = 1.0 / self.args.rate
        due = [(started, i) for i in range(len(self.streams))]
        heapq.heapify(due)
        while due and not self.stopping.is_set() and time.monotonic() < deadline:
            when, i = heapq.heappop(due)
            pause = when - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            s = self.streams[i]
            kind = s.send()
            if kind is not None:
                s.sent += 1
                s.kinds[kind] += 1
            if s.sent < s.count:
                heapq.heappush(due, (max(when + interval, time.monotonic()), i))  # late: no catching up in a burst
        while self._tokens:
            self._tokens.popleft().close()
        asked, asked_at = -1, time.monotonic()
        while (not self.stopping.is_set() and time.monotonic() < deadline
               and any(f.sent < f.count for f in self.fakes.values())):
            time.sleep(0.1)  # the robots' own queries drive the bad replies
            now_asked = sum(f.queries for f in self.fakes.values())
            if now_asked != asked:
                asked, asked_at = now_asked, time.monotonic()
            elif time.monotonic() - asked_at > REPLY_IDLE:
                print(f"injector: no robot asked the fake queryables for {REPLY_IDLE:.0f} s (has the swarm "
                      "ended?); reporting what was sent", file=sys.stderr)
                break
        time.sleep(LINGER)
        for _ in range(QUERY_WINDOW):  # every bad query answered or timed out
            self._window.acquire(timeout=QUERY_TIMEOUT)
        return self.report(robots, time.monotonic() - started)

    def report(self, robots: list[str], seconds: float) -> dict[str, Any]:
        k = self.keys
        keys = {s.key: {"what": s.what, "sent": s.sent, "kinds": dict(s.kinds)} for s in self.streams}
        for f in self.fakes.values():
            keys[f.key + "#replies"] = {"what": "reply", "sent": f.sent, "queries": f.queries, "kinds": dict(f.kinds)}
        sent = {s.key: s.sent for s in self.streams}
        expected: dict[str, dict[str, int]] = {}
        if "world" in self.args.target:
            expected["world"] = {"act": sum(s.sent for s in self.streams if s.key.endswith("/act")),
                                 "alive": sent[k.alive_robots]}
        if k.control in sent:
            for rid in robots:  # every robot reads the control key
                expected[rid] = {"control": sent[k.control]}
        for rid in (t for t in self.args.target if t != "world"):
            expected[rid].update(sense=sent[k.sense(rid)], genome_query=sent[k.genome(rid)])
        with self.lock:
            replies = {f"{rid}:{what}": n for (rid, what), n in sorted(self.query_replies.items())}
        return {"swarm": self.args.swarm, "seed": self.args.seed, "targets": self.args.target, "robots": robots,
                "count": self.args.count, "rate": self.args.rate, "seconds": round(seconds, 2),
                "complete": all(v["sent"] >= self.args.count for v in keys.values()),
                "keys": keys, "expected_rejections": expected,
                "public_replies_sent": sum(f.sent for f in self.fakes.values()), "bad_query_replies": replies}

    def close(self) -> None:
        """Undeclare all but the fake queryables. With eclipse-zenoh 1.10, a peer that undeclares a
        queryable on a key another peer also serves and then closes its session leaves a stale route
        behind: every later query on that key waits out its full timeout. Closing the session alone
        removes them cleanly."""
        for h in reversed(self._handles):
            h.close()
        for pub in self._publishers:
            pub.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m swarm.injector", description=__doc__.split("\n\n")[0])
    p.add_argument("--swarm", type=swarm_name, default="default", help="swarm name (the key prefix asico/<swarm>/)")
    p.add_argument("--target", action="append", required=True, metavar="world|rNN",
                   help="a process to feed bad input (repeatable)")
    p.add_argument("--count", type=positive_int, default=10_000, help="bad payloads on each key (default 10000)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the payload stream")
    p.add_argument("--rate", type=positive_float, default=50.0, help="payloads a second on each key (default 50)")
    p.add_argument("--replies-per-query", type=non_negative_int, default=20,
                   help="bad replies a fake peer sends to each genome query a robot makes (default 20)")
    p.add_argument("--token-keys", type=positive_int, default=100,
                   help=f"distinct bad liveliness keys, used in turn (more than {LIVE_TOKENS}; default 100)")
    p.add_argument("--robots", type=non_negative_int, default=0, help="wait until this many robots are alive")
    p.add_argument("--discover-timeout", type=positive_float, default=60.0, help="seconds to wait for the targets")
    p.add_argument("--max-seconds", type=positive_float, default=3600.0, help="stop after this long, sent or not")
    add_zenoh_arguments(p, dials_every_peer=True)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bad = [t for t in args.target if t != "world" and not wire.ROBOT_ID.match(t)]
    if bad or args.count < 0 or args.rate <= 0 or args.replies_per_query < 1 or args.token_keys <= LIVE_TOKENS:
        print(f"injector: bad arguments ({', '.join(bad) or 'count, rate, replies or token keys'})", file=sys.stderr)
        return 2
    transport = ZenohTransport(config_from_args(args))
    injector = Injector(transport, args)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: injector.stopping.set())
    try:
        report = injector.run()
    finally:
        injector.close()
        transport.close()
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
