"""The gas force on the valve head in the valve equation (docs/model.md section 20)."""

from __future__ import annotations

import numpy as np
import pytest

from camless.runtime.messages import ValveEventCommand
from valve_actuator.control.drive import ValveCommand, ValveEventController
from valve_actuator.control.hybrid import Simulator
from valve_actuator.core import ActuatorCore, GasForceTrace
from valve_actuator.model.parameters import load_parameters
from valve_actuator.model.state import M_GAS_DT, M_GAS_F, M_GAS_N, M_GAS_T0, X_V, initial_mode
from valve_actuator.model.valve_train import gas_force


def _series_stiffness(p) -> float:
    """The chain from the valve to the locked bevel pair, each spring referred to the valve (written out here)."""
    lam, rho = p.b_r / p.a_r, p.r_g2 / p.r_g1
    springs = [p.K_rr, p.K_lr / lam**2, p.K_p / lam**2, p.K_l / lam**2, p.K_c / (lam * p.r_g1) ** 2,
               p.K_g2 * rho**2 / (lam * p.r_g1) ** 2]
    return 1.0 / sum(1.0 / k for k in springs)


def test_the_table_is_linear_between_knots_and_zero_outside():
    m = initial_mode()
    m[M_GAS_T0], m[M_GAS_DT], m[M_GAS_N] = 1.0, 0.5, 3
    m[M_GAS_F : M_GAS_F + 3] = (-100.0, 50.0, 10.0)
    assert gas_force(m, 0.99) == 0.0 and gas_force(m, 2.01) == 0.0
    assert gas_force(m, 1.25) == pytest.approx(-25.0, rel=1e-12)  # half way between the first two knots
    assert gas_force(m, 2.0) == pytest.approx(10.0, rel=1e-12)
    m[M_GAS_N] = 1
    assert gas_force(m, 1.0) == 0.0  # one knot is no table


@pytest.mark.parametrize("solver", ["fast", "rk4"])
def test_a_constant_force_moves_the_held_valve_by_F_over_k(solver):
    """Held (clutch locked) the train is linear: a force F on the head moves the valve by F/(k_s + K_v)."""
    p = load_parameters()
    F = -100.0  # N, a third of the blowdown force at 2000 rpm full load: the slider stays held
    runs = {}
    for force in (0.0, F):
        sim = Simulator(p, solver=solver, record=True)
        ctl = ValveEventController(ValveCommand(10e-3, 1e-3, 1.0))
        sim.run(8e-3, ctl)
        assert ctl.phase == "holding"
        if force:
            sim.m[M_GAS_T0], sim.m[M_GAS_DT], sim.m[M_GAS_N] = 8e-3, 1.0, 2
            sim.m[M_GAS_F], sim.m[M_GAS_F + 1] = force, force
        runs[force] = sim.run(40e-3, ctl)
    g = np.linspace(30e-3, 40e-3, 201)  # the last 10 ms, where the hold still rings by +-4 % of the shift
    shift = np.interp(g, runs[F].t_s, runs[F].x[:, X_V]) - np.interp(g, runs[0.0].t_s, runs[0.0].x[:, X_V])
    expected = F / (_series_stiffness(p) + p.K_v)  # -75.5 um
    # the mean over 10 ms of the decaying ringing: within 1 % (measured 0.09 %)
    assert shift.mean() == pytest.approx(expected, rel=1e-2)


def _core(trace=None, voltage_V=1000.0) -> ActuatorCore:
    core = ActuatorCore(voltage_V=voltage_V, cylinder_phase_deg=0.0)
    core.timeline.add(0.0, 0.0, [(0.0, 2000.0)])
    core.set_gas_force(trace)
    core.add_events([ValveEventCommand(cycle=0, open_local_deg=137.0, close_local_deg=371.0, open_crank_deg=137.0,
                                       close_crank_deg=371.0, lift_m=10e-3)])
    return core


def _blowdown(peak_N: float) -> GasForceTrace:
    """A force like the exhaust's at full load: peak_N up to 3 deg after the opening (137 deg local = 857
    in the window), falling to zero by the window's end (idealised; the engine sends its model's own)."""
    a = np.arange(180.0, 901.0, 1.0)
    f = peak_N * np.clip((900.0 - a) / 40.0, 0.0, 1.0)
    f[a < 600.0] = 0.0  # the exhaust stroke and intake: no force to speak of
    return GasForceTrace(window_cycle=-1, start_local_deg=180.0, step_deg=1.0, force_N=f)


def test_a_zero_force_changes_nothing_bit_for_bit():
    a, b = _core(None), _core(GasForceTrace(-1, 180.0, 1.0, np.zeros(721)))
    oa, ob = a.do_step(0.04), b.do_step(0.04)
    assert np.array_equal(oa.lift_m, ob.lift_m) and np.array_equal(oa.voltage_V, ob.voltage_V)
    ra, rb = oa.reports[0].model_dump(), ob.reports[0].model_dump()
    assert rb.pop("gas_force_at_open_N") == 0.0 and rb.pop("gas_window_cycle") == -1
    ra.pop("gas_force_at_open_N"), ra.pop("gas_window_cycle")
    assert ra == rb


def test_the_exhaust_opens_against_blowdown_on_its_angle():
    free, loaded = _core(None), _core(_blowdown(-300.0))
    rf, rl = free.do_step(0.04).reports[0], loaded.do_step(0.04).reports[0]
    assert rl.status == ["ok"] and rl.gas_force_at_open_N == pytest.approx(-300.0, rel=1e-9)
    assert abs(rl.open_error_deg) <= 0.2  # the trials' tolerance: the core still hits its angle
    # it costs the drive: the valve opens against 300 N (measured +4 %); the figures differ at least
    assert rl.electrical_energy_J != rf.electrical_energy_J


def test_a_force_that_falls_late_opens_the_valve_late_and_says_why():
    core = _core(_blowdown(-3000.0), voltage_V=700.0)  # 3 kN: a cylinder at 38 bar on the 32 mm head
    (rep,) = core.do_step(0.04).reports
    assert "late_open" in rep.status and "against the gas force" in rep.note and rep.open_error_deg > 1.0


def test_an_opening_the_force_holds_shut_is_reported_not_failed():
    held = GasForceTrace(window_cycle=-1, start_local_deg=180.0, step_deg=1.0, force_N=np.full(721, -3000.0))
    core = _core(held, voltage_V=700.0)  # 3 kN all the time: the drive cannot pass 1 mm within 10 ms
    out = core.do_step(0.04)
    (rep,) = out.reports
    assert rep.status == ["gas_blocked"] and "not opened" in rep.note and "-3000 N" in rep.note
    assert rep.open_error_deg is None and rep.peak_lift_m == 0.0
    assert out.lift_m.max() < 1e-4  # the valve stayed on its seat (at most the force's own micro-lift)
    # and the next event runs
    core.add_events([ValveEventCommand(cycle=1, open_local_deg=137.0, close_local_deg=371.0, open_crank_deg=857.0,
                                       close_crank_deg=1091.0, lift_m=10e-3)])
    core.set_gas_force(None)
    nxt = core.do_step(0.1).reports[0]
    assert "gas_blocked" not in nxt.status and abs(nxt.open_error_deg) <= 0.2  # the trials' open tolerance


def test_a_bad_trace_is_refused():
    core = ActuatorCore()
    with pytest.raises(ValueError, match="two finite"):
        core.set_gas_force(GasForceTrace(0, 180.0, 1.0, np.array([1.0, np.nan])))
