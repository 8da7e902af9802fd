"""The closed loop's landing tail, per (engine speed, lift, drive): how soon after its 1 mm close crossing the
valve is on its seat (docs/model.md sections 22.3-22.4).

    PYTHONPATH=. python benchmarks/closed_loop_tail.py [--rpm 1000 3000 6000] [--tau-x-ms 1.5] [--floor-seat 0.4] ...

One event from rest per row (``valve_actuator.paper.closed_loop.run_event``: open at 0, close 8 ms later, fast
solver). Columns: close command -> 1 mm down; 1 mm -> the last instant the lift is above 0.1 mm, and above
20 um (the gas model's seated threshold, A56), both after the close, bounces included; the first seat impact's
speed; impacts above 0.01 m/s. The ClosedLoop's law parameters that shape the last millimetre are options, so
a sweep is this script run with other values.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numpy as np

from valve_actuator.control.closed_loop import ClosedLoop
from valve_actuator.model.state import X_V
from valve_actuator.paper.closed_loop import event_figures, run_event

TAIL_HIGH_M = 0.1e-3  # "below 0.1 mm for good"
SOFT_M_S = 0.05  # the landing at idle (with at most one impact above 0.01 m/s)
HARD_M_S = 0.3  # ... and at 6000 rpm
TAIL_SEATED_M = 20e-6  # the gas model's seated threshold (docs/model.md A56, [gas] seated_below_m)


@dataclass(frozen=True)
class TailFigures:
    rpm: float
    lift_m: float
    voltage_V: float
    close_to_1mm_s: float
    tail_high_s: float  # 1 mm down -> last instant above TAIL_HIGH_M
    tail_seated_s: float  # 1 mm down -> last instant above TAIL_SEATED_M
    seat_velocity_m_s: float
    impacts: int


def _last_above(t: np.ndarray, x: np.ndarray, level: float) -> float:
    """The last instant x is above level (interpolated on the step after it), or nan if it never is."""
    i = np.flatnonzero(x > level)
    if not i.size:
        return math.nan
    j = i[-1]
    if j + 1 >= x.size:
        return math.inf  # still above at the end of the run
    return float(t[j] + (x[j] - level) * (t[j + 1] - t[j]) / (x[j] - x[j + 1]))


def tail_figures(res, rpm: float) -> TailFigures:
    f = event_figures(res)
    tr = res.trajectory
    t, x = tr.t_s, tr.x[:, X_V]
    t_close = res.command.t_close_s
    after = t >= t_close
    ta, xa = t[after], x[after]
    t1 = t_close + f.close_to_1mm_s
    return TailFigures(rpm, f.lift_m, f.voltage_V, f.close_to_1mm_s, _last_above(ta, xa, TAIL_HIGH_M) - t1,
                       _last_above(ta, xa, TAIL_SEATED_M) - t1, f.seat_velocity_m_s, f.impacts)


def tail_rows(closed_loop: ClosedLoop, rpms, lifts_m, voltages_V, seed: int | None = None):
    for rpm in rpms:
        for v in voltages_V:
            for lift in lifts_m:
                res, _ = run_event(lift, v, rpm=rpm, closed_loop=closed_loop, seed=seed)
                yield tail_figures(res, rpm)


HEADER = ("| rpm | lift (mm) | drive (V) | close cmd->1 mm (ms) | 1 mm -> last > 0.1 mm (ms) | 1 mm -> last > 20 um (ms) | "
          "seat v (m/s) | impacts > 0.01 m/s |\n|" + "---|" * 8)


def fmt(r: TailFigures) -> str:
    ms = lambda s: f"{s * 1e3:6.2f}" if math.isfinite(s) else "   nan"
    return (f"| {r.rpm:4.0f} | {r.lift_m * 1e3:4.1f} | {r.voltage_V:5.0f} | {ms(r.close_to_1mm_s)} | {ms(r.tail_high_s)} | "
            f"{ms(r.tail_seated_s)} | {r.seat_velocity_m_s:6.3f} | {r.impacts} |")


def main(argv=None) -> None:
    d = ClosedLoop()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rpm", type=float, nargs="*", default=[1000, 3000, 6000])
    ap.add_argument("--lifts-mm", type=float, nargs="*", default=[2.5, 4, 5, 7.5, 8, 10])
    ap.add_argument("--voltages", type=float, nargs="*", default=[700, 1000, 1500])
    ap.add_argument("--tau-x-ms", type=float, default=d.tau_x_s * 1e3)
    ap.add_argument("--decel", type=float, default=d.decel_m_s2, help="the braking curve's deceleration, m/s^2")
    ap.add_argument("--floor-seat", type=float, default=d.brake_floor_seat_level, help="the brake floor at the seat (of C_brake)")
    ap.add_argument("--floor-zone-mm", type=float, default=d.floor_zone_m * 1e3)
    ap.add_argument("--seed", type=int, default=None, help="the stem sensor's noise seed (default: the ClosedLoop's)")
    ap.add_argument("--summary", action="store_true", help="one line per engine speed instead of the rows")
    a = ap.parse_args(argv)
    cl = replace(d, tau_x_s=a.tau_x_ms * 1e-3, decel_m_s2=a.decel, brake_floor_seat_level=a.floor_seat,
                 floor_zone_m=a.floor_zone_mm * 1e-3)
    print(f"tau_x {a.tau_x_ms:g} ms, decel {a.decel:g} m/s^2, floor at the seat {a.floor_seat:g} over {a.floor_zone_mm:g} mm"
          + (f", seed {a.seed}" if a.seed is not None else ""))
    rows = tail_rows(cl, a.rpm, [x * 1e-3 for x in a.lifts_mm], a.voltages, a.seed)
    if not a.summary:
        print(HEADER)
        for r in rows:
            print(fmt(r), flush=True)
        return
    by_rpm: dict[float, list[TailFigures]] = {}
    for r in rows:
        by_rpm.setdefault(r.rpm, []).append(r)
    for rpm, rs in by_rpm.items():
        hi = [r.tail_high_s * 1e3 for r in rs]
        se = [r.tail_seated_s * 1e3 for r in rs]
        c1 = [r.close_to_1mm_s * 1e3 for r in rs]
        sv = [r.seat_velocity_m_s for r in rs]
        soft = sum(1 for r in rs if r.seat_velocity_m_s <= SOFT_M_S and r.impacts <= 1)
        hard = sum(1 for r in rs if not r.seat_velocity_m_s <= HARD_M_S)
        print(f"{rpm:5.0f} rpm: tail>0.1 mm {min(hi):.2f}-{max(hi):.2f} (mean {np.mean(hi):.2f}) ms, tail>20 um "
              f"{min(se):.2f}-{max(se):.2f} (mean {np.mean(se):.2f}) ms, close->1 mm {min(c1):.2f}-{max(c1):.2f} ms, "
              f"seat v {min(sv):.3f}-{max(sv):.3f} m/s; rows landing <= {SOFT_M_S} m/s with at most one impact > 0.01 m/s "
              f"{soft}/{len(rs)}, rows landing above {HARD_M_S} m/s {hard}/{len(rs)}", flush=True)


if __name__ == "__main__":
    main()
