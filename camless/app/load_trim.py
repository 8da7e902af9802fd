"""The eivc preset's intake closing corrected by what the simulated valves trap (docs/model.md section 21).

``camless.app.load_timing calibrate`` finds, with the gas model, the intake closing that traps the
demand with cosine-ramp lifts at the PZT valve's rates (A38). The simulated valve is not that ramp
(it overshoots its held lift and closes down a braked staircase): in a run the maps alone trap up
to 18 % less than the demand at 3000 rpm. The closed loop on the intake closing
(``scheduler.charge_control``) takes that out, but its answers come 2-3 cycles late, so on a speed
ramp, where the maps' error moves with the speed, it trails (section 21: 2.4-4.3 % short on the mean).

This takes the loop's converged trim at every node of the preset's close_deg map and writes it into
the map: each node is run as a real lockstep run in process (one cylinder at the node's constant
speed and load, the eivc preset, an open intake, the trapped-air demand, the loop on: the same code
as ``camless run``), the trims of its last settled cycles are averaged, and the node's closing moves
by that mean, kept above the engine-sense shortest event (the calibration's floor) and with the lift
refitted to the window (``load_timing.fitted_lift_m``). In a run the loop then has only what the map
cannot know: the valve's scatter from cycle to cycle, and the interpolation between nodes.

    PYTHONPATH=. .venv/bin/python -m camless.app.load_trim [--write] [--rpm 1000 3000] [--load 0.6]

It reads and (with ``--write``) rewrites ``scenarios/strategies/eivc.toml``; run it after
``load_timing calibrate --write``, which writes the uncorrected map. A few minutes on 2 cores.

``--control closed_loop`` does the same for the closed-loop actuator (docs/model.md section 22) and
writes the preset ``eivc-closed-loop``: its valve traps more than the open loop's on the same closing
(its metered close keeps the valve open until near its crossing), so its nodes are trimmed from the
open loop's corrected eivc map, in ``--passes`` rounds (each round's trims bounded by the loop's 30
deg), with the preset's own exhaust (scenarios/closed-loop.toml's when it was written: the shipped closing 4 deg
earlier), which passes the closed loop's clash check.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from camless.app import load_timing as lt
from scheduler.timing_map import Map2D

TRIMS_FILE = Path(__file__).resolve().parent / "data" / "eivc_valve_trims.toml"  # what --write moved, node by node
CL_FILE = lt.STRATEGIES_DIR / "eivc-closed-loop.toml"  # the preset for the closed-loop actuator
CL_TRIMS_FILE = Path(__file__).resolve().parent / "data" / "eivc_closed_loop_valve_trims.toml"
SCHED_FILE = lt.STRATEGIES_DIR / "eivc-scheduled-closed-loop.toml"  # ... for the closed loop with its opening schedule ([actuator] opening)
SCHED_TRIMS_FILE = Path(__file__).resolve().parent / "data" / "eivc_scheduled_valve_trims.toml"
# The scheduled preset's speed nodes: the stepped lift changes row between two nodes (at load 0.8, 8 -> 7.5 -> 5 mm
# between 1500 and 2000 rpm), and a closing interpolated between nodes trimmed for other rows missed the demand
# there (+3.6 % at 1730-1860 rpm on 7 nodes, docs/model.md section 21); nodes every 250 rpm up to 3000 halve that.
SCHED_RPM_NODES = (1000.0, 1250.0, 1500.0, 1750.0, 2000.0, 2250.0, 2500.0, 2750.0, 3000.0, 4000.0, 6000.0)
CL_EXHAUST_FROM = CL_FILE  # its own [exhaust] (closing early enough for the closed loop's clash check), kept by a re-trim

WARMUP_CYCLES = 3  # the engine's default warm-up (A33): these cycles carry no charge for the loop
RUN_CYCLES = 27  # after the warm-up: at gain 0.6 and answers 2-3 cycles late the trim settles in about 10-15
AVERAGE_CYCLES = 9  # the trims of the last cycles, averaged: the valve's scatter (+-2.5 %) moves each one
CLOSE_DECIMALS = 2  # deg, as the calibration writes them


@dataclass
class NodeTrim:
    """One node of the map: the trim the loop settled on there, and what the cycles trapped with it."""

    engine_speed_rpm: float
    load: float
    close_deg: float  # the map's closing before the correction
    trim_deg: float  # mean of the loop's trims over the last AVERAGE_CYCLES cycles
    trim_spread_deg: float  # max - min of those trims
    first_error: float  # (trapped - demand) / demand of the first settled cycle: the maps alone
    last_errors_mean: float  # the same, mean of the last AVERAGE_CYCLES settled cycles (the loop on)
    cycles: int  # settled cycles seen


def node_scenario(strategy: dict, rpm: float, load: float, control: str = "open_loop", opening: str = "plain") -> dict:
    """A one-cylinder lockstep scenario at one operating point with the given whole strategy document."""
    duration_s = (WARMUP_CYCLES + RUN_CYCLES) * 120.0 / rpm  # one four-stroke cycle is 2 turns
    return {
        "name": "load-trim", "duration_s": round(duration_s, 6), "strategy": strategy,
        "engine": {"cylinders": 1, "speed": {"t_s": [0.0], "engine_speed_rpm": [rpm]}, "load": {"t_s": [0.0], "load": [load]}},
        "gas": {"load_control": "valves", "demand": {"enabled": True, "feedback": True}},
        **({"actuator": {"control": control, **({"opening": opening} if opening != "plain" else {})}} if control != "open_loop" else {}),
    }


def run_node(strategy: dict, rpm: float, load: float, close_deg: float, control: str = "open_loop", opening: str = "plain") -> NodeTrim:
    """Run one node to its settled trim (a real lockstep run, every role in this process)."""
    engine, sched = lt.run_parts(node_scenario(strategy, rpm, load, control, opening), f"{rpm:g} rpm, load {load:g}")
    cycles = [c for c in engine["gas"]["cycles"] if c["settled"]]
    history = sched["charge_control"]
    if len(history) < AVERAGE_CYCLES or len(cycles) < AVERAGE_CYCLES:
        raise RuntimeError(f"{rpm:g} rpm, load {load:g}: {len(history)} loop updates, {len(cycles)} settled cycles")
    trims = [h["trim_deg"] for h in history[-AVERAGE_CYCLES:]]
    errors = [c["demand_error"] for c in cycles]
    return NodeTrim(rpm, load, close_deg, sum(trims) / len(trims), max(trims) - min(trims), errors[0],
                    sum(errors[-AVERAGE_CYCLES:]) / AVERAGE_CYCLES, len(cycles))


def _run_node(args: tuple) -> NodeTrim:
    return run_node(*args)


def corrected_maps(close: Map2D, trims: dict[tuple[float, float], float], control: str = "open_loop") -> tuple[Map2D, Map2D]:
    """close_deg with each node moved by its trim (not below the shortest event allowed), and the lift refitted to it
    (for the actuator of this controller: the closed loop holds less than the open loop in the shortest windows)."""
    preset = lt.preset_maps()
    rows, lifts = [], []
    for j, load in enumerate(close.load):
        row, lift_row = [], []
        for i, rpm in enumerate(close.rpm):
            io, _, il = preset.intake.at(rpm, load)
            ivc = close.values[j][i] + trims.get((rpm, load), 0.0)
            ivc = max(ivc, lt.earliest_closing_deg(io, il, rpm, control))
            ivc = math.ceil(ivc * 10**CLOSE_DECIMALS) / 10**CLOSE_DECIMALS  # rounded up: never below the floor
            row.append(ivc)
            lift_row.append(lt.fitted_lift_m(il, io, ivc, rpm, control))
        rows.append(row)
        lifts.append(lift_row)
    grid = {"rpm": list(close.rpm), "load": list(close.load)}
    new_close, new_lift = Map2D(**grid, values=rows), Map2D(**grid, values=lifts)
    if control == "closed_loop":
        new_lift = _fit_between_nodes(new_close, new_lift)
    return new_close, new_lift


LIFT_STEP_M = 1e-4  # the lift map's resolution (the preset file keeps 0.1 mm)


def _fit_between_nodes(close: Map2D, lift: Map2D) -> Map2D:
    """The closed loop's lift map lowered where the strategy validation finds it too high between two speed nodes.

    The validation checks the nodes and the speeds halfway between them (``scheduler.strategy``), with the maps
    interpolated there. The open loop's holdable lift is linear in the window, and LIFT_MARGIN at the nodes covers the
    interpolation; the closed loop's is not (its close lead is not proportional to the lift, and after a short hold at
    2.5-3.5 mm it is longer than at 4.5 mm: docs/model.md section 22.6), so there the node on the higher side is
    lowered a step at a time until every point the validation checks fits."""
    from scheduler import strategy as st
    from scheduler.strategy import Strategy
    from valve_actuator import capability as cap

    values = [list(r) for r in lift.values]
    floor = cap.MIN_LIFT_M + LIFT_STEP_M  # not below the actuator's least lift (one step above it, as the calibration)
    for _ in range(10 * len(lift.rpm) * len(lift.load)):  # each pass lowers one node by one step: bounded
        m = Map2D(rpm=list(lift.rpm), load=list(lift.load), values=values)
        maps = Strategy.model_validate(closed_loop_doc(close, m)).maps()
        rpms, loads = st._axes(maps, None)
        pts = st._Points(maps, rpms, loads)
        o, c, got = pts.timing["intake"]
        bad = got > cap.holdable_lift_m(cap.window_s(o, c, pts.rpm), **cap.close_rates("closed_loop"))
        if not bad.any():
            break
        k = int(bad.argmax())
        rpm, load = float(pts.rpm[k]), float(pts.load[k])
        i1 = min(max(int(np.searchsorted(lift.rpm, rpm)), 1), len(lift.rpm) - 1)
        j1 = min(max(int(np.searchsorted(lift.load, load)), 1), len(lift.load) - 1) if len(lift.load) > 1 else 0
        nodes = [(j, i) for j in {j1 - 1 if len(lift.load) > 1 else 0, j1} for i in (i1 - 1, i1)]
        j, i = max(nodes, key=lambda n: values[n[0]][n[1]])  # the highest of the nodes around the point
        if values[j][i] - LIFT_STEP_M < floor - 1e-12:
            break  # nothing left to lower: the validation will say where
        values[j][i] = round(values[j][i] - LIFT_STEP_M, 4)
    return Map2D(rpm=list(lift.rpm), load=list(lift.load), values=values)


def _say_node(t: NodeTrim, say) -> None:
    say(f"  {t.engine_speed_rpm:6.0f} rpm load {t.load:.1f}: IVC {t.close_deg:7.2f} deg, trim {t.trim_deg:+6.2f} "
        f"(spread {t.trim_spread_deg:4.2f}) deg; maps alone {t.first_error:+7.2%}, loop settled {t.last_errors_mean:+6.2%}")


def _todo(doc: dict, close: Map2D, rpms, loads, control: str, opening: str = "plain") -> list[tuple]:
    return [(doc, rpm, load, close.values[j][i], control, opening) for j, load in enumerate(close.load) for i, rpm in enumerate(close.rpm)
            if (rpms is None or rpm in rpms) and (loads is None or load in loads)]


def trim_nodes(rpms: list[float] | None = None, loads: list[float] | None = None, workers: int | None = None,
               say=print) -> tuple[Map2D, list[NodeTrim]]:
    """Run every node of the preset's close_deg map (or those given) and return the map and the node trims."""
    text = lt.EIVC_FILE.read_text()
    if lt.VALVE_TRIM_NOTE in text:  # trims are taken against the gas model's calibration, not on top of older ones
        raise SystemExit(f"{lt.EIVC_FILE.name} is corrected already: run `python -m camless.app.load_timing calibrate "
                         "--write` first, which writes the gas model's map")
    doc = tomllib.loads(text)
    close = lt.eivc_maps().intake.close_deg
    out = lt.map_spawned(_run_node, _todo(doc, close, rpms, loads, "open_loop"), workers or min(2, os.cpu_count() or 1))
    for t in out:
        _say_node(t, say)
    return close, out


