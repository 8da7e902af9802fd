"""The closed-loop valve controller (control/closed_loop.py, the cl_* rules of control/rules.py), docs/model.md section 22.

One event from rest per case (valve_actuator.paper.closed_loop.run_event: open at 0, close 8 ms later), fast
solver unless said. The targets are the issue's: seating at most 0.05 m/s at 1000 rpm and 0.3 m/s at 6000 rpm,
at most one impact above 0.01 m/s, 10 -> 1 mm in at most 4 ms; the ones not met are strict xfails, so they
fail loudly once met.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from valve_actuator.control import rules
from valve_actuator.control.closed_loop import ClosedLoop, StemSensor, opening_setting, stable_rk4_step_s
from valve_actuator.control.drive import ValveCommand, ValveEventController
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.parameters import consts, load_parameters
from valve_actuator.model.rhs import energy as stored_energy
from valve_actuator.model.state import M_V, TH_G1, X_V
from valve_actuator.paper.closed_loop import LAST_STROKE, OPENING_SCHEDULE, SCHEDULED, event_figures, run_event

LIFTS_M = (2.5e-3, 4e-3, 7.5e-3, 10e-3)


@pytest.fixture(scope="module")
def runs():
    """(lift, voltage, rpm, seed) -> (result, figures), computed once per module."""
    cache = {}

    def get(lift_m, voltage_V=1000.0, rpm=1000.0, seed=None, control="closed_loop", closed_loop=None):
        key = (lift_m, voltage_V, rpm, seed, control, closed_loop)
        if key not in cache:
            res, _ = run_event(lift_m, voltage_V, control, rpm=rpm, seed=seed, closed_loop=closed_loop)
            cache[key] = (res, event_figures(res))
        return cache[key]

    return get


@pytest.mark.parametrize("lift_m", LIFTS_M)
def test_soft_landing_at_idle(runs, lift_m):
    _, f = runs(lift_m)
    assert f.seat_velocity_m_s <= 0.05  # the idle target
    assert f.impacts <= 1  # no bounce above 0.01 m/s
    assert f.close_to_seat_s < 20e-3  # it does land (no preload, A10: a fixed brake would hover)


@pytest.mark.parametrize("lift_m", LIFTS_M + (5e-3, 8e-3))
def test_landing_at_rated_speed(runs, lift_m):
    _, f = runs(lift_m, rpm=6000.0)
    assert f.seat_velocity_m_s <= 0.3  # the rated-speed target ...
    # ... met with margin: the landing speed is 0.03 m/s at every speed (A46), under the 0.033 m/s from which the
    # seat's restitution of 0.3 (A3) rebounds above 0.01 m/s
    assert f.seat_velocity_m_s <= 0.033
    # and the slower landing still seats well before the next opening: at 6000 rpm a 230 deg event leaves about
    # 16.7 ms from the close command to the next open command of the valve (measured: at most 10.2 ms over 2.5-10 mm,
    # 700-1500 V, holds of 3-5 ms)
    assert f.close_to_seat_s <= 12e-3


@pytest.mark.parametrize("voltage_V", (700.0, 1000.0, 1500.0))
def test_no_bounce_at_rated_speed(runs, voltage_V):
    # the issue's "no bounce": one impact above 0.01 m/s at most (before A46's change, landing at up to 0.22 m/s
    # at 6000 rpm, 2-5 of them)
    assert all(runs(lift, voltage_V, rpm=6000.0)[1].impacts <= 1 for lift in LIFTS_M + (5e-3, 8e-3))


@pytest.mark.parametrize("voltage_V", (700.0, 1500.0))
@pytest.mark.parametrize("lift_m", (4e-3, 7.5e-3))
def test_soft_landing_across_drives(runs, lift_m, voltage_V):
    _, f = runs(lift_m, voltage_V)
    assert f.seat_velocity_m_s <= 0.05
    assert f.impacts <= 1


def test_soft_landing_10mm_at_1500V(runs):
    # its hold rings 1.8 mm peak to peak into the close: with the pawls on the wheel they caught it and the valve
    # landed at 0.23 m/s with four impacts; released (A59) it lands as softly as every other command
    _, f = runs(10e-3, 1500.0)
    assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1


@pytest.mark.parametrize("voltage_V", (700.0, 1000.0, 1500.0))
def test_fast_close(runs, voltage_V):
    _, cl = runs(10e-3, voltage_V)
    assert cl.fall_10_to_1_s <= 4e-3  # the target, at every drive
    if voltage_V != 1000.0:
        return
    _, ol = runs(10e-3, control="open_loop")
    assert ol.fall_10_to_1_s > 10e-3  # the open loop's brake-limited close (docs/model.md section 6: 11.9 ms)


def test_the_opening_is_the_open_loops(runs):
    # the closed loop latches on the same settled lift (the clutch shaft's encoder), so its opening, overshoot
    # and hold ripple are the open loop's: the brake stays off until the close. Only the steps differ (the
    # samples cut them, the locator's RK4 runs at the brake's bound), so within the fast solver's accuracy
    # against the reference (docs/model.md section 9b: 1 um of lift, 0.4 us at 1 mm)
    res_cl, cl = runs(10e-3)
    res_ol, ol = runs(10e-3, control="open_loop")
    assert cl.open_to_target_s == pytest.approx(ol.open_to_target_s, abs=1e-6)
    assert cl.peak_m == pytest.approx(ol.peak_m, abs=2e-6)
    assert cl.ripple_m == pytest.approx(ol.ripple_m, abs=2e-6)


@pytest.mark.xfail(strict=True, reason="the default opening is the open loop's: 5.2 % and 0.67 mm at 10 mm (docs/model.md section 22.4)")
def test_overshoot_and_ripple_targets(runs):
    _, f = runs(10e-3)
    assert f.overshoot_pct <= 3.0 and f.ripple_m <= 0.2e-3


# the opening targets: overshoot of the command and hold ripple peak to peak (from 2 ms after the latch
# to the close, event_figures), compared as they are stated; the measured figures sit 0.15 % and 0.02 mm or
# more away from them (docs/model.md section 22.4), far beyond the fast solver's 1 um against the reference
OVERSHOOT_MAX_PCT = 3.0
RIPPLE_MAX_M = 0.2e-3
OPEN_COST_MAX_S = 0.5e-3  # the brief's budget for the opening: open command -> latch within 0.5 ms of the plain closed loop's


def test_last_stroke_meets_the_opening_targets_at_10mm_1000V(runs):
    _, f = runs(10e-3, closed_loop=LAST_STROKE)
    _, plain = runs(10e-3)
    assert math.isfinite(f.open_to_target_s)  # it latched
    assert f.overshoot_pct <= OVERSHOOT_MAX_PCT < plain.overshoot_pct
    assert f.ripple_m <= RIPPLE_MAX_M < plain.ripple_m
    # the opening stays fast: the first strokes are the plain ones (1 mm at the same instant, to the solver's
    # 0.4 us at 1 mm), the slower last stroke costs a little at the latch
    assert f.open_to_1mm_s == pytest.approx(plain.open_to_1mm_s, abs=1e-6)
    assert 0.0 < f.open_to_target_s - plain.open_to_target_s < OPEN_COST_MAX_S
    # and the landing stays in the spec
    assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1


def test_last_stroke_fast_close(runs):
    _, f = runs(10e-3, closed_loop=LAST_STROKE)
    assert f.fall_10_to_1_s <= 4e-3  # the target


@pytest.mark.xfail(strict=True, reason="the previous strokes' momentum carries the valve over the target where the valve "
                   "spring is weak (low lifts) or the strokes are long (1500 V); at 700 V the reduced stroke stalls 10 mm "
                   "short (docs/model.md section 22.4)")
@pytest.mark.parametrize("lift_m, voltage_V", [(2.5e-3, 1000.0), (4e-3, 1000.0), (5e-3, 1000.0), (7.5e-3, 1000.0),
                                               (8e-3, 1000.0), (10e-3, 700.0), (10e-3, 1500.0)])
def test_last_stroke_opening_targets_elsewhere(runs, lift_m, voltage_V):
    _, f = runs(lift_m, voltage_V, closed_loop=LAST_STROKE)
    assert math.isfinite(f.open_to_target_s)
    assert f.overshoot_pct <= OVERSHOOT_MAX_PCT and f.ripple_m <= RIPPLE_MAX_M


def test_last_stroke_leaves_the_default_and_the_open_loop_alone():
    # the option is off by default: its slots stay inert, so the default closed loop and the open loop take
    # exactly the steps they took before (the open loop's ctrl has no closed-loop slot set at all)
    p = load_parameters()
    ctl = ValveEventController(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop"), p)
    assert ctl.ctrl[rules.K_LAST_ZONE] == 0.0
    ol = ValveEventController(ValveCommand(10e-3, 0.0, 8e-3), p)
    assert np.isnan(ol.ctrl[rules.K_LAST_ZONE]) and np.isnan(ol.ctrl[rules.K_CL])
    with pytest.raises(ValueError, match="last_stroke_fraction"):
        ValveEventController(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop",
                                          closed_loop=ClosedLoop(last_stroke_zone_m=2e-3, last_stroke_fraction=0.0)), p)


def test_last_stroke_runs_at_the_reduced_drive(runs):
    # the voltage the drive applies on the last stroke is the fraction of the command's: read from the trajectory
    res, _ = runs(10e-3, closed_loop=LAST_STROKE)
    tr = res.trajectory
    opening = (tr.t_s > 0.0) & (tr.t_s < res.t_target_s)
    levels = set(np.round(np.abs(tr.v_a_V[opening]), 6)) - {0.0}
    assert levels == {1000.0, 1000.0 * LAST_STROKE.last_stroke_fraction}


def test_the_sensor_noise_is_seeded_and_moves_the_result(runs):
    # the same seed replays bit for bit; another seed changes what the controller sees, so the trajectory,
    # but it stays in spec: the controller acts on the samples, not on the model's state
    a = [rules.sensor_noise(7.0, k) for k in range(4000)]
    assert a == [rules.sensor_noise(7.0, k) for k in range(4000)]
    assert abs(np.mean(a)) < 0.05 and abs(np.std(a) - 1.0) < 0.03  # N(0, 1): 4000 draws, about 3 sigma
    seats = []
    for seed in (2, 3):
        res, f = runs(10e-3, seed=seed)
        assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1 and f.fall_10_to_1_s <= 4e-3
        seats.append(f.seat_velocity_m_s)
    assert seats[0] != seats[1]
    # replayed bit for bit from the same table of linear parts (what ActuatorCore gives each valve; a table
    # filled during the run makes the compiled loop restart its steps there, docs/model.md section 9b)
    from valve_actuator.solvers.fast.etd import H_ACTIVE_S, H_QUIET_S
    from valve_actuator.solvers.fast.event_loop import CompiledCache
    from valve_actuator.solvers.fast.linear_parts import BIN_M

    p = load_parameters()
    table = CompiledCache.shared(consts(p), H_ACTIVE_S, H_QUIET_S, BIN_M).copy()
    ends = []
    for _ in range(2):
        cmd = ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop", closed_loop=ClosedLoop(sensor=StemSensor(seed=2)))
        ctl = ValveEventController(cmd, p)
        sim = Simulator(p, solver="fast")
        sim.compiled_cache = table.copy()
        ends.append(sim.run(28e-3, ctl).x[-1])
    assert np.array_equal(ends[0], ends[1])


def test_fast_solver_against_the_reference_with_the_controller_on():
    p = load_parameters()
    dt = stable_rk4_step_s(p, ClosedLoop().brake.C_max_Nms / p.C_brake)
    assert dt < 5e-7  # C_max = 20 N m s/rad is beyond the paper's step: the locator and the reference take a shorter one
    fast, _ = run_event(4e-3, 1000.0, solver="fast")
    ref, _ = run_event(4e-3, 1000.0, solver="rk4")  # at dt (simulate_valve_event takes the controller's bound)
    ff, fr = event_figures(fast), event_figures(ref)
    t, x = fast.trajectory.t_s, fast.trajectory.x[:, X_V]
    x_ref = np.interp(t, ref.trajectory.t_s, ref.trajectory.x[:, X_V])
    # the open-loop comparison holds the fast solver within 1 um of lift (docs/model.md section 9b); the
    # controller's quantised brake current could let a round-off difference flip one sample's step: 2 um
    assert np.abs(x - x_ref).max() < 2e-6
    assert ff.close_to_1mm_s == pytest.approx(fr.close_to_1mm_s, abs=2e-6)
    assert ff.seat_velocity_m_s == pytest.approx(fr.seat_velocity_m_s, rel=0.05)


def test_reference_refuses_a_step_beyond_the_brakes_stability_bound():
    p = load_parameters()
    ctl = ValveEventController(ValveCommand(4e-3, 0.0, 8e-3, control="closed_loop"), p)
    with pytest.raises(ValueError, match="stability bound"):
        Simulator(p, solver="rk4", dt_s=5e-7).run(1e-3, ctl)


class _Logged(ValveEventController):
    """The same compiled rules, run from the Python loop, logging the stored energy at each sample."""

    compiled = False

    def __init__(self, command, params):
        super().__init__(command, params)
        self.log = []

    def on_time(self, sim):
        super().on_time(sim)
        self.log.append((sim.t, self.phase, sim.m[M_V], stored_energy(sim.c, sim.x, sim.m), sim.x[TH_G1]))


def test_energy_never_created_and_the_ratchet_never_turns_back():
    p = load_parameters()
    ctl = _Logged(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop"), p)
    sim = Simulator(p, solver="fast", dt_s=ctl.max_dt_s)
    tr = sim.run(28e-3, ctl)
    descent = [(t, e) for t, ph, v, e, _ in ctl.log if ph == "closing" and v == 0.0 and t < ctl.t_seated_s]
    assert len(descent) > 50
    e = np.array([d[1] for d in descent])
    # no input while descending (0 V): the brake and the dampers only take energy out; 1e-9 J of slack is
    # round-off on about 4 J stored at 10 mm
    assert np.all(np.diff(e) <= 1e-9)
    assert e[-1] < 0.01 * e[0]  # and nearly all of it is gone by the seat
    # the wheel never turns back beyond the pawl contact's elastic give (4e-3 rad, test_ratchet's bound)
    th = tr.x[:, TH_G1]
    assert float(np.max(np.maximum.accumulate(th) - th)) < 4e-3
    assert math.isfinite(ctl.seating_velocity_m_s)


def test_landing_figure_is_written(tmp_path):
    from valve_actuator.paper.figures import LANDING_FIGURE_FILE, write_landing_figure

    t = np.linspace(0.0, 0.02, 400)
    x = np.clip(2e-3 - 0.3 * (t - 0.008), 0.0, None)
    run = {"t_s": t, "valve_m": x, "valve_velocity_m_s": np.gradient(x, t), "t_close_s": np.array([0.008])}
    path = write_landing_figure({"open loop": run, "closed loop": run}, tmp_path / "sub" / LANDING_FIGURE_FILE)
    assert path.is_file() and path.stat().st_size > 10_000  # a rendered PNG, not an empty canvas


APPROACH = ClosedLoop(slider_resolution_m=1e-7, approach_zone_m=2e-3, approach_current=0.35)


@pytest.mark.parametrize("lift_m", (7.5e-3, 10e-3))
def test_approach_brake_with_a_stroke_following_switch(lift_m):
    # opt-in (not the default: at 700 V a 10 mm opening stalls short of its target, at 1500 V nothing
    # improves, docs/model.md section 22): the brake over the last 2 mm, and the polarity flipped where
    # the slider stops short of the switch point, so the braked strokes do not stall the drive
    res, _ = run_event(lift_m, 1000.0, closed_loop=APPROACH)
    f = event_figures(res)
    plain, _ = run_event(lift_m, 1000.0)
    assert math.isfinite(f.open_to_target_s)  # it latched: the drive did not stall
    assert f.overshoot_pct <= 3.0 < event_figures(plain).overshoot_pct
    assert f.ripple_m < 0.3e-3 < event_figures(plain).ripple_m
    assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1


# the opening scheduled on (lift, drive voltage) (paper.closed_loop.SCHEDULED, docs/model.md section 22.4): opt-in,
# every row of its table meets the opening's targets where the plain closed loop misses them, keeps the landing and
# open command -> 1 mm, and pays for it in time to the latch
SCHEDULE_COST_MAX_S = 2.5e-3  # the costliest row takes 2.25 ms more to the latch (2.5 mm at 1000 V, docs/model.md 22.4)


@pytest.mark.parametrize("row", OPENING_SCHEDULE, ids=lambda o: f"{o.lift_m * 1e3:g}mm-{o.voltage_V:g}V")
def test_scheduled_opening_meets_the_targets(runs, row):
    _, f = runs(row.lift_m, row.voltage_V, closed_loop=SCHEDULED)
    _, plain = runs(row.lift_m, row.voltage_V)
    assert math.isfinite(f.open_to_target_s)  # it latched: no stroke stalled for good
    assert f.overshoot_pct <= OVERSHOOT_MAX_PCT and f.ripple_m <= RIPPLE_MAX_M
    assert f.overshoot_pct < plain.overshoot_pct and not plain.ripple_m <= RIPPLE_MAX_M  # the default misses them
    # the brake and the reduced stroke start past 1 mm: the timing point stays where it was, to the fast solver's
    # 0.4 us at 1 mm (docs/model.md section 9b)
    assert f.open_to_1mm_s == pytest.approx(plain.open_to_1mm_s, abs=1e-6)
    assert 0.0 < f.open_to_target_s - plain.open_to_target_s < SCHEDULE_COST_MAX_S
    assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1  # the landing stays in the spec


def test_a_command_off_the_schedule_runs_the_plain_closed_loop():
    # a row holds only for the command it was measured at; any other lift or drive gets the ClosedLoop's own
    # fields (the defaults here), slot for slot
    p = load_parameters()
    for lift_m, voltage_V in ((6e-3, 1000.0), (10e-3, 1200.0), (10.01e-3, 1000.0)):
        assert opening_setting(SCHEDULED, lift_m, voltage_V) == opening_setting(ClosedLoop(), lift_m, voltage_V)
        sched = ValveEventController(ValveCommand(lift_m, 0.0, 8e-3, voltage_V, control="closed_loop", closed_loop=SCHEDULED), p)
        plain = ValveEventController(ValveCommand(lift_m, 0.0, 8e-3, voltage_V, control="closed_loop"), p)
        assert np.array_equal(sched.ctrl, plain.ctrl, equal_nan=True)
    row = OPENING_SCHEDULE[0]
    assert opening_setting(SCHEDULED, row.lift_m, row.voltage_V) is row


@pytest.mark.parametrize("seed", (2, 3))
def test_scheduled_opening_holds_for_other_sensor_noise(runs, seed):
    # the schedule was searched on seed 1 and kept only where seeds 2-4 met it too: the brake acts on the stem
    # sensor's estimate, so the noise moves the result; the 2.5 mm row at 1000 V, the costliest, for two of them
    row = next(o for o in OPENING_SCHEDULE if o.lift_m == 2.5e-3 and o.voltage_V == 1000.0)
    _, f = runs(row.lift_m, row.voltage_V, seed=seed, closed_loop=SCHEDULED)
    _, plain = runs(row.lift_m, row.voltage_V, seed=seed)
    assert f.overshoot_pct <= OVERSHOOT_MAX_PCT and f.ripple_m <= RIPPLE_MAX_M
    assert f.open_to_1mm_s == pytest.approx(plain.open_to_1mm_s, abs=1e-6)
    assert f.seat_velocity_m_s <= 0.05 and f.impacts <= 1


def test_scheduled_opening_fast_against_the_reference():
    # the schedule's figures are the fast solver's; the reference RK4 (at the brake's stability bound) gives the same
    # opening: 4 mm at 1000 V, the reduced stroke and a constant brake. Measured 0.002 % of overshoot, 0.03 um of
    # ripple and 0.2 us of latch apart; the bounds allow a flipped step of the quantised coil current (the lift
    # curves then part by up to 7 um for a while, against 2 um in the default's comparison above)
    fast, _ = run_event(4e-3, 1000.0, closed_loop=SCHEDULED)
    ref, _ = run_event(4e-3, 1000.0, closed_loop=SCHEDULED, solver="rk4")
    ff, fr = event_figures(fast), event_figures(ref)
    assert ff.overshoot_pct == pytest.approx(fr.overshoot_pct, abs=0.05)  # far inside the 1.45 % to the 3 % target
    assert ff.ripple_m == pytest.approx(fr.ripple_m, abs=2e-6)
    assert ff.open_to_target_s == pytest.approx(fr.open_to_target_s, abs=2e-6)
    assert fr.overshoot_pct <= OVERSHOOT_MAX_PCT and fr.ripple_m <= RIPPLE_MAX_M


# --- the pawls released for the descent (A59, docs/model.md section 23) --------------------------------------

def test_the_close_crossing_is_continuous_in_the_close_command():
    # 10 mm at 1000 V and 2886 rpm, closed 0.3-1.3 ms after the latch in steps of 25 us: with the pawls on the wheel
    # the lead (close command -> 1 mm down) jumped by 0.4-0.5 ms six times in this stretch (a pawl caught the wheel
    # or did not, as the slider left its stick one way or the other), so some crossings were no command's. Released,
    # the crossing moves with the command: its steepest 25 us step here is 0.05 ms. 0.15 ms is three times that
    # and a third of the smallest old jump.
    probe, _ = run_event(10e-3, 1000.0, rpm=2886.0)
    crossings = []
    for k in range(41):
        res, _ = run_event(10e-3, 1000.0, rpm=2886.0, hold_s=probe.t_target_s + 0.3e-3 + k * 25e-6)
        f = event_figures(res)
        crossings.append(res.command.t_close_s + f.close_to_1mm_s)
        tr = res.trajectory
        t_seat = min(e.t_s for e in tr.events if e.name == "seat_impact" and e.t_s > res.command.t_close_s)
        descent = [e.name for e in tr.events if res.command.t_close_s <= e.t_s <= t_seat and e.name.startswith(("pawl", "stick"))]
        assert descent == [], descent  # no pawl touches the wheel, none slips or sticks, down to the seat
    steps = np.diff(crossings)
    assert np.all(np.abs(steps) < 0.15e-3), np.max(np.abs(steps))


def test_the_released_slider_is_held_and_brought_back_to_rest():
    # the drive holds the released slider where the pawls left it, then ramps it back to 0 V: it does not ring
    # (unheld it swung +-0.2 mm for the whole descent) and the pawls drop back at the lock onto a slider near x = 0
    from valve_actuator.model.state import X_RA

    res, _ = run_event(8e-3, 1000.0, rpm=1000.0)
    tr = res.trajectory
    t_close = res.command.t_close_s
    at_close = float(tr.x[np.searchsorted(tr.t_s, t_close), X_RA])
    assert abs(at_close) > 0.1e-3  # this case: the last stroke left the slider 0.26 mm off its centre
    after = tr.t_s >= t_close + rules.RELEASE_RETURN_S + 1e-3
    assert float(np.max(np.abs(tr.x[after, X_RA]))) < 0.08e-3  # back near 0 (the ramp leaves ~50 um of ringing)
    assert tr.v_a_V[after].max() == 0.0 and tr.v_a_V[after].min() == 0.0  # and the drive is back at 0 V
    # the open loop's pawls are never released
    ol, _ = run_event(8e-3, 1000.0, "open_loop", rpm=1000.0)
    assert any(e.name == "pawl_engage" and e.t_s > ol.command.t_close_s for e in ol.trajectory.events)


def test_released_pawls_can_be_turned_off():
    # ClosedLoop(pawl_release=False) is the close of sections 22.3-22.4 before A59: the pawls stay on the wheel
    res, _ = run_event(10e-3, 1000.0, rpm=2886.0, closed_loop=ClosedLoop(pawl_release=False))
    names = [e.name for e in res.trajectory.events if e.t_s >= res.command.t_close_s]
    assert "pawl_engage" in names
