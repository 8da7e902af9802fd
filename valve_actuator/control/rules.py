"""The valve-event controller's rules, compiled (used by the Python loop and the compiled loop alike).

State lives in a float array ``ctrl`` (indices K_*). Phases: idle -> opening -> holding ->
closing -> closed (docs/model.md, "Drive, stop rule and the valve event"):
- at t_open: clutch open, pawls drive, +V square wave, watch the settled lift for the target;
- settled lift reaches the target: clutch hold, 0 V;
- at t_close: clutch close with the brake (or the escapement), square wave from the side away
  from the slider's;
- first seat contact while closing: 0 V, clutch hold.
The square wave flips at every drive_switch event in any phase.

Landing (optional; docs/model.md, "Landing"): the close runs with the brake at a low coil
current (a fast descent); a comparator on the stem sensor sees the lift fall through a landing
level and, one sensor delay later, the controller drops the drive to a landing voltage and raises
the brake, so the valve is stepped onto its seat slowly. Without it (landing level nan) the close
is the open-loop one of Section 4 with the brake at its full coil current.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import jit
from ..model.state import (
    CLUTCH_CLOSE,
    CLUTCH_HOLD,
    CLUTCH_OPEN,
    E_IMPACT,
    E_LEVEL,
    E_SWITCH,
    M_BRAKE,
    M_LEVEL,
    M_LEVEL_DIR,
    M_LEVEL_SRC,
    M_SENSE,
    M_V,
    M_X_SWITCH,
    SENSE_DRIVE,
    SENSE_ESCAPE,
    X_RA,
)
from ..model.transitions import set_clutch

(K_PHASE, K_T_OPEN, K_T_CLOSE, K_LIFT, K_V, K_SWITCH, K_CLOSE_MODE, K_T_TARGET, K_T_SEATED, K_V_SEAT,
 K_L_LAND, K_V_LAND, K_B_FAST, K_B_LAND, K_DELAY, K_T_LAND,
 K_TRIM_LEVEL, K_TRIM_T1, K_TRIM_D, K_TRIM_T, K_TRIM_B, K_V_CLOSE) = range(22)
N_CTRL = 22
# close trim: the brake is rescaled once, where the lift falls through the trim level, so that the
# rest of the descent takes the time left to the commanded 1 mm instant; descent time ~ brake^TRIM_BETA
TRIM_BETA = 0.9  # from the brake table of docs/model.md section 6 (C_b 3 -> 5: 7.56 -> 11.92 ms)
TRIM_B_MIN, TRIM_B_MAX = 0.4, 1.3  # of the full coil current: 1.3 keeps C_b = 6.5, inside RK4's bound (section 6)
PHASE_IDLE, PHASE_OPENING, PHASE_HOLDING, PHASE_CLOSING, PHASE_CLOSED = 0.0, 1.0, 2.0, 3.0, 4.0
PHASE_NAMES = ("idle", "opening", "holding", "closing", "closed")
CLOSE_BRAKE, CLOSE_ESCAPEMENT = 0.0, 1.0


def make_ctrl(
    lift_m, t_open_s, t_close_s, voltage_V, switch_stroke_m, escapement: bool, landing=None
) -> np.ndarray:
    """``landing``: (level m, voltage V, brake while descending, brake while landing, sensor delay s) or None.

    The brake values are fractions of the brake's full coil current (C_brake at 1).
    """
    ctrl = np.full(N_CTRL, math.nan)
    ctrl[K_PHASE] = PHASE_IDLE
    ctrl[K_T_OPEN], ctrl[K_T_CLOSE], ctrl[K_LIFT] = t_open_s, t_close_s, lift_m
    ctrl[K_V], ctrl[K_SWITCH] = voltage_V, switch_stroke_m
    ctrl[K_CLOSE_MODE] = CLOSE_ESCAPEMENT if escapement else CLOSE_BRAKE
    ctrl[K_B_FAST] = 1.0
    if landing is not None:
        ctrl[K_L_LAND], ctrl[K_V_LAND], ctrl[K_B_FAST], ctrl[K_B_LAND], ctrl[K_DELAY] = landing
    return ctrl


@jit
def _watch_down(m, level):
    m[M_LEVEL] = level
    m[M_LEVEL_DIR] = -1.0
    m[M_LEVEL_SRC] = 0.0


@jit
def ctrl_next_time(ctrl):
    """Time of the next scheduled action, s (inf when none)."""
    phase = ctrl[K_PHASE]
    if phase == PHASE_IDLE:
        return ctrl[K_T_OPEN]
    if phase == PHASE_OPENING or phase == PHASE_HOLDING:
        return ctrl[K_T_CLOSE]
    if phase == PHASE_CLOSING and ctrl[K_T_LAND] == ctrl[K_T_LAND]:  # a landing action is due
        return ctrl[K_T_LAND]
    return math.inf


@jit
def ctrl_on_time(t, x, m, c, ctrl):
    """The scheduled action at time t. Returns True when a pawl engaged at once."""
    phase = ctrl[K_PHASE]
    engaged = False
    if phase == PHASE_IDLE:
        m[M_X_SWITCH] = ctrl[K_SWITCH]
        sense = m[M_SENSE] if m[M_SENSE] == 0.0 else SENSE_DRIVE
        engaged = set_clutch(x, m, c, CLUTCH_OPEN, sense, 0.0)
        m[M_V] = ctrl[K_V]
        m[M_LEVEL] = ctrl[K_LIFT]
        m[M_LEVEL_DIR] = 1.0
        m[M_LEVEL_SRC] = 1.0  # the settled lift G_static * beta
        ctrl[K_PHASE] = PHASE_OPENING
    elif phase == PHASE_OPENING or phase == PHASE_HOLDING:
        m[M_LEVEL_DIR] = 0.0
        if ctrl[K_CLOSE_MODE] == CLOSE_BRAKE:
            engaged = set_clutch(x, m, c, CLUTCH_CLOSE, SENSE_DRIVE, ctrl[K_B_FAST])
        else:
            engaged = set_clutch(x, m, c, CLUTCH_CLOSE, SENSE_ESCAPE, 0.0)
        v_close = ctrl[K_V_CLOSE] if ctrl[K_V_CLOSE] == ctrl[K_V_CLOSE] else ctrl[K_V]  # nan: the full drive
        m[M_V] = v_close if x[X_RA] <= 0.0 else -v_close
        if ctrl[K_TRIM_LEVEL] == ctrl[K_TRIM_LEVEL]:  # watch the stem sensor for the trim level
            _watch_down(m, ctrl[K_TRIM_LEVEL])
        elif ctrl[K_L_LAND] == ctrl[K_L_LAND]:  # ... or for the landing level
            _watch_down(m, ctrl[K_L_LAND])
        ctrl[K_PHASE] = PHASE_CLOSING
    elif phase == PHASE_CLOSING:  # the landing action, one sensor delay after the comparator tripped
        m[M_V] = ctrl[K_V_LAND] if m[M_V] >= 0.0 else -ctrl[K_V_LAND]
        m[M_BRAKE] = ctrl[K_B_LAND]
        ctrl[K_T_LAND] = math.inf
    return engaged


@jit
def ctrl_on_event(t, x, m, c, ctrl, ev, value):
    """React to event ev (value: what it logged). Returns True when a pawl engaged at once."""
    phase = ctrl[K_PHASE]
    if ev == E_SWITCH:
        m[M_V] = -m[M_V]
    elif ev == E_LEVEL and phase == PHASE_OPENING:
        engaged = set_clutch(x, m, c, CLUTCH_HOLD, m[M_SENSE], 0.0)
        m[M_V] = 0.0
        m[M_LEVEL_DIR] = 0.0
        ctrl[K_T_TARGET] = t
        ctrl[K_PHASE] = PHASE_HOLDING
        return engaged
    elif ev == E_LEVEL and phase == PHASE_CLOSING:
        m[M_LEVEL_DIR] = 0.0
        if ctrl[K_TRIM_LEVEL] == ctrl[K_TRIM_LEVEL] and ctrl[K_TRIM_T] != ctrl[K_TRIM_T]:
            ctrl[K_TRIM_T] = t
            if ctrl[K_TRIM_D] == ctrl[K_TRIM_D]:  # nan: nothing learned yet, only measure the crossing
                left = ctrl[K_TRIM_T1] - t
                ratio = left / ctrl[K_TRIM_D] if left > 0.0 else 0.0
                b = m[M_BRAKE] * ratio ** (1.0 / TRIM_BETA) if ratio > 0.0 else TRIM_B_MIN
                b = min(max(b, TRIM_B_MIN), TRIM_B_MAX)
                m[M_BRAKE] = math.floor(b * 64.0 + 0.5) / 64.0  # the coil current's resolution (the linear parts' key)
            ctrl[K_TRIM_B] = m[M_BRAKE]
            if ctrl[K_L_LAND] == ctrl[K_L_LAND]:
                _watch_down(m, ctrl[K_L_LAND])
        else:
            ctrl[K_T_LAND] = t + ctrl[K_DELAY]
    elif ev == E_IMPACT and phase == PHASE_CLOSING:
        ctrl[K_V_SEAT] = value
        ctrl[K_T_SEATED] = t
        m[M_V] = 0.0
        engaged = set_clutch(x, m, c, CLUTCH_HOLD, SENSE_DRIVE if m[M_SENSE] != 0.0 else 0.0, 0.0)
        ctrl[K_PHASE] = PHASE_CLOSED
        return engaged
    return False
