"""What happens at an event, and the clutch input: the hybrid model's discrete rules, compiled.

One implementation, used by the Python loop of :class:`valve_actuator.control.hybrid.Simulator` and by the
fully compiled loop of the fast solver. Rules (docs/model.md, "Ratchet", "Valve seat"):

- pawl_reversal: slider stops. Drive: the other pawl takes over if the net slider force beats
  what it must push (-p F_k > f_1 tau), else both pawls hold the slider (stick); with nothing to
  hold (tau <= 0) the pawls leave the wheel. Escapement: the other pallet always takes over. The
  pawl tip re-anchors where it is (eta continuous).
- pawl_loss: contact free (and engaged again at once if a pawl is already due).
- pawl_engage: slip with the pawl of the slider's direction (stick if the slider is at rest, in
  drive), tip anchored at the wheel angle (delta = 0).
- stick_exit_pos / _neg: slip with pawl +1 / -1.
- seat_impact: rebound xd_v -> -e xd_v, or rest on the seat when slower than the rest speed and
  the seat must push; seat_liftoff: the valve leaves the seat.
- drive_switch and lift_level belong to the controller; here they change nothing.
"""

from __future__ import annotations

import math

from .._jit import jit
from .link import slider_spring_force
from .rhs import lift_force
from .ratchet import pawl_state
from .slider_crank import crank_kinematics
from .state import (
    CONTACT_FREE,
    CONTACT_SLIP,
    CONTACT_STICK,
    E_ENGAGE,
    E_IMPACT,
    E_LIFTOFF,
    E_LOSS,
    E_REVERSAL,
    E_STICK_NEG,
    E_STICK_POS,
    M_BRAKE,
    M_CLUTCH,
    M_CLUTCH_B,
    M_CONTACT,
    M_ETA0,
    M_HOLD_TH1,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_THRA0,
    SENSE_DRIVE,
    SENSE_RELEASED,
    SENSE_ESCAPE,
    SENSE_LITERAL,
    TH_G1,
    THD_G1,
    X_M1,
    X_RA,
    X_V,
    XD_M1,
    XD_RA,
    XD_V,
)


@jit
def engage(x, m, c):
    """Seat the free pawl on the wheel now (rule pawl_engage)."""
    theta_ra = crank_kinematics(c, x[X_RA])[0]
    m[M_ETA0] = x[TH_G1]
    m[M_THRA0] = theta_ra
    xd = x[XD_RA]
    if xd == 0.0 and m[M_SENSE] == SENSE_DRIVE:
        m[M_CONTACT] = CONTACT_STICK
    else:
        if xd == 0.0:
            F_k = slider_spring_force(c, x[X_M1], x[XD_M1], x[X_RA], 0.0)
            xd = F_k if F_k != 0.0 else 1.0
        m[M_PAWL] = math.copysign(1.0, xd)
        m[M_CONTACT] = CONTACT_SLIP


@jit
def engage_if_due(x, m, c):
    """A free pawl whose tip already outruns the wheel (drive) or is outrun (escapement) engages now.

    Returns True when it engaged.
    """
    if m[M_CONTACT] != CONTACT_FREE or m[M_SENSE] == SENSE_LITERAL or m[M_SENSE] == SENSE_RELEASED:
        return False
    f_1 = crank_kinematics(c, x[X_RA])[1]
    if m[M_SENSE] * (f_1 * abs(x[XD_RA]) - x[THD_G1]) > 0.0:
        engage(x, m, c)
        return True
    return False


@jit
def set_clutch(x, m, c, clutch, sense, brake):
    """Clutch input: +1 open, -1 close, 0 hold; pawl sense +1 drive / -1 escapement; brake 0/1.

    The mesh deflection stays continuous (the clutch locks where it is); the hold angle of the
    first gear is taken now. When the pawls change flanks they leave the wheel and re-engage by
    the engage rule (the elastic energy of the old contact, if any, is dissipated).
    Returns True when a pawl engaged at once.
    """
    beta = m[M_CLUTCH] * x[TH_G1] + m[M_CLUTCH_B]
    m[M_CLUTCH_B] = beta - clutch * x[TH_G1]
    m[M_CLUTCH] = clutch
    m[M_HOLD_TH1] = x[TH_G1]
    m[M_BRAKE] = brake
    if m[M_SENSE] == SENSE_LITERAL:
        return False
    if sense != m[M_SENSE]:
        m[M_SENSE] = sense
        m[M_CONTACT] = CONTACT_FREE
        return engage_if_due(x, m, c)
    return False


@jit
def apply_transition(ev, x, m, c, t):
    """Apply the plant rule of event ev to (x, m) in place.

    Returns (value to log, 1.0 if a pawl engaged at once after a contact loss else 0.0).
    """
    if ev == E_IMPACT:
        v_seat = x[XD_V]
        x[X_V] = 0.0
        if abs(v_seat) > c.seat_v_rest:
            x[XD_V] = -c.seat_e * v_seat
        else:
            x[XD_V] = 0.0
            # rest on the seat only if the seat must push: a seated valve's contact force is >= 0
            if lift_force(c, x, m, t) <= 0.0:
                m[M_SEATED] = 1.0
        return v_seat, 0.0
    if ev == E_LIFTOFF:
        m[M_SEATED] = 0.0
        return 0.0, 0.0
    theta_ra, f_1, _f_2, _S = crank_kinematics(c, x[X_RA])
    if ev == E_REVERSAL:
        eta = pawl_state(c, m, theta_ra, f_1, 0.0)[0]
        m[M_ETA0] = eta
        m[M_THRA0] = theta_ra
        s = m[M_SENSE]
        p = m[M_PAWL]
        F_k = slider_spring_force(c, x[X_M1], x[XD_M1], x[X_RA], 0.0)
        tau = c.K_g1 * s * (eta - x[TH_G1]) - c.C_g1 * s * x[THD_G1]
        if tau <= 0.0:
            m[M_CONTACT] = CONTACT_FREE  # nothing to hold: the pawls leave the wheel
        elif s == SENSE_ESCAPE or -p * F_k > f_1 * tau:
            m[M_PAWL] = -p
            m[M_CONTACT] = CONTACT_SLIP
        else:
            m[M_CONTACT] = CONTACT_STICK
            x[XD_RA] = 0.0
    elif ev == E_LOSS:
        m[M_CONTACT] = CONTACT_FREE
        if engage_if_due(x, m, c):
            return 0.0, 1.0
    elif ev == E_STICK_POS or ev == E_STICK_NEG:
        eta = pawl_state(c, m, theta_ra, f_1, 0.0)[0]
        m[M_ETA0] = eta
        m[M_THRA0] = theta_ra
        m[M_PAWL] = 1.0 if ev == E_STICK_POS else -1.0
        m[M_CONTACT] = CONTACT_SLIP
    elif ev == E_ENGAGE:
        engage(x, m, c)
    return 0.0, 0.0
