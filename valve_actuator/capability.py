"""What the actuator can do, in a few numbers: for planning (the core) and for validating strategies (the scheduler).

Pure module, no kernels: the scheduler imports it to know the actuator's stroke rates without
running the model. The figures are measured on the model (tests/unit/valve_actuator/test_capability.py
runs events and checks them), at the default 1000 V drive:

- open command to 1 mm of lift: about 0.85 ms (varies +-0.1 ms with where the slider rests);
- open command to the hold latch at lift L: about 0.35 ms + 0.36 ms per mm;
- close command down to 1 mm from a hold at L: about 1.2 ms per mm (the brake-limited closing);
- the valve overshoots the held lift by up to 1.72 mm (the last stroke's kinetic energy; docs/model.md section 17).

``holdable_lift_m(window_s)``: the largest lift the valve can reach, hold for ``HOLD_MIN_S`` and close
again so that it passes 1 mm going down ``window_s`` after passing 1 mm going up (5 % margin).
``lift_envelope_m``: a conservative upper bound of the lift over an event, for clash checks.
"""

from __future__ import annotations

import functools

import numpy as np

OPEN_LEAD_S = 0.85e-3
REACH_OFFSET_S = 0.35e-3
REACH_S_PER_M = 0.36
CLOSE_LEAD_S_PER_M = 1.2
# the closed loop (docs/model.md sections 22-23) closes under the descent-speed law, not stroke by stroke: its
# close command to 1 mm is 2.3-3.7 ms on the mean, rising smoothly with the lift (its pawls released, A59), and
# up to 1.4 ms longer after a short hold (where the hold's ringing is at the command); measured per lift over drives 700-1500 V and holds 0.3-6 ms after the latch by
# `python -m valve_actuator.paper.close_leads`: the mean seeds the core's lead tables, the largest is what
# the holdable lift budgets
CL_CLOSE_LEAD_LIFTS_M = (0.0025, 0.003, 0.0035, 0.004, 0.0045, 0.005, 0.0055, 0.006, 0.0065, 0.007, 0.0075, 0.008, 0.0085,
                         0.009, 0.0095, 0.01, 0.0105, 0.011, 0.0115, 0.012)
CL_CLOSE_LEAD_MEAN_S = (0.002343, 0.002492, 0.002577, 0.002647, 0.002771, 0.002906, 0.003015, 0.003132, 0.003203,
                        0.003291, 0.003341, 0.003407, 0.003461, 0.003504, 0.003546, 0.003583, 0.00361, 0.003631,
                        0.003646, 0.003698)
CL_CLOSE_LEAD_MAX_S = (0.003803, 0.00388, 0.003993, 0.003748, 0.003514, 0.003714, 0.003877, 0.004068, 0.004251,
                       0.004241, 0.003981, 0.003909, 0.003989, 0.003953, 0.003994, 0.004147, 0.004006, 0.004012,
                       0.003989, 0.003998)
HOLD_MIN_S = 0.3e-3
HOLDABLE_MARGIN = 0.95
# timing is read at 1 mm: below 2.5 mm the valve rings through the hold down to about 1 mm and its
# close misses by up to 15 deg above 2500 rpm (docs/model.md section 15; the property test of tests/unit/valve_actuator/test_core.py)
MIN_LIFT_M = 2.5e-3
MAX_LIFT_M = 12.0e-3  # beyond the ~10.5 mm this valve train reaches
TIMING_SLACK_DEG = 1.5  # the envelope's window is this much wider on each side: the worst timing miss (a ratchet step of the close)
# the fall: the closed loop (docs/model.md section 22) closes 10 -> 1 mm in about 4 ms, so before its closing
# crossing it is higher than the open loop's brake-limited close (about 0.8 m/s): over the test sweep it was
# at most 1.3 mm + 2.7 m/s x the time before the crossing (docs/model.md section 23); both stay under this line
ENVELOPE_FALL_M_S = {"open_loop": 1.5, "closed_loop": 2.5}  # m/s, by the actuators' control ...
ENVELOPE_FALL_STEP_M = 2.0e-3  # ... plus this: one ratchet stroke's worth of lift (open loop), the ringing of the hold (closed)
# below 1 mm the open loop takes up to ~5 ms to seat (700 V), the closed loop's soft landing up to ~11 ms
# (18 um left 12.7 ms after the crossing at 700 V), or ~1 ms to leave the seat ...
ENVELOPE_TAIL_S = {"open_loop": 6e-3, "closed_loop": 20e-3}
# ... and between events: the closed loop's clutch may lock while the valve sits a little above its seat (the
# spring has no preload, A10): up to 15 um seen in the test sweep (4500 rpm, 700 V, 5 mm), bounded by this
ENVELOPE_REST_M = {"open_loop": 0.0, "closed_loop": 50e-6}
CONTROLS = ("open_loop", "closed_loop")  # valve_actuator.core.ActuatorCore(control=...)
ENVELOPE_TAIL_M = 1.6e-3  # ... and may bounce back above 1 mm once it has crossed it (up to 1.44 mm at 700 V): bounded by this meanwhile


