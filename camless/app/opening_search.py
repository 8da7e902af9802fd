"""The search of an OPENING_SCHEDULE row over the states the engine's events leave the train in (an application
tool beside control_maps and load_trim: its cases come from the strategy presets).

    PYTHONPATH=. .venv/bin/python -m camless.app.opening_search --lift-mm 8 --preset closed-loop
    PYTHONPATH=. .venv/bin/python -m camless.app.opening_search --lift-mm 5 --preset eivc-scheduled-closed-loop --check

``closed_loop.tune_opening`` measures each setting on one event from rest. No event in an engine starts there: each
starts where the last one left the slider, the pawls and the wheel, and that moves where the drive's strokes fall
against the row's reduced last stroke and approach brake (docs/model.md 22.4, "what the start states do to the rows").
Here a setting is judged on ``ActuatorCore`` runs the way the scheduler feeds them: for a strategy preset's maps, at
each speed, a few events of another point whose stepped lift (``capability.scheduled_lift_m``) is another row, then
this row's events (the first after the change included), at a constant speed and on speed ramps between speed
nodes; every event must peak within ``OVERSHOOT_MAX_PCT`` of its command, ring at most ``RIPPLE_MAX_M`` in its hold
and not be cut short. The settings that pass are then checked from rest and for other sensor seeds
(``closed_loop.meets_opening``) and ranked by their worst figures, then by the latch from rest.
"""

from __future__ import annotations

import argparse
import itertools
import math
from dataclasses import asdict, dataclass

from camless.runtime.messages import ValveEventCommand

from valve_actuator import capability as cap
from valve_actuator.control.closed_loop import ClosedLoop, OpeningSetting
from valve_actuator.paper.closed_loop import (OPENING_SCHEDULE, OVERSHOOT_MAX_PCT, RIPPLE_MAX_M, TUNE_SEEDS, event_figures,
                                             meets_opening, run_event)

STEP_S = 0.02  # the scenarios' communication step
SPEEDS_RPM = (1000.0, 1500.0, 1750.0, 2000.0, 2500.0, 3000.0, 3500.0)
LOADS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
RAMP_S = 0.5  # a ramp between two neighbouring speeds, with the other point's events before it and this row's on it
CLOSE_DRIFT_DEG = 0.3  # per cycle on a ramp: the charge loop and the maps move the closing as the speed moves


@dataclass(frozen=True)
class Case:
    """A run of one core: ``n_prior`` events of ``prior`` (open deg, close deg, lift m), then ``n`` of ``this``,
    the speed going linearly from ``rpm0`` to ``rpm1`` over ``ramp_s`` (constant where they are equal)."""

    rpm0: float
    rpm1: float
    prior: tuple[float, float, float]
    this: tuple[float, float, float]
    n_prior: int = 4
    n: int = 6
    ramp_s: float = RAMP_S
    drift_deg: float = 0.0


def run_case(schedule: tuple[OpeningSetting, ...], case: Case, voltage_V: float = 1000.0, outputs: list | None = None):
    """The reports of ``case``'s events at ``this`` (the first after the change included); the core's step outputs
    appended to ``outputs`` if given."""
    from valve_actuator.core import ActuatorCore

    core = ActuatorCore(voltage_V=voltage_V, sample_s=1e-4, timing="learned", control="closed_loop",
                        closed_loop=ClosedLoop(opening_schedule=schedule))
    r0, r1, T = case.rpm0, case.rpm1, case.ramp_s

    def rpm(t: float) -> float:
        return r0 + (r1 - r0) * min(t / T, 1.0)

    def angle(t: float) -> float:
        return 6.0 * (r0 * t + 0.5 * (r1 - r0) * min(t, T) ** 2 / T + (r1 - r0) * max(t - T, 0.0))

    total, nxt, reports = case.n_prior + case.n, 0, []
    t_end = 2.0 * total * 120.0 / min(r0, r1) + 1.0  # bounded: twice the events' cycles, and a second
    k = 0
    while not any(r.cycle == total - 1 for r in reports) and k * STEP_S < t_end:
        t = k * STEP_S
        core.timeline.add(t, angle(t), [(t, rpm(t)), (t + STEP_S, rpm(t + STEP_S))])
        events = []
        while nxt < total and 720.0 * nxt <= angle(t + 2.0 * STEP_S):
            o, c, lift = case.prior if nxt < case.n_prior else case.this
            if nxt >= case.n_prior:
                c += case.drift_deg * (nxt - case.n_prior)
            events.append(ValveEventCommand(cycle=nxt, open_local_deg=o, close_local_deg=c, open_crank_deg=720.0 * nxt + o,
                                            close_crank_deg=720.0 * nxt + c, lift_m=lift))
            nxt += 1
        if events:
            core.add_events(events)
        out = core.do_step((k + 1) * STEP_S)
        reports += out.reports
        if outputs is not None:
            outputs.append(out)
        k += 1
    return [r for r in reports if r.cycle >= case.n_prior]


