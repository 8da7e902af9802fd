"""The shipped calibration regenerated for the closed-loop actuator: the ``closed-loop`` strategy preset.

The shipped maps (scheduler/timing_map.py) are the open loop's: their lifts are what the open-loop valve
holds in each window (it closes at about 1.2 ms per mm) and their full-load intake closing was found in
lockstep runs with the open-loop valve. The closed loop (docs/model.md sections 22-23) closes in 3-4 ms
whatever the lift and lands softly, so the same windows hold more lift, the valve stays higher until just
before its closing crossing (the clash check's envelope is higher there) and the intake closing that fills
the cylinder best moves. The preset is made from the shipped maps by three rules, in this order:

1. **Exhaust closing** (the clash check): at each node of the exhaust maps, the shipped closing moved
   earlier by the fewest whole degrees (``EVC_MAX_SHIFT_DEG`` at most) with which the closed loop's
   envelope at the node's lift keeps ``MIN_CLEARANCE_M`` to the piston at the scenarios' default drive (``DRIVE_V``,
   1000 V: where the shipped maps hold too; at 1500 V the shipped intake opening at 10 mm does not, for either
   controller: the opening's overshoot). The opening angles stay the shipped ones.
2. **Full-load intake closing** (``--calibrate``): the open loop's rule (``load_timing.chosen_in_run_closing``:
   the earliest closing within 0.003 of the best eta_v) on lockstep runs of one cylinder with the closed-loop
   actuators; the part-load rows move by the full-load node's change at each speed (as the shipped rows did).
   Minutes of runs, so the result is a table here (``FULL_LOAD_IVC_DEG``), written with the figures it came from.
3. **Lift**: the shipped rule (``load_timing.map_lift_m``: 95 % of what the actuator holds in the window,
   rounded down to 0.5 mm, at most 10 mm, and at most 7 mm at the lightest load node) with the closed loop's
   close lead (``cap.close_rates("closed_loop")``).

    PYTHONPATH=. .venv/bin/python -m camless.app.control_maps            # print the preset and its checks
    PYTHONPATH=. .venv/bin/python -m camless.app.control_maps --write    # write scenarios/strategies/closed-loop.toml
    PYTHONPATH=. .venv/bin/python -m camless.app.control_maps --calibrate [--workers 2]   # the full-load runs

docs/model.md section 24 has the reasons and the figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from engine.geometry import EngineGeometry
from scheduler.strategy import Strategy, validate_strategy
from scheduler.timing_map import Map2D, TimingMaps, ValveTimingMap, default_maps
import valve_actuator.capability as cap

from .load_timing import (IN_RUN_SAME_ETA_V, MAP_LIFT_MOST_M, best_in_run_closings, chosen_in_run_closing, in_run_duration_s,
                          map_lift_m)

CONTROL = "closed_loop"
PRESET_NAME = "closed-loop"
PRESET_FILE = Path(__file__).resolve().parent / "scenarios" / "strategies" / f"{PRESET_NAME}.toml"
DRIVE_V = 1000.0  # V, camless.app.scenario.ActuatorSpec's default drive: the preset is checked there
EVC_MAX_SHIFT_DEG = 15  # the search for the exhaust closing gives up here (the shipped overlap is 14-30 deg)
LIGHT_LOAD_MOST_M = 7e-3  # the lift rows' cap at the lightest load node (less flow needed, less actuator work)
# the in-run sweep of the full-load intake closing: first, last, step of its coarse scan (then 2 deg steps within 8 of
# its best, load_timing.IN_RUN_REFINE_DEG). It starts 30 deg before the open loop's (load_timing.IN_RUN_SCAN_DEG, 530):
# the closed loop's fast close keeps the valve open nearer to its crossing, so its best closing comes earlier, and at
# 1000 rpm the open loop's scan left its choice on the scan's first point
CL_SCAN_DEG = (500.0, 620.0, 10.0)
# The full-load intake closing per speed node of the maps, from `--calibrate` (the in-run sweep with the closed-loop
# actuators on the maps of rules 1 and 3 at the shipped closing; docs/model.md section 24 has the table it chose from).
# None: not calibrated yet, the shipped closing. Measured 2026-12-24 (`--calibrate`, 33 s on 2 cores; the shipped
# open-loop row is 532, 542, 572, 588, 610).
FULL_LOAD_IVC_DEG: dict[float, float] | None = {1000.0: 526.0, 2000.0: 532.0, 3000.0: 540.0, 4000.0: 552.0, 6000.0: 592.0}


def lift_most_m(load: float, loads: list[float]) -> float:
    """The lift rows' cap at a load node: 7 mm at the lightest, 10 mm above (the shipped rows' rule)."""
    return LIGHT_LOAD_MOST_M if load == min(loads) else MAP_LIFT_MOST_M


def _lift_rows(m: ValveTimingMap) -> list[list[float]]:
    """Rule 3 on one valve's maps: the lift at each node of its lift map, from the window at that node."""
    lm = m.lift_m
    return [[map_lift_m(m.open_deg.at(r, ld), m.close_deg.at(r, ld), r, lift_most_m(ld, lm.load), control=CONTROL)
             for r in lm.rpm] for ld in lm.load]


