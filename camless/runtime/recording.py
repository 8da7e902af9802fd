"""Rerun recordings of simulation traces: the only module of the project that imports rerun.

A *trace set* is a ``dict[str, numpy.ndarray]`` of equal-length 1-D float arrays on one common
time base, with ``t_s`` (s) and ``crank_angle_deg`` (deg) as the two indexes and every other key
a signal whose name ends in its unit (``cam_valve_m``, ``pzt_v_a_V``, ``pzt_theta_g1_rad``).

``record_traces`` writes such a set to an ``.rrd`` file:

- every signal becomes one scalar-series entity, ``/<root>/<group>/<rest>`` where the group is the
  key's prefix before the first underscore when it is ``cam`` or ``pzt``
  (``pzt_v_a_V`` -> ``/paper/pzt/v_a_V``), otherwise ``/<root>/<key>``;
- each is sent in one ``send_columns`` batch on two timelines: ``sim_time`` (duration, whole ns,
  ``round(t_s * 1e9)`` given as ``timedelta64[ns]``) and ``crank_angle`` (sequence, integer millidegrees,
  ``round(crank_angle_deg * 1000)``: rerun sequence timelines are integers);
- a blueprint of time-series views (cam vs PZT valve and lifter, voltage, the small PZT strokes,
  gear rotation, ...) names only entities that were recorded; ``blueprint_view_paths`` reads it back
  from the file so a test can check that.

``read_scalars`` reads the series back (for tests and tools) with ``rerun.chunk.RrdReader``, all of
them or the entities asked for; ``read_line_strips`` reads 2-D line strips (a cylinder's p-V loops);
``recording_ids`` and ``is_complete`` (the file ends with its footer) check a file.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import warnings

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import ComponentSourceKind, VisualizerComponentMapping
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from .keys import cylinder_path
from .thinning import extrema, keep_linear, keep_linear_each

__all__ = [
    "INDEX_KEYS",
    "CYCLE_MDEG",
    "EVENT_FIGURES",
    "EVENT_SERIES",
    "FIGURES",
    "EVENT_VIEWS",
    "GAS_CYCLE_FIGURES",
    "GroupThinning",
    "LIFT_CURVE",
    "MARKS",
    "mark_path",
    "Timeline",
    "Tolerance",
    "PartRecorder",
    "VALVE_SIGNALS",
    "blueprint_view_paths",
    "check_tolerance",
    "MergeInterrupted",
    "merge_parts",
    "recorded_entities",
    "rerun_cli",
    "run_blueprint",
    "write_blueprint_part",
    "entity_path",
    "is_complete",
    "paper_blueprint",
    "read_line_strips",
    "read_scalars",
    "record_traces",
    "recording_ids",
    "tolerance_of",
]

Timeline = Literal["sim_time", "crank_angle"]

#: Trace keys used as timelines rather than logged as series.
INDEX_KEYS = ("t_s", "crank_angle_deg")

_GROUPS = ("cam", "pzt")
_SCALARS_COLUMN = "Scalars:scalars"
_STRIPS_COLUMN = "LineStrips2D:strips"
_NS_PER_S = 1_000_000_000
_MDEG_PER_DEG = 1000

# (view name, trace keys) of the paper blueprint, in display order.
_PAPER_VIEWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Valve lift: cam vs PZT (Fig. 18)", ("cam_valve_m", "pzt_valve_m")),
    ("Lifter: cam vs PZT (Fig. 17)", ("cam_lifter_m", "pzt_lifter_m")),
    ("Cam input lift (Fig. 11)", ("cam_lift_m",)),
    ("PZT voltage (Fig. 12)", ("pzt_v_a_V",)),
    (
        "Actuator, link and slider input (Figs. 13-15)",
        ("pzt_x_a_m", "pzt_x_m1_m", "pzt_x_ra_m"),
    ),
    ("Gear rotation (Fig. 16)", ("pzt_theta_g1_rad", "pzt_theta_g2_rad")),
    ("Rack displacement", ("pzt_x_c_m",)),
    ("Clutch command (+1 open, -1 close, 0 hold)", ("pzt_clutch",)),
)
_OTHER_VIEW = "Other traces"


def entity_path(trace_key: str, entity_root: str = "paper") -> str:
    """Rerun entity path of one trace, in rerun's canonical form with a leading slash.

    ``entity_path("pzt_v_a_V")`` is ``"/paper/pzt/v_a_V"``; a key without a ``cam_``/``pzt_`` prefix
    goes directly under the root: ``entity_path("engine_speed_rpm")`` is
    ``"/paper/engine_speed_rpm"``.
    """
    root = entity_root.strip("/")
    group, sep, rest = trace_key.partition("_")
    parts = [root, group, rest] if sep and group in _GROUPS and rest else [root, trace_key]
    return "/" + "/".join(p for p in parts if p)


def _validated(traces: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    missing = [k for k in INDEX_KEYS if k not in traces]
    if missing:
        raise KeyError(f"traces lack the index keys {missing}")
    out = {k: np.asarray(v, dtype=np.float64) for k, v in traces.items()}
    n = out["t_s"].shape
    bad = {k: v.shape for k, v in out.items() if v.ndim != 1 or v.shape != n}
    if bad:
        raise ValueError(f"every trace must be 1-D with the shape {n} of t_s; got {bad}")
    if n[0] == 0:
        raise ValueError("traces are empty")
    for k, v in out.items():
        if not np.all(np.isfinite(v)):
            raise ValueError(f"trace {k!r} has non-finite values")
    if np.any(np.diff(out["t_s"]) <= 0.0):
        raise ValueError("t_s must be strictly increasing")
    if np.any(np.diff(out["crank_angle_deg"]) < 0.0):
        raise ValueError(
            "crank_angle_deg must be non-decreasing (pass the unwrapped angle, monotonic across "
            "cycles, so the crank_angle timeline does not fold back)"
        )
    return out


def paper_blueprint(recorded_paths: Iterable[str], entity_root: str = "paper") -> rrb.Blueprint:
    """The blueprint of the paper study, naming only entities in ``recorded_paths``.

    A view whose entities are all absent is left out; recorded entities that no view names go into
    an ``"Other traces"`` view, so nothing recorded is hidden.
    """
    recorded = list(dict.fromkeys(recorded_paths))
    present = set(recorded)
    views = []
    shown: set[str] = set()
    for name, keys in _PAPER_VIEWS:
        paths = [p for p in (entity_path(k, entity_root) for k in keys) if p in present]
        if paths:
            views.append(_view(name, paths))
            shown.update(paths)
    others = [p for p in recorded if p not in shown]
    if others:
        views.append(_view(_OTHER_VIEW, others))
    return rrb.Blueprint(rrb.Grid(*views), rrb.TimePanel(timeline="sim_time"))


def _view(name: str, paths: list[str]) -> rrb.TimeSeriesView:
    # Absolute paths, no wildcards: a mid-path wildcard silently matches nothing in 0.41.
    return rrb.TimeSeriesView(name=name, origin="/", contents=paths)


def record_traces(
    path: Path,
    traces: Mapping[str, np.ndarray],
    *,
    app_id: str = "camless",
    recording_id: str | None = None,
    entity_root: str = "paper",
    blueprint: bool = True,
) -> Path:
    """Write ``traces`` to the ``.rrd`` file ``path`` and return the path.

    Uses its own ``rr.RecordingStream`` (never the global one), so it can be called any number of
    times in one process. ``recording_id=None`` lets rerun pick a random id; give the run's id so
    several files merge into one recording. The stream is disconnected before returning, which
    flushes it and writes the file footer.
    """
    data = _validated(traces)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    time_ns = np.round(data["t_s"] * _NS_PER_S).astype(np.int64)
    crank_mdeg = np.round(data["crank_angle_deg"] * _MDEG_PER_DEG).astype(np.int64)
    if np.any(np.diff(time_ns) <= 0):
        raise ValueError("t_s has samples closer than 1 ns: they collide on the sim_time timeline")

    keys = [k for k in data if k not in INDEX_KEYS]
    paths = [entity_path(k, entity_root) for k in keys]
    dupes = sorted({p for p in paths if paths.count(p) > 1})
    if dupes:
        raise ValueError(f"several trace keys map to the same entity paths {dupes}")

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    try:
        rec.save(path)
        indexes = [
            # A numeric duration array is read as seconds and truncated (not rounded) to ns by
            # `(duration * 1e9).astype("timedelta64[ns]")`: pass timedelta64[ns] for exact ticks.
            rr.TimeColumn("sim_time", duration=time_ns.astype("timedelta64[ns]")),
            rr.TimeColumn("crank_angle", sequence=crank_mdeg),
        ]
        for key, ent in zip(keys, paths, strict=True):
            rec.log(ent, rr.SeriesLines(names=key), static=True)
            rec.send_columns(ent, indexes=indexes, columns=rr.Scalars.columns(scalars=data[key]))
        if blueprint:
            rec.send_blueprint(paper_blueprint(paths, entity_root))
    finally:
        rec.disconnect()
    return path


def read_scalars(
    path: Path, *, timeline: Timeline = "sim_time", entities: Collection[str] | None = None
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scalar series of the first recording in an ``.rrd`` file.

    Returns ``{entity path: (index, values)}`` sorted by index, where the index is in seconds for
    ``timeline="sim_time"`` and in degrees for ``timeline="crank_angle"`` (integer millidegrees
    divided by 1000). ``values`` is 1-D for one series per entity, ``(N, k)`` for k series.
    Static data (series names, recording properties) is skipped. A per-event figure (a component
    ``figures:<name>`` of an entity E, :meth:`PartRecorder.figures`) is the series ``E/<name>``, of the
    rows that have it (not NaN). ``entities`` (paths with their leading slash, ``/cyl/1/intake/0/lift_m``) reads
    only those: decoding is what costs, so a tool that needs a few series of a long run skips the rest.
    """
    reader = RrdReader(Path(path))
    wanted = None if entities is None else {"/" + e.lstrip("/") for e in entities}
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        ent = chunk.entity_path
        figures = wanted is None or any(w.startswith(ent + "/") for w in wanted)
        if wanted is not None and ent not in wanted and not figures:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if timeline not in names:
            continue
        index = batch.column(timeline)
        if pa.types.is_duration(index.type):
            index = index.cast(pa.int64())
        index_np = np.asarray(index.to_numpy(zero_copy_only=False), dtype=np.int64)
        if _SCALARS_COLUMN in names and (wanted is None or ent in wanted):
            parts.setdefault(ent, []).append((index_np, _scalar_values(batch.column(_SCALARS_COLUMN))))
        for series, has, values in _figure_series(ent, batch):
            if wanted is None or series in wanted:
                parts.setdefault(series, []).append((index_np[has], values))

    scale = _NS_PER_S if timeline == "sim_time" else _MDEG_PER_DEG
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for ent, pieces in parts.items():
        index = np.concatenate([p[0] for p in pieces])
        values = np.concatenate([p[1] for p in pieces])
        order = np.argsort(index, kind="stable")
        out[ent] = (index[order] / scale, values[order])
    return out


