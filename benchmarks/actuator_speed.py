"""How fast one valve's physics runs: the paper's RK4 in plain numpy, compiled, and the fast solver.

    .venv/bin/python benchmarks/actuator_speed.py [--quick]

Each solver simulates whole engine cycles of one valve (open to 10 mm at the cycle start, hold,
close command at a quarter cycle, seat) at 1000 and 6000 RPM, in this one process pinned to one
core, interleaved and repeated (medians), because these machines are shared and noisy: the
figures that matter are the ratios. The accuracy column is the largest valve-lift difference
from a converged reference, the same event-located RK4 at dt/8. A fresh subprocess (warm numba
cache) measures the start-up cost up to the first step and the peak memory of one actuator;
another with an empty cache measures the compile time.

Prints a table and, as its last line, one JSON object.
--quick (under a minute): fewer repeats, and the numpy baseline is timed over the first 2 ms of
each cycle (extrapolated per step: its cost per step does not depend on the phase).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from valve_actuator.control.drive import ValveCommand, ValveEventController  # noqa: E402
from valve_actuator.control.hybrid import DT_PAPER, Simulator  # noqa: E402
from valve_actuator.model.parameters import load_parameters  # noqa: E402
from valve_actuator.model.state import X_V  # noqa: E402

LIFT_M = 10e-3
SPEEDS_RPM = (1000, 6000)


def cycle_s(rpm: float) -> float:
    return 120.0 / rpm  # 720 deg of crank


def run_cycles(params, rpm: float, solver: str, n_cycles: int = 1, dt_s: float = DT_PAPER, t_end_s: float | None = None):
    """Simulate n whole valve cycles from rest; returns (wall s, trajectory t, trajectory x_v, sim)."""
    T = cycle_s(rpm)
    sim = Simulator(params, solver=solver, dt_s=dt_s)
    ts, xs = [], []
    t0 = time.perf_counter()
    for k in range(n_cycles):
        ctl = ValveEventController(ValveCommand(LIFT_M, k * T, k * T + 0.25 * T))
        stop = (k + 1) * T if t_end_s is None else min((k + 1) * T, t_end_s)
        tr = sim.run(stop, ctl)
        ts.append(tr.t_s)
        xs.append(tr.x[:, X_V])
        if t_end_s is not None and stop >= t_end_s:
            break
    wall = time.perf_counter() - t0
    return wall, np.concatenate(ts), np.concatenate(xs), sim


def max_dev_um(t, x, ref_t, ref_x) -> float:
    """Largest |x - reference| at the samples of x, reference interpolated (it is 8x denser than RK4)."""
    return float(np.max(np.abs(x - np.interp(t, ref_t, ref_x)))) * 1e6


PROBE = textwrap.dedent(
    """
    import time, resource, sys, json
    t0 = time.perf_counter()
    sys.path.insert(0, {root!r})
    from valve_actuator.control.drive import ValveCommand, ValveEventController
    from valve_actuator.control.hybrid import Simulator
    from valve_actuator.model.parameters import load_parameters
    import valve_actuator.solvers.fast.event_loop  # every kernel of the fast solver
    t_import = time.perf_counter() - t0
    p = load_parameters()
    sim = Simulator(p, solver="fast")
    ctl = ValveEventController(ValveCommand(10e-3, 0.0, 0.03))
    sim.run(25e-6, ctl)  # the first step of an opening
    t_first = time.perf_counter() - t0
    sim.run(0.12, ctl)  # then a whole 1000 RPM cycle
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({{"import_s": t_import, "first_step_s": t_first, "peak_rss_mb": rss_mb}}))
    """
)


def probe(cache_dir: str | None) -> dict:
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(root=str(ROOT))], capture_output=True, text=True, timeout=300, env=env, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="under a minute: fewer repeats, numpy timed on 2 ms per cycle")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})  # one core, inherited by the probes
    repeats = 3 if args.quick else 7
    params = load_parameters()

    # start-up, compile and memory, in fresh processes
    with tempfile.TemporaryDirectory() as cold:
        cold_probe = probe(cold)  # empty cache: compiles everything
        warm_probe = probe(cold)  # same cache, now warm
    compile_s = cold_probe["first_step_s"] - warm_probe["first_step_s"]

    # warm this process (compiles or loads, and fills the fast solver's exponential caches)
    for rpm in SPEEDS_RPM:
        run_cycles(params, rpm, "fast")
        run_cycles(params, rpm, "rk4")

    rows = {}
    for rpm in SPEEDS_RPM:
        T = cycle_s(rpm)
        _, ref_t, ref_x, _ = run_cycles(params, rpm, "rk4", dt_s=DT_PAPER / 8)
        times = {"rk4": [], "fast": [], "numpy": []}
        numpy_window = 2e-3 if args.quick else None
        devs = {}
        for _ in range(repeats):  # interleaved, so load on the machine hits all alike; each
            for solver in ("rk4", "fast"):  # solver runs a short block so it is timed with warm caches, as in its own process
                for _ in range(3 if solver == "fast" else 1):
                    wall, t, x, _ = run_cycles(params, rpm, solver)
                    times[solver].append(wall)
                devs[solver] = max_dev_um(t, x, ref_t, ref_x)
        for _ in range(1):  # seconds per run: one is enough against a ratio of thousands
            wall, t, x, _ = run_cycles(params, rpm, "numpy", t_end_s=numpy_window)
            if numpy_window is not None:
                wall *= T / numpy_window  # per-step cost is phase-independent: scale to a cycle
            else:
                devs["numpy"] = max_dev_um(t, x, ref_t, ref_x)
            times["numpy"].append(wall)
        rows[rpm] = {s: statistics.median(v) for s, v in times.items()}
        rows[rpm]["dev"] = devs
        rows[rpm]["T"] = T

    print(f"machine: {os.cpu_count()} cores (pinned to one), python {sys.version.split()[0]}")
    print(f"{'solver':<22}{'RPM':>6}{'wall s/cycle':>14}{'real-time x':>13}{'speed-up':>10}{'max |dx_v| um':>15}")
    names = {"numpy": "numpy RK4 (baseline)", "rk4": "compiled RK4", "fast": "fast (ETD2, events)"}
    for rpm in SPEEDS_RPM:
        r = rows[rpm]
        for s in ("numpy", "rk4", "fast"):
            dev = r["dev"].get(s, r["dev"]["rk4"] if s == "numpy" else float("nan"))
            note = " (same algorithm as compiled RK4)" if s == "numpy" and "numpy" not in r["dev"] else ""
            print(f"{names[s]:<22}{rpm:>6}{r[s]:>14.4g}{r['T'] / r[s]:>13.3g}{r['numpy'] / r[s]:>10.4g}{dev:>15.4f}{note}")
    print(
        f"start-up to first step (warm cache): {warm_probe['first_step_s']:.3f} s (import {warm_probe['import_s']:.3f} s); "
        f"compile (empty cache): {compile_s:.1f} s; peak memory per actuator process: {warm_probe['peak_rss_mb']:.0f} MB"
    )
    if args.quick:
        print("numpy baseline timed over the first 2 ms of each cycle and scaled to a cycle (--quick)")
    summary = {
        "speedup_vs_numpy_rk4": rows[1000]["numpy"] / rows[1000]["fast"],
        "speedup_vs_numpy_rk4_6000rpm": rows[6000]["numpy"] / rows[6000]["fast"],
        "rtf_1000rpm": rows[1000]["T"] / rows[1000]["fast"],
        "rtf_6000rpm": rows[6000]["T"] / rows[6000]["fast"],
        "max_lift_error_um": max(rows[r]["dev"]["fast"] for r in SPEEDS_RPM),
        "numpy_rk4_s_per_cycle_1000rpm": rows[1000]["numpy"],
        "compiled_rk4_s_per_cycle_1000rpm": rows[1000]["rk4"],
        "fast_s_per_cycle_1000rpm": rows[1000]["fast"],
        "fast_s_per_cycle_6000rpm": rows[6000]["fast"],
        "compile_s": compile_s,
        "cached_import_s": warm_probe["import_s"],
        "first_step_s": warm_probe["first_step_s"],
        "peak_rss_mb": warm_probe["peak_rss_mb"],
        "quick": bool(args.quick),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
