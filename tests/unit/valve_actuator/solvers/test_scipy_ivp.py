"""scipy solve_ivp baselines (valve_actuator.solvers.scipy_ivp): Radau and LSODA on the hybrid model.

They are other integrators, so they agree with the reference RK4 to their tolerance, not to
round-off: the lift within the fast solver's error (the figure their tolerances were chosen for,
RTOL in the module) and the events where the reference has them, each within a tolerance argued
below from what a wrong location would cost, with the measured figure beside it.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.valve_states import lifted_train
from valve_actuator.control.drive import ValveCommand, simulate_valve_event
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.state import (
    EVENT_NAMES,
    M_SEATED,
    M_V,
    N_STATE,
    SENSE_LITERAL,
    X_V,
    initial_mode,
)
from valve_actuator.solvers.rk4 import advance
from valve_actuator.solvers.scipy_ivp import METHODS, RTOL, advance_ivp
from valve_actuator.solvers.status import Status

SOLVERS = ("radau", "lsoda")

# The fast solver's largest lift error over whole 1000/6000 RPM cycles (benchmarks/actuator_speed.py:
# 0.395 um), which RTOL was chosen to stay within; over the 4 ms opening below the scipy baselines
# measured 0.144 um (Radau) and 0.145 um (LSODA).
LIFT_TOL_M = 0.4e-6


def test_tolerances_are_stated():
    assert set(METHODS.values()) == set(RTOL) and all(0.0 < r <= 1e-3 for r in RTOL.values())


@pytest.mark.parametrize("solver", SOLVERS)
def test_square_wave_switch_located_at_the_reference_time(c, solver):
    """Literal model driven at 1000 V from rest: one smooth stretch ends at the drive switch (|x_ra| = 0.4 mm).

    The reference finds it at 0.697 ms to 1e-12 s of its own trajectory. solve_ivp finds it by brentq
    on its dense output; its time differs by the trajectories' difference in x_ra (set by RTOL)
    over the slider speed there: measured 4.6 ns (Radau) and 8.5 ns (LSODA). Tolerance 100 ns:
    about 10x that, and far below what a wrong location would give (the end of the step that
    crossed instead of the root: Radau's steps here are 4-30 us, LSODA's median 3 us; a missed
    switch: the stroke goes on for another ~100 us).
    """
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_V] = 1000.0
    buf_t, buf_x = np.empty(8000), np.empty((8000, N_STATE))
    x_ref = np.zeros(N_STATE)
    n, t_ref, status, ev = advance(0.0, x_ref, 3e-3, 5e-7, m.copy(), c, buf_t, buf_x, 0, 1e-12)
    assert status == Status.EVENT and EVENT_NAMES[ev] == "drive_switch"
    x = np.zeros(N_STATE)
    n, t, status, ev = advance_ivp(METHODS[solver], 0.0, x, 3e-3, m.copy(), c, buf_t, buf_x, 0)
    assert status == Status.EVENT and EVENT_NAMES[ev] == "drive_switch"
    assert abs(t - t_ref) <= 100e-9, (t, t_ref)
    assert buf_t[n - 1] == t and np.array_equal(buf_x[n - 1], x)  # the stretch ends on the event, x in place
    assert abs(x[12]) - 0.4e-3 > 0.0  # just past the crossing, as the reference leaves it
    assert abs(x[12] - x_ref[12]) <= 1e-9  # the slider there, within 1 nm (measured 4e-13 m)


@pytest.mark.parametrize("solver", SOLVERS)
def test_seat_impact_located_at_the_reference_time(params, c, solver):
    """A valve falling onto its seat at 5 m/s, 0.1 mm up: the first impact at 20.0 us, then the bounce.

    Tolerance 1 ns on the impact time and 1e-6 on the seating velocity: at 5 m/s a nanosecond is 5 nm of
    valve travel, far more than these solvers err over 20 us of free flight (measured: 0.6 ps and
    4e-9 relative, both); locating on a step end instead of the root would be off by up to a step
    (median 7 us Radau, 0.75 us LSODA here).
    """
    runs = {}
    for s in ("rk4", solver):
        sim = Simulator(params, x0=lifted_train(c, 0.1e-3, -5.0), solver=s)
        sim.m[M_SEATED] = 0.0
        runs[s] = sim.run(0.2e-3)
    ref = runs["rk4"].events_named("seat_impact")
    got = runs[solver].events_named("seat_impact")
    assert len(ref) >= 2 and len(got) == len(ref)
    assert abs(got[0].t_s - ref[0].t_s) <= 1e-9
    assert got[0].value == pytest.approx(ref[0].value, rel=1e-6)
    # the bounce, after the restitution and the train's ringing: within 20 ns (measured 0.2 ns Radau, 2 ns LSODA)
    assert abs(got[1].t_s - ref[1].t_s) <= 20e-9


@pytest.mark.parametrize("solver", SOLVERS)
def test_rest_on_the_seat_stays_at_rest(params, solver):
    """At rest on the seat with no voltage the lift-off force is exactly 0: solve_ivp would call a zero a
    crossing (g <= 0 <= g_new), the reference does not; the TINY shift makes them agree: no event."""
    sim = Simulator(params, solver=solver)
    tr = sim.run(1e-3)
    assert tr.events == [] and np.all(sim.x == 0.0) and sim.t == pytest.approx(1e-3, abs=1e-15)


@pytest.mark.parametrize("solver", SOLVERS)
def test_valve_opening_matches_the_reference(params, solver):
    """4 ms of a 10 mm opening through the hybrid loop (transitions and controller between restarts).

    Lift within LIFT_TOL_M at every sample; the controller's drive switches (the square wave that
    sets every stroke) one for one, each within 100 ns of the reference (measured 5 ns Radau,
    10 ns LSODA); the hold begins (the settled-lift level, a slow crossing) within 300 ns (measured
    36 ns and 34 ns). A step-end location would be off by up to a step (median 25 us Radau, 3 us LSODA).
    """
    cmd = ValveCommand(10e-3, 0.0, 0.03)
    ref = simulate_valve_event(cmd, 0.004, params=params, solver="rk4")
    got = simulate_valve_event(cmd, 0.004, params=params, solver=solver)
    r, g = ref.trajectory, got.trajectory
    assert [p for _t, p in got.phases] == [p for _t, p in ref.phases] == ["opening", "holding"]
    assert abs(got.phases[1][0] - ref.phases[1][0]) <= 300e-9
    dev = np.abs(g.x[:, X_V] - np.interp(g.t_s, r.t_s, r.x[:, X_V]))
    assert dev.max() <= LIFT_TOL_M, dev.max()
    assert g.x[:, X_V].max() == pytest.approx(r.x[:, X_V].max(), abs=LIFT_TOL_M)
    sw_r, sw_g = r.events_named("drive_switch"), g.events_named("drive_switch")
    assert len(sw_r) >= 4 and len(sw_g) == len(sw_r)
    assert max(abs(a.t_s - b.t_s) for a, b in zip(sw_g, sw_r)) <= 100e-9
    assert len(g.t_s) < len(r.t_s) / 2  # adaptive steps: fewer samples than the fixed 0.5 us


def test_full_buffer_is_returned_and_resumed(c):
    """Five rows of room: the stretch stops at the fifth step end with BUFFER_FULL, x and t there."""
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_V] = 1000.0
    buf_t, buf_x = np.empty(5), np.empty((5, N_STATE))
    x = np.zeros(N_STATE)
    n, t, status, ev = advance_ivp("LSODA", 0.0, x, 3e-3, m, c, buf_t, buf_x, 0)
    assert (n, status, ev) == (5, Status.BUFFER_FULL, -1)
    assert t == buf_t[4] and np.array_equal(x, buf_x[4]) and np.all(np.diff(buf_t) > 0.0)