def closed_loop_exhaust() -> dict:
    """The exhaust the closed-loop eivc presets were trimmed with, their own: scenarios/closed-loop.toml's strategy when
    they were written (the shipped exhaust closing 4 deg earlier, 10 mm to 4000 rpm). That scenario now runs the
    ``closed-loop`` preset (``camless.app.control_maps``), whose exhaust closes 0-1 deg earlier; a re-trim keeps the
    presets' own exhaust, since their trims were measured with it."""
    return tomllib.loads(CL_EXHAUST_FROM.read_text())["exhaust"]


def closed_loop_doc(close: Map2D, lift: Map2D, opening: str = "plain") -> dict:
    """The eivc-closed-loop (or eivc-scheduled) strategy document with these intake maps."""
    return tomllib.loads(closed_loop_text(close, lift, opening))


def regrid(m: Map2D, rpm_nodes: list[float]) -> Map2D:
    """The map on these speed nodes (its loads kept), each value interpolated as the scheduler reads the map."""
    return Map2D(rpm=list(rpm_nodes), load=list(m.load), values=[[m.at(r, load) for r in rpm_nodes] for load in m.load])


def trim_nodes_closed_loop(passes: int = 5, rpms: list[float] | None = None, loads: list[float] | None = None,
                           workers: int | None = None, say=print, opening: str = "plain",
                           rpm_nodes: list[float] | None = None) -> tuple[Map2D, Map2D, list[NodeTrim]]:
    """The open loop's corrected eivc map trimmed for the closed-loop actuator in ``passes`` rounds: the base map,
    the trimmed one and each node's trim (the rounds' sum; spread and errors those of the last round). ``rpm_nodes``:
    trim on these speed nodes instead of the open loop's map's (its values interpolated onto them first)."""
    base = lt.eivc_maps().intake
    close, lift = base.close_deg, base.lift_m
    if rpm_nodes is not None:
        close, lift = regrid(close, rpm_nodes), regrid(lift, rpm_nodes)
        base = base.model_copy(update={"close_deg": close, "lift_m": lift})
    close, lift = corrected_maps(close, {}, "closed_loop")  # the lifts the closed loop holds, from the first round on
    total: dict[tuple[float, float], float] = {}
    last: dict[tuple[float, float], NodeTrim] = {}
    first: dict[tuple[float, float], float] = {}
    # per node, each round's closing (as the trim so far) and what the maps alone trapped with it
    measured: dict[tuple[float, float], list[tuple[float, float]]] = {}
    done: set[tuple[float, float]] = set()  # nodes no further round can move (below)
    for k in range(passes):
        todo = [a for a in _todo(closed_loop_doc(close, lift, opening), close, rpms, loads, "closed_loop", opening)
                if (a[1], a[2]) not in done]
        if not todo:
            break
        say(f"round {k + 1} of {passes}: {len(todo)} nodes")
        for t in lt.map_spawned(_run_node, todo, workers or min(2, os.cpu_count() or 1)):
            _say_node(t, say)
            key = (t.engine_speed_rpm, t.load)
            first.setdefault(key, t.first_error)
            measured.setdefault(key, []).append((total.get(key, 0.0), t.first_error))
            last[key] = t
            if not abs(t.last_errors_mean) < abs(t.first_error):
                # the loop made it no better: the demand lies beyond what any closing traps there (at full load a later
                # closing pushes charge back, so the loop runs to its bound the wrong way): the node keeps its closing
                done.add(key)
                say("    kept: the loop's trim did not bring it nearer the demand")
                continue
            total[key] = total.get(key, 0.0) + t.trim_deg
        close, lift = corrected_maps(base.close_deg, total, "closed_loop")
        for key, trim in total.items():  # held at the engine-sense floor and still asked to close earlier: out of reach
            i, j = close.rpm.index(key[0]), close.load.index(key[1])
            io, _, il = lt.preset_maps().intake.at(*key)
            if trim < 0.0 and close.values[j][i] < lt.earliest_closing_deg(io, il, key[0], "closed_loop") + 0.01 and last[key].last_errors_mean > 0.0:
                done.add(key)
    # each node keeps the closing whose maps-alone error was the least of its rounds: where the trapped air is not a
    # smooth function of the closing (the closed loop's close reached on another branch of crossing(command), a few
    # degrees apart: docs/model.md 22.6) the rounds' trims swing across the demand instead of converging, and the last
    # round's trim, never measured with the maps alone, can be the worse side
    for key, rounds in measured.items():
        if key not in done:
            total[key] = min(rounds, key=lambda r: abs(r[1]))[0]
    close, lift = corrected_maps(base.close_deg, total, "closed_loop")
    nodes = [NodeTrim(t.engine_speed_rpm, t.load, base.close_deg.at(t.engine_speed_rpm, t.load), total.get(key, 0.0), t.trim_spread_deg,
                      first[key], t.last_errors_mean, t.cycles) for key, t in last.items()]
    return base.close_deg, close, nodes


