"""The actuator core follows commanded crank-angle events (no network): timing, lift, safety, determinism.

Timing is read where the valve passes 1 mm. The core's own report is checked against an
independent reading of its emitted samples, so a wrong report cannot pass on its own say-so.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from camless.runtime.messages import ValveEventCommand
from valve_actuator import core as core_mod
from valve_actuator.control.rules import K_T_CLOSE
from valve_actuator.core import LEARN_GAIN, LIFT_BIN_M, MAX_LIFT_M, RPM_BIN, TIMING_TOLERANCE_DEG, ActuatorCore, LeadTable

STEP_S = 0.01


def _event(cycle: int, open_local: float = 350.0, close_local: float = 580.0, lift_m: float = 10e-3) -> ValveEventCommand:
    return ValveEventCommand(
        cycle=cycle, open_local_deg=open_local, close_local_deg=close_local, open_crank_deg=720.0 * cycle + open_local,
        close_crank_deg=720.0 * cycle + close_local, lift_m=lift_m,
    )


def _run(rpm: float | tuple[float, float], cycles: int, *, core: ActuatorCore | None = None, events=None, t_end_s=None):
    """Step a core over constant speed (or a linear ramp rpm0 -> rpm1 over the run) with one event per cycle."""
    core = core or ActuatorCore()
    rpm0, rpm1 = (rpm, rpm) if isinstance(rpm, (int, float)) else rpm
    mean = 0.5 * (rpm0 + rpm1)
    duration = t_end_s or cycles * 720.0 / (6.0 * mean) + 0.02
    slope = (rpm1 - rpm0) / duration

    def n(t):
        return rpm0 + slope * t

    def angle(t):
        return 6.0 * (rpm0 * t + 0.5 * slope * t * t)

    core.timeline.add(0.0, 0.0, [(0.0, rpm0), (duration + 1.0, n(duration + 1.0))])
    core.add_events(events if events is not None else [_event(k) for k in range(cycles)])
    outs = []
    t = 0.0
    while t < duration - 1e-12:
        core.timeline.add(t, angle(t), [(t, n(t)), (duration + 1.0, n(duration + 1.0))])
        outs.append(core.do_step(min(t + STEP_S, duration)))
        t += STEP_S
    cat = {f: np.concatenate([getattr(o, f) for o in outs]) for f in ("t_s", "crank_angle_deg", "lift_m", "voltage_V", "commanded_lift_m")}
    reports = [r for o in outs for r in o.reports]
    return core, cat, reports


def _crossings(crank: np.ndarray, lift: np.ndarray, level: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    above = lift >= level
    up = np.flatnonzero(~above[:-1] & above[1:])
    down = np.flatnonzero(above[:-1] & ~above[1:])

    def interp(i):
        return crank[i] + (level - lift[i]) * (crank[i + 1] - crank[i]) / (lift[i + 1] - lift[i])

    return np.array([interp(i) for i in up]), np.array([interp(i) for i in down])


@pytest.mark.parametrize("rpm", [1000.0, 2000.0])
def test_events_open_and_close_on_the_commanded_angles(rpm):
    core, tr, reports = _run(rpm, 4)
    assert [r.cycle for r in reports] == [0, 1, 2, 3]
    for r in reports:
        assert r.status == ["ok"], r
        assert abs(r.open_error_deg) <= TIMING_TOLERANCE_DEG
        assert abs(r.close_error_deg) <= TIMING_TOLERANCE_DEG
        assert r.peak_lift_m >= 0.95 * r.commanded_lift_m
        assert 0.0 < r.seating_velocity_m_s < 1.0  # the brake lands the valve softly (docs/model.md: ~0.4 m/s)
    # an independent reading of the emitted samples (a 0.1 ms grid: 0.6-1.2 deg per sample at
    # these speeds, so linear interpolation of the 1 mm crossing is good to a fraction of that)
    up, down = _crossings(tr["crank_angle_deg"], tr["lift_m"])
    assert up.size == down.size == 4
    opens = np.array([720.0 * k + 350.0 for k in range(4)])
    closes = np.array([720.0 * k + 580.0 for k in range(4)])
    assert np.abs(up - opens).max() < 0.5  # deg: the grid reading's own error is below ~0.3 deg
    assert np.abs(down - closes).max() < 0.5
    # the report agrees with the samples
    assert np.allclose([r.achieved_open_local_deg for r in reports], (up - 720.0 * np.arange(4)), atol=0.5)


def test_high_speed_keeps_timing_and_reports_the_lift_it_could_not_make():
    core, tr, reports = _run(3500.0, 4)
    assert len(reports) == 4
    for r in reports:
        assert abs(r.open_error_deg) <= TIMING_TOLERANCE_DEG
        assert "lift_short" in r.status  # 230 deg at 3500 rpm is 11 ms: too short to hold 10 mm and close
        assert 5e-3 < r.peak_lift_m < 0.95 * r.commanded_lift_m


def test_speed_ramp_follows_the_forecast():
    _, _, reports = _run((1000.0, 2500.0), 6)
    assert len(reports) == 6
    assert reports[-1].engine_speed_rpm > reports[0].engine_speed_rpm + 500.0
    assert max(abs(r.open_error_deg) for r in reports) <= TIMING_TOLERANCE_DEG
    assert max(abs(r.close_error_deg) for r in reports) <= 2.0 * TIMING_TOLERANCE_DEG  # a rare step of the close (docs/model.md)


def test_rest_stays_at_rest_without_commands():
    core = ActuatorCore()
    _, tr, reports = _run(1500.0, 0, core=core, events=[], t_end_s=0.1)
    assert reports == []
    assert np.all(tr["lift_m"] == 0.0)  # exactly: no input, the seated valve does not move
    assert np.all(tr["voltage_V"] == 0.0)
    assert np.all(tr["commanded_lift_m"] == 0.0)


def test_unsafe_and_late_commands_are_refused():
    core = ActuatorCore()
    core.timeline.add(0.0, 0.0, [(0.0, 1000.0)])
    accepted, rejected = core.add_events([_event(0, lift_m=MAX_LIFT_M * 1.5), _event(1, lift_m=0.5e-3), _event(2)])
    assert accepted == [2]
    assert len(rejected) == 2 and "outside what the actuator can make" in rejected[0]
    core.do_step(0.2)  # crank now at 1200 deg: cycle 1's opening (1070 deg) is past
    accepted, rejected = core.add_events([_event(1)])
    assert accepted == [] and "already past" in rejected[0]


def test_events_accepted_before_any_forecast_meet_the_guard_at_the_speed_of_the_first():
    """A command can come before the crank's first forecast (the scheduler's reply to the engine's first step racing
    that step): the core has no speed to check it at, and the closed loop's envelope depends on it. The closed loop's
    10 mm exhaust closing at 372 deg keeps 7.6 mm to the piston at 3000 rpm and 2.1 mm at 1000 (the limit is 2.5)."""
    from engine.geometry import EngineGeometry
    from valve_actuator.guard import ClearanceGuard

    def ev(cycle):
        return ValveEventCommand(cycle=cycle, open_local_deg=134.0, close_local_deg=372.0, open_crank_deg=720.0 * cycle + 134.0,
                                 close_crank_deg=720.0 * cycle + 372.0, lift_m=10e-3)

    guard = ClearanceGuard(1, "exhaust", 0.0, EngineGeometry(), voltage_V=1000.0, control="closed_loop")
    assert guard(ev(0), 1000.0) is not None and guard(ev(0), 3000.0) is None  # the premise
    for rpm, refused in ((3000.0, False), (1000.0, True)):
        core = ActuatorCore(guard=guard)
        accepted, rejected = core.add_events([ev(0), ev(1)])
        assert accepted == [0, 1] and rejected == []  # nothing to check them at yet
        core.timeline.add(0.0, 0.0, [(0.0, rpm)])
        got = core.guard_deferred()
        assert (len(got) == 2) is refused and all("checked at the first crank forecast" in r and "unsafe" in r for r in got)
        assert sorted(core.pending) == ([] if refused else [0, 1])
        assert core.late_refusals == got and core.guard_deferred() == []  # once
        accepted, rejected = core.add_events([ev(2)])  # with a forecast: checked on arrival, as before
        assert (accepted, len(rejected)) == (([], 1) if refused else ([2], 0))


def test_commanded_trace_marks_the_window():
    _, tr, _ = _run(1000.0, 1)
    inside = tr["commanded_lift_m"] > 0.0
    a = tr["crank_angle_deg"][inside]
    assert a.min() == pytest.approx(350.0, abs=0.7)  # deg: one 0.1 ms sample is 0.6 deg at 1000 rpm
    assert a.max() == pytest.approx(580.0, abs=0.7)
    assert np.all(tr["commanded_lift_m"][inside] == 10e-3)


def test_two_cores_fed_the_same_give_identical_samples():
    _, a, ra = _run(2500.0, 2)
    _, b, rb = _run(2500.0, 2)
    for k in a:
        assert np.array_equal(a[k], b[k])  # bit for bit: the lockstep determinism rests on this
    assert [r.model_dump() for r in ra] == [r.model_dump() for r in rb]


def test_an_event_whose_window_passed_while_busy_is_skipped_not_run():
    # a second event inside the first one's window: it cannot run at all
    events = [_event(0), ValveEventCommand(cycle=1, open_local_deg=400.0, close_local_deg=500.0, open_crank_deg=400.0,
                                           close_crank_deg=500.0, lift_m=5e-3)]
    _, _, reports = _run(1000.0, 1, events=events, t_end_s=0.2)
    assert [r.cycle for r in reports] == [0, 1]
    assert reports[0].status == ["ok"]
    assert reports[1].status == ["skipped"] and reports[1].achieved_open_local_deg is None


@pytest.mark.parametrize("timing", ["trials", "learned"])
def test_an_event_right_after_a_seat_opens_on_its_angle(timing):
    # the second event opens 20 deg (3.3 ms) after the first passes 1 mm going down, inside the same
    # communication step: the valve has seated by then, and the next event starts at the seat
    # instead of waiting for the step to end
    events = [_event(0), ValveEventCommand(cycle=1, open_local_deg=0.0, close_local_deg=100.0, open_crank_deg=600.0,
                                           close_crank_deg=700.0, lift_m=5e-3)]
    core, cat, reports = _run(1000.0, 1, events=events, t_end_s=0.2, core=ActuatorCore(timing=timing))
    assert [r.cycle for r in reports] == [0, 1]
    assert "late_open" not in reports[1].status, reports[1]
    if timing == "trials":  # learned leads meet a new lift with a guess: its close may miss (docs/model.md)
        assert reports[1].status == ["ok"], reports[1]
    up, _ = _crossings(cat["crank_angle_deg"], cat["lift_m"])
    # read from the emitted samples (1e-4 s grid: 0.6 deg at 1000 rpm, so 0.7 deg covers the sampling)
    assert abs(up[1] - 600.0) < TIMING_TOLERANCE_DEG + 0.7


def test_an_event_that_can_only_start_late_is_run_and_reported_late():
    # the second event opens 6 deg (1 ms) after the first passes 1 mm going down: the first is
    # still seating then (about 2 ms from 1 mm to the seat), so the second opens late, and says so
    events = [_event(0), ValveEventCommand(cycle=1, open_local_deg=0.0, close_local_deg=100.0, open_crank_deg=586.0,
                                           close_crank_deg=700.0, lift_m=5e-3)]
    _, _, reports = _run(1000.0, 1, events=events, t_end_s=0.2)
    assert [r.cycle for r in reports] == [0, 1]
    assert "late_open" in reports[1].status and reports[1].open_error_deg > TIMING_TOLERANCE_DEG
    assert not math.isnan(reports[1].peak_lift_m)


# --- learned timing: feed-forward leads corrected from the valve's own crossings, the plant run once per event


def test_lead_table_seeds_learns_and_scales_from_the_nearest_point():
    table = LeadTable(lambda lift_m, rpm: 1e-3 * lift_m / 10e-3)  # seed: 1 ms at 10 mm, proportional
    assert table.get(10e-3, 1000.0) == pytest.approx(1e-3)
    assert not table.has(10e-3, 1000.0)
    table.learn(10e-3, 1000.0, 2e-3)  # the first measurement is taken whole
    assert table.has(10e-3, 1000.0) and table.get(10e-3, 1000.0) == 2e-3
    table.learn(10e-3, 1000.0, 4e-3)  # then moved by the gain
    assert table.get(10e-3, 1000.0) == pytest.approx(2e-3 + LEARN_GAIN * 2e-3)
    # a point never measured: the seed scaled by how far off it was at the nearest measured point
    assert table.get(5e-3, 1000.0) == pytest.approx(0.5e-3 * table.get(10e-3, 1000.0) / 1e-3)
    # within one bin it is the same point
    assert table.get(10e-3 + 0.4 * LIFT_BIN_M, 1000.0 + 0.4 * RPM_BIN) == table.get(10e-3, 1000.0)


# The closed loop's close miss (crossing late, us) against the close lead (ms) it was commanded with: 4 mm, the shipped
# intake event at 6000 rpm, one lead held for 12 cycles and the miss of the last nine averaged
# (ActuatorCore(timing="learned", control="closed_loop") with the lead fixed). It rises and falls with where the
# hold's ringing is at the command: not monotone, slopes from -5 to +1, one root near 3.09 ms.
_MISS_LEAD_MS = (2.6, 2.7, 2.8, 2.9, 2.95, 3.0, 3.05, 3.07, 3.08, 3.084, 3.088, 3.092, 3.096, 3.1, 3.15, 3.2, 3.3, 3.4)
_MISS_US = (90, 174, 285, 329, 284, 209, 92, 47, 24.5, 22.9, 3.4, -8.3, -21, -29, -137, -220, -388, -655)


def _search_close_lead(n: int, shift_from: int | None = None, shift_us: float = 0.0) -> np.ndarray:
    """The misses (us) of n events whose close lead LeadTable(secant=True) learns on the curve above, from the close
    lead table's mean at 4 mm (2.631 ms), with +-4 us of deterministic scatter (what one lead gave from event to event)
    and the curve moved by shift_us from event shift_from on (a new operating point inside the same bin)."""
    table = LeadTable(lambda lift_m, rpm: 2.631e-3, secant=True)
    misses = []
    for i in range(n):
        used = table.get(4e-3, 6000.0)
        miss = np.interp(used * 1e3, _MISS_LEAD_MS, _MISS_US) + 4.0 * math.sin(2.3 * i)
        miss += shift_us if shift_from is not None and i >= shift_from else 0.0
        misses.append(miss)
        table.learn(4e-3, 6000.0, used + 1e-6 * miss, used_s=used)
    return np.array(misses)


def test_the_close_lead_search_settles_on_a_miss_that_is_not_monotone_and_follows_it_when_it_moves():
    misses = _search_close_lead(40)
    # it crosses the hump (the miss grows as the lead does up to 2.9 ms; the first event is a step only, no point of
    # the bracket, since in the engine it starts from another point's end state) and brackets the root by the fifth
    # event; from the seventh it stays within 12 us (0.43 deg at 6000 rpm): the +-4 us scatter, which a step with
    # a slope from two scattered events can triple. The secant it replaced (slope bounded to -0.8, none kept
    # between small steps) swung by up to 43 us here
    assert np.abs(misses[6:]).max() < 12.0, misses
    for shift in (150.0, -150.0):  # the curve moves by 150 us (its root by about 50 us of lead): the bracket goes, the search goes on
        moved = _search_close_lead(40, shift_from=20, shift_us=shift)
        # the old bracket holds the lead until CL_BRACKET_STALE events have missed on one side, then up to three steps
        assert np.abs(moved[26:]).max() < 12.0, moved


def test_learned_timing_runs_the_plant_once_per_event_and_meets_the_angles_after_three_cycles_at_1000_rpm():
    core = ActuatorCore(timing="learned")
    cycles = 8
    core, cat, reports = _run(1000.0, cycles, core=core)
    assert [r.cycle for r in reports] == list(range(cycles))
    assert core.trials == cycles  # one run of the plant over each event: no re-runs
    up, down = _crossings(cat["crank_angle_deg"], cat["lift_m"])
    assert up.size == down.size == cycles
    commanded_up = np.array([720.0 * k + 350.0 for k in range(cycles)])
    commanded_down = commanded_up + 230.0
    # the aim after at most 3 cycles at an operating point: 0.5 deg open, 1.0 deg close.
    # Read from the emitted samples on the 1e-4 s grid (0.6 deg per sample at 1000 rpm; the linear
    # interpolation between samples errs by far less), and from the core's own reports
    assert np.abs(up[3:] - commanded_up[3:]).max() < 0.5 + 0.1
    assert np.abs(down[3:] - commanded_down[3:]).max() < 1.0 + 0.1
    assert max(abs(r.open_error_deg) for r in reports[3:]) < 0.5
    assert max(abs(r.close_error_deg) for r in reports[3:]) < 1.0


@pytest.mark.parametrize("rpm", [3000.0, 6000.0])
def test_the_closed_loops_learned_close_stays_on_its_angle_at_a_steady_speed(rpm: float):
    """The shipped intake event at full load (7.0 mm at 3000 rpm, 4 mm at 6000), one per cycle, fed a communication
    step ahead as benchmarks/timing_modes.py does. After at most three cycles at the operating point (the issue's
    aim) every close within 1.0 deg and every opening within 0.5 deg, the plant run once per event. Measured: closes
    within 0.31 and 0.59 deg from the fourth event (the first 0.00 and 0.11 deg: the seed at the event's hold,
    valve_actuator.close_seed); with the table's mean as the seed 0.35 and 8.55 deg (from the tenth 0.35 and 0.31),
    and with the secant before that 0.44 and 8.55 (from the tenth 0.44 and 1.27)."""
    from scheduler.timing_map import default_maps

    from valve_actuator.alone import ConstantSpeed, map_event

    m = default_maps().intake.at(rpm, 1.0)
    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    step, n = 0.02, 40
    feed = ConstantSpeed(core, rpm, lambda cycle: map_event(cycle, m.open_deg, m.close_deg, m.lift_m), step_s=step, cycles=n)
    # two steps more: the last event seated
    reports = [r for k in range(math.ceil(n * 120.0 / rpm / step) + 2) for r in feed.step(k).reports]
    assert [r.cycle for r in reports] == list(range(n))
    assert core.trials == n
    assert max(abs(r.close_error_deg) for r in reports[3:]) < 1.0, [round(r.close_error_deg, 2) for r in reports]
    assert max(abs(r.open_error_deg) for r in reports[3:]) < 0.5


def _closed_loop_preset_maps():
    import tomllib
    from pathlib import Path

    from scheduler.strategy import Strategy

    scen = Path(__file__).resolve().parents[3] / "scenarios"
    name = tomllib.loads((scen / "closed-loop.toml").read_text())["strategy"]
    return Strategy(**tomllib.loads((scen / "strategies" / f"{name}.toml").read_text())).maps()


@pytest.mark.parametrize("valve", ["intake", "exhaust"])
def test_the_closed_loops_close_follows_a_latch_that_comes_early(monkeypatch, valve: str):
    """The closed-loop preset at 6000 rpm and full load (7 mm), 60 cycles: on a few events the latch comes 20 us early
    and the close then takes 90 us longer at the same command (docs/model.md 23). With the close command moved for the
    latch (the point's fitted dependence of the crossing on it, over the command's own with the hold), the closes off
    1 deg from the fourth event are fewer than half of those without: measured 9 against 22 (intake) and 12 against
    44 (exhaust). The plant still runs once per event."""
    from valve_actuator.alone import ConstantSpeed, map_event

    rpm, n = 6000.0, 60
    m = getattr(_closed_loop_preset_maps(), valve).at(rpm, 1.0)

    def off(fit_min: int) -> int:
        monkeypatch.setattr(core_mod, "LATCH_FIT_MIN", fit_min)
        core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
        feed = ConstantSpeed(core, rpm, lambda cycle: map_event(cycle, m.open_deg, m.close_deg, m.lift_m), step_s=0.02, cycles=n)
        reports = [r for k in range(math.ceil(n * 120.0 / rpm / 0.02) + 2) for r in feed.step(k).reports]
        assert [r.cycle for r in reports] == list(range(n)) and core.trials == n
        return sum(1 for r in reports[3:] if abs(r.close_error_deg) > 1.0)

    without, with_fit = off(10**9), off(8)
    assert with_fit < 0.5 * without, (with_fit, without)


@pytest.mark.parametrize("hold_scale_s, within", [(core_mod.CL_SEED_ERROR_HOLD_S, True), (1e9, False)])
def test_the_closed_loops_learned_close_follows_a_speed_ramp(monkeypatch, hold_scale_s: float, within: bool):
    """closed-loop.toml's ramp (1000 rpm/s from 0.5 s) with its 9 mm intake, whose hold rings 1.3 mm peak to peak: every
    event is a new operating point, seeded at its hold from the table plus the error the last point learned. That error
    is one event's at a hold 1-2 ms away, where the ringing has another phase: taken whole (a scale of 1e9 s) it made two
    closes off by 1.08 and 1.76 deg from the fourth event; shrunk with the change of the hold, every close is within
    1 deg (measured: the worst 0.85 deg, the margin this claims). The plant runs once per event either way."""
    from valve_actuator.alone import map_event

    monkeypatch.setattr(core_mod, "CL_SEED_ERROR_HOLD_S", hold_scale_s)

    def rpm_at(t: float) -> float:
        return 1000.0 + 1000.0 * min(max(t - 0.5, 0.0), 2.0)

    def angle_at(t: float) -> float:  # the integral of rpm_at, deg
        r = min(max(t - 0.5, 0.0), 2.0)
        return 6000.0 * t + 3000.0 * r * r

    core = ActuatorCore(sample_s=1e-4, control="closed_loop", timing="learned")
    step, cycle, reports = 0.02, 0, []
    for k in range(80):  # 1.6 s: to 2100 rpm
        t = k * step
        core.timeline.add(t, angle_at(t), [(t, rpm_at(t)), (t + 3 * step, rpm_at(t + 3 * step))])
        events = []
        while 720.0 * cycle <= angle_at(t + 2 * step):
            events.append(map_event(cycle, 351.7, 505.0, 9e-3))
            cycle += 1
        core.add_events(events)
        reports += core.do_step((k + 1) * step).reports
    assert len(reports) == 18 and core.trials == 18 and reports[-1].engine_speed_rpm > 2000.0
    worst = max(abs(r.close_error_deg) for r in reports[3:])
    assert (worst <= core_mod.TIMING_TOLERANCE_DEG) == within, worst


def test_an_events_latch_is_taken_once_however_short_the_steps():
    """With 1 ms steps the close command of an event falls many steps after its latch, and the core comes back to the
    event at every step: its latch goes into the point's record once (it went in 9 times for 5 events)."""
    from valve_actuator.alone import ConstantSpeed, map_event

    rpm, n, step = 6000.0, 6, 0.001
    m = _closed_loop_preset_maps().intake.at(rpm, 1.0)
    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    feed = ConstantSpeed(core, rpm, lambda cycle: map_event(cycle, m.open_deg, m.close_deg, m.lift_m), step_s=step, cycles=n)
    reports = [r for k in range(math.ceil(n * 120.0 / rpm / step) + 2) for r in feed.step(k).reports]
    assert n - 1 <= len(reports) <= n and n < core_mod.LATCH_MEMORY  # a repeat would show within the record's length
    assert [len(seen) for seen in core._latches.values()] == [len(reports)]


