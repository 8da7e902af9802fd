"""The bus contract, run twice: on the in-memory twin and on real Zenoh over loopback."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest

from camless.runtime.bus import InMemoryBus, Rejected, ZenohBus, zenoh_config
from camless.runtime.keys import RunKeys, matches, valve_path

WAIT_S = 3.0  # s, bound on every wait for an asynchronous delivery over loopback (typ. < 5 ms)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(params=["memory", "zenoh"])
def buses(request) -> Iterator[tuple]:
    """Two ends of one bus: the same object in memory; a router and a client session on Zenoh."""
    if request.param == "memory":
        bus = InMemoryBus()
        yield bus, bus
        bus.close()
        return
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohBus(zenoh_config(mode="router", listen=[endpoint]))
    try:
        b = ZenohBus(zenoh_config(mode="client", connect=[endpoint]))
    except Exception:
        a.close()
        raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def wait_for(cond, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_put_reaches_matching_subscribers_only(buses) -> None:
    a, b = buses
    got, other = [], []
    lock = threading.Lock()
    h1 = b.subscribe("camless/r1/telemetry/**", lambda k, p: (lock.acquire(), got.append((k, p)), lock.release()))
    h2 = b.subscribe("camless/r2/**", lambda k, p: other.append((k, p)))
    time.sleep(0.2)  # let the subscription reach the router (declaration is asynchronous)
    a.put("camless/r1/telemetry/cyl/1/intake/0", b"lift", reliable=True)
    assert wait_for(lambda: len(got) == 1)
    assert got == [("camless/r1/telemetry/cyl/1/intake/0", b"lift")]
    assert other == []
    h1.close()
    h2.close()


def test_queryable_accepts_and_rejects_with_a_reason(buses) -> None:
    a, b = buses

    def handler(key: str, payload: bytes) -> bytes:
        if payload == b"bad":
            raise Rejected("lift_m: must be <= 12 mm")
        return b"ok:" + payload

    h = a.queryable("camless/r1/strategy/request", handler)
    time.sleep(0.2)
    ok = b.query("camless/r1/strategy/request", b"good", timeout_s=WAIT_S)
    bad = b.query("camless/r1/strategy/request", b"bad", timeout_s=WAIT_S)
    assert [(r.ok, r.payload) for r in ok] == [(True, b"ok:good")]
    assert [(r.ok, r.payload) for r in bad] == [(False, b"lift_m: must be <= 12 mm")]
    h.close()


def test_query_collects_every_queryable_under_a_wildcard(buses) -> None:
    a, b = buses
    keys = RunKeys("r1")
    hs = [a.queryable(keys.actuator_step(cyl, "intake", 0), lambda k, p, c=cyl: f"{c}".encode()) for cyl in (1, 2, 3)]
    time.sleep(0.2)
    replies = b.query(keys.all_actuator_steps(), b"step", timeout_s=WAIT_S)
    assert sorted(r.payload for r in replies) == [b"1", b"2", b"3"]
    assert all(r.ok for r in replies)
    for h in hs:
        h.close()


def test_query_async_answers_through_a_callback_and_query_many_waits_for_the_slowest(buses) -> None:
    a, b = buses
    delay_s = 0.2  # each queryable sleeps this long: sent one after another, 3 queries would take 0.6 s

    def slow(key: str, payload: bytes) -> bytes:
        time.sleep(delay_s)
        if payload == b"no":
            raise Rejected("refused")
        return key.rsplit("/", 1)[-1].encode() + payload

    hs = [a.queryable(f"camless/r1/command/cyl/{c}/intake/0", slow) for c in (1, 2, 3)]
    time.sleep(0.2)
    done = threading.Event()
    got: list = []
    b.query_async("camless/r1/command/cyl/1/intake/0", b"!", timeout_s=WAIT_S, on_done=lambda rs: (got.extend(rs), done.set()))
    assert done.wait(WAIT_S) and [(r.ok, r.payload) for r in got] == [(True, b"0!")]
    nobody = threading.Event()
    b.query_async("camless/r1/command/cyl/9/intake/0", b"", timeout_s=0.3, on_done=lambda rs: (got.append(rs), nobody.set()))
    assert nobody.wait(WAIT_S) and got[-1] == []  # no queryable: done with no reply
    t0 = time.monotonic()
    many = b.query_many([(f"camless/r1/command/cyl/{c}/intake/0", p) for c, p in ((1, b"a"), (2, b"no"), (3, b"c"))], timeout_s=WAIT_S)
    took = time.monotonic() - t0
    assert [[(r.ok, r.payload) for r in rs] for rs in many] == [[(True, b"0a")], [(False, b"refused")], [(True, b"0c")]]
    if a is not b:  # over Zenoh the three processes' (here: threads') answers overlap
        assert took < 2.5 * delay_s, took
    for h in hs:
        h.close()


def test_a_deferred_queryable_answers_later_from_another_thread(buses) -> None:
    a, b = buses
    waiting: list = []

    def handler(key: str, payload: bytes, answer) -> None:
        if payload == b"bad":
            raise Rejected("refused at once")
        waiting.append(answer)  # returns at once: the answer comes from another thread

    h = a.queryable_deferred("camless/r1/step/cyl/1/intake/0", handler)
    time.sleep(0.2)
    answerer = threading.Thread(target=lambda: (wait_for(lambda: bool(waiting)), time.sleep(0.1), waiting[0](b"done")))
    answerer.start()
    t0 = time.monotonic()
    replies = b.query("camless/r1/step/cyl/1/intake/0", b"go", timeout_s=WAIT_S)
    answerer.join(WAIT_S)
    assert [(r.ok, r.payload) for r in replies] == [(True, b"done")] and time.monotonic() - t0 >= 0.1
    assert [(r.ok, r.payload) for r in b.query("camless/r1/step/cyl/1/intake/0", b"bad", timeout_s=WAIT_S)] == [(False, b"refused at once")]
    waiting.clear()
    threading.Thread(target=lambda: (wait_for(lambda: bool(waiting)), waiting[0](error="no such valve"))).start()
    assert [(r.ok, r.payload) for r in b.query("camless/r1/step/cyl/1/intake/0", b"x", timeout_s=WAIT_S)] == [(False, b"no such valve")]
    h.close()


def test_liveliness_tokens_appear_disappear_and_have_history(buses) -> None:
    a, b = buses
    keys = RunKeys("r1")
    seen: list[tuple[str, bool]] = []
    tok = a.declare_token(keys.alive("actuator", "cyl1-intake0", 1))
    time.sleep(0.2)
    w = b.watch_alive(keys.all_alive(), lambda k, alive: seen.append((k, alive)))  # a late watcher
    assert wait_for(lambda: (keys.alive("actuator", "cyl1-intake0", 1), True) in seen)
    tok.close()
    assert wait_for(lambda: (keys.alive("actuator", "cyl1-intake0", 1), False) in seen)
    w.close()


@pytest.mark.parametrize(
    "pattern,key,expected",
    [
        ("a/b/c", "a/b/c", True),
        ("a/*/c", "a/b/c", True),
        ("a/*/c", "a/b/x/c", False),
        ("a/**", "a", True),
        ("a/**", "a/b/c", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/x/c", True),
        ("a/**/c", "a/b/x/d", False),
        ("a/b", "a/b/c", False),
    ],
)
def test_key_matching(pattern: str, key: str, expected: bool) -> None:
    assert matches(pattern, key) is expected


def test_keys_are_built_in_one_shape() -> None:
    keys = RunKeys("run-42")
    assert keys.valve_telemetry(3, "exhaust", 1) == "camless/run-42/telemetry/cyl/3/exhaust/1"
    assert valve_path(3, "exhaust", 1) == "cyl/3/exhaust/1"  # the rerun entity path has this shape too
    assert matches(keys.all_actuator_steps(), keys.actuator_step(1, "intake", 0))
    with pytest.raises(ValueError, match="run id"):
        RunKeys("a/b")  # would break the key hierarchy
    with pytest.raises(ValueError, match="kind"):
        valve_path(1, "inlet", 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="start at 1"):
        valve_path(0, "intake", 0)


def test_a_publisher_knows_whether_anyone_listens(buses) -> None:
    """A costly sample (a telemetry batch) is built only when someone subscribes."""
    a, b = buses
    pub = a.publisher("camless/r/telemetry/cyl/1/intake/0")
    got = []
    assert not pub.has_subscribers
    sub = b.subscribe("camless/r/telemetry/**", lambda k, p: got.append(p))
    assert wait_for(lambda: pub.has_subscribers)  # on zenoh the declaration travels first
    pub.put(b"x")
    assert wait_for(lambda: got == [b"x"])
    sub.close()
    assert wait_for(lambda: not pub.has_subscribers)


def test_a_query_starts_no_thread(buses, monkeypatch) -> None:
    """zenoh-python runs a callback handler on a new Python thread unless told not to; for a query that was one thread per
    query (the scheduler sends hundreds a second), each waited for inside ``get``: the replies are taken on Zenoh's own."""
    a, b = buses
    h = a.queryable("camless/r1/command/cyl/1/intake/0", lambda key, payload: payload)
    time.sleep(0.2)
    started = []
    real_start = threading.Thread.start
    monkeypatch.setattr(threading.Thread, "start", lambda self: (started.append(self.name), real_start(self))[1])
    done = threading.Event()
    got: list = []
    for i in range(5):
        assert [r.payload for r in b.query("camless/r1/command/cyl/1/intake/0", b"%d" % i, timeout_s=WAIT_S)] == [b"%d" % i]
    b.query_async("camless/r1/command/cyl/1/intake/0", b"x", timeout_s=WAIT_S, on_done=lambda rs: (got.extend(rs), done.set()))
    assert done.wait(WAIT_S) and [r.payload for r in got] == [b"x"]
    monkeypatch.undo()
    h.close()
    assert started == []
