"""The cam-driven valve train of Section 4 (M_SOURCE = 1): cam profile, quasi-static ratio, and the
dynamic response against an independent solution of Eqs. (12)-(16)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from valve_actuator.model.cam import cam_lift, rpm_to_rad_s
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.rhs import rhs
from valve_actuator.model.state import (
    M_CAM_L,
    M_CAM_OMEGA,
    M_CAM_T0,
    M_CAM_TH0C,
    M_SEATED,
    M_SENSE,
    N_STATE,
    SENSE_DRIVE,
    X_L,
    X_LR,
    X_P,
    X_V,
    XD_L,
    XD_LR,
    XD_P,
    XD_V,
    initial_mode,
)

VALVE_TRAIN = [XD_L, XD_P, XD_LR, XD_V, X_L, X_P, X_LR, X_V]  # the states that move in cam mode


def cam_profile(theta, L, theta_0c):
    """Section 4: x_c = L/pi [pi u - 0.5 sin(2 pi u)], u = theta/theta_0c on the rise, mirrored fall."""
    theta = np.asarray(theta, dtype=float)
    th = np.where(theta > theta_0c, 2.0 * theta_0c - theta, theta)
    u = th / theta_0c
    x = L / np.pi * (np.pi * u - 0.5 * np.sin(2.0 * np.pi * u))
    return np.where((theta <= 0.0) | (theta >= 2.0 * theta_0c), 0.0, x)


def cam_mode(p, rpm, t0=0.0):
    m = initial_mode(source=1)  # sense SENSE_DRIVE: the seat is active
    assert m[M_SEATED] == 1.0 and m[M_SENSE] == SENSE_DRIVE  # start seated, seat law active
    m[M_CAM_T0] = t0
    m[M_CAM_OMEGA] = rpm_to_rad_s(rpm)
    m[M_CAM_L] = p.L
    m[M_CAM_TH0C] = p.theta_0c
    return m


def valve_train_matrices(p):
    """Independent state matrix of Eqs. (12)-(16) for y = (xd_l, xd_p, xd_lr, xd_v, x_l, x_p, x_lr, x_v).

    Ideal rocker x_rr = lam x_lr; Eq. (16) with C_rr on velocities (as Appendix A rows 9-10);
    cam input K_c (x_c - x_l) on the lifter (Eq. 12). Returns (A, b) with ydot = A y + b x_c(t).
    """
    lam = p.b_r / p.a_r
    M = np.diag([p.m_l, p.m_p, p.m_lr, p.m_v])
    K = np.array([
        [p.K_c + p.K_p, -p.K_p, 0.0, 0.0],
        [-p.K_p, p.K_p + p.K_lr, -p.K_lr, 0.0],
        [0.0, -p.K_lr, p.K_lr + lam**2 * p.K_rr, -lam * p.K_rr],
        [0.0, 0.0, -lam * p.K_rr, p.K_rr + p.K_v],
    ])
    C = np.array([
        [p.C_p, -p.C_p, 0.0, 0.0],
        [-p.C_p, p.C_p + p.C_lr, -p.C_lr, 0.0],
        [0.0, -p.C_lr, p.C_lr + lam**2 * p.C_rr, -lam * p.C_rr],
        [0.0, 0.0, -lam * p.C_rr, p.C_rr],
    ])
    Minv = np.linalg.inv(M)
    A = np.block([[-Minv @ C, -Minv @ K], [np.eye(4), np.zeros((4, 4))]])
    b = np.zeros(8)
    b[0] = p.K_c / p.m_l
    return A, b


# --- cam profile -----------------------------------------------------------------------------


def test_cam_profile_closed_form(params):
    theta = np.linspace(-0.5, 2.0 * math.pi + 0.5, 2001)
    got = np.array([cam_lift(t, params.L, params.theta_0c) for t in theta])
    # atol=1e-15 m: the same formula in numpy; round-off of terms of size L = 8 mm is ~1e-18 m.
    assert_allclose(got, cam_profile(theta, params.L, params.theta_0c), rtol=0.0, atol=1e-15)


def test_cam_profile_landmarks(params):
    L, th0 = params.L, params.theta_0c
    # atol=1e-17 m: sin(2 pi) and sin(pi) are ~1e-16, times L/(2 pi); round-off of 8 mm is 1e-18 m.
    assert_allclose(cam_lift(th0, L, th0), L, atol=1e-17)  # full lift L at the end of the rise
    assert_allclose(cam_lift(th0 / 2, L, th0), L / 2, atol=1e-17)  # half lift at mid-rise (odd symmetry)
    assert cam_lift(0.0, L, th0) == 0.0 and cam_lift(2 * th0, L, th0) == 0.0
    for th in (0.3, 1.1, 2.9):  # mirrored fall
        assert_allclose(cam_lift(2 * th0 - th, L, th0), cam_lift(th, L, th0), rtol=1e-14)  # round-off only


def test_rpm_to_rad_s():
    # 1000 RPM = 104.72 rad/s: the 180 deg rise takes pi/omega = 30 ms (Section 4, Fig. 11).
    assert_allclose(math.pi / rpm_to_rad_s(1000.0), 0.03, rtol=1e-14)  # round-off only


def test_cam_mode_rhs_is_the_independent_matrix(params, c):
    """In cam mode (valve off its seat) rhs restricted to the valve train is A y + b x_c(t)."""
    A, b = valve_train_matrices(params)
    m = cam_mode(params, 1000.0, t0=-0.01)  # 10 ms into the event: x_c(0) is well inside the rise
    m[M_SEATED] = 0.0
    rng = np.random.default_rng(3)
    x = np.zeros(N_STATE)
    x[VALVE_TRAIN] = rng.uniform(-1.0, 1.0, 8) * np.array([1e-2] * 4 + [1e-3] * 4)
    out = np.empty(N_STATE)
    rhs(0.0, x, m, c, out)
    x_c = float(cam_profile(rpm_to_rad_s(1000.0) * 0.01, params.L, params.theta_0c))
    expected = A @ x[VALVE_TRAIN] + b * x_c
    # atol=1e-9 of the largest term |A||y| + |b| x_c (~1e9 m/s^2): differences of stiff spring
    # forces lose ~1e-15 relative; a wrong coefficient would be off by >1e-3 relative.
    scale = np.abs(A) @ np.abs(x[VALVE_TRAIN]) + np.abs(b) * x_c
    assert_allclose(out[VALVE_TRAIN], expected, rtol=0.0, atol=1e-9 * scale.max())
    others = [i for i in range(N_STATE) if i not in VALVE_TRAIN]
    assert np.all(out[others] == 0.0)  # units 1-3 stand still in cam mode


# --- quasi-static ratio at 10 RPM ------------------------------------------------------------


def static_ratio(p):
    """x_v/x_l at rest: springs K_rr, K_lr, K_p in the chain carry the valve spring K_v x_v.

    x_l = x_v [ (1 + K_v/K_rr)/lam + lam K_v/K_lr + lam K_v/K_p ], lam = b_r/a_r (see test_valve_train).
    """
    lam = p.b_r / p.a_r
    return 1.0 / ((1.0 + p.K_v / p.K_rr) / lam + lam * p.K_v / p.K_lr + lam * p.K_v / p.K_p)


DT_SLOW = 2e-5  # s


def test_rk4_is_stable_at_the_slow_step(params):
    """dt = 2e-5 s is inside RK4's stability region for every valve-train eigenvalue."""
    A, _b = valve_train_matrices(params)
    z = np.linalg.eigvals(A) * DT_SLOW
    growth = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    assert growth.max() < 1.0  # |R(z)| < 1: every mode decays (fastest |z| ~ 1.75, limit ~2.8 on the axis)


