"""camless.app.opening_search: an opening-schedule row judged over the states the engine's events leave."""

from __future__ import annotations

from valve_actuator.control.closed_loop import OpeningSetting
from valve_actuator.paper.closed_loop import OPENING_SCHEDULE
from camless.app.opening_search import Case, judge, preset_cases, search

# the 10 mm, 1000 V row before it was searched over engine states (docs/model.md 22.4): met from rest only
OLD_10MM = OpeningSetting(10e-3, 1000, last_stroke_zone_m=1.75e-3, last_stroke_fraction=0.2)
ROW_10MM = next(r for r in OPENING_SCHEDULE if r.matches(10e-3, 1000.0))
# the closed-loop preset's intake at 3000 rpm, loads 0.4 / 0.7 (stepped to the 8 and 10 mm rows): (open, close, lift)
AFTER_8MM = Case(3000.0, 3000.0, (349.67, 519.67, 8e-3), (348.6, 532.2, 10e-3), n_prior=4, n=3)


def test_the_preset_gives_the_row_after_each_other_row_at_every_speed_and_on_the_ramps():
    cases = preset_cases("closed-loop", 10e-3)
    const = [c for c in cases if c.rpm0 == c.rpm1]
    ramps = [c for c in cases if c.rpm0 != c.rpm1]
    # the preset steps part load to the 8 mm row (at 3500 rpm the lightest load to 7.5 mm) and the rest to 10 mm at
    # every speed of the search (1000-3500 rpm)
    assert {c.rpm0 for c in const} == {1000.0, 1500.0, 1750.0, 2000.0, 2500.0, 3000.0, 3500.0}
    assert {c.prior[2] for c in cases} == {7.5e-3, 8e-3} and all(c.this[2] == 10e-3 for c in cases)
    assert ramps and all(c.rpm1 > c.rpm0 and c.drift_deg > 0.0 for c in ramps)


def test_judge_finds_the_old_rows_miss_after_8_mm_and_passes_the_searched_row():
    old = judge(OLD_10MM, [AFTER_8MM])
    assert old["missed"] is not None and old["overshoot_pct"] > 4.0  # +4.8 %: the fourth stroke outside the 1.75 mm zone
    new = judge(ROW_10MM, [AFTER_8MM])
    assert new["missed"] is None and new["overshoot_pct"] <= 3.0 and new["ripple_m"] <= 0.2e-3
    assert new["events"] == 3


def test_search_keeps_only_what_meets_the_targets_in_the_engine_and_from_rest():
    found = search(10e-3, 1000.0, [AFTER_8MM], settings=[OLD_10MM, ROW_10MM], workers=1)
    assert [s for s, _, _ in found] == [ROW_10MM]  # the old row meets them from rest, not after 8 mm events
    _, engine, rest = found[0]
    assert rest["met"] and 0.0 < rest["latch_cost_s"] < 1e-3  # +0.19 ms against the plain closed loop


# the 4 mm, 1000 V row before it was searched for its latch at 1000-6000 rpm (docs/model.md 22.4) and as it is now
OLD_4MM = OpeningSetting(4e-3, 1000, last_stroke_zone_m=3.25e-3, last_stroke_fraction=0.3, approach_zone_m=0.75e-3,
                         approach_current_start=0.25, approach_current=0.25, slider_resolution_m=1e-7)
ROW_4MM = next(r for r in OPENING_SCHEDULE if r.matches(4e-3, 1000.0))


def test_the_cases_come_at_the_speeds_asked_and_by_latch_ranks_the_earlier_latch_first():
    # the closed-loop preset steps to 4 mm only above 4500 rpm (intake at loads 0.2-0.8, exhaust at light loads)
    assert preset_cases("closed-loop", 4e-3) == []  # at the default 1000-3500 rpm: none
    cases = preset_cases("closed-loop", 4e-3, speeds=(5000.0, 6000.0))
    assert cases and {c.rpm0 for c in cases} <= {5000.0, 6000.0} and all(c.this[2] == 4e-3 for c in cases)
    case = [c for c in cases if c.rpm0 == c.rpm1 == 6000.0][:1]
    both = search(4e-3, 1000.0, case, settings=[OLD_4MM, ROW_4MM], workers=1, by_latch=True)
    assert [s for s, _, _ in both] == [ROW_4MM, OLD_4MM]  # both meet the targets here; the searched row latches sooner
    assert both[0][2]["latch_cost_s"] < both[1][2]["latch_cost_s"] - 0.15e-3  # +0.38 against +0.59 ms from rest
