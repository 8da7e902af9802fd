"""The actuator's capability figures (valve_actuator.capability) against the model they summarise."""

from __future__ import annotations

import numpy as np
import pytest

from camless.runtime.messages import ValveEventCommand
from valve_actuator import capability as cap
from valve_actuator.core import ActuatorCore
from valve_actuator.control.drive import ValveCommand, simulate_valve_event


@pytest.mark.parametrize("lift_mm", [5.0, 10.0])
def test_leads_and_rates_match_the_model(lift_mm):
    r = simulate_valve_event(ValveCommand(lift_mm * 1e-3, 1e-3, 12e-3), 40e-3, solver="fast")
    open_lead = r.t_open_1mm_s - 1e-3
    reach = r.t_target_s - 1e-3
    close_lead = r.t_close_1mm_s - 12e-3
    assert open_lead == pytest.approx(cap.OPEN_LEAD_S, abs=0.15e-3)  # s: the lead varies +-0.1 ms with the rest state
    assert reach == pytest.approx(cap.REACH_OFFSET_S + cap.REACH_S_PER_M * lift_mm * 1e-3, rel=0.15)  # strokes are discrete
    assert close_lead == pytest.approx(cap.CLOSE_LEAD_S_PER_M * lift_mm * 1e-3, rel=0.15)


def _events_at(rpm: float, lift_m: float, cycles: int = 4, control: str = "open_loop"):
    core = ActuatorCore(control=control)
    dps = 6.0 * rpm
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    core.add_events([ValveEventCommand(cycle=k, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=720.0 * k + 350.0,
                                       close_crank_deg=720.0 * k + 580.0, lift_m=lift_m) for k in range(cycles)])
    outs, t = [], 0.0
    while t < cycles * 720.0 / dps + 0.01:
        core.timeline.add(t, dps * t, [(t, rpm)])
        outs.append(core.do_step(t + 0.01))
        t += 0.01
    crank = np.concatenate([o.crank_angle_deg for o in outs])
    lift = np.concatenate([o.lift_m for o in outs])
    return crank, lift, [r for o in outs for r in o.reports]


@pytest.mark.parametrize("rpm, control", [(2000.0, "open_loop"), (3000.0, "open_loop"), (4000.0, "open_loop"),
                                          (4500.0, "closed_loop"), (5500.0, "closed_loop"), (6000.0, "closed_loop")])
def test_a_lift_within_the_holdable_one_is_made(rpm, control):
    lift = 0.97 * cap.holdable_lift_m(cap.window_s(350.0, 580.0, rpm), **cap.close_rates(control))
    lift = min(lift, 10e-3)  # the closed loop: 10 mm at 4500 rpm (the speed asked for it), 7.15 at 5500, 6.1 at 6000
    _, _, reports = _events_at(rpm, lift, control=control)
    assert len(reports) == 4
    for r in reports:
        assert "lift_short" not in r.status, r
        assert abs(r.open_error_deg) <= 1.0 and abs(r.close_error_deg) <= 1.5  # deg; 1.5: a step of the close (model.md 15)


def _run_core(rpm: float, lift_m: float, voltage_V: float, open_deg: float, close_deg: float, cycles: int = 3, control: str = "open_loop",
              opening: str = "plain"):
    from valve_actuator.paper.envelope import steady_events

    return steady_events(rpm, lift_m, voltage_V, open_deg, close_deg, cycles=cycles, sample_s=2e-5, control=control,  # 20 us: 0.36 deg at 3000 rpm
                         opening=opening)


# the range of drives the scenario accepts, between measured ones too; the closed loop's opening is the open
# loop's (docs/model.md section 22), so its sweep takes three of them (about 10 s each on a quiet machine)
SWEEP_VOLTAGES = {"open_loop": (700.0, 925.0, 1000.0, 1400.0, 1500.0), "closed_loop": (700.0, 1000.0, 1500.0)}


