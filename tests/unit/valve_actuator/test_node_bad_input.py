"""The role handlers under bad input: only BadMessage or Rejected come out, and nothing unsafe gets in.

An :class:`~valve_actuator.node.ActuatorNode` and a :class:`~scheduler.node.SchedulerNode` are built
on real nodes over the in-memory bus (no network), which serves the run's info like the launcher
does and notes every query (so a test can tell that nothing was commanded). Every handler is fed
random bytes, random JSON and mutated valid messages. Then the dispatchers
(:class:`camless.runtime.node.MainThread`, :class:`~camless.runtime.node.Inline`): what a handler
raises becomes the caller's answer and a count.
"""

from __future__ import annotations

import json
import threading
import time
import tomllib
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support.documents import at, paths, replaced
from camless.app.launch import run_info
from camless.runtime.bus import InMemoryBus, Rejected, Reply
from camless.runtime.keys import RunKeys
from camless.runtime.messages import (
    ActiveStrategy,
    ActuatorStepReply,
    BadMessage,
    CommandAck,
    CrankForecast,
    EngineStep,
    SchedulerStepReply,
    StrategyReply,
    StrategyRequest,
    ValveCommand,
    ValveEventCommand,
    ValveId,
    decode,
    encode,
)
from camless.runtime.node import Inline, MainThread, Node
from camless.app.scenario import load_scenario
from engine.firing import cycle_start_abs_deg, cylinder_phases_deg
from scheduler.node import SchedulerNode
from scheduler.strategy import validate_strategy
from valve_actuator.capability import MAX_LIFT_M, MIN_LIFT_M
from valve_actuator.node import ActuatorNode

REPO = Path(__file__).resolve().parents[3]
SCENARIO = load_scenario(REPO / "scenarios" / "single-cylinder.toml")
RUN_ID = "r1"
INTAKE = ValveId(cylinder=1, kind="intake", index=0)
EXHAUST = ValveId(cylinder=1, kind="exhaust", index=0)
RPM = 1500.0  # the scenario's constant engine speed
PHASE_1 = cylinder_phases_deg(SCENARIO.engine.firing_order)[1]
ENGINE_INC, SCHEDULER_INC = 11, 5  # the run's engine and scheduler, as their liveliness tokens say

# database=None: no .hypothesis folder in the work tree. max_examples: 7 handlers are fuzzed, each
# call is a failed decode (microseconds) or, for the mutation tests, one clearance or strategy
# check (~1-10 ms): this keeps the file well under its ~20 s.
FUZZ = settings(database=None, max_examples=100, deadline=None)
MUTATE = settings(database=None, max_examples=60, deadline=None)


class NotingBus(InMemoryBus):
    """The in-memory bus, noting every query (key, payload) before it is delivered."""

    def __init__(self) -> None:
        super().__init__()
        self.queries: list[tuple[str, bytes]] = []

    def query(self, key_expr: str, payload: bytes = b"", **kw) -> list[Reply]:
        if not key_expr.endswith("/run/info"):
            self.queries.append((key_expr, bytes(payload)))
        return super().query(key_expr, payload, **kw)


@pytest.fixture
def bus(tmp_path: Path) -> Iterator[NotingBus]:
    b = NotingBus()
    info = encode(run_info(SCENARIO, RUN_ID, tmp_path))
    b.queryable(RunKeys(RUN_ID).run_info(), lambda key, payload: info)
    b.declare_token(RunKeys(RUN_ID).alive("engine", "engine", ENGINE_INC))
    b.declare_token(RunKeys(RUN_ID).alive("scheduler", "scheduler", SCHEDULER_INC))
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def actuator(bus: NotingBus) -> Iterator[ActuatorNode]:
    act = ActuatorNode(Node(bus, RUN_ID, "actuator", INTAKE.name, incarnation=7), INTAKE)
    try:
        yield act
    finally:
        act.finish()


@pytest.fixture
def scheduler(bus: NotingBus) -> Iterator[SchedulerNode]:
    sched = SchedulerNode(Node(bus, RUN_ID, "scheduler", "scheduler", incarnation=SCHEDULER_INC))
    try:
        yield sched
    finally:
        sched.finish()


# --- messages ----------------------------------------------------------------------------------


