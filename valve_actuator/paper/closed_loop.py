"""The closed-loop valve controller measured: per lift and drive, open loop against closed loop.

``python -m valve_actuator.paper.closed_loop`` prints the table of docs/model.md section 22 (fast solver,
one event from rest per row) and the capability rates the lead's capability model takes.
:func:`event_figures` is what the tests assert on.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..control.closed_loop import ClosedLoop, OpeningSetting
from ..control.drive import TIMING_LIFT_M, ValveCommand, simulate_valve_event
from ..model.state import X_V

# the reduced last stroke (docs/model.md section 22.4): the stroke that starts less than 2.5 mm below the target
# runs at a fifth of the drive; opt-in, it meets the opening's targets at 10 mm and 1000 V only
LAST_STROKE = ClosedLoop(last_stroke_zone_m=2.5e-3, last_stroke_fraction=0.2)
# the opening scheduled on (lift, drive voltage) (docs/model.md section 22.4): per command the reduced last stroke
# and an approach brake over the last millimetres (from approach_current_start at the zone's start to
# approach_current at the target, of i_max), with the slider sensor (A49) wherever the brake is on. Each row is
# the quickest latch of a search (`--tune-opening`) that met overshoot <= 3 %, ripple <= 0.2 mm, the landing and
# an unchanged open command -> 1 mm, then held them for sensor seeds 2-4; opt-in, it costs time to the latch
OPENING_SCHEDULE = (
    OpeningSetting(2.5e-3, 700, approach_zone_m=1e-3, approach_current_start=0.35, approach_current=0.35,
                   slider_resolution_m=1e-7),
    OpeningSetting(2.5e-3, 1000, last_stroke_zone_m=1.75e-3, last_stroke_fraction=0.2, approach_zone_m=0.75e-3,
                   approach_current_start=0.5, approach_current=0.5, slider_resolution_m=1e-7),
    OpeningSetting(2.5e-3, 1500, last_stroke_zone_m=1.75e-3, last_stroke_fraction=0.2, approach_zone_m=0.75e-3,
                   approach_current_start=0.35, approach_current=0.35, slider_resolution_m=1e-7),
    OpeningSetting(4e-3, 700, last_stroke_zone_m=3.25e-3, last_stroke_fraction=0.6, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.5, slider_resolution_m=1e-7),
    # 4 mm at 1000 V: searched over the engine's states at 1000-6000 rpm for the least latch cost (docs/model.md 22.4;
    # the row from rest only had latched 1.1 ms later than the plain loop, too late for the windows at 5000-6000 rpm)
    OpeningSetting(4e-3, 1000, last_stroke_zone_m=2e-3, last_stroke_fraction=0.6, approach_zone_m=2.25e-3,
                   approach_current_start=0.225, approach_current=0.3, slider_resolution_m=1e-7),
    OpeningSetting(4e-3, 1500, approach_zone_m=2.5e-3, approach_current_start=0.35, approach_current=0.35,
                   slider_resolution_m=1e-7),
    OpeningSetting(5e-3, 700, approach_zone_m=1.5e-3, approach_current_start=0.25, approach_current=0.25,
                   slider_resolution_m=1e-7),
    # 5 mm at 1000 V: searched over the engine's states and speed ramps too (docs/model.md 22.4)
    OpeningSetting(5e-3, 1000, last_stroke_zone_m=2.5e-3, last_stroke_fraction=0.5, approach_zone_m=0.5e-3,
                   approach_current_start=0.35, approach_current=0.35, slider_resolution_m=1e-7),
    OpeningSetting(5e-3, 1500, last_stroke_zone_m=4.25e-3, last_stroke_fraction=0.5, approach_zone_m=2.5e-3,
                   approach_current_start=0.0, approach_current=0.35, slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 700, last_stroke_zone_m=2.75e-3, last_stroke_fraction=0.1, approach_zone_m=2.5e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 1000, approach_zone_m=2.5e-3, approach_current_start=0.15, approach_current=0.3,
                   slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 1500, last_stroke_zone_m=4.5e-3, last_stroke_fraction=0.15, approach_zone_m=2.5e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(8e-3, 700, last_stroke_zone_m=3.25e-3, last_stroke_fraction=0.4, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    # 8 and 10 mm at 1000 V: searched over the states the engine's events leave the train in, not from rest only
    # (docs/model.md 22.4: from rest the old rows met both targets, in the engine they rang 0.21 mm / peaked +4.8 %)
    OpeningSetting(8e-3, 1000, last_stroke_zone_m=2e-3, last_stroke_fraction=0.5, approach_zone_m=4e-3,
                   approach_current_start=0.125, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(8e-3, 1500, last_stroke_zone_m=5e-3, last_stroke_fraction=0.1, approach_zone_m=1.5e-3,
                   approach_current_start=0.15, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(10e-3, 700, last_stroke_zone_m=0.75e-3, last_stroke_fraction=0.6, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(10e-3, 1000, last_stroke_zone_m=2e-3, last_stroke_fraction=0.5, approach_zone_m=0.5e-3,
                   approach_current_start=0.2, approach_current=0.2, slider_resolution_m=1e-7),
    OpeningSetting(10e-3, 1500, last_stroke_zone_m=3.75e-3, last_stroke_fraction=0.2, approach_zone_m=2.5e-3,
                   approach_current_start=0.0, approach_current=0.35, slider_resolution_m=1e-7),
)
SCHEDULED = ClosedLoop(opening_schedule=OPENING_SCHEDULE)
# the opening's shaped drive (docs/model.md section 18): every edge of the drive two half steps one stack period
# apart. 210 us is the stack's ringing period, 4.76 kHz (closed_loop.stack_ringing_period_s, and the ringing
# measured on a square-wave trajectory); the drive energy per event is least there (the sweep of section 18)
SHAPED_RISE_S = 210e-6
SHAPED = ClosedLoop(shaped_steps=2, shaped_rise_s=SHAPED_RISE_S)
# the opening schedule searched again on top of the shaped drive (`--tune-opening --shaped`, the search of
# OPENING_SCHEDULE): the shaped strokes arrive faster (the stack no longer rings the energy away), so the square
# drive's rows do not carry over. 16 of the 18 commands: 10 mm at 700 V never latches with the shaped drive
# (docs/model.md section 18), 2.5 mm at 1500 V found nothing under 3 % (best 4.4 %)
SHAPED_OPENING_SCHEDULE = (
    OpeningSetting(2.5e-3, 700, approach_zone_m=1e-3, approach_current_start=0.35, approach_current=0.35,
                   slider_resolution_m=1e-7),
    OpeningSetting(4e-3, 700, approach_zone_m=1.5e-3, approach_current_start=0.15, approach_current=0.15,
                   slider_resolution_m=1e-7),
    OpeningSetting(5e-3, 700, last_stroke_zone_m=2e-3, last_stroke_fraction=0.1, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 700, last_stroke_zone_m=1e-3, last_stroke_fraction=0.5),
    OpeningSetting(8e-3, 700, last_stroke_zone_m=0.5e-3, last_stroke_fraction=0.1, approach_zone_m=1.5e-3,
                   approach_current_start=0.0, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(2.5e-3, 1000, last_stroke_zone_m=1.75e-3, last_stroke_fraction=0.15, approach_zone_m=1e-3,
                   approach_current_start=0.0, approach_current=0.35, slider_resolution_m=1e-7),
    OpeningSetting(4e-3, 1000, last_stroke_zone_m=3.25e-3, last_stroke_fraction=0.3, approach_zone_m=2.5e-3,
                   approach_current_start=0.15, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(5e-3, 1000, last_stroke_zone_m=2.25e-3, last_stroke_fraction=0.2, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 1000, last_stroke_zone_m=4.75e-3, last_stroke_fraction=0.5, approach_zone_m=1e-3,
                   approach_current_start=0.0, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(8e-3, 1000, last_stroke_zone_m=2.25e-3, last_stroke_fraction=0.2, approach_zone_m=2.5e-3,
                   approach_current_start=0.15, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(10e-3, 1000, last_stroke_zone_m=4.25e-3, last_stroke_fraction=0.2, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(4e-3, 1500, last_stroke_zone_m=3.25e-3, last_stroke_fraction=0.15, approach_zone_m=1.5e-3,
                   approach_current_start=0.25, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(5e-3, 1500, last_stroke_zone_m=4.25e-3, last_stroke_fraction=0.3, approach_zone_m=1e-3,
                   approach_current_start=0.25, approach_current=0.25, slider_resolution_m=1e-7),
    OpeningSetting(7.5e-3, 1500, last_stroke_zone_m=4.5e-3, last_stroke_fraction=0.1, approach_zone_m=2.5e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(8e-3, 1500, last_stroke_zone_m=5e-3, last_stroke_fraction=0.2, approach_zone_m=0.75e-3,
                   approach_current_start=0.0, approach_current=0.15, slider_resolution_m=1e-7),
    OpeningSetting(10e-3, 1500, last_stroke_zone_m=3.5e-3, last_stroke_fraction=0.1, approach_zone_m=1.5e-3,
                   approach_current_start=0.15, approach_current=0.15, slider_resolution_m=1e-7),
)
SHAPED_SCHEDULED = replace(SHAPED, opening_schedule=SHAPED_OPENING_SCHEDULE)
# the commands of section 18's table: every lift at 1000 V, and 10 mm at the other drives
ENERGY_COMMANDS = ((2.5e-3, 1000.0), (5e-3, 1000.0), (7.5e-3, 1000.0), (10e-3, 1000.0), (10e-3, 700.0), (10e-3, 1500.0))
IMPACT_COUNT_MIN_M_S = 0.01  # an impact slower than this is not a bounce (issue: "at most one above 0.01 m/s")
# hold ripple is read from 2 ms after the target (docs/model.md section 14), as the engine's core reports it per event
from ..core import RIPPLE_FROM_S  # noqa: E402


@dataclass(frozen=True)
class EventFigures:
    lift_m: float
    voltage_V: float
    control: str
    open_to_1mm_s: float  # open command -> 1 mm up
    open_to_target_s: float  # open command -> the latch (hold)
    peak_m: float
    overshoot_pct: float
    ripple_m: float  # peak to peak from RIPPLE_FROM_S after the latch to the close command
    close_to_1mm_s: float  # close command -> 1 mm down
    fall_10_to_1_s: float  # the lift falls from 10 mm (or the held lift, if lower) to 1 mm
    seat_velocity_m_s: float
    impacts: int  # impacts above IMPACT_COUNT_MIN_M_S
    close_to_seat_s: float  # close command -> first seat contact
    max_brake_level: float
    wall_s: float


def event_figures(res, wall_s: float = math.nan) -> EventFigures:
    cmd = res.command
    tr = res.trajectory
    t, x = tr.t_s, tr.x[:, X_V]
    t_open, t_close = cmd.t_open_s, cmd.t_close_s
    hold = (t >= res.t_target_s + RIPPLE_FROM_S) & (t <= t_close)
    ripple = float(x[hold].max() - x[hold].min()) if hold.any() else math.nan
    before_close = t <= t_close
    peak = float(x[before_close].max())
    after = t >= t_close
    ta, xa = t[after], x[after]
    start = min(10e-3, float(xa[0]) if xa.size else 0.0)

    def first_below(level: float) -> float:
        i = np.flatnonzero(xa < level)
        if not i.size or i[0] == 0:
            return math.nan
        j = i[0]
        return float(ta[j - 1] + (level - xa[j - 1]) * (ta[j] - ta[j - 1]) / (xa[j] - xa[j - 1]))

    t1 = first_below(TIMING_LIFT_M)
    t_hi = first_below(start - 1e-9) if start < float(xa[0]) else t_close
    impacts = [e.value for e in tr.events if e.name == "seat_impact" and e.t_s >= t_close]
    v_seat = abs(impacts[0]) if impacts else math.nan
    return EventFigures(
        lift_m=cmd.lift_m, voltage_V=cmd.voltage_V, control=cmd.control,
        open_to_1mm_s=res.t_open_1mm_s - t_open, open_to_target_s=res.t_target_s - t_open,
        peak_m=peak, overshoot_pct=100.0 * (peak / cmd.lift_m - 1.0), ripple_m=ripple,
        close_to_1mm_s=t1 - t_close, fall_10_to_1_s=t1 - t_hi,
        seat_velocity_m_s=v_seat, impacts=sum(1 for v in impacts if abs(v) > IMPACT_COUNT_MIN_M_S),
        close_to_seat_s=(min(e.t_s for e in tr.events if e.name == "seat_impact" and e.t_s >= t_close) - t_close) if impacts else math.nan,
        max_brake_level=float(tr.brake.max()) if tr.brake is not None and tr.brake.size else 0.0, wall_s=wall_s,
    )


def run_event(lift_m: float, voltage_V: float = 1000.0, control: str = "closed_loop", *, rpm: float = 1000.0,
              closed_loop: ClosedLoop | None = None, hold_s: float = 8e-3, solver: str = "fast", seed: int | None = None,
              dt_s: float | None = None):
    """One event from rest: open at 0, close hold_s after the open command, run until 20 ms after the close."""
    cl = None
    if control == "closed_loop":
        cl = closed_loop or ClosedLoop()
        cl = replace(cl, engine_speed_rpm=rpm)
        if seed is not None:
            cl = replace(cl, sensor=replace(cl.sensor, seed=seed))
    cmd = ValveCommand(lift_m, 0.0, hold_s, voltage_V=voltage_V, control=control, closed_loop=cl)
    kw = {} if dt_s is None else {"dt_s": dt_s}
    t0 = time.perf_counter()
    res = simulate_valve_event(cmd, hold_s + 0.02, solver=solver, **kw)
    return res, time.perf_counter() - t0


def event_energy(res) -> dict[str, float]:
    """The drive's energy over the whole run (model/energy.py, as the core reports it per event): the drive is off
    before the open command and, in the closed loop, from the latch on, so this is the opening's."""
    from ..model import energy
    from ..model.parameters import load_parameters
    from ..model.state import THD_G2, X_A

    tr = res.trajectory
    brake = tr.brake if tr.brake is not None else np.zeros(tr.t_s.size)
    p = load_parameters()
    return energy.totals(*energy.integrate(p, tr.t_s, tr.x[:, X_A], tr.x[:, THD_G2], tr.v_a_V, brake))


