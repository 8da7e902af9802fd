"""Trials against learned timing: one ActuatorCore alone at constant speed, one intake event per cycle.

    .venv/bin/python benchmarks/timing_modes.py [--duration-s 2.0]

For each speed (1000 and 3000 rpm, the shipped intake map at load 1.0) and each timing of
``valve_actuator.core.ActuatorCore`` ("trials": command instants searched by re-running the
plant; "learned": lead tables and the close trim, the plant run once), interleaved and repeated
three times (medians of the wall time, since the machine is shared): plant runs per event, the
largest open and close errors from the fourth event on (after three cycles at the operating
point), and the core's speed as a multiple of real time. The speed-up column is learned against
trials in the same process. The last line is one JSON object. docs/model.md section 16 quotes it.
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

from camless.runtime.messages import ValveEventCommand  # noqa: E402
from scheduler.timing_map import default_maps  # noqa: E402
from valve_actuator.core import ActuatorCore, warm_up  # noqa: E402

STEP_S = 0.02  # the scenarios' default communication step
LOAD = 1.0


def one(rpm: float, timing: str, duration_s: float) -> dict:
    m = default_maps().intake.at(rpm, LOAD)
    core = ActuatorCore(sample_s=1e-4, timing=timing)
    next_cycle, reports = 0, []
    t0 = time.perf_counter()
    for k in range(math.ceil(duration_s / STEP_S - 1e-9)):
        t = k * STEP_S
        core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
        events = []
        while 720.0 * next_cycle <= 6.0 * rpm * (t + 2.0 * STEP_S):
            s = 720.0 * next_cycle
            events.append(ValveEventCommand(cycle=next_cycle, open_local_deg=m.open_deg, close_local_deg=m.close_deg,
                                            open_crank_deg=s + m.open_deg, close_crank_deg=s + m.close_deg, lift_m=m.lift_m))
            next_cycle += 1
        if events:
            core.add_events(events)
        reports += core.do_step((k + 1) * STEP_S).reports
    wall = time.perf_counter() - t0
    late = reports[3:]
    return {
        "wall_s": wall, "events": len(reports), "runs_per_event": core.trials / max(len(reports), 1),
        "open_err_deg": max(abs(r.open_error_deg) for r in late if r.open_error_deg is not None),
        "close_err_deg": max(abs(r.close_error_deg) for r in late if r.close_error_deg is not None),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    warm_up()
    rows = []
    print(f"{'rpm':>6}{'timing':>9}{'runs/ev':>9}{'|open err|':>11}{'|close err|':>12}{'x real time':>12}{'speed-up':>9}")
    for rpm in (1000.0, 3000.0):
        runs = {t: [] for t in ("trials", "learned")}
        for _ in range(args.repeats):
            for timing in runs:
                runs[timing].append(one(rpm, timing, args.duration_s))
        base = statistics.median(r["wall_s"] for r in runs["trials"])
        for timing, rs in runs.items():
            wall = statistics.median(r["wall_s"] for r in rs)
            r = rs[0] | {"wall_s": wall, "rpm": rpm, "timing": timing, "x_real_time": args.duration_s / wall, "speed_up": base / wall}
            rows.append(r)
            print(f"{rpm:>6.0f}{timing:>9}{r['runs_per_event']:>9.2f}{r['open_err_deg']:>11.2f}{r['close_err_deg']:>12.2f}"
                  f"{r['x_real_time']:>12.1f}{r['speed_up']:>9.2f}")
    print("(errors in crank deg at the 1 mm crossings from the fourth event on; speed-up: learned against trials, same process)")
    print(json.dumps({"duration_s": args.duration_s, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