def step_payload(step: int, t_s: float, t_end_s: float, *, run_id: str = RUN_ID, engine: int = ENGINE_INC) -> bytes:
    fc = CrankForecast(t_s=t_s, crank_angle_deg=6.0 * RPM * t_s, load=0.8, speed_knots=[(t_s, RPM)])
    return encode(EngineStep(run_id=run_id, engine_incarnation=engine, step=step, t_s=t_s, t_end_s=t_end_s, forecast=fc))


def event(open_local: float, close_local: float, lift_m: float, *, cycle: int = 0,
          open_abs: float | None = None, close_abs: float | None = None) -> ValveEventCommand:
    """An event of cylinder 1; absolute angles from the local ones unless given."""
    start = cycle_start_abs_deg(cycle, PHASE_1)
    close_abs_default = start + close_local + (720.0 if close_local <= open_local else 0.0)
    return ValveEventCommand(
        cycle=cycle, open_local_deg=open_local, close_local_deg=close_local,
        open_crank_deg=start + open_local if open_abs is None else open_abs,
        close_crank_deg=close_abs_default if close_abs is None else close_abs, lift_m=lift_m,
    )


def command_payload(valve: ValveId, *events: ValveEventCommand, run_id: str = RUN_ID, scheduler: int = SCHEDULER_INC) -> bytes:
    return encode(ValveCommand(run_id=run_id, scheduler_incarnation=scheduler, valve=valve, events=list(events)))


def command_key(valve: ValveId) -> str:
    return RunKeys(RUN_ID).valve_command(valve.cylinder, valve.kind, valve.index)


NORMAL = event(350.0, 580.0, 0.010)
UNSAFE = event(300.0, 580.0, 0.0115)  # opens 60 deg before gas-exchange TDC with 11.5 mm: into the piston


def start_at_speed(act: ActuatorNode) -> None:
    """One 10 ms step at 1500 rpm: the actuator's timeline knows the speed, the crank is at 90 deg."""
    act.on_step(RunKeys(RUN_ID).actuator_step(1, "intake", 0), step_payload(0, 0.0, 0.01))


# --- random input ---------------------------------------------------------------------------------

_SPECIAL_TEXT = st.sampled_from(["", "nan", "NaN", "inf", "1e400", "stop", "send", "revert", "intake", RUN_ID, "\ud800"])


def _not_tiny(x: float) -> bool:
    return x == 0.0 or abs(x) >= 1e-300


def json_values(*, big_ints: bool = True, max_float: float | None = None) -> st.SearchStrategy:
    """Random JSON: None, bools, ints (huge too), floats (nan and inf too, or bounded and normal), text, lists, dicts."""
    ints = st.integers() | st.sampled_from([2**63, 10**309, -(10**400)]) if big_ints else st.integers(-(2**62), 2**62)
    floats = st.floats() if max_float is None else st.floats(-max_float, max_float).filter(_not_tiny)
    scalars = st.none() | st.booleans() | ints | floats | st.text(max_size=10) | _SPECIAL_TEXT
    # max_leaves: deep enough to reach the nested models, small enough to stay fast
    return st.recursive(
        scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8) | _SPECIAL_TEXT, c, max_size=4),
        max_leaves=16,
    )


JSON = json_values()


def _shaped(model) -> st.SearchStrategy[dict]:
    """Version 1 and some of the model's own fields with random values: past the first checks."""
    return st.fixed_dictionaries({"schema_version": st.just(1)}, optional={n: JSON for n in model.model_fields if n != "schema_version"})


def payloads(model) -> st.SearchStrategy[bytes]:
    # ensure_ascii=False with a lone surrogate gives bytes that are not UTF-8: a case of its own
    docs = st.tuples(JSON | _shaped(model), st.booleans()).map(
        lambda d: json.dumps(d[0], ensure_ascii=d[1]).encode("utf-8", "surrogatepass")
    )
    return st.binary(max_size=200) | docs


def actuator_state(act: ActuatorNode) -> tuple:
    tl = act.core.timeline
    return (dict(act.core.pending), act.core.active, act.last_step, act.steps, act.core.sim.t, list(act.rejected),
            None if tl.empty else (tl.oldest_t_s, tl.latest_t_s), act.node.stop.is_set())