def _rising_upper_envelope(x, y) -> np.ndarray:
    """The least function above the points (x, y) that is concave up to its maximum and flat after it: the upper
    concave hull, then its running maximum. Above every point, never falling, and without flat stretches before the
    maximum, so a time budgeted on it grows with the lift and the lift it allows grows with the window."""
    hull: list[int] = []
    for k in range(len(x)):  # the upper hull, left to right (Andrew's monotone chain)
        while len(hull) >= 2:
            (i, j) = hull[-2], hull[-1]
            if (y[j] - y[i]) * (x[k] - x[i]) <= (y[k] - y[i]) * (x[j] - x[i]):
                hull.pop()  # j lies on or under the chord i-k
            else:
                break
        hull.append(k)
    env = np.interp(x, [x[k] for k in hull], [y[k] for k in hull])
    return np.maximum.accumulate(env)


# the largest lead as the holdable lift budgets it: the measured largest at each lift is not monotone (after a short
# hold a 2.5-3.5 mm close is slower than a 4.5 mm one), and a budget that falls with the lift would make the holdable
# lift jump with the window (a flat stretch of the time needed): its rising upper envelope (docs/model.md 22.6)
CL_CLOSE_LEAD_BUDGET_S = tuple(float(v) for v in _rising_upper_envelope(CL_CLOSE_LEAD_LIFTS_M, CL_CLOSE_LEAD_MAX_S))


def cl_close_lead_s(lift_m, which: str = "mean"):
    """The closed loop's close lead at a lift (interpolated in ``CL_CLOSE_LEAD_*``; the end values beyond): "mean",
    "max" (as measured) or "budget" (the rising upper envelope of "max", which the holdable lift budgets)."""
    table = {"mean": CL_CLOSE_LEAD_MEAN_S, "max": CL_CLOSE_LEAD_MAX_S, "budget": CL_CLOSE_LEAD_BUDGET_S}[which]
    return np.interp(lift_m, CL_CLOSE_LEAD_LIFTS_M, table)


_CL_GRID_M = np.arange(0.0, MAX_LIFT_M + 1e-9, 0.05e-3)


@functools.lru_cache(maxsize=256)
def _cl_need(open_lead_s: float, reach_s_per_m: float) -> np.ndarray:
    """The window the closed loop needs for each lift of its grid (holdable_lift_m's inverse), made strictly
    increasing; cached per pair of rates (the scheduler asks with the same defaults for every event and row)."""
    need = REACH_OFFSET_S - open_lead_s + reach_s_per_m * _CL_GRID_M + HOLD_MIN_S + cl_close_lead_s(_CL_GRID_M, "budget")
    need = np.maximum.accumulate(need) + 1e-12 * np.arange(_CL_GRID_M.size)  # strictly increasing for the inverse
    need.flags.writeable = False
    return need


def holdable_lift_m(
    window_s: float,
    *,
    open_lead_s: float = OPEN_LEAD_S,
    reach_s_per_m: float = REACH_S_PER_M,
    close_lead_s_per_m: float = CLOSE_LEAD_S_PER_M,
    close_lead_table: bool = False,
) -> float:
    """Largest lift that fits a window between the 1 mm crossings (0 when none does); elementwise for an array.

    The close lead is ``close_lead_s_per_m * lift`` (the open loop's), or with ``close_lead_table`` the closed
    loop's largest measured one, as budgeted (``cl_close_lead_s(lift, "budget")``): the lift is then the largest
    whose reach, hold and close fit the window (on a 0.05 mm grid, the time needed made non-decreasing)."""
    if close_lead_table:
        need = _cl_need(float(open_lead_s), float(reach_s_per_m))
        w = np.asarray(window_s, dtype=float)
        # beyond the grid the lift grows at the reach rate (the lead's last value held): windows stay ordered
        lift = np.where(w > need[-1], MAX_LIFT_M + (w - need[-1]) / reach_s_per_m, np.interp(w, need, _CL_GRID_M, left=0.0))
        lift = HOLDABLE_MARGIN * lift
        return lift if isinstance(window_s, np.ndarray) else float(lift)
    budget = window_s + open_lead_s - REACH_OFFSET_S - HOLD_MIN_S
    lift = HOLDABLE_MARGIN * budget / (reach_s_per_m + close_lead_s_per_m)
    return np.maximum(lift, 0.0) if isinstance(lift, np.ndarray) else max(lift, 0.0)  # arrays: many windows at once


