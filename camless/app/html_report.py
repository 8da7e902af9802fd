"""``camless report RUN_DIR``: one self-contained HTML page of a finished run, for the people who will
not open a viewer.

What the page shows, and where each part comes from (all of it inside RUN_DIR):

- the run's identity and the tables ``camless run`` prints (per valve, per speed band, gas exchange):
  ``summary.json``, through the same table builders as the CLI (``camless.app.summary``);
- timing error (open, close) and seating velocity against engine speed, one point per event:
  ``summary.json``'s event reports;
- lift against cylinder-local crank angle in each speed band, achieved beside commanded: ``run.rrd``
  (``<valve>/lift_m`` and ``<valve>/commanded_lift_m`` on the ``crank_angle`` timeline, read at the
  samples recorded, whatever their spacing), the event reports choosing which cycle;
- the strategy history, faults and lost events: ``summary.json`` and ``parts/scheduler.json`` (the
  reasons a request was refused, the cylinders shut and reopened);
- the gas-exchange results: ``summary.json``'s ``gas`` and p-V loops from ``run.rrd``
  (``cyl/<n>/gas/p_V``), matched to the cycles listed in ``parts/engine.json``.

A part that is missing (no run.rrd, no parts/) leaves its section saying so; only a missing or
malformed ``summary.json`` is an error (:class:`ReportError`). Figures are PNGs drawn with
matplotlib's Agg canvas (no pyplot, no global state) and embedded as ``data:`` URIs; the page
carries a Content-Security-Policy that lets it load nothing but those (no script, no font, no
network), so it reads the same mailed, archived or offline. Every string from a file is escaped.

Cylinder-local angles need each cylinder's phase, which the run folder does not store (the
scenario is not in it): :func:`infer_phases_deg` finds it from the recording, as the one of the
``j * 720 / n`` phases for which the valves' recorded 1 mm crossings fall where the event reports
say they opened.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from camless.runtime.keys import parse_valve_name, valve_path
from engine.firing import CYCLE_DEG, cycle_start_abs_deg

__all__ = [
    "CONTENT_SECURITY_POLICY",
    "ReportError",
    "RunData",
    "RunSummary",
    "ValveLift",
    "infer_phases_deg",
    "load_run",
    "render_report",
    "write_report",
]

TIMING_LIFT_M = 1e-3  # m: valve timing is read where the lift passes 1 mm (valve_actuator.control.drive.TIMING_LIFT_M)
PHASE_MATCH_DEG = 5.0  # deg: a recorded crossing this close to a reported opening belongs to it (the grid is 0.6-1.8 deg)
LIFT_MARGIN_DEG = 40.0  # deg shown before the commanded opening and after the commanded closing
TIMING_AIM_DEG = 1.0  # deg: the requirement the per-speed table names ("aim: within 1 deg")
FIGURE_DPI = 100
MAX_LISTED = 200  # rows of a detail table (unacknowledged commands, refused requests) before it says "and N more"

_INTAKE, _EXHAUST, _COMMANDED = "#1f77b4", "#d62728", "#222222"
CONTENT_SECURITY_POLICY = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"


class ReportError(Exception):
    """The run folder cannot be reported on: no readable, well-formed summary.json, or the page cannot be written."""


# --- what is read: summary.json and the parts, validated ------------------------------------------
# extra="ignore", not "forbid": summary.json is written by camless itself and gains fields as the
# service grows (energy, lag, gas came that way); a report must read the summaries of older and newer
# runs. What the page uses is typed and required here, so a malformed file is refused with the field named.


class _Doc(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class EventRow(_Doc):
    cycle: int
    engine_speed_rpm: float
    commanded_open_local_deg: float
    commanded_close_local_deg: float
    commanded_lift_m: float
    achieved_open_local_deg: float | None = None
    achieved_close_local_deg: float | None = None
    open_error_deg: float | None = None
    close_error_deg: float | None = None
    peak_lift_m: float | None = None
    hold_ripple_m: float | None = None
    seating_velocity_m_s: float | None = None
    status: list[str]
    strategy_version: int | None = None

    @property
    def executed(self) -> bool:
        return "skipped" not in self.status


class ValveRow(_Doc):
    valve: str
    events: int
    missing: bool = False
    status: dict[str, int] = Field(default_factory=dict)
    commanded_open_local_deg: list[float] | None = None
    commanded_close_local_deg: list[float] | None = None
    open_error_max_abs_deg: float | None = None
    close_error_max_abs_deg: float | None = None
    commanded_lift_m: list[float] | None = None
    peak_lift_m: list[float] | None = None
    overshoot_max_pct: float | None = None
    hold_ripple_max_m: float | None = None
    seating_velocity_max_m_s: float | None = None
    commanded: int | None = None
    executed: int | None = None
    late: int = 0
    skipped: int = 0
    refused: int = 0
    cancelled_by_fault: int = 0
    unacknowledged: int = 0
    pending_at_end: int = 0
    in_flight_at_end: int = 0
    lost: int = 0
    dropped_by_fault: int = 0
    incarnations: list[int | None] = Field(default_factory=list)


class SpeedBand(_Doc):
    engine_speed_rpm: tuple[float, float]
    events: int
    on_time: int
    open_error_max_abs_deg: float | None = None
    close_error_max_abs_deg: float | None = None
    lift_short: int = 0
    peak_lift_m: list[float] | None = None
    overshoot_max_pct: float | None = None
    hold_ripple_max_m: float | None = None
    electrical_energy_per_event_J: float | None = None
    electrical_energy_recovered_per_event_J: float | None = None


class GasFigures(_Doc):
    cycles: int
    volumetric_efficiency: float | None = None
    residual_fraction: float | None = None
    trapped_air_mg: float | None = None
    imep_gross_bar: float | None = None
    imep_net_bar: float | None = None
    pmep_bar: float | None = None
    peak_pressure_bar: float | None = None
    effective_compression_ratio: float | None = None
    peak_pressure_max_bar: float | None = None


class GasSpeedBand(GasFigures):
    engine_speed_rpm: tuple[float, float]


class DemandStats(_Doc):
    cycles: int
    error_mean: float | None = None
    error_min: float | None = None
    error_max: float | None = None
    within_band: int = 0


class DemandSummary(DemandStats):
    band: float
    loop: bool
    load_moved: DemandStats | None = None


class GasSummary(_Doc):
    run: bool
    why: str | None = None
    load_control: str | None = None
    warmup_cycles: int | None = None
    cycles: int = 0
    settled_cycles: int = 0
    skipped_windows: int = 0
    by_cylinder: dict[str, GasFigures] = Field(default_factory=dict)
    by_speed: list[GasSpeedBand] = Field(default_factory=list)
    demand: DemandSummary | None = None


class StrategyEntry(_Doc):
    version: int
    name: str
    action: str
    sender: str = ""
    t_s: float
    effective_cycles: dict[str, int] = Field(default_factory=dict)


class RelearnValve(_Doc):  # every field optional: the block is new, a summary may hold fewer of them
    events: int | None = None
    events_off: int | None = None
    events_before_on_angles: int | None = None
    on_angles_at_end: bool | None = None
    open_error_max_abs_deg: float | None = None
    close_error_max_abs_deg: float | None = None


class Relearning(_Doc):
    """What a strategy cost while the valves learned it (camless.app.summary.relearning)."""

    version: int
    name: str | None = None
    action: str | None = None
    t_s: float | None = None
    events: int | None = None
    events_off: int | None = None
    events_before_on_angles_max: int | None = None
    worst_valve: str | None = None
    valves: dict[str, RelearnValve] = Field(default_factory=dict)


class EngineFault(_Doc):
    valve: str
    incarnation: int | None = None
    detected_t_s: float | None = None
    how: str | None = None
    resumed_t_s: float | None = None
    new_incarnation: int | None = None


class Restart(_Doc):
    valve: str
    exit_code: int | None = None
    incarnation: int | None = None
    sim_t_s: float | None = None


class MessageCounts(_Doc):
    bad: int = 0
    refused: int = 0


class Lag(_Doc):
    worst_ms: float
    worst_deg: float | None = None
    worst_at_t_s: float | None = None
    median_ms: float | None = None
    valve: str | None = None


class Wall(_Doc):
    engine_run_s: float | None = None
    real_time_factor: float | None = None
    launcher_s: float | None = None
    lag: Lag | None = None
    scheduler_lag: Lag | None = None


class RunSummary(_Doc):
    """The fields of summary.json the report uses (camless.app.summary.build_summary writes them)."""

    run_id: str
    scenario: str | None = None
    status: str
    mode: str | None = None
    engine: dict = Field(default_factory=dict)  # cylinder_phase_deg: where each cylinder fires (older runs: none)
    simulated_s: float
    steps: int | None = None
    valve_count: int
    events_commanded: int | None = None
    events_lost: int = 0
    events_dropped_by_fault: int = 0
    valves: list[ValveRow]
    by_speed: list[SpeedBand]
    events: dict[str, list[EventRow]]
    power_W: dict[str, float | None] = Field(default_factory=dict)
    messages: dict[str, MessageCounts] = Field(default_factory=dict)
    gas: GasSummary | None = None
    faults: list[EngineFault] = Field(default_factory=list)
    restarts: list[Restart] = Field(default_factory=list)
    stale_rejoins_refused: int = 0
    strategies: list[StrategyEntry] = Field(default_factory=list)
    relearning: list[Relearning] = Field(default_factory=list)  # older summaries have none
    rejected_strategies: int = 0
    errors: list[str | None] = Field(default_factory=list)
    wall: Wall = Field(default_factory=Wall)


class RefusedRequest(_Doc):
    t_s: float | None = None
    name: str = ""
    sender: str = ""
    reasons: list[str] = Field(default_factory=list)


class CylinderFault(_Doc):
    t_s: float | None = None
    cylinder: int
    shut_from_cycle: int | None = None
    reopened_from_cycle: int | None = None
    down: Any = None


class Unacknowledged(_Doc):
    t_s: float | None = None
    valve: str
    cycles: list[int] = Field(default_factory=list)
    why: str = ""


class SchedulerPart(_Doc):
    rejected_strategies: list[RefusedRequest] = Field(default_factory=list)
    faults: list[CylinderFault] = Field(default_factory=list)
    unacknowledged: list[Unacknowledged] = Field(default_factory=list)


class GasCycle(_Doc):
    cylinder: int
    cycle: int
    t_end_s: float
    engine_speed_rpm: float
    settled: bool


class EngineGasPart(_Doc):
    cycles: list[GasCycle] = Field(default_factory=list)


class _EnginePart(_Doc):
    gas: EngineGasPart | None = None


# --- what is read from the recording ----------------------------------------------------------------


@dataclass(frozen=True)
class Series:
    """One recorded scalar series against the absolute crank angle (deg, ascending; any spacing)."""

    crank_abs_deg: np.ndarray
    values: np.ndarray

    def window(self, lo_deg: float, hi_deg: float) -> Series:
        """The samples in [lo, hi] and one on either side, so a line drawn from a sparse series
        (samples only where it changes) still reaches the edges of the window."""
        i0 = max(int(np.searchsorted(self.crank_abs_deg, lo_deg, side="left")) - 1, 0)
        i1 = min(int(np.searchsorted(self.crank_abs_deg, hi_deg, side="right")) + 1, self.crank_abs_deg.size)
        return Series(self.crank_abs_deg[i0:i1], self.values[i0:i1])


@dataclass(frozen=True)
class ValveLift:
    lift_m: Series
    commanded_lift_m: Series | None


@dataclass(frozen=True)
class PVLoop:
    cylinder: int
    cycle: int
    engine_speed_rpm: float
    band_rpm: tuple[float, float]
    volume_cm3: np.ndarray
    pressure_bar: np.ndarray


@dataclass
class RunData:
    """Everything the page shows, read from a run folder by :func:`load_run`."""

    run_dir: Path
    summary: RunSummary
    summary_raw: dict[str, Any]  # the validated fields only (the CLI's table builders read dicts)
    scheduler: SchedulerPart | None = None
    scheduler_note: str = ""
    lifts: dict[str, ValveLift] = field(default_factory=dict)
    phases_deg: dict[int, float] = field(default_factory=dict)
    lift_note: str = ""
    pv_loops: list[PVLoop] = field(default_factory=list)
    pv_note: str = ""
    rrd_bytes: int | None = None


def _validation_text(err: ValidationError, limit: int = 8) -> str:
    lines = []
    for e in err.errors()[:limit]:
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        got = repr(e.get("input"))
        lines.append(f"  {where}: {e['msg']} (got {got[:60] + '...' if len(got) > 60 else got})")
    more = len(err.errors()) - limit
    return "\n".join(lines) + (f"\n  ... and {more} more" if more > 0 else "")


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _optional_part(path: Path, model: type[BaseModel]) -> tuple[Any, str]:
    """(the part, "") or (None, why it is not there): a part is for detail, its absence is said, not fatal."""
    if not path.is_file():
        return None, f"{path.parent.name}/{path.name} is not in the run folder"
    try:
        return model.model_validate(_read_json(path)), ""
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return None, f"{path.parent.name}/{path.name} is unreadable ({err})"
    except ValidationError as err:
        return None, f"{path.parent.name}/{path.name} is not a part file camless writes:\n{_validation_text(err, 3)}"


def load_run(run_dir: Path) -> RunData:
    """Read a finished run's folder: summary.json (required), parts/ and run.rrd (optional).

    Raises :class:`ReportError` when RUN_DIR is no folder or its summary.json is missing, unreadable,
    not JSON or not a camless summary (each bad field named).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such folder (give the folder a `camless run` wrote, e.g. out/default)")
    path = run_dir / "summary.json"
    if not path.is_file():
        raise ReportError(f"{path}: no summary.json in the run folder (it is written when a run ends; was the run "
                          f"stopped before, or is {run_dir} not a run folder?)")
    try:
        raw = _read_json(path)
    except (OSError, UnicodeDecodeError) as err:
        raise ReportError(f"{path}: cannot be read ({err})") from None
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ReportError(f"{path}: not a camless summary (a JSON object), got a {type(raw).__name__}")
    try:
        summary = RunSummary.model_validate(raw)
    except ValidationError as err:
        raise ReportError(f"{path}: not a camless summary; {err.error_count()} bad field(s):\n{_validation_text(err)}") from None
    for v in summary.valves:
        try:
            parse_valve_name(v.valve)
        except ValueError as err:
            raise ReportError(f"{path}: valves: {err}") from None
    data = RunData(run_dir=run_dir, summary=summary, summary_raw=summary.model_dump(mode="json"))
    data.scheduler, data.scheduler_note = _optional_part(run_dir / "parts" / "scheduler.json", SchedulerPart)
    _load_recording(data)
    return data