def _with(m: ValveTimingMap, **maps: Map2D) -> ValveTimingMap:
    return m.model_copy(update=maps)


def exhaust_closing_shifts(base: TimingMaps, geometry: EngineGeometry | None = None,
                           voltage_V: float = DRIVE_V) -> list[list[int]]:
    """Rule 1: per node of the exhaust closing map (rows load, columns rpm), the fewest whole degrees earlier with
    which the node's event, at rule 3's lift for the moved window, keeps the clearance. ``ValueError`` where none up to
    ``EVC_MAX_SHIFT_DEG`` does."""
    g = geometry or EngineGeometry()
    ex = base.exhaust
    cm = ex.close_deg
    out = []
    for ld in cm.load:
        row = []
        for r in cm.rpm:
            o, c = ex.open_deg.at(r, ld), cm.at(r, ld)
            for s in range(EVC_MAX_SHIFT_DEG + 1):
                lift = map_lift_m(o, c - s, r, lift_most_m(ld, ex.lift_m.load), control=CONTROL)
                gap, _ = cap.min_valve_clearance(g.head_gap_m, g.exhaust_pocket_depth_m, o, c - s, lift, r, voltage_V, CONTROL)
                if gap >= cap.MIN_CLEARANCE_M["exhaust"]:
                    row.append(s)
                    break
            else:
                raise ValueError(f"exhaust at {r:g} rpm, load {ld:g}: no closing up to {EVC_MAX_SHIFT_DEG} deg before "
                                 f"{c:g} keeps {cap.MIN_CLEARANCE_M['exhaust'] * 1e3:g} mm to the piston")
        out.append(row)
    return out


def moved_intake_closing(base: TimingMaps, full_load_deg: dict[float, float] | None) -> Map2D:
    """Rule 2's map: each load row of the shipped intake closing moved by the full-load node's change at its speed."""
    cm = base.intake.close_deg
    if not full_load_deg:
        return cm
    j_full = cm.load.index(1.0)
    delta = [full_load_deg.get(r, cm.values[j_full][k]) - cm.values[j_full][k] for k, r in enumerate(cm.rpm)]
    return Map2D(rpm=cm.rpm, load=cm.load, values=[[v + d for v, d in zip(row, delta)] for row in cm.values])


def closed_loop_maps(full_load_deg: dict[float, float] | None = FULL_LOAD_IVC_DEG, base: TimingMaps | None = None) -> TimingMaps:
    """The shipped maps regenerated for the closed-loop actuator (rules 1-3 of the module's docstring)."""
    base = base or default_maps()
    ex = base.exhaust
    shifts = exhaust_closing_shifts(base)
    cm = ex.close_deg
    ex = _with(ex, close_deg=Map2D(rpm=cm.rpm, load=cm.load, values=[[v - s for v, s in zip(row, srow)]
                                                                         for row, srow in zip(cm.values, shifts)]))
    ex = _with(ex, lift_m=Map2D(rpm=ex.lift_m.rpm, load=ex.lift_m.load, values=_lift_rows(ex)))
    it = _with(base.intake, close_deg=moved_intake_closing(base, full_load_deg))
    it = _with(it, lift_m=Map2D(rpm=it.lift_m.rpm, load=it.lift_m.load, values=_lift_rows(it)))
    return TimingMaps(intake=it, exhaust=ex)


def check(maps: TimingMaps, cylinders: int = 4, voltage_V: float = DRIVE_V) -> list[str]:
    """What the scheduler's validation says of the maps as a strategy for the closed loop ([] when it accepts them)."""
    doc = Strategy.from_maps(PRESET_NAME, maps).model_dump(exclude_none=True)
    _, reasons = validate_strategy(doc, cylinders=cylinders, geometry=EngineGeometry(), voltage_V=voltage_V, control=CONTROL)
    return reasons


def _table(m: Map2D, fmt: str) -> str:
    vals = ", ".join("[" + ", ".join(format(v, fmt) for v in row) + "]" for row in m.values)
    return f"{{ rpm = [{', '.join(f'{r:.1f}' for r in m.rpm)}], load = [{', '.join(f'{x:.1f}' for x in m.load)}], values = [{vals}] }}"