def test_the_latch_shift_cancels_the_fitted_dependence_and_keeps_out_of_what_it_cannot_judge():
    """The shift for an event whose latch is ``off`` its point's usual one (the median of the latest): -k off / (1 + f'),
    k the point's fitted slope of the miss (without the shift's own effect) in the latch, f' the hold table's. None
    before enough events, without the table's slope, for a latch far off (beyond the linear fit) or where the fit's
    latches hardly differ (its slope would be noise); latches in two groups are judged about their median (intake,
    5000 rpm, load 0.4: two groups 22 us apart); bounded to LATCH_SHIFT_MAX_S."""
    from types import SimpleNamespace

    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    rpm, lift, f_hold = 6000.0, 7e-3, 4.0

    def event(latch_s: float, table_slope: float = -f_hold):
        a = core_mod._Active(cmd=None, t_command_s=1.0, lift_m=lift)
        core.ctl = SimpleNamespace(t_target_s=1.0 + latch_s)
        return a, core._latch_shift(a, rpm, table_slope)

    usual, k = 2.928e-3, -4.8
    offs_us = [0, 1, -20, -1, 0, -18, 1, 0, -1, 2][:core_mod.LATCH_FIT_MIN]  # the fit's events: a few latches early
    for o in offs_us:  # ... and the misses k times how far off
        a, shift = event(usual + o * 1e-6)
        assert shift == 0.0 and not math.isnan(a.latch_off_s)  # judged, but too few events to shift on
        a.t_down_s, a.target_down_s, a.late_close = 5.0 + k * a.latch_off_s, 5.0, False
        core._fit_latch(a, rpm)
    a, shift = event(usual - 20e-6)
    assert shift == pytest.approx(-k * a.latch_off_s / (1.0 + f_hold), rel=1e-6) and shift < 0.0
    a.latch_shift_s = shift  # as the core commands it
    a.t_down_s, a.target_down_s, a.late_close = 5.0 + k * a.latch_off_s + (1.0 + f_hold) * shift, 5.0, False
    core._fit_latch(a, rpm)  # the fit gets the miss without the shift's effect: k stays what it is
    fit = core._latch_fits[LeadTable.key(lift, rpm)]
    assert fit[-1][1] == pytest.approx(k * a.latch_off_s, rel=1e-9)  # rel: 5.0 + a few us in floats
    assert event(usual - 20e-6, table_slope=math.nan)[1] == 0.0  # no hold table here
    assert event(usual - 20e-6, table_slope=0.5)[1] == 0.0
    assert event(usual - 60e-6)[1] == 0.0  # beyond LATCH_SHIFT_MAX_S: not the jitter the fit is of
    for o_us in (-24, -22, -20, -18, -16, 0, 1, -1):  # now in two groups 20 us apart, the earlier one 8 us wide
        event(usual + o_us * 1e-6)
    a, shift = event(usual + 2e-6)  # the median of the last nine is the earlier group's widest, -16 us
    assert a.latch_off_s == pytest.approx(18e-6, rel=1e-6)
    assert shift == pytest.approx(-k * a.latch_off_s / (1.0 + f_hold), rel=1e-6) and shift > 0.0

    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")  # a point whose latches hardly differ
    for j in range(core_mod.LATCH_FIT_MIN + 1):
        a, shift = event(usual + (0.3e-6 if j % 2 else -0.3e-6))  # 0.3 us rms, under LATCH_FIT_MIN_SPREAD_S
        assert shift == 0.0
        a.t_down_s, a.target_down_s, a.late_close = 5.0 + k * a.latch_off_s, 5.0, False
        core._fit_latch(a, rpm)


