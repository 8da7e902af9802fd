"""camless.runtime.recording.read_recording: a whole recording back, both timelines of every row, or a clear refusal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from camless.runtime.recording import PartRecorder, RecordingUnreadable, read_recording, read_scalars

RID = "read-recording-0001"


def _write(path: Path) -> None:
    rec = PartRecorder(path, RID, flush_samples=300)  # several chunks per entity
    t = np.sort(np.random.default_rng(3).uniform(0.0, 0.5, 1000))  # irregular instants
    rec.scalar_group("cyl/1/intake/0", t, 6000.0 * t, {"lift_m": np.sin(t), "voltage_V": 150.0 * np.cos(t)})
    rec.scalars("engine/load", [0.0, 0.25, 0.25], [0.0, 1500.0, 1500.0], [0.4, 0.5, 0.6])  # an instant twice
    rec.text("strategy/log", 0.1, 600.0, "v2 accepted")
    rec.text("cyl/1/intake/0/events", 0.2, 1200.0, "cycle 0: late", level="WARN")
    rec.strip2d("cyl/1/gas/p_V", 0.3, 1800.0, np.array([[1.0, 2.0], [3.0, 4.0]]))
    rec.figures("cyl/1/intake/0/event", 0.12, 720.0, {"open_error_deg": 0.5, "peak_lift_mm": 9.8})
    rec.figures("cyl/1/intake/0/event", 0.24, 1440.0, {"open_error_deg": -0.25, "peak_lift_mm": None})  # a skipped event: none
    rec.close()
    points = rr.RecordingStream("camless", recording_id=RID, send_properties=False)  # k series drawn as points
    points.save(path.with_name("points.rrd"))
    points.log("cyl/1/intake/0/timing_error_deg", rr.SeriesPoints(names=["open", "close"]), static=True)
    points.send_columns("cyl/1/intake/0/timing_error_deg", indexes=[rr.TimeColumn("sim_time", duration=[0.1, 0.2])],
                        columns=rr.Scalars.columns(scalars=np.array([[0.1, -0.2], [0.05, 0.3]])))
    points.disconnect()


def test_every_row_comes_back_with_both_timelines(tmp_path: Path) -> None:
    path = tmp_path / "part.rrd"
    _write(path)
    got = read_recording(path)
    assert got.recording_id == RID and got.application_id == "camless"
    by_t, by_crank = read_scalars(path), read_scalars(path, timeline="crank_angle")
    assert sorted(got.scalars) == sorted(by_t)
    for ent, (t, v) in by_t.items():
        rows = got.scalars[ent]
        np.testing.assert_array_equal(rows.t_s, t)
        np.testing.assert_array_equal(rows.t_ns, np.round(t * 1e9).astype(np.int64))
        np.testing.assert_array_equal(rows.crank_angle_deg, by_crank[ent][0])
        np.testing.assert_array_equal(rows.values, v)
    assert got.scalars["/cyl/1/intake/0/lift_m"].names == ()  # PartRecorder names no series: the legend shows the path
    np.testing.assert_array_equal(got.scalars["/engine/load"].values, [0.4, 0.5, 0.6])  # the repeated instant in stored order
    log = got.texts["/cyl/1/intake/0/events"]
    assert (log.texts, log.levels, list(log.t_s), list(log.crank_angle_deg)) == (["cycle 0: late"], ["WARN"], [0.2], [1200.0])
    assert got.texts["/strategy/log"].texts == ["v2 accepted"]
    assert got.skipped == {"/cyl/1/gas/p_V": "LineStrips2D:strips"}
    # a valve's per-event figures, one entity with a component each, come back as a series per figure
    opened, peak = got.scalars["/cyl/1/intake/0/event/open_error_deg"], got.scalars["/cyl/1/intake/0/event/peak_lift_mm"]
    assert (list(opened.t_s), list(opened.crank_angle_deg), list(opened.values)) == ([0.12, 0.24], [720.0, 1440.0], [0.5, -0.25])
    assert (list(peak.t_s), list(peak.values)) == ([0.12], [9.8])  # recorded as NaN (the viewer leaves a gap), read as no row
    assert "/cyl/1/intake/0/event" not in got.scalars
    pts = read_recording(tmp_path / "points.rrd").scalars["/cyl/1/intake/0/timing_error_deg"]
    assert pts.names == ("open", "close") and pts.values.shape == (2, 2)
    assert np.isnan(pts.crank_angle_deg).all()  # logged on sim_time only


def test_a_file_whose_writer_was_killed_is_refused(tmp_path: Path) -> None:
    live = tmp_path / "live.rrd"
    rec = PartRecorder(live, RID)
    try:
        rec.scalars("engine/load", np.arange(5.0), np.arange(5.0), np.ones(5))
        rec.flush()
        path = tmp_path / "killed.rrd"
        path.write_bytes(live.read_bytes())  # what a kill leaves: flushed, never closed, so no footer
    finally:
        rec.close()
    with pytest.warns(Warning, match="no footer"):  # rerun's own warning: it reads what is there
        assert "/engine/load" in read_scalars(path)  # the data is there; only a whole file is exported
    with pytest.raises(RecordingUnreadable, match="no footer"):
        read_recording(path)
    assert read_recording(live).scalars["/engine/load"].values.size == 5  # closed, the same file is whole


@pytest.mark.parametrize("content", [b"", b"not an rrd at all", None])
def test_what_is_not_an_rrd_is_refused(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "x.rrd"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingUnreadable, match="no such file" if content is None else "not a readable rrd"):
        read_recording(path)