def read_line_strips(
    path: Path, *, entities: Collection[str], timeline: Timeline = "sim_time"
) -> dict[str, list[tuple[float, np.ndarray]]]:
    """2-D line strips (``LineStrips2D``, e.g. a cylinder's p-V loop per cycle) of the given entities.

    Returns ``{entity path: [(index, points), ...]}`` sorted by index (seconds for ``sim_time``,
    degrees for ``crank_angle``), ``points`` an ``(n, 2)`` float array, one entry per strip.
    """
    reader = RrdReader(Path(path))
    wanted = {"/" + e.lstrip("/") for e in entities}
    out: dict[str, list[tuple[float, np.ndarray]]] = {}
    scale = _NS_PER_S if timeline == "sim_time" else _MDEG_PER_DEG
    for chunk in reader.stream():
        if chunk.is_static or chunk.entity_path not in wanted:
            continue
        batch = chunk.to_record_batch()
        if _STRIPS_COLUMN not in batch.schema.names or timeline not in batch.schema.names:
            continue
        index = batch.column(timeline)
        if pa.types.is_duration(index.type):
            index = index.cast(pa.int64())
        for i, strips in zip(index.to_pylist(), batch.column(_STRIPS_COLUMN).to_pylist(), strict=True):
            for strip in strips or []:
                out.setdefault(chunk.entity_path, []).append((i / scale, np.asarray(strip, dtype=np.float64).reshape(-1, 2)))
    for pieces in out.values():
        pieces.sort(key=lambda p: p[0])
    return out


def _figure_series(entity: str, batch: pa.RecordBatch) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(``<entity>/<name>``, rows that have it, its values) per ``figures:<name>`` component of a chunk; a NaN
    (the event has no such figure, :meth:`PartRecorder.figures`) is no sample."""
    out = []
    for col in batch.schema.names:
        if not col.startswith(FIGURES + ":"):
            continue
        values = _scalar_values(batch.column(col))
        has = ~np.isnan(values)
        out.append((f"{entity}/{col.split(':', 1)[1]}", has, values[has]))
    return out


def _scalar_values(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    lengths = column.value_lengths().to_numpy(zero_copy_only=False)
    flat = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    if lengths.size and np.all(lengths == 1):
        return flat
    if lengths.size and np.all(lengths == lengths[0]):
        return flat.reshape(lengths.size, int(lengths[0]))
    raise ValueError("scalar rows of unequal length (null or ragged rows) are not supported")


def blueprint_view_paths(path: Path) -> dict[str, list[str]]:
    """``{view name: entity paths in its contents}`` of the first blueprint stored in an ``.rrd``.

    Reads the blueprint back from the file, so a test sees what the viewer will see. Entity path
    filter expressions are returned as written (``record_traces`` writes plain absolute paths).
    """
    reader = RrdReader(Path(path))
    blueprints = reader.blueprints()
    if not blueprints:
        return {}
    view_names: dict[str, str] = {}
    contents: dict[str, list[str]] = {}
    for chunk in reader.stream(store=blueprints[0]):
        batch = chunk.to_record_batch()
        ent = chunk.entity_path.rstrip("/")
        if "ViewBlueprint:display_name" in batch.schema.names:
            view_names[ent] = _last_strings(batch.column("ViewBlueprint:display_name"))[0]
        if "ViewContents:query" in batch.schema.names and ent.endswith("/ViewContents"):
            view = ent.removesuffix("/ViewContents")
            contents[view] = _last_strings(batch.column("ViewContents:query"))
    return {view_names.get(v, v): q for v, q in contents.items()}


def _last_strings(column: pa.ChunkedArray | pa.Array) -> list[str]:
    rows = [r for r in column.to_pylist() if r is not None]
    return list(rows[-1]) if rows else []


def recording_ids(path: Path) -> list[str]:
    """Recording ids of the recording stores in an ``.rrd`` file (blueprints not included)."""
    return [entry.recording_id for entry in RrdReader(Path(path)).recordings()]


def is_complete(path: Path) -> bool:
    """Whether an ``.rrd`` file was closed properly: it opens and ends with its footer (manifest).

    A stream that was not disconnected, or was killed, leaves a file without a footer; its data
    can still be streamed and merged, and rerun then warns ("no footer/manifest").
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RerunWarning)
        try:
            RrdReader(Path(path)).store()
        except ValueError:
            return False
    return not any(issubclass(w.category, RerunWarning) for w in caught)


# --- the co-simulation's recording ----------------------------------------------------------------
# Every process of a run writes its own part file with the run's recording id; the launcher merges
# them into DIR/run.rrd (a file sink per process is robust to a process that dies: what it flushed stays readable).

VALVE_SIGNALS = ("lift_m", "commanded_lift_m", "velocity_m_s", "voltage_V", "clutch")