def test_the_closed_loops_learned_close_turns_round_where_the_miss_grows_with_the_lead():
    """The shipped exhaust event at load 0.7 and 5000 rpm (4.75 mm), 20 cycles: its valve starts near a root of the
    miss that only touches zero, where the miss grows with the lead (measured slope 1.3-1.7). With the slope bounded
    to 0.5 the search stepped away from the root every event (the lead 3211 -> 2258 us, misses to 13.5 deg, until it
    found another root at event 18); taken as it is (within 1.5-3), on its angles from the fourth event. The last
    point of benchmarks/timing_modes.py --map-grid that missed (48 of 48 now)."""
    from scheduler.timing_map import default_maps

    from valve_actuator.alone import ConstantSpeed, map_event

    rpm, n = 5000.0, 20
    m = default_maps().exhaust.at(rpm, 0.7)
    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    feed = ConstantSpeed(core, rpm, lambda cycle: map_event(cycle, m.open_deg, m.close_deg, m.lift_m), step_s=0.02, cycles=n)
    reports = [r for k in range(math.ceil(n * 120.0 / rpm / 0.02) + 2) for r in feed.step(k).reports]
    assert [r.cycle for r in reports] == list(range(n)) and core.trials == n
    assert max(abs(r.close_error_deg) for r in reports[3:]) < 1.0, [round(r.close_error_deg, 2) for r in reports]
    assert max(abs(r.open_error_deg) for r in reports[3:]) < 0.5


