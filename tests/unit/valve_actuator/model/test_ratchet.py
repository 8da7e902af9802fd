"""The double-pawl ratchet: contact torques, and that the wheel never turns backward under drive.

The literal model of the paper (Eq. 10: a two-way spring between crank and wheel) is the
contrast: its wheel follows the crank back on every return stroke.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from valve_actuator.control.drive import SWITCH_STROKE_M, SquareWave
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.ratchet import pawl_state, pawl_torques
from valve_actuator.model.slider_crank import crank_kinematics
from valve_actuator.model.state import (
    CONTACT_FREE,
    CONTACT_SLIP,
    M_CONTACT,
    M_ETA0,
    M_PAWL,
    M_THRA0,
    SENSE_DRIVE,
    SENSE_LITERAL,
    X_RA,
    initial_mode,
)

V_DRIVE = 1000.0  # V, the square-wave amplitude (drive.DEFAULT_VOLTAGE_V)
T_RUN = 6e-3  # s


# --- contact law ---------------------------------------------------------------------------


def test_literal_pawl_is_the_paper_spring(c):
    """SENSE_LITERAL: tau = K_g1(theta_ra - theta_0 - theta_g1) + C_g1(f_1 xd_ra - thd_g1), Eqs. (10)-(11a)."""
    m = initial_mode(sense=SENSE_LITERAL)
    theta_ra, f_1, _f2, _S = crank_kinematics(c, 2e-4)
    xd, th, thd = 0.3, 1e-3, -2.0
    tau = c.K_g1 * (theta_ra - c.theta_0 - th) + c.C_g1 * (f_1 * xd - thd)
    wheel, M_ra, delta, tau_out = pawl_torques(c, m, theta_ra, f_1, xd, th, thd)
    # rtol=1e-13: the same two-term sum; round-off only.
    assert_allclose([wheel, M_ra, tau_out], [tau, -tau, tau], rtol=1e-13)
    assert_allclose(delta, theta_ra - c.theta_0 - th, rtol=1e-13)  # same reason


@pytest.mark.parametrize("pawl", [1.0, -1.0])
def test_drive_pawl_advances_and_resists_on_both_strokes(c, pawl):
    """The engaged pawl's tip advances whichever way the slider moves; the contact pushes the wheel
    forward and takes power from the slider (Section 2.2: both strokes turn the wheel CW)."""
    m = initial_mode(sense=SENSE_DRIVE)
    m[M_CONTACT] = CONTACT_SLIP
    m[M_PAWL] = pawl
    theta_anchor = crank_kinematics(c, 0.0)[0]
    m[M_ETA0], m[M_THRA0] = 0.01, theta_anchor
    xd = pawl * 0.5  # m/s, slider moving in the engaged pawl's direction
    x_ra = pawl * 1e-4  # m, slider moved 0.1 mm that way from the anchor
    theta_ra, f_1, _f2, _S = crank_kinematics(c, x_ra)
    eta, etad = pawl_state(c, m, theta_ra, f_1, xd)
    assert eta > 0.01 and etad > 0.0  # the tip moved forward on this stroke
    th_g1, thd_g1 = 0.01, 0.0  # wheel where the tip was anchored, at rest
    wheel, M_ra, delta, tau = pawl_torques(c, m, theta_ra, f_1, xd, th_g1, thd_g1)
    assert delta > 0.0 and tau > 0.0 and wheel > 0.0
    assert M_ra * f_1 * xd < 0.0  # crank torque opposes the slider: power flows slider -> wheel


def test_free_pawl_transmits_nothing(c):
    m = initial_mode(sense=SENSE_DRIVE)
    m[M_CONTACT] = CONTACT_FREE
    theta_ra, f_1, _f2, _S = crank_kinematics(c, 3e-4)
    assert pawl_torques(c, m, theta_ra, f_1, 0.7, -0.2, 5.0) == (0.0, 0.0, 0.0, 0.0)


# --- no backward turn under the square-wave drive --------------------------------------------


def backswing(theta):
    """Largest drop of theta below its running maximum, rad."""
    return float(np.max(np.maximum.accumulate(theta) - theta))


def square_wave_run(params, mode=None):
    sim = Simulator(params, mode=mode)
    drive = SquareWave(V_DRIVE)
    drive.start(sim)
    return sim.run(T_RUN, drive)


@pytest.fixture(scope="module")
def drive_run(params):
    return square_wave_run(params)


@pytest.fixture(scope="module")
def literal_run(params):
    return square_wave_run(params, initial_mode(sense=SENSE_LITERAL))


def elastic_bound(params, c, x_v_max):
    """tau_max/K_g1, rad: how far the wheel may give back elastically under the pawl.

    tau_max is twice (dynamic overshoot of a suddenly applied load) the larger of
    (a) the blocked PZT force F_v = A Y33 d33 V/d through the link lever (force / (b_m/a_m))
        and the crank (torque = force/f_1), at the smallest f_1 over |x_ra| <= 1 mm, and
    (b) the valve spring at the largest lift reached, K_v x_v, through the rocker (b_r/a_r),
        the pinion (radius r_g1, Eq. 11b-c) and the gear mesh (1/(r_g2/r_g1)).
    """
    F_v = params.A * params.Y33 * params.d33 * V_DRIVE / params.d
    f_1_min = min(crank_kinematics(c, x)[1] for x in np.linspace(-1e-3, 1e-3, 201))
    tau_drive = F_v / c.lever_m / f_1_min
    tau_valve = params.K_v * x_v_max * c.lever_r * params.r_g1 / c.ratio_g
    tau_max = 2.0 * max(tau_drive, tau_valve)
    return tau_max / params.K_g1


def test_drive_run_stays_in_the_bound_assumptions(drive_run):
    # the bound above takes f_1 over |x_ra| <= 1 mm
    assert np.abs(drive_run["x_ra"]).max() < 1e-3


def test_ratchet_never_turns_backward_under_drive(params, c, drive_run):
    bound = elastic_bound(params, c, drive_run["x_v"].max())
    # bound ~ 4e-3 rad (tau_max ~ 2 x 97 N m over K_g1 = 5e4 N m/rad), a fifth of one stroke's
    # angle; a ratchet that slips or turns back on the return stroke gives back a full stroke.
    assert backswing(drive_run["theta_g1"]) <= bound


def test_ratchet_advances_under_drive(c, drive_run):
    switches = drive_run.events_named("drive_switch")
    assert len(switches) >= 3  # several strokes within 6 ms
    # Between consecutive switches the slider crosses from one side's 0.4 mm to the other's:
    # >= 0.8 mm of slider travel, >= f_1 * 0.8 mm of rectified crank angle each. Half of that
    # (f_1 varies by 5 % over the stroke; the rest covers elastic lag and overrun losses) is a
    # conservative lower bound on the wheel's advance.
    f_1_min = min(crank_kinematics(c, x)[1] for x in np.linspace(-1e-3, 1e-3, 201))
    stroke_angle = f_1_min * 2 * SWITCH_STROKE_M
    assert drive_run["theta_g1"][-1] >= 0.5 * (len(switches) - 1) * stroke_angle
    assert drive_run["x_v"].max() > 5e-3  # and the advance reaches the valve (m; several mm)


def test_literal_model_fails_the_backswing_check(params, c, drive_run, literal_run):
    """The same drive on the paper's literal two-way spring (Eq. 10): the wheel follows the crank
    back by about the stroke angle, far more than any elastic deflection, so the no-backswing
    test above can fail."""
    assert len(literal_run.events_named("drive_switch")) >= 2  # the square wave does flip here too
    swing = backswing(literal_run["theta_g1"])
    bound = elastic_bound(params, c, max(drive_run["x_v"].max(), np.abs(literal_run["x_v"]).max()))
    # factor 3: not a marginal excess but a swing of several elastic bounds
    assert swing > 3.0 * bound
    # "by the stroke angle": the crank's swing f_1 * ptp(x_ra). 0.7-1.1: the wheel is tied to the
    # crank by K_g1 (a follower), f_1 varies by 5 % over the stroke, and the wheel lags and
    # overshoots the crank by its own dynamics; near 1 is the stroke angle, near 0 a ratchet.
    stroke_angle = crank_kinematics(c, 0.0)[1] * np.ptp(literal_run["x_ra"])
    assert 0.7 * stroke_angle <= swing <= 1.1 * stroke_angle


def test_literal_model_square_wave_switches(literal_run):
    """The square wave of Section 4 is a drive law, not a ratchet law: it flips in the literal mode too.

    (Regression: at commit de69826 event_functions computed drive_switch only when M_SENSE != 0, so
    in the literal mode the voltage stayed at +1000 V and x_ra ran to ~2.2 mm.)
    """
    switches = literal_run.events_named("drive_switch")
    assert len(switches) >= 2
    for ev in switches:
        i = int(np.flatnonzero(literal_run.t_s == ev.t_s)[0])
        # 1e-9 m: the switch is located by bisection to 1e-12 s at slider speeds of ~1 m/s (1e-12 m);
        # a literal run that never switches, or switches a step late, misses it by > 1e-7 m.
        assert abs(abs(literal_run.x[i, X_RA]) - SWITCH_STROKE_M) < 1e-9
