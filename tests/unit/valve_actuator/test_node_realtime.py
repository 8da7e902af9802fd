"""A real-time actuator in a catch-up: a command is judged with the crank forecast it was planned with.

In real time an actuator that trails the crank computes many steps in one go and takes the commands that
come meanwhile between them (they are urgent on its main thread). The steps the engine posts meanwhile
carry the newer forecasts; if they waited behind the catch-up, the clearance guard judged each command at
the speed of a forecast from before it: a run whose valves fell behind during the speed ramp refused
hundreds of safe events (a 10 mm intake opening 330 deg after firing TDC is safe at 3000 rpm, not at 1500).

Built on a real node over the in-memory bus and the real dispatcher (``MainThread``) that the actuator
process runs, wired by ``valve_actuator.node.start`` as in the process.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import RunKeys
from camless.runtime.messages import CommandAck, CrankForecast, EngineStep, ValveCommand, ValveEventCommand, ValveId, decode, encode
from camless.runtime.node import MainThread, Node
from valve_actuator.guard import ClearanceGuard
from valve_actuator.node import ActuatorNode, start

REPO = Path(__file__).resolve().parents[3]
BASE = load_scenario(REPO / "scenarios" / "single-cylinder.toml")
SCENARIO = BASE.model_copy(update={"cosim": BASE.cosim.model_copy(update={"mode": "realtime"})})
RUN_ID = "rt1"
KEYS = RunKeys(RUN_ID)
INTAKE = ValveId(cylinder=1, kind="intake", index=0)
ENGINE_INC, SCHEDULER_INC = 3, 4
STEP_S = SCENARIO.cosim.step_s
ORIGIN = time.time() - 10.0  # the engine clock's origin: every step below is due (in the past)
SLOW, FAST = 1500.0, 3000.0
# safe at FAST, refused at SLOW (checked below, so the test cannot pass for the wrong reason)
EVENT = ValveEventCommand(cycle=1, open_local_deg=330.0, close_local_deg=560.0, open_crank_deg=720.0 + 330.0,
                          close_crank_deg=720.0 + 560.0, lift_m=10e-3)


def step(k: int, angle_deg: float, rpm: float) -> bytes:
    t = k * STEP_S
    fc = CrankForecast(t_s=t, crank_angle_deg=angle_deg, load=0.8, speed_knots=[(t, rpm)])
    return encode(EngineStep(run_id=RUN_ID, engine_incarnation=ENGINE_INC, step=k, t_s=t, t_end_s=t + STEP_S, forecast=fc,
                             due_unix_s=ORIGIN + t))


@pytest.fixture
def wired(tmp_path: Path) -> Iterator[tuple[InMemoryBus, MainThread, ActuatorNode]]:
    bus = InMemoryBus()
    info = encode(run_info(SCENARIO, RUN_ID, tmp_path))
    bus.queryable(KEYS.run_info(), lambda key, payload: info)
    bus.declare_token(KEYS.alive("engine", "engine", ENGINE_INC))
    bus.declare_token(KEYS.alive("scheduler", "scheduler", SCHEDULER_INC))
    mt = MainThread()
    act = start(Node(bus, RUN_ID, "actuator", INTAKE.name, incarnation=1), INTAKE, mt)
    try:
        yield bus, mt, act
    finally:
        mt.close()
        act.finish()
        bus.close()


def test_the_event_is_safe_only_at_the_newer_speed() -> None:
    guard = ClearanceGuard(1, "intake", 0.0, SCENARIO.engine.geometry, 1000.0, "open_loop")
    assert guard(EVENT, FAST) is None
    assert guard(EVENT, SLOW) is not None


def test_a_command_amid_a_catch_up_is_judged_with_the_forecast_posted_before_it(wired) -> None:
    bus, mt, act = wired
    acks: list[CommandAck] = []
    seen: dict[str, object] = {}
    real_between = act.between_pieces

    def between() -> None:
        # the engine posts step 1 (the speed now FAST), then the scheduler commands the event planned from it,
        # both while this valve still computes step 0; the dispatcher's urgent calls run here, as in the process
        if "done" not in seen:
            seen["done"] = True
            bus.put(KEYS.engine_state(), step(1, 6.0 * SLOW * STEP_S, FAST))
            cmd = ValveCommand(run_id=RUN_ID, scheduler_incarnation=SCHEDULER_INC, valve=INTAKE, events=[EVENT])
            # the scheduler's query waits for its answer: from its own thread, as over the network
            asker = threading.Thread(target=lambda: acks.extend(
                decode(CommandAck, r.payload) for r in bus.query(KEYS.valve_command(1, "intake", 0), encode(cmd), timeout_s=5.0) if r.ok))
            asker.start()
            deadline = time.monotonic() + 5.0
            while mt._q.qsize() < 2 and time.monotonic() < deadline:  # the step and the command queued
                time.sleep(0.001)
            steps_before = act.steps
            real_between()
            asker.join(timeout=5.0)
            seen["steps_inside"] = act.steps - steps_before  # no step computed inside another
            seen["latest_t_s"] = act.core.timeline.latest_t_s
        else:
            real_between()

    act.between_pieces = between
    act.on_state(KEYS.engine_state(), step(0, 0.0, SLOW), time.monotonic())  # on time: computes step 0
    assert seen["done"]
    assert seen["latest_t_s"] == pytest.approx(STEP_S)  # step 1's forecast was taken amid step 0's computation ...
    assert seen["steps_inside"] == 0  # ... but not its physics, which joins the next step's
    assert act._behind == [pytest.approx(2 * STEP_S)]
    assert len(acks) == 1
    assert acks[0].rejected == [] and acks[0].accepted_cycles == [1]
    # the next step heard in time computes both
    act.on_state(KEYS.engine_state(), step(2, 6.0 * SLOW * STEP_S + 6.0 * FAST * STEP_S, FAST), time.monotonic())
    assert act.core.sim.t == pytest.approx(3 * STEP_S)
    assert act.steps == 2