ENERGY_HEADER = ("| lift (mm) | drive (V) | drive | drive energy without / with recovery (J) | net mechanical work (J) | "
                 "open cmd->1 mm (ms) | open cmd->latch (ms) | overshoot (%) | ripple (mm) | seat v (m/s) | "
                 "impacts > 0.01 m/s |\n|" + "---|" * 11)


def energy_rows(commands=ENERGY_COMMANDS, loops=(("square", None), ("shaped", SHAPED)), rpm: float = 1000.0,
                solver: str = "fast"):
    """Per command and per (label, closed loop) of ``loops``: (label, figures, energy), one event from rest each."""
    for lift, v in commands:
        for label, cl in loops:
            res, _ = run_event(lift, v, rpm=rpm, closed_loop=cl, solver=solver)
            yield label, event_figures(res), event_energy(res)


def _fmt_energy(label: str, f: EventFigures, e: dict[str, float]) -> str:
    return (f"| {f.lift_m * 1e3:g} | {f.voltage_V:.0f} | {label} | {e['electrical_energy_J']:.1f} / "
            f"{e['electrical_energy_recovered_J']:.1f} | {e['mechanical_work_J']:.1f} | {f.open_to_1mm_s * 1e3:.3f} | "
            f"{f.open_to_target_s * 1e3:.3f} | {f.overshoot_pct:.1f} | {f.ripple_m * 1e3:.3f} | {f.seat_velocity_m_s:.3f} | "
            f"{f.impacts} |")


