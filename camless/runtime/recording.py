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

``read_scalars`` reads the series back (for tests and tools) with ``rerun.chunk.RrdReader``;
``recording_ids`` and ``is_complete`` (the file ends with its footer) check a file.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import warnings

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from .keys import cylinder_path
from .thinning import extrema, keep_linear, keep_linear_each

__all__ = [
    "INDEX_KEYS",
    "GroupThinning",
    "Timeline",
    "Tolerance",
    "PartRecorder",
    "VALVE_SIGNALS",
    "blueprint_view_paths",
    "check_tolerance",
    "MergeInterrupted",
    "merge_parts",
    "rerun_cli",
    "run_blueprint",
    "write_blueprint_part",
    "entity_path",
    "is_complete",
    "paper_blueprint",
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
    path: Path, *, timeline: Timeline = "sim_time"
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scalar series of the first recording in an ``.rrd`` file.

    Returns ``{entity path: (index, values)}`` sorted by index, where the index is in seconds for
    ``timeline="sim_time"`` and in degrees for ``timeline="crank_angle"`` (integer millidegrees
    divided by 1000). ``values`` is 1-D for one series per entity, ``(N, k)`` for k series.
    Static data (series names, recording properties) is skipped.
    """
    reader = RrdReader(Path(path))
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if _SCALARS_COLUMN not in names or timeline not in names:
            continue
        index = batch.column(timeline)
        if pa.types.is_duration(index.type):
            index = index.cast(pa.int64())
        index_np = np.asarray(index.to_numpy(zero_copy_only=False), dtype=np.int64)
        parts.setdefault(chunk.entity_path, []).append(
            (index_np, _scalar_values(batch.column(_SCALARS_COLUMN)))
        )

    scale = _NS_PER_S if timeline == "sim_time" else _MDEG_PER_DEG
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for ent, pieces in parts.items():
        index = np.concatenate([p[0] for p in pieces])
        values = np.concatenate([p[1] for p in pieces])
        order = np.argsort(index, kind="stable")
        out[ent] = (index[order] / scale, values[order])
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


@functools.cache
def _min_max_lines() -> rr.SeriesLines:
    """The static style of a thinned series. Built once per process, when the first recorder is made:
    the first aggregation policy made imports pandas inside rerun (0.3 s), which in the middle of a
    real-time run put every actuator a second behind the crank."""
    return rr.SeriesLines(aggregation_policy="MinMax")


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
    """

    def __init__(self, path: Path, recording_id: str, *, app_id: str = "camless", flush_samples: int = 2000) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=False)
        self._rec.save(path)
        self._flush_samples = flush_samples
        self._thinned_style = _min_max_lines()  # now, not at the first batch (see there)
        self._entities: dict[str, _Batch] = {}
        self._tolerance: dict[str, Tolerance | None] = {}
        self._extrema: dict[str, bool] = {}
        self._groups: dict[str, _Batch] = {}
        self._thinning: dict[str, GroupThinning | None] = {}
        self._named: set[str] = set()
        self.samples_in = 0  # samples given, and samples sent (what thinning kept)
        self.samples_out = 0

    def scalars(self, entity: str, t_s: np.ndarray, crank_deg: np.ndarray, values: np.ndarray, *,
                tolerance: Tolerance | None = None, keep_extrema: bool = False) -> None:
        """One signal's samples; with a ``tolerance`` (the first call's counts) the batches are thinned,
        and with ``keep_extrema`` every local maximum and minimum is recorded as it is."""
        if not len(t_s):
            return
        if entity not in self._named:
            if tolerance is not None:
                check_tolerance(tolerance, entity)
            self._tolerance[entity] = tolerance
            self._extrema[entity] = keep_extrema
            self._name(entity, thinned=tolerance is not None)
        batch = self._entities.setdefault(entity, _Batch(("value",)))
        batch.add(t_s, crank_deg, {"value": values})
        if batch.count >= self._flush_samples:
            self._send(entity)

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
            self._send_group(base)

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
                self._name(f"{base}/{name}", thinned=False)
                self._rec.send_columns(f"{base}/{name}", indexes=indexes, columns=rr.Scalars.columns(scalars=v))
                self.samples_in += v.size
                self.samples_out += v.size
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
            self._name(f"{base}/{name}", thinned=tl is not None)
            last[name] = self._send_kept(f"{base}/{name}", t, crank, v, masks.get(name), tl, forced.get(name), has_anchor)
        batch.anchor = (float(t[-1]), float(crank[-1]), last)

    def _send(self, entity: str) -> None:
        batch = self._entities.get(entity)
        taken = batch.take() if batch is not None else None
        if taken is None:
            return
        t, crank, values = taken
        tol = self._tolerance.get(entity)
        if tol is None:
            self._rec.send_columns(entity, indexes=self._indexes(t, crank), columns=rr.Scalars.columns(scalars=values["value"]))
            self.samples_in += t.size
            self.samples_out += t.size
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

    def _name(self, entity: str, *, thinned: bool) -> None:
        """How the viewer draws a thinned series: its default averages a pixel's worth of samples,
        which turns the two samples of a step (or of a thinned stretch) into a line at their mean
        when zoomed out; min and max draw the envelope the full trace has. No name is given: the
        viewer's legend then shows the shortest path that tells the series apart (``intake/0/lift_m``
        beside ``exhaust/0/lift_m``), and a static chunk costs 1.5 kB per entity in the file."""
        if entity not in self._named:
            if thinned:
                self._rec.log(entity, self._thinned_style, static=True)
            self._named.add(entity)

    @staticmethod
    def _indexes(t: np.ndarray, crank: np.ndarray) -> list:
        return [
            rr.TimeColumn("sim_time", duration=np.round(t * _NS_PER_S).astype(np.int64).astype("timedelta64[ns]")),
            rr.TimeColumn("crank_angle", sequence=np.round(crank * _MDEG_PER_DEG).astype(np.int64)),
        ]

    def text(self, entity: str, t_s: float, crank_deg: float, text: str, level: str = "INFO") -> None:
        self._rec.set_time("sim_time", duration=np.timedelta64(int(round(t_s * _NS_PER_S)), "ns"))
        self._rec.set_time("crank_angle", sequence=int(round(crank_deg * _MDEG_PER_DEG)))
        self._rec.log(entity, rr.TextLog(text, level=level))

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

    def _send_all(self) -> None:
        for entity in list(self._entities):
            self._send(entity)
        for base in list(self._groups):
            self._send_group(base)

    def flush(self) -> None:
        self._send_all()
        self._rec.flush(timeout_sec=10.0)

    def close(self) -> None:
        """Send what is buffered and close the file (writes its footer)."""
        try:
            self._send_all()
        finally:
            self._rec.disconnect()


