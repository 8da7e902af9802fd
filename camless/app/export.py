"""A run's recording in the formats engine engineers' tools read: MDF4, Parquet and CSV.

``export_run(RUN_DIR, "mdf4" | "parquet" | "csv")`` reads the run's merged recording (``run.rrd``,
which must be whole: a file cut short is refused) and, when it is there, the run's ``summary.json``
(the per-event figures), and writes them into ``RUN_DIR/export/<format>/`` (or ``out``). A ``.rrd``
path works as well: ``DIR/run.rrd`` is read as the run ``DIR``; any other ``.rrd`` (``paper.rrd``)
gives its recording alone.

What is exported, in every format (docs/architecture.md, "Export", has the layouts):

- every scalar series of the recording, with the instants it was recorded at (``t_s``, the
  ``sim_time`` timeline) and the absolute crank angle of each (``crank_angle_deg``, the
  ``crank_angle`` timeline), values as recorded (float64). Series are grouped by where they live:
  a valve (``cyl/1/intake/0/*`` -> ``c1-intake-0``), ``engine/*`` -> ``engine``, ``cyl/1/*`` ->
  ``cyl1``, ``cyl/1/gas/cycle/*`` -> ``cyl1.gas.cycle``, ``strategy/*`` -> ``strategy``; a name is the
  entity path below the valve or cylinder with ``.`` for ``/``. Nothing assumes a common grid: each
  series keeps its own instants, which may be irregular and differ from its neighbours';
- where the cylinder's phase is known (below), two derived columns for every row of a cylinder's or
  valve's series: ``cycle`` (the cylinder's cycle number) and ``cylinder_crank_angle_deg``
  (cylinder-local, 0 = firing TDC, [0, 720)), so lift can be read against crank angle;
- ``events``: one row per valve event from ``summary.json`` (every field of the actuator's event
  report), at the instant and absolute angle of its commanded opening;
- ``log``: every text log line of the recording (valve events, strategy changes, faults).

A unit goes with every quantity: in the name for Parquet and CSV columns (``lift_m``,
``velocity_m_s``, ``t_s``), in the unit field for MDF4 channels (``m``, ``m/s``, ``s``; ``-`` for a
dimensionless one). The unit is read from the name's suffix (:func:`unit_of`); a name with none it
knows is exported with an empty unit and named in :attr:`ExportResult.warnings`.

The cylinders' phases are not in the run folder (summary.json names the scenario, not its firing
order), and an event report gives cylinder-local angles only. They are recovered from the recording:
a cylinder's phase is one of ``j * 720 / n`` (engine/firing.py), and the right one is where
the valves' recorded lift passes 1 mm at the event reports' achieved angles (that is how the
actuator reads them). A cylinder none of whose events achieved an angle, or whose lift does not
match any phase, gets no derived columns and its events no instant (then ``t_s`` is null and the
event is not in the MDF4 file; a warning says so).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from camless.runtime.keys import parse_valve_name
from camless.runtime.messages import EventReport
from camless.runtime.recording import RecordingContents, RecordingUnreadable, read_recording
from engine.firing import CYCLE_DEG, cycle_start_abs_deg, local_angle_deg
from scheduler.events import event_angles_abs

__all__ = [
    "FORMATS",
    "Column",
    "ExportError",
    "ExportFormat",
    "ExportResult",
    "RunExport",
    "Table",
    "export_run",
    "load_run_export",
    "mdf_groups",
    "resolve_input",
    "tables",
    "unit_of",
    "write_csv",
    "write_mdf4",
    "write_parquet",
]

ExportFormat = Literal["mdf4", "parquet", "csv"]
FORMATS: tuple[str, ...] = get_args(ExportFormat)

MANIFEST = "manifest.json"
_MANIFEST_KIND = "camless export"  # marks a folder this module wrote (and may replace)

T_COLUMN = "t_s"
CRANK_COLUMN = "crank_angle_deg"
CYCLE_COLUMN = "cycle"
LOCAL_COLUMN = "cylinder_crank_angle_deg"
_INDEX_NAMES = (T_COLUMN, CRANK_COLUMN, CYCLE_COLUMN, LOCAL_COLUMN)

# Valve timing is read where the lift passes 1 mm (valve_actuator.control.drive.TIMING_LIFT_M, held equal by a
# test: importing that module would load the actuator's compiled kernels into the exporter).
TIMING_LIFT_M = 1e-3  # m

# The phase whose recorded lift passes closest to 1 mm at the reported angles is the cylinder's; it
# must pass within this of 1 mm (median over the events). In the default scenario's run the right phase
# passes within 1 um (median; 6 um at worst: interpolation between samples 0.1 ms apart), each wrong one
# 1 mm or more off (it reads a shut or a wide-open valve).
PHASE_MATCH_TOL_M = 0.25e-3  # m, a quarter of the 1 mm being matched

DIMENSIONLESS = "-"
# Unit suffixes of the project's names (longest first, so `_m_s` wins over `_s`), as MDF4 unit strings.
_SUFFIX_UNITS: tuple[tuple[str, str], ...] = tuple(sorted({
    "_m_s2": "m/s^2", "_m_s": "m/s", "_rad_s": "rad/s", "_m3": "m^3", "_cm3": "cm^3", "_mm": "mm", "_m": "m",
    "_ms": "ms", "_s": "s", "_deg": "deg", "_rad": "rad", "_rpm": "rpm", "_Hz": "Hz",
    "_V": "V", "_A": "A", "_C": "C", "_F": "F", "_J": "J", "_W": "W", "_N": "N", "_Nm": "N*m",
    "_Pa": "Pa", "_kPa": "kPa", "_bar": "bar", "_K": "K", "_kg": "kg", "_g": "g", "_mg": "mg",
}.items(), key=lambda kv: -len(kv[0])))
_DIMENSIONLESS_NAMES = frozenset({
    "load", "clutch", "version", "cycle", "strategy_version", "cylinder", "index", "incarnation", "events",
})
_DIMENSIONLESS_SUFFIXES = ("_fraction", "_ratio", "_efficiency", "_count", "_cycle")  # gas_window_cycle: an index
_TEXT_UNIT = ""  # a text channel (status, note, log line) has no unit


class ExportError(ValueError):
    """Bad input (no recording, a recording cut short, a summary that does not fit, an output in the way):
    nothing was written."""


def unit_of(name: str) -> str | None:
    """The unit of a name that ends in it (``lift_m`` -> ``m``, ``velocity_m_s`` -> ``m/s``), ``-`` for a
    dimensionless one (``load``, ``volumetric_efficiency``), None when the name carries no unit known here."""
    if name in _DIMENSIONLESS_NAMES or name.endswith(_DIMENSIONLESS_SUFFIXES):
        return DIMENSIONLESS
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix) and len(name) > len(suffix):
            return unit
    return None


# --- what is exported ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Column:
    """One column of a table (one channel of an MDF4 group).

    ``values`` is float64, int64 or a list-like of str (``dtype=object``); ``valid`` is False on a row
    where the column has no value (an outer join of series recorded at other instants, an event field
    the report left out), or None when every row has one. ``source`` says where it comes from: an
    entity path of the recording, ``timeline sim_time``, ``summary.json events``, ``derived: ...``.
    """

    name: str
    unit: str
    values: np.ndarray
    source: str
    valid: np.ndarray | None = None

    def is_text(self) -> bool:
        return self.values.dtype == object


@dataclass(frozen=True)
class Table:
    """Rows at instants: ``columns[0]`` is ``t_s`` (s, float64, never null except for an event of a cylinder
    whose phase is unknown). ``name`` is the file name (Parquet, CSV) or the group's acquisition name (MDF4)."""

    name: str
    comment: str
    columns: list[Column]

    @property
    def rows(self) -> int:
        return int(len(self.columns[0].values))