@pytest.mark.parametrize("rpm", [1000.0, 3000.0, 6000.0])
def test_the_closed_loops_learned_close_relearns_a_strategy_change_within_three_cycles(rpm: float):
    """benchmarks/timing_modes.py --change: the shipped intake event at full load, then from cycle 8 on closing 20 deg
    later with 1.5 mm less lift (a new operating point: at 6000 rpm 4 -> 2.5 mm). At most three events after the
    change are off 0.5 deg open / 1.0 deg close, none after. At 6000 rpm the valve runs on a steep root of the hold
    table, which the seed passes over for a point it has not seen: the new point seeds on its neighbour's branch
    (the error is learned against the root nearest the lead the neighbour found). Measured: 0 / 0 / 1 events off
    (the one at 6000 rpm 8.8 deg); before, 0 / 0 / 86 (events 1.1-39 deg off, the new point seeded on a gentle root
    1.3 ms from the valve's)."""
    from scheduler.timing_map import default_maps

    from valve_actuator.alone import ConstantSpeed, map_event

    m = default_maps().intake.at(rpm, 1.0)
    change_at, n = 8, 40

    def event(cycle):
        after = cycle >= change_at
        return map_event(cycle, m.open_deg, m.close_deg + (20.0 if after else 0.0), m.lift_m - (1.5e-3 if after else 0.0))

    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    step = 0.02
    feed = ConstantSpeed(core, rpm, event, step_s=step, cycles=n)
    reports = [r for k in range(math.ceil(n * 120.0 / rpm / step) + 2) for r in feed.step(k).reports]
    assert [r.cycle for r in reports] == list(range(n)) and core.trials == n
    after = reports[change_at:]
    off = [i for i, r in enumerate(after) if abs(r.open_error_deg) > 0.5 or abs(r.close_error_deg) > 1.0]
    assert not off or max(off) < 3, [round(r.close_error_deg, 2) for r in after]