CL_HEADER = """\
# Early intake valve closing (EIVC) for the closed-loop actuator ([actuator] control = "closed_loop",
# docs/model.md sections 21-23). The intake closing is the open loop's eivc preset (scenarios/strategies/
# eivc.toml, the gas model's calibration corrected by the open-loop valve) moved, node by node, by the
# settled trims of the loop on the intake closing in runs with the closed-loop actuator: its metered close
# keeps the valve open until near its crossing, so on the same closing it traps more (up to some 30 %).
# The lift is refitted to each window by the calibration's rule; the exhaust is the preset's own (scenarios/closed-loop.toml's
# when it was written: the shipped closing 4 deg earlier), which closes early enough for the closed loop's clash check. Written by:
#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --control closed_loop --passes 5 --write
"""


SCHED_HEADER = """\
# Early intake valve closing (EIVC) for the closed-loop actuator with its opening schedule ([actuator] control =
# "closed_loop", opening = "scheduled", docs/model.md sections 21 and 22.4). The scheduler steps each lift down to the
# largest row of the schedule (2.5, 4, 5, 7.5, 8, 10 mm) that fits the window, where the opening meets overshoot <= 3 %
# and ripple <= 0.2 mm, so the intake closing here is the open loop's eivc map moved, node by node, by the settled trims
# of the loop on the intake closing in runs of that actuator, on speed nodes every 250 rpm up to 3000 (the row changes
# between nodes: load_trim.SCHED_RPM_NODES); the lift map is eivc-closed-loop's on those nodes (the scheduler steps it);
# the exhaust is eivc-closed-loop's (the shipped closing 4 deg earlier). Written by:
#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --control closed_loop --opening scheduled --passes 5 --write
"""