def _load_recording(data: RunData) -> None:
    from camless.runtime.recording import read_line_strips, read_scalars

    rrd = data.run_dir / "run.rrd"
    if not rrd.is_file():
        data.lift_note = data.pv_note = (f"run.rrd is not in the run folder (a run stopped while merging leaves its parts: "
                                         f"camless merge {data.run_dir})")
        return
    data.rrd_bytes = rrd.stat().st_size
    paths = {v.valve: valve_path(*parse_valve_name(v.valve)) for v in data.summary.valves if not v.missing}
    wanted = [f"/{p}/{s}" for p in paths.values() for s in ("lift_m", "commanded_lift_m")]
    try:
        series = read_scalars(rrd, timeline="crank_angle", entities=wanted)
    except (OSError, ValueError, RuntimeError) as err:  # rerun's reader says RuntimeError for a file it cannot decode
        data.lift_note = data.pv_note = f"run.rrd could not be read ({err})"
        return
    for name, p in paths.items():
        lift = _series(series.get(f"/{p}/lift_m"))
        if lift is not None:
            data.lifts[name] = ValveLift(lift, _series(series.get(f"/{p}/commanded_lift_m")))
    cylinders = max((parse_valve_name(v.valve)[0] for v in data.summary.valves), default=0)
    written = data.summary.engine.get("cylinder_phase_deg") or {}
    data.phases_deg = ({int(c): float(p) for c, p in written.items()} if written  # the run says where its cylinders fire
                       else infer_phases_deg(data.summary.events, data.lifts, cylinders))  # an older run: from the recording
    if not data.lifts:
        data.lift_note = "run.rrd holds no valve lift on the crank_angle timeline"
    elif unknown := sorted({parse_valve_name(n)[0] for n in data.lifts if any(r.executed for r in data.summary.events.get(n, []))}
                           - set(data.phases_deg)):
        data.lift_note = (f"cylinder(s) {', '.join(map(str, unknown))}: the recorded lift matches none of the firing phases "
                          f"(no recorded 1 mm crossing where the event reports put the openings); not drawn")
    _load_pv(data, rrd, read_line_strips)