#: One 720 deg engine cycle on the ``crank_angle`` timeline (integer millidegrees).
CYCLE_MDEG = 720 * _MDEG_PER_DEG
#: ``<valve>/cycle_lift``: each finished event's lift against cylinder-local crank angle (a 2-D line strip
#: in (deg, mm), the achieved lift then the commanded event), logged when the event has ended.
LIFT_CURVE = "cycle_lift"
#: ``<valve>/event``: one row per finished event, at its end, holding each figure as a component
#: ``figures:<name>`` (:meth:`PartRecorder.figures`): one entity and one chunk per valve, not one per figure
#: (each entity costs about 3 kB in the file however few its rows). Each per-event view draws one of them per
#: valve as points; :func:`read_scalars` and :func:`read_recording` give it as the series ``<valve>/event/<name>``.
EVENT_FIGURES = "event"
FIGURES = "figures"  # the archetype name of those components: their columns are ``figures:<name>``
#: (view title, the figures it shows).
EVENT_VIEWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("open error (deg)", ("open_error_deg",)),
    ("close error (deg)", ("close_error_deg",)),
    ("peak lift (mm)", ("peak_lift_mm",)),
    ("hold ripple (mm): peak to peak, 2 ms after the latch to the close", ("hold_ripple_mm",)),
    ("seating velocity (m/s)", ("seating_velocity_m_s",)),
    ("drive energy per event (J): drawn, and with charge recovery", ("electrical_energy_J", "electrical_energy_recovered_J")),
    ("brake energy per event (J)", ("brake_energy_J",)),
    ("strategy version: accepted, and each event's", ("strategy_version",)),
)
EVENT_SERIES = tuple(name for _title, names in EVENT_VIEWS for name in names)
#: ``cyl/<n>/gas/cycle/<name>``: the engine's gas-exchange figures, one value per cylinder cycle.
GAS_CYCLE_FIGURES = ("volumetric_efficiency", "residual_fraction", "imep_net_bar", "pmep_bar", "peak_pressure_bar", "trapped_air_mg")
#: ``strategy/marks/<name>/cylinder`` (:func:`mark_path`): where a strategy takes effect in a cylinder, where a
#: fault shuts one and where it resumes; the value is the cylinder's number (the scheduler records them).
MARKS: dict[str, tuple[str, str]] = {  # name -> (series name, marker shape)
    "change": ("strategy takes effect (cylinder)", "diamond"),
    "fault": ("fault: cylinder shut (cylinder)", "cross"),
    "resume": ("cylinder resumes (cylinder)", "up"),
}
#: Lift against angle is drawn in a 2-D view with a 1:1 aspect and y pointing down: mm are scaled by
#: this (and flipped), so 10 mm of lift stand 360 units tall over the 720 deg of a cycle.
LIFT_UNITS_PER_MM = 36.0


def mark_path(mark: str) -> str:
    """The entity of one kind of mark in the lane of strategy changes and faults (its value: a cylinder number)."""
    if mark not in MARKS:
        raise KeyError(f"no mark {mark!r}; marks are {sorted(MARKS)}")
    return f"strategy/marks/{mark}/cylinder"


LIVE_SEND_S = 0.5  # streaming to a viewer: buffered samples go out at least this often (wall clock)


def _open_sinks(rec: rr.RecordingStream, path: Path, live_url: str | None) -> None:
    """The part file, and with ``live_url`` a viewer too (rerun tees one stream into both sinks)."""
    if live_url is None:
        rec.save(path)
    else:
        rec.set_sinks(rr.GrpcSink(live_url), rr.FileSink(str(path)))


#: A tolerance in a signal's own unit, or ``(absolute, relative)``: each sample may be off by
#: ``max(absolute, relative * |value|)``. 0 keeps both samples of every change (a step signal, exact).
Tolerance = float | tuple[float, float]


@dataclass(frozen=True)
class GroupThinning:
    """How the signals of a :meth:`PartRecorder.scalar_group` are thinned before they are recorded.

    ``tolerances``: per signal name, how far the linear interpolation between recorded samples may
    stray from the full trace (:func:`camless.runtime.thinning.keep_linear`); a signal not named is
    recorded whole. ``key_instants(values, state)``: per signal name, a mask of samples that are
    always recorded (a valve's 1 mm crossings, say); ``state`` is a dict kept per group from one
    batch to the next (the first sample of ``values`` is then the last one of the batch before).
    """

    tolerances: Mapping[str, Tolerance]
    key_instants: Callable[[Mapping[str, np.ndarray], dict], Mapping[str, np.ndarray]] | None = None

    def __post_init__(self) -> None:
        for name, tol in self.tolerances.items():
            check_tolerance(tol, name)


def check_tolerance(tol: Tolerance, what: str = "tolerance") -> None:
    """Refuse a tolerance that is not a finite number >= 0 or an (absolute, relative) pair of them."""
    parts = tol if isinstance(tol, tuple) else (tol,)
    if len(parts) not in (1, 2) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0.0
                                            for x in parts):
        raise ValueError(f"{what}: a tolerance is a finite number >= 0 or an (absolute, relative) pair of them, not {tol!r}")


def tolerance_of(values: np.ndarray, tol: Tolerance) -> float | np.ndarray:
    """``tol`` as :func:`~camless.runtime.thinning.keep_linear` takes it: a number, or one per sample."""
    if isinstance(tol, tuple):
        absolute, relative = tol
        return np.maximum(float(absolute), float(relative) * np.abs(values))
    return float(tol)


def _quantum(tol: Tolerance) -> float:
    """The binary step a thinned signal's recorded values are rounded to: the largest power of two
    within a sixteenth of its (absolute) tolerance. Rounded, a float's low mantissa bytes are zero and
    the file's LZ4 compresses them: 7 % off the default scenario's recording, for an error of at most
    1/32 of the tolerance, which the thinning leaves room for. 0 (exact) for a zero tolerance."""
    absolute = float(tol[0] if isinstance(tol, tuple) else tol)
    return 0.0 if absolute <= 0.0 else float(2.0 ** np.floor(np.log2(absolute / 16.0)))


#: How a thinned series is drawn: the viewer's default aggregation averages what falls into a pixel, which
#: turns the two samples of a step (or of a thinned stretch) into a line at their mean when zoomed out; min
#: and max draw the envelope the full trace has. It is a default of each view of the run's blueprint that
#: draws lines, not a static chunk on each entity in the data: a chunk costs about 1.5-3 kB in the file
#: however few its rows, which outweighs a short run's samples.
THINNED_LINES = {"aggregation_policy": "MinMax"}


@functools.cache
def _warm_figure_columns() -> None:
    """Build a figures column once per process, when the first recorder is made: the first
    ``DynamicArchetype.columns`` imports pandas inside rerun (1.4 s measured on a loaded machine), which
    at an actuator's first event in a real-time run would put it behind the crank."""
    rr.DynamicArchetype.columns(archetype=FIGURES, components={"warm": np.zeros(1)})


class _Batch:
    """One entity's (or group's) samples waiting to be sent, and the last sample sent before them."""

    def __init__(self, names) -> None:
        self.t: list[np.ndarray] = []
        self.crank: list[np.ndarray] = []
        self.values: dict[str, list[np.ndarray]] = {name: [] for name in names}
        self.count = 0
        self.anchor: tuple[float, float, dict[str, float]] | None = None  # the last sample sent
        self.state: dict = {}  # the key-instant function's, from batch to batch

    def add(self, t, crank, values: Mapping[str, np.ndarray]) -> None:
        self.t.append(np.asarray(t, float))
        self.crank.append(np.asarray(crank, float))
        for name, v in values.items():
            self.values.setdefault(name, []).append(np.asarray(v, float))
        self.count += len(self.t[-1])

    def take(self) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None:
        if not self.t:
            return None
        out = np.concatenate(self.t), np.concatenate(self.crank), {n: np.concatenate(p) for n, p in self.values.items()}
        self.t, self.crank, self.count = [], [], 0
        self.values = {name: [] for name in self.values}
        return out


