"""What the actuator can do, in a few numbers: for planning (the core) and for validating strategies (the scheduler).

Pure module, no kernels: the scheduler imports it to know the actuator's stroke rates without
running the model. The figures are measured on the model (tests/unit/valve_actuator/test_capability.py
runs events and checks them), at the default 1000 V drive:

- open command to 1 mm of lift: about 0.85 ms (varies +-0.1 ms with where the slider rests);
- open command to the hold latch at lift L: about 0.35 ms + 0.36 ms per mm;
- close command down to 1 mm from a hold at L: about 1.2 ms per mm (the brake-limited closing);
- the valve rings about 5 % above the held lift (docs/model.md, section 14).

``holdable_lift_m(window_s)``: the largest lift the valve can reach, hold for ``HOLD_MIN_S`` and close
again so that it passes 1 mm going down ``window_s`` after passing 1 mm going up (5 % margin).
``lift_envelope_m``: a conservative upper bound of the lift over an event, for clash checks.
"""

from __future__ import annotations

import numpy as np

OPEN_LEAD_S = 0.85e-3
REACH_OFFSET_S = 0.35e-3
REACH_S_PER_M = 0.36
CLOSE_LEAD_S_PER_M = 1.2
HOLD_MIN_S = 0.3e-3
HOLDABLE_MARGIN = 0.95
MIN_LIFT_M = 1.5e-3  # timing is read at 1 mm: a smaller lift could not be timed
MAX_LIFT_M = 12.0e-3  # beyond the ~10.5 mm this valve train reaches
OVERSHOOT = 1.06  # the valve rings up to ~5 % above the held lift
ENVELOPE_STEP_M = 2.0e-3  # one ratchet stroke's worth of lift, by which the valve can lead its mean rate
ENVELOPE_RISE_M_S = 3.5  # above the mean opening rate (about 2.9 m/s from 1 mm to 10 mm)
ENVELOPE_FALL_M_S = 1.5  # above the mean closing rate (about 0.8 m/s: 1.2 ms per mm)
ENVELOPE_TAIL_S = 3e-3  # below 1 mm the valve takes up to ~1 ms to seat or to leave the seat: bounded by 1 mm for 3 ms


def holdable_lift_m(
    window_s: float,
    *,
    open_lead_s: float = OPEN_LEAD_S,
    reach_s_per_m: float = REACH_S_PER_M,
    close_lead_s_per_m: float = CLOSE_LEAD_S_PER_M,
) -> float:
    """Largest lift that fits a window between the 1 mm crossings (0 when none does)."""
    budget = window_s + open_lead_s - REACH_OFFSET_S - HOLD_MIN_S
    return max(HOLDABLE_MARGIN * budget / (reach_s_per_m + close_lead_s_per_m), 0.0)


def lift_envelope_m(crank_deg: np.ndarray, open_deg: float, close_deg: float, lift_m: float, engine_speed_rpm: float) -> np.ndarray:
    """An upper bound of the valve lift at ``crank_deg`` for an event passing 1 mm at ``open_deg`` and ``close_deg``.

    Angles on one unwrapped axis (close after open). 1 mm at the window's ends and for
    ``ENVELOPE_TAIL_S`` outside them; inside, one stroke (``ENVELOPE_STEP_M``) above the line rising
    at ``ENVELOPE_RISE_M_S`` from the opening and falling at ``ENVELOPE_FALL_M_S`` to the closing,
    capped at the held lift plus the ring-up. Checked against the model's lift in
    tests/unit/valve_actuator/test_capability.py. Conservative on purpose: a clash check must not pass
    a profile the valve exceeds.
    """
    deg_per_s = 6.0 * engine_speed_rpm
    a = np.asarray(crank_deg, dtype=float)
    from_open = (a - open_deg) / deg_per_s  # s after the opening crossing (negative before)
    to_close = (close_deg - a) / deg_per_s
    ramp = 1e-3 + ENVELOPE_STEP_M + np.minimum(ENVELOPE_RISE_M_S * from_open, ENVELOPE_FALL_M_S * to_close)
    top = OVERSHOOT * lift_m
    inside = (from_open >= 0.0) & (to_close >= 0.0)
    near = (from_open >= -ENVELOPE_TAIL_S) & (to_close >= -ENVELOPE_TAIL_S)
    return np.where(inside, np.minimum(ramp, top), np.where(near, 1e-3, 0.0))


CLEARANCE_GRID_DEG = 1.0  # crank-angle resolution of the clearance check
MIN_CLEARANCE_M = {"intake": 2.0e-3, "exhaust": 2.5e-3}  # valve to piston, at every crank angle


def min_valve_clearance(
    head_gap_m, pocket_depth_m: float, open_deg: float, close_deg: float, lift_m: float, engine_speed_rpm: float
) -> tuple[float, float]:
    """(smallest valve-to-piston distance, crank angle where) for an event repeated every cycle.

    ``head_gap_m(theta_deg)`` is the piston crown's distance below the head at cylinder-local
    angles (engine.geometry.EngineGeometry.head_gap_m); the valve's lift is bounded by
    :func:`lift_envelope_m`; the events of the neighbouring cycles are included, so an event
    running past 720 deg is checked where it overlaps the next TDC.
    """
    theta = np.arange(0.0, 1440.0, CLEARANCE_GRID_DEG)
    gap = np.asarray(head_gap_m(theta % 720.0)) + pocket_depth_m
    close = open_deg + (close_deg - open_deg) % 720.0
    lift = np.zeros_like(theta)
    for shift in (-720.0, 0.0, 720.0):
        lift = np.maximum(lift, lift_envelope_m(theta, open_deg + shift, close + shift, lift_m, engine_speed_rpm))
    clearance = gap - lift
    i = int(np.argmin(clearance))
    return float(clearance[i]), float(theta[i] % 720.0)


def window_s(open_deg: float, close_deg: float, engine_speed_rpm: float) -> float:
    """Time between the 1 mm crossings of an event (angles in one cycle; wraps past 720)."""
    return ((close_deg - open_deg) % 720.0) / (6.0 * engine_speed_rpm)


__all__ = [
    "holdable_lift_m", "lift_envelope_m", "min_valve_clearance", "window_s", "OPEN_LEAD_S", "REACH_OFFSET_S", "REACH_S_PER_M",
    "CLOSE_LEAD_S_PER_M", "HOLD_MIN_S", "MIN_LIFT_M", "MAX_LIFT_M", "MIN_CLEARANCE_M",
]
