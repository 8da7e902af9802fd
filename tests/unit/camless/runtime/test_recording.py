"""camless.runtime.recording: traces -> .rrd -> traces, and a blueprint that names only recorded entities."""

from __future__ import annotations

from pathlib import Path
import warnings

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from valve_actuator.paper.study import TRACE_COLUMNS
import pytest

from camless.runtime.recording import (
    PartRecorder,
    blueprint_view_paths,
    entity_path,
    is_complete,
    read_scalars,
    record_traces,
    recording_ids,
)

N = 12_000  # samples: 0.12 s at 10 us, the paper study's size
DT_S = 1e-5  # s
# the trace columns of the paper study, less the two indexes (one source: study.TRACE_COLUMNS)
PAPER_KEYS = tuple(k for k in TRACE_COLUMNS if k not in ("t_s", "crank_angle_deg"))


def traces(seed: int = 0, keys: tuple[str, ...] = PAPER_KEYS) -> dict[str, np.ndarray]:
    """Random values (every float64 bit pattern matters for the exactness check) on a real time base."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT_S
    out = {"t_s": t, "crank_angle_deg": 6000.0 * t}  # deg; 1000 RPM
    for key in keys:
        out[key] = rng.standard_normal(N) * 1e-3
    if "pzt_clutch" in keys:
        out["pzt_clutch"] = rng.integers(-1, 2, N).astype(np.float64)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    tr = traces()
    path = tmp_path_factory.mktemp("rrd") / "nested" / "paper.rrd"
    assert record_traces(path, tr, recording_id="test-run-1") == path
    return path, tr


def test_entity_paths() -> None:
    assert entity_path("pzt_v_a_V") == "/paper/pzt/v_a_V"
    assert entity_path("cam_valve_m", "/study/") == "/study/cam/valve_m"
    assert entity_path("engine_speed_rpm") == "/paper/engine_speed_rpm"


def test_file_is_complete_and_carries_the_recording_id(recorded) -> None:
    path, _ = recorded
    assert is_complete(path)  # disconnect() wrote the footer
    assert recording_ids(path) == ["test-run-1"]


def test_every_trace_but_the_indexes_is_an_entity(recorded) -> None:
    path, tr = recorded
    series = read_scalars(path)
    assert set(series) == {entity_path(k) for k in PAPER_KEYS}


def test_values_round_trip_exactly(recorded) -> None:
    path, tr = recorded
    series = read_scalars(path)
    for key in PAPER_KEYS:
        _, values = series[entity_path(key)]
        # float64 in, Scalars (list<double>) stored: no conversion, so bit-for-bit equal.
        np.testing.assert_array_equal(values, tr[key], err_msg=key)


def test_sim_time_round_trips_to_the_nanosecond(recorded) -> None:
    path, tr = recorded
    series = read_scalars(path)
    for key in PAPER_KEYS:
        time_s, _ = series[entity_path(key)]
        # The timeline holds whole ns, round(t_s * 1e9): exactly those ticks come back (the s
        # returned are ticks / 1e9, so compare ticks) ...
        np.testing.assert_array_equal(np.round(time_s * 1e9), np.round(tr["t_s"] * 1e9))
        # ... which is t_s to half a ns (+ float rounding), far below the 10 us step.
        np.testing.assert_allclose(time_s, tr["t_s"], rtol=0, atol=0.5e-9 + 1e-15)


def test_crank_angle_timeline_round_trips_to_the_millidegree(recorded) -> None:
    path, tr = recorded
    crank_deg, values = read_scalars(path, timeline="crank_angle")[entity_path("pzt_valve_m")]
    # Sequence timelines are integers: millidegrees, so half a millidegree at most, far below the
    # 0.06 deg the crank turns per 10 us sample at 1000 RPM.
    np.testing.assert_allclose(crank_deg, tr["crank_angle_deg"], rtol=0, atol=0.5e-3 + 1e-9)
    np.testing.assert_array_equal(values, tr["pzt_valve_m"])


def test_blueprint_names_only_recorded_paths_and_shows_all(recorded) -> None:
    path, _ = recorded
    views = blueprint_view_paths(path)  # read back from the file, as the viewer will
    recorded_paths = set(read_scalars(path))
    named = [p for paths in views.values() for p in paths]
    assert set(named) <= recorded_paths, set(named) - recorded_paths
    assert set(named) == recorded_paths  # every recorded series is in some view
    comparisons = {name: paths for name, paths in views.items() if "cam vs PZT" in name}
    assert sorted(comparisons.values()) == [
        ["/paper/cam/lifter_m", "/paper/pzt/lifter_m"],
        ["/paper/cam/valve_m", "/paper/pzt/valve_m"],
    ]


def test_blueprint_drops_views_of_missing_traces(tmp_path: Path) -> None:
    keys = ("cam_valve_m", "pzt_valve_m", "pzt_v_a_V", "engine_speed_rpm")
    path = record_traces(tmp_path / "few.rrd", traces(keys=keys), entity_root="few")
    views = blueprint_view_paths(path)
    named = {p for paths in views.values() for p in paths}
    assert named == set(read_scalars(path)) == {entity_path(k, "few") for k in keys}
    assert "/few/engine_speed_rpm" in views["Other traces"]
    assert not any("Gear" in name for name in views)


def test_second_recording_in_one_process(recorded, tmp_path: Path) -> None:
    first_path, first = recorded
    second = traces(seed=1)
    second_path = record_traces(tmp_path / "second.rrd", second, app_id="camless-2")
    ids = recording_ids(second_path)
    assert len(ids) == 1 and ids != ["test-run-1"]  # recording_id=None: a fresh random id
    assert is_complete(second_path)
    for key in ("pzt_valve_m", "cam_valve_m"):
        np.testing.assert_array_equal(read_scalars(second_path)[entity_path(key)][1], second[key])
        # The first file is untouched by the second stream.
        np.testing.assert_array_equal(read_scalars(first_path)[entity_path(key)][1], first[key])


def test_no_blueprint_on_request(tmp_path: Path) -> None:
    path = record_traces(tmp_path / "bare.rrd", traces(), blueprint=False)
    assert blueprint_view_paths(path) == {}
    assert len(read_scalars(path)) == len(PAPER_KEYS)


def test_bad_traces_are_rejected(tmp_path: Path) -> None:
    tr = traces()
    del tr["t_s"]
    with pytest.raises(KeyError, match="t_s"):
        record_traces(tmp_path / "a.rrd", tr)
    tr = traces()
    tr["pzt_valve_m"] = tr["pzt_valve_m"][:-1]
    with pytest.raises(ValueError, match="pzt_valve_m"):
        record_traces(tmp_path / "b.rrd", tr)
    tr = traces()
    tr["crank_angle_deg"] = np.mod(tr["crank_angle_deg"], 360.0)  # wrapped: the timeline would fold
    with pytest.raises(ValueError, match="crank_angle_deg"):
        record_traces(tmp_path / "c.rrd", tr)
    assert not any(tmp_path.iterdir())  # validation happens before any file is opened


def _two_parts(tmp_path: Path) -> list[Path]:
    from camless.runtime.recording import PartRecorder

    parts = []
    for i, name in enumerate(("a", "b")):
        rec = PartRecorder(tmp_path / f"{name}.rrd", recording_id="merge-test", flush_samples=7)
        t = np.arange(20) * 1e-4 + i  # s: a 0.1 ms grid, the second part a second later
        rec.scalar_group(f"cyl/1/intake/{i}", t, 6.0 * 1000.0 * t, {"lift_m": np.linspace(0.0, 0.01, t.size), "clutch": np.ones(t.size)})
        rec.close()
        parts.append(tmp_path / f"{name}.rrd")
    return parts


def test_grouped_samples_are_batched_and_all_arrive_merged(tmp_path: Path) -> None:
    from camless.runtime.recording import merge_parts

    out = merge_parts(_two_parts(tmp_path), tmp_path / "run.rrd")
    series = read_scalars(out)
    for i in (0, 1):
        t, lift = series[f"/cyl/1/intake/{i}/lift_m"]
        assert t.size == 20 and lift[-1] == pytest.approx(0.01, abs=1e-12)  # m: every sample, the last batch included
        assert series[f"/cyl/1/intake/{i}/clutch"][1].tolist() == [1.0] * 20


def test_a_merge_told_to_stop_leaves_the_parts_and_no_recording(tmp_path: Path) -> None:
    from camless.runtime.recording import MergeInterrupted, merge_parts

    parts = _two_parts(tmp_path)
    with pytest.raises(MergeInterrupted):
        merge_parts(parts, tmp_path / "run.rrd", should_stop=lambda: True)
    assert not (tmp_path / "run.rrd").exists() and not (tmp_path / "run.rrd.tmp").exists()
    assert all(p.exists() for p in parts)
    merge_parts(parts, tmp_path / "run.rrd", should_stop=lambda: False)  # the control: the same merge, let run
    assert (tmp_path / "run.rrd").exists()


def _text_rows(path: Path, entity: str) -> list[tuple[int, int, str, str]]:
    """(sim_time ns, crank mdeg, text, level) of every text line of ``entity``, in file order."""
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RerunWarning)  # a file still being written has no footer yet
        chunks = list(RrdReader(path).stream())
    for chunk in chunks:
        if chunk.is_static or chunk.entity_path.strip("/") != entity:
            continue
        b = chunk.to_record_batch()
        if "TextLog:text" not in b.schema.names:
            continue
        t = b.column("sim_time").cast(pa.int64()).to_pylist()
        c = b.column("crank_angle").to_pylist()
        text = [r[0] for r in b.column("TextLog:text").to_pylist()]
        level = [r[0] for r in b.column("TextLog:level").to_pylist()]
        rows += list(zip(t, c, text, level, strict=True))
    return rows


def test_text_lines_are_batched_with_the_samples_and_keep_their_instants(tmp_path: Path) -> None:
    """An actuator buffers its event lines; they go out with the next batch of samples, each at its own instant."""
    rec = PartRecorder(tmp_path / "p.rrd", "text-batch-0001", flush_samples=100, flush_texts=1000)
    lines = [(0.0123 * (k + 1), 7.5 * (k + 1), f"event {k}", "WARN" if k == 2 else "INFO") for k in range(5)]
    for t, crank, text, level in lines[:3]:
        rec.text("cyl/1/intake/0/events", t, crank, text, level=level)
    rec.flush()  # a flush sends what is buffered, with no samples due
    mid = _text_rows(tmp_path / "p.rrd", "cyl/1/intake/0/events")
    for t, crank, text, level in lines[3:]:
        rec.text("cyl/1/intake/0/events", t, crank, text, level=level)
    t = np.arange(100) * 1e-4
    rec.scalar_group("cyl/1/intake/0", t, t * 6e3, {"lift_m": t})  # 100 samples: the batch is due, the lines go with it
    assert rec._texts == {}
    rec.close()
    rows = _text_rows(tmp_path / "p.rrd", "cyl/1/intake/0/events")
    expected = [(round(t * 1e9), round(c * 1e3), text, level) for t, c, text, level in lines]
    assert [r[2] for r in mid] == ["event 0", "event 1", "event 2"]
    assert rows == expected


def test_thinned_batches_join_up_and_stay_within_their_tolerances(tmp_path: Path) -> None:
    """Three batches of a thinned signal and a thinned group, read back from the file: the line through
    the recorded samples stays within each tolerance everywhere, across the batch boundaries too."""
    from camless.runtime.recording import GroupThinning, PartRecorder

    t = np.arange(2500) * 1e-4  # s: a 0.1 ms grid; batches of 1000 samples, given in 20 ms pieces
    crank = 6000.0 * t
    smooth = 5e-3 * (1.0 - np.cos(2.0 * np.pi * 7.0 * t)) + 1e-4 * np.sin(2.0 * np.pi * 600.0 * t)  # m: a lift with ringing
    steps = np.where(np.sin(2.0 * np.pi * 40.0 * t) > 0.3, 1000.0, 0.0)  # V: a drive voltage
    rec = PartRecorder(tmp_path / "part.rrd", recording_id="thin-test", flush_samples=1000)
    thinning = GroupThinning({"lift_m": (5e-6, 0.01), "voltage_V": 0.0})
    for i in range(0, t.size, 200):
        piece = slice(i, i + 200)
        rec.scalar_group("cyl/1/intake/0", t[piece], crank[piece], {"lift_m": smooth[piece], "voltage_V": steps[piece]}, thinning=thinning)
        rec.scalars("cyl/1/piston_m", t[piece], crank[piece], smooth[piece], tolerance=1e-4, keep_extrema=True)
    rec.close()
    assert rec.samples_out < 0.4 * rec.samples_in  # it thins (the smooth signal needs under a third of its samples)
    series = read_scalars(tmp_path / "part.rrd")
    for path, full, tol in (("/cyl/1/intake/0/lift_m", smooth, np.maximum(5e-6, 0.01 * np.abs(smooth))),
                            ("/cyl/1/intake/0/voltage_V", steps, 0.0), ("/cyl/1/piston_m", smooth, 1e-4)):
        tk, vk = series[path]
        assert tk[0] == 0.0 and tk[-1] == pytest.approx(t[-1], abs=1e-12)  # s: both ends of the trace
        assert np.all(np.diff(tk) > 0.0)  # no sample twice (a batch's first is the one before's last)
        err = np.abs(np.interp(t, tk, vk) - full)
        # the recorded times are whole ns: 1e-12 of the value is the interpolation's round-off
        assert np.all(err <= tol + 1e-12 * np.abs(full).max()), path
    _, volts = series["/cyl/1/intake/0/voltage_V"]
    assert set(volts.tolist()) == {0.0, 1000.0}  # a step signal's values are sent as they are
    tk, vk = series["/cyl/1/piston_m"]
    turns = t[1:-1][(np.diff(smooth)[:-1] > 0) & (np.diff(smooth)[1:] <= 0)]
    assert set(np.round(turns, 9)) <= set(np.round(tk, 9))  # s: every local maximum kept
    assert vk.max() == smooth.max()  # as it is, not rounded


@pytest.mark.parametrize("bad", [-1e-6, float("nan"), (1e-6, -0.01), (1e-6, 0.01, 0.1), "1e-6", True])
def test_a_bad_tolerance_is_refused_before_anything_is_recorded(tmp_path: Path, bad) -> None:
    from camless.runtime.recording import GroupThinning, PartRecorder

    with pytest.raises(ValueError, match="a tolerance is a finite number"):
        GroupThinning({"lift_m": bad})
    rec = PartRecorder(tmp_path / "part.rrd", recording_id="bad-tolerance")
    try:
        with pytest.raises(ValueError, match="cyl/1/piston_m"):
            rec.scalars("cyl/1/piston_m", [0.0], [0.0], [0.0], tolerance=bad)
    finally:
        rec.close()