def close_rates(control: str = "open_loop") -> dict:
    """The close lead of a controller as :func:`holdable_lift_m` takes it."""
    _check_control(control)
    if control == "closed_loop":
        return {"close_lead_table": True}
    return {"close_lead_s_per_m": CLOSE_LEAD_S_PER_M}


def _envelope_table() -> dict:
    global _TABLE
    if _TABLE is None:
        import json
        from pathlib import Path

        _TABLE = json.loads((Path(__file__).parent / "model" / "data" / "envelope.json").read_text())
    return _TABLE


_TABLE = None
MAX_VOLTAGE_V = 1500.0  # the highest drive the scenario accepts: the envelope for a caller that does not know the drive


def lift_envelope_m(
    crank_deg: np.ndarray, open_deg: float, close_deg: float, lift_m: float, engine_speed_rpm: float,
    voltage_V: float = MAX_VOLTAGE_V, control: str = "open_loop",
) -> np.ndarray:
    """An upper bound of the valve lift at ``crank_deg`` for an event passing 1 mm at ``open_deg`` and ``close_deg``.

    Angles on one unwrapped axis (close after open); the window is widened by ``TIMING_SLACK_DEG``
    on each side. Inside it the lowest of: how high any measured event had risen that long after
    its opening (``rise``), the commanded lift plus the most any measured event overshot it
    (``overshoot``), and a line falling at ``ENVELOPE_FALL_M_S`` (by ``control``: the closed loop closes
    faster, so it is higher before its closing) to 1 mm at the closing; never
    below ``ENVELOPE_TAIL_M``, the height to which a valve may bounce back once it passed 1 mm,
    which also holds for ``ENVELOPE_TAIL_S`` outside the window. ``rise`` and ``overshoot`` are
    measured per drive voltage (``python -m valve_actuator.paper.envelope``, model/data/envelope.json);
    the next higher measured voltage is taken. Checked against a sweep of the model's lift in
    tests/unit/valve_actuator/test_capability.py. Conservative on purpose: a clash check must not pass
    a profile the valve exceeds.
    """
    tab, iv = _table_for(voltage_V)
    overshoot = float(_overshoot_m(tab, iv, np.asarray(lift_m, dtype=float)))
    return _envelope(tab, iv, np.asarray(crank_deg, dtype=float), open_deg, close_deg, lift_m, overshoot, engine_speed_rpm, control)


def _table_for(voltage_V: float) -> tuple[dict, int]:
    """The envelope table and the index of the next higher measured voltage."""
    tab = _envelope_table()
    volts = tab["voltages_V"]
    if voltage_V > volts[-1]:
        raise ValueError(f"no envelope measured above {volts[-1]:g} V (asked for {voltage_V:g} V)")
    return tab, next(i for i, v in enumerate(volts) if v >= voltage_V)


def _overshoot_m(tab: dict, iv: int, lift_m: np.ndarray) -> np.ndarray:
    """The larger of the two measured overshoots around each lift (elementwise)."""
    lifts = np.asarray(tab["lifts_m"])
    over = np.asarray(tab["overshoot_m"][iv])
    j = np.clip(np.searchsorted(lifts, lift_m), 0, lifts.size - 1)
    return np.maximum(over[j], over[np.maximum(j - 1, 0)])


def _check_control(control: str) -> None:
    if control not in CONTROLS:
        raise ValueError(f"unknown control {control!r}: expected one of {', '.join(CONTROLS)}")