def _series(entry: tuple[np.ndarray, np.ndarray] | None) -> Series | None:
    if entry is None:
        return None
    index, values = entry
    if values.ndim != 1 or index.size == 0:
        return None
    ok = np.isfinite(index) & np.isfinite(values)
    return Series(np.asarray(index[ok], dtype=np.float64), np.asarray(values[ok], dtype=np.float64))


def _load_pv(data: RunData, rrd: Path, read_line_strips) -> None:
    gas = data.summary.gas
    if gas is None or not gas.run or not gas.by_speed:
        data.pv_note = "no gas exchange in this run"
        return
    part, note = _optional_part(data.run_dir / "parts" / "engine.json", _EnginePart)
    if part is None or part.gas is None or not part.gas.cycles:
        data.pv_note = note or "parts/engine.json lists no gas-exchange cycles"
        return
    chosen: list[tuple[GasSpeedBand, GasCycle]] = []
    for band in gas.by_speed:
        lo, hi = band.engine_speed_rpm
        inside = [c for c in part.gas.cycles if c.settled and lo <= c.engine_speed_rpm < hi]
        if inside:
            chosen.append((band, min(inside, key=lambda c: (abs(c.engine_speed_rpm - 0.5 * (lo + hi)), c.cylinder, c.cycle))))
    entities = sorted({f"/cyl/{c.cylinder}/gas/p_V" for _, c in chosen})
    try:
        strips = read_line_strips(rrd, entities=entities)
    except (OSError, ValueError, RuntimeError) as err:
        data.pv_note = f"the p-V loops in run.rrd could not be read ({err})"
        return
    for band, c in chosen:
        for t_s, pts in strips.get(f"/cyl/{c.cylinder}/gas/p_V", []):
            if abs(t_s - c.t_end_s) < 1e-6 and pts.shape[0] > 1:  # s: the loop is logged at its window's end, to the ns
                data.pv_loops.append(PVLoop(c.cylinder, c.cycle, c.engine_speed_rpm, band.engine_speed_rpm, pts[:, 0], pts[:, 1]))
                break
    if not data.pv_loops:
        data.pv_note = "run.rrd holds no p-V loop of the cycles parts/engine.json lists"


