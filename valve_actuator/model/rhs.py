"""The assembled model: Eqs. (2)-(16) as one right-hand side ``rhs(t, x, m, c, out)``.

``x`` is the state of Eq. (18) (see :mod:`valve_actuator.model.state`), ``m`` the mode vector (input
voltage u = v_a of Eq. (19), clutch, pawl and seat contact), ``c`` the :class:`Consts` tuple.
Between events the right-hand side is smooth; :func:`event_functions` gives the functions whose
zero crossings end a smooth stretch (pawl reversal, contact loss and engagement, stick release,
seat impact and lift-off, the square-wave switch and a watched lift level). What happens at an
event is decided in :mod:`valve_actuator.control.hybrid`.

With ``m[M_SENSE] = SENSE_LITERAL`` and the seat off, this is the paper's model as printed
(typos fixed, docs/model.md), whose Jacobian is checked against Appendix A.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit, jit_inline
from .cam import cam_lift
from .gears import gear_accels, mesh_torque
from .link import link_accel, slider_spring_force
from .pzt_stack import actuator_accel
from .ratchet import pawl_state, pawl_torques
from .slider_crank import crank_kinematics, slider_accel
from .valve_train import gas_force, valve_train_accels
from .state import (
    CONTACT_FREE,
    CONTACT_SLIP,
    CONTACT_STICK,
    E_ENGAGE,
    E_IMPACT,
    E_LEVEL,
    E_LIFTOFF,
    E_LOSS,
    E_REVERSAL,
    E_STICK_NEG,
    E_STICK_POS,
    E_SWITCH,
    M_CAM_L,
    M_CAM_OMEGA,
    M_CAM_T0,
    M_CAM_TH0C,
    M_CONTACT,
    M_LEVEL,
    M_LEVEL_DIR,
    M_LEVEL_SRC,
    M_HOLD_TH1,
    M_CLUTCH,
    M_CLUTCH_B,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_SOURCE,
    M_V,
    M_X_SWITCH,
    N_EVENT,
    N_STATE,
    SENSE_RELEASED,
)


# Falling contact functions fire a hair past zero, so that a contact just placed exactly at zero
# (a pawl anchored, a valve put on its seat) is not released again by round-off of 1e-15;
# both are far below anything physical (a 10 mm lift, 0.02 rad strokes, m/s velocities).
EPS_POSITION = 1e-12  # m or rad
EPS_VELOCITY = 1e-9  # m/s


@jit
def cam_input(m, t):
    """Cam lift x_c(t) driving Eq. (12) in the cam-driven configuration, m."""
    return cam_lift(m[M_CAM_OMEGA] * (t - m[M_CAM_T0]), m[M_CAM_L], m[M_CAM_TH0C])


NO_KINEMATICS = (0.0, 0.0, 0.0, 0.0)  # where the slider-crank plays no part (the cam drives the valve)


@jit
def rhs(t, x, m, c, out):
    """dX/dt of Eq. (17) into ``out``; returns nothing."""
    rhs_given(t, x, m, c, out, crank_kinematics(c, x[12]) if m[M_SOURCE] == 0.0 else NO_KINEMATICS)  # Eqs. (7)-(8)


@jit_inline
def rhs_given(t, x, m, c, out, kinematics):
    """:func:`rhs` with the slider-crank's (theta_ra, f_1, f_2, S) at x_ra = x[12] given (a caller that
    has them for this state already: the fast solver's event functions and right-hand side share them)."""
    xd_a, xd_m1, xd_ra, thd_g1, thd_g2, xd_c, xd_l, xd_p, xd_lr, xd_v = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9]
    x_a, x_m1, x_ra, th_g1, th_g2, x_c, x_l, x_p, x_lr, x_v = x[10], x[11], x[12], x[13], x[14], x[15], x[16], x[17], x[18], x[19]
    for i in range(20):
        out[i] = 0.0
    if m[M_SOURCE] == 0.0:
        # Units 1-3: stack, link, slider-crank with ratchet, gears, rack
        out[0] = actuator_accel(c, x_a, xd_a, x_m1, xd_m1, m[M_V])  # Eq. (4)
        out[1] = link_accel(c, x_a, xd_a, x_m1, xd_m1, x_ra, xd_ra)  # Eq. (5)
        theta_ra, f_1, f_2, S = kinematics  # Eqs. (7)-(8)
        tau_wheel, M_ra, delta, tau = pawl_torques(c, m, theta_ra, f_1, xd_ra, th_g1, thd_g1)
        if m[M_SENSE] != 0.0 and m[M_CONTACT] == CONTACT_STICK:
            out[2] = 0.0  # slider held by both pawls
        else:
            F_k = slider_spring_force(c, x_m1, xd_m1, x_ra, xd_ra)
            out[2] = slider_accel(c, F_k, xd_ra, f_1, f_2, S, M_ra)  # Eq. (9)
        F_lifter = c.K_l * (x_l - x_c) + c.C_l * (xd_l - xd_c)  # lifter on rack, Appendix A row 6
        out[3], out[4], out[5] = gear_accels(c, m, tau_wheel, th_g1, thd_g1, th_g2, thd_g2, x_c, xd_c, F_lifter)
        F_in = -F_lifter  # Eq. (12) with the rack x_c and K_l in place of the cam (docs/model.md M2)
    else:
        F_in = c.K_c * (cam_input(m, t) - x_l)  # Eq. (12), cam stiffness K_c
    seated = m[M_SEATED] != 0.0
    F_gas = 0.0 if seated else gas_force(m, t)  # a seated valve's gas force goes into the seat
    out[6], out[7], out[8], out[9] = valve_train_accels(c, F_in, x_l, xd_l, x_p, xd_p, x_lr, xd_lr, x_v, xd_v, seated, F_gas)
    for i in range(10):
        out[10 + i] = x[i]  # Eq. (17), lower block: rdot
    if m[M_SENSE] != 0.0 and m[M_CONTACT] == CONTACT_STICK:
        out[12] = 0.0
    if seated:
        out[19] = 0.0



