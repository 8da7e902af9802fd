"""What the closed loop costs against the open loop: one ActuatorCore, CPU per second of model time, in one process.

    .venv/bin/python benchmarks/closed_loop_cost.py [--rounds 5] [--duration-s 1.0]

For 1000 and 3000 rpm (the shipped intake map at load 1.0, benchmarks/timing_modes.py's set-up) and the modes
trials and learned (open loop) and closed (learned timing, the closed-loop controller), interleaved over
``--rounds`` rounds: the CPU (``time.thread_time``: the machine is shared) of a core's ``do_step`` calls per
second of model time, "fresh" over a new core's first ``--duration-s`` and "steady" over the same span after
its first second (its table of linear parts filled); each figure is the least over the rounds (other users
of the machine only ever add to it). The closed loop's cost is given as ratios to the open loop's, measured
beside it: the machine's speed cancels out of them, so they compare across runs and across checkouts
(run it with another checkout first on PYTHONPATH for its figures). Then one 10 mm event from rest
(1000 V, 1000 rpm, ``valve_actuator.paper.closed_loop.run_event``) with the stem sensor at 10, 20 and 40 kHz
(latency 0): the compiled loop's CPU against the rows it wrote, i.e. what the samples cost.

The last line is one JSON object. docs/model.md sections 9c and 23 quote it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT.parent))

from scheduler.timing_map import default_maps  # noqa: E402
from timing_modes import LOAD, MODES, STEP_S  # noqa: E402
from valve_actuator.alone import ConstantSpeed, map_event  # noqa: E402
from valve_actuator.control.closed_loop import ClosedLoop, StemSensor  # noqa: E402
from valve_actuator.core import ActuatorCore, warm_up  # noqa: E402
from valve_actuator.paper.closed_loop import run_event  # noqa: E402
from valve_actuator.solvers.fast import event_loop  # noqa: E402

WARM_S = 1.0  # s of model time before "steady" is measured: a core's table holds its entries by then


def core_cpu_ms_per_s(rpm: float, mode: str, warm_s: float, duration_s: float) -> float:
    """CPU of one core's do_step calls over [warm_s, warm_s + duration_s) of model time, ms per s."""
    m = default_maps().intake.at(rpm, LOAD)
    timing, control = MODES[mode]
    core = ActuatorCore(sample_s=1e-4, timing=timing, control=control)
    feed, cpu = ConstantSpeed(core, rpm, lambda cycle: map_event(cycle, m.open_deg, m.close_deg, m.lift_m), step_s=STEP_S), 0.0
    for k in range(math.ceil((warm_s + duration_s) / STEP_S - 1e-9)):
        c0 = time.thread_time()
        feed.step(k)
        if k * STEP_S >= warm_s - 1e-9:
            cpu += time.thread_time() - c0
    return cpu / duration_s * 1e3


def sample_rate_cost(rounds: int) -> dict:
    """The compiled loop's CPU for one closed-loop event with the sensor at 10, 20 and 40 kHz (least of rounds)."""
    orig = event_loop.run_valve_compiled
    spent = [0.0]

    def timed(*a):
        t0 = time.thread_time()
        r = orig(*a)
        spent[0] += time.thread_time() - t0
        return r

    cls = {hz: ClosedLoop(sensor=replace(StemSensor(), rate_Hz=hz, latency_s=0.0)) for hz in (10e3, 20e3, 40e3)}
    out: dict = {}
    event_loop.run_valve_compiled = timed
    try:
        for cl in cls.values():  # the table's entries for these runs
            run_event(10e-3, 1000.0, rpm=1000.0, closed_loop=cl)
        for _ in range(rounds):
            for hz, cl in cls.items():
                spent[0] = 0.0
                res, _wall = run_event(10e-3, 1000.0, rpm=1000.0, closed_loop=cl)
                best = out.get(hz, (math.inf, 0))[0]
                out[hz] = (min(best, spent[0] * 1e3), int(res.trajectory.t_s.size))
    finally:
        event_loop.run_valve_compiled = orig
    return {f"{hz / 1e3:g} kHz": {"compiled_loop_ms": v[0], "rows": v[1]} for hz, v in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--rpm", type=float, nargs="+", default=[1000.0, 3000.0])
    args = ap.parse_args()
    warm_up()
    jobs = [(rpm, mode, kind) for rpm in args.rpm for mode, kind in
            (("trials", "steady"), ("learned", "steady"), ("closed", "fresh"), ("closed", "steady"))]
    for mode in ("learned", "closed"):  # this process's linear parts for both controllers
        core_cpu_ms_per_s(3000.0, mode, 0.0, 0.2)
    best: dict = {}
    for _ in range(args.rounds):
        for job in jobs:
            v = core_cpu_ms_per_s(job[0], job[1], 0.0 if job[2] == "fresh" else WARM_S, args.duration_s)
            best[job] = min(best.get(job, math.inf), v)
    rows = []
    for rpm in args.rpm:
        tr, le = best[(rpm, "trials", "steady")], best[(rpm, "learned", "steady")]
        for kind in ("fresh", "steady"):
            cl = best[(rpm, "closed", kind)]
            rows.append({"rpm": rpm, "closed": kind, "trials_ms_per_s": tr, "learned_ms_per_s": le, "closed_ms_per_s": cl,
                         "closed_over_learned": cl / le, "closed_over_trials": cl / tr, "closed_x_real_time_cpu": 1e3 / cl})
            print(f"{rpm:6.0f} rpm: CPU ms per s of model time: trials {tr:6.1f}, learned {le:6.1f}, closed ({kind}) {cl:6.1f}; "
                  f"closed / learned {cl / le:.2f}, closed / trials {cl / tr:.2f}, closed {1e3 / cl:.1f}x real time (CPU)")
    rate = sample_rate_cost(args.rounds)
    for k, v in rate.items():
        print(f"one closed-loop 10 mm event at 1000 rpm, sensor at {k:>6}: compiled loop {v['compiled_loop_ms']:.2f} ms, {v['rows']} rows")
    print(json.dumps({"rounds": args.rounds, "duration_s": args.duration_s, "cores": rows, "sample_rate": rate}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