def _sweep(control: str = "open_loop"):
    """Speeds x lifts x voltages x windows: fixed windows and the shipped maps' own (intake and exhaust, part and full load)."""
    from scheduler.timing_map import default_maps

    maps = default_maps()
    cases = []
    if control == "scheduled":
        # the closed loop's opening schedule runs the rows only (the scheduler steps a lift onto one; any other lift,
        # or a row the window cannot hold, runs the plain closed loop, swept above): every row, at speeds and windows
        # from short to long
        from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

        for o in OPENING_SCHEDULE:
            for rpm in (1000.0, 3000.0, 4500.0, 6000.0):
                for window in (180.0, 280.0):
                    cases.append((rpm, o.lift_m, o.voltage_V, 350.0, 350.0 + window))
        return cases
    for rpm in (1000.0, 2000.0, 3000.0, 4500.0, 6000.0):
        for voltage in SWEEP_VOLTAGES[control]:
            for lift in (4e-3, 7.5e-3, 10e-3):
                for window in (180.0, 230.0, 280.0):
                    cases.append((rpm, lift, voltage, 350.0, 350.0 + window))
            for kind in ("intake", "exhaust"):
                for load in (0.3, 1.0):
                    m = getattr(maps, kind).at(rpm, load)
                    close = m.open_deg + (m.close_deg - m.open_deg) % 720.0
                    cases.append((rpm, m.lift_m, voltage, m.open_deg, close))
    return cases


@pytest.mark.parametrize("control", ["open_loop", "closed_loop", "scheduled"])
def test_the_lift_envelope_bounds_every_simulated_lift(control):
    """The clash checks (scheduler and the actuator's own guard) bound the lift by lift_envelope_m: it must hold everywhere.

    Every case is run on the actuator core as the engine runs it (three cycles, steady speed),
    including lifts the window cannot hold (the core then holds less) and every voltage allowed,
    with each controller against its own envelope (the closed loop closes faster: higher before its closing).
    """
    worst = (-np.inf, None)
    gaps = []
    opening = "scheduled" if control == "scheduled" else "plain"
    control = "closed_loop" if control == "scheduled" else control  # the schedule is checked against the closed loop's envelope
    for rpm, lift_m, voltage, open_deg, close_deg in _sweep("scheduled" if opening == "scheduled" else control):
        crank, lift = _run_core(rpm, lift_m, voltage, open_deg, close_deg, control=control, opening=opening)
        bound = np.zeros_like(lift)
        for k in range(3):
            bound = np.maximum(bound, cap.lift_envelope_m(crank, 720.0 * k + open_deg, 720.0 * k + close_deg, lift_m, rpm, voltage, control))
        excess = float((lift - bound).max())
        if excess > worst[0]:
            worst = (excess, (rpm, lift_m, voltage, open_deg, close_deg))
        inside = bound > 1e-3
        gaps.append(float((bound[inside] - lift[inside]).mean()))
    # 1 um: the samples are compared where they are, no tolerance beyond round-off of the interpolation
    assert worst[0] <= 1e-6, f"the lift exceeds its envelope by {worst[0] * 1e3:.3f} mm at (rpm, lift, V, open, close) = {worst[1]}"
    assert np.median(gaps) < 3e-3  # m: a loose bound (a stroke and the overshoot above the mean), not a useless one


def test_the_actuators_guard_checks_with_its_own_drive():
    """The shipped intake event at 1000 rpm and full load (10 mm, open 350 deg) keeps its 2 mm from
    the piston with the default 1000 V drive (3.1 mm on the model) but not at 1500 V, where the
    valve rises faster and overshoots more (1.9 mm on the model): the guard refuses it there."""
    from engine.geometry import EngineGeometry
    from valve_actuator.guard import ClearanceGuard

    ev = ValveEventCommand(cycle=0, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=350.0, close_crank_deg=580.0,
                           lift_m=10e-3)
    geometry = EngineGeometry()
    assert ClearanceGuard(1, "intake", 0.0, geometry, voltage_V=1000.0)(ev, 1000.0) is None
    why = ClearanceGuard(1, "intake", 0.0, geometry, voltage_V=1500.0)(ev, 1000.0)
    assert why is not None and why.startswith("unsafe: the valve would come within")
    # and the model agrees: at 1500 V the simulated valve does come closer than 2 mm
    crank, lift = _run_core(1000.0, 10e-3, 1500.0, 350.0, 580.0)
    theta = crank % 720.0
    real = np.asarray(geometry.head_gap_m(theta)) + geometry.intake_pocket_depth_m - lift
    assert real[crank > 720.0].min() < cap.MIN_CLEARANCE_M["intake"]