def test_learned_timing_is_deterministic():
    a = _run(1000.0, 3, core=ActuatorCore(timing="learned"))[1]
    b = _run(1000.0, 3, core=ActuatorCore(timing="learned"))[1]
    assert np.array_equal(a["lift_m"], b["lift_m"])


def test_a_cores_memory_does_not_grow_with_the_run():
    """A core lives as long as the run (hours in real time): what it holds must not grow event by event.

    Each 3000 rpm cycle locates some 120 events in the solver (pawl reversals, seat impacts, stick exits);
    kept as records they were about 300 kB per second of engine time."""
    import gc
    import tracemalloc

    core = ActuatorCore(timing="learned")
    rpm, n_cycles = 3000.0, 225  # 4.5 s of engine time
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    core.add_events([_event(k, lift_m=7e-3) for k in range(n_cycles)])

    def run(t0, t1):
        t = t0
        while t < t1 - 1e-12:
            core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
            core.do_step(t + STEP_S)
            t += STEP_S

    # first what is meant to fill once: the lead tables' points, the table of linear parts (its slider bins
    # and modes: 188 entries at 3000 rpm, complete after about 1.5 s, measured) and the crank timeline's
    # forecasts (it keeps the last 2 s); traced from the start, so that what replaces an object is not
    # counted as new while the object it replaced was never counted
    tracemalloc.start()
    try:
        run(0.0, 2.8)
        grown = []
        for t0 in (2.8, 3.6):  # twice 20 more events, each from the same phase of the cycle
            gc.collect()  # what is garbage is not held
            before = tracemalloc.get_traced_memory()[0]
            run(t0, t0 + 0.8)
            gc.collect()
            grown.append(tracemalloc.get_traced_memory()[0] - before)
    finally:
        tracemalloc.stop()
    # the smaller of the two: something done once (a kernel compiled on first use, a buffer grown) is not
    # growth; what grows with the events grows in both
    grown = min(grown)
    # measured: 2-3 kB either way (the samples of the run in flight, which depend on where the windows
    # end; over 5 s to 40 s the same); the located events' records, when they were kept, ~245 kB
    assert grown < 30_000, f"the core grew {grown} bytes over 20 events"


def test_an_unknown_timing_is_refused():
    with pytest.raises(ValueError, match="unknown timing"):
        ActuatorCore(timing="oracle")


# --- the closed-loop controller in the core (docs/model.md sections 22-23)

@pytest.mark.parametrize("timing, rpm, seat_limit_m_s", [
    ("trials", 1000.0, 0.05), ("trials", 3000.0, 0.3), ("learned", 1000.0, 0.05), ("learned", 3000.0, 0.3),
])
def test_the_closed_loop_lands_softly_and_keeps_the_angles(timing, rpm, seat_limit_m_s):
    """Landing at most 0.05 m/s at idle (the issue's target), 0.3 m/s at speed (its rated-speed target, here
    at 3000 rpm); the angles as the timing keeps them: the trials on every event, learned from the fourth."""
    cycles = 6
    core, cat, reports = _run(rpm, cycles, core=ActuatorCore(timing=timing, control="closed_loop"))
    assert [r.cycle for r in reports] == list(range(cycles))
    ok = reports if timing == "trials" else reports[3:]  # learned: after at most three cycles at the operating point
    assert all(r.status == ["ok"] for r in ok), [r.status for r in reports]
    assert max(abs(r.open_error_deg) for r in ok) < 0.5
    assert max(abs(r.close_error_deg) for r in ok) < 1.0
    assert all(r.seating_velocity_m_s is not None and 0.0 < r.seating_velocity_m_s <= seat_limit_m_s for r in reports), \
        [r.seating_velocity_m_s for r in reports]
    if timing == "learned":
        assert core.trials == cycles  # the plant runs once per event


def test_the_closed_loop_closes_faster_and_spends_less_than_the_open_loop():
    # the same command at 1000 rpm: the close (command to 1 mm down) and the drive's energy per event
    runs = {c: _run(1000.0, 3, core=ActuatorCore(control=c))[2] for c in ("open_loop", "closed_loop")}
    ol, cl = (runs[c][-1] for c in ("open_loop", "closed_loop"))
    assert cl.electrical_energy_J < 0.5 * ol.electrical_energy_J  # 68 against 183 J measured: the close at 0 V
    assert cl.seating_velocity_m_s < 0.25 * ol.seating_velocity_m_s  # 0.03 against 0.4 m/s
    assert abs(cl.close_error_deg) < 1.0 and abs(ol.close_error_deg) < 1.0


@pytest.mark.parametrize(("control", "timing"), [("closed_loop", "learned"), ("open_loop", "trials"), ("open_loop", "learned")])
def test_a_core_does_not_depend_on_what_its_table_of_linear_parts_holds(control: str, timing: str):
    """Every controller keeps the step ramp across the compiled loop's returns to Python (ctrl[K_RAMP]), so a
    return for a missing linear part changes nothing: a run in process gives what a process of its own gives,
    and a replay what the run gave, whatever the process computed before. The closed-loop cores of a process
    even share one table (core._compiled_table). One core starts from an empty table (it stops for every
    entry), the next from the full one; samples and reports bit for bit the same."""
    from valve_actuator.solvers.fast.event_loop import CompiledCache

    first = ActuatorCore(timing=timing, control=control)
    first.sim.compiled_cache = CompiledCache(first.sim.c)
    _, a, ra = _run(3000.0, 3, core=first)
    filled = first.sim.compiled_cache
    assert filled.count > 20  # it did stop for its entries (a hundred or so: modes, slider bins, brake levels)
    second = ActuatorCore(timing=timing, control=control)
    if control == "closed_loop":
        assert second.sim.compiled_cache is ActuatorCore(control="closed_loop").sim.compiled_cache  # the process's shared one
    second.sim.compiled_cache = filled  # ... here the first's, full: the second stops for none of them
    _, b, rb = _run(3000.0, 3, core=second)
    assert filled.count == first.sim.compiled_cache.count
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert [r.model_dump() for r in ra] == [r.model_dump() for r in rb]


def test_an_unknown_control_is_refused():
    with pytest.raises(ValueError, match="unknown control"):
        ActuatorCore(control="bang_bang")


# --- property: whatever timing the scheduler's validation accepts is executed on its angles


# The exhaust the drawn intake timings are checked with: constant, so the validation checks the intake at the drawn
# speed (and 1000 rpm) only, not at every node of the shipped maps up to 6000 rpm (where a constant intake of more than
# ~3.5 mm does not fit), and early enough near TDC for the closed loop's clash check, which the shipped exhaust fails
# (docs/model.md 23): with the shipped exhaust no closed-loop timing was ever accepted, and of 300 open-loop ones none.
# With this one 45 (open loop) and 65 (closed loop) of 300 random draws are accepted.
PROPERTY_EXHAUST = {"open_deg": 140.0, "close_deg": 364.0, "lift_m": 3e-3}