def scheduler_state(s: SchedulerNode) -> tuple:
    return (s.core.strategy, s.core.strategy_version, s.last_step, s.steps, dict(s.core.next_cycle),
            s.core.committed, len(s.core.history), len(s.core.rejected_strategies))


HANDLERS = [
    ("actuator", "on_command", ValveCommand),
    ("actuator", "on_step", EngineStep),
    ("actuator", "on_state", EngineStep),
    ("scheduler", "on_step", EngineStep),
    ("scheduler", "on_state", EngineStep),
    ("scheduler", "on_strategy_request", StrategyRequest),
    ("scheduler", "on_strategy_active", StrategyRequest),
]


@pytest.mark.parametrize(("role", "name", "model"), HANDLERS, ids=[f"{r}.{n}" for r, n, _ in HANDLERS])
def test_handler_takes_random_input(request, bus: NotingBus, role: str, name: str, model) -> None:
    node = request.getfixturevalue(role)
    handler = getattr(node, name)
    state = actuator_state if role == "actuator" else scheduler_state
    if role == "actuator":
        start_at_speed(node)  # a running actuator: timeline, a step done
    before = state(node)

    @FUZZ
    @given(payload=payloads(model))
    def check(payload: bytes) -> None:
        try:
            out = handler("key", payload, time.monotonic()) if name == "on_state" else handler("key", payload)
        except (BadMessage, Rejected):
            pass
        else:
            # random input decodes as nothing; only strategy/active answers whatever it is asked
            assert name == "on_strategy_active", f"{role}.{name} accepted {payload!r}"
            assert decode(ActiveStrategy, out).version == node.core.strategy_version
        assert state(node) == before  # nothing got in
        assert bus.queries == []  # and nothing was commanded

    check()


# --- mutated valid messages -------------------------------------------------------------------------