class PartRecorder:
    """One process's part of the run recording: batched scalar columns and text events.

    Samples are buffered per entity and sent with ``send_columns`` once ``flush_samples`` have
    gathered (and at ``close``), never one ``log`` per sample. Given tolerances, a batch is thinned
    before it is sent (:mod:`camless.runtime.thinning`): the samples that linear interpolation needs
    to stay within them, the key instants, and the batch's last sample (so a batch never waits for
    the next to be complete); the next batch is thinned from that sample on, which is not sent again.
    The values sent are the samples', rounded to a binary step of at most 1/16 of the tolerance
    (``_quantum``) apart from the key instants and each batch's first and last sample, which are
    sent as they are. ``samples_in`` and ``samples_out`` count what was given and what was sent.

    Text lines are buffered likewise, ``flush_texts`` at a time, and per-event points ``flush_points``
    at a time; when a group of signals is due, everything buffered goes with it (a sparse per-event
    group and the event lines of the same stretch of engine time). With ``live_url`` (a viewer's
    ``rerun+http://127.0.0.1:<port>/proxy``) the same stream also goes to that viewer, and what is
    buffered is sent at least every :data:`LIVE_SEND_S` of wall time so the viewer follows the run.
    """

    def __init__(self, path: Path, recording_id: str, *, app_id: str = "camless", flush_samples: int = 2000,
                 flush_texts: int = 1, flush_points: int = 1, live_url: str | None = None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=False)
        _open_sinks(self._rec, path, live_url)
        self._live = live_url is not None
        self._sent_at = time.monotonic()
        self._flush_samples = flush_samples
        _warm_figure_columns()  # now, not at the first event (see there)
        self._entities: dict[str, _Batch] = {}
        self._tolerance: dict[str, Tolerance | None] = {}
        self._extrema: dict[str, bool] = {}
        self._groups: dict[str, _Batch] = {}
        self._thinning: dict[str, GroupThinning | None] = {}
        self._named: set[str] = set()
        self.samples_in = 0  # samples given, and samples sent (what thinning kept)
        self.samples_out = 0
        self._texts: dict[str, list[tuple[float, float, str, str]]] = {}  # entity -> (t_s, crank_deg, text, level)
        self._flush_texts = flush_texts
        self._points: dict[str, list[tuple[float, float, float]]] = {}  # entity -> (t_s, crank_deg, value), per event
        self._flush_points = flush_points
        self._figures: dict[str, list[tuple[float, float, dict[str, float | None]]]] = {}  # entity -> (t_s, crank_deg, figures)
        self._curves: dict[str, list[tuple[float, float, tuple[np.ndarray, np.ndarray]]]] = {}  # entity -> per event lift curves

    def scalars(self, entity: str, t_s: np.ndarray, crank_deg: np.ndarray, values: np.ndarray, *,
                tolerance: Tolerance | None = None, keep_extrema: bool = False) -> None:
        """One signal's samples; with a ``tolerance`` (the first call's counts) the batches are thinned,
        and with ``keep_extrema`` every local maximum and minimum is recorded as it is."""
        if not len(t_s):
            return
        if entity not in self._tolerance:
            if tolerance is not None:
                check_tolerance(tolerance, entity)
            self._tolerance[entity] = tolerance
            self._extrema[entity] = keep_extrema
        batch = self._entities.setdefault(entity, _Batch(("value",)))
        batch.add(t_s, crank_deg, {"value": values})
        if batch.count >= self._flush_samples:
            self._send(entity)
        self._live_tick()

    def scalar_group(self, base: str, t_s: np.ndarray, crank_deg: np.ndarray, values: Mapping[str, np.ndarray],
                     *, thinning: GroupThinning | None = None) -> None:
        """Several signals on the same instants (``<base>/<name>``): buffered together and sent once
        ``flush_samples`` have gathered (and at ``flush``/``close``); with a ``thinning`` (the first
        call's counts) each signal keeps its own samples, on one pair of timeline columns each."""
        if not len(t_s):
            return
        if base not in self._groups:
            self._groups[base] = _Batch(values)
            self._thinning[base] = thinning
        batch = self._groups[base]
        batch.add(t_s, crank_deg, values)
        if batch.count >= self._flush_samples:
            self._send_all()  # the other groups' and the text lines of the same stretch go with it
        self._live_tick()

    def _live_tick(self) -> None:
        """Streaming to a viewer: send what waits in the buffers once :data:`LIVE_SEND_S` have passed."""
        if not self._live or time.monotonic() - self._sent_at < LIVE_SEND_S:
            return
        self._sent_at = time.monotonic()
        self._send_all()

    def _send_group(self, base: str) -> None:
        batch = self._groups.get(base)
        taken = batch.take() if batch is not None else None
        if taken is None:
            return
        t, crank, values = taken
        thin = self._thinning.get(base)
        if thin is None:
            indexes = self._indexes(t, crank)
            for name, v in values.items():
                self._send_whole(f"{base}/{name}", indexes, v)
            return
        t, crank, values, has_anchor = self._with_anchor(batch, t, crank, values)
        forced = thin.key_instants(values, batch.state) if thin.key_instants is not None else {}
        thinned = [name for name in values if thin.tolerances.get(name) is not None]
        masks = {}
        if thinned:  # every thinned signal of the group in one call (numpy's per-call cost shared)
            tols = [thin.tolerances[name] for name in thinned]
            tol = np.column_stack([np.broadcast_to(tolerance_of(values[name], tl) - 0.5 * _quantum(tl), t.shape)
                                   for name, tl in zip(thinned, tols)])
            keys = np.column_stack([forced.get(name, np.zeros(t.size, dtype=bool)) for name in thinned])
            kept = keep_linear_each(np.column_stack([values[name] for name in thinned]), tol, keys)
            masks = {name: kept[:, i] for i, name in enumerate(thinned)}
        last = {}
        for name, v in values.items():
            tl = thin.tolerances.get(name)
            last[name] = self._send_kept(f"{base}/{name}", t, crank, v, masks.get(name), tl, forced.get(name), has_anchor)
        batch.anchor = (float(t[-1]), float(crank[-1]), last)

    def _send_whole(self, entity: str, indexes: list, v: np.ndarray) -> None:
        """Every sample of an unthinned signal's batch."""
        self._rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=v))
        self.samples_in += v.size
        self.samples_out += v.size

    def _send(self, entity: str) -> None:
        batch = self._entities.get(entity)
        taken = batch.take() if batch is not None else None
        if taken is None:
            return
        t, crank, values = taken
        tol = self._tolerance.get(entity)
        if tol is None:
            self._send_whole(entity, self._indexes(t, crank), values["value"])
            return
        t, crank, values, has_anchor = self._with_anchor(batch, t, crank, values)
        forced = extrema(values["value"]) if self._extrema.get(entity) else None
        last = self._send_thinned(entity, t, crank, values["value"], tol, forced, has_anchor)
        batch.anchor = (float(t[-1]), float(crank[-1]), {"value": last})

    @staticmethod
    def _with_anchor(batch: _Batch, t, crank, values):
        """The batch with the last sample sent before it in front (so the thinning joins on to it)."""
        if batch.anchor is None:
            return t, crank, values, False
        t0, c0, v0 = batch.anchor
        return (np.concatenate([[t0], t]), np.concatenate([[c0], crank]),
                {n: np.concatenate([[v0[n]], v]) for n, v in values.items()}, True)

    def _send_thinned(self, entity: str, t, crank, v, tol: Tolerance | None, forced, has_anchor: bool) -> float:
        """Thin one signal's batch and send what is kept; returns the value recorded for its last sample."""
        keep = None if tol is None else keep_linear(v, tolerance_of(v, tol) - 0.5 * _quantum(tol), forced)
        return self._send_kept(entity, t, crank, v, keep, tol, forced, has_anchor)

    def _send_kept(self, entity: str, t, crank, v, keep, tol: Tolerance | None, forced, has_anchor: bool) -> float:
        """Send the ``keep`` samples (all when None), rounded to the tolerance's step but for the key
        instants and the batch's ends; returns the value recorded for the last sample."""
        out = v
        if keep is None:
            keep = np.ones(v.size, dtype=bool)
        elif tol is not None and (step := _quantum(tol)) > 0.0:
            exact = np.zeros(v.size, dtype=bool) if forced is None else np.array(forced, dtype=bool)
            exact[0] = exact[-1] = True  # the anchors: a crossing between batches stays exact
            out = np.where(exact, v, np.round(v / step) * step)
        if has_anchor:
            keep = keep.copy()
            keep[0] = False  # sent with the batch before
        self.samples_in += v.size - (1 if has_anchor else 0)
        self.samples_out += int(keep.sum())
        if keep.any():
            self._rec.send_columns(entity, indexes=self._indexes(t[keep], crank[keep]), columns=rr.Scalars.columns(scalars=out[keep]))
        return float(out[-1])

    @staticmethod
    def _indexes(t: np.ndarray, crank: np.ndarray) -> list:
        return [
            rr.TimeColumn("sim_time", duration=np.round(t * _NS_PER_S).astype(np.int64).astype("timedelta64[ns]")),
            rr.TimeColumn("crank_angle", sequence=np.round(crank * _MDEG_PER_DEG).astype(np.int64)),
        ]

    def text(self, entity: str, t_s: float, crank_deg: float, text: str, level: str = "INFO") -> None:
        """One text-log line at an instant: buffered per entity and sent as columns with the samples
        (a ``log`` call per line costs more than the line: about 0.15 ms of this thread each)."""
        self._texts.setdefault(entity, []).append((t_s, crank_deg, text, level))
        if len(self._texts[entity]) >= self._flush_texts:
            self._send_texts(entity)

    def _send_texts(self, entity: str) -> None:
        lines = self._texts.pop(entity, [])
        if not lines:
            return
        t, crank, text, level = zip(*lines, strict=True)
        self._rec.send_columns(entity, indexes=self._indexes(np.array(t, float), np.array(crank, float)),
                               columns=rr.TextLog.columns(text=list(text), level=list(level)))

    def strip2d(self, entity: str, t_s: float, crank_deg: float, points: np.ndarray,
                *, tolerance: tuple[Tolerance, Tolerance] | None = None) -> None:
        """A 2-D line (an (n, 2) array) at one instant: a p-V loop, say; with a ``tolerance`` per
        coordinate, only the points the line needs to stay within them (in order along the line)."""
        pts = np.asarray(points, dtype=np.float64)
        if tolerance is not None:
            for tol in tolerance:
                check_tolerance(tol, entity)
        if tolerance is not None and len(pts) > 2:
            tol = np.column_stack([np.broadcast_to(tolerance_of(pts[:, i], tolerance[i]), pts.shape[:1]) for i in (0, 1)])
            pts = pts[keep_linear(pts, tol)]
        self._rec.set_time("sim_time", duration=np.timedelta64(int(round(t_s * _NS_PER_S)), "ns"))
        self._rec.set_time("crank_angle", sequence=int(round(crank_deg * _MDEG_PER_DEG)))
        self._rec.log(entity, rr.LineStrips2D([pts.astype(np.float32)]))

    def points(self, entity: str, t_s: float, crank_deg: float, value: float, *, name: str, marker: str = "circle",
               size: float = 3.0) -> None:
        """One value at one instant (a per-event figure), drawn as a dot: buffered per entity, sent
        ``flush_points`` at a time and with every batch of samples."""
        self.declare_points(entity, name=name, marker=marker, size=size)
        self._points.setdefault(entity, []).append((t_s, crank_deg, value))
        if len(self._points[entity]) >= self._flush_points:
            self._send_points(entity)
        self._live_tick()

    def _send_points(self, entity: str) -> None:
        rows = self._points.pop(entity, [])
        if rows:
            t, crank, value = (np.array(c, float) for c in zip(*rows, strict=True))
            self._rec.send_columns(entity, indexes=self._indexes(t, crank), columns=rr.Scalars.columns(scalars=value))

    def figures(self, entity: str, t_s: float, crank_deg: float, values: Mapping[str, float | None]) -> None:
        """One event's figures at one instant, as one row of ``entity`` with a component ``figures:<name>``
        per figure (None: the event has none, recorded as NaN). Buffered per entity like :meth:`points`; no style goes
        into the recording: the blueprint's views pick a figure each and draw it as points."""
        self._figures.setdefault(entity, []).append((t_s, crank_deg, dict(values)))
        if len(self._figures[entity]) >= self._flush_points:
            self._send_figures(entity)
        self._live_tick()

    def _send_figures(self, entity: str) -> None:
        rows = self._figures.pop(entity, [])
        if not rows:
            return
        names = list(dict.fromkeys(n for _t, _c, v in rows for n in v))
        t, crank = np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float)
        # an event without a figure gets a NaN: the 0.41 viewer leaves a gap there, where it drew a null value
        # or an empty row as 0; the readers give no sample for it (read_scalars, read_recording)
        columns = rr.DynamicArchetype.columns(archetype=FIGURES, components={
            n: np.array([np.nan if r[2].get(n) is None else float(r[2][n]) for r in rows], dtype=np.float64) for n in names})
        self._rec.send_columns(entity, indexes=self._indexes(t, crank), columns=columns)

    def declare_points(self, entity: str, *, name: str, marker: str = "circle", size: float = 3.0) -> None:
        """The style of a point series (static): the entity exists from now on, with or without points."""
        if entity not in self._named:
            self._rec.log(entity, rr.SeriesPoints(names=name, markers=marker, marker_sizes=size), static=True)
            self._named.add(entity)

    def lift_curve(self, entity: str, t_s: float, crank_deg: float, achieved_deg_mm: np.ndarray, commanded_deg_mm: np.ndarray,
                   colors: tuple[tuple[int, int, int], tuple[int, int, int]]) -> None:
        """One event's lift against cylinder-local angle, (n, 2) arrays of (deg, mm): achieved, then commanded.

        Recorded at the event's end, so a view over a range of the timeline overlays the recent events; buffered per
        entity like :meth:`points` (``flush_points`` at a time, and with every batch of samples). What is the same for
        every event (the scale, ``colors`` and widths of the two strips) is logged once, static, with the first: a row
        then holds the strips alone.
        """
        if entity not in self._named:  # mm scaled and flipped once for the 2-D view (see LIFT_UNITS_PER_MM)
            self._rec.log(entity, rr.Transform3D(scale=[1.0, -LIFT_UNITS_PER_MM, 1.0]),
                          rr.LineStrips2D.from_fields(colors=list(colors), radii=[-1.5, -0.75]), static=True)  # < 0: UI points
            self._named.add(entity)
        strips = (np.asarray(achieved_deg_mm, dtype=np.float32), np.asarray(commanded_deg_mm, dtype=np.float32))
        self._curves.setdefault(entity, []).append((t_s, crank_deg, strips))
        if len(self._curves[entity]) >= self._flush_points:
            self._send_curves(entity)
        self._live_tick()

    def _send_curves(self, entity: str) -> None:
        """The buffered events' lift curves as one ``send_columns``, a row of two strips per event (a ``log`` per
        event, with its two ``set_time``, was the largest single piece of an actuator's recording)."""
        rows = self._curves.pop(entity, [])
        if rows:
            t, crank = np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float)
            columns = rr.LineStrips2D.columns(strips=[s for r in rows for s in r[2]]).partition([2] * len(rows))
            self._rec.send_columns(entity, indexes=self._indexes(t, crank), columns=columns)

    def _send_all(self) -> None:
        for entity in list(self._entities):
            self._send(entity)
        for base in list(self._groups):
            self._send_group(base)
        for entity in list(self._texts):
            self._send_texts(entity)
        for entity in list(self._points):
            self._send_points(entity)
        for entity in list(self._figures):
            self._send_figures(entity)
        for entity in list(self._curves):
            self._send_curves(entity)

    def flush(self) -> None:
        self._send_all()
        self._rec.flush(timeout_sec=10.0)

    def close(self) -> None:
        """Send what is buffered and close the file (writes its footer)."""
        try:
            self._send_all()
        finally:
            self._rec.disconnect()


