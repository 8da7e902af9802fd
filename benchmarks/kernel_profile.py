"""Where one valve's time goes: counts of the fast solver's work and the cost of its pieces, measured.

    .venv/bin/python benchmarks/kernel_profile.py [--rpm 3000] [--duration-s 1.0]
    .venv/bin/python benchmarks/kernel_profile.py --control closed_loop --timing learned

numba code is invisible to py-spy and cProfile, so this counts instead of sampling:

1. Work per event, read off the samples the compiled loop writes (one row per accepted step):
   full ETD steps (h = 25 us) in affine modes (the slider held: its velocity exactly zero at both
   ends) and in moving modes, exact sub-steps (h/2 ... h/32: the step ramp after an event, the
   bracketing of a crossing, the last partial step), the reference RK4's rows (<= 0.5 us: the
   crossing located in its last bracket, the last sliver), and the located events by name; the
   calls of ``run_valve_compiled`` by the status they return (NEED_KEY: a linear part missing).
   With the closed loop also the rows that end on a stem-sensor sample instant (each sample ends a
   stretch of the compiled loop) and the reference RK4's rows by where they end (a sample, a located
   event, or neither: a whole gap shorter than one step integrated by the reference).
2. CPU time (``time.thread_time``, the machine is shared) of one ``ActuatorCore`` following the
   shipped intake map at constant speed (benchmarks/timing_modes.py's set-up), split into the
   compiled loop, the Python of ``Simulator.run`` around it (buffers, event records, the
   Trajectory) and the core's own Python (trials, samples on the grid, energies, reports).
3. The pieces in isolation, each in a compiled loop of 200,000 calls (best of 7): the right-hand
   side, the event functions, the slider-crank kinematics, a 20x20 product, one ETD step in a
   moving and in an affine mode, one RK4 step; and from Python the dispatch of the compiled loop
   and the fixed cost of a ``Simulator.run`` call.

The last line is one JSON object. docs/model.md section 9c quotes it.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from numba import njit  # noqa: E402

import timing_modes  # noqa: E402
from valve_actuator.control import hybrid, rules  # noqa: E402
from valve_actuator.control.drive import ValveCommand, ValveEventController  # noqa: E402
from valve_actuator.control.hybrid import Simulator  # noqa: E402
from valve_actuator.core import warm_up  # noqa: E402
from valve_actuator.model.parameters import load_parameters  # noqa: E402
from valve_actuator.model.rhs import event_functions, rhs  # noqa: E402
from valve_actuator.model.slider_crank import crank_kinematics  # noqa: E402
from valve_actuator.model.state import N_EVENT, X_RA, XD_RA  # noqa: E402
from valve_actuator.solvers.fast import event_loop  # noqa: E402
from valve_actuator.solvers.fast.etd import H_ACTIVE_S, R_F0, R_N0, R_X1, _matvec, _residual, etd_step, sparse_columns  # noqa: E402
from valve_actuator.solvers.fast.linear_parts import LinearParts  # noqa: E402
from valve_actuator.solvers.rk4 import rk4_step  # noqa: E402
from valve_actuator.solvers.status import Status  # noqa: E402

DT_REF_S = 5e-7


def classify(t0: float, t: np.ndarray, x: np.ndarray, counts: collections.Counter, ctrl=None, event_t=()) -> None:
    """Count the rows of one run by the kind of step that wrote them (``ctrl``: the controller's state, for the
    closed loop's sample instants; ``event_t``: the located events' times)."""
    if not t.size:
        return
    dt = np.diff(np.concatenate([[t0], t]))
    xd = np.concatenate([[np.nan], x[:, XD_RA]])
    full = np.abs(dt - H_ACTIVE_S) < 1e-12
    held = (xd[1:] == 0.0) & (xd[:-1] == 0.0)  # the slider held over the whole step: an affine mode
    sub = np.zeros(t.size, bool)
    for k in range(1, 6):
        sub |= np.abs(dt - H_ACTIVE_S / 2**k) < 1e-12
    counts["full steps, affine"] += int(np.sum(full & held))
    counts["full steps, moving"] += int(np.sum(full & ~held))
    counts["sub-steps h/2..h/32"] += int(np.sum(sub))
    counts["RK4 rows (<= 0.5 us)"] += int(np.sum(dt <= DT_REF_S * (1 + 1e-9)))
    counts["rows"] += int(t.size)
    if ctrl is not None and ctrl[rules.K_CL] == 1.0:
        rk4 = dt <= DT_REF_S * (1 + 1e-9)
        k = (t - ctrl[rules.K_T_OPEN]) / ctrl[rules.K_TS]
        on_sample = np.abs(k - np.round(k)) * ctrl[rules.K_TS] < 1e-12  # s: far below any step, far above round-off of t
        ev = np.asarray(event_t, float)
        on_event = np.isin(t, ev) if ev.size else np.zeros(t.size, bool)
        counts["rows ending on a sample"] += int(np.sum(on_sample))
        counts["RK4 rows ending on a sample"] += int(np.sum(rk4 & on_sample))
        counts["RK4 rows ending on an event"] += int(np.sum(rk4 & on_event & ~on_sample))
        counts["RK4 rows ending on neither"] += int(np.sum(rk4 & ~on_event & ~on_sample))
        counts["rows < 1 ns (round-off slivers)"] += int(np.sum(dt < 1e-9))
        # between events: before the open command, or after the clutch locked on the seat (no samples there)
        lock = ctrl[rules.K_T_SEATED] + ctrl[rules.K_T_SETTLE]
        rest = (t <= ctrl[rules.K_T_OPEN]) | (t > lock if lock == lock else np.zeros(t.size, bool))
        counts["full steps, moving, between events"] += int(np.sum(full & ~held & rest))
        counts["full steps, affine, between events"] += int(np.sum(full & held & rest))


def core_profile(rpm: float, mode: str, duration_s: float) -> dict:
    """Counts and CPU split of one core over ``duration_s`` of model time."""
    orig_loop, orig_run = event_loop.run_valve_compiled, hybrid.Simulator.run
    counts: collections.Counter = collections.Counter()
    events: collections.Counter = collections.Counter()
    statuses: collections.Counter = collections.Counter()
    cpu = collections.Counter()

    def loop(*a):
        t0 = time.thread_time()
        r = orig_loop(*a)
        cpu["compiled loop"] += time.thread_time() - t0
        statuses[Status(int(r[3])).name] += 1
        return r

    def run(self, *a, **k):
        self.keep_events = True  # the core's simulator keeps none by default: the counts below read them
        t0, ne, c0 = self.t, len(self.events), time.thread_time()
        tr = orig_run(self, *a, **k)
        cpu["Simulator.run"] += time.thread_time() - c0
        ctrl = getattr(a[1] if len(a) > 1 else k.get("controller"), "ctrl", None)
        classify(t0, tr.t_s, tr.x, counts, ctrl, [e.t_s for e in self.events[ne:]])
        events.update(e.name for e in self.events[ne:])
        del self.events[ne:]  # counted: a growing list of records would cost the garbage collector the run's time
        counts["Simulator.run calls"] += 1
        return tr

    timing_modes.one(rpm, mode, 0.2)  # warm: this core's linear parts, the Python caches
    event_loop.run_valve_compiled, hybrid.Simulator.run = loop, run
    try:
        c0 = time.thread_time()
        res = timing_modes.one(rpm, mode, duration_s)
        total = time.thread_time() - c0
    finally:
        event_loop.run_valve_compiled, hybrid.Simulator.run = orig_loop, orig_run
    n_ev = max(res["events"], 1)
    return {
        "rpm": rpm, "mode": mode, "valve_events": res["events"], "runs_per_event": res["runs_per_event"],
        "per_valve_event": {k: v / n_ev for k, v in {**counts, "located events": sum(events.values())}.items()},
        "located_events_per_valve_event": {k: v / n_ev for k, v in events.most_common()},
        "compiled_loop_calls_per_valve_event": {k: v / n_ev for k, v in statuses.items()},
        "cpu_s": {"total": total, "compiled loop": cpu["compiled loop"],
                  "Simulator.run around it": cpu["Simulator.run"] - cpu["compiled loop"],
                  "core (Python)": total - cpu["Simulator.run"]},
        "x_real_time_cpu": duration_s / total,
    }


# --- the pieces in isolation ---------------------------------------------------------------


@njit
def _t_rhs(N, x, m, c):
    out = np.empty(20)
    s = 0.0
    for k in range(N):
        x[0] += 1e-20
        rhs(0.0, x, m, c, out)
        s += out[3]
    return s


@njit
def _t_events(N, x, m, c):
    g, d = np.empty(N_EVENT), np.empty(N_EVENT)
    s = 0.0
    for k in range(N):
        x[0] += 1e-20
        event_functions(0.0, x, m, c, g, d)
        s += g[1]
    return s


@njit
def _t_kinematics(N, c, xs):
    s = 0.0
    for k in range(N):
        a, b, cc, dd = crank_kinematics(c, xs[k % xs.shape[0]])
        s += a + b + cc + dd
    return s


@njit
def _t_matvec(N, M, x):
    out = np.empty(20)
    s = 0.0
    for k in range(N):
        x[0] += 1e-20
        _matvec(M, x, out)
        s += out[3]
    return s


@njit
def _t_etd(N, x, m, c, A, Phi, G1, G2h, affine):
    sc, g = np.empty((10, 20)), np.empty(20)
    sp_i, sp_j, sp_v = np.empty(400, np.int64), np.empty(400, np.int64), np.empty(400)
    nnz = sparse_columns(A, sp_i, sp_j, sp_v)
    memo = np.full(5, np.nan)
    _residual(0.0, x, m, c, nnz, sp_i, sp_j, sp_v, sc, R_F0, R_N0, memo)
    s = 0.0
    for k in range(N):
        x[0] += 1e-20
        _matvec(G1, sc[R_N0], g)
        etd_step(0.0, x, H_ACTIVE_S, m, c, Phi, g, G2h, affine, nnz, sp_i, sp_j, sp_v, sc, R_X1, memo)
        s += sc[R_X1, 3]
    return s


@njit
def _t_rk4(N, x, m, c):
    out, k1, k2, k3, k4, tmp = np.empty(20), np.empty(20), np.empty(20), np.empty(20), np.empty(20), np.empty(20)
    s = 0.0
    for k in range(N):
        x[0] += 1e-20
        rk4_step(0.0, x, DT_REF_S, m, c, out, k1, k2, k3, k4, tmp)
        s += out[3]
    return s


def _best_ns(f, *args, n: int = 200_000) -> float:
    f(10, *args)
    best = np.inf
    for _ in range(7):
        t0 = time.perf_counter()
        f(n, *args)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e9


def pieces() -> dict:
    p = load_parameters()
    out = {}
    for label, t_at, t_close in (("moving", 0.4e-3, 5e-3), ("affine", 0.5e-3, 1.0)):
        sim = Simulator(p, solver="fast")
        # "moving": 0.4 ms into an opening (a pawl drives the slider); "affine": at rest before the command
        sim.run(t_at, ValveEventController(ValveCommand(10e-3, 0.0 if label == "moving" else 1e-3, t_close)))
        x, m, c = sim.x.copy(), sim.m.copy(), sim.c
        A, Phi, G1, G2h, _lo, _hi = LinearParts.shared(c).get(sim.t, m, x[X_RA], H_ACTIVE_S)
        out[f"ETD step, {label} ({int((A != 0).sum())} nonzeros in A)"] = _best_ns(_t_etd, x.copy(), m, c, A, Phi[0], G1[0], G2h[0], label == "affine")
        out[f"event functions, {label}"] = _best_ns(_t_events, x.copy(), m, c)
        if label == "moving":
            out["right-hand side"] = _best_ns(_t_rhs, x.copy(), m, c)
            out["slider-crank kinematics"] = _best_ns(_t_kinematics, c, np.linspace(-1e-3, 1e-3, 101))
            out["20x20 product"] = _best_ns(_t_matvec, Phi[0], x.copy())
            out["RK4 step (reference)"] = _best_ns(_t_rk4, x.copy(), m, c)
    # from Python: the dispatch of the compiled loop (a call that does nothing) and a short Simulator.run
    sim = Simulator(p, solver="fast")
    ctl = ValveEventController(ValveCommand(10e-3, 1.0, 2.0))
    sim.run(1e-4, ctl)
    sim.run(sim.t + 1e-9, ctl)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        sim.run(sim.t + 1e-9, ctl)
    out["Simulator.run, fixed cost (one RK4 sliver)"] = (time.perf_counter() - t0) / n * 1e9
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rpm", type=float, default=3000.0)
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--modes", nargs="+", default=None, choices=list(timing_modes.MODES),
                    help="timing_modes.py's modes (default: trials and learned, open loop)")
    ap.add_argument("--control", choices=["open_loop", "closed_loop"], default=None, help="profile this controller (with --timing)")
    ap.add_argument("--timing", choices=["trials", "learned"], nargs="+", default=None, help="with --control: these timings")
    args = ap.parse_args()
    if args.control is not None or args.timing is not None:
        want = {(t, args.control or "open_loop") for t in (args.timing or ["trials", "learned"])}
        args.modes = [name for name, tc in timing_modes.MODES.items() if tc in want]
    args.modes = args.modes or ["trials", "learned"]
    warm_up()
    cores = [core_profile(args.rpm, mode, args.duration_s) for mode in args.modes]
    for r in cores:
        print(f"core at {r['rpm']:.0f} rpm, {r['mode']}: {r['valve_events']} valve events, {r['runs_per_event']:.2f} plant runs each, "
              f"{r['x_real_time_cpu']:.1f}x real time (CPU)")
        print("  per valve event: " + ", ".join(f"{k} {v:.0f}" for k, v in r["per_valve_event"].items()))
        print("  located events per valve event: " + ", ".join(f"{k} {v:.1f}" for k, v in r["located_events_per_valve_event"].items()))
        print("  compiled-loop returns per valve event: " + ", ".join(f"{k} {v:.1f}" for k, v in r["compiled_loop_calls_per_valve_event"].items()))
        tot = r["cpu_s"]["total"]
        print("  CPU: " + ", ".join(f"{k} {v * 1e3:.0f} ms ({v / tot * 100:.0f} %)" for k, v in r["cpu_s"].items() if k != "total")
              + f"; total {tot * 1e3:.0f} ms for {args.duration_s:g} s")
    pc = pieces()
    print("pieces in isolation (ns per call, best of 7):")
    for k, v in pc.items():
        print(f"  {k:48s} {v:9.0f}")
    print(json.dumps({"cores": cores, "pieces_ns": pc}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
