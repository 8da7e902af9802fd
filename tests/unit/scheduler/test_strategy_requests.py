"""Strategy requests with an identity, and within limits, at the scheduler (core and node, in-memory bus).

A request id handled once is answered the same way again and applied once; ``status`` asks for
it; the scheduler remembers the last REMEMBERED_REQUESTS. A payload over the request limits is
refused before it is parsed, at once, with the limit named.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.runtime.bus import InMemoryBus
from camless.runtime.documents import MAX_DEPTH
from camless.runtime.keys import RunKeys
from camless.runtime.messages import MAX_REQUEST_BYTES, BadMessage, StrategyReply, StrategyRequest, decode, encode
from camless.runtime.node import Node
from scheduler.core import REMEMBERED_REQUESTS, SchedulerCore
from scheduler.node import SchedulerNode
from scheduler.timing_map import default_maps
from tests.support.strategies import maximal_strategy

REPO = Path(__file__).resolve().parents[3]
SCENARIO = load_scenario(REPO / "scenarios" / "default.toml")
RUN_ID = "r1"
GOOD = {"name": "late-close", "intake": {"close_deg": 620.0}}
BAD = {"name": "x", "intake": {"lift_m": 0.0}}


def _core() -> SchedulerCore:
    return SchedulerCore(SCENARIO.engine.firing_order, SCENARIO.valve_ids(), default_maps(), 0.02)


def _id() -> str:
    return uuid.uuid4().hex


# --- the core --------------------------------------------------------------------------------------


def test_a_repeated_request_id_gets_the_first_outcome_and_is_applied_once() -> None:
    core = _core()
    rid = _id()
    first = core.request_strategy(GOOD, action="send", sender="a", t_s=0.0, request_id=rid)
    assert first.accepted and first.version == 2 and not first.repeat
    again = core.request_strategy(GOOD, action="send", sender="a", t_s=0.1, request_id=rid)
    assert again.repeat and again.accepted and again.version == 2
    assert core.strategy_version == 2 and len(core.history) == 2  # one change, not two


def test_a_repeated_rejected_request_is_rejected_again_without_being_counted_twice() -> None:
    core = _core()
    rid = _id()
    first = core.request_strategy(BAD, action="send", sender="a", t_s=0.0, request_id=rid)
    again = core.request_strategy(BAD, action="send", sender="a", t_s=0.0, request_id=rid)
    assert not first.accepted and not again.accepted and again.repeat and again.reasons == first.reasons
    assert len(core.rejected_strategies) == 1


def test_an_id_used_again_for_another_request_is_refused_and_changes_nothing() -> None:
    core = _core()
    rid = _id()
    core.request_strategy(GOOD, action="send", sender="a", t_s=0.0, request_id=rid)
    other = core.request_strategy({**GOOD, "name": "other"}, action="send", sender="b", t_s=0.0, request_id=rid)
    assert not other.accepted and not other.repeat
    assert other.reasons == [f"request: request id {rid} was already used by another request (each request needs its own)"]
    assert core.strategy_version == 2 and core.strategy.name == "late-close"


def test_status_gives_the_remembered_outcome_or_unknown() -> None:
    core = _core()
    rid = _id()
    core.request_strategy(GOOD, action="send", sender="a", t_s=0.0, request_id=rid)
    known = core.strategy_status(rid)
    assert known.known and known.repeat and known.accepted and known.version == 2
    unknown = core.strategy_status("never-sent-0001")
    assert not unknown.known and not unknown.accepted and unknown.version == 2
    assert unknown.reasons[0].startswith("request: no request never-sent-0001 was handled")


def test_the_scheduler_remembers_the_last_requests_only() -> None:
    core = _core()
    ids = [f"req-{i:05d}" for i in range(REMEMBERED_REQUESTS + 10)]
    for rid in ids:
        core.request_strategy(BAD, action="send", sender="a", t_s=0.0, request_id=rid)
    assert len(core._outcomes) == REMEMBERED_REQUESTS  # bounded memory
    assert not core.strategy_status(ids[9]).known  # the oldest are forgotten
    assert core.strategy_status(ids[10]).known and core.strategy_status(ids[-1]).known


def test_a_request_without_an_id_is_not_remembered() -> None:
    core = _core()
    core.request_strategy(GOOD, action="send", sender="a", t_s=0.0)
    core.request_strategy(GOOD, action="send", sender="a", t_s=0.0)
    assert core.strategy_version == 3 and not core._outcomes  # the core's own callers (tests) need no ids


# --- the node: the wire -----------------------------------------------------------------------------


@pytest.fixture
def scheduler(tmp_path: Path) -> Iterator[SchedulerNode]:
    bus = InMemoryBus()
    info = encode(run_info(SCENARIO, RUN_ID, tmp_path))
    bus.queryable(RunKeys(RUN_ID).run_info(), lambda key, payload: info)
    sched = SchedulerNode(Node(bus, RUN_ID, "scheduler", "scheduler"))
    try:
        yield sched
    finally:
        sched.finish()
        bus.close()


def _ask(sched: SchedulerNode, **kw) -> StrategyReply:
    return decode(StrategyReply, sched.on_strategy_request("key", encode(StrategyRequest(**kw))))


def test_the_reply_names_its_request_and_a_repeat_is_marked(scheduler: SchedulerNode) -> None:
    rid = _id()
    first = _ask(scheduler, action="send", strategy=GOOD, request_id=rid)
    assert first.accepted and first.request_id == rid and not first.repeat and first.known
    again = _ask(scheduler, action="send", strategy=GOOD, request_id=rid)
    assert again.repeat and again.version == first.version and again.effective_cycles == first.effective_cycles
    status = _ask(scheduler, action="status", request_id=rid)
    assert status.known and status.repeat and status.accepted and status.version == first.version
    assert scheduler.core.strategy_version == first.version and len(scheduler.core.history) == 2


def test_status_of_an_unknown_id_says_so(scheduler: SchedulerNode) -> None:
    reply = _ask(scheduler, action="status", request_id="no-such-request")
    assert not reply.known and not reply.accepted and reply.request_id == "no-such-request"
    assert reply.version == 1 and reply.name == "scenario"


def test_a_revert_is_idempotent_too(scheduler: SchedulerNode) -> None:
    _ask(scheduler, action="send", strategy=GOOD, request_id=_id())
    rid = _id()
    first = _ask(scheduler, action="revert", request_id=rid)
    again = _ask(scheduler, action="revert", request_id=rid)
    assert first.accepted and again.repeat and scheduler.core.strategy_version == first.version == 3


@pytest.mark.parametrize("size", [MAX_REQUEST_BYTES + 1, 1024 * 1024, 5 * 1024 * 1024])
def test_a_payload_over_the_limit_is_refused_at_once_with_the_limit(scheduler: SchedulerNode, size: int) -> None:
    head = b'{"schema_version":1,"action":"send","request_id":"too-large-01","strategy":{"name":"x","description":"'
    payload = head + b"d" * (size - len(head) - 3) + b'"}}'
    assert len(payload) == size
    t0 = time.perf_counter()
    with pytest.raises(BadMessage, match=rf"the payload is {size} bytes, more than the {MAX_REQUEST_BYTES} a StrategyRequest may have"):
        scheduler.on_strategy_request("key", payload)
    assert time.perf_counter() - t0 < 0.5  # s: the bound for a 1 MB document; the length is checked before parsing
    assert scheduler.core.strategy_version == 1 and not scheduler.core.rejected_strategies


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 150, 100_000])
def test_a_payload_nested_too_deep_is_refused_with_the_limit(scheduler: SchedulerNode, depth: int) -> None:
    payload = (b'{"schema_version":1,"action":"send","request_id":"too-deep-001","strategy":{"name":"x","a":'
               + b"[" * depth + b"]" * depth + b"}}")
    with pytest.raises(BadMessage, match="nest"):
        scheduler.on_strategy_request("key", payload)
    assert scheduler.core.strategy_version == 1


def test_the_deepest_allowed_strategy_is_answered_by_the_schema(scheduler: SchedulerNode) -> None:
    inner = "1"
    for _ in range(MAX_DEPTH - 1):  # the strategy's own table is level 1
        inner = f"[{inner}]"
    payload = f'{{"schema_version":1,"action":"send","request_id":"deep-ok-0001","strategy":{{"name":"x","a":{inner}}}}}'.encode()
    reply = decode(StrategyReply, scheduler.on_strategy_request("key", payload))
    assert not reply.accepted and reply.reasons == ["schema: a: Extra inputs are not permitted"]


def test_a_maximal_strategy_over_the_wire_is_accepted_in_bounded_time(scheduler: SchedulerNode) -> None:
    payload = encode(StrategyRequest(action="send", strategy=maximal_strategy(), request_id=_id()))
    assert len(payload) <= MAX_REQUEST_BYTES
    t0 = time.perf_counter()
    reply = decode(StrategyReply, scheduler.on_strategy_request("key", payload))
    took = time.perf_counter() - t0
    assert reply.accepted, reply.reasons
    assert took < 2.0, took  # s: measured 0.05-0.2 s with decoding (benchmarks/strategy_validation.py); 2 s is a busy machine


# --- the message ------------------------------------------------------------------------------------


@pytest.mark.parametrize("rid", ["", "short", "has/slash-0001", "star*-000001", "x" * 65, "white space 01"])
def test_a_request_id_must_be_key_chunk_safe(rid: str) -> None:
    payload = json.dumps({"schema_version": 1, "action": "revert", "request_id": rid}).encode()
    with pytest.raises(BadMessage, match="request_id"):
        decode(StrategyRequest, payload)


def test_every_request_needs_an_id() -> None:
    with pytest.raises(BadMessage, match="request_id: Field required"):
        decode(StrategyRequest, b'{"schema_version":1,"action":"revert"}')


def test_status_takes_no_strategy() -> None:
    payload = json.dumps({"schema_version": 1, "action": "status", "request_id": "abcdefgh", "strategy": GOOD}).encode()
    with pytest.raises(BadMessage, match="'revert' and 'status' take none"):
        decode(StrategyRequest, payload)


def test_a_message_with_many_bad_fields_is_described_in_at_most_max_described_lines() -> None:
    from camless.runtime.messages import MAX_DESCRIBED

    fields = ",".join(f'"f{i}":{i}' for i in range(3 * MAX_DESCRIBED))
    with pytest.raises(BadMessage) as exc:
        decode(StrategyRequest, f'{{"schema_version":1,"action":"revert","request_id":"abcdefgh",{fields}}}'.encode())
    lines = str(exc.value).splitlines()
    assert len(lines) == 1 + MAX_DESCRIBED + 1 and lines[-1] == f"... and {2 * MAX_DESCRIBED} more"
