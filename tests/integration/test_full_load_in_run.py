"""The default maps' full-load intake closing against the simulated valve (docs/model.md 19.7).

The maps' full-load closing is calibrated in lockstep runs of one cylinder, open loop, the PZT valve the
engine runs (``python -m camless.app.load_timing full-load``): the earliest closing whose in-run eta_v is
within 0.003 of the run's best at that speed (``chosen_in_run_closing``), except at 3000 rpm, where that
closing (564 deg) left the actuator short of its lift and the run's best is taken (``FULL_LOAD_FEASIBLE_DEG``).
What would make this fail: an edit of the valve, the gas model, the lift rule or the maps that moves the
run's best at 3000 rpm (where the idealised lifts and the simulated valve disagree most) by 8 deg or more,
or takes the rule's band away from it, without recalibrating the row.
"""

from __future__ import annotations

import pytest

from camless.app.load_timing import FULL_LOAD_FEASIBLE_DEG, chosen_in_run_closing, in_run_full_load_eta_v
from scheduler.timing_map import default_maps

pytestmark = pytest.mark.integration


def test_the_shipped_full_load_closing_is_the_runs_best_at_3000_rpm() -> None:
    rpm = 3000.0
    shipped = default_maps().intake.at(rpm, 1.0)
    assert FULL_LOAD_FEASIBLE_DEG[rpm] == shipped.close_deg
    tried = {shipped.close_deg: in_run_full_load_eta_v(rpm, shipped.close_deg, shipped.lift_m)}
    # The neighbours with the lift rule's lift for their windows, as the calibration tried them. Lockstep runs are
    # deterministic, so no noise needs a margin; the 1e-3 is a tie the table's three decimals cannot split (measured:
    # 564 deg 0.809, 572 deg 0.812, 574 deg 0.809, 582 deg about 0.80).
    for moved in (shipped.close_deg - 8.0, shipped.close_deg + 2.0, shipped.close_deg + 10.0):
        tried[moved] = in_run_full_load_eta_v(rpm, moved)
    assert all(tried[shipped.close_deg] >= ve - 1e-3 for ve in tried.values()), tried
    # and the rule's band holds it: the run cannot tell it from the earliest closing the rule would take
    assert chosen_in_run_closing(tried) == shipped.close_deg - 8.0, tried