@dataclass(frozen=True)
class _Series:
    """One recorded series: an entity (or one series of a k-series entity) with its own instants."""

    entity: str
    name: str
    unit: str | None
    t_ns: np.ndarray
    crank_deg: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class _Source:
    """Series that live under one entity path: a valve, the engine, a cylinder, its gas exchange..."""

    name: str
    path: str
    cylinder: int | None
    series: list[_Series]


class _SummaryEvents(BaseModel):
    """The part of summary.json that is exported; the rest of that document is the summary's business
    (camless/app/summary.py) and grows with it, so other keys are left alone, not refused."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    run_id: str
    events: dict[str, list[EventReport]]
    engine: dict = {}  # cylinders, firing_order, cylinder_phase_deg (runs made before it was written have none)

    @field_validator("events")
    @classmethod
    def _valve_names(cls, events: dict[str, list[EventReport]]) -> dict[str, list[EventReport]]:
        for name in events:
            parse_valve_name(name)  # a ValueError names the bad key
        return events


@dataclass(frozen=True)
class RunExport:
    """A run's recording and events, read and checked, ready to write in any format."""

    rrd: Path
    summary: Path | None
    recording_id: str
    sources: list[_Source]
    events: Table | None
    log: Table | None
    phases_deg: dict[int, float]
    warnings: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_run` wrote."""

    format: str
    out: Path
    files: list[Path]
    tables: int
    rows: int
    seconds: float
    warnings: list[str]


# --- input -----------------------------------------------------------------------------------------


def resolve_input(path: Path) -> tuple[Path, Path | None, Path]:
    """(recording, summary.json or None, the folder an export goes under by default) for a run folder
    or a ``.rrd`` path; :class:`ExportError` when there is no recording to read."""
    path = Path(path)
    if path.is_dir():
        rrd = path / "run.rrd"
        if not rrd.is_file():
            raise ExportError(f"{path}: no run.rrd in this folder (a run that stopped before merging its parts: "
                              f"`camless merge {path}` makes it)")
        base = path
    elif path.suffix == ".rrd":
        if not path.is_file():
            raise ExportError(f"{path}: no such file")
        rrd, base = path, path.parent
    elif path.exists():
        raise ExportError(f"{path}: neither a run folder nor a .rrd file")
    else:
        raise ExportError(f"{path}: no such run folder or .rrd file")
    summary = base / "summary.json" if rrd.name == "run.rrd" else None
    return rrd, (summary if summary is not None and summary.is_file() else None), base


def _read_summary(path: Path, recording_id: str) -> _SummaryEvents:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ExportError(f"{path}: not readable as JSON ({err})") from None
    try:
        summary = _SummaryEvents.model_validate(doc)
    except ValidationError as err:
        lines = [f"  {'.'.join(str(p) for p in e['loc']) or 'document'}: {e['msg']}" for e in err.errors()[:20]]
        raise ExportError(f"{path}: not a run summary with valve events ({err.error_count()} problem(s)):\n"
                          + "\n".join(lines)) from None
    if summary.run_id != recording_id:
        raise ExportError(f"{path} is the summary of run {summary.run_id!r}, but the recording is of {recording_id!r}")
    return summary


_VALVE_PATH = re.compile(r"^cyl/(?P<cyl>[0-9]+)/(?P<kind>intake|exhaust)/(?P<index>[0-9]+)(?:/(?P<rest>.+))?$")
_CYL_PATH = re.compile(r"^cyl/(?P<cyl>[0-9]+)(?:/(?P<rest>.+))?$")


def _source_of(parent: str) -> tuple[str, int | None]:
    """Table name and cylinder of the entities under ``parent`` (no leading slash)."""
    if m := _VALVE_PATH.match(parent):
        name = f"c{m['cyl']}-{m['kind']}-{m['index']}"
        return name + (f".{m['rest'].replace('/', '.')}" if m["rest"] else ""), int(m["cyl"])
    if m := _CYL_PATH.match(parent):
        return f"cyl{m['cyl']}" + (f".{m['rest'].replace('/', '.')}" if m["rest"] else ""), int(m["cyl"])
    return (parent.replace("/", ".") or "recording"), None


def _sources(rec: RecordingContents) -> list[_Source]:
    by_parent: dict[str, list[_Series]] = {}
    for entity in sorted(rec.scalars, key=_natural):
        rows = rec.scalars[entity]
        parent, _, leaf = entity.strip("/").rpartition("/")
        values = rows.values
        if values.ndim == 1:
            names, columns = [leaf], [values]
        else:
            k = values.shape[1]
            given = list(rows.names)
            names = given if len(given) == k and len(set(given)) == k else [f"{leaf}_{j}" for j in range(k)]
            columns = [values[:, j] for j in range(k)]
        for name, v in zip(names, columns, strict=True):
            by_parent.setdefault(parent, []).append(
                _Series(entity, name, unit_of(name), rows.t_ns, rows.crank_angle_deg, np.ascontiguousarray(v, dtype=np.float64)))
    out = []
    for parent, series in by_parent.items():
        name, cyl = _source_of(parent)
        used: set[str] = set()
        renamed = []
        for s in series:
            col = s.name
            if col in _INDEX_NAMES:  # engine/crank_angle_deg: the series beside the timeline of the same name
                col = f"{re.sub(r'[^A-Za-z0-9]+', '_', name)}_{col}"
            base, j = col, 2
            while col in used:
                col, j = f"{base}_{j}", j + 1
            used.add(col)
            renamed.append(_Series(s.entity, col, s.unit, s.t_ns, s.crank_deg, s.values))
        out.append(_Source(name, "/" + parent, cyl, renamed))
    return sorted(out, key=lambda s: _natural(s.name))


def _natural(text: str) -> list:
    """Sort key putting cyl/2 before cyl/10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"([0-9]+)", text)]


# --- cylinder phases and event instants ------------------------------------------------------------


def _crank_map(rec: RecordingContents) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, absolute crank deg) at every instant the recording has both, sorted: the crank's course."""
    ts, cs = [], []
    for rows in rec.scalars.values():
        ok = np.isfinite(rows.crank_angle_deg)
        ts.append(rows.t_ns[ok])
        cs.append(rows.crank_angle_deg[ok])
    if not ts or not sum(len(t) for t in ts):
        return np.empty(0), np.empty(0)
    t_ns, first = np.unique(np.concatenate(ts), return_index=True)
    return t_ns / 1e9, np.concatenate(cs)[first]


def _time_at(angle_deg: np.ndarray, crank_t_s: np.ndarray, crank_deg: np.ndarray) -> np.ndarray:
    """Instant of each absolute crank angle, linear between recorded instants and beyond the ends."""
    angle_deg = np.asarray(angle_deg, dtype=float)
    if crank_deg.size < 2 or crank_deg[-1] <= crank_deg[0]:
        return np.full(angle_deg.shape, np.nan)
    t = np.interp(angle_deg, crank_deg, crank_t_s)
    lo, hi = angle_deg < crank_deg[0], angle_deg > crank_deg[-1]
    # beyond the recording: at the speed of its first (last) recorded interval with motion
    i = int(np.argmax(np.diff(crank_deg) > 0))
    j = len(crank_deg) - 2 - int(np.argmax(np.diff(crank_deg)[::-1] > 0))
    rate0 = (crank_deg[i + 1] - crank_deg[i]) / (crank_t_s[i + 1] - crank_t_s[i])
    rate1 = (crank_deg[j + 1] - crank_deg[j]) / (crank_t_s[j + 1] - crank_t_s[j])
    t[lo] = crank_t_s[0] + (angle_deg[lo] - crank_deg[0]) / rate0
    t[hi] = crank_t_s[-1] + (angle_deg[hi] - crank_deg[-1]) / rate1
    return t


def _infer_phases(rec: RecordingContents, summary: _SummaryEvents | None, n_cylinders: int) -> tuple[dict[int, float], list[str]]:
    """Each cylinder's phase (deg): the ``j * 720 / n`` at which its valves' recorded lift passes 1 mm at
    the achieved open and close angles of their event reports."""
    if summary is None or n_cylinders < 1:
        return {}, []
    candidates = np.arange(n_cylinders) * CYCLE_DEG / n_cylinders
    errors: dict[int, list[np.ndarray]] = {}
    for valve, reports in summary.events.items():
        cyl, kind, index = parse_valve_name(valve)
        rows = rec.scalars.get(f"/cyl/{cyl}/{kind}/{index}/lift_m")
        if rows is None or rows.values.ndim != 1:
            continue
        ok = np.isfinite(rows.crank_angle_deg)
        crank, lift = rows.crank_angle_deg[ok], rows.values[ok]
        if crank.size < 2:
            continue
        # the 1 mm crossings' absolute angles at phase 0; a phase shifts them all
        at_zero = np.array([a for r in reports if r.achieved_open_local_deg is not None and r.achieved_close_local_deg is not None
                            for a in event_angles_abs(cycle_start_abs_deg(r.cycle, 0.0), r.achieved_open_local_deg,
                                                      r.achieved_close_local_deg)])
        if not at_zero.size:
            continue
        per_candidate = []
        for phase in candidates:
            a = at_zero + phase
            err = np.abs(np.interp(a, crank, lift) - TIMING_LIFT_M)
            # an event the recording does not cover cannot be where this phase puts it: a full miss
            err[(a < crank[0]) | (a > crank[-1])] = TIMING_LIFT_M
            per_candidate.append(err)
        errors.setdefault(cyl, []).append(per_candidate)
    phases, warnings = {}, []
    for cyl in range(1, n_cylinders + 1):
        if cyl not in errors:
            continue
        medians = [float(np.median(np.concatenate([v[j] for v in errors[cyl]]))) for j in range(len(candidates))]
        best = int(np.argmin(medians))
        if medians[best] <= PHASE_MATCH_TOL_M:
            phases[cyl] = float(candidates[best])
        else:
            warnings.append(f"cylinder {cyl}: its recorded lift passes 1 mm at the reported angles at no phase "
                            f"(best {medians[best] * 1e3:.2f} mm off at {candidates[best]:g} deg): no cylinder angle, "
                            "no event instants")
    return phases, warnings


# --- tables ----------------------------------------------------------------------------------------


def _event_table(summary: _SummaryEvents, phases: dict[int, float], crank_t_s: np.ndarray, crank_deg: np.ndarray) -> tuple[Table, list[str]]:
    rows: list[tuple[str, int, str, int, EventReport]] = []
    warnings = []
    for valve, reports in summary.events.items():
        cyl, kind, index = parse_valve_name(valve)
        if cyl not in phases and reports:
            warnings.append(f"{valve}: {len(reports)} event(s) without an instant (cylinder {cyl}'s phase is unknown)")
        rows += [(valve, cyl, kind, index, r) for r in reports]
    angles = np.array([cycle_start_abs_deg(r.cycle, phases[c]) + r.commanded_open_local_deg if c in phases else np.nan
                       for _v, c, _k, _i, r in rows], dtype=float)
    t = _time_at(angles, crank_t_s, crank_deg)
    # in time order (events of a cylinder without an instant last), then by valve and cycle
    order = sorted(range(len(rows)), key=lambda i: (bool(np.isnan(t[i])), 0.0 if np.isnan(t[i]) else t[i], _natural(rows[i][0]), rows[i][4].cycle))
    rows, t, angles = [rows[i] for i in order], t[order], angles[order]
    src = "summary.json events"
    columns = [
        Column(T_COLUMN, "s", t, "derived: the instant of the commanded opening", _valid(t)),
        Column(CRANK_COLUMN, "deg", angles, "derived: absolute crank angle of the commanded opening", _valid(angles)),
        Column("valve", _TEXT_UNIT, np.array([r[0] for r in rows], dtype=object), src),
        Column("cylinder", DIMENSIONLESS, np.array([r[1] for r in rows], dtype=np.int64), src),
        Column("kind", _TEXT_UNIT, np.array([r[2] for r in rows], dtype=object), src),
        Column("index", DIMENSIONLESS, np.array([r[3] for r in rows], dtype=np.int64), src),
    ]
    columns += [_event_column(name, [getattr(r[4], name) for r in rows], src) for name in EventReport.model_fields]
    return Table("events", "one row per valve event (summary.json), at its commanded opening", columns), warnings


def _valid(values: np.ndarray) -> np.ndarray | None:
    ok = np.isfinite(values)
    return None if ok.all() else ok


def _event_column(name: str, vals: list, src: str) -> Column:
    present = [v for v in vals if v is not None]
    if present and all(isinstance(v, list) for v in present):
        return Column(name, _TEXT_UNIT, np.array([",".join(v) if v is not None else "" for v in vals], dtype=object), src)
    if present and all(isinstance(v, str) for v in present):
        return Column(name, _TEXT_UNIT, np.array([v or "" for v in vals], dtype=object), src)
    ok = np.array([v is not None for v in vals], dtype=bool)
    unit = unit_of(name)
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return Column(name, unit or "", np.array([v if v is not None else 0 for v in vals], dtype=np.int64), src,
                      None if ok.all() else ok)
    return Column(name, unit or "", np.array([float(v) if v is not None else np.nan for v in vals], dtype=np.float64), src,
                  None if ok.all() else ok)


def _log_table(rec: RecordingContents) -> Table | None:
    if not rec.texts:
        return None
    t_ns, crank, ents, levels, texts = [], [], [], [], []
    for entity in sorted(rec.texts, key=_natural):
        rows = rec.texts[entity]
        t_ns.append(rows.t_ns)
        crank.append(rows.crank_angle_deg)
        ents.extend([entity] * len(rows.texts))
        levels.extend(rows.levels)
        texts.extend(rows.texts)
    t_all = np.concatenate(t_ns)
    order = np.argsort(t_all, kind="stable")
    c = np.concatenate(crank)[order]
    obj = lambda xs: np.array([xs[i] for i in order], dtype=object)  # noqa: E731
    return Table("log", "every text log line of the recording (valve events, strategy changes, faults)", [
        Column(T_COLUMN, "s", t_all[order] / 1e9, "timeline sim_time"),
        Column(CRANK_COLUMN, "deg", c, "timeline crank_angle", _valid(c)),
        Column("entity", _TEXT_UNIT, obj(ents), "entity path of the line"),
        Column("level", _TEXT_UNIT, obj(levels), "TextLog level"),
        Column("text", _TEXT_UNIT, obj(texts), "TextLog text"),
    ])


def _index_columns(t_ns: np.ndarray, crank: np.ndarray, phase: float | None, what: str) -> list[Column]:
    cols = [Column(T_COLUMN, "s", t_ns / 1e9, "timeline sim_time"),
            Column(CRANK_COLUMN, "deg", crank, "timeline crank_angle (absolute crank angle)", _valid(crank))]
    if phase is not None and crank.size and np.isfinite(crank).all():
        local = np.asarray(local_angle_deg(crank, phase), dtype=np.float64)
        cycle = np.rint((crank - local - phase) / CYCLE_DEG).astype(np.int64)
        cols += [Column(CYCLE_COLUMN, DIMENSIONLESS, cycle, f"derived: {what}'s cycle (phase {phase:g} deg)"),
                 Column(LOCAL_COLUMN, "deg", local, f"derived: {what}-local crank angle, 0 = firing TDC")]
    return cols


def _series_column(s: _Series, values: np.ndarray, valid: np.ndarray | None) -> Column:
    return Column(s.name, s.unit if s.unit is not None else "", values, s.entity, valid)


def _source_comment(src: _Source, part: str = "") -> str:
    what = f"valve {src.name.split('.')[0]}" if _VALVE_PATH.match(src.path.strip("/")) else src.name
    return f"{what}: the recording's {src.path}/* series{part}"


def _joined(src: _Source, phase: float | None) -> Table:
    """The source's series on the union of their instants (a row per instant; a series recorded at the same
    instant twice gives two rows): a column is null on a row where its series has no sample."""
    keys = []
    for s in src.series:
        occ = _occurrence(s.t_ns)
        keys.append(np.column_stack([s.t_ns, occ]))
    same = all(len(k) == len(keys[0]) and np.array_equal(k, keys[0]) for k in keys)
    if same:
        first = src.series[0]
        crank = first.crank_deg
        cols = [_series_column(s, s.values, None) for s in src.series]
        return Table(src.name, _source_comment(src), _index_columns(first.t_ns, crank, phase, _what(src)) + cols)
    union, inverse = np.unique(np.concatenate(keys), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = len(union)
    crank = np.full(n, np.nan)
    cols, start = [], 0
    for s in src.series:
        pos = inverse[start:start + len(s.t_ns)]
        start += len(s.t_ns)
        v = np.full(n, np.nan)
        v[pos] = s.values
        ok = np.zeros(n, dtype=bool)
        ok[pos] = True
        fill = pos[np.isnan(crank[pos])]
        crank[fill] = s.crank_deg[np.isnan(crank[pos])]
        cols.append(_series_column(s, v, ok))
    return Table(src.name, _source_comment(src, " on the union of their instants (null where a series has no sample)"),
                 _index_columns(union[:, 0].astype(np.int64), crank, phase, _what(src)) + cols)


def _what(src: _Source) -> str:
    return f"cylinder {src.cylinder}"


def _occurrence(t_ns: np.ndarray) -> np.ndarray:
    """0 for an instant's first row, 1 for its second...: rows at one instant (two windows meeting) kept apart."""
    if not len(t_ns):
        return np.zeros(0, dtype=np.int64)
    new = np.r_[True, t_ns[1:] != t_ns[:-1]]
    run_start = np.maximum.accumulate(np.where(new, np.arange(len(t_ns)), 0))
    return (np.arange(len(t_ns)) - run_start).astype(np.int64)


def tables(data: RunExport) -> list[Table]:
    """The Parquet and CSV layout: a table per source (its series joined on their instants), ``events``, ``log``."""
    out = [_joined(src, data.phases_deg.get(src.cylinder) if src.cylinder is not None else None) for src in data.sources]
    out += [t for t in (data.events, data.log) if t is not None]
    return out


def mdf_groups(data: RunExport) -> list[Table]:
    """The MDF4 layout: a channel group per source and time base (a source's series recorded at the same
    instants share a group, as each valve's do; series at other instants get a group of their own rather
    than values made up between samples), an ``events`` group per valve, and ``log``."""
    out = []
    for src in data.sources:
        phase = data.phases_deg.get(src.cylinder) if src.cylinder is not None else None
        bases: list[tuple[np.ndarray, np.ndarray, list[_Series]]] = []
        for s in src.series:
            for t_ns, crank, members in bases:
                if np.array_equal(t_ns, s.t_ns) and np.array_equal(crank, s.crank_deg, equal_nan=True):
                    members.append(s)
                    break
            else:
                bases.append((s.t_ns, s.crank_deg, [s]))
        for j, (t_ns, crank, members) in enumerate(bases):
            part = "" if len(bases) == 1 else f" (time base {j + 1} of {len(bases)}: {', '.join(m.name for m in members)})"
            cols = _index_columns(t_ns, crank, phase, _what(src)) + [_series_column(s, s.values, None) for s in members]
            out.append(Table(src.name, _source_comment(src, part), cols))
    if data.events is not None:
        ev = data.events
        by_name = {c.name: c for c in ev.columns}
        valves = by_name["valve"].values
        has_t = np.isfinite(by_name[T_COLUMN].values)
        for valve in sorted(dict.fromkeys(valves), key=_natural):
            rows = np.nonzero((valves == valve) & has_t)[0]
            if not rows.size:
                continue
            cols = [Column(c.name, c.unit, c.values[rows], c.source, None if c.valid is None else c.valid[rows])
                    for c in ev.columns if c.name not in ("valve", "cylinder", "kind", "index")]
            out.append(Table(f"events.{valve}", f"valve {valve}: one record per event (summary.json), at its commanded "
                             "opening; NaN where the report has no value", cols))
    if data.log is not None:
        out.append(data.log)
    return out


def load_run_export(path: Path) -> RunExport:
    """Read and check a run's recording and summary (:class:`ExportError` for bad input)."""
    rrd, summary_path, _base = resolve_input(path)
    try:
        rec = read_recording(rrd)
    except RecordingUnreadable as err:
        raise ExportError(str(err)) from None
    summary = _read_summary(summary_path, rec.recording_id) if summary_path is not None else None
    if not rec.scalars and summary is None:
        raise ExportError(f"{rrd}: the recording has no scalar series and there is no summary.json beside it: nothing to export")
    warnings = []
    if rec.skipped:
        left = sorted(rec.skipped.items(), key=lambda kv: _natural(kv[0]))
        warnings.append(f"{len(left)} entities left out (neither scalar series nor text logs): "
                        + "; ".join(f"{ent} ({why})" for ent, why in left[:6]) + (" ..." if len(left) > 6 else ""))
    if summary_path is None and rrd.name == "run.rrd":
        warnings.append(f"no summary.json beside {rrd}: no events table")
    sources = _sources(rec)
    unknown = sorted({s.entity for src in sources for s in src.series if s.unit is None}, key=_natural)
    if unknown:
        warnings.append(f"no unit known for {len(unknown)} series (exported with an empty unit): {', '.join(unknown[:10])}"
                        + (" ..." if len(unknown) > 10 else ""))
    cyls = [c for c in (src.cylinder for src in sources) if c is not None]
    if summary is not None:
        cyls += [parse_valve_name(v)[0] for v in summary.events]
    written = (summary.engine.get("cylinder_phase_deg") or {}) if summary is not None else {}
    if written:  # the run says where its cylinders fire
        phases = {int(c): float(p) for c, p in written.items()}
    else:  # an older run's summary does not: found from the recording
        phases, w = _infer_phases(rec, summary, max(cyls, default=0))
        warnings += w
    crank_t, crank_deg = _crank_map(rec)
    events = None
    if summary is not None:
        events, w = _event_table(summary, phases, crank_t, crank_deg)
        warnings += w
    return RunExport(rrd, summary_path, rec.recording_id, sources, events, _log_table(rec), phases, warnings)


# --- writers ---------------------------------------------------------------------------------------


def write_mdf4(data: RunExport, path: Path, *, compression: int = 2) -> Path:
    """One MDF 4.10 file: a channel group per :func:`mdf_groups` table, its master ``time`` (s) from ``t_s``.

    Channel names are the column names (``lift_m``, unit field ``m``); each channel's comment is its source
    (the entity path), each group's acquisition name is the table's name (``c1-intake-0``) and its
    comment says what it holds. Text columns are UTF-8 string channels. ``compression=2`` is transposed
    deflate, which MDF 4.10 readers support (asammdf falls back to it for 4.10 anyway).
    """
    from asammdf import MDF, Signal

    mdf = MDF(version="4.10")
    try:
        mdf.header.project = "camless"
        mdf.header.subject = data.recording_id
        mdf.header.description = f"camless run {data.recording_id}, exported from {data.rrd.name}"
        for table in mdf_groups(data):
            t = table.columns[0].values
            signals = []
            for c in table.columns[1:]:
                if c.is_text():
                    samples = np.array([s.encode("utf-8") for s in c.values], dtype=np.bytes_) if len(c.values) else np.array([], dtype="S1")
                else:
                    samples = c.values
                signals.append(Signal(samples, t, name=c.name, unit=c.unit, comment=c.source,
                                      encoding="utf-8" if c.is_text() else None))
            if signals:
                mdf.append(signals, acq_name=table.name, comment=table.comment)
        mdf.save(path, overwrite=True, compression=compression)
    finally:
        mdf.close()
    return Path(path)


def _arrow(table: Table, *, with_units: bool):
    import pyarrow as pa

    fields, arrays = [], []
    for c in table.columns:
        mask = None if c.valid is None else ~c.valid
        if c.is_text():
            arr = pa.array(list(c.values), type=pa.string())
        else:
            arr = pa.array(c.values, mask=mask)
        meta = {"unit": c.unit, "source": c.source} if with_units else None
        fields.append(pa.field(c.name, arr.type, metadata=meta))
        arrays.append(arr)
    meta = {"camless.table": table.name, "camless.comment": table.comment} if with_units else None
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta))


def write_parquet(data: RunExport, folder: Path) -> list[Path]:
    """A Parquet file per :func:`tables` table, ``<name>.parquet``; each field's metadata holds ``unit`` and ``source``."""
    import pyarrow.parquet as pq

    out = []
    for table in tables(data):
        p = Path(folder) / f"{table.name}.parquet"
        pq.write_table(_arrow(table, with_units=True), p)
        out.append(p)
    return out


def write_csv(data: RunExport, folder: Path) -> list[Path]:
    """A CSV file per :func:`tables` table, ``<name>.csv``: a header row of the column names (each with its
    unit), floats in the shortest form that reads back to the same float64, an empty cell for no value."""
    import pyarrow.csv as pcsv

    out = []
    opts = pcsv.WriteOptions(include_header=True, quoting_style="needed")
    for table in tables(data):
        p = Path(folder) / f"{table.name}.csv"
        pcsv.write_csv(_arrow(table, with_units=False), p, write_options=opts)
        out.append(p)
    return out


def _manifest(data: RunExport, fmt: str, written: Sequence[tuple[Path, Table]]) -> dict:
    return {
        "kind": _MANIFEST_KIND,
        "format": fmt,
        "run_id": data.recording_id,
        "recording": str(data.rrd),
        "summary": str(data.summary) if data.summary else None,
        "cylinder_phases_deg": {str(k): v for k, v in sorted(data.phases_deg.items())},
        "warnings": data.warnings,
        "tables": [{"name": t.name, "file": p.name, "rows": t.rows, "comment": t.comment,
                    "columns": [{"name": c.name, "unit": c.unit, "source": c.source} for c in t.columns]}
                   for p, t in written],
    }


def _check_target(out: Path, fmt: str) -> None:
    """Refuse an output that is not ours to replace (before anything is read or written)."""
    if fmt == "mdf4" and out.suffix.lower() in (".mf4", ".mdf"):
        if out.is_dir():
            raise ExportError(f"--out {out}: a folder, not an MDF4 file")
        if not out.parent.is_dir():
            raise ExportError(f"--out {out}: no folder {out.parent}")
        return
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out}: a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not _is_export(out):
        raise ExportError(f"--out {out}: the folder holds other files (an export goes into an empty folder, or replaces an earlier export)")


def _is_export(folder: Path) -> bool:
    try:
        return json.loads((folder / MANIFEST).read_text()).get("kind") == _MANIFEST_KIND
    except (OSError, ValueError, AttributeError):
        return False


def export_run(path: Path, to: ExportFormat, out: Path | None = None) -> ExportResult:
    """Export a run (a folder, or a ``.rrd``) to ``to``; :class:`ExportError` for bad input, nothing written then.

    ``out``: a folder (default ``<run folder>/export/<to>/``; an earlier export there is replaced), or for
    MDF4 also a ``.mf4`` file. The files are written into a temporary folder beside it and moved in
    place at the end, so an export that fails leaves what was there before.
    """
    t0 = time.perf_counter()
    if to not in FORMATS:
        raise ExportError(f"--to {to!r}: one of {', '.join(FORMATS)}")
    _rrd, _summary, base = resolve_input(path)
    out = Path(out) if out is not None else base / "export" / to
    _check_target(out, to)
    data = load_run_export(path)
    single_file = to == "mdf4" and out.suffix.lower() in (".mf4", ".mdf")
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        if to == "mdf4":
            mf4 = write_mdf4(data, tmp / (out.name if single_file else f"{data.rrd.stem}.mf4"))
            groups = mdf_groups(data)
            written = [(mf4, g) for g in groups]
            files, n_tables, n_rows = [mf4], len(groups), sum(g.rows for g in groups)
        else:
            tabs = tables(data)
            files = (write_parquet if to == "parquet" else write_csv)(data, tmp)
            written = list(zip(files, tabs, strict=True))
            n_tables, n_rows = len(tabs), sum(t.rows for t in tabs)
        if single_file:
            os.replace(files[0], out)
            files = [out]
        else:
            (tmp / MANIFEST).write_text(json.dumps(_manifest(data, to, written), indent=1))
            old = parent / f".{out.name}.old-{os.getpid()}"
            if out.exists():
                out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
            files = [out / f.name for f in files] + [out / MANIFEST]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return ExportResult(to, out, files, n_tables, n_rows, time.perf_counter() - t0, list(data.warnings))