# --- firing phases from the recording ---------------------------------------------------------------


def upward_crossings_deg(s: Series, level_m: float = TIMING_LIFT_M) -> np.ndarray:
    """Absolute crank angles where the lift passes ``level_m`` going up (linear between samples)."""
    v, a = s.values, s.crank_abs_deg
    i = np.flatnonzero((v[:-1] < level_m) & (v[1:] >= level_m))
    frac = (level_m - v[i]) / (v[i + 1] - v[i])
    return a[i] + frac * (a[i + 1] - a[i])


def infer_phases_deg(events: Mapping[str, Sequence[EventRow]], lifts: Mapping[str, ValveLift], cylinders: int) -> dict[int, float]:
    """Each cylinder's firing phase (deg; 0 = the first cylinder of the firing order) from the recording.

    A cylinder's phase is one of ``j * 720 / cylinders`` (engine/firing.py). For each candidate, count
    the events of the cylinder's valves whose reported opening (cycle, local angle) lands within
    ``PHASE_MATCH_DEG`` of a 1 mm crossing recorded in that valve's lift; the candidate that explains
    the most events wins. Cylinders whose valves have no such match are left out.
    """
    if cylinders < 1:
        return {}
    spacing = CYCLE_DEG / cylinders
    tol = min(PHASE_MATCH_DEG, spacing / 4.0)
    per_cyl: dict[int, list[tuple[np.ndarray, list[EventRow]]]] = {}
    for name, lift in lifts.items():
        reps = [r for r in events.get(name, []) if r.executed and r.achieved_open_local_deg is not None]
        crossings = np.sort(upward_crossings_deg(lift.lift_m))
        if reps and crossings.size:
            per_cyl.setdefault(parse_valve_name(name)[0], []).append((crossings, reps))
    phases = {}
    for cyl, valves in per_cyl.items():
        scores = []
        for j in range(cylinders):
            phase = j * spacing
            hits = 0
            for crossings, reps in valves:
                want = np.array([cycle_start_abs_deg(r.cycle, phase) + r.achieved_open_local_deg for r in reps])
                k = np.clip(np.searchsorted(crossings, want), 1, crossings.size - 1) if crossings.size > 1 else np.zeros(want.size, int)
                near = np.minimum(np.abs(crossings[k] - want), np.abs(crossings[np.maximum(k - 1, 0)] - want))
                hits += int(np.count_nonzero(near <= tol))
            scores.append(hits)
        best = int(np.argmax(scores))
        if scores[best] > 0 and scores.count(scores[best]) == 1:
            phases[cyl] = best * spacing
    return phases


# --- figures ------------------------------------------------------------------------------------------


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=FIGURE_DPI, layout="constrained")


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIGURE_DPI)
    return buf.getvalue()


def _finite(*values: float | None) -> bool:
    return all(v is not None and math.isfinite(v) for v in values)


def timing_figure(events: Mapping[str, Sequence[EventRow]]) -> bytes | None:
    """Open and close error (deg) and seating velocity (m/s) against engine speed, one point per
    executed event; None when no event has a timing."""
    rows = [(parse_valve_name(n)[1], r) for n, reps in events.items() for r in reps if r.executed]
    op = [(r.engine_speed_rpm, r.open_error_deg) for _, r in rows if _finite(r.engine_speed_rpm, r.open_error_deg)]
    cl = [(r.engine_speed_rpm, r.close_error_deg) for _, r in rows if _finite(r.engine_speed_rpm, r.close_error_deg)]
    seat = {kind: [(r.engine_speed_rpm, r.seating_velocity_m_s) for k, r in rows
                   if k == kind and _finite(r.engine_speed_rpm, r.seating_velocity_m_s)] for kind in ("intake", "exhaust")}
    if not (op or cl or seat["intake"] or seat["exhaust"]):
        return None
    fig = _figure(11.0, 3.8)
    ax_t, ax_s = fig.subplots(1, 2)
    for pts, label, colour, marker in ((op, "opening", "#2ca02c", "o"), (cl, "closing", "#9467bd", "x")):
        if pts:
            x, y = np.array(pts).T
            ax_t.scatter(x, y, s=12, c=colour, marker=marker, label=f"{label} ({len(pts)} events)", linewidths=1.0, alpha=0.8)
    ax_t.axhspan(-TIMING_AIM_DEG, TIMING_AIM_DEG, color="#dddddd", alpha=0.5, lw=0, label=f"aim: within {TIMING_AIM_DEG:g} deg")
    ax_t.axhline(0.0, color="#888888", lw=0.6)
    ax_t.set(xlabel="engine speed (rpm)", ylabel="timing error at 1 mm (crank deg)", title="timing error, achieved - commanded")
    ax_t.legend(fontsize=8, loc="best")
    for kind, colour in (("intake", _INTAKE), ("exhaust", _EXHAUST)):
        if seat[kind]:
            x, y = np.array(seat[kind]).T
            ax_s.scatter(x, np.abs(y), s=12, c=colour, label=f"{kind} ({len(x)} events)", alpha=0.8)
    ax_s.set(xlabel="engine speed (rpm)", ylabel="seating velocity (m/s)", title="seating velocity")
    ax_s.set_ylim(bottom=0.0)
    ax_s.legend(fontsize=8, loc="best")
    for ax in (ax_t, ax_s):
        ax.grid(True, lw=0.4, alpha=0.6)
    return _png(fig)