def _envelope(tab: dict, iv: int, a, open_deg, close_deg, lift_m, overshoot, engine_speed_rpm, control: str = "open_loop") -> np.ndarray:
    """The body of :func:`lift_envelope_m`; the event's figures may be columns, so many events go at once."""
    deg_per_s = 6.0 * engine_speed_rpm
    from_open = (a - (open_deg - TIMING_SLACK_DEG)) / deg_per_s  # s after the earliest opening crossing (negative before)
    to_close = ((close_deg + TIMING_SLACK_DEG) - a) / deg_per_s
    grid = np.asarray(tab["rise_grid_s"])
    rise = np.asarray(tab["rise_m"][iv])
    # the grid point at or after (clipped before the cast: at a crawl of an rpm the times overflow to inf)
    k = np.ceil(np.clip(from_open / (grid[1] - grid[0]) - 1e-9, 0.0, grid.size - 1)).astype(int)
    _check_control(control)
    bound = np.minimum(np.minimum(rise[k], lift_m + overshoot), 1e-3 + ENVELOPE_FALL_STEP_M + ENVELOPE_FALL_M_S[control] * to_close)
    inside = (from_open >= 0.0) & (to_close >= 0.0)
    near = (from_open >= -ENVELOPE_TAIL_S[control]) & (to_close >= -ENVELOPE_TAIL_S[control])
    return np.where(inside, np.maximum(bound, ENVELOPE_TAIL_M), np.where(near, ENVELOPE_TAIL_M, ENVELOPE_REST_M[control]))


CLEARANCE_GRID_DEG = 1.0  # crank-angle resolution of the clearance check
MIN_CLEARANCE_M = {"intake": 2.0e-3, "exhaust": 2.5e-3}  # valve to piston, at every crank angle


