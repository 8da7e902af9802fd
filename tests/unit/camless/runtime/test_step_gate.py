"""In-band identity: steps only from the run's live engine, on its grid, in sequence; commands only
from the live scheduler; the run's end only from the engine. Over the in-memory bus, which carries
liveliness tokens like Zenoh does (a token's incarnation is the last chunk of its key)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.runtime.bus import InMemoryBus, Rejected
from camless.runtime.keys import RunKeys
from camless.runtime.messages import Control, CrankForecast, EngineStep, SchedulerStepReply, decode, encode
from camless.runtime.node import Node, StepGate

REPO = Path(__file__).resolve().parents[4]
RUN = "r1"
K = RunKeys(RUN)
ENGINE = 11


def _scenario(mode: str):
    sc = load_scenario(REPO / "scenarios" / "single-cylinder.toml")  # step_s 0.02 s, 1500 rpm
    return sc.with_overrides(mode=mode, duration_s=100.0)


def _bus(tmp_path: Path, mode: str = "lockstep") -> InMemoryBus:
    bus = InMemoryBus()
    info = encode(run_info(_scenario(mode), RUN, tmp_path))
    bus.queryable(K.run_info(), lambda key, payload: info)
    bus.declare_token(K.alive("engine", "engine", ENGINE))
    return bus


def step(n: int, *, engine: int = ENGINE, t_s: float | None = None, dt: float = 0.02) -> EngineStep:
    t = n * 0.02 if t_s is None else t_s
    fc = CrankForecast(t_s=t, crank_angle_deg=9000.0 * t, load=0.5, speed_knots=[(t, 1500.0)])
    return EngineStep(run_id=RUN, engine_incarnation=engine, step=n, t_s=t, t_end_s=t + dt, forecast=fc)


def _gate(tmp_path: Path, mode: str = "lockstep") -> tuple[Node, StepGate]:
    node = Node(_bus(tmp_path, mode), RUN, "actuator", "c1-intake-0", incarnation=1, info_timeout_s=1.0)
    return node, StepGate(node)


def test_lockstep_takes_the_next_step_and_refuses_a_jump_without_adopting_it(tmp_path):
    node, gate = _gate(tmp_path)
    assert gate.admit(step(0), "k") is None and gate.admit(step(1), "k") is None
    why = gate.admit(step(10**9, t_s=10**9 * 0.02), "k")
    assert why is not None and "one after another" in why
    assert gate.last == 1  # never adopted: the real next step still goes through
    assert gate.admit(step(2), "k") is None and gate.last == 2
    assert gate.admit(step(2), "k") is None  # a repeat: the caller answers it as before
    assert node.message_counts()["refused_total"] == 1


def test_a_step_from_another_engine_incarnation_is_refused(tmp_path):
    node, gate = _gate(tmp_path)
    why = gate.admit(step(0, engine=ENGINE + 1), "k")
    assert why is not None and str(ENGINE) in why and gate.last == -1
    assert gate.admit(step(0), "k") is None  # the control: the live engine's


def test_a_step_off_the_engines_grid_is_refused(tmp_path):
    _node, gate = _gate(tmp_path)
    assert gate.admit(step(0), "k") is None
    assert "grid" in gate.admit(step(1, t_s=0.03), "k")  # number 1 is t = 0.02 s
    assert "grid" in gate.admit(step(1, dt=0.5), "k")  # a step longer than the engine's
    assert gate.admit(step(1), "k") is None


def test_a_restarted_process_joins_at_the_step_it_first_hears(tmp_path):
    _node, gate = _gate(tmp_path)
    assert gate.admit(step(500), "k") is None and gate.admit(step(501), "k") is None


def test_real_time_may_skip_steps_but_never_take_one_the_engines_clock_has_not_made_due(tmp_path):
    _node, gate = _gate(tmp_path, "realtime")
    origin = time.time() - 10.0  # the engine's clock started 10 s ago

    def due(n: int, t: float | None = None, **kw) -> EngineStep:
        s = step(n, **kw)
        return s.model_copy(update={"due_unix_s": origin + (s.t_s if t is None else t)})

    assert gate.admit(step(40), "k") is None  # a joiner's first step (no due time: step 0 is a query)
    assert gate.admit(due(41), "k") is None and gate.origin == pytest.approx(origin)
    assert gate.admit(due(400), "k") is None  # 7 s of steps skipped: the engine caught up, all due in the past
    far = 10**6
    why = gate.admit(due(far, t_s=far * 0.02), "k")  # forged: due 20000 s from now
    assert why is not None and "from now" in why and gate.last == 400
    why = gate.admit(due(far, t_s=far * 0.02, t=5.0), "k")  # forged: due now, but its time moves the clock's origin
    assert why is not None and "clock" in why and gate.last == 400
    assert gate.admit(due(401), "k") is None  # the real next step still goes through


def test_a_step_sent_from_the_future_is_refused(tmp_path):
    # the lag meter takes the least (arrival - sent) of the run for the clocks' offset: one step claiming to be sent
    # later than now would make every step after it read late (and --on-lag stop a healthy run)
    _node, gate = _gate(tmp_path, "realtime")
    origin = time.time() - 10.0
    s = step(500).model_copy(update={"due_unix_s": origin + 10.0})
    assert gate.admit(s.model_copy(update={"sent_unix_s": time.time() + 0.01}), "k") is None  # clocks a little apart
    why = gate.admit(step(501).model_copy(update={"due_unix_s": origin + 10.02, "sent_unix_s": time.time() + 60.0}), "k")
    assert why is not None and "sent" in why and gate.last == 500


def test_is_live_waits_for_a_late_token_but_not_forever(tmp_path):
    bus = _bus(tmp_path)
    node = Node(bus, RUN, "actuator", "c1-intake-0", incarnation=1, info_timeout_s=1.0)
    t0 = time.monotonic()
    assert not node.is_live("scheduler", 5, wait_s=0.2)  # no scheduler ever: refused after the bound
    assert 0.15 < time.monotonic() - t0 < 1.0
    bus.declare_token(K.alive("scheduler", "scheduler", 5))
    assert node.is_live("scheduler", 5) and not node.is_live("scheduler", 6)


def test_the_runs_end_is_taken_only_from_its_engine(tmp_path):
    bus = _bus(tmp_path)
    node = Node(bus, RUN, "scheduler", "scheduler", incarnation=5, info_timeout_s=1.0)
    bus.put(K.engine_end(), encode(Control(command="stop", reason="forged", incarnation=ENGINE + 1)))
    bus.put(K.engine_end(), encode(Control(command="stop", reason="no incarnation")))
    assert not node.stop.is_set() and node.message_counts()["refused_total"] == 2
    bus.put(K.engine_end(), encode(Control(command="stop", reason="done", incarnation=ENGINE)))
    assert node.stop.is_set() and node.stop_reason == "done"


def test_a_forged_far_step_does_not_silence_the_scheduler(tmp_path):
    """The attack that ended a run with no events: step 10^9 made every real step look like a repeat."""
    from scheduler.node import SchedulerNode

    bus = _bus(tmp_path)
    for v in ("cyl/1/intake/0", "cyl/1/exhaust/0"):  # stand-in actuators: acknowledge everything
        def ack(key, payload, v=v):
            from camless.runtime.messages import CommandAck, ValveCommand

            cmd = decode(ValveCommand, payload)
            return encode(CommandAck(valve=cmd.valve, incarnation=1, accepted_cycles=[e.cycle for e in cmd.events]))

        bus.queryable(f"{K.base}/command/{v}", ack)
    sched = SchedulerNode(Node(bus, RUN, "scheduler", "scheduler", incarnation=5, info_timeout_s=1.0))
    try:
        assert decode(SchedulerStepReply, sched.on_step("k", encode(step(0)))).step == 0
        with pytest.raises(Rejected, match="one after another"):
            sched.on_step("k", encode(step(10**9, t_s=10**9 * 0.02)))
        with pytest.raises(Rejected, match="engine incarnation"):
            sched.on_step("k", encode(step(1, engine=99)))
        sched.hear_state("k", encode(step(10**9, t_s=10**9 * 0.02)))
        assert sched._newest_heard < 10**9  # the real-time "newer step waiting" never trusts it
        total = 0
        for n in range(1, 20):  # 0.4 s at 1500 rpm: 5 cycles, events due
            total += decode(SchedulerStepReply, sched.on_step("k", encode(step(n)))).commanded
        assert total > 0 and sched.last_step == 19
        sent = dict(sched.sent)
        replay = decode(SchedulerStepReply, sched.on_step("k", encode(step(5))))  # a replayed old step
        assert replay.commanded == 0 and sched.sent == sent and sched.last_step == 19
        assert sched.node.message_counts()["refused_total"] == 2
    finally:
        sched.finish()