# --- the review blueprint ---------------------------------------------------------------------------
# Made for the crank_angle timeline, which the time panel opens on: a window that follows the cursor is
# counted in engine cycles there, at any speed. On a sequence timeline rerun 0.41 shows only ~2 deg around
# the cursor unless a view sets its x range, so every time-series view sets one.

_B = rrb.TimeRangeBoundary
CYCLES_SHOWN = 2  # the cylinder panels: the last two engine cycles up to the cursor
CYCLES_OVERLAID = 4  # lift against angle: the events of the last four cycles on top of each other
# playing the crank_angle timeline (ticks are mdeg): at this rate the 0.41 headless viewer played 0.5-0.6
# million mdeg, 0.7-0.8 of an engine cycle, per wall-clock second (the default 30 crawls at ~0.2 deg/s)
PLAY_FPS = 120_000.0
_GREY = (150, 150, 150)
_LIFT_COLOURS = {  # (achieved, commanded) per valve kind; a second valve of a kind is drawn darker
    "intake": ((40, 120, 255), (150, 195, 255)),
    "exhaust": ((255, 110, 20), (255, 190, 130)),
}
_CYLINDER_COLOURS = (  # one per cylinder in the per-event and gas views (the legend names the valve)
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (188, 189, 34), (23, 190, 207), (255, 187, 120), (152, 223, 138), (255, 152, 150),
)
_KIND_MARKERS = {"intake": "circle", "exhaust": "square"}
_GAS_TITLES = {
    "volumetric_efficiency": "volumetric efficiency", "residual_fraction": "residual gas fraction",
    "imep_net_bar": "IMEP net (bar)", "pmep_bar": "PMEP (bar)", "peak_pressure_bar": "peak cylinder pressure (bar)",
    "trapped_air_mg": "trapped air (mg)",
}
CYCLE_AXES = "cycle_axes"  # cyl/<n>/cycle_axes/{lines,labels}: the angle and lift scale of the lift-vs-angle view


