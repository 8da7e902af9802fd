"""The paper's method written plainly in numpy: the baseline a Python user would write.

Section 4 of the paper integrates Eq. (17), dX/dt = A(X) X + B u, with a fixed-step fourth-order
Runge-Kutta at dt = 5e-7 s. This module is that, with no compiler anywhere (no numba, nothing from
:mod:`valve_actuator._jit` or the compiled kernels): it exists as the benchmark baseline
against which the compiled reference (:mod:`valve_actuator.solvers.rk4`) and the fast solver are timed.

- :func:`state_space` builds, at every call, the 20x20 matrix A of the current mode (clutch
  open/close/hold, pawls literal/drive/escapement and free/slip/stick, brake, seat, PZT or cam
  source) as a numpy array, with the state-dependent slider-crank coefficients of rows 3-4
  (1-based: the slider and the first gear) evaluated at the current x_ra, and the forcing vector
  (the voltage input B u, the clutch and pawl anchors, the cam input and the parts of the
  slider-crank that are not linear in X: the centripetal term and the crank angle theta_ra(x_ra)).
- :func:`rhs_numpy` is then ``A @ x + forcing``: the same equations as :func:`valve_actuator.model.rhs.rhs`,
  equal to it up to floating-point summation order.
- :func:`event_functions_numpy` and :func:`advance_numpy` are :func:`valve_actuator.model.rhs.event_functions`
  and :func:`valve_actuator.solvers.rk4.advance` (same steps, same bisection, same statuses) in plain
  Python with numpy arrays for the RK4 stages.
"""

from __future__ import annotations

import math

import numpy as np

from ..model.parameters import Consts
from ..model.state import (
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
    M_BRAKE,
    M_CAM_L,
    M_CAM_OMEGA,
    M_CAM_T0,
    M_CAM_TH0C,
    M_CLUTCH,
    M_CLUTCH_B,
    M_CONTACT,
    M_ETA0,
    M_HOLD_TH1,
    M_LEVEL,
    M_LEVEL_DIR,
    M_LEVEL_SRC,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_SOURCE,
    M_THRA0,
    M_V,
    M_X_SWITCH,
    N_EVENT,
    N_STATE,
    TH_G1,
    TH_G2,
    THD_G1,
    THD_G2,
    X_A,
    X_C,
    X_L,
    X_LR,
    X_M1,
    X_P,
    X_RA,
    X_V,
    XD_A,
    XD_C,
    XD_L,
    XD_LR,
    XD_M1,
    XD_P,
    XD_RA,
    XD_V,
)
from ..model.state import M_GAS_DT, M_GAS_F, M_GAS_N, M_GAS_T0
from .status import Status


def gas_force(m: np.ndarray, t: float) -> float:
    """model.valve_train.gas_force written again (that module is compiled): the table, linear, zero outside."""
    n = int(m[M_GAS_N])
    if n < 2:
        return 0.0
    s = (t - m[M_GAS_T0]) / m[M_GAS_DT]
    if s < 0.0 or s > n - 1:
        return 0.0
    i = min(int(s), n - 2)
    w = s - i
    return (1.0 - w) * m[M_GAS_F + i] + w * m[M_GAS_F + i + 1]

# Same values and meaning as valve_actuator.model.rhs (not imported: that module is compiled).
EPS_POSITION = 1e-12  # m or rad
EPS_VELOCITY = 1e-9  # m/s


# --- geometry and inputs (plain math) --------------------------------------------------------
def crank_kinematics(c: Consts, x_ra: float) -> tuple[float, float, float, float]:
    """(theta_ra, f_1, f_2, S) of the slider-crank at x_ra, Eqs. (7)-(10) and Appendix A."""
    r_1 = c.r_1
    rho = c.C_ra0 - x_ra / c.l_ra  # Eq. (8)
    g = (rho * rho + r_1 * r_1 - 1.0) / (2.0 * r_1 * rho)  # Eq. (7)
    theta_ra = math.acos(g)
    phi_ra = math.asin(r_1 * math.sin(theta_ra))  # Eq. (10)
    S = math.tan(phi_ra) * math.cos(theta_ra) + math.sin(theta_ra)  # Eq. (9)
    dg = 1.0 / (2.0 * r_1) - (r_1 * r_1 - 1.0) / (2.0 * r_1 * rho * rho)
    ddg = (r_1 * r_1 - 1.0) / (r_1 * rho * rho * rho)
    w = 1.0 - g * g
    sw = math.sqrt(w)
    f_1 = dg / (c.l_ra * sw)
    f_2 = -(ddg / sw + dg * dg * g / (w * sw)) / (c.l_ra * c.l_ra)
    return theta_ra, f_1, f_2, S


