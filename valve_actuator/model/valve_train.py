"""Unit 4: the lumped valve train with an ideal rocker, Section 3.3, Eqs. (12)-(16), Fig. 10.

Lifter m_l, push rod m_p, left rocker mass m_lr and valve m_v; the rocker is an ideal lever,
x_rr = (b_r/a_r) x_lr. The lifter is driven from below by the rack through K_l, C_l (PZT train,
Appendix A rows 6-7) or by the cam through K_c (Eq. 12). Eq. (16) prints C_rr times
accelerations; velocities are used, as Appendix A (A_{10,9}, A_{10,10}) does (docs/model.md M1).

The valve seat is a rigid unilateral contact at x_v = 0 (docs/model.md "Valve seat"): while
seated the valve is held (x_v = xd_v = 0) until the rocker pulls it open; an arrival is an
impact with restitution e, located as an event.

The gas force on the valve head, F_gas = (p_port - p_cylinder) pi/4 D_v^2 (positive opening,
docs/model.md section 20), is an external force on m_v in Eq. (16): a function of time only, from a
table in the mode vector (:func:`gas_force`), so the fast solver's linear part does not see it.
"""

from __future__ import annotations

from .._jit import jit
from .state import M_GAS_DT, M_GAS_F, M_GAS_N, M_GAS_T0


@jit
def rocker_force(c, x_lr, xd_lr, x_v, xd_v):
    """Force F of the right rocker spring on the valve, N."""
    x_rr = c.lever_r * x_lr  # ideal lever, Section 3.3
    xd_rr = c.lever_r * xd_lr
    return c.C_rr * (xd_rr - xd_v) + c.K_rr * (x_rr - x_v)  # Eq. (15)


@jit
def gas_force(m, t):
    """Gas force on the valve head at time t, N (+ opens): the mode vector's table, linear between
    knots, zero outside it (the core fills it for each valve event, valve_actuator.core)."""
    n = int(m[M_GAS_N])
    if n < 2:
        return 0.0
    s = (t - m[M_GAS_T0]) / m[M_GAS_DT]
    if s < 0.0 or s > n - 1:
        return 0.0
    i = int(s)
    if i > n - 2:
        i = n - 2
    w = s - i
    return (1.0 - w) * m[M_GAS_F + i] + w * m[M_GAS_F + i + 1]


@jit
def valve_train_accels(c, F_in, x_l, xd_l, x_p, xd_p, x_lr, xd_lr, x_v, xd_v, seated, F_gas=0.0):
    """Return (xdd_l, xdd_p, xdd_lr, xdd_v) for a lifter input force F_in and a gas force F_gas on the head."""
    F_pl = c.C_p * (xd_p - xd_l) + c.K_p * (x_p - x_l)  # push rod on lifter
    F_rp = c.C_lr * (xd_lr - xd_p) + c.K_lr * (x_lr - x_p)  # rocker (left) on push rod
    F = rocker_force(c, x_lr, xd_lr, x_v, xd_v)  # Eq. (15)
    xdd_l = (F_pl + F_in) / c.m_l  # Eq. (12)
    xdd_p = (-F_pl + F_rp) / c.m_p  # Eq. (13)
    xdd_lr = (-F_rp - F * c.lever_r) / c.m_lr  # Eq. (14)
    xdd_v = 0.0 if seated else (F - c.K_v * x_v + F_gas) / c.m_v  # Eq. (16), velocities (M1), plus the gas force (A35)
    return xdd_l, xdd_p, xdd_lr, xdd_v