def _fmt(f: EventFigures) -> str:
    ms = lambda s: f"{s * 1e3:6.2f}" if math.isfinite(s) else "   nan"
    return (f"| {f.lift_m * 1e3:4.1f} | {f.voltage_V:5.0f} | {f.control:11s} | {ms(f.open_to_1mm_s)} | {ms(f.open_to_target_s)} | "
            f"{f.overshoot_pct:5.1f} | {f.ripple_m * 1e3:5.3f} | {ms(f.close_to_1mm_s)} | {ms(f.fall_10_to_1_s)} | "
            f"{f.seat_velocity_m_s:6.3f} | {f.impacts} | {ms(f.close_to_seat_s)} |")


HEADER = ("| lift (mm) | drive (V) | control | open cmd->1 mm (ms) | open cmd->latch (ms) | overshoot (%) | ripple (mm) | "
          "close cmd->1 mm (ms) | 10->1 mm (ms) | seat v (m/s) | impacts > 0.01 m/s | close cmd->seat (ms) |\n|" + "---|" * 12)


def landing_figure(out_dir, *, lift_m: float = 10e-3, voltage_V: float = 1000.0, rpm: float = 1000.0):
    """The paper study's closed-loop figure: lift and velocity near the seat, open loop against closed loop,
    one event each from rest (the same command); written to out_dir / figures.LANDING_FIGURE_FILE."""
    from pathlib import Path

    from ..model.state import XD_V
    from .figures import LANDING_FIGURE_FILE, write_landing_figure

    runs = {}
    for label, control in (("open loop (C_b = 5 N m s/rad, square wave)", "open_loop"), ("closed loop", "closed_loop")):
        res, _ = run_event(lift_m, voltage_V, control, rpm=rpm)
        tr = res.trajectory
        runs[label] = {"t_s": tr.t_s, "valve_m": tr.x[:, X_V], "valve_velocity_m_s": tr.x[:, XD_V],
                       "t_close_s": np.array([res.command.t_close_s])}
    title = f"{lift_m * 1e3:g} mm at {voltage_V:g} V, {rpm:g} rpm: the close near the seat"
    return write_landing_figure(runs, Path(out_dir) / LANDING_FIGURE_FILE, title=title)