def cam_lift(theta: float, L: float, theta_0c: float) -> float:
    """Cycloidal cam lift of Section 4 at cam angle theta, m."""
    if theta <= 0.0 or theta >= 2.0 * theta_0c:
        return 0.0
    if theta > theta_0c:
        theta = 2.0 * theta_0c - theta
    u = theta / theta_0c
    return L / math.pi * (math.pi * u - 0.5 * math.sin(2.0 * math.pi * u))


def _pawl_engaged(m: np.ndarray) -> tuple[float, float, float]:
    """(w, e, p): w = 1 when the pawl loads the wheel, e = 1 when it also loads the moving crank, p its pawl sign.

    Literal: the paper's two-way spring to the crank (w = e = 1, p = 1). Drive/escapement:
    free w = e = 0; slip w = e = 1; stick w = 1, e = 0 (the slider row is zero, the pawl tip at rest).
    """
    s = m[M_SENSE]
    if s == 0.0:
        return 1.0, 1.0, 1.0
    if m[M_CONTACT] == CONTACT_FREE:
        return 0.0, 0.0, 0.0
    if m[M_CONTACT] == CONTACT_SLIP:
        return 1.0, 1.0, m[M_PAWL]
    return 1.0, 0.0, m[M_PAWL]


def _pawl_tip_angle(c: Consts, m: np.ndarray, theta_ra: float) -> float:
    """eta: theta_ra - theta_0 in the literal model, eta_0 + p (theta_ra - theta_ra0) otherwise."""
    if m[M_SENSE] == 0.0:
        return theta_ra - c.theta_0
    return m[M_ETA0] + m[M_PAWL] * (theta_ra - m[M_THRA0])