def preset_cases(preset: str, lift_m: float, voltage_V: float = 1000.0, speeds=SPEEDS_RPM, loads=LOADS) -> list[Case]:
    """The cases a preset's intake and exhaust maps give for the row (lift_m, voltage_V): at each speed, from each
    other row the stepped lifts reach there to this one at a constant speed, and on the ramps to the next speed."""
    import tomllib

    from scheduler.strategy import Strategy

    from .scenario import STRATEGIES_DIR

    maps = Strategy.model_validate(tomllib.loads((STRATEGIES_DIR / f"{preset}.toml").read_text())).maps()
    out: list[Case] = []
    for kind in ("intake", "exhaust"):
        table = getattr(maps, kind)

        def points(rpm: float) -> dict[float, tuple[float, float, float]]:
            pts: dict[float, tuple[float, float, float]] = {}
            for load in loads:
                t = table.at(rpm, load)
                stepped = cap.scheduled_lift_m(t.lift_m, cap.window_s(t.open_deg, t.close_deg, rpm), voltage_V)
                pts.setdefault(round(stepped, 6), (t.open_deg, t.close_deg, stepped))
            return pts

        for i, rpm in enumerate(speeds):
            here = points(rpm)
            this = here.get(round(lift_m, 6))
            if this is None:
                continue
            others = [p for key, p in here.items() if key != round(lift_m, 6) and any(abs(key - o.lift_m) < 1e-9
                                                                                      for o in OPENING_SCHEDULE)]
            out += [Case(rpm, rpm, p, this) for p in others]
            if i + 1 < len(speeds) and others:  # a ramp to the next speed, the other row's events first
                out.append(Case(rpm, speeds[i + 1], others[0], this, n_prior=6, n=8, drift_deg=CLOSE_DRIFT_DEG))
    return out


def schedule_with(row: OpeningSetting) -> tuple[OpeningSetting, ...]:
    """OPENING_SCHEDULE with ``row`` in place of the row for its command."""
    return tuple(row if r.matches(row.lift_m, row.voltage_V) else r for r in OPENING_SCHEDULE)


def judge(row: OpeningSetting, cases: list[Case], *, stop_at_miss: bool = True) -> dict:
    """Worst overshoot (%), ripple (m) and count of events cut short over ``cases``; ``missed`` once one missed
    (with ``stop_at_miss`` the rest are not run). A hold too short to measure (ripple None) is not counted."""
    schedule = schedule_with(row)
    w = {"overshoot_pct": -math.inf, "ripple_m": 0.0, "lift_short": 0, "events": 0, "missed": None}
    for case in cases:
        for r in run_case(schedule, case, row.voltage_V):
            w["overshoot_pct"] = max(w["overshoot_pct"], (r.peak_lift_m / r.commanded_lift_m - 1.0) * 100.0)
            w["ripple_m"] = max(w["ripple_m"], r.hold_ripple_m or 0.0)
            w["lift_short"] += "lift_short" in r.status
            w["events"] += 1
        if w["missed"] is None and (w["overshoot_pct"] > OVERSHOOT_MAX_PCT or w["ripple_m"] > RIPPLE_MAX_M or w["lift_short"]):
            w["missed"] = asdict(case)
            if stop_at_miss:
                break
    return w


def grid(lift_m: float, voltage_V: float) -> list[OpeningSetting]:
    """The settings searched: the reduced last stroke (none, or zone x fraction) x the approach brake (none, or zone x
    level, constant or ramped from 0 or from half), the brake starting above 1.2 mm so open command -> 1 mm stays."""
    lasts = [(0.0, 1.0)] + list(itertools.product((1.5e-3, 2.0e-3, 2.5e-3, 3.0e-3), (0.1, 0.2, 0.3, 0.4, 0.5)))
    brakes = [(0.0, 0.0, 0.0)] + [(z, start * b, b) for z in (0.5e-3, 0.75e-3, 1.5e-3, 2.5e-3, 4.0e-3)
                                  for b in (0.15, 0.2, 0.25, 0.3, 0.35, 0.5) for start in (0.0, 0.5, 1.0)]
    out = []
    for (z, f), (az, b0, b) in itertools.product(lasts, brakes):
        if max(z, az) > lift_m - 1.2e-3:
            continue
        out.append(OpeningSetting(lift_m, voltage_V, last_stroke_zone_m=z, last_stroke_fraction=f, approach_zone_m=az,
                                  approach_current_start=b0, approach_current=b, slider_resolution_m=1e-7 if az > 0 else 0.0))
    return out