@pytest.fixture(scope="module")
def slow_run(params):
    sim = Simulator(params, mode=cam_mode(params, 10.0), dt_s=DT_SLOW)
    t_top = params.theta_0c / rpm_to_rad_s(10.0)  # 3 s
    return sim.run(0.97 * t_top)


def test_slow_cam_lifts_the_valve(slow_run, params):
    # near the top (x_c > 0.999 L at 97 % of the rise); the lifter lags the cam only by the K_c
    # compliance (~0.14 mm, 1.7 % of L)
    assert slow_run["x_l"][-1] > 0.95 * params.L
    assert [e.name for e in slow_run.events] == ["seat_liftoff"]  # lifts off once, never returns


def test_quasi_static_valve_lifter_ratio(params, slow_run):
    x_l, x_v = slow_run["x_l"], slow_run["x_v"]
    sel = x_l > 1e-3  # above 1 mm lift: start transients (slowest mode decays at 18 1/s) are gone
    assert sel.sum() > 1000
    ratio = x_v[sel] / x_l[sel]
    # rtol=1e-4: at 10 RPM inertia forces are m*x_c'' <~ 0.3 kg * 6e-3 m/s^2 ~ 2e-3 N and damper
    # forces C*(relative velocity) <~ 66.5 N s/m * 1e-4 m/s ~ 7e-3 N, against >= 150 N of spring
    # force above 1 mm; the quasi-static error is thus < 1e-4 of the ratio.
    assert_allclose(ratio, static_ratio(params), rtol=1e-4)
    # The closed form is 1.933: compliance puts it 3.4 % below the rigid-lever b_r/a_r = 2
    # (K_v/K_p alone is 1.3 %), so "within 1 % of 2" does not hold for Table 1.
    lam = params.b_r / params.a_r
    assert 0.96 * lam < ratio.min() and ratio.max() < lam