# --- Eq. (17) ---------------------------------------------------------------------------------
def state_space(t: float, x: np.ndarray, m: np.ndarray, c: Consts) -> tuple[np.ndarray, np.ndarray]:
    """(A, forcing) with dX/dt = A @ X + forcing for the mode m at the state x and time t."""
    A = np.zeros((N_STATE, N_STATE))
    b = np.zeros(N_STATE)
    A[10:, :10] = np.eye(10)  # Eq. (17), lower block: d r/dt = rdot
    stick = m[M_SENSE] != 0.0 and m[M_CONTACT] == CONTACT_STICK
    seated = m[M_SEATED] != 0.0

    if m[M_SOURCE] == 0.0:
        # Unit 1, Eq. (4): stack tip
        A[XD_A, X_A] = -(c.K_m + c.K_a) / c.M_e
        A[XD_A, X_M1] = c.K_m / c.M_e
        A[XD_A, XD_A] = -c.C_m / c.M_e
        A[XD_A, XD_M1] = c.C_m / c.M_e
        b[XD_A] = c.B_v * m[M_V] / c.M_e  # B u, u = v_a (Eq. 19)

        # Unit 2a, Eq. (5): link input, loaded by the stack spring and (through the lever) the slider spring
        lm = c.lever_m
        A[XD_M1, X_A] = c.K_m / c.m_m1
        A[XD_M1, X_M1] = -(c.K_m + lm * lm * c.K_ra) / c.m_m1
        A[XD_M1, X_RA] = lm * c.K_ra / c.m_m1
        A[XD_M1, XD_A] = c.C_m / c.m_m1
        A[XD_M1, XD_M1] = -(c.C_m + lm * lm * c.C_ra) / c.m_m1
        A[XD_M1, XD_RA] = lm * c.C_ra / c.m_m1

        # Units 2b and ratchet: state-dependent coefficients of rows 3-4 at the current x_ra
        theta_ra, f_1, f_2, S = crank_kinematics(c, x[X_RA])
        w, e, p = _pawl_engaged(m)
        eta = _pawl_tip_angle(c, m, theta_ra)
        etad_gain = f_1 if m[M_SENSE] == 0.0 else e * p * f_1  # d eta/dt = etad_gain * xd_ra

        # Eq. (9): slider. M_ra = e * (-p K_g1 (eta - th_g1) - C_g1 (f_1 xd_ra - p thd_g1)) in every mode
        if not stick:
            inv_rS = 1.0 / (c.r_ra * S)
            Delta = c.m_ra1 + c.m_ra2 * c.r_ra * c.r_ra * f_1 * inv_rS
            A[XD_RA, X_M1] = lm * c.K_ra / Delta
            A[XD_RA, X_RA] = -c.K_ra / Delta
            A[XD_RA, XD_M1] = lm * c.C_ra / Delta
            A[XD_RA, XD_RA] = -(c.C_ra + e * c.C_g1 * f_1 * inv_rS) / Delta
            A[XD_RA, TH_G1] = e * p * c.K_g1 * inv_rS / Delta
            A[XD_RA, THD_G1] = e * p * c.C_g1 * inv_rS / Delta
            centripetal = c.m_ra2 * c.r_ra * c.r_ra * f_2 * x[XD_RA] * x[XD_RA] * inv_rS
            b[XD_RA] = (-centripetal - e * p * c.K_g1 * eta * inv_rS) / Delta

        # Eq. (11a): first gear, wheel torque K_g1 (eta - th_g1) + C_g1 (etad - thd_g1) plus the bevel side
        cl, beta_b, rg = m[M_CLUTCH], m[M_CLUTCH_B], c.ratio_g
        A[THD_G1, TH_G1] = -w * c.K_g1 / c.I_g1
        A[THD_G1, THD_G1] = -w * c.C_g1 / c.I_g1
        A[THD_G1, XD_RA] = w * c.C_g1 * etad_gain / c.I_g1
        b[THD_G1] = w * c.K_g1 * eta / c.I_g1
        if cl == 0.0:  # hold: the locked bevel pair holds the first gear at M_HOLD_TH1
            A[THD_G1, TH_G1] += -c.K_g2 / c.I_g1
            A[THD_G1, THD_G1] += -c.C_g2 / c.I_g1
            b[THD_G1] += c.K_g2 * m[M_HOLD_TH1] / c.I_g1
        else:  # -cl * mesh torque, mesh torque K_g2 (cl th_g1 + b - rho th_g2) + C_g2 (cl thd_g1 - rho thd_g2)
            A[THD_G1, TH_G1] += -cl * cl * c.K_g2 / c.I_g1
            A[THD_G1, TH_G2] = cl * rg * c.K_g2 / c.I_g1
            A[THD_G1, THD_G1] += -cl * cl * c.C_g2 / c.I_g1
            A[THD_G1, THD_G2] = cl * rg * c.C_g2 / c.I_g1
            b[THD_G1] += -cl * c.K_g2 * beta_b / c.I_g1

        # Eq. (11b): second gear, mesh + rack-pinion + brake
        A[THD_G2, TH_G1] = rg * cl * c.K_g2 / c.I_g2
        A[THD_G2, TH_G2] = -(rg * rg * c.K_g2 + c.K_c) / c.I_g2
        A[THD_G2, THD_G1] = rg * cl * c.C_g2 / c.I_g2
        A[THD_G2, THD_G2] = -(rg * rg * c.C_g2 + c.C_c + c.C_brake * m[M_BRAKE]) / c.I_g2
        A[THD_G2, X_C] = c.K_c / (c.r_g1 * c.I_g2)
        A[THD_G2, XD_C] = c.C_c / (c.r_g1 * c.I_g2)
        b[THD_G2] = rg * c.K_g2 * beta_b / c.I_g2

        # Eq. (11c): rack, pinion and lifter springs
        A[XD_C, TH_G2] = c.K_c / (c.r_g1 * c.m_c)
        A[XD_C, X_C] = -(c.K_c / (c.r_g1 * c.r_g1) + c.K_l) / c.m_c
        A[XD_C, X_L] = c.K_l / c.m_c
        A[XD_C, THD_G2] = c.C_c / (c.r_g1 * c.m_c)
        A[XD_C, XD_C] = -(c.C_c / (c.r_g1 * c.r_g1) + c.C_l) / c.m_c
        A[XD_C, XD_L] = c.C_l / c.m_c

        # Eq. (12), lifter driven by the rack through K_l, C_l
        A[XD_L, X_C] = c.K_l / c.m_l
        A[XD_L, X_L] = -c.K_l / c.m_l
        A[XD_L, XD_C] = c.C_l / c.m_l
        A[XD_L, XD_L] = -c.C_l / c.m_l
    else:
        # Eq. (12), lifter driven by the cam through K_c
        theta_cam = m[M_CAM_OMEGA] * (t - m[M_CAM_T0])
        A[XD_L, X_L] = -c.K_c / c.m_l
        b[XD_L] = c.K_c * cam_lift(theta_cam, m[M_CAM_L], m[M_CAM_TH0C]) / c.m_l

    # Eqs. (12)-(16): lifter, push rod, left rocker, valve
    A[XD_L, X_L] += -c.K_p / c.m_l
    A[XD_L, X_P] = c.K_p / c.m_l
    A[XD_L, XD_L] += -c.C_p / c.m_l
    A[XD_L, XD_P] = c.C_p / c.m_l

    A[XD_P, X_L] = c.K_p / c.m_p
    A[XD_P, X_P] = -(c.K_p + c.K_lr) / c.m_p
    A[XD_P, X_LR] = c.K_lr / c.m_p
    A[XD_P, XD_L] = c.C_p / c.m_p
    A[XD_P, XD_P] = -(c.C_p + c.C_lr) / c.m_p
    A[XD_P, XD_LR] = c.C_lr / c.m_p

    lr = c.lever_r
    A[XD_LR, X_P] = c.K_lr / c.m_lr
    A[XD_LR, X_LR] = -(c.K_lr + lr * lr * c.K_rr) / c.m_lr
    A[XD_LR, X_V] = lr * c.K_rr / c.m_lr
    A[XD_LR, XD_P] = c.C_lr / c.m_lr
    A[XD_LR, XD_LR] = -(c.C_lr + lr * lr * c.C_rr) / c.m_lr
    A[XD_LR, XD_V] = lr * c.C_rr / c.m_lr

    if not seated:  # Eq. (16), velocities in the rocker damping (docs/model.md M1)
        A[XD_V, X_LR] = lr * c.K_rr / c.m_v
        A[XD_V, X_V] = -(c.K_rr + c.K_v) / c.m_v
        A[XD_V, XD_LR] = lr * c.C_rr / c.m_v
        A[XD_V, XD_V] = -c.C_rr / c.m_v

    # with the cam (M_SOURCE = 1) rows 1-6 of units 1-3 stay zero, as in model.rhs
    if stick:  # slider held by both pawls
        A[X_RA, XD_RA] = 0.0
    if seated:  # valve held on its seat
        A[X_V, XD_V] = 0.0
    return A, b


