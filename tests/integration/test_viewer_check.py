"""The headless-viewer check itself: a recording with two plotted views and one empty view, looked at
in the real rerun viewer. Plots must show coloured pixels; the view over a path with no data must not
(the negative control that keeps the check honest)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb

from tests.support.viewer import inspect_in_viewer
from tests.support.requires import require_viewer

pytestmark = pytest.mark.integration

N = 400  # samples per entity
DT_NS = 100_000  # 0.1 ms


def _write_rrd(path: Path) -> None:
    rec = rr.RecordingStream("camless", recording_id="viewer-check-0001")
    rec.save(str(path))
    t_ns = np.arange(N, dtype=np.int64) * DT_NS
    phase = t_ns * 1e-9 * 2 * np.pi * 25  # 25 Hz: a full swing within the 40 ms shown
    for cyl in (1, 2):
        lift_m = 0.004 * (1 - np.cos(phase + cyl))  # m, 0..8 mm
        rec.send_columns(
            f"cyl/{cyl}/intake/0/lift_m",
            indexes=[rr.TimeColumn("sim_time", duration=np.timedelta64(1, "ns") * t_ns)],
            columns=rr.Scalars.columns(scalars=lift_m),
        )
    rec.send_blueprint(
        rrb.Blueprint(
            rrb.Grid(
                rrb.TimeSeriesView(name="cylinder 1", origin="/cyl/1", contents=["/cyl/1/intake/0/lift_m"]),
                rrb.TimeSeriesView(name="cylinder 2", origin="/cyl/2", contents=["/cyl/2/intake/0/lift_m"]),
                rrb.TimeSeriesView(name="no data", origin="/cyl/9", contents=["/cyl/9/intake/0/lift_m"]),
            )
        )
    )
    rec.disconnect()


def test_plotted_views_show_colour_and_an_empty_view_none(tmp_path: Path) -> None:
    require_viewer()
    rrd = tmp_path / "check.rrd"
    _write_rrd(rrd)
    assert rrd.stat().st_size > 0

    report = inspect_in_viewer(rrd, timeout_s=60, screenshot_dir=tmp_path / "shots")

    assert sorted(report.view_names) == ["cylinder 1", "cylinder 2", "no data"]
    for name in ("cylinder 1", "cylinder 2"):
        v = report.view(name)
        assert v.view_class == "TimeSeries"
        assert v.screenshot is not None and v.screenshot.stat().st_size > 0
        # a 400-sample line across a ~460 px wide plot: well over a thousand coloured pixels
        assert v.coloured_pixels > 300, (name, v.coloured_pixels, v.screenshot)
    empty = report.view("no data")
    assert empty.screenshot is not None
    assert empty.coloured_pixels == 0, (empty.coloured_pixels, empty.screenshot)
    assert report.viewer_version is not None and report.viewer_version.startswith("0.41")
    assert report.total_s < 60
