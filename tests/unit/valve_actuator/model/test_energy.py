"""Energy of a valve event (valve_actuator/model/energy.py and the core's per-event figures)."""

from __future__ import annotations

import numpy as np
import pytest

from valve_actuator.control.drive import ValveCommand, ValveEventController
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model import energy
from valve_actuator.model.parameters import consts, load_parameters
from valve_actuator.model.rhs import energy as stored_energy
from valve_actuator.model.state import X_A, XD_A


def test_coupling_and_capacitance_closed_forms():
    p = load_parameters()
    assert energy.coupling_N_per_V(p) == pytest.approx(p.A * p.Y33 * p.d33 / p.d)  # Eq. (3): F_v / v_a
    assert energy.stack_capacitance_F(p) == pytest.approx(p.n * 8.8541878128e-12 * energy.RELATIVE_PERMITTIVITY * p.A / p.d)


def test_charging_a_square_wave_costs_two_c_v_squared_per_reversal():
    p = load_parameters()
    C, V = energy.stack_capacitance_F(p), 1000.0
    v = np.array([0.0, V, V, -V, -V, V, 0.0])  # on, two reversals, off
    t = np.arange(v.size) * 1e-5
    _, _, charge = energy.integrate(p, t, np.zeros(v.size), np.zeros(v.size), v, np.zeros(v.size), prev=(-1e-5, 0.0, 0.0, 0.0))
    assert charge.sum() == pytest.approx(C * V**2 + 2 * 2 * C * V**2)  # 0 -> V, then 2 C V^2 per reversal, nothing to 0


@pytest.fixture(scope="module")
def one_event():
    """One 10 mm event from rest on the core (fast solver), its report, and the same event on the reference RK4."""
    from tests.support.core_events import one_core_event

    return one_core_event()


def test_the_event_figures_balance(one_event):
    core, r = one_event
    # from rest on the seat to rest on the seat: the net work of the piezo force went into the dampers,
    # the brake, the seat impacts and what is still stored (the hold's residual deflections, tiny)
    c = consts(core.params)
    stored_end = stored_energy(c, core.sim.x, core.sim.m)
    assert r.brake_energy_J > 0.0
    assert r.mechanical_work_J - r.brake_energy_J - stored_end > 0.0  # dampers and impacts dissipate, never supply
    assert stored_end < 0.01 * r.mechanical_work_J
    # the drive supplies at least the net work; recovery cannot make it cheaper than the net work
    assert r.electrical_energy_J >= r.electrical_energy_recovered_J >= r.mechanical_work_J * (1 - 1e-9)


def test_the_piezo_work_agrees_with_the_reference_solver(one_event):
    core, r = one_event
    # the same command instants on the paper's RK4 at 0.5 us, the work integrated independently:
    # trapezoid of F_v * xd_a (the core sums Theta * v_a * dx_a per fast-solver step)
    p = core.params
    theta = energy.coupling_N_per_V(p)
    sim = Simulator(p, solver="rk4")
    cmd = core.ctl.command
    ref = sim.run(cmd.t_open_s + 0.04, ValveEventController(ValveCommand(cmd.lift_m, cmd.t_open_s, float(core.ctl.ctrl[2]))))
    P = theta * ref.v_a_V * ref.x[:, XD_A]
    work_ref = float(np.sum(0.5 * (P[1:] + P[:-1]) * np.diff(ref.t_s)))
    # the net work (about 43 J) is the difference of about 200 J pushed into the mechanism and 157 J
    # pushed back: the solvers' differences (under a micron of lift, docs/model.md section 9) show
    # on the gross figures, so the tolerance is 0.5 % of the gross work
    assert r.mechanical_work_J == pytest.approx(work_ref, abs=0.005 * r.electrical_energy_J)
    # and the core's exact per-step form (Theta v_a dx_a) on the reference trajectory is the trapezoid
    exact = energy.integrate(p, ref.t_s, ref.x[:, X_A], ref.x[:, XD_A] * 0.0, ref.v_a_V, np.zeros(ref.t_s.size))[0].sum()
    assert exact == pytest.approx(work_ref, rel=1e-3)  # 0.5 us steps: the trapezoid is that close
