"""The opening's shaped drive (ClosedLoop(shaped_steps, shaped_rise_s), the K_SHAPE_* rules of control/rules.py):
docs/model.md section 18. One event from rest per case (valve_actuator.paper.closed_loop.run_event)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from valve_actuator.control import rules
from valve_actuator.control.closed_loop import ClosedLoop, stack_ringing_period_s
from valve_actuator.control.drive import ValveCommand, ValveEventController
from valve_actuator.model import energy
from valve_actuator.model.parameters import load_parameters
from valve_actuator.model.state import XD_A
from valve_actuator.paper.closed_loop import (SCHEDULED, SHAPED, SHAPED_RISE_S, SHAPED_SCHEDULED, event_energy, event_figures,
                                             meets_opening, run_event)

SQUARE = ClosedLoop()


@pytest.fixture(scope="module")
def runs():
    cache = {}

    def get(lift_m, voltage_V=1000.0, closed_loop=SQUARE, solver="fast"):
        key = (lift_m, voltage_V, closed_loop, solver)
        if key not in cache:
            res, _ = run_event(lift_m, voltage_V, closed_loop=closed_loop, solver=solver)
            cache[key] = (res, event_figures(res), event_energy(res))
        return cache[key]

    return get


def test_the_rise_time_is_the_stack_ringing_period_measured_on_a_square_wave(runs):
    # the stack rings under the square wave: the half periods between the zero crossings of xd_a over the first
    # stroke (0 V -> 1000 V at the open command, up to the first polarity switch) on the reference RK4
    res, _, _ = runs(10e-3, solver="rk4")
    tr = res.trajectory
    first = (tr.t_s > 0.0) & (tr.t_s < min(e.t_s for e in tr.events if e.name == "drive_switch"))
    t, xd = tr.t_s[first], tr.x[first, XD_A]
    zero = t[np.flatnonzero(np.diff(np.sign(xd)) != 0)]
    assert zero.size >= 5  # five half periods and more in a stroke: the ringing is no transient of one cycle
    measured = 2.0 * float(np.mean(np.diff(zero)))
    period = stack_ringing_period_s(load_parameters())
    # the linear part's mode against the nonlinear trajectory: the slider-crank's geometry and the spring load move
    # the mode slightly over the stroke; 3 % is a tenth of the rise-time detuning that doubles the energy (sweep)
    assert measured == pytest.approx(period, rel=0.03)
    assert SHAPED_RISE_S == pytest.approx(period, rel=0.01)  # the constant is that period, to its 1 us rounding


def _saves(square, shaped) -> bool:
    """The saving section 18 claims: at least 80 % of the drive energy without charge recovery, 60 % with it."""
    return (shaped["electrical_energy_J"] <= 0.2 * square["electrical_energy_J"]
            and shaped["electrical_energy_recovered_J"] <= 0.4 * square["electrical_energy_recovered_J"])


@pytest.mark.parametrize("lift_m", (2.5e-3, 10e-3))
def test_the_shaped_drive_saves_the_sloshing(runs, lift_m):
    _, f_sq, e_sq = runs(lift_m)
    _, f, e = runs(lift_m, closed_loop=SHAPED)
    assert _saves(e_sq, e)
    assert not _saves(e_sq, e_sq)  # the square drive does not pass the same test
    # what is left is about the net work: the ringing no longer pumps energy to and fro
    assert e["electrical_energy_J"] < 1.25 * e["mechanical_work_J"]
    # the opening still latches, and it costs the 1 mm point the edge's mean delay: two half steps T/2 apart push
    # on average T/4 late (the first stroke is the stack's quasi-static response to the drive); 10 % of it for
    # the stroke's nonlinearity
    assert math.isfinite(f.open_to_target_s)
    assert f.open_to_1mm_s - f_sq.open_to_1mm_s == pytest.approx(SHAPED_RISE_S / 4.0, rel=0.1)


def test_the_drive_applies_the_staircase(runs):
    # every edge of the opening is two half steps SHAPED_RISE_S / 2 apart: 0 -> V/2 -> V at the open command,
    # +-V -> 0 -> -+V at each polarity switch; read from the trajectory
    res, _, _ = runs(10e-3, closed_loop=SHAPED)
    tr = res.trajectory
    opening = tr.t_s <= res.t_target_s
    v = tr.v_a_V[opening]
    assert set(np.round(np.abs(v), 6)) - {0.0} == {500.0, 1000.0}
    changes = np.flatnonzero(np.diff(v) != 0.0) + 1
    t_change = tr.t_s[changes - 1]  # a sample's voltage is the one held over the step ending there
    switches = [e.t_s for e in tr.events if e.name == "drive_switch" and e.t_s < res.t_target_s]
    half = SHAPED_RISE_S / 2.0
    for ts in switches:
        assert np.min(np.abs(t_change - ts)) < 1e-9  # the first step at the switch
        assert np.min(np.abs(t_change - (ts + half))) < 1e-9  # the second T/2 later


def test_a_staircase_charges_less_than_a_square_reversal():
    # C |v1| |v1 - v0| per change: -V -> 0 -> V draws C V^2 (the 0 V step draws nothing), a square reversal 2 C V^2
    p = load_parameters()
    C, V = energy.stack_capacitance_F(p), 1000.0
    for v, want in ((np.array([-V, V]), 2 * C * V**2), (np.array([-V, 0.0, V]), C * V**2),
                    (np.array([-V, -V / 2, 0.0, V / 2, V]), C * V**2 * (0.5 * 0.5 + 0 + 0.5 * 0.5 + 1 * 0.5))):
        t = np.arange(v.size) * 1e-5
        charge = energy.integrate(p, t, np.zeros(v.size), np.zeros(v.size), v, np.zeros(v.size))[2]
        assert charge.sum() == pytest.approx(want)


def test_the_default_closed_loop_and_the_open_loop_leave_the_shaping_slots_alone():
    # off by default: the slots stay nan, so the rules take the square wave's branches, step for step as before
    p = load_parameters()
    slots = [rules.K_SHAPE_N, rules.K_SHAPE_DT, rules.K_SHAPE_K, rules.K_SHAPE_T, rules.K_SHAPE_V0, rules.K_SHAPE_V1,
             rules.K_SHAPE_OPEN]
    # appended after every earlier slot (only the pawl release's came after them)
    assert slots == list(range(rules.K_RELEASE - len(slots), rules.K_RELEASE))
    assert [rules.K_RELEASE, rules.K_REL_V0, rules.K_REL_T0] == list(range(rules.N_CTRL - 3, rules.N_CTRL))
    for cmd in (ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop"), ValveCommand(10e-3, 0.0, 8e-3)):
        assert np.isnan(ValveEventController(cmd, p).ctrl[slots]).all()
    shaped = ValveEventController(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop", closed_loop=SHAPED), p)
    assert shaped.ctrl[rules.K_SHAPE_N] == 2.0 and shaped.ctrl[rules.K_SHAPE_DT] == SHAPED_RISE_S / 2.0
    for bad in (ClosedLoop(shaped_steps=1, shaped_rise_s=1e-4), ClosedLoop(shaped_steps=2, shaped_rise_s=0.0)):
        with pytest.raises(ValueError, match="shaped drive"):
            ValveEventController(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop", closed_loop=bad), p)


def test_the_default_closed_loop_is_the_square_wave(runs):
    # the default's drive is +-V only in the opening (no intermediate level), and its figures are those of an
    # explicit shaped_steps=0
    res, f, e = runs(10e-3)
    tr = res.trajectory
    assert set(np.round(np.abs(tr.v_a_V[tr.t_s <= res.t_target_s]), 6)) - {0.0} == {1000.0}
    res0, _ = run_event(10e-3, 1000.0, closed_loop=ClosedLoop(shaped_steps=0))
    assert np.array_equal(res0.trajectory.x, tr.x) and np.array_equal(res0.trajectory.v_a_V, tr.v_a_V)


def test_shaped_drive_fast_against_the_reference(runs):
    _, f, e = runs(10e-3, closed_loop=SHAPED)
    _, fr, er = runs(10e-3, closed_loop=SHAPED, solver="rk4")
    # the gross energy is a sum of signed steps: the fast solver's 25 us steps net a little of what the reference's
    # 0.4 us steps split; 3 % of a figure the shaping cuts by 89 %
    assert e["electrical_energy_J"] == pytest.approx(er["electrical_energy_J"], rel=0.03)
    assert e["mechanical_work_J"] == pytest.approx(er["mechanical_work_J"], rel=0.01)
    assert f.open_to_target_s == pytest.approx(fr.open_to_target_s, abs=2e-6)  # s: the fast solver's timing accuracy


@pytest.mark.parametrize("lift_m, voltage_V", ((2.5e-3, 1000.0), (10e-3, 1000.0), (10e-3, 1500.0)))
def test_the_shaped_schedule_meets_the_opening_targets_and_saves(runs, lift_m, voltage_V):
    # the opening schedule searched on the shaped drive: overshoot, ripple and landing met (meets_opening, open
    # command -> 1 mm against the plain shaped drive's), for a fraction of the square schedule's energy
    _, plain, _ = runs(lift_m, voltage_V, closed_loop=SHAPED)
    _, f, e = runs(lift_m, voltage_V, closed_loop=SHAPED_SCHEDULED)
    _, _, e_sq = runs(lift_m, voltage_V, closed_loop=SCHEDULED)
    assert meets_opening(f, plain)
    assert _saves(e_sq, e)


@pytest.mark.xfail(strict=True, reason="without the ringing's dynamic overshoot the stack's stroke no longer carries the "
                                       "slider past the 0.4 mm switch point near the top: 10 mm needs 775 V shaped, 683 V square "
                                       "(docs/model.md section 18)")
def test_the_shaped_drive_reaches_10mm_at_700V(runs):
    _, f, _ = runs(10e-3, 700.0, closed_loop=SHAPED)
    assert math.isfinite(f.open_to_target_s)


def test_the_core_reports_the_saving():
    # the engine's per-event figures (ActuatorCore's report, from the open command to the seat, on the solver's
    # own steps): the same saving as the single events above, on one 10 mm event at 1000 rpm
    from tests.support.core_events import one_core_event
    from valve_actuator.core import ActuatorCore

    figures = {}
    for label, cl in (("square", SQUARE), ("shaped", SHAPED)):
        _, r = one_core_event(ActuatorCore(control="closed_loop", timing="learned", closed_loop=cl))
        figures[label] = {"electrical_energy_J": r.electrical_energy_J,
                          "electrical_energy_recovered_J": r.electrical_energy_recovered_J}
    assert _saves(figures["square"], figures["shaped"])


def test_a_switch_while_an_edge_is_under_way():
    # the rule on its own: a polarity switch starts the staircase (half way now, the rest DT later); while a step of
    # the old sign is applied (an edge towards a reduced last stroke passes +400 V on its way from +1000 to -200 V),
    # the slider coming back over its switch point does not turn the edge round
    from valve_actuator.model.parameters import consts
    from valve_actuator.model.state import E_SWITCH, M_V, N_STATE, initial_mode

    p = load_parameters()
    ctl = ValveEventController(ValveCommand(10e-3, 0.0, 8e-3, control="closed_loop", closed_loop=SHAPED), p)
    ctrl, x, m, c = ctl.ctrl, np.zeros(N_STATE), initial_mode(), consts(p)
    ctrl[rules.K_PHASE] = rules.PHASE_OPENING
    m[M_V] = 1000.0
    rules.ctrl_on_event(1e-3, x, m, c, ctrl, E_SWITCH, 0.0)
    assert m[M_V] == 0.0 and ctrl[rules.K_SHAPE_V1] == -1000.0
    assert ctrl[rules.K_SHAPE_T] == pytest.approx(1e-3 + SHAPED_RISE_S / 2.0, abs=1e-15)
    assert rules.ctrl_next_time(ctrl) == ctrl[rules.K_SHAPE_T]  # the step is the next scheduled action
    ctrl[rules.K_SHAPE_V0], ctrl[rules.K_SHAPE_V1], m[M_V] = 1000.0, -200.0, 400.0
    rules.ctrl_on_event(1.05e-3, x, m, c, ctrl, E_SWITCH, 0.0)
    assert m[M_V] == 400.0 and ctrl[rules.K_SHAPE_V1] == -200.0
