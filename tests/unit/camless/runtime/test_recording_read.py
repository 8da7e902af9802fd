"""camless.runtime.recording, reading back: only the entities asked for, and 2-D line strips (p-V loops)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from camless.runtime.recording import PartRecorder, read_line_strips, read_scalars, record_traces


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    t = np.arange(3000) * 1e-5  # s
    rng = np.random.default_rng(1)
    traces = {"t_s": t, "crank_angle_deg": 6000.0 * t, **{k: rng.standard_normal(t.size) for k in ("cam_valve_m", "pzt_v_a_V", "pzt_x_a_m")}}
    return record_traces(tmp_path_factory.mktemp("rrd") / "paper.rrd", traces, recording_id="read-test-1")


def test_read_scalars_reads_only_the_entities_asked_for(recorded) -> None:
    every = read_scalars(recorded)
    asked = ["/paper/pzt/v_a_V", "paper/cam/valve_m"]  # with and without the leading slash
    some = read_scalars(recorded, entities=asked)
    assert sorted(some) == ["/paper/cam/valve_m", "/paper/pzt/v_a_V"] and "/paper/pzt/x_a_m" in every
    for ent in some:
        np.testing.assert_array_equal(some[ent][0], every[ent][0])
        np.testing.assert_array_equal(some[ent][1], every[ent][1])
    assert read_scalars(recorded, entities=["/paper/not_recorded"]) == {}


def test_line_strips_round_trip_with_their_instants(tmp_path: Path) -> None:
    rec = PartRecorder(tmp_path / "engine.rrd", "strips-test-1")
    loops = {0.12: np.column_stack([np.linspace(50.0, 550.0, 30), np.linspace(1.0, 40.0, 30)]),  # cm^3, bar
             0.24: np.column_stack([np.linspace(60.0, 500.0, 7), np.linspace(2.0, 30.0, 7)])}
    for t_s, pts in loops.items():
        rec.strip2d("cyl/1/gas/p_V", t_s, 6000.0 * t_s, pts)
    rec.strip2d("cyl/2/gas/p_V", 0.3, 1800.0, loops[0.12])
    rec.close()
    got = read_line_strips(tmp_path / "engine.rrd", entities=["/cyl/1/gas/p_V"])
    assert list(got) == ["/cyl/1/gas/p_V"]  # the other cylinder's was not asked for
    assert [t for t, _ in got["/cyl/1/gas/p_V"]] == pytest.approx([0.12, 0.24], abs=1e-9)  # s: whole ns on the timeline
    for (_, pts), want in zip(got["/cyl/1/gas/p_V"], loops.values(), strict=True):
        np.testing.assert_allclose(pts, want, rtol=1e-6)  # the viewer stores points as float32
    by_angle = read_line_strips(tmp_path / "engine.rrd", entities=["/cyl/1/gas/p_V"], timeline="crank_angle")
    assert [a for a, _ in by_angle["/cyl/1/gas/p_V"]] == pytest.approx([720.0, 1440.0], abs=1e-3)  # deg: millidegree ticks