def _similar(value: Any, values: st.SearchStrategy, *, tiny: bool = True) -> st.SearchStrategy:
    """Values of the same JSON type: mutations that often stay valid, so the accepting path is fuzzed too."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        return st.integers(-3, 2000)
    if isinstance(value, float):  # angles and lifts, in their units
        floats = st.floats(-1e4, 1e4) | st.floats(-0.05, 0.05)
        return floats if tiny else floats.filter(_not_tiny)
    if isinstance(value, str):
        return st.text(max_size=10) | _SPECIAL_TEXT
    return values


def test_mutated_commands_let_nothing_unsafe_in(actuator: ActuatorNode) -> None:
    start_at_speed(actuator)
    base = json.loads(command_payload(INTAKE, NORMAL, event(330.0, 590.0, 0.008, cycle=1)))
    places = paths(base)
    accepted_some: list[int] = []

    @MUTATE
    @given(data=st.data())
    def check(data: st.DataObject) -> None:
        path = data.draw(st.sampled_from(places), label="path")
        value = data.draw(JSON | _similar(at(base, path), JSON), label="value")
        pending = dict(actuator.core.pending)
        try:
            ack = decode(CommandAck, actuator.on_command("key", json.dumps(replaced(base, path, value)).encode()))
        except (BadMessage, Rejected):
            assert actuator.core.pending == pending
            return
        assert ack.valve == INTAKE
        for ev in actuator.core.pending.values():  # whatever was queued is within what the actuator makes ...
            assert MIN_LIFT_M <= ev.lift_m <= MAX_LIFT_M
            assert actuator.core.guard(ev, RPM) is None  # ... and clear of the piston
        assert set(ack.accepted_cycles) <= set(actuator.core.pending)
        accepted_some.append(len(ack.accepted_cycles))
        actuator.core.pending.clear()
        actuator.core.pending.update(pending)

    check()
    assert sum(accepted_some) > 0  # the accepting path was exercised, not only refusals


def test_a_command_before_the_first_forecast_meets_the_guard_when_the_forecast_comes(actuator: ActuatorNode) -> None:
    """Before the first step the actuator knows no speed to check an event at: it queues it and the guard sees it at
    the first forecast; refused then, it leaves the queue and is counted and journaled like any refused command."""
    unsafe = event(300.0, 590.0, 0.010, cycle=1)  # 10 mm, opening 60 deg before gas-exchange TDC
    assert actuator.core.guard(unsafe, RPM) is not None  # the premise
    ack = decode(CommandAck, actuator.on_command("key", command_payload(INTAKE, NORMAL, unsafe)))
    assert ack.accepted_cycles == [0, 1] and ack.rejected == []
    start_at_speed(actuator)
    assert actuator.core.unfinished() == [0]  # cycle 0 waits or has started; cycle 1 is gone
    assert len(actuator.rejected) == 1 and actuator.rejected[0].startswith("cycle 1: unsafe")
    journal = actuator.node.parts_dir / f"{actuator.part_name}.events.jsonl"
    assert json.loads(journal.read_text().splitlines()[-1]) == {"refused": actuator.rejected[0]}


EIVC = tomllib.loads((REPO / "scenarios" / "strategies" / "eivc.toml").read_text())
# ints within float range and floats below 1e300 (the extremes have their own tests below); no
# magnitudes below 1e-300: an rpm node of 1e-308 makes numpy warn of an overflow (720 deg /
# (6 * rpm deg/s)), an error under filterwarnings=error though the strategy is refused as it should be.
STRATEGY_JSON = json_values(big_ints=False, max_float=1e300)


def test_mutated_strategy_requests(scheduler: SchedulerNode) -> None:
    base = {"schema_version": 1, "action": "send", "request_id": "fuzz-base-0001", "strategy": EIVC, "sender": "fuzz"}
    first = decode(StrategyReply, scheduler.on_strategy_request("key", json.dumps(base).encode()))
    assert first.accepted, first.reasons  # the preset itself is valid: the control
    places = paths(base)
    seen = {"accepted": 0, "rejected": 0}

    def one(path, value) -> None:
        version = scheduler.core.strategy_version
        try:
            doc = replaced(base, path, value)
            if path != ("request_id",):  # each request its own id (a repeated id is answered, not applied: tested elsewhere)
                doc["request_id"] = uuid.uuid4().hex
            reply = decode(StrategyReply, scheduler.on_strategy_request("key", json.dumps(doc).encode()))
        except BadMessage:
            assert scheduler.core.strategy_version == version
            return
        if reply.accepted:
            seen["accepted"] += 1
            assert scheduler.core.strategy_version == reply.version == version + 1
            doc = scheduler.core.strategy.model_dump(mode="json", exclude_none=True)
            c = scheduler.core
            again, reasons = validate_strategy(doc, cylinders=c.cylinders, geometry=c.geometry,
                                               current_rpm=c.current_rpm(scheduler.last_t_s), voltage_V=c.actuator_voltage_V)
            assert again is not None, reasons  # what is in force passes every layer
        else:
            seen["rejected"] += 1
            assert reply.reasons and scheduler.core.strategy_version == reply.version == version

    @MUTATE
    @given(data=st.data())
    def check(data: st.DataObject) -> None:
        path = data.draw(st.sampled_from(places), label="path")
        one(path, data.draw(STRATEGY_JSON | _similar(at(base, path), STRATEGY_JSON, tiny=False), label="value"))

    check()
    # both outcomes exercised whatever was drawn: a harmless change is accepted, a lift of 0 refused
    one(("strategy", "description"), "changed by the fuzz test")
    one(("strategy", "intake", "lift_m"), 0.0)
    assert seen["accepted"] and seen["rejected"]


# --- refusals of valid messages ---------------------------------------------------------------------


def test_command_for_another_valve_is_refused(actuator: ActuatorNode) -> None:
    with pytest.raises(Rejected, match="cyl/1/exhaust/0"):
        actuator.on_command(command_key(EXHAUST), command_payload(EXHAUST, NORMAL))
    assert actuator.core.pending == {}
    ack = decode(CommandAck, actuator.on_command(command_key(INTAKE), command_payload(INTAKE, NORMAL)))
    assert ack.accepted_cycles == [0]  # the control: the same command for its own valve is taken


def test_step_of_another_run_is_refused(actuator: ActuatorNode) -> None:
    before = actuator_state(actuator)
    with pytest.raises(Rejected, match="run 'r2'"):
        actuator.on_step("key", step_payload(0, 0.0, 0.01, run_id="r2"))
    assert actuator.on_state("key", step_payload(0, 0.0, 0.01, run_id="r2"), time.monotonic()) is None  # ignored
    assert actuator_state(actuator) == before
    actuator.on_step("key", step_payload(0, 0.0, 0.01))  # the control: its own run's step is taken
    assert actuator.steps == 1


def test_actuator_refuses_an_event_into_the_piston(actuator: ActuatorNode) -> None:
    start_at_speed(actuator)
    ack = decode(CommandAck, actuator.on_command(command_key(INTAKE), command_payload(INTAKE, UNSAFE)))
    assert ack.accepted_cycles == [] and len(ack.rejected) == 1
    assert "unsafe" in ack.rejected[0], ack.rejected
    assert actuator.core.pending == {}
    ack = decode(CommandAck, actuator.on_command(command_key(INTAKE), command_payload(INTAKE, NORMAL)))
    assert ack.accepted_cycles == [0] and ack.rejected == []
    assert actuator.core.pending == {0: NORMAL}


@pytest.mark.parametrize(
    "ev",
    [
        event(350.0, 580.0, 0.0115, open_abs=300.0, close_abs=580.0),  # says IVO 350, opens at 300 (cycle 0 starts at 0)
        event(350.0, 580.0, 0.010, open_abs=350.0, close_abs=580.0 + 720.0),  # says 230 deg, held open through the next TDCs
    ],
    ids=["opens-earlier-than-it-says", "closes-a-cycle-later-than-it-says"],
)
def test_actuator_refuses_absolute_angles_that_disagree_with_local_ones(actuator: ActuatorNode, ev) -> None:
    start_at_speed(actuator)
    ack = decode(CommandAck, actuator.on_command(command_key(INTAKE), command_payload(INTAKE, ev)))
    assert ack.accepted_cycles == [] and actuator.core.pending == {}


def test_the_part_file_has_every_report_of_the_journal_and_the_actuator_keeps_none(bus: NotingBus) -> None:
    # an actuator lives as long as the run: its reports go to the journal as they come, and the part file,
    # written at the end, takes them from there (in memory they were 4 MB a minute at 3000 rpm). A journal
    # that already holds another process's lines (the same file appended to) gives only this one's.
    node = Node(bus, RUN_ID, "actuator", INTAKE.name, incarnation=7)
    parts = node.parts_dir
    journal = parts / f"{INTAKE.name}@7.events.jsonl"
    journal.write_text(json.dumps({"report": {"cycle": 99, "from": "before"}}) + "\n")
    act = ActuatorNode(node, INTAKE)
    try:
        act.on_step("key", step_payload(0, 0.0, 0.02))
        act.on_command(command_key(INTAKE), command_payload(INTAKE, *(event(350.0, 580.0, 0.008, cycle=k) for k in range(6))))
        for k in range(1, 20):  # 0.4 s at 1500 rpm: five cycles
            act.on_step("key", step_payload(k, 0.02 * k, 0.02 * (k + 1)))
    finally:
        act.finish()
    assert not hasattr(act, "reports")
    lines = [json.loads(line) for line in journal.read_text().splitlines()]
    mine = [rec["report"] for rec in lines[lines.index(next(r for r in lines if "part" in r)):] if "report" in rec]
    part = json.loads((parts / f"{INTAKE.name}@7.json").read_text())
    assert [r["cycle"] for r in part["reports"]] == [0, 1, 2, 3, 4]  # the sixth event is still to come
    assert part["reports"] == mine and part["role"] == "actuator" and part["pending_at_end"]


def test_actuator_refuses_a_step_back_in_time(actuator: ActuatorNode) -> None:
    actuator.on_step("key", step_payload(2, 0.04, 0.06))
    with pytest.raises(Rejected):
        actuator.on_step("key", step_payload(3, 0.0, 0.02))  # a later step number, an earlier time


def test_actuator_takes_commands_after_an_overrun_first_step(actuator: ActuatorNode) -> None:
    # the step arrived 10 s ago: on_state takes its forecast and skips the compute (sim.t stays 0)
    actuator.on_state("key", step_payload(50, 1.0, 1.01), time.monotonic() - 10.0)
    assert actuator.overruns == 1
    ev = event(350.0, 580.0, 0.010, cycle=20)  # 20 cycles at 1500 rpm: 1.6 s, after the forecast's start
    ack = decode(CommandAck, actuator.on_command(command_key(INTAKE), command_payload(INTAKE, ev)))
    assert ack.accepted_cycles == [20]


def test_an_actuator_far_behind_catches_up_and_answers_its_step(actuator: ActuatorNode) -> None:
    # Real time on a busy machine: an actuator that heard 10.5 s of steps late computes them all with
    # the next one. Its answer carries that step's lift samples only: with every late step's it held
    # more than the message allows (100,000 samples, 10 s at 0.1 ms) and the actuator died building it.
    sample_s = actuator.config.sample_s
    n_late = int(round(10.5 / 0.02))
    assert n_late * 0.02 / sample_s > 100_000  # so the old answer would have overflowed
    heard = time.monotonic() - 1.0  # each arrived a second ago: more than a step late
    for k in range(n_late):
        actuator.on_state("key", step_payload(k, 0.02 * k, 0.02 * (k + 1)), heard)
    assert actuator.overruns == n_late and actuator.core.sim.t == 0.0  # nothing computed yet
    t0, t1 = 0.02 * n_late, 0.02 * (n_late + 1)
    rep = decode(ActuatorStepReply, actuator.on_step("key", step_payload(n_late, t0, t1)))
    # the valve's own time lands on the step's end within the solver's slack there (1e-6 of a 25 us step: 2.5e-11 s)
    assert rep.step == n_late and rep.t_s == t1 and actuator.core.sim.t == pytest.approx(t1, abs=1e-10)
    # the step's own grid: the samples after t0 up to t1 (the core's grid, sample_s apart)
    assert rep.samples_t0_s == pytest.approx(t0, abs=sample_s) and rep.samples_dt_s == sample_s
    assert len(rep.samples_lift_m) == pytest.approx(0.02 / sample_s, abs=1)


# --- the scheduler commanding the actuator -------------------------------------------------------


def test_scheduler_commands_are_acknowledged_by_the_actuator(bus: NotingBus, scheduler: SchedulerNode, actuator) -> None:
    """Positive control: routed to the actuator, the first step's events are accepted and queued."""
    bus.queryable(command_key(INTAKE), actuator.on_command)
    bus.queryable(command_key(EXHAUST), lambda key, payload: encode(
        CommandAck(valve=EXHAUST, incarnation=0, accepted_cycles=[e.cycle for e in decode(ValveCommand, payload).events])
    ))
    reply = decode(SchedulerStepReply, scheduler.on_step("key", step_payload(0, 0.0, 0.01)))
    assert reply.commanded >= 1
    assert {k for k, _ in bus.queries} <= {command_key(INTAKE), command_key(EXHAUST)}
    assert actuator.core.pending and actuator.rejected == [] and scheduler.refused == []
    assert all(ev.strategy_version == scheduler.core.strategy_version == 1 for ev in actuator.core.pending.values())


