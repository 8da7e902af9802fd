"""Unit 2a: the magnification link, Section 3.2, Eqs. (5)-(6).

A rigid lever of arms a_m (actuator side) and b_m (ratchet side), its input x_m1 tied to the
stack by K_m, C_m and its output x_m2 = (b_m/a_m) x_m1 tied to the slider by K_ra, C_ra.
"""

from __future__ import annotations

from .._jit import jit


@jit
def link_output(c, x_m1):
    """x_m2, m."""
    return c.lever_m * x_m1  # Eq. (6)


@jit
def slider_spring_force(c, x_m1, xd_m1, x_ra, xd_ra):
    """Force of the link-slider spring on the slider, K_ra(x_m2 - x_ra) + C_ra(xd_m2 - xd_ra), N."""
    x_m2 = c.lever_m * x_m1  # Eq. (6)
    xd_m2 = c.lever_m * xd_m1  # Eq. (6), differentiated
    return c.K_ra * (x_m2 - x_ra) + c.C_ra * (xd_m2 - xd_ra)  # Eq. (9), first terms


@jit
def link_accel(c, x_a, xd_a, x_m1, xd_m1, x_ra, xd_ra):
    """Acceleration of the link input, m/s^2."""
    F_slider = slider_spring_force(c, x_m1, xd_m1, x_ra, xd_ra)
    # Eq. (5): (b_m/a_m)[K_ra(x_ra - x_m2) + C_ra(...)] is minus the lever times the slider force.
    return (-c.lever_m * F_slider - (c.K_m * (x_m1 - x_a) + c.C_m * (xd_m1 - xd_a))) / c.m_m1  # Eq. (5)