def preset_text(maps: TimingMaps) -> str:
    """The preset file: both valves' four maps whole (it replaces the shipped calibration, it does not patch it)."""
    lines = [
        "# The shipped calibration regenerated for the closed-loop actuator ([actuator] control = \"closed_loop\"): the",
        "# shipped openings; the exhaust closing moved earlier, node by node, until the closed loop's clash envelope keeps",
        "# 2.5 mm to the piston at 1000 V; the full-load intake closing calibrated in lockstep runs with the closed-loop",
        "# valve (the part-load rows moved with it); the lift the closed loop holds in each window (the shipped rule: 95 %,",
        "# whole half-millimetres, at most 10 mm and 7 mm at load 0.2). docs/model.md section 24. Written by:",
        "#     PYTHONPATH=. .venv/bin/python -m camless.app.control_maps --write",
        f'name = "{PRESET_NAME}"',
        'description = "the shipped calibration regenerated for the closed-loop actuator (its lift, exhaust and full-load intake closing)"',
    ]
    for kind in ("intake", "exhaust"):
        m = getattr(maps, kind)
        lines += ["", f"[{kind}]", f"open_deg = {_table(m.open_deg, '.2f')}", f"close_deg = {_table(m.close_deg, '.2f')}",
                  f"lift_m = {_table(m.lift_m, '.4f')}"]
    return "\n".join(lines) + "\n"


def _print_maps(maps: TimingMaps, base: TimingMaps, say=print) -> None:
    for kind in ("intake", "exhaust"):
        m, b = getattr(maps, kind), getattr(base, kind)
        say(f"{kind}:    rpm " + " ".join(f"{r:>11.0f}" for r in m.lift_m.rpm))
        for what, fmt, scale in (("close_deg", ".0f", 1.0), ("lift_m", ".1f", 1e3)):
            mm, bm = getattr(m, what), getattr(b, what)
            for j, ld in enumerate(mm.load):
                cells = [f"{bm.at(r, ld) * scale:{fmt}} -> {mm.values[j][k] * scale:{fmt}}" for k, r in enumerate(mm.rpm)]
                say(f"  {what:<9} load {ld:<3g} " + " ".join(f"{c:>11}" for c in cells))


def calibrate(workers: int = 2, say=print) -> dict[float, float]:
    """Rule 2: the in-run sweep of the full-load intake closing with the closed-loop actuators on the maps of rules 1
    and 3 (the shipped intake closing elsewhere); prints each speed's tried closings, returns the chosen ones."""
    start = closed_loop_maps(None)
    rpms = start.intake.close_deg.rpm
    tried = best_in_run_closings(rpms, CL_SCAN_DEG, workers=workers, control=CONTROL, maps=start)
    chosen = {}
    for r in rpms:
        t = tried[r]
        best = max(t, key=t.__getitem__)
        chosen[r] = chosen_in_run_closing(t)
        io = start.intake.open_deg.at(r, 1.0)
        say(f"{r:6.0f} rpm ({in_run_duration_s(r):.2f} s runs): best {best:.0f} deg ({t[best]:.4f}, "
            f"{map_lift_m(io, best, r, control=CONTROL) * 1e3:.1f} mm); chosen {chosen[r]:.0f} deg ({t[chosen[r]]:.4f}, "
            f"{map_lift_m(io, chosen[r], r, control=CONTROL) * 1e3:.1f} mm; the earliest within {IN_RUN_SAME_ETA_V:g})")
        say("       tried: " + ", ".join(f"{k:.0f} {v:.4f}" for k, v in t.items()))
    return chosen


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m camless.app.control_maps", description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help=f"write {PRESET_FILE.name} (else print only)")
    ap.add_argument("--calibrate", action="store_true", help="run the full-load intake closing's in-run sweep (minutes) and "
                    "print what it chooses (FULL_LOAD_IVC_DEG takes it by hand)")
    ap.add_argument("--workers", type=int, default=2, help="runs at once with --calibrate (spawned processes; default 2)")
    args = ap.parse_args(argv)
    if args.calibrate:
        print({r: c for r, c in calibrate(args.workers).items()})
        return 0
    base, maps = default_maps(), closed_loop_maps()
    _print_maps(maps, base)
    reasons = check(maps)
    print(f"the scheduler's validation (closed loop, {DRIVE_V:g} V): " + ("accepted" if not reasons else "; ".join(reasons)))
    if reasons:
        return 1
    if args.write:
        PRESET_FILE.write_text(preset_text(maps))
        print(f"wrote {PRESET_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())


__all__ = ["CONTROL", "FULL_LOAD_IVC_DEG", "PRESET_FILE", "PRESET_NAME", "calibrate", "check", "closed_loop_maps",
           "exhaust_closing_shifts", "moved_intake_closing", "preset_text"]
