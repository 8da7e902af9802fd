"""How the co-simulation scales with valves: lockstep runs of the I4 with 4, 8 and 16 actuator processes.

    .venv/bin/python benchmarks/engine_scale.py [--quick] [--duration-s S] [--out DIR]

Each run is the I4 (firing order 1-3-4-2, default geometry) at a constant 1000 or 3000 rpm and
load 1.0, in lockstep (``camless.app.launch.run``: Zenoh router, engine, scheduler and one actuator
process per valve), with 4 valves (one intake per cylinder), 8 (one intake and one exhaust) and
16 (two and two). Default engine time: 1.0 s at 1000 rpm, 0.5 s at 3000 rpm (about 8 and 12
engine cycles); ``--duration-s`` sets both; ``--quick`` halves the defaults and runs only 4 and
16 valves (``--duration-s`` is then taken as given).

Per run it prints the engine wall time (the lockstep loop only, start-up excluded), the
real-time factor, the wall time per simulated second per valve, the actuators' compute time
(their ``do_step`` calls) and its share of engine wall x cores (how much of the machine the
physics used; the rest is co-simulation overhead or idle), trial runs per event, the largest
timing errors and whether 16 valves at 3000 rpm run at least in real time.

The baseline, measured in this same process right before and right after each run (so it sees
the same load from the machine's other users): one ``valve_actuator.core.ActuatorCore`` stepped
alone (no Zenoh, no processes) over the same engine time, fed constant-speed forecasts and one
intake event per cycle at the same timing. The ratio (co-simulated wall per valve-second) /
(in-process wall per valve-second) is the co-simulation's overhead factor: machine speed cancels
out of it, so it is the figure to compare across runs on these shared, noisy machines (1 = the
cost of one process stepping every valve in turn; with all cores busy on physics and no
overhead it would be 1 / cores).

Then one real-time run (``--realtime-s``, default 30 s): 16 valves at 3000 rpm paced to the wall
clock, with the events executed against those due, how many landed within the timing aim that
``camless run`` counts events off by (0.5 deg open, 1.0 deg close) and the worst lag of any valve
behind the crank.

``--closed-loop``: every run and the baseline with the actuators of ``scenarios/closed-loop.toml`` (the closed-loop
controller and its learned timing, the plant run once per event) and that scenario's strategy.

Prints a table and, as its last line, one JSON object. Exit status 1 if any run did not finish.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from camless.app.launch import RunOptions, run
from camless.runtime.messages import ValveEventCommand
from camless.app.scenario import parse_scenario
from camless.app.summary import RELEARN_CLOSE_DEG, RELEARN_OPEN_DEG
from scheduler.timing_map import default_maps
from valve_actuator.core import ActuatorCore, warm_up

SPEEDS_RPM = (1000.0, 3000.0)
DEFAULT_DURATION_S = {1000.0: 1.0, 3000.0: 0.5}
VALVE_LAYOUTS = {4: (1, 0), 8: (1, 1), 16: (2, 2)}  # valves: (intake, exhaust) per cylinder
LOAD = 1.0
STEP_S = 0.02  # the scenario's default communication step (camless.app.scenario.CosimSpec)
SAMPLE_S = 1e-4  # the scenario's default recording grid
VOLTAGE_V = 1000.0  # the scenario's default
TARGET = (16, 3000.0)  # 16 valves at 3000 rpm at least real time
# a real-time event is on time within the aim `camless run` counts events off by (its table's 'events off'); the
# lockstep runs' own errors are no bound: the closed loop's first event opens 0.2075 deg off at 3000 rpm in lockstep too
OPEN_TOL_DEG, CLOSE_TOL_DEG = RELEARN_OPEN_DEG, RELEARN_CLOSE_DEG


def cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# --closed-loop: the actuators as scenarios/closed-loop.toml runs them (the closed-loop controller, its learned timing,
# the plant once per event) with that scenario's strategy, the closed-loop preset (camless.app.control_maps: the shipped
# calibration regenerated for the closed loop)
CLOSED_LOOP = {"on": False}


def _closed_loop_strategy() -> dict:
    import tomllib

    return tomllib.loads((ROOT / "scenarios" / "strategies" / f"{tomllib.loads((ROOT / 'scenarios' / 'closed-loop.toml').read_text())['strategy']}.toml").read_text())


def _actuator() -> dict:
    return {"voltage_V": VOLTAGE_V, **({"control": "closed_loop", "timing": "learned"} if CLOSED_LOOP["on"] else {})}


def scenario(valves: int, rpm: float, duration_s: float, mode: str = "lockstep"):
    n_in, n_ex = VALVE_LAYOUTS[valves]
    return parse_scenario(
        {
            "name": f"bench-i4-{valves}v-{rpm:.0f}rpm",
            "description": f"engine_scale benchmark: I4, {valves} valves, {rpm:.0f} rpm, load {LOAD:g}",
            "duration_s": duration_s,
            "engine": {
                "cylinders": 4,
                "firing_order": [1, 3, 4, 2],
                "speed": {"t_s": [0.0], "engine_speed_rpm": [rpm]},
                "load": {"t_s": [0.0], "load": [LOAD]},
            },
            "valves": {"intake_per_cylinder": n_in, "exhaust_per_cylinder": n_ex},
            "cosim": {"mode": mode, "step_s": STEP_S, "sample_s": SAMPLE_S},
            "actuator": _actuator(),
            **({"strategy": _closed_loop_strategy()} if CLOSED_LOOP["on"] else {}),
        },
        source=f"the {valves}-valve {rpm:.0f} rpm benchmark scenario",
    )


# --- the baseline: one actuator core alone, in this process ------------------------------------
def core_alone(rpm: float, duration_s: float) -> dict:
    """Step one ActuatorCore over ``duration_s`` at constant ``rpm``, one intake event per cycle.

    Events are handed over as the scheduler would (each cycle once its start is within two steps);
    the timed part is what an actuator's compute_s covers (forecast in, do_step) plus add_events.
    """
    if CLOSED_LOOP["on"]:
        from scheduler.strategy import Strategy

        timing = Strategy(**_closed_loop_strategy()).maps().intake.at(rpm, LOAD)
        core = ActuatorCore(voltage_V=VOLTAGE_V, sample_s=SAMPLE_S, control="closed_loop", timing="learned")
    else:
        timing = default_maps().intake.at(rpm, LOAD)
        core = ActuatorCore(voltage_V=VOLTAGE_V, sample_s=SAMPLE_S)
    n_steps = math.ceil(duration_s / STEP_S - 1e-9)
    next_cycle, reports = 0, []
    t0 = time.perf_counter()
    for k in range(n_steps):
        t = k * STEP_S
        core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
        horizon_deg = 6.0 * rpm * (t + 2.0 * STEP_S)
        events = []
        while 720.0 * next_cycle <= horizon_deg:
            start = 720.0 * next_cycle
            events.append(
                ValveEventCommand(
                    cycle=next_cycle, open_local_deg=timing.open_deg, close_local_deg=timing.close_deg,
                    open_crank_deg=start + timing.open_deg, close_crank_deg=start + timing.close_deg, lift_m=timing.lift_m,
                )
            )
            next_cycle += 1
        if events:
            core.add_events(events)
        out = core.do_step(min((k + 1) * STEP_S, duration_s))
        reports.extend(out.reports)
    wall = time.perf_counter() - t0
    timed = [r for r in reports if "skipped" not in r.status]
    return {
        "wall_s": wall,
        "events": len(reports),
        "trials": core.trials,
        "open_err": max((abs(r.open_error_deg) for r in timed), default=None),
        "close_err": max((abs(r.close_error_deg) for r in timed), default=None),
    }


def measure_baseline(rpm: float, duration_s: float, repeats: int) -> list[dict]:
    """``repeats`` runs of the core alone, pinned to one core meanwhile (affinity restored after)."""
    old = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if old is not None:
        os.sched_setaffinity(0, {max(old)})
    try:
        return [core_alone(rpm, duration_s) for _ in range(repeats)]
    finally:
        if old is not None:
            os.sched_setaffinity(0, old)  # the run's processes must not inherit the pinning


# --- the co-simulated runs ----------------------------------------------------------------------
def one_run(valves: int, rpm: float, duration_s: float, out_dir: Path) -> dict:
    sc = scenario(valves, rpm, duration_s)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = run(RunOptions(scenario=sc, out_dir=out_dir, quiet=True), say=lambda *a, **k: None)
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the run's processes, all reaped by the launcher
    s = res.summary or {}
    wall = s.get("wall", {})
    acts = wall.get("actuators", {})
    vrows = [v for v in s.get("valves", []) if not v.get("missing")]
    statuses: dict[str, int] = {}
    for v in vrows:
        for k, n in v.get("status", {}).items():
            statuses[k] = statuses.get(k, 0) + n

    def vmax(field: str):
        vals = [v[field] for v in vrows if v.get(field) is not None]
        return max(vals) if vals else None

    return {
        "valves": valves,
        "rpm": rpm,
        "status": s.get("status", "failed"),
        "exit_code": res.exit_code,
        "message": res.message.strip(),
        "out_dir": str(res.out_dir),
        "simulated_s": s.get("simulated_s", 0.0),
        "engine_run_s": wall.get("engine_run_s"),
        "real_time_factor": wall.get("real_time_factor"),
        "launcher_s": wall.get("launcher_s"),
        "procs_cpu_s": (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime),
        "compute_s": sum(a.get("compute_s", 0.0) for a in acts.values()),
        "compute_cpu_s": sum(a.get("compute_cpu_s", 0.0) for a in acts.values()),
        "actuators_cpu_s": sum(a.get("cpu_s", 0.0) for a in acts.values()),
        "phase_cpu_s": {k: sum(a.get("phase_cpu_s", {}).get(k, 0.0) for a in acts.values())
                        for k in sorted({k for a in acts.values() for k in a.get("phase_cpu_s", {})})},
        "gas_s": wall.get("engine_gas_s"),
        "gas_cpu_s": wall.get("engine_gas_cpu_s"),
        "engine_cpu_s": wall.get("engine_cpu_s"),
        "trial_runs": sum(a.get("trial_runs", 0) for a in acts.values()),
        "events": sum(v.get("events", 0) for v in vrows),
        "event_status": statuses,
        "open_err": vmax("open_error_max_abs_deg"),
        "close_err": vmax("close_error_max_abs_deg"),
        "missing_valves": sum(1 for v in s.get("valves", []) if v.get("missing")),
        "errors": s.get("errors", []),
    }


def realtime_run(valves: int, rpm: float, duration_s: float, out_dir: Path) -> dict:
    """One real-time run: were the commanded events executed, within the timing aim, and how far behind was the slowest valve?"""
    res = run(RunOptions(scenario=scenario(valves, rpm, duration_s, mode="realtime"), out_dir=out_dir, quiet=True), say=lambda *a, **k: None)
    s = res.summary or {}
    vrows = [v for v in s.get("valves", []) if not v.get("missing")]
    timed = [e for evs in s.get("events", {}).values() for e in evs if "skipped" not in e["status"]]
    within = sum(1 for e in timed if e["open_error_deg"] is not None and e["close_error_deg"] is not None
                 and abs(e["open_error_deg"]) <= OPEN_TOL_DEG and abs(e["close_error_deg"]) <= CLOSE_TOL_DEG)
    lag = s.get("wall", {}).get("lag", {})
    return {
        "valves": valves, "rpm": rpm, "simulated_s": s.get("simulated_s", 0.0), "status": s.get("status", "failed"),
        "exit_code": res.exit_code, "real_time_factor": s.get("wall", {}).get("real_time_factor"),
        "executed": sum(v.get("executed", 0) for v in vrows),
        "due": sum((v.get("commanded") or 0) - v.get("pending_at_end", 0) - v.get("in_flight_at_end", 0) for v in vrows),
        "lost": s.get("events_lost"), "within_tolerance": within, "timed": len(timed),
        "worst_lag_ms": lag.get("worst_ms"), "worst_lag_deg": lag.get("worst_deg"), "median_lag_ms": lag.get("median_ms"),
        "slowest_valve": lag.get("valve"), "faults": len(s.get("faults", [])),
    }


def fmt(v, spec: str, width: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return f"{'-':>{width}}"
    return f"{v:>{width}{spec}}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="half the engine time, 4 and 16 valves only")
    ap.add_argument("--duration-s", type=float, default=None, help="engine time of every run, s (default 1.0 at 1000 rpm, 0.5 at 3000)")
    ap.add_argument("--out", type=Path, default=None, help="keep each run's output folder under DIR (default: a temp dir, removed)")
    ap.add_argument("--repeats", type=int, default=None, help="baseline repeats before and after each run (default 2)")
    ap.add_argument("--closed-loop", action="store_true", help="the actuators of scenarios/closed-loop.toml (closed-loop "
                    "controller, learned timing: the plant once per event) and its strategy, in every run and the baseline")
    ap.add_argument("--realtime-s", type=float, default=30.0,
                    help="engine time of the real-time run (16 valves at 3000 rpm; 0: none), s (default 30)")
    args = ap.parse_args()
    CLOSED_LOOP["on"] = args.closed_loop
    if args.duration_s is not None:
        durations = {rpm: args.duration_s for rpm in SPEEDS_RPM}
    else:
        durations = {rpm: d * (0.5 if args.quick else 1.0) for rpm, d in DEFAULT_DURATION_S.items()}
    valve_counts = (4, 16) if args.quick else (4, 8, 16)
    repeats = max(args.repeats or 2, 1)
    n_cores = cores()

    print(
        f"machine: {os.cpu_count()} cpus ({n_cores} usable), python {sys.version.split()[0]}, {platform.platform()}; "
        f"load average at start {os.getloadavg()[0]:.2f}"
    )
    print(
        "note: this machine is shared with other users at the same time; wall times move with their load, "
        "the overhead factor (a ratio against a baseline measured in this process) much less"
    )
    sys.stdout.flush()

    t_warm = warm_up()  # compile or load the kernels here, so neither the baseline nor the launcher pays for it
    base_runs: dict[float, list[dict]] = {rpm: [] for rpm in SPEEDS_RPM}

    tmp = None
    root = args.out
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="camless-engine-scale-")
        root = Path(tmp.name)
    rows = []
    t_all = time.monotonic()
    try:
        for rpm in SPEEDS_RPM:
            for valves in valve_counts:
                print(f"  running {valves} valves at {rpm:.0f} rpm for {durations[rpm]:g} s of engine time ...", file=sys.stderr, flush=True)
                before = measure_baseline(rpm, durations[rpm], repeats)
                r = one_run(valves, rpm, durations[rpm], root / f"i4-{valves}v-{rpm:.0f}rpm")
                bracket = before + measure_baseline(rpm, durations[rpm], repeats)
                base_runs[rpm].extend(bracket)
                r["base_per_valve_s"] = statistics.median([b["wall_s"] / durations[rpm] for b in bracket])
                rows.append(r)
                if r["status"] == "interrupted":
                    break
            if rows and rows[-1]["status"] == "interrupted":
                break
        rt = None
        if args.realtime_s > 0 and not (rows and rows[-1]["status"] == "interrupted"):
            print(f"  running {TARGET[0]} valves at {TARGET[1]:.0f} rpm in real time for {args.realtime_s:g} s ...", file=sys.stderr, flush=True)
            rt = realtime_run(TARGET[0], TARGET[1], args.realtime_s, root / "realtime")
    finally:
        if tmp is not None:
            tmp.cleanup()
    t_runs = time.monotonic() - t_all
    base = {}
    for rpm, runs in base_runs.items():
        if not runs:
            continue
        per_vs = [b["wall_s"] / durations[rpm] for b in runs]
        base[rpm] = {
            "wall_per_valve_s": statistics.median(per_vs),
            "min": min(per_vs),
            "max": max(per_vs),
            "trials_per_event": runs[0]["trials"] / max(runs[0]["events"], 1),
            "events": runs[0]["events"],
            "open_err": runs[0]["open_err"],
            "close_err": runs[0]["close_err"],
        }

    for r in rows:
        sim, ew = r["simulated_s"], r["engine_run_s"]
        r["wall_per_valve_s"] = ew / (sim * r["valves"]) if ew and sim else None
        r["physics_share"] = r["compute_s"] / (ew * n_cores) if ew else None
        r["cpu_busy"] = r["procs_cpu_s"] / (r["launcher_s"] * n_cores) if r["launcher_s"] else None
        # inside the actuators: their processes' CPU besides the physics, per second of physics (the target is <= 0.25)
        r["actuator_overhead"] = ((r["actuators_cpu_s"] - r["compute_cpu_s"]) / r["compute_cpu_s"]
                                  if r.get("compute_cpu_s") and r.get("actuators_cpu_s") else None)
        b_c = r["base_per_valve_s"]
        r["compute_vs_base"] = r["compute_s"] / (sim * r["valves"] * b_c) if sim and b_c else None
        r["trials_per_event"] = r["trial_runs"] / r["events"] if r["events"] else None
        b = r["base_per_valve_s"]
        r["overhead_factor"] = r["wall_per_valve_s"] / b if r["wall_per_valve_s"] and b else None

    print()
    print(f"lockstep runs: I4 1-3-4-2, default geometry, constant speed, load {LOAD:g}, step {STEP_S * 1e3:g} ms; "
          f"physics share = actuators' compute_s / (engine wall x {n_cores} cores)")
    head = (
        f"{'valves':>6}{'rpm':>6}{'sim s':>7}{'engine wall s':>14}{'sim/wall':>9}{'wall s/(sim s*valve)':>21}"
        f"{'compute s':>10}{'physics':>8}{'compute/base':>13}{'CPU busy':>9}{'trials/ev':>10}{'events':>7}{'|open err|':>11}{'|close err|':>12}"
        f"{'baseline':>9}{'overhead x':>11}{'physics CPU s':>14}{'act. extra':>11}{'engine CPU s':>13}{'gas CPU s':>10}{'launcher s':>11}  status"
    )
    print(head)
    for r in rows:
        share = None if r["physics_share"] is None else 100.0 * r["physics_share"]
        busy = None if r["cpu_busy"] is None else 100.0 * r["cpu_busy"]
        extra = None if r.get("actuator_overhead") is None else 100.0 * r["actuator_overhead"]
        late = {k: n for k, n in r["event_status"].items() if k != "ok"}
        note = r["status"] + ("" if not late else " (" + ", ".join(f"{k} {n}" for k, n in sorted(late.items())) + ")")
        print(
            f"{r['valves']:>6}{r['rpm']:>6.0f}{fmt(r['simulated_s'], '.3f', 7)}{fmt(r['engine_run_s'], '.2f', 14)}"
            f"{fmt(r['real_time_factor'], '.3f', 9)}{fmt(r['wall_per_valve_s'], '.4f', 21)}{fmt(r['compute_s'], '.2f', 10)}"
            f"{fmt(share, '.0f', 7)}%{fmt(r['compute_vs_base'], '.1f', 13)}{fmt(busy, '.0f', 8)}%{fmt(r['trials_per_event'], '.2f', 10)}{r['events']:>7}"
            f"{fmt(r['open_err'], '.3f', 11)}{fmt(r['close_err'], '.3f', 12)}{fmt(r['base_per_valve_s'], '.4f', 9)}{fmt(r['overhead_factor'], '.1f', 11)}"
            f"{fmt(r['compute_cpu_s'], '.2f', 14)}{fmt(extra, '.0f', 10)}%{fmt(r.get('engine_cpu_s'), '.2f', 13)}{fmt(r.get('gas_cpu_s'), '.2f', 10)}{fmt(r['launcher_s'], '.1f', 11)}  {note}"
        )
    print("(errors in crank deg at the 1 mm crossings, largest over all valves; trials/ev counts every trial run, "
          "at least 2 per event: one for the open, one for the close)")
    print("(compute_s is wall time measured inside each actuator around its step's physics: with more runnable processes "
          "than cores it includes waiting for a core, so a physics share above 100 % means the cores were oversubscribed; "
          "compute/base = compute_s per valve-second over the baseline's wall per valve-second, 1 = the physics cost as much "
          "as alone; CPU busy = user+sys CPU of all the run's processes, start-up included, / (launcher wall x cores); "
          "physics CPU s = the actuators' main-thread CPU in their physics; act. extra = the actuator processes' CPU besides "
          "their physics (messaging, recording, Zenoh's and rerun's threads), % of the physics CPU; engine CPU s = the engine "
          "process's CPU, start-up included; gas CPU s = its gas-exchange integration's (engine/gas_run.py, on its worker thread "
          "beside the steps; the wall time of it, which counts waiting for a core, is gas_s in the JSON))")
    print()
    print(f"baseline: one ActuatorCore stepping alone in this process (no Zenoh, no processes), pinned to one core, "
          f"{repeats} runs right before and {repeats} right after each co-simulated run; all of them here, the median of each "
          f"run's own {2 * repeats} in its 'baseline' column")
    print(f"{'rpm':>6}{'sim s':>7}{'wall s/(sim s*valve)':>21}{'min-max':>18}{'real-time x':>12}{'trials/ev':>10}{'events':>7}"
          f"{'|open err|':>11}{'|close err|':>12}")
    for rpm, b in base.items():
        print(
            f"{rpm:>6.0f}{durations[rpm]:>7.3f}{b['wall_per_valve_s']:>21.4f}{b['min']:>9.4f}-{b['max']:<8.4f}"
            f"{1.0 / b['wall_per_valve_s']:>12.1f}{b['trials_per_event']:>10.2f}{b['events']:>7}"
            f"{fmt(b['open_err'], '.3f', 11)}{fmt(b['close_err'], '.3f', 12)}"
        )
    print(f"overhead x = (co-simulated wall per valve-second) / (its bracketing baseline's wall per valve-second); "
          f"1 = the cost of stepping every valve in turn in one process, 1/{n_cores} = all {n_cores} cores on physics, no overhead")

    tgt = next((r for r in rows if (r["valves"], r["rpm"]) == TARGET), None)
    base_t = tgt["base_per_valve_s"] if tgt else None
    met = bool(tgt and tgt["status"] == "done" and (tgt["real_time_factor"] or 0.0) >= 1.0)
    if tgt is None:
        print(f"target: {TARGET[0]} valves at {TARGET[1]:.0f} rpm at least real time: not run")
    else:
        print(
            f"target: {TARGET[0]} valves at {TARGET[1]:.0f} rpm at least real time: {'MET' if met else 'NOT MET'} "
            f"(sim/wall {fmt(tgt['real_time_factor'], '.3f', 0)}; it would need the overhead factor at or below "
            f"{fmt(1.0 / (TARGET[0] * base_t), '.2f', 0)})"
        )
        need = TARGET[0] * base_t
        best = TARGET[0] * min(b["wall_s"] / durations[TARGET[1]] for b in base_runs[TARGET[1]])
        print(
            f"  the physics alone (baseline) of {TARGET[0]} valves at {TARGET[1]:.0f} rpm needs {need:.2f} core-s per simulated s "
            f"({best:.2f} in the fastest baseline run): on {n_cores} cores, with no co-simulation overhead at all, sim/wall could "
            f"reach at most {n_cores / need:.2f} ({n_cores / best:.2f})"
        )
    if rt is not None:
        print()
        print(f"real time: {rt['valves']} valves at {rt['rpm']:.0f} rpm for {rt['simulated_s']:g} s of engine time (status {rt['status']}, "
              f"exit {rt['exit_code']}, {rt['faults']} fault(s))")
        pct = 100.0 * rt["within_tolerance"] / rt["timed"] if rt["timed"] else 0.0
        print(f"  events executed / due: {rt['executed']} / {rt['due']} (lost {rt['lost']}); within {OPEN_TOL_DEG:g} deg open and "
              f"{CLOSE_TOL_DEG:g} deg close: {rt['within_tolerance']} of {rt['timed']} ({pct:.1f} %)")
        print(f"  worst lag of any valve behind the crank: {fmt(rt['worst_lag_ms'], '.1f', 0)} ms ({fmt(rt['worst_lag_deg'], '.0f', 0)} crank deg, "
              f"{rt['slowest_valve']}), its median {fmt(rt['median_lag_ms'], '.1f', 0)} ms; real-time factor {fmt(rt['real_time_factor'], '.3f', 0)}")
    print(
        f"kernels warmed in {t_warm:.1f} s; co-simulated runs took {t_runs:.0f} s of wall time in all; "
        f"load average at the end {os.getloadavg()[0]:.2f}"
    )
    failed = [r for r in rows if r["status"] != "done" or r["exit_code"] != 0]
    for r in failed:
        print(f"FAILED: {r['valves']} valves at {r['rpm']:.0f} rpm: status {r['status']}, exit {r['exit_code']}: {r['message']}")
        for e in r["errors"]:
            print(f"  {e}")
    if args.out is not None:
        print(f"run folders kept under {args.out}")

    summary = {
        "quick": bool(args.quick),
        "cores": n_cores,
        "durations_s": {f"{rpm:.0f}": d for rpm, d in durations.items()},
        "runs": [
            {k: r[k] for k in ("valves", "rpm", "status", "simulated_s", "engine_run_s", "real_time_factor", "wall_per_valve_s",
                               "compute_s", "physics_share", "compute_vs_base", "procs_cpu_s", "cpu_busy", "trials_per_event", "events", "open_err", "close_err",
                               "base_per_valve_s", "overhead_factor", "compute_cpu_s", "actuators_cpu_s",
                               "actuator_overhead", "phase_cpu_s", "gas_s", "gas_cpu_s", "engine_cpu_s", "launcher_s")}
            for r in rows
        ],
        "baseline_wall_per_valve_s": {f"{rpm:.0f}": b["wall_per_valve_s"] for rpm, b in base.items()},
        "closed_loop": CLOSED_LOOP["on"],
        "target_16v_3000rpm_real_time": met,
        "realtime": rt,
        "failed": len(failed),
    }
    print(json.dumps(summary))
    return 1 if failed or len(rows) < len(valve_counts) * len(SPEEDS_RPM) else 0


if __name__ == "__main__":
    sys.exit(main())
