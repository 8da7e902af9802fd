"""The valve-event controller's rules, compiled (used by the Python loop and the compiled loop alike).

State lives in a float array ``ctrl`` (indices K_*). Phases: idle -> opening -> holding ->
closing -> closed (docs/model.md, "Drive, stop rule and the valve event"):
- at t_open: clutch open, pawls drive, +V square wave, watch the settled lift for the target;
- settled lift reaches the target: clutch hold, 0 V;
- at t_close: clutch close with the brake (or the escapement), square wave from the side away
  from the slider's;
- first seat contact while closing: 0 V, clutch hold.
The square wave flips at every drive_switch event in any phase.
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

K_PHASE, K_T_OPEN, K_T_CLOSE, K_LIFT, K_V, K_SWITCH, K_CLOSE_MODE, K_T_TARGET, K_T_SEATED, K_V_SEAT = range(10)
N_CTRL = 10
PHASE_IDLE, PHASE_OPENING, PHASE_HOLDING, PHASE_CLOSING, PHASE_CLOSED = 0.0, 1.0, 2.0, 3.0, 4.0
PHASE_NAMES = ("idle", "opening", "holding", "closing", "closed")
CLOSE_BRAKE, CLOSE_ESCAPEMENT = 0.0, 1.0


def make_ctrl(lift_m, t_open_s, t_close_s, voltage_V, switch_stroke_m, escapement: bool) -> np.ndarray:
    ctrl = np.full(N_CTRL, math.nan)
    ctrl[K_PHASE] = PHASE_IDLE
    ctrl[K_T_OPEN], ctrl[K_T_CLOSE], ctrl[K_LIFT] = t_open_s, t_close_s, lift_m
    ctrl[K_V], ctrl[K_SWITCH] = voltage_V, switch_stroke_m
    ctrl[K_CLOSE_MODE] = CLOSE_ESCAPEMENT if escapement else CLOSE_BRAKE
    return ctrl


@jit
def ctrl_next_time(ctrl):
    """Time of the next scheduled action, s (inf when none)."""
    phase = ctrl[K_PHASE]
    if phase == PHASE_IDLE:
        return ctrl[K_T_OPEN]
    if phase == PHASE_OPENING or phase == PHASE_HOLDING:
        return ctrl[K_T_CLOSE]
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
            engaged = set_clutch(x, m, c, CLUTCH_CLOSE, SENSE_DRIVE, 1.0)
        else:
            engaged = set_clutch(x, m, c, CLUTCH_CLOSE, SENSE_ESCAPE, 0.0)
        m[M_V] = ctrl[K_V] if x[X_RA] <= 0.0 else -ctrl[K_V]
        ctrl[K_PHASE] = PHASE_CLOSING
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
    elif ev == E_IMPACT and phase == PHASE_CLOSING:
        ctrl[K_V_SEAT] = value
        ctrl[K_T_SEATED] = t
        m[M_V] = 0.0
        engaged = set_clutch(x, m, c, CLUTCH_HOLD, SENSE_DRIVE if m[M_SENSE] != 0.0 else 0.0, 0.0)
        ctrl[K_PHASE] = PHASE_CLOSED
        return engaged
    return False
