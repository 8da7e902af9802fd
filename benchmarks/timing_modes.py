"""Trials against learned timing: one ActuatorCore alone at constant speed, one intake event per cycle.

    .venv/bin/python benchmarks/timing_modes.py [--duration-s 2.0]

For each speed (1000 and 3000 rpm, the shipped intake map at load 1.0) and each timing of
``valve_actuator.core.ActuatorCore`` ("trials": command instants searched by re-running the
plant; "learned": lead tables and the close trim, the plant run once), interleaved and repeated
three times (medians of the wall time, since the machine is shared): plant runs per event, the
largest open and close errors from the fourth event on (after three cycles at the operating
point), and the core's speed as a multiple of real time. The speed-up column is learned against
trials in the same process. The last line is one JSON object. docs/model.md section 16 quotes it.
``--map-grid``: every valve, load and speed of a grid over the shipped maps instead (docs/model.md section 23);
``--preset closed-loop``: over the maps of that strategy preset (the calibration for the closed-loop valve, section 24);
``--modes closed-sched``: the closed loop with its opening schedule, each lift stepped to the schedule's row as the
scheduler steps it (``[actuator] opening = "scheduled"``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scheduler.timing_map import default_maps  # noqa: E402
import valve_actuator.capability as cap  # noqa: E402
from valve_actuator.alone import ConstantSpeed, map_event  # noqa: E402
from valve_actuator.core import ActuatorCore, warm_up  # noqa: E402
from valve_actuator.paper.closed_loop import SCHEDULED  # noqa: E402

STEP_S = 0.02  # the scenarios' default communication step
LOAD = 1.0
VOLTAGE_V = 1000.0  # ActuatorCore's default drive


MODES = {  # name -> (timing, control) of ActuatorCore
    "trials": ("trials", "open_loop"),
    "learned": ("learned", "open_loop"),
    "closed": ("learned", "closed_loop"),
    "cl-trials": ("trials", "closed_loop"),
    "closed-sched": ("learned", "closed_loop"),  # with the opening schedule, the lift stepped down to its row
}


CHANGE_AT_CYCLE = 8  # --change: from this cycle on the event closes CHANGE_CLOSE_DEG later with CHANGE_LIFT_M less lift
CHANGE_CLOSE_DEG = 20.0
CHANGE_LIFT_M = 1.5e-3


MAPS = {"maps": None}  # --preset: a strategy preset's maps instead of the shipped ones


def _maps():
    if MAPS["maps"] is None:
        return default_maps()
    import tomllib

    from scheduler.strategy import Strategy

    return Strategy.model_validate(tomllib.loads((ROOT / "scenarios" / "strategies" / f"{MAPS['maps']}.toml").read_text())).maps()


def one(rpm: float, mode: str, duration_s: float, lift_m: float | None = None, change: bool = False,
        valve: str = "intake", load: float = LOAD) -> dict:
    m = getattr(_maps(), valve).at(rpm, load)
    timing, control = MODES[mode]

    def stepped(lift: float, close_deg: float) -> float:  # closed-sched: as the scheduler steps it (the largest row that fits)
        if mode != "closed-sched":
            return lift
        return cap.scheduled_lift_m(lift, cap.window_s(m.open_deg, close_deg, rpm), VOLTAGE_V)

    lift = stepped(lift_m or m.lift_m, m.close_deg)
    lift_after = stepped((lift_m or m.lift_m) - CHANGE_LIFT_M, m.close_deg + CHANGE_CLOSE_DEG)
    core = ActuatorCore(sample_s=1e-4, timing=timing, control=control,
                        closed_loop=SCHEDULED if mode == "closed-sched" else None)

    def event(cycle: int):
        after = change and cycle >= CHANGE_AT_CYCLE  # a strategy change: a new operating point to learn
        return map_event(cycle, m.open_deg, m.close_deg + (CHANGE_CLOSE_DEG if after else 0.0),
                         lift_after if after else lift)

    feed, reports = ConstantSpeed(core, rpm, event, step_s=STEP_S), []
    t0 = time.perf_counter()
    for k in range(math.ceil(duration_s / STEP_S - 1e-9)):
        reports += feed.step(k).reports
    wall = time.perf_counter() - t0
    late = reports[3:]
    changed = [r for r in reports if r.cycle >= CHANGE_AT_CYCLE] if change else []
    off = [abs(r.open_error_deg or 99.0) > 0.5 or abs(r.close_error_deg or 99.0) > 1.0 for r in changed]
    # events after the change until the first that is on its angles and stays so
    relearn = next((i for i in range(len(off)) if not any(off[i:])), len(off)) if change else 0
    seat = [r.seating_velocity_m_s for r in late if r.seating_velocity_m_s is not None]
    return {
        "wall_s": wall, "events": len(reports), "runs_per_event": core.trials / max(len(reports), 1),
        "open_err_deg": max((abs(r.open_error_deg) for r in late if r.open_error_deg is not None), default=math.nan),
        "close_err_deg": max((abs(r.close_error_deg) for r in late if r.close_error_deg is not None), default=math.nan),
        "first_open_err_deg": abs(reports[0].open_error_deg) if reports and reports[0].open_error_deg is not None else math.nan,
        "first_close_err_deg": abs(reports[0].close_error_deg) if reports and reports[0].close_error_deg is not None else math.nan,
        "seat_v_max_m_s": max(seat, default=math.nan),
        "peak_lift_mm": max((r.peak_lift_m for r in late), default=math.nan) * 1e3,
        "not_ok": sum(r.status != ["ok"] for r in reports),
        # the opening from the fourth event: peak over the commanded lift (%), hold ripple peak to peak (mm)
        "overshoot_max_pct": max((100.0 * (r.peak_lift_m / r.commanded_lift_m - 1.0) for r in late), default=math.nan),
        "ripple_max_mm": max((r.hold_ripple_m * 1e3 for r in late if r.hold_ripple_m is not None), default=math.nan),
        "late_events": len(late),  # from the fourth on
        "late_off": sum(abs(r.open_error_deg if r.open_error_deg is not None else 99.0) > 0.5
                        or abs(r.close_error_deg if r.close_error_deg is not None else 99.0) > 1.0 for r in late),
        "relearn_events": relearn,  # --change: events after the strategy change before every one is within 0.5 / 1.0 deg
        "worst_after_change_deg": max((abs(r.close_error_deg or 0.0) for r in changed), default=math.nan),
    }


GRID_LOADS = (0.2, 0.4, 0.7, 1.0)
GRID_RPM = (1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 6000.0)
GRID_CYCLES = 20


def map_grid(modes: list[str], cycles: int = GRID_CYCLES) -> int:
    """Each mode over the maps' grid: per point the largest close error from the fourth event (deg), and the count of
    points whose events from the fourth are all within 0.5 deg open and 1.0 deg close (the issue's aim), and of the
    events from the fourth that are not."""
    out = []
    for mode in modes:
        on = late = late_off = 0
        print(f"{mode}: the largest close error from the fourth event (deg), * where an open or close misses 0.5 / 1.0")
        print(f"{'valve':>8}{'load':>6}" + "".join(f"{rpm:>8.0f}" for rpm in GRID_RPM))
        for valve in ("intake", "exhaust"):
            for load in GRID_LOADS:
                cells = []
                for rpm in GRID_RPM:
                    r = one(rpm, mode, cycles * 120.0 / rpm + 2.0 * STEP_S, valve=valve, load=load)
                    ok = r["open_err_deg"] <= 0.5 and r["close_err_deg"] <= 1.0  # nan (no crossing) is not ok
                    on += ok
                    late, late_off = late + r["late_events"], late_off + r["late_off"]
                    cells.append(f"{r['close_err_deg']:>7.2f}{' ' if ok else '*'}")
                    out.append({"mode": mode, "valve": valve, "load": load, "rpm": rpm, **r})
                print(f"{valve:>8}{load:>6.1f}" + "".join(cells))
        print(f"{mode}: {on} of {2 * len(GRID_LOADS) * len(GRID_RPM)} points on their angles from the fourth event; "
              f"{late_off} of {late} events from the fourth off ({cycles} cycles a point)")
        rows = [r for r in out if r["mode"] == mode]
        opening = [r for r in rows if r["overshoot_max_pct"] > 3.0 or r["ripple_max_mm"] > 0.2]
        print(f"{mode}: {len(rows) - len(opening)} of {len(rows)} points with every event from the fourth within 3 % overshoot "
              "and 0.2 mm hold ripple" + "".join(f"; {r['valve']} {r['load']:g} {r['rpm']:.0f} rpm {r['overshoot_max_pct']:.1f} % "
                                                  f"{r['ripple_max_mm']:.2f} mm" for r in opening[:6])
              + (f"; ... ({len(opening) - 6} more)" if len(opening) > 6 else ""))
    print(json.dumps({"map_grid": out}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rpm", type=float, nargs="+", default=[1000.0, 3000.0])
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES))
    ap.add_argument("--lift-mm", type=float, default=None, help="command this lift instead of the map's")
    ap.add_argument("--change", action="store_true", help=f"a strategy change at cycle {CHANGE_AT_CYCLE}: close {CHANGE_CLOSE_DEG:g} deg "
                    f"later, {CHANGE_LIFT_M * 1e3:g} mm less lift; prints how many events it takes to be on the angles again")
    ap.add_argument("--preset", default=None, help="the maps of this strategy preset (e.g. closed-loop: the calibration "
                    "for the closed-loop valve) instead of the shipped ones")
    ap.add_argument("--map-grid", action="store_true", help="every valve, load and speed of the shipped maps' grid below "
                    f"({len(GRID_LOADS)} loads x {len(GRID_RPM)} speeds x intake and exhaust), {GRID_CYCLES} cycles each, once: "
                    "the largest errors from the fourth event and how many points are on their angles")
    ap.add_argument("--grid-cycles", type=int, default=GRID_CYCLES, help=f"--map-grid: cycles per point (default {GRID_CYCLES})")
    args = ap.parse_args()
    MAPS["maps"] = args.preset
    warm_up()
    if args.map_grid:
        return map_grid(args.modes, args.grid_cycles)
    rows = []
    print(f"{'rpm':>6}{'mode':>9}{'runs/ev':>9}{'|open err|':>11}{'|close err|':>12}{'1st open':>9}{'1st close':>10}"
          f"{'seat v':>8}{'peak mm':>8}{'not ok':>7}{'x real time':>12}{'speed-up':>9}")
    for rpm in args.rpm:
        runs = {t: [] for t in args.modes}
        for _ in range(args.repeats):
            for timing in runs:
                runs[timing].append(one(rpm, timing, args.duration_s, None if args.lift_mm is None else args.lift_mm * 1e-3, args.change))
        base = statistics.median(r["wall_s"] for r in runs[args.modes[0]])
        for timing, rs in runs.items():
            wall = statistics.median(r["wall_s"] for r in rs)
            r = rs[0] | {"wall_s": wall, "rpm": rpm, "timing": timing, "x_real_time": args.duration_s / wall, "speed_up": base / wall}
            rows.append(r)
            print(f"{rpm:>6.0f}{timing:>9}{r['runs_per_event']:>9.2f}{r['open_err_deg']:>11.2f}{r['close_err_deg']:>12.2f}"
                  f"{r['first_open_err_deg']:>9.2f}{r['first_close_err_deg']:>10.2f}{r['seat_v_max_m_s']:>8.3f}{r['peak_lift_mm']:>8.2f}"
                  f"{r['not_ok']:>7d}{r['x_real_time']:>12.1f}{r['speed_up']:>9.2f}"
                  + (f"   relearn {r['relearn_events']} events (worst close after the change {r['worst_after_change_deg']:.2f} deg)"
                     if args.change else ""))
    print("(errors in crank deg at the 1 mm crossings from the fourth event on, and of the first event; seat v: the largest\n"
          " seating velocity from the fourth event on, m/s; not ok: events with a status other than ok; speed-up: against\n"
          f" the first mode, {args.modes[0]}, in the same process; modes: trials = re-runs, learned = lead tables, closed =\n"
          " lead tables and the closed-loop controller, cl-trials = re-runs and the closed-loop controller,\n"
          " closed-sched = closed with the opening schedule, the lift stepped to its row)")
    print(json.dumps({"duration_s": args.duration_s, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