def _judged(args) -> tuple[OpeningSetting, dict]:
    row, cases = args
    return row, judge(row, cases)


def from_rest(row: OpeningSetting) -> dict:
    """The row from rest and for the other sensor seeds, against the plain closed loop (closed_loop.meets_opening)."""
    lift, v = row.lift_m, row.voltage_V
    loop = ClosedLoop(opening_schedule=(row,))
    plain, f = event_figures(run_event(lift, v)[0]), event_figures(run_event(lift, v, closed_loop=loop)[0])
    seeds = all(meets_opening(event_figures(run_event(lift, v, closed_loop=loop, seed=s)[0]),
                              event_figures(run_event(lift, v, seed=s)[0])) for s in TUNE_SEEDS)
    return {"met": meets_opening(f, plain) and seeds, "overshoot_pct": f.overshoot_pct, "ripple_m": f.ripple_m,
            "latch_cost_s": f.open_to_target_s - plain.open_to_target_s}


def search(lift_m: float, voltage_V: float, cases: list[Case], settings=None, workers: int = 2, keep: int = 5,
           by_latch: bool = False):
    """The settings that meet the targets over ``cases`` and from rest, best first: (setting, engine figures, from rest).
    Best: the smallest worst figure against its target; with ``by_latch`` the least latch cost from rest (a row's
    latch is the time it adds to the plain loop's event, which decides the windows it fits, capability.SCHEDULE_EXTRA_S)."""
    settings = grid(lift_m, voltage_V) if settings is None else settings
    if workers > 1:
        from multiprocessing import get_context

        with get_context("spawn").Pool(workers) as pool:
            judged = pool.map(_judged, [(s, cases) for s in settings], chunksize=4)
    else:
        judged = [_judged((s, cases)) for s in settings]
    passed = sorted(((s, w) for s, w in judged if w["missed"] is None),
                    key=lambda sw: max(sw[1]["overshoot_pct"] / OVERSHOOT_MAX_PCT, sw[1]["ripple_m"] / RIPPLE_MAX_M))
    out = []
    for s, w in passed:
        rest = from_rest(s)
        if rest["met"]:
            out.append((s, w, rest))
        if len(out) >= keep and not by_latch:
            break
    if by_latch:
        out.sort(key=lambda swr: swr[2]["latch_cost_s"])
    return out[:keep]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lift-mm", type=float, required=True)
    ap.add_argument("--voltage", type=float, default=1000.0)
    ap.add_argument("--preset", default="closed-loop", help="the strategy preset whose maps give the cases")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--check", action="store_true", help="only judge the schedule's own row on the cases")
    ap.add_argument("--speeds", type=float, nargs="+", default=list(SPEEDS_RPM),
                    help=f"the speeds the cases are taken at, rpm (default {' '.join(f'{x:g}' for x in SPEEDS_RPM)})")
    ap.add_argument("--by-latch", action="store_true", help="rank the settings that meet the targets by their latch "
                    "cost from rest (the time the row adds, which decides the windows it fits), not by their figures")
    a = ap.parse_args(argv)
    lift_m = a.lift_mm * 1e-3
    cases = preset_cases(a.preset, lift_m, a.voltage, speeds=tuple(sorted(a.speeds)))
    if not cases:
        ap.error(f"the preset {a.preset!r} steps no lift to {a.lift_mm:g} mm at {a.voltage:g} V next to another row")
    print(f"{len(cases)} cases from {a.preset} for {a.lift_mm:g} mm at {a.voltage:g} V", flush=True)
    if a.check:
        (row,) = [r for r in OPENING_SCHEDULE if r.matches(lift_m, a.voltage)]
        w = judge(row, cases, stop_at_miss=False)
        print(f"{row}: {w['overshoot_pct']:.2f} %, {w['ripple_m'] * 1e3:.3f} mm, {w['lift_short']} cut short over "
              f"{w['events']} events; {'missed at ' + str(w['missed']) if w['missed'] else 'met'}")
        return 0 if w["missed"] is None else 1
    found = search(lift_m, a.voltage, cases, workers=a.workers, by_latch=a.by_latch)
    for s, w, rest in found:
        print(f"{s}: engine {w['overshoot_pct']:.2f} % {w['ripple_m'] * 1e3:.3f} mm; from rest "
              f"{rest['overshoot_pct']:.2f} % {rest['ripple_m'] * 1e3:.3f} mm, latch {rest['latch_cost_s'] * 1e3:+.2f} ms", flush=True)
    if not found:
        print("none of the grid met the targets over these cases")
    return 0 if found else 1


if __name__ == "__main__":
    raise SystemExit(main())