def test_scheduler_counts_nothing_no_actuator_acknowledged(bus: NotingBus, scheduler: SchedulerNode) -> None:
    """No reply to its command queries: the step is refused, or answered with nothing commanded."""
    try:
        reply = decode(SchedulerStepReply, scheduler.on_step("key", step_payload(0, 0.0, 0.01)))
    except Rejected as err:
        assert "acknowledge" in str(err)
    else:
        assert reply.commanded == 0
    assert {k for k, _ in bus.queries} == {command_key(INTAKE), command_key(EXHAUST)}  # both were asked
    assert scheduler.core.strategy_version == 1 and scheduler.refused == []


def test_scheduler_refuses_a_step_of_another_run(bus: NotingBus, scheduler: SchedulerNode, actuator) -> None:
    bus.queryable(command_key(INTAKE), actuator.on_command)  # would be acknowledged: only the run id refuses it
    bus.queryable(command_key(EXHAUST), lambda key, payload: encode(CommandAck(valve=EXHAUST, incarnation=0, accepted_cycles=[])))
    with pytest.raises(Rejected):
        scheduler.on_step("key", step_payload(0, 0.0, 0.01, run_id="r2"))


def test_scheduler_refuses_a_step_back_in_time(bus: NotingBus, scheduler: SchedulerNode) -> None:
    bus.queryable(command_key(INTAKE), lambda key, payload: encode(CommandAck(valve=INTAKE, incarnation=0, accepted_cycles=[])))
    bus.queryable(command_key(EXHAUST), lambda key, payload: encode(CommandAck(valve=EXHAUST, incarnation=0, accepted_cycles=[])))
    scheduler.on_step("key", step_payload(2, 0.04, 0.06))
    with pytest.raises(Rejected):
        scheduler.on_step("key", step_payload(3, 0.0, 0.02))


