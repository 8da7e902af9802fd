"""The default maps' full-load intake closing against the simulated valve (docs/model.md 19.7).

The maps' full-load closing is calibrated in lockstep runs of one cylinder, open loop, the PZT valve the
engine runs (``python -m camless.app.load_timing full-load``): the earliest closing whose in-run eta_v is
within 0.003 of the run's best at that speed (``chosen_in_run_closing``). What would make this fail: an
edit of the valve, the gas model, the lift rule or the maps that moves that choice at 3000 rpm (where the
idealised lifts and the simulated valve disagree most) without recalibrating the row: a closing 10 deg
earlier coming within the band, or one 8-10 deg later (the run's best, 572 deg, when calibrated) leaving it.
"""

from __future__ import annotations

import pytest

from camless.app.load_timing import chosen_in_run_closing, in_run_full_load_eta_v
from scheduler.timing_map import default_maps

pytestmark = pytest.mark.integration


def test_the_shipped_full_load_closing_is_the_rules_choice_at_3000_rpm() -> None:
    rpm = 3000.0
    shipped = default_maps().intake.at(rpm, 1.0)
    tried = {shipped.close_deg: in_run_full_load_eta_v(rpm, shipped.close_deg, shipped.lift_m)}
    # The neighbours with the lift rule's lift for their windows, as the calibration tried them. Lockstep runs are
    # deterministic, so no noise needs a margin: the band is the rule's own 0.003 (the settled windows' spread in one
    # run). Measured with these maps: 564 deg 0.80915, 572 deg 0.81159 (the best, 0.0024 above: in the band), 574 deg
    # 0.809; 554 deg lies between 550 (0.778) and 560 (0.804), far out of it.
    for moved in (shipped.close_deg - 10.0, shipped.close_deg + 8.0, shipped.close_deg + 10.0):
        tried[moved] = in_run_full_load_eta_v(rpm, moved)
    assert chosen_in_run_closing(tried) == shipped.close_deg, tried
