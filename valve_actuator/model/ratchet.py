"""The double-pawl ratchet between the slider-crank and the first gear (Section 2.2, Fig. 3).

The paper couples the crank to the ratchet wheel (first gear) by a spring-damper,
M_ra = K_g1(theta_g1 - theta_ra) + C_g1(thetad_g1 - thetad_ra) (Eq. 10), which makes the wheel
swing back and forth with the slider. Section 2.2 describes two pawls that turn the wheel the
same way on both strokes. Here K_g1, C_g1 become the compliance of the pawl-tooth contact, and
the contact is unilateral and rectifying (docs/model.md, "Ratchet"):

- the engaged pawl p = +1 (pawl 2) follows the crank forward when the slider moves +x, p = -1
  (pawl 4) when it moves -x; its tip angle is eta = eta_0 + p (theta_ra - theta_ra0), re-anchored
  at every reversal, so eta only grows while the crank swings both ways;
- with sense s = +1 (drive) the pawl pushes the wheel: deflection delta = eta - theta_g1 >= 0;
  with s = -1 (escapement, used to close) the pawl restrains a wheel that the load drives
  forward: delta = theta_g1 - eta >= 0;
- the contact torque is tau = K_g1 delta + C_g1 deltadot; the wheel gets s*tau, the crank
  -s*p*tau (M_ra of Eq. 9): in drive it resists the slider on both strokes, in escapement it
  aids it;
- contact is lost when delta reaches 0 (the wheel overruns the pawl); with the paper's fine
  tooth pitch idealised to zero, a free pawl re-seats at once on the tooth under it, so it
  re-engages as soon as its tip moves faster than the wheel in its working direction;
- in drive, a slider at rest is held by both pawls (stick) until the net slider force exceeds
  f_1*tau, the force either pawl can take: a Coulomb-like set-valued law, located as events.

``SENSE_LITERAL`` keeps the paper's equations as printed (eta = theta_ra - theta_0, two-way),
for the Appendix A comparison and to show the oscillating wheel.
"""

from __future__ import annotations

from .._jit import jit
from .state import (
    CONTACT_FREE,
    CONTACT_SLIP,
    M_CONTACT,
    M_ETA0,
    M_PAWL,
    M_SENSE,
    M_THRA0,
)


@jit
def pawl_state(c, m, theta_ra, f_1, xd_ra):
    """Pawl tip angle and rate (eta, etad), rad and rad/s, for the current contact mode."""
    s = m[M_SENSE]
    if s == 0.0:  # the paper's spring to the crank, Eq. (10), about theta_0 (docs/model.md M7)
        return theta_ra - c.theta_0, f_1 * xd_ra
    p = m[M_PAWL]
    eta = m[M_ETA0] + p * (theta_ra - m[M_THRA0])
    if m[M_CONTACT] == CONTACT_SLIP:
        return eta, p * f_1 * xd_ra
    return eta, 0.0  # stick: the slider is held; free: unused


@jit
def pawl_torques(c, m, theta_ra, f_1, xd_ra, theta_g1, thd_g1):
    """Return (torque on the wheel, torque M_ra on the crank, deflection delta, contact torque tau)."""
    s = m[M_SENSE]
    if s == 0.0:
        eta, etad = pawl_state(c, m, theta_ra, f_1, xd_ra)
        tau = c.K_g1 * (eta - theta_g1) + c.C_g1 * (etad - thd_g1)  # Eq. (11a), first terms
        return tau, -tau, eta - theta_g1, tau  # Eq. (10): M_ra = -tau
    if m[M_CONTACT] == CONTACT_FREE:
        return 0.0, 0.0, 0.0, 0.0
    eta, etad = pawl_state(c, m, theta_ra, f_1, xd_ra)
    delta = s * (eta - theta_g1)
    tau = c.K_g1 * delta + c.C_g1 * s * (etad - thd_g1)  # Eq. (10) as a unilateral contact
    M_ra = -s * m[M_PAWL] * tau if m[M_CONTACT] == CONTACT_SLIP else 0.0
    return s * tau, M_ra, delta, tau
