"""The Transport over Zenoh (eclipse-zenoh 1.10); swarm/zenoh_config.py turns the standard flags
into the config it opens a session with.

Callbacks are `Callback(..., indirect=False)`: they run on Zenoh's receive threads. Most copy bytes
out and hand them on (see transport.Inbox); a robot's frame and genome-query callbacks do the
tick's work there, with puts, replies and callback-handler queries but never a wait for anything
that must come over a link (README, "Where the tick's work runs").
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any

from swarm.links import DialTargets
from swarm.transport import AliveCallback, Closeable, Query, QueryCallback, Reply, SampleCallback, Transport
from swarm.zenoh_config import ZenohConfigError, zenoh_message


class _Handle(Closeable):
    def __init__(self, entity: Any):
        self.entity = entity

    def close(self) -> None:
        if self.entity is not None:
            try:
                self.entity.undeclare()
            except Exception:
                pass
            self.entity = None


class _ZenohQuery(Query):
    def __init__(self, query: Any):
        self.query = query
        self.key = str(query.key_expr)
        self.parameters = str(query.parameters)

    def reply(self, key: str, payload: bytes) -> None:
        self.query.reply(key, payload)

    def reply_err(self, payload: bytes) -> None:
        self.query.reply_err(payload)

    def finish(self) -> None:
        self.query.drop()


def _dial_endpoints(config: Any, mode: str) -> list[str]:
    """The endpoints a config dials (a list, or one for each mode: this session's)."""
    endpoints = json.loads(config.get_json("connect/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(mode, [])
    return [str(e) for e in endpoints or []]


def open_session(config: Any) -> Any:
    """zenoh.open, with a session that cannot open (an endpoint that cannot be listened on, a client
    with nothing to connect to) as one line, not a traceback."""
    import zenoh

    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh=warn shows Zenoh's own log (a TLS name mismatch, say); unset: none
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"cannot open a Zenoh session: {zenoh_message(exc)} "
                               "(check the -l/--listen and -e/--connect endpoints and the config)") from None


def close_session(session: Any) -> None:
    """Close a session; one that does not close in time (Zenoh gives up on its links' close under a
    heavy load: a hundred processes on two cores) is said in one line, and the process exits as it
    meant to, not with a traceback and status 1 that its supervisor would take for a crash."""
    import zenoh

    try:
        session.close()
    except zenoh.ZError as exc:
        print(f"zenoh: the session did not close cleanly ({zenoh_message(exc)}); exiting anyway",
              file=sys.stderr, flush=True)


class ZenohTransport(Transport):
    def __init__(self, config: Any):
        import zenoh

        self.zenoh = zenoh
        self.session = open_session(config)
        mode = json.loads(config.get_json("mode")) or "peer"
        self._dialled = DialTargets(_dial_endpoints(config, mode))
        self._client = mode == "client"  # linked to one router of those it dials
        # Every reply, not Zenoh's default consolidation (one reply per key): with that, any second
        # queryable on a robot's genome key could silently replace the real reply with its own.
        self._every_reply = zenoh.ConsolidationMode.NONE
        # And every queryable, not the default BEST_MATCHING: that asks only the nearest queryable declared
        # `complete`, so a second one on a robot's key declared so took every query and hid the real one.
        self._every_queryable = zenoh.QueryTarget.ALL
        self._publishers: list[Any] = []

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def publisher(self, key: str) -> Callable[[bytes], None]:
        pub = self.session.declare_publisher(key)
        self._publishers.append(pub)
        return pub.put

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable:
        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        handler = self.zenoh.handlers.Callback(on_sample, indirect=False)
        return _Handle(self.session.declare_subscriber(key_expr, handler))

    def queryable(self, key_expr: str, callback: QueryCallback) -> Closeable:
        def on_query(query: Any) -> None:
            callback(_ZenohQuery(query))

        handler = self.zenoh.handlers.Callback(on_query, indirect=False)
        return _Handle(self.session.declare_queryable(key_expr, handler))

    def get(self, selector: str, timeout: float) -> list[Reply]:
        out: list[Reply] = []
        for r in self.session.get(selector, timeout=timeout, consolidation=self._every_reply,
                                  target=self._every_queryable):
            if r.ok is not None:
                out.append(Reply(str(r.ok.key_expr), ok=r.ok.payload.to_bytes()))
            elif r.err is not None:
                out.append(Reply(selector, err=r.err.payload.to_bytes()))
        return out

    def query(self, selector: str, timeout: float, on_reply: Callable[[Reply], None],
              on_done: Callable[[], None]) -> None:
        def on_zenoh_reply(r: Any) -> None:
            if r.ok is not None:
                on_reply(Reply(str(r.ok.key_expr), ok=r.ok.payload.to_bytes()))
            elif r.err is not None:
                on_reply(Reply(selector, err=r.err.payload.to_bytes()))

        handler = self.zenoh.handlers.Callback(on_zenoh_reply, on_done, indirect=False)
        self.session.get(selector, handler, timeout=timeout, consolidation=self._every_reply,
                         target=self._every_queryable)

    def token(self, key: str) -> Closeable:
        return _Handle(self.session.liveliness().declare_token(key))

    def unlinked(self) -> list[str]:
        if not self._dialled.endpoints:
            return []
        missing = self._dialled.unlinked(str(link.dst) for link in self.session.info.links())
        return [] if self._client and len(missing) < len(self._dialled.endpoints) else missing

    def liveliness(self, key_expr: str, callback: AliveCallback) -> Closeable:
        put = self.zenoh.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr), sample.kind == put)

        handler = self.zenoh.handlers.Callback(on_sample, indirect=False)
        return _Handle(self.session.liveliness().declare_subscriber(key_expr, handler, history=True))

    def alive_now(self, key_expr: str, timeout: float, on_key: Callable[[str], None],
                  on_done: Callable[[], None]) -> None:
        def on_zenoh_reply(r: Any) -> None:
            if r.ok is not None:
                on_key(str(r.ok.key_expr))

        handler = self.zenoh.handlers.Callback(on_zenoh_reply, on_done, indirect=False)
        self.session.liveliness().get(key_expr, handler, timeout=timeout)

    def close(self) -> None:
        for pub in self._publishers:
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        close_session(self.session)