def run_blueprint(valve_paths: Iterable[str], cylinders: Iterable[int]) -> rrb.Blueprint:
    """One panel per cylinder (its valves' lift beside the commanded lift), then engine and drive views.

    ``valve_paths`` are ``cyl/<n>/<kind>/<i>``; every path a view names is recorded by a process of
    the run (the actuators record ``<valve>/<signal>`` for :data:`VALVE_SIGNALS`, the engine
    ``engine/*`` and ``cyl/<n>/piston_m``).
    """
    valves = list(valve_paths)
    panels = []
    for cyl in cylinders:
        mine = [v for v in valves if v.startswith(cylinder_path(cyl) + "/")]
        if not mine:
            continue
        contents = [f"/{v}/{s}" for v in mine for s in ("lift_m", "commanded_lift_m")]
        panels.append(rrb.TimeSeriesView(name=f"cylinder {cyl}", origin="/", contents=contents))
    engine = rrb.TimeSeriesView(name="engine speed", origin="/", contents=["/engine/engine_speed_rpm"])
    load = rrb.TimeSeriesView(name="load", origin="/", contents=["/engine/load"])
    drive = rrb.TimeSeriesView(name="drive voltage", origin="/", contents=[f"/{v}/voltage_V" for v in valves])
    events = rrb.TextLogView(name="valve events", origin="/", contents=[f"/{v}/events" for v in valves])
    cyls = sorted({int(v.split("/")[1]) for v in valves})
    strategy = rrb.TimeSeriesView(name="strategy version", origin="/", contents=["/strategy/version"])
    changes = rrb.TextLogView(name="strategy changes", origin="/", contents=["/strategy/log", *[f"/cyl/{c}/strategy" for c in cyls]])
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Grid(*panels), rrb.Horizontal(engine, load, drive, strategy), rrb.Horizontal(events, changes), row_shares=[3, 1, 1]
        ),
        collapse_panels=True,
    )


def write_blueprint_part(path: Path, recording_id: str, blueprint: rrb.Blueprint, *, app_id: str = "camless") -> Path:
    """A part file holding the recording properties and the blueprint (written by the launcher)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=True)
    try:
        rec.save(path)
        rec.send_blueprint(blueprint)
    finally:
        rec.disconnect()
    return path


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
