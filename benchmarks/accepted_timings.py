"""Random intake timings that the strategy validation accepts, run on one actuator core: how many miss their angles.

    PYTHONPATH=. .venv/bin/python benchmarks/accepted_timings.py [--control open_loop|closed_loop|scheduled] [--n 150] [--seed 7]

The draws are tests/unit/valve_actuator/test_core.py's property test's (speed 800-6000 rpm, opening anywhere in the
cycle, 90-400 deg, 1.5-12 mm, communication steps 2-50 ms), checked with its constant exhaust (PROPERTY_EXHAUST) and
run there by its ``_accepted_timing_run`` (four events at a constant speed; ``scheduled``: the closed loop's opening
schedule, the lift stepped as the scheduler steps it). Draws the validation refuses are drawn again, up to 20 n in
all. Prints each accepted timing with an event off its angles (status not ok: the issue's 0.5 deg open, 1.0 deg
close), the shortest hold (close command after the latch) among its events, and a summary line.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "unit" / "valve_actuator"))

import valve_actuator.core as core_mod  # noqa: E402
from test_core import _accepted_timing_run  # noqa: E402

HOLDS: dict[int, float] = {}


def _spy_finish() -> None:
    """Keep each event's hold (its close command after the latch) as the core finishes it."""
    orig = core_mod.ActuatorCore._finish

    def finish(self, a):
        HOLDS[a.cmd.cycle] = float(self.ctl.ctrl[core_mod.control.K_T_CLOSE]) - self.ctl.t_target_s
        orig(self, a)

    core_mod.ActuatorCore._finish = finish


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--control", choices=("open_loop", "closed_loop", "scheduled"), default="closed_loop")
    ap.add_argument("--n", type=int, default=150, help="accepted timings to run")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    _spy_finish()
    rnd = random.Random(a.seed)
    rows, drawn = [], 0
    while len(rows) < a.n and drawn < 20 * a.n:
        drawn += 1
        rpm, o, d = rnd.uniform(800, 6000), rnd.uniform(0, 719.9), rnd.uniform(90, 400)
        lift, step = rnd.uniform(1.5e-3, 12e-3), rnd.choice([0.002, 0.005, 0.01, 0.02, 0.05])
        HOLDS.clear()
        reps = _accepted_timing_run(rpm, o, d, lift, step, a.control)
        if reps is None:
            continue
        bad = [r for r in reps if r.status != ["ok"]]
        worst = max(abs(r.close_error_deg) if r.close_error_deg is not None else math.inf for r in reps)
        rows.append((rpm, o, d, lift, step, len(bad), worst, min(HOLDS.values(), default=math.nan)))
    fails = [r for r in rows if r[5]]
    for r in fails:
        print(f"rpm {r[0]:6.0f}  open {r[1]:6.1f}  duration {r[2]:6.1f} deg  lift {r[3] * 1e3:5.2f} mm  step {r[4]:g} s: "
              f"{r[5]} of 4 off, worst close {r[6]:.2f} deg, shortest hold {r[7] * 1e3:.2f} ms")
    print(f"{a.control}: {len(rows)} accepted of {drawn} drawn, {len(fails)} with an event off its angles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