def test_an_envelope_beyond_the_measured_drives_is_refused():
    with pytest.raises(ValueError, match="no envelope measured above"):
        cap.lift_envelope_m(np.array([400.0]), 350.0, 580.0, 10e-3, 1000.0, voltage_V=2000.0)


# --- many events at once (the scheduler's strategy checks): the same numbers as one at a time ----

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from engine.geometry import EngineGeometry  # noqa: E402

_EVENT = st.tuples(
    st.floats(0.0, 720.0, exclude_max=True),  # open
    st.floats(0.0, 720.0, exclude_max=True),  # close
    st.floats(cap.MIN_LIFT_M, cap.MAX_LIFT_M) | st.floats(1e-5, 0.05),  # in the accepted range, and beyond it
    st.floats(50.0, 20000.0),  # rpm
)


@settings(database=None, max_examples=40, deadline=None)  # each example: up to 300 scalar clearances, ~0.1 s
@given(
    events=st.lists(_EVENT, min_size=1, max_size=300),
    voltage=st.sampled_from([700.0, 1000.0, 1234.0, 1500.0]),
    pocket_m=st.floats(0.0, 6e-3),
    deck_m=st.floats(0.5e-3, 3e-3),
    kind=st.sampled_from(["intake", "exhaust"]),
    control=st.sampled_from(cap.CONTROLS),
)
def test_min_valve_clearances_is_min_valve_clearance_bit_for_bit(events, voltage, pocket_m, deck_m, kind, control) -> None:
    g = EngineGeometry(deck_clearance_m=deck_m)
    o, c, lift, rpm = (np.array(x) for x in zip(*events))
    many, deg = cap.min_valve_clearances(g.head_gap_m, pocket_m, o, c, lift, rpm, voltage, control)
    one = [cap.min_valve_clearance(g.head_gap_m, pocket_m, *e, voltage, control) for e in events]
    assert np.array_equal(many, [x for x, _ in one])
    assert np.array_equal(deg, [d for _, d in one])  # the same angle too (the first where the minimum is)


def test_min_valve_clearances_of_blocks_of_alike_events() -> None:
    # many events that open together: the angles a block skips are the ones that matter least; the
    # result must still be the scalar one, event by event (blocks of CLEARANCE_BATCH and a remainder)
    g = EngineGeometry()
    n = 3 * cap.CLEARANCE_BATCH + 5
    rng = np.random.default_rng(7)
    o = np.full(n, 350.0) + rng.uniform(-0.5, 0.5, n)
    c = np.full(n, 590.0) + rng.uniform(-40.0, 40.0, n)
    lift = rng.uniform(cap.MIN_LIFT_M, cap.MAX_LIFT_M, n)
    rpm = rng.uniform(800.0, 6000.0, n)
    many, deg = cap.min_valve_clearances(g.head_gap_m, g.intake_pocket_depth_m, o, c, lift, rpm, 1000.0)
    for i in range(0, n, 17):
        assert (many[i], deg[i]) == cap.min_valve_clearance(g.head_gap_m, g.intake_pocket_depth_m, o[i], c[i], lift[i], rpm[i], 1000.0)


def test_holdable_lift_takes_arrays_and_numbers_alike() -> None:
    w = np.array([0.0, 1e-3, 5e-3, 20e-3])
    assert np.array_equal(cap.holdable_lift_m(w), [cap.holdable_lift_m(float(x)) for x in w])
    assert isinstance(cap.holdable_lift_m(5e-3), float)


def test_the_closed_loops_envelope_is_higher_before_the_closing_and_never_lower():
    # the closed loop closes 10 -> 1 mm in ~4 ms (the open loop in ~12): before its closing crossing it can be higher
    crank = np.arange(300.0, 700.0, 0.5)
    ol = cap.lift_envelope_m(crank, 350.0, 580.0, 10e-3, 3000.0, 1000.0, "open_loop")
    cl = cap.lift_envelope_m(crank, 350.0, 580.0, 10e-3, 3000.0, 1000.0, "closed_loop")
    assert np.all(cl >= ol)
    before = (crank > 560.0) & (crank < 580.0)
    assert np.all(cl[before] > ol[before])
    with pytest.raises(ValueError, match="unknown control"):
        cap.lift_envelope_m(crank, 350.0, 580.0, 10e-3, 3000.0, 1000.0, "bang_bang")