@dataclass(frozen=True)
class LiftPick:
    """The event drawn for one valve in one speed band."""

    valve: str
    band_rpm: tuple[float, float]
    event: EventRow


def pick_lift_events(events: Mapping[str, Sequence[EventRow]], bands: Iterable[tuple[float, float]]) -> list[LiftPick]:
    """Per speed band and valve, the executed event whose speed is nearest the band's middle."""
    picks = []
    for lo, hi in bands:
        mid = 0.5 * (lo + hi)
        for name in sorted(events, key=_valve_order):
            inside = [r for r in events[name] if r.executed and lo <= r.engine_speed_rpm < hi]
            if inside:
                picks.append(LiftPick(name, (lo, hi), min(inside, key=lambda r: (abs(r.engine_speed_rpm - mid), r.cycle))))
    return picks


def _valve_order(name: str) -> tuple[int, int, int]:
    c, kind, i = parse_valve_name(name)
    return c, 0 if kind == "intake" else 1, i


def _event_window(r: EventRow) -> tuple[float, float]:
    """Cylinder-local (deg) from before the commanded opening to after the commanded closing; a closing
    not after the opening is in the next cycle (scheduler/events.py), so past 720."""
    close = r.commanded_close_local_deg
    if close <= r.commanded_open_local_deg:
        close += CYCLE_DEG
    return r.commanded_open_local_deg - LIFT_MARGIN_DEG, close + LIFT_MARGIN_DEG


def lift_figure(picks: Sequence[LiftPick], lifts: Mapping[str, ValveLift], phases_deg: Mapping[int, float]) -> tuple[bytes | None, list[str]]:
    """Lift (mm) against cylinder-local crank angle (deg), one panel per speed band: every valve's
    achieved lift (solid) and commanded lift (dashed) over the event of ``picks``. Returns the PNG
    (None when nothing could be drawn) and a caption line per band (which cycle of which valve)."""
    drawable = [p for p in picks if p.valve in lifts and parse_valve_name(p.valve)[0] in phases_deg]
    bands = list(dict.fromkeys(p.band_rpm for p in drawable))
    if not bands:
        return None, []
    ncols = min(3, len(bands))
    nrows = math.ceil(len(bands) / ncols)
    fig = _figure(4.4 * ncols, 3.1 * nrows + 0.4)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)).ravel()
    captions = []
    for ax, band in zip(axes, bands, strict=False):
        lines = []
        for p in (p for p in drawable if p.band_rpm == band):
            cyl, kind, _ = parse_valve_name(p.valve)
            start = cycle_start_abs_deg(p.event.cycle, phases_deg[cyl])
            lo, hi = _event_window(p.event)
            colour = _INTAKE if kind == "intake" else _EXHAUST
            got = lifts[p.valve].lift_m.window(start + lo, start + hi)
            ax.plot(got.crank_abs_deg - start, got.values * 1e3, color=colour, lw=1.1, alpha=0.8)
            cmd = lifts[p.valve].commanded_lift_m
            if cmd is not None:
                c = cmd.window(start + lo, start + hi)
                ax.plot(c.crank_abs_deg - start, c.values * 1e3, color=_COMMANDED, lw=0.8, ls="--", alpha=0.7, drawstyle="steps-post")
            lines.append(f"{p.valve} cycle {p.event.cycle} at {p.event.engine_speed_rpm:.0f} rpm")
        ax.set_title(f"{band[0]:.0f}-{band[1]:.0f} rpm", fontsize=10)
        ax.axvline(360.0, color="#aaaaaa", lw=0.6)
        ax.grid(True, lw=0.4, alpha=0.6)
        captions.append(f"{band[0]:.0f}-{band[1]:.0f} rpm: " + "; ".join(lines))
    for ax in axes[len(bands):]:
        ax.set_visible(False)
    for ax in axes[(nrows - 1) * ncols:]:
        ax.set_xlabel("cylinder-local crank angle (deg, 0 = firing TDC)")
    for ax in axes[::ncols]:
        ax.set_ylabel("valve lift (mm)")
    from matplotlib.lines import Line2D

    fig.legend(handles=[Line2D([], [], color=_INTAKE, label="intake, achieved"), Line2D([], [], color=_EXHAUST, label="exhaust, achieved"),
                        Line2D([], [], color=_COMMANDED, ls="--", label="commanded")], loc="outside lower center", ncols=3, fontsize=9)
    return _png(fig), captions


def pv_figure(loops: Sequence[PVLoop]) -> bytes | None:
    """p-V loops (log-log), one settled cycle per speed band; None without loops."""
    if not loops:
        return None
    from matplotlib import colormaps

    fig = _figure(9.5, 4.4)
    ax = fig.subplots()
    cmap = colormaps["viridis"]
    for k, lp in enumerate(loops):
        ok = (lp.volume_cm3 > 0) & (lp.pressure_bar > 0)
        ax.plot(lp.volume_cm3[ok], lp.pressure_bar[ok], lw=1.1, color=cmap(k / max(1, len(loops) - 1) * 0.9),
                label=f"{lp.band_rpm[0]:.0f}-{lp.band_rpm[1]:.0f} rpm: cylinder {lp.cylinder}, cycle {lp.cycle} ({lp.engine_speed_rpm:.0f} rpm)")
    ax.set(xscale="log", yscale="log", xlabel="cylinder volume (cm³)", ylabel="cylinder pressure (bar)", title="p-V, one settled cycle per speed band")
    ax.grid(True, which="both", lw=0.4, alpha=0.5)
    fig.legend(fontsize=8, loc="outside right upper")
    return _png(fig)


