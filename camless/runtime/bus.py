"""The bus: how processes talk. One small interface, two implementations.

- :class:`InMemoryBus`: an in-process twin (same semantics, no network), so the pure logic of
  each role is unit-tested against the real role code.
- :class:`ZenohBus`: Eclipse Zenoh 1.x. ``zenoh_config`` builds the only configurations camless
  uses: explicit endpoints, multicast scouting off (so no traffic leaves the named endpoints).

Operations: ``put`` (fire and forget, or ``reliable`` = block on congestion, real-time priority,
express), ``subscribe``, ``queryable`` (request/reply: the handler returns bytes to accept, or
raises :class:`Rejected` to answer with an error), ``query`` (all replies within a timeout),
``query_async`` (the same, answered through a callback) and ``query_many`` (several at once),
liveliness tokens and their watchers. Every handle closes; the bus closes what it opened.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from .keys import matches


DONE_POLL_S = 0.02  # a waiting barrier re-asks its done() this often between replies (news of a valve gone)


class Rejected(Exception):
    """Raised by a queryable handler: the querier receives an error reply with this message."""


Answer = Callable[..., None]  # answer(payload) or answer(error="why"): once, from any thread


@dataclass(frozen=True)
class Reply:
    key: str
    ok: bool
    payload: bytes


class Handle(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    def put(self, key: str, payload: bytes, *, reliable: bool = False) -> None: ...

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Handle: ...

    def publisher(self, key: str) -> "Publisher": ...

    def queryable(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Handle: ...

    def queryable_deferred(self, key_expr: str, handler: Callable[[str, bytes, "Answer"], None]) -> Handle: ...

    def query(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, done: Callable[[list[Reply]], bool] | None = None
    ) -> list[Reply]: ...

    def query_async(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, on_done: Callable[[list[Reply]], None]
    ) -> None: ...

    def query_many(self, requests: list[tuple[str, bytes]], *, timeout_s: float = 1.0) -> list[list[Reply]]: ...

    def declare_token(self, key: str) -> Handle: ...

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle: ...

    def close(self) -> None: ...


class Publisher(Protocol):
    """A declared publisher: ``put``, and whether anyone subscribes (so a costly sample can be skipped)."""

    def put(self, payload: bytes) -> None: ...

    @property
    def has_subscribers(self) -> bool: ...

    def close(self) -> None: ...


class _MemoryPublisher:
    def __init__(self, bus: "InMemoryBus", key: str) -> None:
        self._bus, self._key = bus, key

    def put(self, payload: bytes) -> None:
        self._bus.put(self._key, payload)

    @property
    def has_subscribers(self) -> bool:
        with self._bus._lock:
            return any(matches(expr, self._key) for expr, _ in self._bus._subs)

    def close(self) -> None:
        pass


class _ZenohPublisher:
    def __init__(self, pub) -> None:
        self._pub = pub

    def put(self, payload: bytes) -> None:
        self._pub.put(bytes(payload))

    @property
    def has_subscribers(self) -> bool:
        return bool(self._pub.matching_status.matching)  # the status object itself is always truthy

    def close(self) -> None:
        self._pub.undeclare()


class _Closer:
    def __init__(self, fn: Callable[[], None]) -> None:
        self._fn = fn
        self._done = False

    def close(self) -> None:
        if not self._done:
            self._done = True
            self._fn()


def _query_many(bus, requests: list[tuple[str, bytes]], timeout_s: float) -> list[list[Reply]]:
    """Every query sent at once, then all answers awaited (bounded): the slowest, not the sum."""
    results: list[list[Reply] | None] = [None] * len(requests)
    done = [threading.Event() for _ in requests]

    def finisher(i: int):
        def on_done(replies: list[Reply]) -> None:
            results[i] = replies
            done[i].set()

        return on_done

    for i, (key, payload) in enumerate(requests):
        bus.query_async(key, payload, timeout_s=timeout_s, on_done=finisher(i))
    deadline = time.monotonic() + timeout_s + 1.0
    for ev in done:
        ev.wait(max(0.0, deadline - time.monotonic()))
    return [r if r is not None else [] for r in results]


class _Deferred:
    """An in-memory queryable whose handler answers through a callback, maybe from another thread."""

    def __init__(self, handler: Callable[[str, bytes, Answer], None]) -> None:
        self.handler = handler

    def ask(self, key: str, payload: bytes, timeout_s: float) -> Reply | None:
        box: list[Reply] = []
        done = threading.Event()

        def answer(payload: bytes | None = None, *, error: str | None = None) -> None:
            if not done.is_set():
                box.append(Reply(key, error is None, bytes(payload or b"") if error is None else error.encode()))
                done.set()

        try:
            self.handler(key, payload, answer)
        except Rejected as err:
            answer(error=str(err))
        return box[0] if done.wait(timeout_s) else None  # no answer in time: like a querier's timeout


class InMemoryBus:
    """A process-local bus: synchronous delivery in the caller's thread, zenoh-like key matching."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[tuple[str, Callable[[str, bytes], None]]] = []
        self._queryables: list[tuple[str, Callable[[str, bytes], bytes]]] = []
        self._tokens: list[str] = []
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []

    def _remove(self, seq: list, item) -> Callable[[], None]:
        def fn() -> None:
            with self._lock:
                if item in seq:
                    seq.remove(item)

        return fn

    def put(self, key: str, payload: bytes, *, reliable: bool = False) -> None:
        with self._lock:
            targets = [cb for expr, cb in self._subs if matches(expr, key)]
        for cb in targets:
            cb(key, bytes(payload))

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Handle:
        item = (key_expr, callback)
        with self._lock:
            self._subs.append(item)
        return _Closer(self._remove(self._subs, item))

    def publisher(self, key: str) -> _MemoryPublisher:
        return _MemoryPublisher(self, key)

    def queryable(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Handle:
        item = (key_expr, handler)
        with self._lock:
            self._queryables.append(item)
        return _Closer(self._remove(self._queryables, item))

    def queryable_deferred(self, key_expr: str, handler: Callable[[str, bytes, Answer], None]) -> Handle:
        """A queryable that answers later, from any thread (``query`` waits for it, bounded)."""
        item = (key_expr, _Deferred(handler))
        with self._lock:
            self._queryables.append(item)
        return _Closer(self._remove(self._queryables, item))

    def query(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, done: Callable[[list[Reply]], bool] | None = None
    ) -> list[Reply]:
        with self._lock:
            targets = list(self._queryables)
        replies = []
        for expr, handler in targets:
            # a queryable answers when its expression and the query's intersect; camless queries
            # either name a concrete key or use a trailing ** over concrete queryables
            if matches(key_expr, expr) or matches(expr, key_expr):
                try:
                    if isinstance(handler, _Deferred):
                        reply = handler.ask(expr, bytes(payload), timeout_s)
                        if reply is not None:
                            replies.append(reply)
                        continue
                    replies.append(Reply(expr, True, bytes(handler(expr, bytes(payload)))))
                except Rejected as err:
                    replies.append(Reply(expr, False, str(err).encode()))
        return replies

    def query_async(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, on_done: Callable[[list[Reply]], None]
    ) -> None:
        """Delivered at once, like every in-memory call: ``on_done`` runs before this returns."""
        on_done(self.query(key_expr, payload, timeout_s=timeout_s))

    def query_many(self, requests: list[tuple[str, bytes]], *, timeout_s: float = 1.0) -> list[list[Reply]]:
        return [self.query(k, p, timeout_s=timeout_s) for k, p in requests]

    def declare_token(self, key: str) -> Handle:
        with self._lock:
            self._tokens.append(key)
            watchers = [cb for expr, cb in self._watchers if matches(expr, key)]
        for cb in watchers:
            cb(key, True)

        def drop() -> None:
            with self._lock:
                self._tokens.remove(key)
                targets = [cb for expr, cb in self._watchers if matches(expr, key)]
            for cb in targets:
                cb(key, False)

        return _Closer(drop)

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle:
        item = (key_expr, callback)
        with self._lock:
            self._watchers.append(item)
            present = [k for k in self._tokens if matches(key_expr, k)]
        for k in present:  # history: a late watcher learns who is alive now
            callback(k, True)
        return _Closer(self._remove(self._watchers, item))

    def close(self) -> None:
        with self._lock:
            self._subs.clear()
            self._queryables.clear()
            self._watchers.clear()


def zenoh_config(
    *, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (), lease_ms: int | None = None
):
    """A Zenoh configuration with explicit endpoints and multicast scouting off."""
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router (got {mode!r})")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return c


class ZenohBus:
    """The bus over an open Zenoh session (the bus owns it and closes it)."""

    def __init__(self, config) -> None:
        import zenoh

        self._z = zenoh
        self._session = zenoh.open(config)
        self._handles: list[_Closer] = []
        self._lock = threading.Lock()

    def _direct(self, on_item: Callable, on_end: Callable[[], None]):
        """A query's reply handler run on the Zenoh thread that receives the replies (``indirect=False``).

        zenoh-python's default (``indirect=True``) starts a new Python thread for every handler, inside
        ``session.get`` and waiting there until it runs: for a query, one thread per query. The scheduler
        sends one per valve and step and the engine one per step, hundreds a second; measured on loopback
        (2 cores), a query cost 300-400 us of CPU that way and 100-110 us direct. What runs direct must be
        short and never wait on anything but a brief lock: the replies are appended, the waiter woken,
        ``query_async``'s ``on_done`` called (the roles' book a reply under a lock). Subscribers and
        queryables keep the default: they have one long-lived thread each, and their callbacks hand work
        to a main thread that may hold the GIL through a whole compiled step.
        """
        return self._z.handlers.Callback(on_item, on_end, indirect=False)

    def _track(self, undeclare: Callable[[], None]) -> Handle:
        h = _Closer(undeclare)
        with self._lock:
            self._handles.append(h)
        return h

    def put(self, key: str, payload: bytes, *, reliable: bool = False) -> None:
        z = self._z
        if reliable:
            self._session.put(
                key, bytes(payload), congestion_control=z.CongestionControl.BLOCK, priority=z.Priority.REAL_TIME, express=True
            )
        else:
            self._session.put(key, bytes(payload))

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Handle:
        sub = self._session.declare_subscriber(key_expr, lambda s: callback(str(s.key_expr), s.payload.to_bytes()))
        return self._track(sub.undeclare)

    def publisher(self, key: str) -> _ZenohPublisher:
        pub = _ZenohPublisher(self._session.declare_publisher(key))
        self._track(pub._pub.undeclare)
        return pub

    def queryable(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Handle:
        def on_query(q) -> None:
            with q:  # answer now, not at the querier's timeout
                payload = q.payload.to_bytes() if q.payload is not None else b""
                try:
                    q.reply(key_expr if "*" not in key_expr else str(q.key_expr), bytes(handler(str(q.key_expr), payload)))
                except Rejected as err:
                    q.reply_err(str(err).encode())

        qa = self._session.declare_queryable(key_expr, on_query)
        return self._track(qa.undeclare)

    def queryable_deferred(self, key_expr: str, handler: Callable[[str, bytes, Answer], None]) -> Handle:
        """A queryable whose handler returns at once and answers later, from any thread.

        Zenoh runs a queryable's callback on the session's receiving task: a callback that waits
        (for a process's main thread busy with physics) stalls everything the session receives,
        keep-alives included, and the session is dropped when its lease runs out. So a handler
        that cannot answer at once hands the query over and returns; the query stays open until
        it is answered (or the querier's timeout passes).
        """

        def on_query(q) -> None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            key = str(q.key_expr)
            lock = threading.Lock()
            done = [False]

            def answer(reply: bytes | None = None, *, error: str | None = None) -> None:
                with lock:
                    if done[0]:
                        return
                    done[0] = True
                try:
                    if error is None:
                        q.reply(key_expr if "*" not in key_expr else key, bytes(reply or b""))
                    else:
                        q.reply_err(error.encode())
                except Exception:  # noqa: BLE001 - the querier is gone (timed out): nothing to answer
                    pass
                finally:
                    q.drop()

            try:
                handler(key, payload, answer)
            except Rejected as err:
                answer(error=str(err))

        qa = self._session.declare_queryable(key_expr, on_query)
        return self._track(qa.undeclare)

    def query(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, done: Callable[[list[Reply]], bool] | None = None
    ) -> list[Reply]:
        """All replies within ``timeout_s``; with ``done``, return as soon as ``done(replies so far)`` is true.

        ``done`` lets a barrier stop waiting for a queryable it has learned is gone (a frozen
        process answers nothing until the query times out): it is asked at every reply and every
        ``DONE_POLL_S`` meanwhile. Replies wake the caller (no polling loop).
        """
        z = self._z
        out: list[Reply] = []
        cond = threading.Condition()
        finished = [False]

        def on_reply(r) -> None:
            rep = (Reply(str(r.ok.key_expr), True, r.ok.payload.to_bytes()) if r.ok is not None
                   else Reply(key_expr, False, r.err.payload.to_bytes()))
            with cond:
                out.append(rep)
                cond.notify()

        def on_end() -> None:
            with cond:
                finished[0] = True
                cond.notify()

        self._session.get(
            key_expr, payload=bytes(payload), target=z.QueryTarget.ALL, consolidation=z.ConsolidationMode.NONE,
            timeout=timeout_s, handler=self._direct(on_reply, on_end),
        )
        deadline = time.monotonic() + timeout_s + 1.0
        with cond:
            while not finished[0]:
                if done is not None and done(list(out)):
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    break
                cond.wait(min(remaining, DONE_POLL_S) if done is not None else remaining)
            return list(out)

    def query_async(
        self, key_expr: str, payload: bytes = b"", *, timeout_s: float = 1.0, on_done: Callable[[list[Reply]], None]
    ) -> None:
        """Send a query and return at once; ``on_done(replies)`` runs on a Zenoh thread when every
        reply is in or the timeout has passed (Zenoh finalises the query then)."""
        z = self._z
        out: list[Reply] = []

        def on_reply(r) -> None:
            if r.ok is not None:
                out.append(Reply(str(r.ok.key_expr), True, r.ok.payload.to_bytes()))
            else:
                out.append(Reply(key_expr, False, r.err.payload.to_bytes()))

        self._session.get(
            key_expr, payload=bytes(payload), target=z.QueryTarget.ALL, consolidation=z.ConsolidationMode.NONE,
            timeout=timeout_s, handler=self._direct(on_reply, lambda: on_done(out)),
        )

    def query_many(self, requests: list[tuple[str, bytes]], *, timeout_s: float = 1.0) -> list[list[Reply]]:
        return _query_many(self, requests, timeout_s)

    def declare_token(self, key: str) -> Handle:
        tok = self._session.liveliness().declare_token(key)
        return self._track(tok.undeclare)

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle:
        z = self._z

        def on_sample(s) -> None:
            callback(str(s.key_expr), s.kind != z.SampleKind.DELETE)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._track(sub.undeclare)

    def close(self) -> None:
        with self._lock:
            handles, self._handles = self._handles, []
        for h in handles:
            try:
                h.close()
            except Exception:  # noqa: BLE001 - already gone with the session: nothing to undo
                pass
        self._session.close()

    def __enter__(self) -> "ZenohBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