def rhs_numpy(t: float, x: np.ndarray, m: np.ndarray, c: Consts) -> np.ndarray:
    """dX/dt of Eq. (17), as a new array: the same equations as model.rhs."""
    A, b = state_space(t, x, m, c)
    out = A @ x + b
    if m[M_SEATED] == 0.0:
        out[XD_V] += gas_force(m, t) / c.m_v  # the gas force on the head (model.valve_train.gas_force)
    return out


# --- events -----------------------------------------------------------------------------------
def event_functions_numpy(t: float, x: np.ndarray, m: np.ndarray, c: Consts) -> tuple[np.ndarray, np.ndarray]:
    """(g, direction) of model.event_functions: values, and +1 rising / -1 falling / 0 inactive."""
    g = np.zeros(N_EVENT)
    direction = np.zeros(N_EVENT)
    s = m[M_SENSE]
    if m[M_SOURCE] == 0.0 and s != 0.0:
        x_ra, xd_ra = x[X_RA], x[XD_RA]
        theta_ra, f_1, _f_2, _S = crank_kinematics(c, x_ra)
        contact = m[M_CONTACT]
        if contact == CONTACT_FREE:
            g[E_ENGAGE] = s * (f_1 * abs(xd_ra) - x[THD_G1])
            direction[E_ENGAGE] = 1.0
        else:
            eta = _pawl_tip_angle(c, m, theta_ra)
            etad = m[M_PAWL] * f_1 * xd_ra if contact == CONTACT_SLIP else 0.0
            delta = s * (eta - x[TH_G1])
            tau = c.K_g1 * delta + c.C_g1 * s * (etad - x[THD_G1])
            g[E_LOSS] = delta + EPS_POSITION
            direction[E_LOSS] = -1.0
            if contact == CONTACT_SLIP:
                g[E_REVERSAL] = m[M_PAWL] * xd_ra + EPS_VELOCITY
                direction[E_REVERSAL] = -1.0
            else:  # stick: the net slider force (slider at rest) against what one pawl holds, f_1 tau
                F_k = c.K_ra * (c.lever_m * x[X_M1] - x_ra) + c.C_ra * (c.lever_m * x[XD_M1] - 0.0)
                g[E_STICK_POS] = F_k - f_1 * tau
                g[E_STICK_NEG] = -F_k - f_1 * tau
                direction[E_STICK_POS] = 1.0
                direction[E_STICK_NEG] = 1.0
    v = m[M_V]
    if m[M_SOURCE] == 0.0 and v != 0.0:
        g[E_SWITCH] = (1.0 if v > 0.0 else -1.0) * x[X_RA] - m[M_X_SWITCH]
        direction[E_SWITCH] = 1.0
    if s != 0.0 or m[M_SOURCE] != 0.0:
        if m[M_SEATED] != 0.0:
            g[E_LIFTOFF] = c.K_rr * c.lever_r * x[X_LR] + c.C_rr * c.lever_r * x[XD_LR] + gas_force(m, t)  # model.lift_force
            direction[E_LIFTOFF] = 1.0
        else:
            g[E_IMPACT] = x[X_V] + EPS_POSITION
            direction[E_IMPACT] = -1.0
    if m[M_LEVEL_DIR] != 0.0:
        y = x[X_V] if m[M_LEVEL_SRC] == 0.0 else c.G_static * (m[M_CLUTCH] * x[TH_G1] + m[M_CLUTCH_B])
        g[E_LEVEL] = m[M_LEVEL_DIR] * (y - m[M_LEVEL])
        direction[E_LEVEL] = 1.0
    return g, direction


