"""The commanded valve event (open, hold, close) and its convergence in the step size."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from valve_actuator.control.drive import ValveCommand, crossing_times, simulate_valve_event
from valve_actuator.model.state import X_V

COMMAND = ValveCommand(lift_m=10e-3, t_open_s=0.0, t_close_s=0.008)
T_END = 0.03  # s


@pytest.fixture(scope="module")
def events(params):
    return {dt: simulate_valve_event(COMMAND, t_end_s=T_END, params=params, dt_s=dt) for dt in (5e-7, 2.5e-7)}


def test_event_reaches_target_and_seats(events):
    for r in events.values():
        assert r.t_target_s < COMMAND.t_close_s  # opened to 10 mm before the close command
        assert r.peak_lift_m >= COMMAND.lift_m
        assert COMMAND.t_close_s < r.t_seated_s < T_END  # and closed again within the run
        assert [name for _t, name in r.phases] == ["opening", "holding", "closing", "closed"]


def test_lift_trace_converges_in_dt(events):
    coarse, fine = events[5e-7], events[2.5e-7]
    grid = np.linspace(0.0, T_END, 30001)  # 1 us spacing
    x_c = np.interp(grid, coarse.trajectory.t_s, coarse.trajectory.x[:, X_V])
    x_f = np.interp(grid, fine.trajectory.t_s, fine.trajectory.x[:, X_V])
    # atol=1e-8 m (10 nm, 1e-6 of the 10 mm lift): RK4's dt^4 error is sub-nanometre at these
    # steps, and linear interpolation of the 5e-7 s samples adds h^2/8 |xdd_v| <~ 6e-10 m
    # (|xdd_v| <~ 2e4 m/s^2 between impacts). A step-dependent event decision would shift the
    # trace by a whole ratchet stroke (~2 mm of lift).
    assert_allclose(x_c, x_f, rtol=0.0, atol=1e-8)


def test_event_figures_converge_in_dt(events):
    coarse, fine = events[5e-7], events[2.5e-7]
    # atol=1e-9 s: events are located to t_tol = 1e-12 s; RK4 error moves them by far less than a
    # nanosecond, while an event rounded to the step would be off by up to dt = 5e-7 s.
    assert_allclose(coarse.t_target_s, fine.t_target_s, rtol=0.0, atol=1e-9)
    assert_allclose(coarse.t_seated_s, fine.t_seated_s, rtol=0.0, atol=1e-9)  # same reason
    # rtol=1e-6: the seating velocity (~0.5 m/s) is the velocity at a located event; its RK4 error
    # is of the same relative size as the lift trace's (1e-6 of 10 mm above).
    assert_allclose(coarse.seating_velocity_m_s, fine.seating_velocity_m_s, rtol=1e-6)
    assert coarse.seating_velocity_m_s < 0.0  # moving down onto the seat
    # 1 mm timing crossings, linear interpolation between samples: atol=1e-9 s (h^2/8 curvature
    # error over a lift slope of ~5 m/s is ~1e-10 s)
    assert_allclose(coarse.t_open_1mm_s, fine.t_open_1mm_s, rtol=0.0, atol=1e-9)
    assert_allclose(coarse.t_close_1mm_s, fine.t_close_1mm_s, rtol=0.0, atol=1e-9)


def test_crossing_times_of_a_triangle():
    t = np.linspace(0.0, 2.0, 2001)
    y = 1.0 - np.abs(t - 1.0)  # rises through 0.25 at t = 0.25, falls through it at t = 1.75
    up, down = crossing_times(t, y, 0.25)
    # atol=1e-12: linear interpolation of a piecewise-linear signal is exact up to round-off
    assert_allclose([up, down], [0.25, 1.75], rtol=0.0, atol=1e-12)
    assert all(math.isnan(v) for v in crossing_times(t, y, 2.0))  # never reached


@pytest.mark.parametrize(
    "kwargs",
    [dict(lift_m=0.0, t_open_s=0.0, t_close_s=1.0), dict(lift_m=1e-3, t_open_s=0.5, t_close_s=0.5),
     dict(lift_m=1e-3, t_open_s=0.0, t_close_s=1.0, voltage_V=-10.0)],
)
def test_invalid_commands_are_rejected(kwargs):
    with pytest.raises(ValueError):
        ValveCommand(**kwargs)


@pytest.mark.parametrize("dt_s", [1e-7, 1.25e-7, 3e-7])
def test_event_is_step_independent(dt_s: float) -> None:
    # Regression: at dt = 1e-7 s round-off once fired a spurious pawl_loss the instant the slider
    # broke away, and the free pawl never re-engaged (the valve never moved). Any step at or below
    # the paper's must give the same event; 1e-9 s is far below any timing that matters (a crank
    # degree at 6000 RPM is 28 us) and well above the 1e-12 s event bisection.
    ref = simulate_valve_event(ValveCommand(10e-3, 0.0, 0.008), 0.025)
    got = simulate_valve_event(ValveCommand(10e-3, 0.0, 0.008), 0.025, dt_s=dt_s)
    assert got.t_target_s == pytest.approx(ref.t_target_s, abs=1e-9)
    assert got.t_close_1mm_s == pytest.approx(ref.t_close_1mm_s, abs=1e-9)
    assert got.seating_velocity_m_s == pytest.approx(ref.seating_velocity_m_s, rel=1e-5)  # RK4 error
