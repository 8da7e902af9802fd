"""The run summary: built from the role processes' part files, printed as a table, saved as summary.json.

Simulated results (``valves``, ``by_speed``, ``events``) depend on the scenario only, so two
lockstep runs give the same ones; wall-clock figures sit apart under ``wall``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from rich.table import Table

from camless.runtime.keys import STOPPING, valve_name

SPEED_BAND_RPM = 500.0


def _abs_max(values: list[float | None]) -> float | None:
    v = [abs(x) for x in values if x is not None]
    return max(v) if v else None


def _range(values: list[float]) -> list[float] | None:
    return [min(values), max(values)] if values else None


def _overshoot_max_pct(reports: list[dict]) -> float | None:
    """The largest peak over its command, per cent of the command (the issue's overshoot)."""
    v = [100.0 * (r["peak_lift_m"] / r["commanded_lift_m"] - 1.0) for r in reports if r["commanded_lift_m"] > 0.0]
    return max(v) if v else None


def _ripple_max(reports: list[dict]) -> float | None:
    """The largest hold ripple (peak to peak, from 2 ms after the latch to the close command), m."""
    v = [r["hold_ripple_m"] for r in reports if r.get("hold_ripple_m") is not None]
    return max(v) if v else None


def load_parts(parts_dir: Path) -> dict[str, dict]:
    """Every role's part file; an actuator killed before it wrote one is read back from its journal."""
    out = {}
    for p in sorted(Path(parts_dir).glob("*.json")):
        try:
            out[p.stem] = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            out[p.stem] = {"role": "unreadable", "error": str(err)}
    for p in sorted(Path(parts_dir).glob("*.events.jsonl")):
        stem = p.name.removesuffix(".events.jsonl")
        if stem not in out or out[stem].get("role") == "unreadable":
            out[stem] = _from_journal(p)
    return out


def _from_journal(path: Path) -> dict:
    part: dict = {"role": "unreadable", "reports": [], "refused_commands": [], "pending_at_end": [], "killed": True}
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by the kill
        if "part" in rec:
            part.update(rec["part"])
        elif "report" in rec:
            part["reports"].append(rec["report"])
        elif "refused" in rec:
            part["refused_commands"].append(rec["refused"])
    return part


def build_summary(parts: dict[str, dict], *, run_id: str, scenario: dict, valve_names: list[str], status: str) -> dict:
    engine = parts.get("engine", {})
    sched = parts.get("scheduler", {})
    valves, events, wall_actuators = [], {}, {}
    all_reports = []
    by_valve: dict[str, list[dict]] = {}
    for p in parts.values():
        if p.get("role") == "actuator":
            v = p["valve"]
            by_valve.setdefault(valve_name(v["cylinder"], v["kind"], v["index"]), []).append(p)
    for name in valve_names:
        incs = sorted(by_valve.get(name, []), key=lambda p: p.get("incarnation", 0))
        part = None
        if incs:  # one part per incarnation of the valve's process: their events, in order
            part = {
                "reports": sorted((r for p in incs for r in p.get("reports", [])), key=lambda r: r["cycle"]),
                "refused_commands": [c for p in incs for c in p.get("refused_commands", [])],
                "incarnations": [p.get("incarnation") for p in incs],
                "pending_at_end": len(incs[-1].get("pending_at_end", [])),
                "pending_cycles": list(incs[-1].get("pending_at_end", [])),
                "wall": {k: sum(p.get("wall", {}).get(k, 0) for p in incs)
                         for k in ("compute_s", "compute_cpu_s", "cpu_s", "main_cpu_s", "trial_runs", "overruns")},
            }
            phases: dict[str, float] = {}  # the main thread's CPU besides the physics, by phase (valve_actuator/node.py)
            for p in incs:
                for k, v in p.get("wall", {}).get("phase_cpu_s", {}).items():
                    phases[k] = phases.get(k, 0.0) + v
            if phases:
                part["wall"]["phase_cpu_s"] = phases
            lags = [p["wall"]["lag"] for p in incs if "lag" in p.get("wall", {})]
            if lags:
                part["wall"]["lag"] = max(lags, key=lambda g: g["worst_ms"])
        if part is None:
            valves.append({"valve": name, "events": 0, "missing": True})
            continue
        reps = part.get("reports", [])
        events[name] = reps
        all_reports.extend(reps)
        statuses: dict[str, int] = {}
        for r in reps:
            for s in r["status"]:
                statuses[s] = statuses.get(s, 0) + 1
        timed = [r for r in reps if "skipped" not in r["status"] and "gas_blocked" not in r["status"]]
        acct = _accounting(name, reps, part, sched, faulted={f.get("valve") for f in engine.get("faults", [])},
                           stopped=status == "interrupted")
        valves.append(
            {
                "valve": name,
                "events": len(reps),
                "status": statuses,
                "commanded_open_local_deg": _range([r["commanded_open_local_deg"] for r in reps]),
                "commanded_close_local_deg": _range([r["commanded_close_local_deg"] for r in reps]),
                "open_error_max_abs_deg": _abs_max([r["open_error_deg"] for r in timed]),
                "close_error_max_abs_deg": _abs_max([r["close_error_deg"] for r in timed]),
                "commanded_lift_m": _range([r["commanded_lift_m"] for r in reps]),
                "peak_lift_m": _range([r["peak_lift_m"] for r in timed]),
                "overshoot_max_pct": _overshoot_max_pct(timed),
                "hold_ripple_max_m": _ripple_max(timed),
                "seating_velocity_max_m_s": _abs_max([r["seating_velocity_m_s"] for r in timed]),
                "refused_commands": len(part.get("refused_commands", [])),
                "incarnations": part["incarnations"],
                **acct,
                **_energy(timed),
            }
        )
        wall_actuators[name] = part.get("wall", {})
    bands: dict[int, list[dict]] = {}
    for r in all_reports:
        bands.setdefault(int(r["engine_speed_rpm"] // SPEED_BAND_RPM), []).append(r)
    by_speed = []
    for b in sorted(bands):
        reps = bands[b]
        timed = [r for r in reps if "skipped" not in r["status"] and "gas_blocked" not in r["status"]]
        by_speed.append(
            {
                "engine_speed_rpm": [b * SPEED_BAND_RPM, (b + 1) * SPEED_BAND_RPM],
                "events": len(reps),
                "on_time": sum(1 for r in timed if "late_open" not in r["status"] and "late_close" not in r["status"]),
                "open_error_max_abs_deg": _abs_max([r["open_error_deg"] for r in timed]),
                "close_error_max_abs_deg": _abs_max([r["close_error_deg"] for r in timed]),
                "lift_short": sum(1 for r in timed if "lift_short" in r["status"]),
                "peak_lift_m": _range([r["peak_lift_m"] for r in timed]),
                "overshoot_max_pct": _overshoot_max_pct(timed),
                "hold_ripple_max_m": _ripple_max(timed),
                "electrical_energy_per_event_J": _mean([r.get("electrical_energy_J") for r in timed]),
                "electrical_energy_recovered_per_event_J": _mean([r.get("electrical_energy_recovered_J") for r in timed]),
            }
        )
    sim_s = engine.get("sim_time_s", 0.0)
    run_wall = engine.get("wall", {}).get("run_s")
    for v in valves:  # mean power over the run: every event's energy over the engine time
        for key in ENERGY_KEYS:
            total = v.get(f"{key}_total")
            v[POWER_OF[key]] = total / sim_s if total is not None and sim_s > 0.0 else None
    return {
        "run_id": run_id,
        "scenario": scenario.get("name"),
        "status": status,
        "mode": scenario.get("cosim", {}).get("mode"),
        "engine": _engine(scenario),
        "simulated_s": sim_s,
        "steps": engine.get("steps"),
        "valve_count": len(valve_names),
        "events_commanded": sched.get("committed"),
        "events_lost": sum(v.get("lost", 0) for v in valves),
        "events_not_committed": sum(v.get("not_committed", 0) for v in valves),  # of them: never commanded (a scheduler behind)
        "events_dropped_by_fault": sum(v.get("dropped_by_fault", 0) for v in valves),
        "valves": valves,
        "by_speed": by_speed,
        "power_W": {POWER_OF[key]: _sum([v.get(POWER_OF[key]) for v in valves]) for key in ENERGY_KEYS},  # the engine's valves together
        "events": events,
        "messages": {n: {"bad": p["messages"]["bad_total"], "refused": p["messages"]["refused_total"]}
                     for n, p in parts.items() if p.get("messages")},
        "gas": _gas(engine.get("gas", {}), sched.get("charge_control"), sched.get("charge_feedback", True)),
        "faults": engine.get("faults", []),
        "stale_rejoins_refused": engine.get("stale_rejoins_refused", 0),
        "strategies": sched.get("strategies", []),
        "relearning": relearning(sched.get("strategies", []), events),
        "rejected_strategies": len(sched.get("rejected_strategies", [])),
        "errors": [p.get("error") for p in parts.values() if p.get("error")],
        "wall": {
            "engine_run_s": run_wall,
            "real_time_factor": (sim_s / run_wall) if run_wall else None,
            "engine_step_median_s": engine.get("wall", {}).get("step_median_s"),
            # integrating the cylinders' gas, on the engine's worker thread beside its steps: wall (with waiting for a core) and CPU
            "engine_gas_s": engine.get("gas", {}).get("wall_s"),
            "engine_gas_cpu_s": engine.get("gas", {}).get("cpu_s"),
            "engine_cpu_s": engine.get("wall", {}).get("cpu_total_s"),  # the whole engine process, start-up included
            "overruns": {n: p.get("wall", {}).get("overruns", 0) for n, p in parts.items() if p.get("wall", {}).get("overruns")},
            "actuators": wall_actuators,
            **({"lag": _worst_lag({**wall_actuators, "scheduler": sched.get("wall", {})})}
               if any("lag" in w for w in (*wall_actuators.values(), sched.get("wall", {}))) else {}),
            **({"scheduler_lag": sched["wall"]["lag"]} if "lag" in sched.get("wall", {}) else {}),
            # real time: how late the engine's posted steps went out after their due time (a busy or starved engine)
            **({"engine_post_late": engine["wall"]["post_late"]} if "post_late" in engine.get("wall", {}) else {}),
        },
    }


RELEARN_OPEN_DEG = 0.5  # the aim a strategy's events are held to once the valve has learned them: 0.5 deg open ...
RELEARN_CLOSE_DEG = 1.0  # ... and 1.0 deg close (the open lead learns in one event, the close in a few)


def relearning(history: list[dict], events: dict[str, list[dict]]) -> list[dict]:
    """What each strategy (the initial one too) cost while the valves learned it: per valve, how many of its events
    under it were off RELEARN_OPEN_DEG / RELEARN_CLOSE_DEG, how many came before the first from which every one is
    within them (all of them if the last still misses), and the worst errors under it. A skipped or gas-blocked event has no crossings to
    learn from and is left out; an event with no crossing at all counts as off."""
    out = []
    for h in history:
        version, valves = h.get("version"), {}
        for name, reps in events.items():
            mine = sorted((r for r in reps if r.get("strategy_version") == version
                           and "skipped" not in r["status"] and "gas_blocked" not in r["status"]), key=lambda r: r["cycle"])
            if not mine:
                continue
            off = [r["open_error_deg"] is None or r["close_error_deg"] is None or abs(r["open_error_deg"]) > RELEARN_OPEN_DEG
                   or abs(r["close_error_deg"]) > RELEARN_CLOSE_DEG for r in mine]
            n = next((i for i in range(len(off)) if not any(off[i:])), len(off))
            valves[name] = {"events": len(mine), "events_off": sum(off), "events_before_on_angles": n, "on_angles_at_end": not off[-1],
                            "open_error_max_abs_deg": _abs_max([r["open_error_deg"] for r in mine]),
                            "close_error_max_abs_deg": _abs_max([r["close_error_deg"] for r in mine])}
        worst = max(valves, key=lambda v: (valves[v]["events_off"], valves[v]["events_before_on_angles"], v)) if valves else None
        out.append({"version": version, "name": h.get("name"), "action": h.get("action"), "t_s": h.get("t_s"),
                    "events": sum(x["events"] for x in valves.values()), "events_off": sum(x["events_off"] for x in valves.values()),
                    "events_before_on_angles_max": max((x["events_before_on_angles"] for x in valves.values()), default=None),
                    "worst_valve": worst, "valves": valves})
    return out


def relearn_lines(summary: dict) -> list[str]:
    """One line per strategy: how many of its events were off their angles while the valves learned it."""
    lines = []
    for r in summary.get("relearning") or []:
        what = f"strategy v{r['version']} '{r['name']}'" + (f" (from t = {r['t_s']:.2f} s)" if r["version"] != 1 else " (the initial)")
        if not r["valves"]:
            lines.append(f"{what}: no event ran under it")
            continue
        w = r["valves"][r["worst_valve"]]
        behind = [v for v, x in r["valves"].items() if not x["on_angles_at_end"]]
        line = f"{what}: {r['events_off']} of {r['events']} events off {RELEARN_OPEN_DEG:g} deg open / {RELEARN_CLOSE_DEG:g} deg close"
        if r["events_off"]:
            line += (f" (the most: {r['worst_valve']}, {w['events_off']} of {w['events']}, its worst close "
                     f"{_f(w['close_error_max_abs_deg'])} deg, the last off its event {w['events_before_on_angles']})")
        lines.append(line + (f"; still off at the end: {', '.join(behind)}" if behind else ""))
    return lines


def _engine(scenario: dict) -> dict:
    """What a tool needs to place the events on the crank: cylinder c's local angle is (crank - phase) mod 720."""
    from engine.firing import cylinder_phases_deg

    order = scenario.get("engine", {}).get("firing_order")
    if not order:
        return {}
    return {"cylinders": len(order), "firing_order": list(order),
            "cylinder_phase_deg": {str(c): p for c, p in cylinder_phases_deg(order).items()}}


GAS_FIGURES = ("volumetric_efficiency", "residual_fraction", "trapped_air_mg", "imep_gross_bar", "imep_net_bar", "pmep_bar",
               "peak_pressure_bar", "effective_compression_ratio")


DEMAND_BAND = 0.03  # the trapped-air demand's tolerance per cycle (docs/model.md section 21)


def _demand(settled: list[dict], loop: list[dict] | None, feedback: bool = True) -> dict | None:
    """How the settled cycles' trapped air followed a trapped-air demand, or None where there was none.

    A cycle whose command was planned at another load than its window's (a load step in the two or three
    cycles between them; the loop's history says which) misses by the step, which no controller that does
    not know the coming load can avoid: such cycles are counted apart and shown, not mixed into the rest."""
    rows = [c for c in settled if c.get("demand_error") is not None]
    if not rows:
        return None
    commanded = {(h["cylinder"], h["cycle"]): h for h in (loop or []) if "load_moved" in h}

    def moved(c: dict) -> bool:
        return commanded.get((c["cylinder"], c["cycle"]), {}).get("load_moved", False)

    def stats(rs: list[dict]) -> dict:
        es = [c["demand_error"] for c in rs]
        return {"cycles": len(es), "error_mean": _mean(es), "error_min": min(es, default=None), "error_max": max(es, default=None),
                "within_band": sum(1 for e in es if abs(e) <= DEMAND_BAND)}

    return {"band": DEMAND_BAND, "loop": loop is not None and feedback, **stats([c for c in rows if not moved(c)]),
            "load_moved": stats([c for c in rows if moved(c)]) if commanded else None}


def _gas(part: dict, loop: list[dict] | None = None, feedback: bool = True) -> dict:
    """The gas exchange (engine/gas_run.py): per cylinder and per speed band, the mean of the settled cycles;
    with a trapped-air demand, how the charge followed it (``loop``: the scheduler's loop history, if it ran)."""
    if "cycles" not in part:
        return {"run": False, "why": part.get("not_run", "no gas-exchange results")}
    cycles = part["cycles"]
    settled = [c for c in cycles if c["settled"]]

    def figures(rows: list[dict]) -> dict:
        return {"cycles": len(rows), **{name: _mean([r.get(name) for r in rows]) for name in GAS_FIGURES},
                "peak_pressure_max_bar": max((r["peak_pressure_bar"] for r in rows), default=None)}

    bands: dict[int, list[dict]] = {}
    for r in settled:
        bands.setdefault(int(r["engine_speed_rpm"] // SPEED_BAND_RPM), []).append(r)
    return {
        "run": True, "load_control": part.get("load_control"), "warmup_cycles": part.get("warmup_cycles"),
        "cycles": len(cycles), "settled_cycles": len(settled), "skipped_windows": len(part.get("skipped", [])),
        "by_cylinder": {str(c): figures([r for r in settled if r["cylinder"] == c]) for c in sorted({r["cylinder"] for r in cycles})},
        "by_speed": [{"engine_speed_rpm": [b * SPEED_BAND_RPM, (b + 1) * SPEED_BAND_RPM], **figures(bands[b])} for b in sorted(bands)],
        **({"demand": d} if (d := _demand(settled, loop, feedback)) is not None else {}),
    }


POWER_OF = {  # an event's energy -> the mean power it makes over the run
    "electrical_energy_J": "electrical_power_W", "electrical_energy_recovered_J": "electrical_power_recovered_W",
    "mechanical_work_J": "mechanical_power_W", "brake_energy_J": "brake_power_W",
}
ENERGY_KEYS = tuple(POWER_OF)


def _mean(values):
    vs = [v for v in values if v is not None]
    return sum(vs) / len(vs) if vs else None


def _sum(values):
    vs = [v for v in values if v is not None]
    return sum(vs) if vs else None


def _energy(timed: list[dict]) -> dict:
    """Per valve: each energy per event (mean) and over the run (total; the power follows from the engine time)."""
    out = {}
    for key in ENERGY_KEYS:
        vals = [r.get(key) for r in timed]
        out[f"{key.removesuffix('_J')}_per_event_J"] = _mean(vals)
        out[f"{key}_total"] = _sum(vals)
    return out


_REFUSED_CYCLE = re.compile(r"cycle (-?\d+):")  # how an actuator's refusal names its event (valve_actuator.core.add_events)


def _refused_cycle(refusal) -> int | None:
    """The cycle a refusal of a part file names (a line "cycle N: why"), or None."""
    m = _REFUSED_CYCLE.match(refusal) if isinstance(refusal, str) else None
    return int(m.group(1)) if m else None


def _accounting(name: str, reps: list[dict], part: dict, sched: dict, *, faulted: set[str], stopped: bool = False) -> dict:
    """Where every commanded event of a valve went: executed (late or not), skipped, refused, still
    pending when the run ended, cancelled or dropped by a fault; ``lost`` is what went wrong otherwise."""
    commanded = sched.get("sent", {}).get(name)
    skipped = sum(1 for r in reps if "skipped" in r["status"])
    blocked = sum(1 for r in reps if "gas_blocked" in r["status"])  # not opened against the gas force: not executed
    executed = len(reps) - skipped - blocked
    late = sum(1 for r in reps if "late_open" in r["status"] or "late_close" in r["status"])
    refusals = part.get("refused_commands", [])
    cancelled = sum(1 for c in refusals if "cancelled" in c)
    refused = len(refusals) - cancelled
    reported = {r["cycle"] for r in reps}  # an answer that came after the querier's timeout still counts as taken
    unanswered = [(c, u.get("why")) for u in sched.get("unacknowledged", []) if u.get("valve") == name for c in u.get("cycles", [])
                  if c not in reported]
    # a run stopped by its user: an actuator that turned a command away because it was stopping had not taken it, and
    # the event was not due (the scheduler commits ahead); on its way at the end, like one never answered (below)
    turned_away = sum(1 for _c, why in unanswered if why == STOPPING) if stopped else 0
    unacked = len(unanswered) - turned_away
    pending = part.get("pending_at_end", 0)
    # sent when the run stopped and never answered (the actuator had not taken it, or its answer was on its way): not
    # due yet, not lost (the scheduler commits a cycle or two ahead); an actuator that did take it holds it as pending
    held = set(part.get("pending_cycles", [])) | {c for c in map(_refused_cycle, refusals) if c is not None}
    in_flight = sum(1 for c in sched.get("in_flight_at_end", {}).get(name, []) if c not in reported and c not in held) + turned_away
    # events of cycles that passed before a scheduler behind the crank committed them (real time): due, never commanded
    not_committed = sched.get("not_committed", {}).get(name, 0)
    out = {"commanded": commanded, "executed": executed, "late": late, "skipped": skipped + blocked, "refused": refused,
           "cancelled_by_fault": cancelled, "unacknowledged": unacked, "pending_at_end": pending, "in_flight_at_end": in_flight, "not_committed": not_committed}
    if commanded is None:  # the scheduler's part is missing: nothing to account against
        out.update(lost=skipped + refused, dropped_by_fault=0)
        return out
    rest = max(0, commanded - executed - skipped - refused - cancelled - unacked - pending - in_flight)  # accepted, never run
    if name in faulted:  # a process that died took what it held with it; the cylinder was shut meanwhile
        out.update(lost=skipped + refused + not_committed, dropped_by_fault=unacked + rest)
    else:
        out.update(lost=skipped + refused + unacked + rest + not_committed, dropped_by_fault=0)
    return out


def _worst_lag(walls: dict) -> dict:
    """Real time: the slowest process's lag behind the crank (its worst and its median): a valve, or
    the scheduler (whose commands are that late)."""
    name, w = max(((n, w["lag"]) for n, w in walls.items() if "lag" in w), key=lambda nw: nw[1]["worst_ms"])
    return {"valve": name, **w}


def write_summary(path: Path, summary: dict) -> Path:
    Path(path).write_text(json.dumps(summary, indent=1))
    return Path(path)


def _f(v, scale=1.0, digits=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.{digits}f}"


def _rng(r, scale=1.0, digits=1) -> str:
    if not r:
        return "-"
    a, b = _f(r[0], scale, digits), _f(r[1], scale, digits)
    return a if a == b else f"{a}-{b}"


def valve_table(summary: dict) -> Table:
    t = Table(title=f"{summary['scenario']}: {summary['simulated_s']:.3f} s of engine time, {summary['valve_count']} valves ({summary['status']})")
    for col, just in (
        ("valve", "left"), ("executed / due", "right"), ("late", "right"), ("lost", "right"), ("open cmd (deg)", "right"), ("open err max", "right"),
        ("close cmd (deg)", "right"), ("close err max", "right"), ("lift cmd (mm)", "right"), ("peak lift (mm)", "right"),
        ("seat v max (m/s)", "right"), ("status", "left"),
    ):
        t.add_column(col, justify=just)
    for v in summary["valves"]:
        if v.get("missing"):
            t.add_row(v["valve"], "[red]0[/red]", "-", "-", *["-"] * 7, "no part file")
            continue
        status = ", ".join(f"{k} {n}" for k, n in sorted(v["status"].items())) or "-"
        lost = v.get("lost", 0)
        cmd = v.get("commanded")
        due = None if cmd is None else (cmd - v.get("pending_at_end", 0) - v.get("in_flight_at_end", 0)
                                        + v.get("not_committed", 0))  # never commanded, but due
        done = f"{v.get('executed', v['events'])} / {'-' if due is None else due}"
        t.add_row(
            v["valve"], f"[red]{done}[/red]" if lost else done, str(v.get("late", 0)), f"[red]{lost}[/red]" if lost else "0",
            _rng(v["commanded_open_local_deg"]), _f(v["open_error_max_abs_deg"]),
            _rng(v["commanded_close_local_deg"]), _f(v["close_error_max_abs_deg"]), _rng(v["commanded_lift_m"], 1e3),
            _rng(v["peak_lift_m"], 1e3, 2), _f(v["seating_velocity_max_m_s"], 1, 3), status,
        )
    return t


def energy_line(summary: dict) -> str | None:
    """The valves' drive power over the run (valve_actuator/model/energy.py), per engine and per valve."""
    p = summary.get("power_W") or {}
    w, r = p.get("electrical_power_W"), p.get("electrical_power_recovered_W")
    if w is None:
        return None
    n = summary["valve_count"]
    return (f"drive power: {w / 1e3:.2f} kW for {n} valves without charge recovery, {r / 1e3:.2f} kW with "
            f"({w / n:.0f} / {r / n:.0f} W per valve); net work on the mechanisms {p['mechanical_power_W'] / 1e3:.2f} kW, "
            f"of it {p['brake_power_W'] / 1e3:.2f} kW into the brakes")


def lag_line(summary: dict) -> str | None:
    """Real time: the slowest valve's lag behind the crank, as a user would measure it."""
    lag = summary["wall"].get("lag")
    if not lag:
        return None
    sched = summary["wall"].get("scheduler_lag")
    tail = f"; the scheduler's worst {sched['worst_ms']:.1f} ms" if sched and lag.get("valve") != "scheduler" else ""
    return (f"lag behind the crank: worst {lag['worst_ms']:.1f} ms ({lag['worst_deg']:.1f} crank deg, {lag['valve']} at "
            f"t = {lag['worst_at_t_s']:.2f} s), its median {lag['median_ms']:.1f} ms" + tail)


def _joules(w, r) -> str:
    """Drive energy per event: without / with charge recovery."""
    return "-" if w is None else f"{w:.0f} / {r:.0f}"


def gas_table(summary: dict) -> Table | None:
    """The gas exchange per engine speed (the settled cycles' means), or None where it did not run."""
    g = summary.get("gas") or {}
    if not g.get("run") or not g.get("by_speed"):
        return None
    t = Table(title=f"gas exchange by engine speed (mean of settled cycles, every cylinder; load by {g['load_control']})")
    for col in ("rpm", "cycles", "vol. eff.", "residual", "air (mg)", "IMEP gross (bar)", "IMEP net (bar)", "PMEP (bar)", "p max (bar)", "eff. CR"):
        t.add_column(col, justify="right")
    for b in g["by_speed"]:
        lo, hi = b["engine_speed_rpm"]
        t.add_row(f"{lo:.0f}-{hi:.0f}", str(b["cycles"]), _f(b["volumetric_efficiency"], 1, 3), _f(b["residual_fraction"], 1, 3),
                  _f(b["trapped_air_mg"], 1, 1), _f(b["imep_gross_bar"], 1, 2), _f(b["imep_net_bar"], 1, 2), _f(b["pmep_bar"], 1, 3),
                  _f(b["peak_pressure_max_bar"], 1, 1), _f(b["effective_compression_ratio"], 1, 2))
    return t


def demand_line(summary: dict) -> str | None:
    """How the trapped air followed a trapped-air demand (settled cycles), or None where there was none."""
    d = (summary.get("gas") or {}).get("demand")
    if not d:
        return None
    pct = lambda x: "-" if x is None else f"{100.0 * x:+.1f} %"  # noqa: E731
    line = (f"trapped air against the demand ({'loop on the intake closing' if d['loop'] else 'maps alone'}): {d['cycles']} settled cycles, "
            f"mean {pct(d['error_mean'])}, each {pct(d['error_min'])} .. {pct(d['error_max'])}, "
            f"{d['within_band']} within {100.0 * d['band']:.0f} %")
    if (m := d.get("load_moved")) and m["cycles"]:
        line += (f"; {m['cycles']} more were commanded before a load step reached their window: "
                 f"{pct(m['error_min'])} .. {pct(m['error_max'])}")
    return line


def speed_table(summary: dict) -> Table:
    t = Table(title="timing error by engine speed (valve passing 1 mm; aim: within 1 deg)")
    for col in ("rpm", "events", "on time", "open err max (deg)", "close err max (deg)", "lift short", "peak lift (mm)",
                "over-shoot max (%)", "hold ripple max (mm)", "drive J/event"):
        t.add_column(col, justify="right")
    for b in summary["by_speed"]:
        lo, hi = b["engine_speed_rpm"]
        t.add_row(
            f"{lo:.0f}-{hi:.0f}", str(b["events"]), str(b["on_time"]), _f(b["open_error_max_abs_deg"]),
            _f(b["close_error_max_abs_deg"]), str(b["lift_short"]), _rng(b["peak_lift_m"], 1e3, 2),
            _f(b.get("overshoot_max_pct"), 1, 1), _f(b.get("hold_ripple_max_m"), 1e3, 2),
            _joules(b.get("electrical_energy_per_event_J"), b.get("electrical_energy_recovered_per_event_J")),
        )
    return t