def closed_loop_text(close: Map2D, lift: Map2D, opening: str = "plain") -> str:
    ex = closed_loop_exhaust()
    ex_lines = "".join(f"{k} = {lt._toml_map(Map2D.model_validate(v), 4 if k == 'lift_m' else 2)}\n" for k, v in ex.items())
    if opening == "scheduled":
        head = SCHED_HEADER + ('name = "eivc-scheduled-closed-loop"\ndescription = "early intake valve closing at part load, for the closed-loop '
                               'actuator with its opening schedule"\n\n')
    else:
        head = CL_HEADER + 'name = "eivc-closed-loop"\ndescription = "early intake valve closing at part load, for the closed-loop actuator"\n\n'
    return (head + f"[intake]\nopen_deg = {lt.PRESET_OPEN_DEG:.1f}\nclose_deg = {lt._toml_map(close)}\nlift_m = {lt._toml_map(lift, 4)}\n\n"
            f"[exhaust]\n{ex_lines}")


def trims_text(nodes: list[NodeTrim], control: str = "open_loop", opening: str = "plain") -> str:
    """The record of a correction: per node the base map's closing, the trim added and what the runs trapped."""
    if control == "open_loop":
        out = ["# The eivc preset's intake closing as the gas model calibrated it (load_timing calibrate) and the settled",
               "# trim of the closed loop on the intake closing that camless.app.load_trim added to it, node by node",
               "# (docs/model.md section 21). errors: (trapped - demand) / demand of the first settled cycle (the map",
               "# alone) and the mean of the last cycles with the loop on. Written by:",
               "#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --write", ""]
    elif opening == "scheduled":
        out = ["# The eivc-scheduled-closed-loop preset's intake closing: the open loop's eivc preset's (close_deg) and the settled",
               "# trims of the loop on the intake closing with the closed-loop actuator and its opening schedule, summed over",
               "# the rounds up to the one whose map alone came nearest the demand, that camless.app.load_trim added to it, node",
               "# by node (docs/model.md sections 21, 22.6). first_error: the open loop's map alone in the first round; last_errors_mean and trim_spread_deg: the last round, the loop on.",
               "# Written by:",
               "#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --control closed_loop --opening scheduled --passes 5 --write", ""]
    else:
        out = ["# The eivc-closed-loop preset's intake closing: the open loop's eivc preset's (close_deg) and the settled",
               "# trims of the loop on the intake closing with the closed-loop actuator, summed over the rounds up to the one",
               "# whose map alone came nearest the demand, that camless.app.load_trim added to it, node by node (docs/model.md",
               "# sections 21, 22.6). first_error: the open loop's",
               "# map alone in the first round; last_errors_mean and trim_spread_deg: the last round, the loop on. Written by:",
               "#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --control closed_loop --passes 5 --write", ""]
    for t in nodes:
        out += ["[[node]]"] + [f"{k} = {v!r}" for k, v in asdict(t).items()] + [""]
    return "\n".join(out)