def test_strategy_with_an_integer_beyond_float_range(scheduler: SchedulerNode) -> None:
    payload = json.dumps({"schema_version": 1, "action": "send", "request_id": "int-beyond-float", "strategy": {"name": "x", "intake": {"open_deg": 10**400}}})
    reply = decode(StrategyReply, scheduler.on_strategy_request("key", payload.encode()))
    assert not reply.accepted and scheduler.core.strategy_version == 1


def test_strategy_with_rpm_nodes_near_the_float_maximum(scheduler: SchedulerNode) -> None:
    huge = {"rpm": [1e308, 1.7e308], "load": [0.5], "values": [[350.0, 350.0]]}
    payload = json.dumps({"schema_version": 1, "action": "send", "request_id": "rpm-near-float-max", "strategy": {"name": "x", "intake": {"open_deg": huge}}})
    reply = decode(StrategyReply, scheduler.on_strategy_request("key", payload.encode()))
    assert not reply.accepted and scheduler.core.strategy_version == 1


# --- MainThread ----------------------------------------------------------------------------------

SERVE_LIMIT_S = 10.0  # serve's until() is true after this at the latest: a broken test cannot hang
JOIN_S = 5.0  # serve checks until() every idle_s (0.1 s): it ends well within this once told


class Served:
    """``MainThread.serve`` on a thread of its own, until told to stop (or SERVE_LIMIT_S)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, bool]] = []
        self.mt = MainThread(on_reject=lambda key, bad: self.calls.append((key, bad)))
        self.stop = threading.Event()
        self.error: BaseException | None = None
        deadline = time.monotonic() + SERVE_LIMIT_S
        self.thread = threading.Thread(target=self._run, args=(lambda: self.stop.is_set() or time.monotonic() > deadline,))

    def _run(self, until) -> None:
        try:
            self.mt.serve(until, idle_s=0.01)
        except BaseException as err:  # noqa: BLE001 - kept for the test to look at
            self.error = err

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(JOIN_S)
        self.mt.close()
        assert not self.thread.is_alive()


def _raise(exc: BaseException):
    def fn(key: str, payload: bytes) -> bytes:
        raise exc

    return fn


def ask(handler, key: str, payload: bytes) -> bytes:
    """Call a deferred handler as a queryable would and wait (bounded) for its answer."""
    done, box = threading.Event(), []

    def answer(reply: bytes | None = None, *, error: str | None = None) -> None:
        box.append((reply, error))
        done.set()

    handler(key, payload, answer)
    assert done.wait(JOIN_S), "no answer"
    reply, error = box[0]
    if error is not None:
        raise Rejected(error)
    return reply


def test_main_thread_answers_and_counts() -> None:
    with Served() as s:
        ok = s.mt.wrap(lambda key, payload: payload[::-1])
        assert getattr(ok, "deferred", False)  # the bus's thread hands the call over and returns
        assert ask(ok, "k/ok", b"abc") == b"cba"
        with pytest.raises(Rejected, match="not a valid Control"):
            ask(s.mt.wrap(_raise(BadMessage("not a valid Control: ..."))), "k/bad", b"x")
        with pytest.raises(Rejected, match="wrong valve"):
            ask(s.mt.wrap(_raise(Rejected("wrong valve"))), "k/refused", b"x")
        assert s.calls == [("k/bad", True), ("k/refused", False)]  # a success is not counted
        assert s.thread.is_alive() and s.error is None  # refusals do not end serve


def test_main_thread_handlers_return_before_the_answer_is_ready() -> None:
    """A handler called on a bus thread returns at once; the answer comes when the main thread has it."""
    release = threading.Event()
    with Served() as s:
        slow = s.mt.wrap(lambda key, payload: (release.wait(JOIN_S), b"late")[1])
        answered = threading.Event()
        t0 = time.monotonic()
        slow("k/slow", b"", lambda reply=None, error=None: answered.set())
        assert time.monotonic() - t0 < 0.5 and not answered.is_set()  # s: returned, not waited for the work
        release.set()
        assert answered.wait(JOIN_S)


def test_urgent_calls_go_before_waiting_ones() -> None:
    mt = MainThread()
    order: list[str] = []
    for name, urgent in (("step-1", False), ("step-2", False), ("command", True)):
        mt.wrap(lambda key, payload, n=name: order.append(n) or b"", urgent=urgent)(name, b"", lambda *a, **k: None)
    deadline = time.monotonic() + JOIN_S
    mt.serve(lambda: len(order) == 3 or time.monotonic() > deadline, idle_s=0.01)
    assert order == ["command", "step-1", "step-2"]


def test_main_thread_posted_messages_are_counted() -> None:
    with Served() as s:
        s.mt.post(lambda key, payload, arrived: _raise(BadMessage("bad"))(key, payload))("k/bad", b"x")
        s.mt.post(lambda key, payload, arrived: _raise(Rejected("no"))(key, payload))("k/refused", b"x")
        deadline = time.monotonic() + JOIN_S  # bound on the wait for serve to run both
        while len(s.calls) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert s.calls == [("k/bad", True), ("k/refused", False)]


def test_main_thread_other_errors_answer_then_end_serve() -> None:
    """Anything else is a bug of the role: the caller gets the reason, and serve raises it (the process ends)."""
    with Served() as s:
        with pytest.raises(Rejected, match="ZeroDivisionError"):
            ask(s.mt.wrap(_raise(ZeroDivisionError("boom"))), "k/crash", b"x")
        s.thread.join(JOIN_S)
        assert isinstance(s.error, ZeroDivisionError) and s.calls == []


# --- Inline (every role in one process) --------------------------------------------------------------


def test_inline_answers_and_counts_like_the_main_thread() -> None:
    calls: list[tuple[str, bool]] = []
    inline = Inline(on_reject=lambda key, bad: calls.append((key, bad)))
    assert inline.wrap(lambda key, payload: payload[::-1])("k/ok", b"abc") == b"cba"
    with pytest.raises(Rejected, match="not a valid Control"):
        inline.wrap(_raise(BadMessage("not a valid Control: ...")))("k/bad", b"x")
    with pytest.raises(Rejected, match="wrong valve"):
        inline.wrap(_raise(Rejected("wrong valve")))("k/refused", b"x")
    inline.post(lambda key, payload, arrived: _raise(BadMessage("bad"))(key, payload))("k/posted", b"x")
    assert calls == [("k/bad", True), ("k/refused", False), ("k/posted", True)]
    with pytest.raises(ZeroDivisionError):  # a bug of the role is not swallowed: the in-process run ends with it
        inline.wrap(_raise(ZeroDivisionError("boom")))("k/crash", b"x")
    inline.close()
    with pytest.raises(Rejected, match="stopping"):
        inline.wrap(lambda key, payload: payload)("k/late", b"x")


def test_a_long_handler_lets_urgent_calls_through_between_its_pieces() -> None:
    mt = MainThread()
    order: list[str] = []

    def long_step(key: str, payload: bytes) -> bytes:
        for piece in range(3):
            order.append(f"piece {piece}")
            if piece == 0:  # a command arrives while the first piece is computed
                mt.wrap(lambda k, p: order.append("command") or b"", urgent=True)("cmd", b"", lambda *a, **kw: None)
                mt.wrap(lambda k, p: order.append("next step") or b"")("step", b"", lambda *a, **kw: None)
            mt.run_urgent()
        return b""

    mt.wrap(long_step)("step", b"", lambda *a, **kw: None)
    deadline = time.monotonic() + JOIN_S
    mt.serve(lambda: "next step" in order or time.monotonic() > deadline, idle_s=0.01)
    assert order == ["piece 0", "command", "piece 1", "piece 2", "next step"]  # the step queued behind waits its turn
