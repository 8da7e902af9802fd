"""How fast one valve's physics runs: the fast solver and the compiled RK4 against four uncompiled baselines.

    .venv/bin/python benchmarks/actuator_speed.py [--quick]

Each solver simulates whole engine cycles of one valve (open to 10 mm at the cycle start, hold,
close command at a quarter cycle, seat) at 1000 and 6000 RPM, in this one process pinned to one
core, interleaved and repeated (medians), because these machines are shared and noisy: the
figures that matter are the ratios. The solvers (``Simulator(solver=...)``):

- baselines, nothing compiled in their integration (the transition rules and the controller,
  called once per event, are the compiled ones every solver shares):
  "numpy": the paper's RK4 at dt = 5e-7 s in its matrix form, dX/dt = A(X) X + B u with the 20x20 A
  built at every right-hand side (solvers/numpy_rk4.py);
  "python": the same RK4 and event location in plain Python with a scalar right-hand side, the
  model's own rhs and event functions run un-jitted (solvers/python_rk4.py), same steps and same
  trajectory as the compiled RK4;
  "radau", "lsoda": scipy's solve_ivp on the same hybrid model and plain-Python rhs, events located
  by solve_ivp as terminal events, restarted after each transition (solvers/scipy_ivp.py; rtol
  per method, atol = rtol times each state's typical magnitude, chosen so that the lift stays
  within the fast solver's error, printed with the table);
- "rk4": the paper's RK4 compiled (numba), the reference; "fast": the fast solver.

The speed-up column is against the fastest of the four baselines at that speed, named in the
output and in the JSON. The accuracy column is the largest valve-lift difference from a
converged reference, the same event-located RK4 at dt/8, at each solver's own samples (its step
ends). A fresh subprocess (warm numba cache) measures the start-up cost up to the first step and
the peak memory of one actuator; another with an empty cache measures the compile time.

Prints a table and, as its last line, one JSON object.
--quick (under a minute): fewer repeats, one run of each scipy baseline, and the two plain RK4
baselines timed over the first 2 ms of each cycle and scaled per step to a cycle (the opening's
steps are the dearest: a whole cycle cost the scalar RK4 7-20 % less per step; neither was ever
the fastest baseline, so the speed-up column does not depend on this).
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
from valve_actuator.solvers import scipy_ivp  # noqa: E402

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


BASELINES = ("numpy", "python", "radau", "lsoda")  # no compiler in their integration
NAMES = {
    "numpy": "numpy RK4, paper matrix form",
    "python": "Python RK4, scalar rhs",
    "radau": "scipy solve_ivp Radau",
    "lsoda": "scipy solve_ivp LSODA",
    "rk4": "compiled RK4",
    "fast": "fast (ETD2, events)",
}
PLAIN_WINDOW_S = 2e-3  # --quick: the plain RK4 baselines are timed over the first 2 ms of a cycle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="under a minute: fewer repeats, plain RK4 baselines timed on 2 ms per cycle")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})  # one core, inherited by the probes
    repeats = 3 if args.quick else 7
    ivp_repeats = 1 if args.quick else 3  # scipy baselines: whole cycles, ~0.5 s each
    params = load_parameters()

    # start-up, compile and memory, in fresh processes
    with tempfile.TemporaryDirectory() as cold:
        cold_probe = probe(cold)  # empty cache: compiles everything
        warm_probe = probe(cold)  # same cache, now warm
    compile_s = cold_probe["first_step_s"] - warm_probe["first_step_s"]

    # warm this process (compiles or loads, and fills the fast solver's exponential caches; the
    # baselines import scipy and build their plain-Python model functions)
    for rpm in SPEEDS_RPM:
        run_cycles(params, rpm, "fast")
        run_cycles(params, rpm, "rk4")
    for solver in BASELINES:
        run_cycles(params, 1000, solver, t_end_s=2e-4)

    plain_window = PLAIN_WINDOW_S if args.quick else None
    rows = {}
    for rpm in SPEEDS_RPM:
        T = cycle_s(rpm)
        _, ref_t, ref_x, _ = run_cycles(params, rpm, "rk4", dt_s=DT_PAPER / 8)
        times: dict[str, list[float]] = {s: [] for s in (*BASELINES, "rk4", "fast")}
        devs: dict[str, float] = {}
        for k in range(repeats):  # interleaved, so load on the machine hits all alike; each
            for solver in ("rk4", "fast"):  # solver runs a short block so it is timed with warm caches, as in its own process
                for _ in range(3 if solver == "fast" else 1):
                    wall, t, x, _ = run_cycles(params, rpm, solver)
                    times[solver].append(wall)
                devs[solver] = max_dev_um(t, x, ref_t, ref_x)
            if k < ivp_repeats:
                for solver in ("radau", "lsoda"):  # whole cycles, always
                    wall, t, x, _ = run_cycles(params, rpm, solver)
                    times[solver].append(wall)
                    devs[solver] = max_dev_um(t, x, ref_t, ref_x)
        for solver in ("numpy", "python"):  # seconds per run: one is enough, they are the slow ones
            wall, t, x, _ = run_cycles(params, rpm, solver, t_end_s=plain_window)
            if plain_window is not None:
                wall *= T / plain_window  # fixed steps: scaled per step to a cycle
            else:
                devs[solver] = max_dev_um(t, x, ref_t, ref_x)
            times[solver].append(wall)
        r = {s: statistics.median(v) for s, v in times.items()}
        fastest = min(BASELINES, key=lambda s: r[s])
        rows[rpm] = {"s": r, "dev": devs, "T": T, "fastest": fastest}

    ivp_tol = ", ".join(f"{NAMES[s].split()[-1]} rtol {scipy_ivp.RTOL[scipy_ivp.METHODS[s]]:g}" for s in ("radau", "lsoda"))
    print(f"machine: {os.cpu_count()} cores (pinned to one), python {sys.version.split()[0]}")
    print(
        "speed-up: against the fastest baseline at that speed ("
        + ", ".join(f"{rpm} RPM: {NAMES[rows[rpm]['fastest']]}" for rpm in SPEEDS_RPM)
        + f"); baselines: {'; '.join(NAMES[s] for s in BASELINES)}"
    )
    print(f"{'solver':<30}{'RPM':>6}{'wall s/cycle':>14}{'real-time x':>13}{'speed-up':>10}{'max |dx_v| um':>15}")
    for rpm in SPEEDS_RPM:
        r, devs = rows[rpm]["s"], rows[rpm]["dev"]
        base = r[rows[rpm]["fastest"]]
        for s in (*BASELINES, "rk4", "fast"):
            dev, note = devs.get(s), ""
            if dev is None:  # a plain RK4 baseline timed on a window: same algorithm, same steps as compiled RK4
                dev, note = devs["rk4"], " (same algorithm as compiled RK4)"
            if s == rows[rpm]["fastest"]:
                note += " <- fastest baseline"
            print(f"{NAMES[s]:<30}{rpm:>6}{r[s]:>14.4g}{rows[rpm]['T'] / r[s]:>13.3g}{base / r[s]:>10.4g}{dev:>15.4f}{note}")
    print(
        f"start-up to first step (warm cache): {warm_probe['first_step_s']:.3f} s (import {warm_probe['import_s']:.3f} s); "
        f"compile (empty cache): {compile_s:.1f} s; peak memory per actuator process: {warm_probe['peak_rss_mb']:.0f} MB"
    )
    print(
        f"scipy baselines: whole cycles, median of {ivp_repeats}; {ivp_tol}, atol = rtol x each state's typical magnitude; "
        "the model's rhs and event functions as plain Python; events located by solve_ivp (terminal), transitions and "
        "controller applied between restarts"
    )
    if args.quick:
        print(
            f"numpy and Python RK4 baselines timed over the first {PLAIN_WINDOW_S * 1e3:g} ms of each cycle (the opening, "
            "whose steps are the dearest) and scaled per step to a cycle (--quick); their accuracy is compiled RK4's"
        )
    summary = {
        "fastest_baseline_1000rpm": NAMES[rows[1000]["fastest"]],
        "fastest_baseline_6000rpm": NAMES[rows[6000]["fastest"]],
        "speedup_vs_fastest_baseline": rows[1000]["s"][rows[1000]["fastest"]] / rows[1000]["s"]["fast"],
        "speedup_vs_fastest_baseline_6000rpm": rows[6000]["s"][rows[6000]["fastest"]] / rows[6000]["s"]["fast"],
        "rtf_1000rpm": rows[1000]["T"] / rows[1000]["s"]["fast"],
        "rtf_6000rpm": rows[6000]["T"] / rows[6000]["s"]["fast"],
        "max_lift_error_um": max(rows[r]["dev"]["fast"] for r in SPEEDS_RPM),
        "baseline_s_per_cycle_1000rpm": {s: rows[1000]["s"][s] for s in BASELINES},
        "baseline_s_per_cycle_6000rpm": {s: rows[6000]["s"][s] for s in BASELINES},
        "baseline_max_lift_error_um": {s: max(rows[r]["dev"].get(s, rows[r]["dev"]["rk4"]) for r in SPEEDS_RPM) for s in BASELINES},
        "scipy_rtol": {s: scipy_ivp.RTOL[scipy_ivp.METHODS[s]] for s in ("radau", "lsoda")},
        "compiled_rk4_s_per_cycle_1000rpm": rows[1000]["s"]["rk4"],
        "fast_s_per_cycle_1000rpm": rows[1000]["s"]["fast"],
        "fast_s_per_cycle_6000rpm": rows[6000]["s"]["fast"],
        "compile_s": compile_s,
        "cached_import_s": warm_probe["import_s"],
        "first_step_s": warm_probe["first_step_s"],
        "peak_rss_mb": warm_probe["peak_rss_mb"],
        "quick": bool(args.quick),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
