"""Unit 1: the PZT stack actuator, Section 3.1, Eqs. (1)-(4).

Linear constitutive law (Eq. 1) integrated over an n-layer stack gives the actuator force
F_a = F_s - F_v (Eq. 3) with F_s = K_a x_a, K_a = A*Y33/(n*d) and F_v = (A*Y33*d33/d) v_a.
The stack mass enters as the effective mass M + m_a/3 (Eq. 2), loaded by the link spring
K_m, C_m (Eq. 4).
"""

from __future__ import annotations

from .._jit import jit
from .parameters import ValveTrainParameters


def stack_stiffness(p: ValveTrainParameters) -> float:
    """K_a = A*Y33/(n*d), N/m."""
    return p.A * p.Y33 / (p.n * p.d)  # Eq. (3)


def voltage_force_gain(p: ValveTrainParameters) -> float:
    """F_v / v_a = A*Y33*d33/d, N/V."""
    return p.A * p.Y33 * p.d33 / p.d  # Eq. (3)


def free_stroke(p: ValveTrainParameters, v_a: float) -> float:
    """Unloaded static stroke F_v/K_a, m; equals n*d33*v_a (Eqs. 1 and 3 with T_3 = 0)."""
    return voltage_force_gain(p) * v_a / stack_stiffness(p)


@jit
def actuator_accel(c, x_a, xd_a, x_m1, xd_m1, v_a):
    """Acceleration of the stack tip, m/s^2."""
    F_v = c.B_v * v_a  # Eq. (3)
    F_s = c.K_a * x_a  # Eq. (3)
    return (c.K_m * (x_m1 - x_a) + c.C_m * (xd_m1 - xd_a) - F_s + F_v) / c.M_e  # Eq. (4)