def test_quasi_static_lifter_follows_cam(params, slow_run):
    """K_c (x_c - x_l) carries the push-rod force lam K_v x_v at rest (Eq. 12 with rates 0)."""
    omega = rpm_to_rad_s(10.0)
    sel = slow_run["x_l"] > 1e-3
    x_c = cam_profile(omega * slow_run.t_s[sel], params.L, params.theta_0c)
    lam = params.b_r / params.a_r
    expected = x_c - lam * params.K_v * slow_run["x_v"][sel] / params.K_c
    # atol=1e-8 m (1e-6 of the 8 mm lift): the quasi-static force error above (< 1e-2 N) over
    # K_c = 1.75e7 N/m is < 1e-9 m; the lifter's lag behind the cam itself is ~0.14 mm.
    assert_allclose(slow_run["x_l"][sel], expected, rtol=0.0, atol=1e-8)


# --- dynamic response at 1000 RPM vs an independent solve -------------------------------------


@pytest.fixture(scope="module")
def event_1000rpm(params):
    sim = Simulator(params, mode=cam_mode(params, 1000.0), dt_s=5e-7)
    return sim.run(0.062)


@pytest.fixture(scope="module")
def reference_1000rpm(params, event_1000rpm):
    """solve_ivp (DOP853, rtol 1e-11) of the independent Eqs. (12)-(16) from rest, valve free from t = 0."""
    A, b = valve_train_matrices(params)
    omega = rpm_to_rad_s(1000.0)
    t_top = params.theta_0c / omega
    t_end = 0.06

    def f(t, y):
        return A @ y + b * float(cam_profile(omega * t, params.L, params.theta_0c))

    kw = dict(method="DOP853", rtol=1e-11, atol=1e-15, dense_output=True)
    # split at the top of the cam: its jerk jumps there (and at 0, 2 theta_0c)
    rise = solve_ivp(f, (0.0, t_top), np.zeros(8), **kw)
    fall = solve_ivp(f, (t_top, t_end), rise.y[:, -1], **kw)
    assert rise.success and fall.success

    def y(t):
        t = np.asarray(t)
        return np.where(t <= t_top, rise.sol(np.minimum(t, t_top)), fall.sol(np.maximum(t, t_top)))

    return y


def test_valve_off_seat_over_the_event(event_1000rpm):
    names = [e.name for e in event_1000rpm.events]
    assert names[0] == "seat_liftoff" and event_1000rpm.events[0].t_s < 1e-6  # lifts off at once
    assert "seat_impact" in names


def test_cam_event_matches_independent_solution(event_1000rpm, reference_1000rpm):
    traj = event_1000rpm
    t_impact = traj.events_named("seat_impact")[0].t_s
    sel = traj.t_s < t_impact  # while the valve is off its seat (and before the first impact)
    assert traj.t_s[sel][-1] > 0.055  # that covers the whole rise and fall
    ref = reference_1000rpm(traj.t_s[sel])
    # atol=1e-9 m (1e-7 of the 15 mm peak): the RK4 error at dt = 5e-7 s on these modes is
    # (omega dt)^4-small (omega dt <= 0.044), the reference is good to ~1e-12 m; a 1 % error in any
    # spring would move x_v by >1e-6 m (e.g. K_p: 1.3e-4 of the lift).
    assert_allclose(traj["x_v"][sel], ref[7], rtol=0.0, atol=1e-9)
    assert_allclose(traj["x_l"][sel], ref[4], rtol=0.0, atol=1e-9)  # same reason, x_l ~ 7.9 mm peak
    assert traj["x_v"][sel].max() > 0.015  # the valve does lift about 2 x 8 mm


def test_cam_event_seat_impact_time(event_1000rpm, reference_1000rpm):
    """The first seat impact is where the independent x_v crosses zero on the way down."""
    traj = event_1000rpm
    impact = traj.events_named("seat_impact")[0]
    t_ref = brentq(lambda t: float(reference_1000rpm(t)[7]), 0.05, 0.06, xtol=1e-15)
    v_ref = float(reference_1000rpm(t_ref)[3])
    # x_v agrees to within 1e-9 m (previous test) and crosses zero at |xd_v| ~ 2.6 mm/s, so the
    # crossing times agree to 1e-9 m / |xd_v| ~ 4e-7 s; a step-rounded event would be off by up to dt.
    assert abs(impact.t_s - t_ref) < 1e-9 / abs(v_ref)
    # atol=1e-6 m/s (4e-4 of the 2.6 mm/s impact speed): the velocity error is the 1e-9 m position
    # budget times the rate of the motion carrying it (the cam-following motion, <~ 1e3 1/s).
    assert_allclose(impact.value, v_ref, rtol=0.0, atol=1e-6)
