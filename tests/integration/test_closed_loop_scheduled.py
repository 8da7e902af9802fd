"""The shipped closed-loop-scheduled scenario end to end (in process: the same results as over processes): the
issue's opening targets on every event of the run, not only on one event from rest per row (docs/model.md 22.4)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from camless.app.inprocess import run_in_process
from camless.app.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.integration
def test_every_event_of_the_scheduled_closed_loop_run_peaks_within_3_percent_and_holds_within_0_2_mm(tmp_path: Path) -> None:
    sc = load_scenario(ROOT / "scenarios" / "closed-loop-scheduled.toml")
    res = run_in_process(sc, tmp_path / "run", say=lambda *a, **k: None, install_signal_handlers=False)
    assert res.exit_code == 0, res.message
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    events = [r for evs in summary["events"].values() for r in evs]
    assert len(events) >= 390  # 396: 8 valves, 3 s of the ramp
    # the lifts are the schedule's rows at 1000 V (part load 9 mm stepped to 8, full 10 mm)
    assert {round(r["commanded_lift_m"] * 1e3, 6) for r in events} == {8.0, 10.0}
    over = [(r["peak_lift_m"] - r["commanded_lift_m"]) / r["commanded_lift_m"] for r in events]
    assert max(over) <= 0.03, max(over)  # the 3 % (at most 1.5 % measured)
    assert all(r["hold_ripple_m"] is not None and r["hold_ripple_m"] <= 0.2e-3 for r in events)  # 0.2 mm (0.13 measured)
    assert all(0.0 < r["seating_velocity_m_s"] <= 0.05 for r in events)  # 0.05 m/s at 1000 rpm is the strictest (0.034)
    # the timing learned, not searched: the first event at a new point (the 8 -> 10 mm change at 1750-1800 rpm,
    # each valve once) may miss, as the issue allows for the first three cycles at a new operating point
    off = [r for r in events if r["status"] != ["ok"]]
    assert len(off) <= 4, [(r["cycle"], r["status"]) for r in off]  # 1 measured (a close 1.09 deg late)
    assert all(r["status"] == ["late_close"] for r in off)  # no lift short, no late open
