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
    SENSE_RELEASED,
    SENSE_ESCAPE,
    M_CLUTCH,
    M_CLUTCH_B,
    TH_G1,
    X_RA,
    X_V,
)
from ..model.transitions import set_clutch

(K_PHASE, K_T_OPEN, K_T_CLOSE, K_LIFT, K_V, K_SWITCH, K_CLOSE_MODE, K_T_TARGET, K_T_SEATED, K_V_SEAT,
 K_L_LAND, K_V_LAND, K_B_FAST, K_B_LAND, K_DELAY, K_T_LAND,
 K_TRIM_LEVEL, K_TRIM_T1, K_TRIM_D, K_TRIM_T, K_TRIM_B, K_V_CLOSE) = range(22)
N_CTRL_OPEN = 22  # the open-loop slots; the closed loop's follow (N_CTRL in all)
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
    # every controller keeps the fast solver's step ramp across the compiled loop's returns to Python
    # (a missing linear part, a communication step's end): results then do not depend on what the
    # process's table already held (docs/model.md section 9b)
    ctrl[K_RAMP] = 1.0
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
    if ctrl[K_CL] == 1.0:
        return cl_next_time(ctrl)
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
    if ctrl[K_CL] == 1.0:
        return cl_on_time(t, x, m, c, ctrl)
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
    if ctrl[K_CL] == 1.0:
        return cl_on_event(t, x, m, c, ctrl, ev, value)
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


# --- the closed loop (docs/model.md section 22): sampled, and it sees only its sensors -------------
# Its state and settings follow the open-loop slots; all nan when the event is open loop, so the
# open-loop rules above run exactly as before.
(K_CL, K_TS, K_T_SAMPLE, K_NS, K_SEED, K_NOISE, K_RES, K_LAT, K_Y0, K_Y1, K_Y2, K_Y3,
 K_XH, K_VH, K_ALPHA, K_BETA, K_I, K_A_COIL, K_LEVEL_MAX, K_I_STEPS,
 K_VLAND, K_ADEC, K_KLOOP, K_MEFF, K_KSPR, K_GAIN_C, K_SMIN, K_QUIET,
 K_T_LEAD, K_APP_ZONE, K_APP_B, K_V_CL_CLOSE, K_I_CMD, K_X_NOW, K_V_NOW,
 K_I_FLOOR, K_I_HOLD, K_T_LOCK, K_LOCKED, K_I_SETTLE, K_T_SETTLE, K_LATCH_ENC, K_TAU_X, K_FLOOR_HI, K_X_FLOOR, K_XRA_PREV, K_STALL_N, K_STALL_EPS,
 K_LAST_ZONE, K_LAST_FRAC, K_LAST_ON, K_LAST_DONE, K_ENC_RES, K_S_PREV, K_RAMP, K_APP_B0,
 K_SHAPE_N, K_SHAPE_DT, K_SHAPE_K, K_SHAPE_T, K_SHAPE_V0, K_SHAPE_V1, K_SHAPE_OPEN, K_RELEASE, K_REL_V0, K_REL_T0) = range(N_CTRL_OPEN, N_CTRL_OPEN + 66)
N_CTRL = N_CTRL_OPEN + 66
RELEASE_RETURN_S = 2e-3  # the released slider's voltage ramps back to 0 over this (a few of its ringing periods)
# K_SHAPE_*: the opening's shaped drive (docs/model.md section 18): each edge of the drive is a staircase of
# K_SHAPE_N steps K_SHAPE_DT apart from K_SHAPE_V0 to K_SHAPE_V1, K_SHAPE_K of them taken, the next at K_SHAPE_T
# (inf: none due); K_SHAPE_OPEN 1: the open command's edge 0 -> V is shaped too. K_SHAPE_N nan: the square wave
# K_RAMP: the fast solver's step ramp (1: the next steps grow from h/8), kept here so that where the compiled
# loop returns to Python (a missing linear part, the end of a communication step) does not restart it
MAX_LATENCY_SAMPLES = 4  # the delay line K_Y0..K_Y3


