"""event_angles_abs and plan_cycle_events (scheduler/events.py)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scheduler.events import PlannedEvent, event_angles_abs, plan_cycle_events
from scheduler.timing_map import TimingMaps, ValveTimingMap, default_maps

# database=None: no example database in the repo (hypothesis still caches .hypothesis/constants).
FAST = settings(database=None, max_examples=100, deadline=None)


def test_event_inside_the_cycle() -> None:
    assert event_angles_abs(1440.0, 350.0, 580.0) == (1790.0, 2020.0)  # exact: small integers


def test_event_across_the_cycle_end_wraps_its_close() -> None:
    assert event_angles_abs(720.0, 700.0, 20.0) == (1420.0, 1460.0)  # closes in the next cycle


def test_close_stays_after_open_under_rounding() -> None:
    # The local duration (2.3e-13 deg) is below half an ulp of 2049 deg; close must still be later.
    open_abs, close_abs = event_angles_abs(1329.0, 719.9999999999998, 0.0)
    assert close_abs > open_abs
    assert close_abs == math.nextafter(open_abs, math.inf)


def test_equal_local_angles_give_a_full_cycle() -> None:
    assert event_angles_abs(0.0, 100.0, 100.0) == (100.0, 820.0)


@FAST
@given(
    start=st.floats(-1e6, 1e6),
    open_local=st.floats(0.0, 720.0, exclude_max=True),
    close_local=st.floats(0.0, 720.0, exclude_max=True),
)
def test_close_is_always_after_open(start: float, open_local: float, close_local: float) -> None:
    open_abs, close_abs = event_angles_abs(start, open_local, close_local)
    assert close_abs > open_abs
    # The duration is the local one, or one cycle more; 1e-6 deg absorbs the rounding of adding
    # angles to a start of up to 1e6 deg (ulp ~1e-10), far below any timing that matters.
    duration = close_local - open_local if close_local > open_local else close_local - open_local + 720.0
    assert close_abs - open_abs == pytest.approx(duration, abs=1e-6)
    assert open_abs - start == pytest.approx(open_local, abs=1e-6)


def test_event_angles_reject_nan() -> None:
    with pytest.raises(ValueError, match="open_local_deg"):
        event_angles_abs(0.0, math.nan, 10.0)


def test_plan_cycle_events_count_indices_and_shared_timing() -> None:
    maps = default_maps()
    events = plan_cycle_events(3, 7, 5040.0, 2500.0, 0.8, maps, {"intake": 2, "exhaust": 2})
    assert [(e.kind, e.index) for e in events] == [("intake", 0), ("intake", 1), ("exhaust", 0), ("exhaust", 1)]
    assert all(isinstance(e, PlannedEvent) and e.cylinder == 3 and e.cycle == 7 for e in events)
    for kind in ("intake", "exhaust"):
        timing = maps.for_kind(kind).at(2500.0, 0.8)
        mine = [e for e in events if e.kind == kind]
        for e in mine:
            assert (e.open_local_deg, e.close_local_deg, e.lift_m) == tuple(timing)
            assert (e.open_abs_deg, e.close_abs_deg) == event_angles_abs(5040.0, timing.open_deg, timing.close_deg)


def test_plan_cycle_events_other_counts() -> None:
    maps = default_maps()
    events = plan_cycle_events(1, 0, 0.0, 1000.0, 1.0, maps, {"exhaust": 1, "intake": 3})
    assert [(e.kind, e.index) for e in events] == [("intake", 0), ("intake", 1), ("intake", 2), ("exhaust", 0)]
    assert plan_cycle_events(1, 0, 0.0, 1000.0, 1.0, maps, {"intake": 1}) == [
        PlannedEvent(1, "intake", 0, 0, 350.0, 532.0, 10e-3, 350.0, 532.0)  # exact: grid node (scheduler/timing_map.py)
    ]
    assert plan_cycle_events(1, 0, 0.0, 1000.0, 1.0, maps, {}) == []


def test_plan_cycle_events_wrapping_map() -> None:
    # An exhaust event that closes after the cycle's end (local close < local open).
    vtm = ValveTimingMap(open_deg=700.0, close_deg=30.0, lift_m=8e-3)
    maps = TimingMaps(intake=default_maps().intake, exhaust=vtm)
    (e,) = plan_cycle_events(2, 1, 720.0, 3000.0, 0.5, maps, {"exhaust": 1})
    assert (e.open_abs_deg, e.close_abs_deg) == (1420.0, 1470.0)


@pytest.mark.parametrize(
    ("cylinder", "valves", "words"),
    [
        (0, {"intake": 1}, "cylinder"),
        (1, {"inlet": 1}, "unknown kinds"),
        (1, {"intake": -1}, "intake"),
        (1, {"exhaust": 1.5}, "exhaust"),
        (1, {"intake": True}, "intake"),
    ],
)
def test_plan_cycle_events_rejects_bad_arguments(cylinder: int, valves: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        plan_cycle_events(cylinder, 0, 0.0, 2000.0, 0.5, default_maps(), valves)