def _accepted_timing_run(rpm: float, open_deg: float, duration_deg: float, lift_m: float, step_s: float, control: str = "open_loop"):
    """None if the scheduler's validation refuses the constant intake timing, else the core's four reports.
    ``control = "scheduled"``: the closed loop with its opening schedule, the lift stepped as the scheduler steps it."""
    from engine.geometry import EngineGeometry
    from scheduler.strategy import validate_strategy
    from valve_actuator import capability as cap
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    scheduled = control == "scheduled"
    control = "closed_loop" if scheduled else control
    close_deg = (open_deg + duration_deg) % 720.0
    strategy, _ = validate_strategy({"name": "p", "intake": {"open_deg": open_deg, "close_deg": close_deg, "lift_m": lift_m},
                                     "exhaust": PROPERTY_EXHAUST}, cylinders=4, geometry=EngineGeometry(), current_rpm=rpm,
                                    voltage_V=1000.0, control=control)
    if strategy is None:
        return None
    if scheduled:  # scheduler.core's _stepped: the largest row that fits the window, else the command as it is
        lift_m = cap.scheduled_lift_m(lift_m, cap.window_s(open_deg, close_deg, rpm), 1000.0)
    core = ActuatorCore(control=control, closed_loop=ClosedLoop(opening_schedule=OPENING_SCHEDULE) if scheduled else None)
    dps = 6.0 * rpm
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    _, refused = core.add_events([
        ValveEventCommand(cycle=k, open_local_deg=open_deg, close_local_deg=close_deg, open_crank_deg=720.0 * (k + 1) + open_deg,
                          close_crank_deg=720.0 * (k + 1) + open_deg + duration_deg, lift_m=lift_m)
        for k in range(4)
    ])
    assert not refused, refused  # the actuator refuses nothing the scheduler accepted
    reports, t = [], 0.0
    while t < 6 * 720.0 / dps:
        core.timeline.add(t, dps * t, [(t, rpm)])
        reports += core.do_step(t + step_s).reports
        t += step_s
    return reports


from hypothesis import assume, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# the drawn timings (benchmarks/accepted_timings.py draws the same ranges): any speed, opening anywhere in the cycle,
# 90-400 deg, any lift the actuator may be asked for, and the communication steps a scenario allows
TIMING_DRAWS = dict(
    rpm=st.floats(800.0, 6000.0),
    open_deg=st.floats(0.0, 719.9),
    duration_deg=st.floats(90.0, 400.0),
    lift_m=st.floats(1.5e-3, 12e-3),
    step_s=st.sampled_from([0.002, 0.005, 0.01, 0.02, 0.05]),
)


@settings(max_examples=int(os.environ.get("CAMLESS_PROPERTY_EXAMPLES", "60")), deadline=None)  # an accepted example: four events on the core, ~0.1-0.3 s
@given(**TIMING_DRAWS)
# found by this test: a 1.5 mm lift rang through the hold down to 1 mm above 2500 rpm (now refused,
# capability.MIN_LIFT_M), and a close at a step of crossing(t_command) missed by 1.05 deg (now searched again)
@example(rpm=4426.0, open_deg=0.0, duration_deg=90.0, lift_m=2.5e-3, step_s=0.02)
@example(rpm=6000.0, open_deg=0.0, duration_deg=179.7, lift_m=2.67e-3, step_s=0.01)
# the same one step later (360 deg is 10 ms at 6000 rpm), so each event keeps its place in its step:
# an opening at firing TDC (0) is refused now, and the one above exercises nothing more
@example(rpm=6000.0, open_deg=360.0, duration_deg=179.7, lift_m=2.67e-3, step_s=0.01)
@example(rpm=3000.0, open_deg=350.0, duration_deg=230.0, lift_m=7.5e-3, step_s=0.05)
# found by this test (2026-12-25): the fourth close sat at a step of crossing(t_command) (+310 us across 7 us of
# command), and its retry at the lower close drive spent its trials walking from 0.9 ms off at the last event's
# steep slope: 2.34 deg early. The retry's first steps are at slope 1 now
@example(rpm=4077.0, open_deg=244.0, duration_deg=275.0, lift_m=0.006736198929571597, step_s=0.002)
def test_every_accepted_timing_is_executed_on_its_angles(rpm, open_deg, duration_deg, lift_m, step_s):
    """The open loop (the default actuator; `benchmarks/accepted_timings.py --control open_loop --n 100`: 100 accepted
    of 716 drawn, none off its angles). The closed loop: below."""
    _check_on_angles(_accepted_timing_run(rpm, open_deg, duration_deg, lift_m, step_s, "open_loop"))


# The same property with the closed loop and with its opening schedule. Derandomized: the same draws on every run
# (a CI run must not turn on a new draw), so this is a fixed sample; `benchmarks/accepted_timings.py` draws afresh
# (0 of 150 off with seeds 7 and 11; with the schedule 1 of 80, the 2.5 mm row below, docs/model.md section 23).
@settings(max_examples=int(os.environ.get("CAMLESS_PROPERTY_EXAMPLES_CL", "25")), deadline=None, derandomize=True)
@given(**TIMING_DRAWS, control=st.sampled_from(["closed_loop", "scheduled"]))
def test_every_accepted_timing_is_executed_on_its_angles_by_the_closed_loop(rpm, open_deg, duration_deg, lift_m, step_s, control):
    reports = _accepted_timing_run(rpm, open_deg, duration_deg, lift_m, step_s, control)
    assume(reports is not None)  # the examples counted are accepted timings (about one draw in five is)
    _check_on_angles(reports)


def _check_on_angles(reports) -> None:
    if reports is None:
        return  # refused up front, with its reasons (tests/unit/scheduler/test_strategy.py)
    assert [r.cycle for r in reports] == [0, 1, 2, 3]
    for r in reports:
        # the tolerance: 0.5 deg open, 1.0 deg close, and the lift that fits
        assert r.status == ["ok"], r
        assert abs(r.open_error_deg) <= 0.5 and abs(r.close_error_deg) <= 1.0, r


@pytest.mark.parametrize("rpm, open_deg, duration_deg, lift_m, step_s, control", [
    (4500.0, 350.0, 230.0, 10e-3, 0.02, "closed_loop"),  # the 10 mm in a 230 deg event at 4500 rpm
    (3000.0, 350.0, 230.0, 10e-3, 0.02, "closed_loop"),
    (4400.0, 350.0, 230.0, 10e-3, 0.02, "scheduled"),  # the opening schedule's 10 mm row near its last speed (4465 rpm)
    (4300.0, 340.0, 230.0, 8e-3, 0.01, "scheduled"),
    (2000.0, 350.0, 200.0, 5e-3, 0.005, "scheduled"),
    # found by benchmarks/accepted_timings.py while the pawls stayed on the wheel in the descent: the close's crossing
    # had jumps of +-0.4-0.5 ms as a function of the close command (some crossings no command reached), and these
    # missed (docs/model.md section 23). With the pawls released (A59) it is continuous, and they hold
    (5599.0, 263.4, 321.6, 8.80e-3, 0.005, "closed_loop"),  # was 6.1-12.6 deg late on all four events
    (2469.0, 364.4, 152.6, 3.73e-3, 0.002, "closed_loop"),  # was 1.2-2.0 deg early on all four
    (2886.0, 1.0, 157.0, 11.71875e-3, 0.005, "closed_loop"),  # at the holdable limit: was 2.5 deg late
    (5186.0, 375.5, 161.4, 3.34e-3, 0.05, "scheduled"),  # was 2.5-6.3 deg early on all four
])
def test_the_closed_loop_executes_these_accepted_timings_on_their_angles(rpm, open_deg, duration_deg, lift_m, step_s, control):
    reports = _accepted_timing_run(rpm, open_deg, duration_deg, lift_m, step_s, control)
    assert reports is not None  # accepted (with PROPERTY_EXHAUST; the shipped exhaust fails the closed loop's clash check)
    _check_on_angles(reports)


