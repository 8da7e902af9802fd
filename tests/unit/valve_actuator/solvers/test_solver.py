"""The reference RK4 with located events: order of accuracy, and events found, not rounded to the step."""

from __future__ import annotations

import numpy as np
import pytest

from valve_actuator.control.drive import SWITCH_STROKE_M, SquareWave
from valve_actuator.control.hybrid import Simulator
from valve_actuator.solvers.rk4 import advance, first_triggered
from valve_actuator.solvers.status import Status
from valve_actuator.model.state import N_EVENT, N_STATE, SENSE_LITERAL, X_RA, XD_RA, initial_mode


def integrate(c, m, x0, dt, t_end):
    x = x0.copy()
    n = int(round(t_end / dt)) + 8
    buf_t, buf_x = np.empty(n), np.empty((n, N_STATE))
    rows, t, status, ev = advance(0.0, x, t_end, dt, m, c, buf_t, buf_x, 0, 1e-12)
    assert status == Status.END and ev == -1
    return x, t, buf_t[:rows]


def test_rk4_is_fourth_order(c):
    """Self-convergence on the literal model (smooth, no events) from a small random state."""
    rng = np.random.default_rng(0)
    x0 = np.zeros(N_STATE)
    x0[10:] = rng.uniform(-1.0, 1.0, 10) * np.array([1e-5] * 3 + [1e-4] * 2 + [1e-5] * 5)
    m = initial_mode(sense=SENSE_LITERAL)
    T = 20e-6  # s: 100-3200 steps; the fastest eigenvalue (5e6 1/s) times dt stays <= 1, the asymptotic range
    ref, _, _ = integrate(c, m, x0, 6.25e-9, T)
    errors = [np.abs(integrate(c, m, x0, dt, T)[0] - ref)[10:].max() for dt in (2e-7, 1e-7, 5e-8)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    # 3.8-4.3: classical RK4 halving the step divides the error by 16 (order 4); the reference's
    # own error (1/256 of the finest) and higher-order terms move the observed order by < 0.1.
    assert np.all((orders > 3.8) & (orders < 4.3)), orders


def test_advance_lands_on_t_end(c):
    m = initial_mode(sense=SENSE_LITERAL)
    x, t, ts = integrate(c, m, np.zeros(N_STATE), 3e-7, 1e-5)  # 1e-5 is not a multiple of 3e-7
    assert t == 1e-5 and ts[-1] == 1e-5
    # every step but the last is dt long (1e-18 s: round-off of summing ~30 steps near 1e-5 s)
    assert np.all(np.abs(np.diff(ts[:-1]) - 3e-7) < 1e-18)


def test_first_triggered_respects_direction():
    g0 = np.array([-1.0, 1.0, -1.0, 1.0])
    g1 = np.array([1.0, -1.0, 1.0, -1.0])
    assert first_triggered(g0, g1, np.array([0.0, 0.0, 1.0, 0.0])) == 2  # rising, armed
    assert first_triggered(g0, g1, np.array([-1.0, 0.0, 0.0, 0.0])) == -1  # rising but armed for falling
    assert first_triggered(g0, g1, np.array([0.0, -1.0, 0.0, -1.0])) == 1  # first of two falling
    assert first_triggered(g0, g1, np.zeros(4)) == -1  # inactive
    assert N_EVENT == 9


@pytest.fixture(scope="module")
def square_wave_run(params):
    sim = Simulator(params)
    drive = SquareWave(1000.0)
    drive.start(sim)
    traj = sim.run(6e-3, drive)
    return sim, traj


def test_switch_events_are_located_at_the_switching_stroke(square_wave_run):
    sim, traj = square_wave_run
    switches = traj.events_named("drive_switch")
    assert len(switches) >= 3
    signs = []
    for ev in switches:
        (rows,) = np.nonzero(traj.t_s == ev.t_s)  # the trajectory has a sample exactly at the event
        assert rows.size == 1
        i = rows[0]
        x_ra, xd_ra = traj.x[i, X_RA], traj.x[i, XD_RA]
        # Bisection brackets the crossing to t_tol = 1e-12 s and the sample is the bracket's end,
        # so |x_ra| - 0.4 mm is in [0, |xd_ra| t_tol]: ~1e-12 m at ~1 m/s (plus 1e-18 m round-off).
        # A switch rounded to the 5e-7 s step would be off by up to |xd_ra| dt ~ 1e-6 m.
        assert 0.0 <= abs(x_ra) - SWITCH_STROKE_M <= abs(xd_ra) * sim.t_tol + 1e-18
        signs.append(np.sign(x_ra))
    assert all(a == -b for a, b in zip(signs, signs[1:]))  # alternating sides of the stroke


def test_switch_events_end_a_shortened_step(square_wave_run):
    """The step that ends at an event is cut short to the crossing, not taken whole."""
    sim, traj = square_wave_run
    for ev in traj.events_named("drive_switch"):
        i = int(np.flatnonzero(traj.t_s == ev.t_s)[0])
        h = traj.t_s[i] - traj.t_s[i - 1]
        # 1e-6 of a step is far above the round-off of times near 1e-3 s (~1e-19 s = 2e-13 dt)
        assert 1e-6 * sim.dt < h < (1.0 - 1e-6) * sim.dt
