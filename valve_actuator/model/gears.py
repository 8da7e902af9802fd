"""Unit 3: gears, rack and the bi-directional clutch, Section 3.2, Eqs. (11a)-(11c), Fig. 9.

The first gear (on the ratchet shaft E) drives the second gear through the bevel pair 5/6 and
the solenoid clutch on shaft G (Section 2.2). The clutch state c is an input:
c = +1 (open: bevel 6 engaged, as Eq. (11a-b) print it), c = -1 (close: bevel 5 engaged, the
second gear turns the other way for the same wheel motion), c = 0 (hold: both bevels engaged;
they turn opposite ways, so the pair locks itself: shaft G and the first gear are both held, each
through its mesh compliance K_g2, C_g2, at the angles they had when the hold began). The mesh spring K_g2, C_g2 acts between the second gear and the bevel-side
angle beta = c theta_g1 + b; at every clutch change b is re-anchored so that the mesh
deflection is continuous (a friction clutch that locks where it is). With c = 1, b = 0 these are
Eqs. (11a)-(11b) exactly. The rack meshes with the second gear through K_c, C_c (Eq. 11c; the
paper uses r_g1 as the rack pitch radius throughout, kept, docs/model.md M9).
"""

from __future__ import annotations

from .._jit import jit
from .state import M_BRAKE, M_CLUTCH, M_CLUTCH_B, M_HOLD_TH1


@jit
def mesh_torque(c, m, theta_g1, thd_g1, theta_g2, thd_g2):
    """Mesh torque tau_m = K_g2(beta - rho th_g2) + C_g2(betad - rho thd_g2), N m; rho = r_g2/r_g1."""
    cl = m[M_CLUTCH]
    beta = cl * theta_g1 + m[M_CLUTCH_B]
    return c.K_g2 * (beta - c.ratio_g * theta_g2) + c.C_g2 * (cl * thd_g1 - c.ratio_g * thd_g2)  # Eq. (11a-b)


@jit
def rack_torque(c, theta_g2, thd_g2, x_c, xd_c):
    """Rack-pinion torque on the second gear, K_c(x_c/r_g1 - th_g2) + C_c(xd_c/r_g1 - thd_g2), N m."""
    return c.K_c * (x_c / c.r_g1 - theta_g2) + c.C_c * (xd_c / c.r_g1 - thd_g2)  # Eq. (11b), last terms


@jit
def gear_accels(c, m, tau_wheel, theta_g1, thd_g1, theta_g2, thd_g2, x_c, xd_c, F_lifter_on_rack):
    """Return (thdd_g1, thdd_g2, xdd_c)."""
    tau_m = mesh_torque(c, m, theta_g1, thd_g1, theta_g2, thd_g2)
    tau_r = rack_torque(c, theta_g2, thd_g2, x_c, xd_c)
    if m[M_CLUTCH] == 0.0:  # hold: the locked bevel pair holds the first gear too
        tau_g1 = -(c.K_g2 * (theta_g1 - m[M_HOLD_TH1]) + c.C_g2 * thd_g1)
    else:
        tau_g1 = -m[M_CLUTCH] * tau_m
    thdd_g1 = (tau_wheel + tau_g1) / c.I_g1  # Eq. (11a)
    tau_b = -c.C_brake * thd_g2 * m[M_BRAKE]  # closing brake on shaft G (docs/model.md)
    thdd_g2 = (c.ratio_g * tau_m + tau_r + tau_b) / c.I_g2  # Eq. (11b)
    xdd_c = (-tau_r / c.r_g1 + F_lifter_on_rack) / c.m_c  # Eq. (11c)
    return thdd_g1, thdd_g2, xdd_c
