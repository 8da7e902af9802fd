"""Unit 2b: the slider-crank of the ratchet, Section 3.2, Eqs. (7)-(10), Fig. 8.

Kinematics: with r_1 = r_ra/l_ra and the ratio (called C_ra in Eq. (8), renamed ``rho`` here
because C_ra is also a damping) rho = sqrt(1 - r_1^2 sin^2 theta_0) + r_1 cos theta_0 - x_ra/l_ra,
the crank angle is theta_ra = acos((rho^2 + r_1^2 - 1)/(2 r_1 rho)) (Eq. 7 with
theta_ra = theta_0 + theta_1). Its derivatives f_1 = d theta_ra/d x_ra and f_2 = d f_1/d x_ra are
those of Appendix A; f_1 = 1/(r_ra S) with S = tan(phi_ra) cos(theta_ra) + sin(theta_ra) (Eq. 9).

Dynamics (Eq. 9): two point masses, m_ra1 on the slider and m_ra2 at the crank pin,
    m_ra1 xdd_ra = F_k - (m_ra2 r_ra^2 thetadd_ra - M_ra) / (r_ra S),
with thetadd_ra = f_1 xdd_ra + f_2 xd_ra^2 moved to the left-hand side (the Delta of Appendix A).
The crank torque M_ra (Eq. 10 in the paper) comes from the ratchet module, which replaces the
paper's spring to the wheel by the pawl contact (docs/model.md, section "Ratchet").
"""

from __future__ import annotations

import math

from .._jit import jit


@jit
def crank_kinematics(c, x_ra):
    """Return (theta_ra, f_1, f_2, S) at slider displacement x_ra."""
    r_1 = c.r_1
    rho = c.C_ra0 - x_ra / c.l_ra  # Eq. (8)
    g = (rho * rho + r_1 * r_1 - 1.0) / (2.0 * r_1 * rho)  # Eq. (7), argument of acos
    theta_ra = math.acos(g)  # Eq. (7): theta_ra = theta_0 + theta_1
    phi_ra = math.asin(r_1 * math.sin(theta_ra))  # Eq. (10)
    S = math.tan(phi_ra) * math.cos(theta_ra) + math.sin(theta_ra)  # Eq. (9), denominator
    # Derivatives of Eq. (7) by the chain rule through rho (d rho/d x_ra = -1/l_ra):
    dg = 1.0 / (2.0 * r_1) - (r_1 * r_1 - 1.0) / (2.0 * r_1 * rho * rho)
    ddg = (r_1 * r_1 - 1.0) / (r_1 * rho * rho * rho)
    w = 1.0 - g * g
    sw = math.sqrt(w)
    f_1 = dg / (c.l_ra * sw)  # Appendix A, f_1 = d f / d x_ra; equals 1/(r_ra S)
    f_2 = -(ddg / sw + dg * dg * g / (w * sw)) / (c.l_ra * c.l_ra)  # Appendix A, f_2 = d f_1 / d x_ra
    return theta_ra, f_1, f_2, S


@jit
def slider_accel(c, F_k, xd_ra, f_1, f_2, S, M_ra):
    """Slider acceleration from Eq. (9) for a given crank torque M_ra, m/s^2."""
    inv_rS = 1.0 / (c.r_ra * S)  # = f_1
    Delta = c.m_ra1 + c.m_ra2 * c.r_ra * c.r_ra * f_1 * inv_rS  # Appendix A, Delta (corrected, M4)
    centripetal = c.m_ra2 * c.r_ra * c.r_ra * f_2 * xd_ra * xd_ra * inv_rS  # Eq. (9), m_ra2 r^2 f_2 xd^2 part
    return (F_k - centripetal + M_ra * inv_rS) / Delta  # Eq. (9)