def first_triggered(g0: np.ndarray, g1: np.ndarray, direction: np.ndarray) -> int:
    """solver.first_triggered: first event crossing in its direction (rising <= 0 -> > 0, falling > 0 -> <= 0), or -1."""
    fired = ((direction > 0.0) & (g0 <= 0.0) & (g1 > 0.0)) | ((direction < 0.0) & (g0 > 0.0) & (g1 <= 0.0))
    hits = np.flatnonzero(fired)
    return int(hits[0]) if hits.size else -1


# --- the paper's solver -----------------------------------------------------------------------
def rk4_step(t: float, x: np.ndarray, h: float, m: np.ndarray, c: Consts) -> np.ndarray:
    """One classical RK4 step of length h from (t, x)."""
    k1 = rhs_numpy(t, x, m, c)
    k2 = rhs_numpy(t + 0.5 * h, x + 0.5 * h * k1, m, c)
    k3 = rhs_numpy(t + 0.5 * h, x + 0.5 * h * k2, m, c)
    k4 = rhs_numpy(t + h, x + h * k3, m, c)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def advance_numpy(t, x, t_end, dt, m, c, buf_t, buf_x, n0, t_tol):
    """rk4.advance in numpy: fixed RK4 steps of dt from (t, x) until t_end, an event, or a full buffer.

    x is updated in place; step ends go to buf_t/buf_x from row n0 on. The last step is shortened
    to land on t_end; a step in which an event function crosses is bisected (each trial
    re-integrates from the step start) down to t_tol, and the stretch ends just past the crossing.
    Returns (rows written up to, t reached, status 0 end / 1 event / 2 buffer full, event index or -1).
    """
    t = float(t)
    g0, direction = event_functions_numpy(t, x, m, c)
    n = n0
    cap = buf_t.shape[0]
    while t < t_end:
        if n >= cap:
            return n, t, Status.BUFFER_FULL, -1
        h = dt
        if t + h > t_end - 1e-3 * dt:  # land exactly on t_end, never leave a sliver
            h = t_end - t
        x1 = rk4_step(t, x, h, m, c)
        g1, direction = event_functions_numpy(t + h, x1, m, c)
        ev = first_triggered(g0, g1, direction)
        if ev >= 0:
            lo, hi = 0.0, h
            while hi - lo > t_tol:
                mid = 0.5 * (lo + hi)
                x1 = rk4_step(t, x, mid, m, c)
                g1, direction = event_functions_numpy(t + mid, x1, m, c)
                e = first_triggered(g0, g1, direction)
                if e >= 0:
                    hi = mid
                    ev = e
                else:
                    lo = mid
            x1 = rk4_step(t, x, hi, m, c)
            g1, direction = event_functions_numpy(t + hi, x1, m, c)
            e = first_triggered(g0, g1, direction)
            if e >= 0:
                ev = e
            t = t + hi
            x[:] = x1
            buf_t[n] = t
            buf_x[n, :] = x
            return n + 1, t, Status.EVENT, ev
        t = t + h
        x[:] = x1
        g0 = g1
        buf_t[n] = t
        buf_x[n, :] = x
        n += 1
    return n, t, Status.END, -1


__all__ = ["state_space", "rhs_numpy", "event_functions_numpy", "advance_numpy", "rk4_step", "first_triggered"]