def load_trims(path: Path = TRIMS_FILE) -> list[NodeTrim]:
    """The record ``--write`` left (empty when the preset was never corrected)."""
    if not path.exists():
        return []
    return [NodeTrim(**n) for n in tomllib.loads(path.read_text()).get("node", [])]


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m camless.app.load_trim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help=f"write the corrected map into {lt.EIVC_FILE.name} (else print only)")
    ap.add_argument("--rpm", type=float, nargs="+", help="only these speed nodes")
    ap.add_argument("--load", type=float, nargs="+", help="only these load nodes")
    ap.add_argument("--workers", type=int, help="processes (default: up to 2)")
    ap.add_argument("--json", type=Path, help="also write the node trims here")
    ap.add_argument("--control", choices=("open_loop", "closed_loop"), default="open_loop",
                    help=f"the actuator's controller; closed_loop trims the open loop's map into {CL_FILE.name}")
    ap.add_argument("--passes", type=int, default=5, help="closed_loop: rounds of trims (each bounded by the loop's 30 deg)")
    ap.add_argument("--opening", choices=("plain", "scheduled"), default="plain",
                    help=f"closed_loop: the actuator's opening; scheduled writes {SCHED_FILE.name}")
    ap.add_argument("--rpm-nodes", type=float, nargs="+",
                    help="closed_loop: trim on these speed nodes (the open loop's map interpolated onto them first; "
                    "default: the open loop's map's, with --opening scheduled SCHED_RPM_NODES)")
    args = ap.parse_args(argv)
    if args.rpm_nodes is not None and (args.control != "closed_loop" or any(b <= a for a, b in zip(args.rpm_nodes, args.rpm_nodes[1:]))):
        ap.error("--rpm-nodes needs --control closed_loop and strictly increasing speeds")
    if args.control == "closed_loop":
        if args.passes < 1:
            ap.error("--passes must be at least 1")
        nodes_rpm = args.rpm_nodes or (list(SCHED_RPM_NODES) if args.opening == "scheduled" else None)
        base, close, nodes = trim_nodes_closed_loop(args.passes, args.rpm, args.load, args.workers, opening=args.opening,
                                                    rpm_nodes=nodes_rpm)
        if args.json:
            args.json.write_text(json.dumps([asdict(t) for t in nodes], indent=1))
        if args.write:
            new_close, new_lift = corrected_maps(base, {(t.engine_speed_rpm, t.load): t.trim_deg for t in nodes}, "closed_loop")
            preset, record = (SCHED_FILE, SCHED_TRIMS_FILE) if args.opening == "scheduled" else (CL_FILE, CL_TRIMS_FILE)
            preset.write_text(closed_loop_text(new_close, new_lift, args.opening))
            record.write_text(trims_text(nodes, "closed_loop", args.opening))
            print(f"wrote {preset} ({len(nodes)} nodes moved) and {record}")
        return 0
    close, nodes = trim_nodes(args.rpm, args.load, args.workers)
    if args.json:
        args.json.write_text(json.dumps([asdict(t) for t in nodes], indent=1))
    if args.write:
        trims = {(t.engine_speed_rpm, t.load): t.trim_deg for t in nodes}
        new_close, new_lift = corrected_maps(close, trims)
        lt.EIVC_FILE.write_text(lt.eivc_text(new_close, new_lift, valve_trimmed=True))
        TRIMS_FILE.parent.mkdir(exist_ok=True)
        TRIMS_FILE.write_text(trims_text(nodes))
        print(f"wrote {lt.EIVC_FILE} ({len(trims)} nodes moved by the loop's settled trims) and {TRIMS_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())


__all__ = ["CL_FILE", "CL_TRIMS_FILE", "SCHED_FILE", "SCHED_TRIMS_FILE", "NodeTrim", "TRIMS_FILE", "closed_loop_doc", "closed_loop_text", "corrected_maps", "load_trims",
           "node_scenario", "run_node", "trim_nodes", "trim_nodes_closed_loop", "trims_text"]