def max_speed_rpm(lift_m: float, *, voltage_V: float = 1000.0, event_deg: float = 230.0, hold_min_s: float | None = None,
                  closed_loop: ClosedLoop | None = None) -> tuple[float, float, float]:
    """Highest engine speed at which lift_m fits an event of event_deg between the 1 mm points, with the closed
    loop: (rpm, 1 mm up -> latch s, close command -> 1 mm down s). The close is commanded hold_min_s (the
    capability model's HOLD_MIN_S) after the latch, the landing speed scheduled at the speed found (twice)."""
    from ..capability import HOLD_MIN_S

    hold_min_s = HOLD_MIN_S if hold_min_s is None else hold_min_s
    rpm = 1000.0
    probe, _ = run_event(lift_m, voltage_V, rpm=rpm, closed_loop=closed_loop)
    hold_s = probe.t_target_s + hold_min_s
    for _ in range(2):
        res, _ = run_event(lift_m, voltage_V, rpm=rpm, closed_loop=closed_loop, hold_s=hold_s)
        f = event_figures(res)
        rise = res.t_target_s - res.t_open_1mm_s
        window = rise + hold_min_s + f.close_to_1mm_s
        rpm = event_deg / (6.0 * window)
    return rpm, rise, f.close_to_1mm_s