@jit
def lift_force(c, x, m, t):
    """Upward force on a seated valve, N: positive means the rocker and the gas pull it off its seat."""
    return c.K_rr * c.lever_r * x[18] + c.C_rr * c.lever_r * x[8] + gas_force(m, t)  # Eq. (15) with x_v = xd_v = 0, plus the gas (A35)


@jit
def event_functions(t, x, m, c, g, direction):
    """Fill g (values) and direction (+1 rising, -1 falling, 0 inactive) for every event."""
    kinematics = crank_kinematics(c, x[12]) if m[M_SOURCE] == 0.0 and m[M_SENSE] != 0.0 else NO_KINEMATICS
    event_functions_given(t, x, m, c, g, direction, kinematics)


@jit_inline
def event_functions_given(t, x, m, c, g, direction, kinematics):
    """:func:`event_functions` with the slider-crank's (theta_ra, f_1, f_2, S) at x_ra = x[12] given."""
    for i in range(N_EVENT):
        g[i] = 0.0
        direction[i] = 0.0
    s = m[M_SENSE]
    if m[M_SOURCE] == 0.0 and s != 0.0:
        x_ra, xd_ra = x[12], x[2]
        theta_ra, f_1, f_2, S = kinematics
        contact = m[M_CONTACT]
        if contact == CONTACT_FREE:
            if s != SENSE_RELEASED:  # (released pawls are off the wheel: none can catch it)
                # a free pawl catches the wheel when its tip outruns it (drive) or the wheel outruns it (escape)
                tip_rate = f_1 * abs(xd_ra)
                g[E_ENGAGE] = s * (tip_rate - x[3])
                direction[E_ENGAGE] = 1.0
        else:
            tau_wheel, M_ra, delta, tau = pawl_torques(c, m, theta_ra, f_1, xd_ra, x[13], x[3])
            g[E_LOSS] = delta + EPS_POSITION
            direction[E_LOSS] = -1.0
            if contact == CONTACT_SLIP:
                g[E_REVERSAL] = m[M_PAWL] * xd_ra + EPS_VELOCITY
                direction[E_REVERSAL] = -1.0
            else:  # stick: release when the net slider force exceeds what a pawl holds, f_1 tau
                F_k = slider_spring_force(c, x[11], x[1], x_ra, 0.0)
                g[E_STICK_POS] = F_k - f_1 * tau
                g[E_STICK_NEG] = -F_k - f_1 * tau
                direction[E_STICK_POS] = 1.0
                direction[E_STICK_NEG] = 1.0
    v = m[M_V]
    if m[M_SOURCE] == 0.0 and v != 0.0:  # the square wave, in the literal model too
        g[E_SWITCH] = (1.0 if v > 0.0 else -1.0) * x[12] - m[M_X_SWITCH]
        direction[E_SWITCH] = 1.0
    if s != 0.0 or m[M_SOURCE] != 0.0:
        if m[M_SEATED] != 0.0:
            g[E_LIFTOFF] = lift_force(c, x, m, t)
            direction[E_LIFTOFF] = 1.0
        else:
            g[E_IMPACT] = x[19] + EPS_POSITION
            direction[E_IMPACT] = -1.0
    if m[M_LEVEL_DIR] != 0.0:
        if m[M_LEVEL_SRC] == 0.0:
            y = x[19]
        else:
            y = c.G_static * (m[M_CLUTCH] * x[13] + m[M_CLUTCH_B])
        g[E_LEVEL] = m[M_LEVEL_DIR] * (y - m[M_LEVEL])
        direction[E_LEVEL] = 1.0