def _valve_parts(path: str) -> tuple[int, str, int]:
    """``cyl/<n>/<kind>/<i>`` -> (n, kind, i)."""
    _, cyl, kind, index = path.strip("/").split("/")
    return int(cyl), kind, int(index)


def _valve_name(path: str) -> str:
    cyl, kind, index = _valve_parts(path)
    return f"c{cyl}-{kind}-{index}"


def lift_colours(kind: str, index: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(achieved, commanded) colour of a valve's lift: blue intake, orange exhaust (a second valve darker)."""
    achieved, commanded = _LIFT_COLOURS[kind]
    f = 0.7 ** index
    return tuple(int(c * f) for c in achieved), tuple(int(c * f) for c in commanded)  # type: ignore[return-value]


def _cylinder_colour(cylinder: int, index: int = 0) -> tuple[int, int, int]:
    base = _CYLINDER_COLOURS[(cylinder - 1) % len(_CYLINDER_COLOURS)]
    return tuple(int(c * 0.7 ** index) for c in base)  # type: ignore[return-value]


def _last_cycles(cycles: int) -> dict:
    start, end = _B.cursor_relative(seq=-cycles * CYCLE_MDEG), _B.cursor_relative()
    return {"time_ranges": rrb.VisibleTimeRange("crank_angle", start=start, end=end)}


def _per_run(name: str, contents: list[str], overrides: dict | None = None, *, thinned: bool = False) -> rrb.TimeSeriesView:
    """A series over the whole run up to the cursor: a drift shows. ``thinned``: it draws thinned lines
    (:data:`THINNED_LINES`; a view of points needs no such default, and each is a chunk of the layout)."""
    axis = rrb.TimeAxis(view_range=rrb.TimeRange(start=_B.absolute(seq=0), end=_B.cursor_relative()))
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=axis, plot_legend=rrb.Corner2D.LeftTop,
                              overrides=overrides, defaults=[rr.SeriesLines.from_fields(**THINNED_LINES)] if thinned else None)


def _per_cycles(name: str, contents: list[str], overrides: dict | None = None) -> rrb.TimeSeriesView:
    """The last :data:`CYCLES_SHOWN` engine cycles up to the cursor."""
    start, end = _B.cursor_relative(seq=-CYCLES_SHOWN * CYCLE_MDEG), _B.cursor_relative()
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start=start, end=end)),
                              overrides=overrides, plot_legend=rrb.Corner2D.LeftTop, defaults=[rr.SeriesLines.from_fields(**THINNED_LINES)],
                              **_last_cycles(CYCLES_SHOWN))


def _marks_view(name: str) -> rrb.TimeSeriesView:
    return _per_run(name, [f"/{mark_path(m)}" for m in MARKS])


def _lift_series(valve: str) -> dict:
    """The cylinder panel's lines: the colours of the lift-vs-angle view, the legend naming the valve."""
    cyl, kind, index = _valve_parts(valve)
    achieved, commanded = lift_colours(kind, index)
    name = _valve_name(valve)
    return {
        f"/{valve}/lift_m": rr.SeriesLines(names=f"{name} lift", colors=[achieved], widths=[1.5]),
        f"/{valve}/commanded_lift_m": rr.SeriesLines(names=f"{name} commanded", colors=[commanded], widths=[0.75]),
    }


def _event_points(valve: str, name: str) -> rrb.Visualizer:
    """A valve's per-event dots of one figure (the component ``figures:<name>`` of ``<valve>/event`` as the
    scalar): its cylinder's colour, exhaust lighter and square, intake round."""
    cyl, kind, index = _valve_parts(valve)
    colour = _cylinder_colour(cyl, index)
    if kind == "exhaust":
        colour = tuple(int(c + 0.45 * (255 - c)) for c in colour)
    recovered = name.endswith("_recovered_J")
    points = rr.SeriesPoints(names=_valve_name(valve) + (" recovered" if recovered else ""), colors=[colour],
                             markers=["cross" if recovered else _KIND_MARKERS[kind]], marker_sizes=[4.0])
    return points.visualizer(mappings=[VisualizerComponentMapping(target=_SCALARS_COLUMN, source_kind=ComponentSourceKind.SourceComponent,
                                                                  source_component=f"{FIGURES}:{name}")])