# the opening targets, and what the schedule may not change (docs/model.md section 22.4)
OVERSHOOT_MAX_PCT = 3.0  # of the command
RIPPLE_MAX_M = 0.2e-3  # peak to peak in the hold
SEAT_MAX_M_S = 0.05  # the landing at idle, at most one impact above IMPACT_COUNT_MIN_M_S
OPEN_1MM_TOL_S = 1e-6  # open command -> 1 mm "unchanged": within the fast solver's 0.4 us at 1 mm (section 9b)


def meets_opening(f: EventFigures, plain: EventFigures) -> bool:
    """The opening's targets met, the landing kept and open command -> 1 mm unchanged against the plain closed loop."""
    return (math.isfinite(f.open_to_target_s) and f.overshoot_pct <= OVERSHOOT_MAX_PCT and f.ripple_m <= RIPPLE_MAX_M
            and f.seat_velocity_m_s <= SEAT_MAX_M_S and f.impacts <= 1
            and abs(f.open_to_1mm_s - plain.open_to_1mm_s) <= OPEN_1MM_TOL_S)


# the search behind OPENING_SCHEDULE (tune_opening): the reduced last stroke alone, then the three best of it (and
# none) with an approach brake starting at least TUNE_ROOM_M above 1 mm, so that open command -> 1 mm cannot move
TUNE_LAST_ZONES_M = tuple(k * 0.25e-3 for k in range(2, 21))  # 0.5-5 mm: just above the start of each stroke
TUNE_LAST_FRACTIONS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6)
TUNE_APPROACH_ZONES_M = (0.75e-3, 1.0e-3, 1.5e-3, 2.5e-3)
TUNE_APPROACH_CURRENTS = (0.15, 0.25, 0.35, 0.5)
TUNE_ROOM_M = 1.2e-3  # the approach zone starts above 1.2 mm: the brake stays off until past the 1 mm timing point
TUNE_SEEDS = (2, 3, 4)  # a row is kept only if it holds for these sensor seeds too (the search ran on seed 1)
TUNE_CHECKED = 8  # the quickest latches checked against the seeds, in order


def _miss(f: EventFigures, plain: EventFigures) -> float:
    """How far an event is from the opening's targets (below 1: met), for ranking the last strokes."""
    if not (math.isfinite(f.open_to_target_s) and math.isfinite(f.ripple_m)) \
            or abs(f.open_to_1mm_s - plain.open_to_1mm_s) > OPEN_1MM_TOL_S:
        return 1e9
    landed = f.seat_velocity_m_s <= SEAT_MAX_M_S and f.impacts <= 1
    return max(f.overshoot_pct / OVERSHOOT_MAX_PCT, f.ripple_m / RIPPLE_MAX_M) + (0.0 if landed else 1.0)


