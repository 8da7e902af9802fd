"""The default maps' full-load intake closing against the simulated valve (docs/model.md 19.7).

The maps' full-load closing is calibrated in lockstep runs of one cylinder, open loop, the PZT valve the
engine runs (``python -m camless.app.load_timing full-load``). What would make this fail: an edit of the
valve, the gas model, the lift rule or the maps that moves the run's best closing by 10 deg or more at
3000 rpm (where the idealised lifts and the simulated valve disagree most) without recalibrating the row.
"""

from __future__ import annotations

import pytest

from camless.app.load_timing import in_run_full_load_eta_v
from scheduler.timing_map import default_maps

pytestmark = pytest.mark.integration


def test_the_shipped_full_load_closing_is_the_runs_best_at_3000_rpm() -> None:
    rpm = 3000.0
    shipped = default_maps().intake.at(rpm, 1.0)
    here = in_run_full_load_eta_v(rpm, shipped.close_deg, shipped.lift_m)
    # The neighbours with the lift rule's lift for their windows, as the calibration tried them. Lockstep runs are
    # deterministic, so no noise needs a margin; the 1e-3 is a tie: the settled windows' eta_v spreads 0.006 about
    # its mean in one run (4000 rpm: 0.675-0.681 over 23 windows), and the valve's ratchet makes eta_v a staircase
    # in the closing, so a neighbour within 1e-3 of the shipped closing is as good, not better (measured with the
    # candidate maps: 572 deg 0.812, 562 deg 0.808, 582 deg 0.806).
    for moved in (shipped.close_deg - 10.0, shipped.close_deg + 10.0):
        other = in_run_full_load_eta_v(rpm, moved)
        assert here >= other - 1e-3, (moved, other, here)