@pytest.mark.xfail(strict=True, reason="the opening schedule's 2.5 mm row at 1000 V is tuned from rest only: at 5768 rpm "
                   "its reduced strokes stall and restart with the state, one event 2.25 mm (lift_short), another +6.3 %; "
                   "no setting of a 1405-setting search met this case and 11 others (docs/model.md 22.4)")
def test_the_opening_schedule_executes_this_accepted_timing_on_its_2_5_mm_row():
    # found by benchmarks/accepted_timings.py --control scheduled --n 80 (seed 7): 2.71 mm stepped to the 2.5 mm row
    _check_on_angles(_accepted_timing_run(5768.0, 433.6, 237.0, 2.71e-3, 0.02, "scheduled"))


@pytest.mark.parametrize("control, scheduled", [("open_loop", False), ("closed_loop", True)])
def test_the_hold_ripple_is_the_lifts_peak_to_peak_between_the_latch_and_the_close(control, scheduled):
    """The reported hold ripple against the core's own samples over the same window (2 ms after the latch to the
    close command), across steps whose samples the core drops as it goes (STEP_S is shorter than an event)."""
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    cl = ClosedLoop(opening_schedule=OPENING_SCHEDULE) if scheduled else None
    core = ActuatorCore(sample_s=1e-5, control=control, closed_loop=cl)
    windows = {}
    finish = core._finish

    def spy(a):
        windows[a.cmd.cycle] = (core.ctl.t_target_s + core_mod.RIPPLE_FROM_S, float(core.ctl.ctrl[K_T_CLOSE]))
        finish(a)

    core._finish = spy
    _, cat, reports = _run(1000.0, 3, core=core)
    for r in reports:
        t0, t1 = windows[r.cycle]
        held = cat["lift_m"][(cat["t_s"] >= t0) & (cat["t_s"] <= t1)]
        assert held.size > 100  # a hold of some 30 ms at 1000 rpm
        grid = float(np.ptp(held))
        # the grid (10 us, interpolated) differs from the solver's own steps by the ringing's curvature over half a
        # sample and, at the window's two edges, by a grid point interpolated towards a step outside it (1.1 um seen
        # where the hold's lowest point lies 0.8 ms into the window, the lift ringing at ~1 mm/ms)
        assert r.hold_ripple_m == pytest.approx(grid, abs=3e-6)
    if scheduled:  # the opening schedule's row (10 mm, 1000 V): the 0.2 mm in the engine's core too
        assert all(r.hold_ripple_m <= 0.2e-3 for r in reports), [r.hold_ripple_m for r in reports]
    else:  # the paper's drive rings (0.67 mm in the paper study)
        assert all(r.hold_ripple_m > 0.3e-3 for r in reports), [r.hold_ripple_m for r in reports]  # 0.67, 1.57, 0.73 mm


def test_the_scheduled_opening_holds_its_row_from_the_states_the_engine_leaves():
    """10 mm at 1000 V, one event per cycle at 2600 rpm, fed a communication step ahead as benchmarks/timing_modes.py
    does: each event starts where the last left the train (slider, pawls, wheel), not from rest. The row's reduced
    last stroke must not be undone by the stall rule taking the pawls' hand-over at the slider's turn for a stall
    (docs/model.md 22.4, "what the start states do to the rows"): before that was fixed, 4 of these 12 events ran
    their last stroke at the full drive and peaked at +5.2 %, ringing 0.65 mm."""
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    from valve_actuator.alone import ConstantSpeed

    rpm, n, step = 2600.0, 12, 0.02  # the scenarios' communication step
    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop",
                        closed_loop=ClosedLoop(opening_schedule=OPENING_SCHEDULE))
    feed = ConstantSpeed(core, rpm, lambda cycle: _event(cycle, close_local=560.0), step_s=step, cycles=n)
    reports = [r for k in range(math.ceil(n * 120.0 / rpm / step)) for r in feed.step(k).reports]
    assert len(reports) >= n - 1
    assert all(r.peak_lift_m <= 1.03 * r.commanded_lift_m for r in reports), [r.peak_lift_m for r in reports]
    assert all(r.hold_ripple_m is not None and r.hold_ripple_m <= 0.2e-3 for r in reports), [r.hold_ripple_m for r in reports]


@pytest.mark.parametrize("rpm, first_mm, then_mm", [(3000.0, 8.0, 10.0), (1750.0, 10.0, 8.0)])
def test_the_scheduled_8_and_10_mm_rows_hold_where_the_other_leaves_the_train(rpm, first_mm, then_mm):
    """The closed-loop preset with the opening schedule steps its part-load 9 mm to the 8 mm row and its 10 mm
    to the 10 mm row (1000 V): a load change runs one row's events from the state the other's left (docs/model.md
    22.4, "the 8 and 10 mm rows searched over the engine's start states"). Before that search the first 10 mm
    event after 8 mm events missed the 1.75 mm zone of its reduced last stroke (4.8 %, 0.67 mm) and the 8 mm row
    settled at 0.206 mm of ripple after its own events (at 1750 rpm; 0.125 at 3000). The preset's intake windows,
    loads 0.4 / 0.7."""
    from valve_actuator.alone import ConstantSpeed
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    step, n_first, n_then = 0.02, 4, 5
    # Strategy(closed-loop).maps().intake.at(rpm, 0.4 / 0.7): (open, close) deg
    window = {3000.0: {8.0: (349.67, 519.67), 10.0: (348.6, 532.2)}, 1750.0: {8.0: (350.92, 508.17), 10.0: (349.85, 521.95)}}[rpm]

    def command(cycle: int) -> ValveEventCommand:
        mm = first_mm if cycle < n_first else then_mm
        return _event(cycle, *window[mm], lift_m=mm * 1e-3)

    core = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop",
                        closed_loop=ClosedLoop(opening_schedule=OPENING_SCHEDULE))
    feed = ConstantSpeed(core, rpm, command, step_s=step, cycles=n_first + n_then)
    reports = [r for k in range(math.ceil((n_first + n_then) * 120.0 / rpm / step) + 2) for r in feed.step(k).reports]
    assert len(reports) == n_first + n_then
    # the targets, every event, the first after the change included
    assert all(r.peak_lift_m <= 1.03 * r.commanded_lift_m for r in reports), [r.peak_lift_m for r in reports]
    assert all(r.hold_ripple_m is not None and r.hold_ripple_m <= 0.2e-3 for r in reports), [r.hold_ripple_m for r in reports]
    assert all("lift_short" not in r.status for r in reports)