def run_blueprint(valve_paths: Iterable[str], cylinders: Iterable[int], *, gas: bool = False) -> rrb.Blueprint:
    """The review layout, in tabs; every path a view names is recorded by a process of the run.

    - *cycles*: per cylinder, its valves' lift beside the commanded lift over the last two engine cycles
      up to the time cursor, and each event's lift against cylinder-local angle (the last four cycles
      overlaid, the commanded event as a box beside the achieved lift); engine speed and load over the
      run, the drive voltage over the two cycles.
    - *per event*: one point per event and valve over the run up to the cursor (open and close error,
      peak lift, seating velocity, drive and brake energy), with the lane of strategy changes and faults.
    - *gas exchange* (``gas``: the engine records it): each cylinder's figures per cycle, the same lane.
    - *log*: the strategy version, the valves' event log and the strategy log (faults included).

    ``valve_paths`` are ``cyl/<n>/<kind>/<i>``. The actuators record ``<valve>/<signal>`` for
    :data:`VALVE_SIGNALS`, ``<valve>/event/<name>`` for :data:`EVENT_SERIES` and ``<valve>/cycle_lift``;
    the engine ``engine/*`` and ``cyl/<n>/gas/cycle/<figure>``; the scheduler ``strategy/*``; the
    launcher the static ``cyl/<n>/cycle_axes`` (:func:`write_blueprint_part`).
    """
    valves = list(valve_paths)
    cyls = [c for c in cylinders if any(v.startswith(cylinder_path(c) + "/") for v in valves)]
    pairs = []
    for cyl in cyls:
        mine = [v for v in valves if v.startswith(cylinder_path(cyl) + "/")]
        lines = {k: s for v in mine for k, s in _lift_series(v).items()}
        lifts = _per_cycles(f"cylinder {cyl}", list(lines), overrides=lines)
        angle = rrb.Spatial2DView(
            name=f"cylinder {cyl} lift vs crank angle", origin="/",
            contents=[*(f"/{v}/{LIFT_CURVE}" for v in mine), *(f"/{cylinder_path(cyl)}/{CYCLE_AXES}/{p}" for p in ("lines", "labels"))],
            visual_bounds=rrb.VisualBounds2D(x_range=[-100.0, 790.0], y_range=[-12.0 * LIFT_UNITS_PER_MM, 2.5 * LIFT_UNITS_PER_MM]),
            **_last_cycles(CYCLES_OVERLAID),
        )
        pairs.append(rrb.Vertical(lifts, angle))
    voltage = {f"/{v}/voltage_V": rr.SeriesLines(names=_valve_name(v), colors=[lift_colours(_valve_parts(v)[1], _valve_parts(v)[2])[0]])
               for v in valves}
    engine = rrb.Horizontal(_per_run("engine speed", ["/engine/engine_speed_rpm"], thinned=True),
                            _per_run("load", ["/engine/load"], thinned=True),
                            _per_cycles("drive voltage", list(voltage), overrides=voltage))
    cycles_tab = rrb.Vertical(rrb.Grid(*pairs, grid_columns=min(len(pairs), 4) or None), engine, row_shares=[4, 1], name="cycles")
    per_event = []
    for title, names in EVENT_VIEWS:
        points = {f"/{v}/{EVENT_FIGURES}": [_event_points(v, n) for n in names] for v in valves}
        if "strategy_version" in names:  # the version the scheduler accepted, as a step, beside what each event ran
            points = {"/strategy/version": [rr.SeriesLines(names="accepted", colors=[_GREY], interpolation_mode="StepAfter"),
                                            rr.SeriesPoints(names="accepted", colors=[_GREY], markers=["diamond"], marker_sizes=[5.0])],
                      **points}
        per_event.append(_per_run(title, list(points), overrides=points))
    tabs = [cycles_tab, rrb.Grid(*per_event, _marks_view("strategy and faults"), grid_columns=2, name="per event")]
    if gas:
        figures = []
        for name in GAS_CYCLE_FIGURES:
            # the engine names each series by its figure: the legend names the cylinder, and a dot per cycle
            style = {f"/{cylinder_path(c)}/gas/cycle/{name}": rr.SeriesPoints(names=f"cylinder {c}", colors=[_cylinder_colour(c)],
                                                                              markers=["circle"], marker_sizes=[3.0]) for c in cyls}
            figures.append(_per_run(_GAS_TITLES.get(name, name), list(style), overrides=style))
        tabs.append(rrb.Grid(*figures, _marks_view("strategy and faults, gas"), grid_columns=2, name="gas exchange"))
    tabs.append(rrb.Horizontal(
        rrb.TextLogView(name="valve events", origin="/", contents=[f"/{v}/events" for v in valves]),
        rrb.TextLogView(name="strategy changes", origin="/", contents=["/strategy/log", *[f"/cyl/{c}/strategy" for c in cyls]]),
        name="log",
    ))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="crank_angle", play_state="following", fps=PLAY_FPS, state="collapsed"),
    )


def _log_cycle_axes(rec: rr.RecordingStream, cylinder: int) -> None:
    """A grey scale for the lift-vs-angle view: the seat, 1 mm (where timing is read) and 10 mm, TDC and BDC."""
    base = f"{cylinder_path(cylinder)}/{CYCLE_AXES}"
    rec.log(base, rr.Transform3D(scale=[1.0, -LIFT_UNITS_PER_MM, 1.0]), static=True)
    lines = [np.array([[0.0, y], [720.0, y]]) for y in (0.0, 1.0, 10.0)]
    lines += [np.array([[a, -0.3], [a, 10.0]]) for a in (0.0, 180.0, 360.0, 540.0, 720.0)]
    rec.log(f"{base}/lines", rr.LineStrips2D(lines, colors=[_GREY], radii=[-0.5]), static=True)
    labels = {(0.0, -1.3): "0 firing TDC", (180.0, -1.3): "180 BDC", (360.0, -1.3): "360 TDC", (540.0, -1.3): "540 BDC",
              (720.0, -1.3): "720 deg", (-50.0, 1.0): "1 mm", (-50.0, 10.0): "10 mm"}
    rec.log(f"{base}/labels", rr.Points2D(list(labels), labels=list(labels.values()), show_labels=True, colors=[_GREY], radii=[-0.5]),
            static=True)


def write_blueprint_part(path: Path, recording_id: str, blueprint: rrb.Blueprint, *, app_id: str = "camless",
                         cylinders: Iterable[int] = (), live_url: str | None = None) -> Path:
    """A part file holding the recording properties, the blueprint and the static scales of the lift-vs-angle
    views of ``cylinders`` (written by the launcher); with ``live_url`` it goes to that viewer too."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=True)
    try:
        _open_sinks(rec, path, live_url)
        for cyl in cylinders:
            _log_cycle_axes(rec, cyl)
        rec.send_blueprint(blueprint)
    finally:
        rec.disconnect()
    return path


def recorded_entities(path: Path) -> set[str]:
    """Every entity path of the first recording in an ``.rrd`` that holds data, static or on a timeline."""
    return {"/" + chunk.entity_path.strip("/") for chunk in RrdReader(Path(path)).stream()}


def rerun_cli() -> Path:
    """The real rerun binary inside the rerun_sdk wheel (the ``rerun`` on PATH is a Python wrapper)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the rerun_sdk install has no rerun_cli package")
    binary = Path(next(iter(spec.submodule_search_locations))) / "rerun"
    if not binary.exists():
        raise FileNotFoundError(f"no rerun binary at {binary}")
    return binary


class MergeInterrupted(RuntimeError):
    """The merge was stopped (a second Ctrl-C): the parts are left as they are."""


def merge_parts(parts: Iterable[Path], out: Path, *, timeout_s: float = 300.0, should_stop=None) -> Path:
    """Merge part files into one recording with ``rerun rrd optimize`` (bounded in time).

    ``optimize`` merges as ``rerun rrd merge`` does and compacts the chunks: each part sends a chunk
    per entity every 0.1 s of engine time, about 1.1 kB of overhead each (once thinned, more than
    the samples they hold), and compacted an entity's samples share a few large chunks. It takes
    about as long as the plain merge (0.6 against 0.7 s for the default scenario's parts).
    ``should_stop()`` is polled while it runs: true (or raising) stops the merge and leaves the parts.
    """
    import subprocess
    import time

    parts = [str(p) for p in parts]
    if not parts:
        raise ValueError("no part files to merge")
    out = Path(out)
    tmp = out.with_suffix(".rrd.tmp")
    import tempfile

    errors = tempfile.TemporaryFile()  # not a pipe: nobody reads it while the merge runs
    proc = subprocess.Popen([str(rerun_cli()), "rrd", "optimize", *parts, "-o", str(tmp)], stdout=subprocess.DEVNULL, stderr=errors)
    deadline = time.monotonic() + timeout_s
    try:
        while proc.poll() is None:
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(proc.args, timeout_s)
            stop = False
            try:
                stop = bool(should_stop()) if should_stop is not None else False
            except BaseException:  # noqa: BLE001 - a raising check (Ctrl-C) means stop as well
                stop = True
            if stop:
                raise MergeInterrupted("merge stopped: the parts are left unmerged")
            time.sleep(0.05)
    except BaseException:
        proc.kill()
        proc.wait()
        tmp.unlink(missing_ok=True)
        errors.close()
        raise
    errors.seek(0)
    err = errors.read().decode(errors="replace")
    errors.close()
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, proc.args, stderr=err)
    tmp.replace(out)
    return out