def tune_opening(lift_m: float, voltage_V: float, loop: ClosedLoop | None = None) -> tuple[OpeningSetting | None, EventFigures]:
    """The search of OPENING_SCHEDULE for one command: the setting with the quickest latch that meets the opening's
    targets (meets_opening) at the seed of the table and at TUNE_SEEDS, or None; and the best figures seen. ``loop``:
    the closed loop the settings are added to and measured against (the plain ClosedLoop(); SHAPED: the shaped drive)."""
    loop = loop or ClosedLoop()
    plain = event_figures(run_event(lift_m, voltage_V, closed_loop=loop)[0])

    def measure(o: OpeningSetting, seed: int | None = None) -> EventFigures:
        cl = replace(loop, opening_schedule=(o,))
        return event_figures(run_event(lift_m, voltage_V, closed_loop=cl, seed=seed)[0])

    tried: list[tuple[OpeningSetting, EventFigures]] = []
    for z in TUNE_LAST_ZONES_M:
        for fr in TUNE_LAST_FRACTIONS:
            o = OpeningSetting(lift_m, voltage_V, last_stroke_zone_m=z, last_stroke_fraction=fr)
            tried.append((o, measure(o)))
    best_last: list[OpeningSetting] = []  # the three best distinct last strokes (zones over one stroke are one setting)
    seen = set()
    for o, f in sorted(tried, key=lambda of: _miss(of[1], plain)):
        key = (round(f.overshoot_pct, 3), round(f.ripple_m, 7), round(f.open_to_target_s, 7))
        if key not in seen and len(best_last) < 3:
            seen.add(key)
            best_last.append(o)
    for base in best_last + [OpeningSetting(lift_m, voltage_V)]:
        for z in TUNE_APPROACH_ZONES_M:
            if z > lift_m - TUNE_ROOM_M:
                continue
            for b in TUNE_APPROACH_CURRENTS:
                for b0 in (b, 0.0):  # a constant brake over the zone, or the ramp
                    o = replace(base, approach_zone_m=z, approach_current_start=b0, approach_current=b,
                                slider_resolution_m=1e-7)
                    tried.append((o, measure(o)))
    met = sorted([(o, f) for o, f in tried if meets_opening(f, plain)], key=lambda of: of[1].open_to_target_s)
    for o, f in met[:TUNE_CHECKED]:
        seeds_plain = {s: event_figures(run_event(lift_m, voltage_V, closed_loop=loop, seed=s)[0]) for s in TUNE_SEEDS}
        if all(meets_opening(measure(o, s), seeds_plain[s]) for s in TUNE_SEEDS):
            return o, f
    return None, min(tried, key=lambda of: _miss(of[1], plain))[1]


def opening_rows(lifts_m, voltages_V, closed_loop: ClosedLoop = SCHEDULED, rpm: float = 1000.0):
    """Per command: the plain closed loop's figures and closed_loop's (one event from rest each)."""
    for v in voltages_V:
        for lift in lifts_m:
            plain = event_figures(run_event(lift, v, rpm=rpm)[0])
            yield plain, event_figures(run_event(lift, v, rpm=rpm, closed_loop=closed_loop)[0])


OPENING_HEADER = ("| lift (mm) | drive (V) | overshoot (%) before / after | ripple (mm) before / after | open cmd->latch (ms) "
                  "before / after | cost to the latch (ms) | open cmd->1 mm change (us) | 10->1 mm (ms) after | seat v (m/s) "
                  "after | impacts after | met |\n|" + "---|" * 11)


def _fmt_opening(plain: EventFigures, f: EventFigures) -> str:
    ms = lambda s: f"{s * 1e3:.2f}" if math.isfinite(s) else "never"
    return (f"| {f.lift_m * 1e3:g} | {f.voltage_V:.0f} | {plain.overshoot_pct:.1f} / {f.overshoot_pct:.1f} | "
            f"{plain.ripple_m * 1e3:.3f} / {f.ripple_m * 1e3:.3f} | {ms(plain.open_to_target_s)} / {ms(f.open_to_target_s)} | "
            f"{(f.open_to_target_s - plain.open_to_target_s) * 1e3:+.2f} | {(f.open_to_1mm_s - plain.open_to_1mm_s) * 1e6:+.2f} | "
            f"{ms(f.fall_10_to_1_s)} | {f.seat_velocity_m_s:.3f} | {f.impacts} | {'yes' if meets_opening(f, plain) else 'no'} |")