def test_a_row_command_cut_by_its_window_is_cut_to_a_lower_row_not_to_a_lift_between_rows():
    """A lift off the opening schedule runs the plain closed loop (5-15 % overshoot); where the core's learned rates
    cut a row's command (the first 10 mm event on a speed ramp after 8 mm events was cut to about 9.6 mm and rang
    1.5 mm in its hold, docs/model.md 22.4), the cut goes to the largest row that fits: a row fits where the window
    less the time the row adds (capability.SCHEDULE_EXTRA_S) holds it by the plain loop's rates, as the scheduler
    steps the lift (capability.scheduled_lift_m). Off the schedule, or without one, the cut is the holdable lift as
    before."""
    import valve_actuator.capability as cap
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.core import _Active
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    scheduled = ActuatorCore(control="closed_loop", closed_loop=ClosedLoop(opening_schedule=OPENING_SCHEDULE))
    plain = ActuatorCore(control="closed_loop")
    extra = {r: cap.SCHEDULE_EXTRA_S[(1000.0, r)] for r in (7.5e-3, 8e-3, 10e-3)}

    def window_holding(core: ActuatorCore, lift_m: float) -> float:  # the window whose holdable lift is lift_m
        lo, hi = 1e-3, 50e-3
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if core.holdable_lift_m(mid) < lift_m else (lo, mid)
        return hi

    def lift_for(core: ActuatorCore, cmd_m: float, window_s: float) -> float:
        a = _Active(_event(0, lift_m=cmd_m))
        a.target_up_s, a.target_down_s = 0.0, window_s
        return core._lift_to_hold(a)

    w = window_holding(scheduled, 9.6e-3)
    # the 7.5 mm row, not 9.6 mm off the schedule; not the 8 mm row either, whose latch adds 1.2 ms the window lacks
    assert window_holding(scheduled, 8e-3) + extra[8e-3] > w > window_holding(scheduled, 7.5e-3) + extra[7.5e-3]
    assert lift_for(scheduled, 10e-3, w) == pytest.approx(7.5e-3)
    assert lift_for(plain, 10e-3, w) == pytest.approx(9.6e-3, abs=1e-6)  # no schedule: the holdable lift
    assert lift_for(scheduled, 9e-3, w) == pytest.approx(9e-3)  # held: not cut
    w10 = window_holding(scheduled, 10e-3) + extra[10e-3]  # 10 mm and the time its row adds, just
    assert lift_for(scheduled, 10e-3, w10 + 1e-6) == pytest.approx(10e-3)
    assert lift_for(scheduled, 10e-3, w10 - 20e-6) == pytest.approx(7.5e-3)  # 20 us short: the next row that fits
    w8 = window_holding(scheduled, 8e-3) + extra[8e-3]
    assert lift_for(scheduled, 8e-3, w8 + 1e-6) == pytest.approx(8e-3)
    assert lift_for(scheduled, 9.5e-3, w) == pytest.approx(9.5e-3)  # 9.5 mm is no row: held by the plain loop
    w7 = window_holding(scheduled, 7.8e-3)
    assert lift_for(scheduled, 9.5e-3, w7) == pytest.approx(7.8e-3, abs=1e-6)  # ... and cut as before


def _preset_event(valve: str, rpm: float, load: float):
    """The closed-loop preset's event at (rpm, load), its lift as the scheduler steps it with the opening schedule."""
    import tomllib
    from pathlib import Path

    import valve_actuator.capability as cap
    from scheduler.strategy import Strategy

    path = Path(__file__).resolve().parents[3] / "scenarios" / "strategies" / "closed-loop.toml"
    m = getattr(Strategy.model_validate(tomllib.loads(path.read_text())).maps(), valve).at(rpm, load)
    lift = cap.scheduled_lift_m(m.lift_m, cap.window_s(m.open_deg, m.close_deg, rpm), 1000.0)
    return (lambda cycle: _event(cycle, m.open_deg, m.close_deg, lift_m=lift)), lift


def _reports(core: ActuatorCore, rpm: float, command, cycles: int, step: float = 0.02) -> list:
    from valve_actuator.alone import ConstantSpeed

    feed = ConstantSpeed(core, rpm, command, step_s=step, cycles=cycles)
    return [r for k in range(math.ceil(cycles * 120.0 / rpm / step) + 2) for r in feed.step(k).reports]


def test_a_scheduled_core_keeps_its_row_event_after_event_at_speed():
    """The core learns the reach (open command to the latch) as a rate per metre for its holdable lift; a row's latch
    comes later by a time that is no rate per metre (capability.SCHEDULE_EXTRA_S). Learned with it, the 5 mm row at
    6000 rpm (the closed-loop preset's intake at load 0.2, a 6.1 ms window the scheduler steps to that row) was cut
    to 4 mm after its first event and then to about 2.2 mm off the schedule, lift_short from then on, its close up to
    11.7 deg off; with the row's time taken out of the rate and added back where a row is judged, every event holds
    the row."""
    from valve_actuator.paper.closed_loop import SCHEDULED

    command, lift = _preset_event("intake", 6000.0, 0.2)
    assert lift == pytest.approx(5e-3)
    reports = _reports(ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop", closed_loop=SCHEDULED),
                       6000.0, command, 12)
    assert len(reports) == 12
    assert all("lift_short" not in r.status for r in reports), [r.status for r in reports]
    assert all(r.peak_lift_m <= 1.03 * 5e-3 for r in reports), [r.peak_lift_m for r in reports]  # the row's, every event


def test_a_scheduled_cores_event_off_the_schedule_is_the_plain_closed_loops_event():
    """A lift off the schedule runs the plain closed loop (A54): with the schedule, the core seeds its close from the
    plain loop's table of close leads (the scheduled table has the rows only) and learns the plain loop's rates, so
    its events are the plain core's, bit for bit. Before, it seeded such an event from the mean lead: at 5000 rpm
    (the preset's 6 mm intake at load 0.2, which no row fitted before the 4 mm row's latch was cut) a close 71 deg off
    against the plain core's 2.75. Here the preset's 5.5 mm intake at 5500 rpm and load 0.2, which no row fits."""
    from valve_actuator import close_seed
    from valve_actuator.paper.closed_loop import SCHEDULED

    scheduled = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop", closed_loop=SCHEDULED)
    plain = ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop")
    assert scheduled._seed_drive_for(6e-3) == plain._seed_drive_for(6e-3) == 1  # the shipped table's 1000 V
    t, _ = scheduled._seed_drive_for(5e-3)  # a row: the scheduled table (paper.close_leads --holds --scheduled)
    assert t is close_seed.scheduled_table() and str(t["closed_loop"]) == close_seed.settings_key(SCHEDULED)
    command, lift = _preset_event("intake", 5500.0, 0.2)
    assert not scheduled._on_row(lift) and lift > 5e-3  # no row fits this window: the map's lift
    a, b = (_reports(core, 5500.0, command, 8) for core in (scheduled, plain))
    assert len(a) == len(b) == 8
    assert [(r.open_error_deg, r.close_error_deg, r.peak_lift_m, r.seating_velocity_m_s) for r in a] == \
           [(r.open_error_deg, r.close_error_deg, r.peak_lift_m, r.seating_velocity_m_s) for r in b]


def test_the_4_mm_row_fits_the_closed_loop_presets_windows_at_5000_and_6000_rpm():
    """Where no row of the schedule fits the window the plain closed loop runs the map's lift (21-22 % over, closes up
    to 9.8 deg off at these two points). The 4 mm row searched for its latch (docs/model.md 22.4, SCHEDULE_EXTRA_S
    1.149 -> 0.962 ms) fits them: the scheduler steps to it, and every event holds it within the issue's 3 % and 0.2 mm,
    on its angles from the fourth event (measured over 100 cycles: at most 0.24 and 0.20 deg of close error)."""
    from valve_actuator.paper.closed_loop import SCHEDULED

    for rpm, load in ((5000.0, 0.2), (6000.0, 0.4)):
        command, lift = _preset_event("intake", rpm, load)
        assert lift == pytest.approx(4e-3), (rpm, load)
        reports = _reports(ActuatorCore(sample_s=1e-4, timing="learned", control="closed_loop", closed_loop=SCHEDULED),
                           rpm, command, 12)
        assert len(reports) == 12
        assert all(r.status == ["ok"] or i < 3 for i, r in enumerate(reports)), [r.status for r in reports]
        assert all(r.peak_lift_m <= 1.03 * 4e-3 for r in reports), [r.peak_lift_m for r in reports]
        assert all(r.hold_ripple_m is None or r.hold_ripple_m <= 0.2e-3 for r in reports)
        assert max(abs(r.close_error_deg) for r in reports[3:]) <= 1.0 and max(abs(r.open_error_deg) for r in reports[3:]) <= 0.5