def test_the_schedule_extra_table_has_one_entry_per_row_of_the_opening_schedule():
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    assert {(round(o.voltage_V), round(o.lift_m, 6)) for o in OPENING_SCHEDULE} == set(cap.SCHEDULE_EXTRA_S)
    assert all(0.0 < s < 3e-3 for s in cap.SCHEDULE_EXTRA_S.values())  # 0.15-2.25 ms measured (docs/model.md 22.4)


def test_a_scheduled_lift_is_the_largest_row_that_fits_or_the_command_itself():
    f = cap.scheduled_lift_m
    wide = 0.05  # 50 ms: every row fits
    assert f(0.0067, wide, 1000.0) == 0.005 and f(0.0075, wide, 1000.0) == 0.0075 and f(0.012, wide, 1000.0) == 0.010
    assert f(0.0067, wide, 1200.0) == 0.0067  # no rows at this drive: the plain closed loop
    assert f(0.0024, wide, 1000.0) == 0.0024  # below every row
    # over windows from too short for any row to wide: a row that fits with the time it adds and no larger row that
    # does, or the command where none fits; more window never steps the lift down
    rows = sorted(r for v, r in cap.SCHEDULE_EXTRA_S if v == 1000)
    got = []
    for w in np.arange(3e-3, 20e-3, 2.5e-5):
        lift = f(0.0095, w, 1000.0)
        fits = [r for r in rows if r <= 0.0095 and cap.holdable_lift_m(w - cap.SCHEDULE_EXTRA_S[(1000, r)], close_lead_table=True) >= r]
        assert lift == (max(fits) if fits else 0.0095)
        got.append(lift if fits else 0.0)
    assert got[0] == 0.0 and got[-1] == 0.008 and np.all(np.diff(got) >= 0.0)
    # the schedule's time matters: some window holds 5 mm by the plain closed loop's figures and gets 4 mm
    assert any(cap.holdable_lift_m(w, close_lead_table=True) >= 0.005 and f(0.005, w, 1000.0) == 0.004
               for w in np.arange(3e-3, 20e-3, 2.5e-5))


def test_the_guard_remembers_a_clearance_as_computed_and_only_so_many():
    """The guard keeps each (local angles, lift, speed)'s clearance: a repeated event (every cycle at a steady
    speed) gets the very answer a fresh guard computes, a changed speed or lift is computed anew, and a ramp's
    new speed every cycle cannot grow the memory past its bound."""
    from engine.geometry import EngineGeometry
    from valve_actuator import guard as G

    geometry = EngineGeometry()
    g = G.ClearanceGuard(1, "intake", 0.0, geometry, voltage_V=1500.0)

    def event(cycle: int, lift_m: float) -> ValveEventCommand:
        return ValveEventCommand(cycle=cycle, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=350.0 + 720.0 * cycle,
                                 close_crank_deg=580.0 + 720.0 * cycle, lift_m=lift_m)

    for cycle, (lift_m, rpm) in enumerate([(10e-3, 1000.0), (10e-3, 1000.0), (5e-3, 1000.0), (10e-3, 1000.0), (10e-3, 2000.0)] * 2):
        fresh = G.ClearanceGuard(1, "intake", 0.0, geometry, voltage_V=1500.0)
        assert g(event(cycle, lift_m), rpm) == fresh(event(cycle, lift_m), rpm)  # refusals (10 mm at 1000 rpm) and passes alike
        assert g.clearance(350.0, 580.0, lift_m, rpm) == cap.min_valve_clearance(geometry.head_gap_m, geometry.intake_pocket_depth_m, 350.0,
                                                                                 580.0, lift_m, rpm, 1500.0, "open_loop")
    assert len(g._clearances) == 3
    for i in range(G.REMEMBERED + 10):  # a ramp: a new speed each cycle
        g.clearance(350.0, 580.0, 5e-3, 1000.0 + 0.5 * i)
    assert len(g._clearances) <= G.REMEMBERED