@jit
def _mix64(z):
    """splitmix64's finaliser: a counter-based generator, so sample k's noise depends on (seed, k) only."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@jit
def sensor_noise(seed, k):
    """Standard normal noise of stem sensor sample k (Box-Muller on two hashed uniforms), reproducible bit for bit."""
    base = np.uint64(int(seed)) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(2 * int(k)) * np.uint64(0xD1B54A32D192ED03)
    u1 = (float(_mix64(base) >> np.uint64(11)) + 0.5) * 2.0**-53
    u2 = (float(_mix64(base + np.uint64(1)) >> np.uint64(11)) + 0.5) * 2.0**-53
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@jit
def _sense(x, ctrl):
    """Take stem sensor sample number K_NS now; return the one the controller may use (K_LAT samples old)."""
    k = ctrl[K_NS]
    y = x[X_V] + ctrl[K_NOISE] * sensor_noise(ctrl[K_SEED], k)
    res = ctrl[K_RES]
    if res > 0.0:
        y = res * math.floor(y / res + 0.5)
    lat = int(ctrl[K_LAT])
    # the delay line: K_Y0 is the newest sample
    for j in range(MAX_LATENCY_SAMPLES - 1, 0, -1):
        ctrl[K_Y0 + j] = ctrl[K_Y0 + j - 1]
    ctrl[K_Y0] = y
    ctrl[K_NS] = k + 1.0
    if k < lat:  # nothing has arrived yet: the valve is known to be seated at the open command
        return 0.0, False
    return ctrl[K_Y0 + lat], True


@jit
def _model_accel(ctrl, xh, vh, level, closing):
    """The estimator's model of the valve: while closing the pawls are free and the train is the valve
    spring against the brake, m_eff a = -K_v x - C(level) v (rigid chain); otherwise no model (the drive's
    force is not measured), a = 0."""
    if not closing:
        return 0.0
    return (-ctrl[K_KSPR] * xh - ctrl[K_GAIN_C] * level * vh) / ctrl[K_MEFF]


@jit
def _estimate(x, m, ctrl, closing):
    """Alpha-beta observer on the stem sensor, the model's acceleration in its prediction, then predicted
    over the sensor's latency to now. Sets K_XH, K_VH (at the sample's instant) and K_X_NOW, K_V_NOW."""
    y, ok = _sense(x, ctrl)
    ts = ctrl[K_TS]
    level = m[M_BRAKE]
    xh, vh = ctrl[K_XH], ctrl[K_VH]
    if ok:
        a = _model_accel(ctrl, xh, vh, level, closing)
        xp = xh + vh * ts + 0.5 * a * ts * ts
        vp = vh + a * ts
        r = y - xp
        xh = xp + ctrl[K_ALPHA] * r
        vh = vp + ctrl[K_BETA] / ts * r
        ctrl[K_XH], ctrl[K_VH] = xh, vh
    for _ in range(int(ctrl[K_LAT])):
        a = _model_accel(ctrl, xh, vh, level, closing)
        xh, vh = xh + vh * ts + 0.5 * a * ts * ts, vh + a * ts
    ctrl[K_X_NOW], ctrl[K_V_NOW] = xh, vh


@jit
def _coil(m, ctrl, i_des):
    """The brake coil: command i_cmd (a fraction of i_max, saturated, on the driver's current steps) for the
    wanted current i_des, chosen so that the first-order coil would reach it by the next sample; the level
    of this sample interval is the one of the current the coil has now (held between samples), and the
    current at the next sample is the exact first-order response to the command."""
    i = ctrl[K_I]
    a = ctrl[K_A_COIL]  # exp(-T_s / tau)
    i_cmd = i + (i_des - i) / (1.0 - a) if a < 1.0 else i_des
    steps = ctrl[K_I_STEPS]
    i_cmd = min(max(math.floor(i_cmd * steps + 0.5) / steps, 0.0), 1.0)
    ctrl[K_I_CMD] = i_cmd
    # eddy-current brake at low slip: C = C_max (i / i_max)^2, as a level of C_brake; quantised like the
    # linear parts' key (event_loop.BRAKE_KEY_STEPS)
    m[M_BRAKE] = math.floor(ctrl[K_LEVEL_MAX] * i * i * 64.0 + 0.5) / 64.0
    ctrl[K_I] = i_cmd + (i - i_cmd) * a


@jit
def _close_law(ctrl):
    """The wanted coil current (fraction of i_max) for the descent: track the descent-speed profile
    s_ref(x) = min(sqrt(v_land^2 + 2 a_dec x), v_land + x / tau_x) (s = -v, the descent speed; the
    second term an exponential approach to the seat) by feedback linearisation of the rigid chain,
    m_eff ds/dt = K_v x - C s:  C = (K_v x - m_eff (ds_ref/dt + k (s_ref - s))) / s."""
    x = max(ctrl[K_X_NOW], 0.0)
    s = -ctrl[K_V_NOW]
    v_land = ctrl[K_VLAND]
    s_curve = math.sqrt(v_land * v_land + 2.0 * ctrl[K_ADEC] * x)
    s_lin = v_land + x / ctrl[K_TAU_X]
    if s_lin < s_curve:
        s_ref = s_lin
        sd_ref = -max(s, 0.0) / ctrl[K_TAU_X]
    else:
        s_ref = s_curve
        sd_ref = -ctrl[K_ADEC] / s_curve * max(s, 0.0)  # d s_ref/dt = (d s_ref/dx)(dx/dt)
    force = ctrl[K_KSPR] * x - ctrl[K_MEFF] * (sd_ref + ctrl[K_KLOOP] * (s_ref - s))
    c_valve = force / max(s, ctrl[K_SMIN])
    level = c_valve / ctrl[K_GAIN_C]
    if level <= 0.0:
        return 0.0
    return math.sqrt(min(level / ctrl[K_LEVEL_MAX], 1.0))


@jit
def _floor_current(ctrl):
    """The least brake while descending, as a coil current: the level K_I_FLOOR (of C_brake) high above
    the seat, rising linearly to K_FLOOR_HI over the last K_X_FLOOR of lift, where the train's ringing
    must be damped before the valve lands (the brake damps it only while the pawls are free)."""
    u = min(max(1.0 - ctrl[K_X_NOW] / ctrl[K_X_FLOOR], 0.0), 1.0) if ctrl[K_X_FLOOR] > 0.0 else 0.0
    level = ctrl[K_I_FLOOR] + (ctrl[K_FLOOR_HI] - ctrl[K_I_FLOOR]) * u
    # ... but never more than the level at which the spring alone would descend at the landing speed:
    # the valve spring has no preload, so a fixed brake would hold the valve above its seat for ever
    x = max(ctrl[K_X_NOW], 0.0)
    level = min(level, ctrl[K_KSPR] * x / (ctrl[K_VLAND] * ctrl[K_GAIN_C]))
    return math.sqrt(min(max(level, 0.0) / ctrl[K_LEVEL_MAX], 1.0))


@jit
def _approach_current(ctrl):
    """The opening's brake, scheduled on the estimated lift: zero below the approach zone, from K_APP_B0 at
    its start rising linearly to K_APP_B (fractions of i_max) at the target (K_APP_B0 = K_APP_B: a constant
    brake over the zone; K_APP_B0 = 0: the ramp)."""
    zone = ctrl[K_APP_ZONE]
    if not (zone > 0.0):
        return 0.0
    u = (ctrl[K_X_NOW] - (ctrl[K_LIFT] - zone)) / zone
    if u < 0.0:
        return 0.0
    b0 = ctrl[K_APP_B0]
    return b0 + (ctrl[K_APP_B] - b0) * min(u, 1.0)


@jit
def _shaping(ctrl):
    """The opening's drive is shaped (a staircase per edge) rather than square."""
    return ctrl[K_SHAPE_N] >= 2.0  # nan (the default): square


@jit
def _drive_target(m, ctrl):
    """The level the opening's drive is heading for: the staircase's last level while one runs, else the applied one."""
    if _shaping(ctrl) and ctrl[K_SHAPE_T] < math.inf:
        return ctrl[K_SHAPE_V1]
    return m[M_V]


@jit
def _drive_to(t, m, ctrl, v1):
    """Move the opening's drive to v1: at once (the square wave), or shaped, as a staircase of K_SHAPE_N equal steps
    K_SHAPE_DT apart, the first now. A voltage step excites the stack's ringing (the stack on K_a and the link,
    docs/model.md section 18); N equal steps T/N apart leave none of a linear mode of period T, since the N
    responses cancel (the N-th roots of unity sum to zero): the rise time N DT is set to that period."""
    if not _shaping(ctrl):
        m[M_V] = v1
        return
    v0 = m[M_V]
    ctrl[K_SHAPE_V0], ctrl[K_SHAPE_V1] = v0, v1
    ctrl[K_SHAPE_K] = 1.0
    m[M_V] = v0 + (v1 - v0) / ctrl[K_SHAPE_N]
    ctrl[K_SHAPE_T] = t + ctrl[K_SHAPE_DT]


@jit
def _shape_step(m, ctrl):
    """The staircase's next step (a scheduled action of the opening)."""
    k = ctrl[K_SHAPE_K] + 1.0
    n = ctrl[K_SHAPE_N]
    ctrl[K_SHAPE_K] = k
    if k >= n:
        m[M_V] = ctrl[K_SHAPE_V1]
        ctrl[K_SHAPE_T] = math.inf
    else:
        v0 = ctrl[K_SHAPE_V0]
        m[M_V] = v0 + (ctrl[K_SHAPE_V1] - v0) * k / n
        ctrl[K_SHAPE_T] = ctrl[K_SHAPE_T] + ctrl[K_SHAPE_DT]  # on the staircase's own clock, from its first step


@jit
def _stall_flip(t, x, m, ctrl):
    """A switch point that follows the stroke: when the slider sensor (sampled, K_STALL_EPS resolution)
    shows the slider not advancing in the driven sense for two samples before it reached the square
    wave's switch point (the approach brake eats the stroke), flip the polarity now. Off when
    K_STALL_EPS is nan or the drive is off."""
    eps = ctrl[K_STALL_EPS]
    if not (eps > 0.0) or m[M_V] == 0.0:
        return
    if _shaping(ctrl) and ctrl[K_SHAPE_T] < math.inf:  # an edge is under way: the stroke is being reversed already
        return
    y = eps * math.floor(x[X_RA] / eps + 0.5)
    prev = ctrl[K_XRA_PREV]
    ctrl[K_XRA_PREV] = y
    if prev != prev:
        return
    if math.copysign(1.0, m[M_V]) * (y - prev) <= 0.0 and abs(y) < m[M_X_SWITCH]:
        ctrl[K_STALL_N] += 1.0
        if ctrl[K_STALL_N] >= 2.0:
            _drive_to(t, m, ctrl, -m[M_V])
            ctrl[K_STALL_N] = 0.0
    else:
        ctrl[K_STALL_N] = 0.0


@jit
def _encoder_lift(x, m, c, ctrl):
    """The clutch shaft encoder's reading as a settled lift, G_static beta (docs/model.md section 7), on the
    encoder's counts (K_ENC_RES rad; 0: exact)."""
    beta = m[M_CLUTCH] * x[TH_G1] + m[M_CLUTCH_B]
    res = ctrl[K_ENC_RES]
    if res > 0.0:
        beta = res * math.floor(beta / res + 0.5)
    return c.G_static * beta


@jit
def _last_stroke(x, m, c, ctrl):
    """At a drive switch of the opening: the stroke about to start is the last one when the encoder's
    settled lift is less than K_LAST_ZONE below the target; it runs at K_LAST_FRAC of the drive, so it
    arrives at the target slower and the latch clamps a train that rings less. Once per event."""
    if not (ctrl[K_LAST_ZONE] > 0.0) or ctrl[K_LAST_DONE] == 1.0 or m[M_V] == 0.0:
        return
    if ctrl[K_LIFT] - _encoder_lift(x, m, c, ctrl) < ctrl[K_LAST_ZONE]:
        m[M_V] = math.copysign(ctrl[K_V] * ctrl[K_LAST_FRAC], m[M_V])
        ctrl[K_LAST_ON], ctrl[K_LAST_DONE] = 1.0, 1.0
        ctrl[K_S_PREV] = math.nan
        ctrl[K_STALL_N] = 0.0


@jit
def _last_stroke_stall(t, x, m, c, ctrl):
    """The reduced last stroke stalled short of the target (the encoder's settled lift has not risen for two
    samples: the stroke's force no longer beats the valve spring's load): the full drive back, so the
    opening still latches (the square wave goes on from there as in the open loop).

    Counted only while the square wave's comparator has the slider inside its switch points (|x_ra| below
    M_X_SWITCH): beyond them the slider is still over-travelling or turning round from the previous stroke, the
    pawls hand over and the wheel stands for 100-150 us whatever the new stroke's drive; that dwell is no stall
    (docs/model.md 22.4, "The schedule in the engine")."""
    s = _encoder_lift(x, m, c, ctrl)
    prev = ctrl[K_S_PREV]
    ctrl[K_S_PREV] = s
    if prev != prev:
        return
    if s <= prev and abs(x[X_RA]) < m[M_X_SWITCH]:
        ctrl[K_STALL_N] += 1.0
        if ctrl[K_STALL_N] >= 2.0:
            _drive_to(t, m, ctrl, math.copysign(ctrl[K_V], _drive_target(m, ctrl)))
            ctrl[K_LAST_ON] = 0.0
    else:
        ctrl[K_STALL_N] = 0.0


@jit
def cl_next_time(ctrl):
    phase = ctrl[K_PHASE]
    if phase == PHASE_IDLE:
        return ctrl[K_T_OPEN]
    if phase == PHASE_OPENING or phase == PHASE_HOLDING:
        t_next = min(ctrl[K_T_CLOSE], ctrl[K_T_SAMPLE])
        if phase == PHASE_OPENING and ctrl[K_SHAPE_T] < t_next:  # a step of the shaped drive's staircase (nan: none)
            t_next = ctrl[K_SHAPE_T]
        return t_next
    if phase == PHASE_CLOSING:
        return ctrl[K_T_SAMPLE]
    return math.inf


@jit
def cl_on_time(t, x, m, c, ctrl):
    """The closed loop's scheduled actions: the open and close commands and the sensor samples.
    K_QUIET says whether the action only moved the brake level (the fast solver then keeps its steps)."""
    phase = ctrl[K_PHASE]
    engaged = False
    ctrl[K_QUIET] = 0.0
    if phase == PHASE_IDLE:
        m[M_X_SWITCH] = ctrl[K_SWITCH]
        sense = m[M_SENSE] if m[M_SENSE] == 0.0 else SENSE_DRIVE
        engaged = set_clutch(x, m, c, CLUTCH_OPEN, sense, 0.0)
        if _shaping(ctrl):
            ctrl[K_SHAPE_T] = math.inf
        if _shaping(ctrl) and ctrl[K_SHAPE_OPEN] == 1.0:
            m[M_V] = 0.0
            _drive_to(t, m, ctrl, ctrl[K_V])
        else:
            m[M_V] = ctrl[K_V]
        if ctrl[K_LATCH_ENC] == 1.0:  # the latch on the clutch shaft's encoder: the settled lift, as in the open loop
            m[M_LEVEL] = ctrl[K_LIFT]
            m[M_LEVEL_DIR] = 1.0
            m[M_LEVEL_SRC] = 1.0
        else:  # the latch on the stem sensor's samples
            m[M_LEVEL_DIR] = 0.0
        ctrl[K_PHASE] = PHASE_OPENING
        ctrl[K_T_SAMPLE] = t
        ctrl[K_NS] = 0.0
        ctrl[K_XH], ctrl[K_VH], ctrl[K_I] = 0.0, 0.0, 0.0
        ctrl[K_XRA_PREV], ctrl[K_STALL_N] = math.nan, 0.0
        ctrl[K_LAST_ON], ctrl[K_LAST_DONE], ctrl[K_S_PREV] = 0.0, 0.0, math.nan
        return engaged
    if (phase == PHASE_OPENING or phase == PHASE_HOLDING) and t >= ctrl[K_T_CLOSE]:
        m[M_LEVEL_DIR] = 0.0  # a target never reached (above what the train lifts): no latch any more
        # K_RELEASE 1: the pawls are lifted off the wheel for the descent (none can catch it), dropped back at the lock
        engaged = set_clutch(x, m, c, CLUTCH_CLOSE, SENSE_RELEASED if ctrl[K_RELEASE] == 1.0 else SENSE_DRIVE, m[M_BRAKE])
        if ctrl[K_RELEASE] == 1.0:
            # the drive holds the slider where the pawls leave it, so the released slider does not ring: the voltage
            # whose unloaded stroke puts it there (x_ra = lever_m x_a, x_a = B_v v / K_a, Eqs. (3), (6)); then it brings
            # it back to 0 V over RELEASE_RETURN_S,
            # a step at every sensor sample, so that the pawls drop back at the lock onto a slider at rest near x_ra = 0
            v_hold = x[X_RA] * c.K_a / (c.B_v * c.lever_m)
            ctrl[K_REL_V0] = min(max(v_hold, -abs(ctrl[K_V])), abs(ctrl[K_V]))
            ctrl[K_REL_T0] = t
            m[M_V] = ctrl[K_REL_V0]
        else:
            v = ctrl[K_V_CL_CLOSE]
            m[M_V] = v if x[X_RA] <= 0.0 else -v
        ctrl[K_PHASE] = PHASE_CLOSING
        return engaged
    if phase == PHASE_OPENING and ctrl[K_SHAPE_T] <= t:  # the shaped drive's next step (a sample due now comes next)
        _shape_step(m, ctrl)
        return engaged
    # a sensor sample
    closing = phase == PHASE_CLOSING
    _estimate(x, m, ctrl, closing)
    v0 = m[M_V]
    if phase == PHASE_OPENING:
        if ctrl[K_LATCH_ENC] != 1.0 and ctrl[K_X_NOW] + ctrl[K_T_LEAD] * max(ctrl[K_V_NOW], 0.0) >= ctrl[K_LIFT]:
            # latch: the lift the valve will coast to reaches the target. The drive stops; the clutch
            # stays open for K_T_LOCK, the pawls free and the brake on, so the coast and the train's
            # ringing are damped at shaft G (clamped in the hold, G would hardly move and the brake could not)
            m[M_V] = 0.0
            ctrl[K_T_TARGET] = t
            ctrl[K_PHASE] = PHASE_HOLDING
            ctrl[K_LOCKED] = 0.0
            if ctrl[K_T_LOCK] > 0.0:
                _coil(m, ctrl, ctrl[K_I_HOLD])
            else:  # lock at once, as the open loop does
                _coil(m, ctrl, 0.0)
                engaged = set_clutch(x, m, c, CLUTCH_HOLD, m[M_SENSE], m[M_BRAKE])
                ctrl[K_LOCKED] = 1.0
        else:
            _coil(m, ctrl, _approach_current(ctrl))
            _stall_flip(t, x, m, ctrl)
            if ctrl[K_LAST_ON] == 1.0:
                _last_stroke_stall(t, x, m, c, ctrl)
    elif phase == PHASE_HOLDING:
        if ctrl[K_LOCKED] == 1.0:
            _coil(m, ctrl, 0.0)
        elif t >= ctrl[K_T_TARGET] + ctrl[K_T_LOCK]:
            _coil(m, ctrl, 0.0)
            engaged = set_clutch(x, m, c, CLUTCH_HOLD, m[M_SENSE], m[M_BRAKE])
            ctrl[K_LOCKED] = 1.0
        else:
            _coil(m, ctrl, ctrl[K_I_HOLD])
    elif ctrl[K_T_SEATED] != ctrl[K_T_SEATED]:  # descending
        _coil(m, ctrl, max(_close_law(ctrl), _floor_current(ctrl)))
        if ctrl[K_RELEASE] == 1.0:  # the released slider's voltage, back to 0 in a ramp of steps
            m[M_V] = ctrl[K_REL_V0] * max(0.0, 1.0 - (t - ctrl[K_REL_T0]) / RELEASE_RETURN_S)
    elif t >= ctrl[K_T_SEATED] + ctrl[K_T_SETTLE]:  # seated and settled: lock
        _coil(m, ctrl, 0.0)
        engaged = set_clutch(x, m, c, CLUTCH_HOLD, SENSE_DRIVE if m[M_SENSE] != 0.0 else 0.0, 0.0)
        m[M_V] = 0.0
        ctrl[K_I] = 0.0
        ctrl[K_PHASE] = PHASE_CLOSED
    else:  # on the seat, the brake holds the bounces down while the train settles
        _coil(m, ctrl, ctrl[K_I_SETTLE])
    ctrl[K_T_SAMPLE] = ctrl[K_T_OPEN] + ctrl[K_NS] * ctrl[K_TS]  # on the sensor's clock, not accumulated
    if ctrl[K_PHASE] == phase and m[M_V] == v0:
        ctrl[K_QUIET] = 1.0
    return engaged


@jit
def cl_on_event(t, x, m, c, ctrl, ev, value):
    phase = ctrl[K_PHASE]
    if ev == E_SWITCH:
        if phase == PHASE_OPENING and _shaping(ctrl):
            if ctrl[K_SHAPE_T] < math.inf and math.copysign(1.0, m[M_V]) != math.copysign(1.0, ctrl[K_SHAPE_V1]):
                # an edge towards the other polarity is under way (a step still of the old sign, as on the way to a
                # reduced last stroke) and the slider came back over its switch point: the reversal is commanded
                return False
            # the edge heads for the reversed level (or the reduced last stroke's) from where the drive is now
            v_now = m[M_V]
            m[M_V] = -_drive_target(m, ctrl)
            _last_stroke(x, m, c, ctrl)
            v1 = m[M_V]
            m[M_V] = v_now
            _drive_to(t, m, ctrl, v1)
        else:
            m[M_V] = -m[M_V]
            if phase == PHASE_OPENING:
                _last_stroke(x, m, c, ctrl)
    elif ev == E_LEVEL and phase == PHASE_OPENING:  # the encoder's latch: hold, drive off
        m[M_LEVEL_DIR] = 0.0
        m[M_V] = 0.0
        ctrl[K_T_TARGET] = t
        ctrl[K_PHASE] = PHASE_HOLDING
        ctrl[K_LOCKED] = 1.0
        _coil(m, ctrl, 0.0)
        return set_clutch(x, m, c, CLUTCH_HOLD, m[M_SENSE], m[M_BRAKE])
    elif ev == E_IMPACT and phase == PHASE_CLOSING and ctrl[K_T_SEATED] != ctrl[K_T_SEATED]:
        # the first seat contact (a seat switch, or the stem sensor at zero): the drive off; the clutch
        # locks K_T_SETTLE later, once the bounces are done
        ctrl[K_V_SEAT] = value
        ctrl[K_T_SEATED] = t
        m[M_V] = 0.0
    return False