def min_valve_clearance(
    head_gap_m, pocket_depth_m: float, open_deg: float, close_deg: float, lift_m: float, engine_speed_rpm: float,
    voltage_V: float = MAX_VOLTAGE_V, control: str = "open_loop",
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
        lift = np.maximum(lift, lift_envelope_m(theta, open_deg + shift, close + shift, lift_m, engine_speed_rpm, voltage_V, control))
    clearance = gap - lift
    i = int(np.argmin(clearance))
    return float(clearance[i]), float(theta[i] % 720.0)



CLEARANCE_BATCH = 64  # events per block in min_valve_clearances: (64 x at most 1440 angles) arrays, under 1 MB each
_SPARE_DEG = 2.0  # margin on the angle ranges below, far beyond any rounding of the envelope's own comparisons


def min_valve_clearances(
    head_gap_m, pocket_depth_m: float, open_deg, close_deg, lift_m, engine_speed_rpm, voltage_V: float = MAX_VOLTAGE_V,
    control: str = "open_loop",
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`min_valve_clearance` of many events at once (1-D arrays of equal length): the same numbers, bit for bit.

    The same grid and the same arithmetic (:func:`_envelope`), a block of events at a time (events
    that open at similar angles together), computed only at the angles where a block's minimum can
    lie. The envelope of an event is at most ``ceiling = max(lift + overshoot, ENVELOPE_TAIL_M)``
    inside its widened window, at most ``ENVELOPE_TAIL_M`` in the tails around it (up to
    ``ENVELOPE_TAIL_S`` away) and 0 elsewhere, for each of the three cycles. Where the gap to the
    piston less that bound is still above the smallest gap of all (the clearance where the piston
    is highest, so an upper bound of the minimum clearance), the clearance is strictly above the
    minimum: such angles can hold neither the minimum nor its first index, and are skipped. An
    angle whose bound is 0 for a cycle gets 0 from that cycle's envelope without computing it.
    """
    _check_control(control)
    tab, iv = _table_for(voltage_V)
    theta = np.arange(0.0, 1440.0, CLEARANCE_GRID_DEG)
    gap = np.asarray(head_gap_m(theta % 720.0)) + pocket_depth_m
    o = np.asarray(open_deg, dtype=float)
    c = np.asarray(close_deg, dtype=float)
    lift = np.asarray(lift_m, dtype=float)
    rpm = np.asarray(engine_speed_rpm, dtype=float)
    close = o + (c - o) % 720.0
    overshoot = _overshoot_m(tab, iv, lift)
    ceiling = np.maximum(lift + overshoot, ENVELOPE_TAIL_M)
    reach = ENVELOPE_TAIL_S[control] * 6.0 * rpm + TIMING_SLACK_DEG + _SPARE_DEG  # deg beyond a 1 mm crossing where the envelope is at its rest
    out_clear = np.empty(o.size)
    out_deg = np.empty(o.size)
    lowest = gap.min()
    order = np.argsort(o, kind="stable")
    shifts = (-720.0, 0.0, 720.0)
    for s in range(0, o.size, CLEARANCE_BATCH):
        b = order[s:s + CLEARANCE_BATCH]
        ob, cb, rb = o[b], close[b], reach[b]
        bound = np.zeros(theta.size)
        spans = []
        for shift in shifts:
            in_window = (theta >= (ob + shift).min() - TIMING_SLACK_DEG - _SPARE_DEG) & (theta <= (cb + shift).max() + TIMING_SLACK_DEG + _SPARE_DEG)
            lo, hi = (ob + shift - rb).min(), (cb + shift + rb).max()
            in_reach = (theta >= lo) & (theta <= hi)
            bound = np.maximum(bound, np.where(in_window, ceiling[b].max(), np.where(in_reach, ENVELOPE_TAIL_M, ENVELOPE_REST_M[control])))
            spans.append((lo, hi))
        keep = np.flatnonzero(gap - bound <= lowest)
        th, g = theta[keep], gap[keep]
        col = lambda x: x[b][:, None]  # noqa: E731 - one event per row
        env = np.full((b.size, th.size), ENVELOPE_REST_M[control])  # what every cycle's envelope is at least
        for shift, (lo, hi) in zip(shifts, spans):
            j0, j1 = np.searchsorted(th, lo, "left"), np.searchsorted(th, hi, "right")  # th is sorted: the reached angles are one slice
            if j1 > j0:
                part = env[:, j0:j1]
                np.maximum(part, _envelope(tab, iv, th[j0:j1], col(o) + shift, col(close) + shift, col(lift), col(overshoot), col(rpm), control),
                           out=part)
        clearance = g - env
        i = np.argmin(clearance, axis=1)
        out_clear[b] = clearance[np.arange(i.size), i]
        out_deg[b] = th[i] % 720.0
    return out_clear, out_deg


# The closed loop's opening scheduled on (lift, drive) (valve_actuator.paper.closed_loop.OPENING_SCHEDULE, docs/model.md
# 22.4) meets overshoot <= 3 % and ripple <= 0.2 mm at its rows only, and takes longer than the plain closed loop's:
# per row, the time it adds to an event between its 1 mm crossings, the latch's cost plus the close command -> 1 mm's
# growth from the quiet hold (each only when positive). Measured on one event from rest per row at 1000 rpm:
#     PYTHONPATH=. .venv/bin/python -m valve_actuator.paper.closed_loop --schedule-extra
SCHEDULE_EXTRA_S = {  # (drive V, lift m): s
    (700, 0.0025): 0.001587, (1000, 0.0025): 0.002248, (1500, 0.0025): 0.000828,
    (700, 0.0040): 0.001612, (1000, 0.0040): 0.000962, (1500, 0.0040): 0.000373,
    (700, 0.0050): 0.000916, (1000, 0.0050): 0.000958, (1500, 0.0050): 0.000847,
    (700, 0.0075): 0.001700, (1000, 0.0075): 0.000252, (1500, 0.0075): 0.000792,
    (700, 0.0080): 0.000473, (1000, 0.0080): 0.001213, (1500, 0.0080): 0.001747,
    (700, 0.0100): 0.000292, (1000, 0.0100): 0.000337, (1500, 0.0100): 0.002044,
}
SCHEDULE_VOLTAGES_V = (700.0, 1000.0, 1500.0)  # the drives the schedule has rows for


def scheduled_lift_m(lift_m: float, window_s: float, voltage_V: float) -> float:
    """The lift to command where the actuators' closed loop runs the opening schedule: the largest of the schedule's
    lifts at this drive that is not above ``lift_m`` and that, with the time the schedule adds, the closed loop reaches,
    holds and closes within the window (:func:`holdable_lift_m`); ``lift_m`` itself where none does (a command off the
    schedule runs the plain closed loop, A54), so no window is refused that the plain closed loop holds."""
    best = None
    for (v, row_m), extra_s in SCHEDULE_EXTRA_S.items():
        if abs(v - voltage_V) <= 0.5 and row_m <= lift_m + 1e-9 and row_m <= holdable_lift_m(window_s - extra_s, close_lead_table=True):
            best = row_m if best is None else max(best, row_m)
    return lift_m if best is None else best


def window_s(open_deg: float, close_deg: float, engine_speed_rpm: float) -> float:
    """Time between the 1 mm crossings of an event (angles in one cycle; wraps past 720)."""
    return ((close_deg - open_deg) % 720.0) / (6.0 * engine_speed_rpm)


__all__ = [
    "holdable_lift_m", "lift_envelope_m", "min_valve_clearance", "min_valve_clearances", "window_s", "OPEN_LEAD_S", "REACH_OFFSET_S", "REACH_S_PER_M",
    "CLOSE_LEAD_S_PER_M", "HOLD_MIN_S", "MIN_LIFT_M", "MAX_LIFT_M", "MIN_CLEARANCE_M", "MAX_VOLTAGE_V", "TIMING_SLACK_DEG",
    "SCHEDULE_EXTRA_S", "SCHEDULE_VOLTAGES_V", "scheduled_lift_m",
]