LIFTS_MM = [2.5, 4, 5, 7.5, 8, 10]  # the tables' lifts and drives (docs/model.md section 22.4)
VOLTAGES_V = [700, 1000, 1500]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--lifts-mm", type=float, nargs="*", default=list(LIFTS_MM))
    ap.add_argument("--voltages", type=float, nargs="*", default=list(VOLTAGES_V))
    ap.add_argument("--rpm", type=float, default=1000.0)
    ap.add_argument("--open-loop", action="store_true", help="print the open-loop rows too")
    ap.add_argument("--figure", type=str, default=None, help="also write the landing figure into this folder")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed limits per lift")
    ap.add_argument("--sweep", action="store_true", help="instead: every lift 2.5-12 mm in 0.5 mm steps, compactly")
    ap.add_argument("--last-stroke", action="store_true",
                    help="the closed loop with the reduced last stroke (LAST_STROKE) instead of its defaults")
    ap.add_argument("--scheduled", action="store_true",
                    help="the closed loop with the opening scheduled on (lift, drive) (SCHEDULED) instead of its defaults")
    ap.add_argument("--opening", action="store_true",
                    help="instead: the opening's figures, the plain closed loop against SCHEDULED (docs/model.md 22.4)")
    ap.add_argument("--carry-mm", type=float, default=None,
                    help="with --opening: each row's setting carried to a command this far from its lift (how far it holds)")
    ap.add_argument("--schedule-extra", action="store_true",
                    help="instead: per row of OPENING_SCHEDULE, the time it adds to an event's window (capability.SCHEDULE_EXTRA_S)")
    ap.add_argument("--energy", action="store_true",
                    help="instead: the drive's energy per event, the square drive against SHAPED (docs/model.md 18)")
    ap.add_argument("--rise-us", type=float, nargs="*", default=None,
                    help="with --energy: sweep these rise times (us) of the shaped drive instead of SHAPED's")
    ap.add_argument("--steps", type=int, default=2, help="with --rise-us: the staircase's steps")
    ap.add_argument("--shaped", action="store_true", help="with --tune-opening: search on top of the shaped drive (SHAPED)")
    ap.add_argument("--tune-opening", action="store_true",
                    help="instead: run the search behind OPENING_SCHEDULE for each lift and drive (tens of minutes)")
    a = ap.parse_args(argv)
    if a.last_stroke and a.scheduled and not a.energy:
        ap.error("--last-stroke and --scheduled are two controllers: pick one")
    closed_loop = LAST_STROKE if a.last_stroke else SCHEDULED if a.scheduled else None
    lifts_m, voltages_V = [x * 1e-3 for x in a.lifts_mm], a.voltages
    if a.opening:
        if a.carry_mm is None:
            print(f"engine speed {a.rpm:g} rpm; before: the closed loop's defaults, after: SCHEDULED")
            rows = opening_rows(lifts_m, voltages_V, rpm=a.rpm)
        else:  # the table's own rows, each moved to lift + carry (the plain closed loop there as before)
            d = a.carry_mm * 1e-3
            print(f"engine speed {a.rpm:g} rpm; each row of OPENING_SCHEDULE carried {a.carry_mm:+g} mm")
            rows = (r for o in OPENING_SCHEDULE for r in opening_rows(
                [o.lift_m + d], [o.voltage_V], ClosedLoop(opening_schedule=(replace(o, lift_m=o.lift_m + d),)), a.rpm))
        print(OPENING_HEADER)
        for plain, f in rows:
            print(_fmt_opening(plain, f), flush=True)
        return
    if a.schedule_extra:
        print("# (drive V, lift m): s. Per row: the latch's cost plus the close command -> 1 mm's growth from the quiet hold,")
        print(f"# each counted only when positive; one event from rest per row at {a.rpm:g} rpm, the plain closed loop against SCHEDULED")
        print("SCHEDULE_EXTRA_S = {")
        for o in OPENING_SCHEDULE:
            (plain, f), = opening_rows([o.lift_m], [o.voltage_V], rpm=a.rpm)
            extra = max(0.0, f.open_to_target_s - plain.open_to_target_s) + max(0.0, f.close_to_1mm_s - plain.close_to_1mm_s)
            print(f"    ({o.voltage_V:g}, {o.lift_m:.4f}): {extra:.6f},", flush=True)
        print("}")
        return
    if a.energy:
        print(f"engine speed {a.rpm:g} rpm; the closed loop, square drive against the shaped one, one event from rest per row")
        print(ENERGY_HEADER)
        if a.scheduled:  # the two scheduled openings, on the commands of the shaped drive's schedule
            loops = (("scheduled square", SCHEDULED), ("scheduled shaped", SHAPED_SCHEDULED))
            for label, f, e in energy_rows([(o.lift_m, o.voltage_V) for o in SHAPED_OPENING_SCHEDULE], loops, a.rpm):
                print(_fmt_energy(label, f, e), flush=True)
        elif a.rise_us is None:
            # the table's commands, or the lifts and drives given (every lift at every drive)
            given = a.lifts_mm != LIFTS_MM or a.voltages != VOLTAGES_V
            commands = [(lift, v) for v in voltages_V for lift in lifts_m] if given else ENERGY_COMMANDS
            for label, f, e in energy_rows(commands, rpm=a.rpm):
                print(_fmt_energy(label, f, e), flush=True)
        else:
            for lift, v in ENERGY_COMMANDS:
                for r in a.rise_us:
                    cl = ClosedLoop(shaped_steps=a.steps, shaped_rise_s=r * 1e-6) if r > 0 else None
                    res, _ = run_event(lift, v, rpm=a.rpm, closed_loop=cl)
                    print(_fmt_energy(f"{a.steps} x {r:g} us" if r > 0 else "square", event_figures(res), event_energy(res)),
                          flush=True)
        return
    if a.tune_opening:
        for v in voltages_V:
            for lift in lifts_m:
                o, f = tune_opening(lift, v, SHAPED if a.shaped else None)
                print(f"{repr(o) if o else f'{lift * 1e3:g} mm, {v:g} V: not met; best seen'}: {f.overshoot_pct:.2f} % "
                      f"{f.ripple_m * 1e3:.3f} mm, latch {f.open_to_target_s * 1e3:.2f} ms", flush=True)
        return
    if a.sweep:
        print(f"engine speed {a.rpm:g} rpm; per lift (mm): seat velocity (m/s) / impacts above 0.01 m/s / close cmd -> 1 mm (ms)")
        for v in a.voltages:
            cells = []
            for lift in np.arange(2.5, 12.0 + 1e-9, 0.5):
                f = event_figures(run_event(lift * 1e-3, v, rpm=a.rpm, closed_loop=closed_loop)[0])
                cells.append(f"{lift:.1f}: {f.seat_velocity_m_s:.3f}/{f.impacts}/{f.close_to_1mm_s * 1e3:.1f}")
            print(f"{v:g} V  " + "  ".join(cells), flush=True)
        return
    print(f"engine speed {a.rpm:g} rpm (schedules the landing speed)" + (", the reduced last stroke" if a.last_stroke else ""))
    print(HEADER)
    for v in a.voltages:
        for lift in a.lifts_mm:
            for control in (("open_loop", "closed_loop") if a.open_loop else ("closed_loop",)):
                res, wall = run_event(lift * 1e-3, v, control, rpm=a.rpm, closed_loop=closed_loop)
                print(_fmt(event_figures(res, wall)), flush=True)
    # wall time of one 10 mm event (28 ms of model time), warm: the tables above filled the linear parts
    for control in ("open_loop", "closed_loop"):
        walls = sorted(run_event(10e-3, 1000.0, control, rpm=a.rpm, closed_loop=closed_loop)[1] for _ in range(5))
        print(f"wall time of a 10 mm event at 1000 V, {control}: median {walls[2] * 1e3:.1f} ms of 5 (28 ms of model time)")
    if not a.no_speed:
        print("\nhighest speed for a 230 deg event between the 1 mm points (closed loop, 1000 V, hold 0.3 ms):")
        print("| lift (mm) | rpm | 1 mm up -> latch (ms) | close cmd -> 1 mm (ms) |\n|---|---|---|---|")
        for lift in (10.0, 8.0, 5.0):
            rpm, rise, close = max_speed_rpm(lift * 1e-3, closed_loop=closed_loop)
            print(f"| {lift:g} | {rpm:.0f} | {rise * 1e3:.2f} | {close * 1e3:.2f} |", flush=True)
    if a.figure:
        print("wrote", landing_figure(a.figure))


if __name__ == "__main__":
    main()