# --- reading a whole recording back (export, tools) -----------------------------------------------
# read_scalars gives one timeline per call; an export needs both timelines of each row, the text logs
# and the series names, and must refuse a file that is cut short rather than read part of it.

__all__ += ["RecordingContents", "RecordingUnreadable", "ScalarRows", "TextRows", "read_recording"]


class RecordingUnreadable(ValueError):
    """An ``.rrd`` that cannot be read whole: not an rrd, cut short, without its footer, or without a recording."""


class ScalarRows:
    """The rows of one scalar entity, sorted by ``sim_time`` (stable: rows at one instant keep their order).

    ``t_ns`` holds the ``sim_time`` ticks (int64 ns) and ``t_s`` the same in seconds (``t_ns / 1e9``,
    as :func:`read_scalars` gives them); ``crank_angle_deg`` is the ``crank_angle`` timeline in degrees
    (integer millidegrees / 1000), NaN on a row logged without it. ``values`` is ``(N,)``, or ``(N, k)``
    for an entity of k series; ``names`` are the series names logged with it (``SeriesLines`` or
    ``SeriesPoints``), or ().
    """

    __slots__ = ("t_ns", "t_s", "crank_angle_deg", "values", "names")

    def __init__(self, t_ns: np.ndarray, crank_angle_deg: np.ndarray, values: np.ndarray, names: tuple[str, ...]) -> None:
        self.t_ns, self.crank_angle_deg, self.values, self.names = t_ns, crank_angle_deg, values, names
        self.t_s = t_ns / _NS_PER_S


class TextRows:
    """The rows of one text-log entity, sorted by ``sim_time``: ``texts`` and ``levels`` one per row."""

    __slots__ = ("t_ns", "t_s", "crank_angle_deg", "texts", "levels")

    def __init__(self, t_ns: np.ndarray, crank_angle_deg: np.ndarray, texts: list[str], levels: list[str]) -> None:
        self.t_ns, self.crank_angle_deg, self.texts, self.levels = t_ns, crank_angle_deg, texts, levels
        self.t_s = t_ns / _NS_PER_S


class RecordingContents:
    """Everything :func:`read_recording` found: scalar and text entities by path (``/cyl/1/intake/0/lift_m``),
    and the entities it left out with the reason (rows without ``sim_time``, components it does not read)."""

    __slots__ = ("recording_id", "application_id", "scalars", "texts", "skipped")

    def __init__(self, recording_id: str, application_id: str, scalars: dict[str, ScalarRows],
                 texts: dict[str, TextRows], skipped: dict[str, str]) -> None:
        self.recording_id, self.application_id = recording_id, application_id
        self.scalars, self.texts, self.skipped = scalars, texts, skipped


_TEXT_COLUMN = "TextLog:text"
_LEVEL_COLUMN = "TextLog:level"
_NAMES_COLUMNS = ("SeriesLines:names", "SeriesPoints:names")  # a series drawn as a line or as points


def _index_columns(batch: pa.RecordBatch) -> tuple[np.ndarray, np.ndarray]:
    """(sim_time ns, crank_angle deg with NaN where a row has none) of a chunk that has ``sim_time``."""
    t = batch.column("sim_time")
    if pa.types.is_duration(t.type):
        t = t.cast(pa.int64())
    if t.null_count:
        raise RecordingUnreadable(f"{t.null_count} rows have a null sim_time")
    t_ns = np.asarray(t.to_numpy(zero_copy_only=False), dtype=np.int64)
    if "crank_angle" in batch.schema.names:
        c = batch.column("crank_angle")
        crank = np.asarray(c.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64) / _MDEG_PER_DEG
    else:
        crank = np.full(t_ns.shape, np.nan)
    return t_ns, crank


def _strings(column: pa.Array | pa.ChunkedArray) -> list[str]:
    """One string per row of a list<string> component (a row without one gives "")."""
    return [r[0] if r else "" for r in column.to_pylist()]


def read_recording(path: Path) -> RecordingContents:
    """Every scalar series and text log of the first recording in a finished ``.rrd`` file.

    Raises :class:`RecordingUnreadable` (with the reason) for a file that is not an rrd, is cut short,
    has no footer (its writer did not close it: ``camless merge`` makes a whole one from a run's
    parts), or holds no recording. Chunks are read as they are stored; rows of an entity from several
    chunks are put in ``sim_time`` order, rows at one instant in the order they were stored.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingUnreadable(f"{path}: no such file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RerunWarning)
        try:
            reader = RrdReader(path)
            entries = reader.recordings()
        except (RuntimeError, ValueError, OSError) as err:
            raise RecordingUnreadable(f"{path}: not a readable rrd file ({err})") from None
    if any(issubclass(w.category, RerunWarning) for w in caught):
        raise RecordingUnreadable(
            f"{path}: the file has no footer: it was not closed (its writer was killed, or it was cut short); "
            "`camless merge RUN_DIR` makes a whole run.rrd from a run's parts"
        )
    if not entries:
        raise RecordingUnreadable(f"{path}: the file holds no recording")
    entry = entries[0]
    scalars: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    texts: dict[str, list[tuple[np.ndarray, np.ndarray, list[str], list[str]]]] = {}
    names: dict[str, tuple[str, ...]] = {}
    skipped: dict[str, str] = {}
    try:
        for chunk in reader.stream(store=entry):
            batch = chunk.to_record_batch()
            cols = batch.schema.names
            ent = chunk.entity_path
            if chunk.is_static:
                for col in (c for c in _NAMES_COLUMNS if c in cols):
                    rows = [r for r in batch.column(col).to_pylist() if r]
                    if rows:
                        names[ent] = tuple(rows[-1])
                continue
            figures = [c for c in cols if c.startswith(FIGURES + ":")]
            has_data = _SCALARS_COLUMN in cols or _TEXT_COLUMN in cols or bool(figures)
            if not has_data:
                data = [c for c in cols if ":" in c]
                if data:
                    skipped.setdefault(ent, ", ".join(data))
                continue
            if "sim_time" not in cols:
                skipped.setdefault(ent, "no sim_time timeline")
                continue
            t_ns, crank = _index_columns(batch)
            for series, has, values in _figure_series(ent, batch):
                scalars.setdefault(series, []).append((t_ns[has], crank[has], values))
            if _SCALARS_COLUMN in cols:
                scalars.setdefault(ent, []).append((t_ns, crank, _scalar_values(batch.column(_SCALARS_COLUMN))))
            elif _TEXT_COLUMN in cols:
                levels = _strings(batch.column(_LEVEL_COLUMN)) if _LEVEL_COLUMN in cols else [""] * len(t_ns)
                texts.setdefault(ent, []).append((t_ns, crank, _strings(batch.column(_TEXT_COLUMN)), levels))
    except RuntimeError as err:
        raise RecordingUnreadable(f"{path}: the file cannot be read to its end ({err})") from None

    out_scalars: dict[str, ScalarRows] = {}
    for ent, pieces in scalars.items():
        t_ns = np.concatenate([p[0] for p in pieces])
        order = np.argsort(t_ns, kind="stable")
        try:
            values = np.concatenate([p[2] for p in pieces])
        except ValueError:
            skipped[ent] = "chunks with different numbers of series"
            continue
        out_scalars[ent] = ScalarRows(t_ns[order], np.concatenate([p[1] for p in pieces])[order], values[order], names.get(ent, ()))
    out_texts: dict[str, TextRows] = {}
    for ent, tpieces in texts.items():
        t_ns = np.concatenate([p[0] for p in tpieces])
        order = np.argsort(t_ns, kind="stable")
        all_texts = [s for p in tpieces for s in p[2]]
        all_levels = [s for p in tpieces for s in p[3]]
        out_texts[ent] = TextRows(t_ns[order], np.concatenate([p[1] for p in tpieces])[order],
                                  [all_texts[i] for i in order], [all_levels[i] for i in order])
    return RecordingContents(entry.recording_id, entry.application_id, out_scalars, out_texts, skipped)
