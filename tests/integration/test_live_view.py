"""Live viewing and the review blueprint, in the real headless rerun viewer.

    test: open_viewer(headless)  -- the viewer, detached, on 127.0.0.1:<free port>
    camless run single-cylinder --view-url rerun+http://127.0.0.1:<port>/proxy
      launcher, engine, scheduler, 2 actuators: each tees its recording stream into the viewer and its part file
    the viewer shows the run's recording as it comes; DIR/run.rrd is merged at the end as always

Then run.rrd itself is opened in a fresh viewer and every view of every tab of its blueprint is shot:
each one draws something (coloured pixels; the viewer's own chrome is grey, an empty view has none:
tests/integration/test_viewer_check.py holds that negative control).
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from camless.runtime.recording import read_scalars, recording_ids
from tests.integration.test_run import ROOT, assert_no_process_left
from tests.support.requires import require_viewer
from tests.support.viewer import inspect_in_viewer

pytestmark = pytest.mark.integration

RUN_TIMEOUT_S = 300.0  # the whole run, processes started and stopped, on a loaded 2-core machine


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A multi-process run streamed into a headless viewer; what the viewer held while it ran and at its end."""
    from rerun.experimental import ViewerClient

    from camless.app.live import _alive, open_viewer, stop_viewer

    require_viewer()
    base = tmp_path_factory.mktemp("live")
    out = base / "run"
    viewer = open_viewer(base / "viewer.log", headless=True)
    proc = None
    try:
        client = ViewerClient.connect(viewer.url)
        proc = subprocess.Popen([sys.executable, "-m", "camless", "run", "single-cylinder", "--out", str(out), "--view-url", viewer.url],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        deadline = time.monotonic() + RUN_TIMEOUT_S
        during: list[int] = []  # the crank_angle the viewer had reached, polled while the run went on
        while proc.poll() is None and time.monotonic() < deadline:
            for r in client.get_state().recordings:
                during += [t.end for t in r.timelines if t.name == "crank_angle"]
            time.sleep(0.5)
        stdout, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        state = client.get_state()
        yield {"out": out, "code": proc.returncode, "stdout": stdout, "during": during, "state": state, "url": viewer.url}
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()  # the launcher by its PID; its roles stop when its liveliness token goes
            proc.wait(timeout=30)
        stop_viewer(viewer.pid)
        assert not _alive(viewer.pid), f"viewer pid {viewer.pid} still running"


def test_a_run_streams_into_a_viewer_while_it_goes_and_still_writes_run_rrd(live_run):
    out = live_run["out"]
    assert live_run["code"] == 0, live_run["stdout"]
    assert f"streamed into the viewer at {live_run['url']}" in live_run["stdout"]
    (run_id,) = recording_ids(out / "run.rrd")
    assert (out / "summary.json").exists()
    state = live_run["state"]
    (rec,) = [r for r in state.recordings if r.store_id.endswith(run_id)]  # one recording, the run's, from every process
    # by the end the viewer holds the whole run: its crank_angle timeline ends where the merged file's does
    crank_end = {t.name: t.end for t in rec.timelines}["crank_angle"]
    angle, _ = read_scalars(out / "run.rrd", timeline="crank_angle")["/cyl/1/intake/0/lift_m"]
    assert crank_end == round(angle[-1] * 1000)  # mdeg, the same integer ticks
    assert {"cylinder 1", "cylinder 1 lift vs crank angle", "open error (deg)"} <= {v.name for v in state.views}  # the blueprint came live
    assert_no_process_left(out)


def test_every_view_of_the_review_blueprint_draws_something(live_run, tmp_path):
    out = live_run["out"]
    assert live_run["code"] == 0, live_run["stdout"]
    report = inspect_in_viewer(out / "run.rrd", timeout_s=240, screenshot_dir=tmp_path / "shots")
    expected = {
        "cylinder 1", "cylinder 1 lift vs crank angle", "engine speed", "load", "drive voltage",
        "open error (deg)", "close error (deg)", "peak lift (mm)", "hold ripple (mm): peak to peak, 2 ms after the latch to the close",
        "seating velocity (m/s)",
        "drive energy per event (J): drawn, and with charge recovery", "brake energy per event (J)",
        "strategy version: accepted, and each event's", "strategy and faults",
        "volumetric efficiency", "residual gas fraction", "IMEP net (bar)", "PMEP (bar)", "peak cylinder pressure (bar)",
        "trapped air (mg)", "strategy and faults, gas", "valve events", "strategy changes",
    }
    assert set(report.view_names) == expected
    empty = {v.name: v.coloured_pixels for v in report.views if v.coloured_pixels == 0}
    assert not empty, f"views that drew nothing: {empty} (screenshots in {tmp_path / 'shots'})"
    # the lift views draw curves, not a stray dot: a 10 mm event is hundreds of coloured pixels at any window size
    for name in ("cylinder 1", "cylinder 1 lift vs crank angle"):
        assert report.view(name).coloured_pixels > 1000, (name, report.view(name))
    assert all(v.settled for v in report.views), [v.name for v in report.views if not v.settled]