# --- the page -------------------------------------------------------------------------------------------


def _e(value: Any) -> str:
    """Any text from a file, for HTML (quotes too: it may end up in an attribute)."""
    return html.escape(str(value), quote=True)


def _num(value: float | None, digits: int = 2, scale: float = 1.0) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value * scale:.{digits}f}"


def _table(headers: Sequence[str] | None, rows: Iterable[Sequence[Any]], *, numeric: Sequence[bool] | None = None, caption: str = "",
           bad: Iterable[tuple[int, int]] = ()) -> str:
    """An HTML table; cells are escaped here (pass raw values), ``bad`` marks (row, column) cells red."""
    rows = [list(r) for r in rows]
    width = len(headers) if headers is not None else max((len(r) for r in rows), default=0)
    numeric = numeric or [False] * width
    red = set(bad)
    out = ["<table>"]
    if caption:
        out.append(f"<caption>{_e(caption)}</caption>")
    if headers is not None:
        out.append("<thead><tr>" + "".join(f"<th{' class=num' if n else ''}>{_e(h)}</th>" for h, n in zip(headers, numeric, strict=True)) + "</tr></thead>")
    out.append("<tbody>")
    for i, row in enumerate(rows):
        cells = []
        for j, cell in enumerate(row):
            cls = " ".join(c for c in ("num" if numeric[j] else "", "bad" if (i, j) in red else "") if c)
            cells.append(f"<td{f' class={chr(34)}{cls}{chr(34)}' if cls else ''}>{cell if isinstance(cell, _Html) else _e(cell)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


class _Html(str):
    """Markup built here from escaped parts: a table does not escape it again."""


def rich_table_html(table) -> str:
    """A rich table (as ``camless run`` prints it) as an HTML table: the same title, columns and cells;
    a cell printed red (``[red]...[/red]``) is marked red."""
    from rich.errors import MarkupError
    from rich.text import Text

    def text(cell: Any) -> Text:
        if isinstance(cell, Text):
            return cell
        try:
            return Text.from_markup(str(cell))
        except MarkupError:  # a value that merely looks like markup: shown as it is
            return Text(str(cell))

    columns = list(table.columns)
    cells = [[text(c) for c in col.cells] for col in columns]
    rows = list(zip(*cells, strict=True)) if cells else []
    bad = {(i, j) for i, row in enumerate(rows) for j, t in enumerate(row) if any("red" in str(s.style) for s in t.spans) or "red" in str(t.style)}
    return _table([text(c.header).plain for c in columns], [[t.plain for t in row] for row in rows],
                  numeric=[c.justify == "right" for c in columns], caption=text(table.title or "").plain, bad=bad)


def _img(png: bytes, alt: str) -> str:
    return f'<img src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}" alt="{_e(alt)}">'


def _none(text: str) -> str:
    return f'<p class="none">{_e(text)}</p>'


def _section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{_e(title)}</h2>\n{body}\n</section>'


SECTIONS = (  # (anchor, title): the page's order, also its table of contents
    ("identity", "Run"),
    ("valves", "Per valve"),
    ("speeds", "Per engine speed"),
    ("timing", "Timing error and seating velocity against speed"),
    ("lift", "Lift against crank angle"),
    ("strategies", "Strategy history"),
    ("faults", "Faults and lost events"),
    ("gas", "Gas exchange"),
)


def _identity(d: RunData) -> str:
    from .summary import energy_line, lag_line

    s = d.summary
    executed = [v.executed for v in s.valves if v.executed is not None]
    rows: list[tuple[str, Any]] = [
        ("scenario", s.scenario or "-"),
        ("run id", s.run_id),
        ("mode", s.mode or "-"),
        ("status", s.status),
        ("engine time simulated", f"{s.simulated_s:.3f} s" + (f" in {s.steps} steps" if s.steps is not None else "")),
        ("valves", s.valve_count),
        ("real-time factor", "-" if s.wall.real_time_factor is None else
         f"{s.wall.real_time_factor:.3f} ({s.simulated_s:.3f} s of engine time in {_num(s.wall.engine_run_s, 1)} s of wall time)"),
        ("launcher wall time", "-" if s.wall.launcher_s is None else f"{s.wall.launcher_s:.1f} s"),
        ("events commanded", "-" if s.events_commanded is None else s.events_commanded),
        ("events executed", sum(executed) if executed else "-"),
        ("events still pending when the run ended", sum(v.pending_at_end for v in s.valves)),
        ("commands on their way when the run stopped", sum(v.in_flight_at_end for v in s.valves)),
        ("events lost", s.events_lost),
        ("events dropped by a fault", s.events_dropped_by_fault),
    ]
    alarming = {"status": s.status != "done", "events lost": s.events_lost > 0, "events dropped by a fault": s.events_dropped_by_fault > 0}
    body = _table(None, rows, bad={(i, 1) for i, (label, _) in enumerate(rows) if alarming.get(label)})
    for line in (energy_line(d.summary_raw), lag_line(d.summary_raw)):
        if line:
            body += f"<p>{_e(line)}</p>"
    rrd = "no run.rrd" if d.rrd_bytes is None else f"run.rrd ({d.rrd_bytes / 1e6:.1f} MB)"
    body += f'<p class="meta">Read from {_e(d.run_dir.resolve())}: summary.json, {_e(rrd)}, parts/.</p>'
    return body


def _strategies(d: RunData) -> str:
    s = d.summary
    runs_under: dict[int, int] = {}
    for reps in s.events.values():
        for r in reps:
            if r.executed and r.strategy_version is not None:
                runs_under[r.strategy_version] = runs_under.get(r.strategy_version, 0) + 1
    # what each cost while the valves learned it (camless.app.summary.relearning; older summaries have none)
    learn = {r.version: r for r in s.relearning}

    def off(version: int) -> str:
        r = learn.get(version)
        if r is None or not r.valves or r.worst_valve is None or r.events_off is None:
            return "-"
        most = f" (most: {r.worst_valve}, {r.valves[r.worst_valve].events_off})" if r.events_off else ""
        return f"{r.events_off} of {r.events}{most}"

    if s.strategies:
        rows = [(h.version, h.name, h.action, h.sender or "-", f"{h.t_s:.3f}",
                 ", ".join(f"{c}: {k}" for c, k in sorted(h.effective_cycles.items(), key=lambda ck: int(ck[0]) if ck[0].isdigit() else 0)) or "-",
                 runs_under.get(h.version, 0), off(h.version)) for h in s.strategies]
        body = _table(["version", "name", "how", "by", "requested at (s)", "in force per cylinder from cycle", "events run under it",
                       "of them off 0.5 / 1.0 deg while learned"], rows,
                      numeric=[True, False, False, False, True, False, True, False])
        if len(s.strategies) == 1:
            body += _none(f"No change: the run kept the strategy it started with ('{s.strategies[0].name}', version {s.strategies[0].version}).")
    else:
        body = _none("The summary lists no strategy.")
    refused = d.scheduler.rejected_strategies if d.scheduler is not None else []
    if refused:
        rows = [(_num(r.t_s, 3), r.name or "-", r.sender or "-", _Html("<ul>" + "".join(f"<li>{_e(x)}</li>" for x in r.reasons) + "</ul>"))
                for r in refused[:MAX_LISTED]]
        body += "<h3>Refused requests</h3>" + _table(["at (s)", "name", "by", "reasons"], rows, numeric=[True, False, False, False])
        if len(refused) > MAX_LISTED:
            body += _none(f"... and {len(refused) - MAX_LISTED} more (parts/scheduler.json has them all).")
    elif s.rejected_strategies:
        body += _none(f"{s.rejected_strategies} request(s) were refused; their reasons are not available: {d.scheduler_note}.")
    else:
        body += _none("No request was refused.")
    return body


def _faults(d: RunData) -> str:
    s = d.summary
    parts = []
    if s.faults:
        rows = [(f.valve, "-" if f.incarnation is None else f.incarnation, _num(f.detected_t_s, 3),
                 f.how or "its liveliness token went (the process ended, or its 1 s lease ran out)",
                 "not resumed" if f.resumed_t_s is None else f"{f.resumed_t_s:.3f}" + (f" (incarnation {f.new_incarnation})" if f.new_incarnation is not None else ""))
                for f in s.faults]
        parts.append("<h3>Valves declared down</h3>" + _table(["valve", "incarnation", "detected at (s)", "how", "resumed at (s)"], rows,
                                                               numeric=[False, True, True, False, False]))
    if s.restarts:
        rows = [(r.valve, "-" if r.exit_code is None else r.exit_code, "-" if r.incarnation is None else r.incarnation, _num(r.sim_t_s, 3))
                for r in s.restarts]
        parts.append("<h3>Restarts</h3>" + _table(["valve", "exit code", "new incarnation", "at engine time (s)"], rows,
                                                  numeric=[False, True, True, True]))
    cyl_faults = d.scheduler.faults if d.scheduler is not None else []
    if cyl_faults:
        rows = [(_num(f.t_s, 3), f.cylinder, f"shut from cycle {f.shut_from_cycle}" if f.shut_from_cycle is not None
                 else f"reopened from cycle {f.reopened_from_cycle}", "-" if f.down is None else f.down) for f in cyl_faults]
        parts.append("<h3>Cylinders shut and reopened</h3>" + _table(["at (s)", "cylinder", "what", "valve(s) down"], rows, numeric=[True, True, False, False]))
    counts = ("skipped", "refused", "unacknowledged", "cancelled_by_fault", "dropped_by_fault", "lost")
    troubled = [v for v in s.valves if v.missing or any(getattr(v, k) for k in counts)]
    if troubled:
        rows = [(v.valve, "-" if v.commanded is None else v.commanded, "-" if v.executed is None else v.executed,
                 *("no part file" if v.missing else getattr(v, k) for k in counts)) for v in troubled]
        bad = {(i, len(counts) + 2) for i, v in enumerate(troubled) if v.lost} | {(i, 2) for i, v in enumerate(troubled) if v.missing}
        parts.append("<h3>Events not executed</h3>" + _table(["valve", "commanded", "executed", *[k.replace("_", " ") for k in counts]], rows,
                                                             numeric=[False] + [True] * (len(counts) + 2), bad=bad))
    unacked = d.scheduler.unacknowledged if d.scheduler is not None else []
    if unacked:
        rows = [(_num(u.t_s, 3), u.valve, ", ".join(map(str, u.cycles)), u.why) for u in unacked[:MAX_LISTED]]
        parts.append("<h3>Commands no actuator acknowledged</h3>" + _table(["at (s)", "valve", "cycles", "why"], rows, numeric=[True, False, False, False]))
    msgs = [(n, m.bad, m.refused) for n, m in sorted(s.messages.items()) if m.bad or m.refused]
    if msgs:
        parts.append("<h3>Messages refused</h3>" + _table(["process", "malformed", "refused (wrong run, incarnation or sequence)"], msgs,
                                                          numeric=[False, True, True]))
    if s.stale_rejoins_refused:
        parts.append(f"<p>{s.stale_rejoins_refused} stale actuator incarnation(s) tried to rejoin and were refused.</p>")
    errors = [x for x in s.errors if x]
    if errors:
        parts.append("<h3>Errors</h3><ul>" + "".join(f'<li class="bad">{_e(x)}</li>' for x in errors) + "</ul>")
    if d.scheduler is None and d.scheduler_note:
        parts.append(_none(f"Cylinders shut and unacknowledged commands are not shown: {d.scheduler_note}."))
    if not any(p for p in parts if not p.startswith('<p class="none">')):
        return _none("No faults: no valve went down or was restarted, no event was lost, refused, skipped or dropped, "
                     "no message was refused, no process reported an error.") + "".join(parts)
    return "".join(parts)


def _gas(d: RunData, pv_png: bytes | None) -> str:
    from .summary import demand_line, gas_table

    g = d.summary.gas
    if g is None or not g.run:
        return _none(f"Gas exchange was not run: {g.why if g is not None and g.why else 'the summary has no gas-exchange results'}.")
    body = (f"<p>{g.cycles} cylinder cycles integrated, {g.settled_cycles} settled (the first {g.warmup_cycles} windows of each "
            f"cylinder are warm-up), {g.skipped_windows} window(s) skipped; load controlled by {_e(g.load_control or '-')}.</p>")
    t = gas_table(d.summary_raw)
    body += rich_table_html(t) if t is not None else _none("No settled cycle in any speed band.")
    if (line := demand_line(d.summary_raw)) is not None:
        body += f"<p>{_e(line)}.</p>"
    if g.by_cylinder:
        rows = [(c, f.cycles, _num(f.volumetric_efficiency, 3), _num(f.residual_fraction, 3), _num(f.trapped_air_mg, 1), _num(f.imep_gross_bar),
                 _num(f.imep_net_bar), _num(f.pmep_bar, 3), _num(f.peak_pressure_max_bar, 1), _num(f.effective_compression_ratio))
                for c, f in sorted(g.by_cylinder.items(), key=lambda cf: int(cf[0]) if cf[0].isdigit() else 0)]
        body += _table(["cylinder", "cycles", "vol. eff.", "residual", "air (mg)", "IMEP gross (bar)", "IMEP net (bar)", "PMEP (bar)",
                        "p max (bar)", "eff. CR"], rows, numeric=[True] * 10, caption="gas exchange by cylinder (mean of settled cycles)")
    body += _img(pv_png, "p-V loops, one settled cycle per speed band") if pv_png else _none(f"No p-V figure: {d.pv_note}.")
    return body


_STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1200px;padding:0 1em;color:#222}
h1{font-size:1.5em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}h3{font-size:1.05em;margin-top:1.2em}
nav a{margin-right:1em}table{border-collapse:collapse;margin:.6em 0;font-size:.88em}caption{text-align:left;font-weight:600;padding:.3em 0}
th,td{border:1px solid #ddd;padding:.25em .55em;vertical-align:top}th{background:#f3f3f3}td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
.bad{color:#c00;font-weight:600}.none{color:#555;font-style:italic}.meta{color:#666;font-size:.85em}img{max-width:100%;height:auto;display:block;margin:.6em 0}
figcaption,.caption{color:#555;font-size:.85em}ul{margin:.2em 0;padding-left:1.2em}
"""


def render_report(d: RunData) -> str:
    """The page (a complete HTML document) for the run read by :func:`load_run`."""
    from camless import __version__

    from .summary import speed_table, valve_table

    s = d.summary
    timing_png = timing_figure(s.events)
    executed = sum(1 for reps in s.events.values() for r in reps if r.executed)
    picks = pick_lift_events(s.events, [b.engine_speed_rpm for b in s.by_speed])
    lift_png, captions = lift_figure(picks, d.lifts, d.phases_deg) if d.lifts else (None, [])
    pv_png = pv_figure(d.pv_loops)

    body = {
        "identity": _identity(d),
        "valves": rich_table_html(valve_table(d.summary_raw)) if s.valves else _none("The summary lists no valve."),
        "speeds": rich_table_html(speed_table(d.summary_raw)) if s.by_speed else _none("No event was executed: no speed band to show."),
        "timing": _img(timing_png, "timing error and seating velocity against engine speed")
        + f"<p class=caption>One point per executed event ({executed} of them), read where the lift passes "
        f"{TIMING_LIFT_M * 1e3:g} mm; the grey band is the aim, within {TIMING_AIM_DEG:g} crank degree.</p>" if timing_png
        else _none("No executed event has a timing to show."),
        "lift": (_img(lift_png, "valve lift against cylinder-local crank angle, one panel per speed band")
                 + "<p class=caption>Each valve's event nearest the middle of the band; the dashed line is the commanded "
                 "lift between the commanded 1 mm angles. " + "<br>".join(_e(c) for c in captions) + "</p>"
                 if lift_png else _none(f"No lift figure: {d.lift_note or 'no executed event in any speed band'}."))
        + (_none(d.lift_note) if lift_png and d.lift_note else ""),
        "strategies": _strategies(d),
        "faults": _faults(d),
        "gas": _gas(d, pv_png),
    }
    title = f"camless run {s.scenario or ''}: {s.run_id}"
    generated = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    toc = " ".join(f'<a href="#{a}">{_e(t)}</a>' for a, t in SECTIONS)
    sections = "\n".join(_section(a, t, body[a]) for a, t in SECTIONS)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f'<meta http-equiv="Content-Security-Policy" content="{CONTENT_SECURITY_POLICY}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<meta name=\"generator\" content=\"camless {_e(__version__)}\">"
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
        f"<h1>{_e(title)}</h1><p class=meta>{_e(s.simulated_s)} s of engine time, {_e(s.valve_count)} valves, {_e(s.mode or '-')}, "
        f"{_e(s.status)}. Report made {generated} by camless {_e(__version__)}.</p>\n<nav>{toc}</nav>\n{sections}\n</body></html>\n"
    )


def write_report(run_dir: Path, out: Path | None = None) -> Path:
    """Read RUN_DIR and write its page to ``out`` (default RUN_DIR/report.html); returns the path.

    Raises :class:`ReportError` (see :func:`load_run`), or when ``out`` cannot be written.
    """
    if out is not None:  # said before the run is read: a wrong --out costs nothing
        out = Path(out)
        if out.is_dir():
            raise ReportError(f"--out {out}: is a folder; give the file to write, e.g. {out / 'report.html'}")
        if not out.parent.is_dir():
            raise ReportError(f"--out {out}: its folder {out.parent} does not exist")
    data = load_run(run_dir)
    out = out if out is not None else data.run_dir / "report.html"
    page = render_report(data)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(page, encoding="utf-8")
        tmp.replace(out)  # a reader never sees half a page
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ReportError(f"{out}: cannot be written ({err})") from None
    return out

