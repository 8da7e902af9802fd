"""The experiment behind ``[actuator] opening = "scheduled"``: the closed loop's scheduled opening in the engine, with
the commanded lifts stepped to the schedule's own (docs/model.md section 22.4, "The schedule in the engine"). It patches
this process instead of using the setting, so it shows what the stepping does before the capability model knew the
schedule's extra time.

    PYTHONPATH=. .venv/bin/python benchmarks/stepped_lift_engine.py [--rpm 3000] [--modes plain stepped stepped-scheduled]

The schedule (``paper.closed_loop.OPENING_SCHEDULE``) meets overshoot <= 3 % and ripple <= 0.2 mm at its 18
commands only (2.5, 4, 5, 7.5, 8, 10 mm x 700, 1000, 1500 V). A map's lift varies continuously, so in the engine it
is almost never one of them. Here, in this process only, the scheduler's events have their lift rounded down to
the largest of the schedule's lifts (``--modes stepped``), and the actuators' closed loop gets the schedule
(``stepped-scheduled``); ``plain`` is the shipped code. One cylinder, lockstep, in process, the eivc-closed-loop
preset, the loop on the intake closing off (so nothing but the valve moves the charge), at one speed with the load
0.8 -> 0.6 -> 0.7 (0.1 s ramps). Per load phase: the settled cycles' (trapped - demand) / demand, mean and spread;
the intake events' statuses and peaks. The maps are not calibrated for the stepped lifts, so the means move; the
spread from cycle to cycle is what the experiment asks about. What it leaves out, and the setting has: the
schedule's longer time to the latch (+0.13 to +2.25 ms, 22.4) in the window's fit (capability.scheduled_lift_m);
without it a stepped lift may not fit its window (measured: at load 0.45, 2.5 mm, 3000 rpm the events held short
and closed late).
"""

from __future__ import annotations

import argparse
import functools
import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

PHASES = ((0.2, 0.6, "load 0.8"), (0.85, 1.5, "load 0.6, after the step"), (1.75, 2.4, "load 0.7, after the step"))


def patch(mode: str, steps_m: tuple[float, ...]) -> None:
    """Step the scheduler's lifts and/or give the core's closed loop the opening schedule (this process only)."""
    if "stepped" in mode:
        import scheduler.core as sc_core

        plan = sc_core.plan_cycle_events

        def stepped(*a, **k):
            return [replace(e, lift_m=max([s for s in steps_m if s <= e.lift_m + 1e-9], default=steps_m[0])) for e in plan(*a, **k)]

        sc_core.plan_cycle_events = stepped
    if "scheduled" in mode:
        import valve_actuator.control.closed_loop as cl_mod
        import valve_actuator.control.drive as drive_mod
        import valve_actuator.core as core_mod
        from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

        patched = functools.partial(cl_mod.ClosedLoop, opening_schedule=OPENING_SCHEDULE)
        core_mod.ClosedLoop = patched
        drive_mod.ClosedLoop = patched


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rpm", type=float, default=3000.0)
    ap.add_argument("--mode", choices=("plain", "stepped", "stepped-scheduled"), default="stepped-scheduled",
                    help="one mode per process (the patches are process-wide)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/stepped-lift-engine"))
    a = ap.parse_args(argv)
    from camless.app.inprocess import run_in_process
    from camless.app.load_trim import node_scenario
    from camless.app.scenario import parse_scenario
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE

    steps_m = tuple(sorted({round(s.lift_m, 6) for s in OPENING_SCHEDULE}))
    patch(a.mode, steps_m)
    doc = tomllib.loads(Path("camless/app/scenarios/strategies/eivc-closed-loop.toml").read_text())
    sc = node_scenario(doc, a.rpm, 0.8, "closed_loop")
    sc["duration_s"] = 2.4
    sc["engine"]["load"] = {"t_s": [0.0, 0.6, 0.7, 1.5, 1.6], "load": [0.8, 0.8, 0.6, 0.6, 0.7]}
    sc["gas"]["demand"]["feedback"] = False
    out = a.out / f"{a.mode}-{a.rpm:g}"
    res = run_in_process(parse_scenario(sc), out, say=lambda *x, **k: None, install_signal_handlers=False)
    if res.exit_code != 0:
        raise SystemExit(f"the run failed: {res.message}")
    eng = json.loads((out / "parts" / "engine.json").read_text())
    cycles = [c for c in eng["gas"]["cycles"] if c["settled"]]
    for t0, t1, name in PHASES:
        e = np.array([100.0 * c["demand_error"] for c in cycles if c["t_start_s"] >= t0 and c["t_end_s"] <= t1])
        print(f"{a.mode}, {a.rpm:g} rpm, {name}: {e.size} cycles, mean {e.mean():+.2f} %, {e.min():+.2f} .. {e.max():+.2f} %, "
              f"spread {e.max() - e.min():.2f} %")
    reports = [json.loads(line)["report"] for line in (out / "parts" / "c1-intake-0@1.events.jsonl").open() if '"report"' in line]
    peaks = np.array([r["peak_lift_m"] for r in reports[3:]]) * 1e3
    cmd = np.array([r["commanded_lift_m"] for r in reports[3:]]) * 1e3
    print(f"  intake events: {sorted({s for r in reports for s in r['status']})}; peak over command {100 * (peaks / cmd - 1).min():+.1f} "
          f".. {100 * (peaks / cmd - 1).max():+.1f} %")


if __name__ == "__main__":
    main()