def energy(c, x: np.ndarray, m: np.ndarray) -> float:
    """Mechanical energy stored in the train (kinetic + elastic), J; no input term."""
    xd, r = x[:10], x[10:]
    theta_ra, f_1, _f_2, _S = crank_kinematics(c, r[2])
    kinetic = 0.5 * (
        c.M_e * xd[0] ** 2 + c.m_m1 * xd[1] ** 2 + c.m_ra1 * xd[2] ** 2
        + c.m_ra2 * (c.r_ra * f_1 * xd[2]) ** 2 + c.I_g1 * xd[3] ** 2 + c.I_g2 * xd[4] ** 2
        + c.m_c * xd[5] ** 2 + c.m_l * xd[6] ** 2 + c.m_p * xd[7] ** 2 + c.m_lr * xd[8] ** 2 + c.m_v * xd[9] ** 2
    )
    x_m2 = c.lever_m * r[1]
    if m[M_SENSE] == 0.0:
        delta = theta_ra - c.theta_0 - r[3]
    elif m[M_CONTACT] == CONTACT_FREE:
        delta = 0.0
    else:
        eta, _ = pawl_state(c, m, theta_ra, f_1, xd[2])
        delta = m[M_SENSE] * (eta - r[3])
    beta_defl = mesh_deflection(c, m, r[3], r[4])
    elastic = 0.5 * (
        c.K_a * r[0] ** 2 + c.K_m * (r[1] - r[0]) ** 2 + c.K_ra * (r[2] - x_m2) ** 2 + c.K_g1 * delta**2
        + c.K_g2 * beta_defl**2 + c.K_c * (r[4] - r[5] / c.r_g1) ** 2 + c.K_l * (r[5] - r[6]) ** 2
        + c.K_p * (r[7] - r[6]) ** 2 + c.K_lr * (r[8] - r[7]) ** 2 + c.K_rr * (c.lever_r * r[8] - r[9]) ** 2
        + c.K_v * r[9] ** 2
    )
    if m[M_CLUTCH] == 0.0:  # hold: the first gear is held by the locked bevel pair
        elastic += 0.5 * c.K_g2 * (r[3] - m[M_HOLD_TH1]) ** 2
    return float(kinetic + elastic)


def mesh_deflection(c, m, theta_g1, theta_g2) -> float:
    """beta - rho theta_g2, rad (the K_g2 spring)."""
    return float(mesh_torque(c, m, theta_g1, 0.0, theta_g2, 0.0) / c.K_g2)


__all__ = ["rhs", "rhs_given", "event_functions", "event_functions_given", "energy", "lift_force", "cam_input", "N_STATE"]
