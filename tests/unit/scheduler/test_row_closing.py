"""scheduler.row_closing: the intake closing read from the nodes of the lift row the point steps to."""

from __future__ import annotations

import pytest

import valve_actuator.capability as cap
from scheduler.row_closing import row_closing_deg
from scheduler.timing_map import Map2D, ValveTimingMap

V = 1000.0


def _map(close_row: list[float], lift_row: list[float], rpms=(2000.0, 2500.0, 2750.0, 3000.0)) -> ValveTimingMap:
    # one load row repeated at two loads: the interpolation in load is then the identity
    loads = [0.4, 0.8]
    return ValveTimingMap(open_deg=Map2D(rpm=[1000.0], load=[0.5], values=[[350.0]]),
                          close_deg=Map2D(rpm=list(rpms), load=loads, values=[close_row, close_row]),
                          lift_m=Map2D(rpm=list(rpms), load=loads, values=[lift_row, lift_row]))


def _row(m: ValveTimingMap, rpm: float) -> float:
    t = m.at(rpm, 0.6)
    return cap.scheduled_lift_m(t.lift_m, cap.window_s(t.open_deg, t.close_deg, rpm), V)


def test_where_the_row_changes_between_two_nodes_the_closing_comes_from_the_points_own_row():
    # 7.5 mm at 2000 and 2500 rpm, 5 mm from 2750 on (the map's lift falls below the 7.5 mm row between 2500 and 2750)
    m = _map([480.0, 490.0, 500.0, 503.0], [7.9e-3, 7.9e-3, 7.3e-3, 7.1e-3])
    assert [_row(m, r) for r in (2000.0, 2500.0, 2750.0, 3000.0)] == [7.5e-3, 7.5e-3, 5e-3, 5e-3]
    change = next(r for r in range(2500, 2751) if _row(m, float(r)) == 5e-3)
    before, after = float(change - 1), float(change + 1)
    # on the 7.5 mm side: the line through the 7.5 mm nodes 2000 and 2500 rpm, extended
    assert row_closing_deg(m, before, 0.6, V) == pytest.approx(490.0 + (before - 2500.0) * 10.0 / 500.0)
    # on the 5 mm side: the line through the 5 mm nodes 2750 and 3000 rpm, extended back
    assert row_closing_deg(m, after, 0.6, V) == pytest.approx(500.0 + (after - 2750.0) * 3.0 / 250.0)
    # the map itself mixes the two rows' closings there
    assert m.close_deg.at(after, 0.6) < row_closing_deg(m, after, 0.6, V) - 1.0


def test_without_a_change_of_row_it_is_the_maps_closing():
    m = _map([480.0, 490.0, 500.0, 503.0], [7.9e-3, 7.9e-3, 7.9e-3, 7.9e-3], rpms=(1000.0, 1250.0, 1500.0, 1750.0))
    for rpm in (900.0, 1000.0, 1100.0, 1333.0, 1750.0, 1900.0):
        assert row_closing_deg(m, rpm, 0.6, V) == pytest.approx(m.close_deg.at(rpm, 0.6), abs=1e-12)


def test_at_a_node_it_is_the_nodes_closing():
    m = _map([480.0, 490.0, 500.0, 503.0], [7.9e-3, 7.9e-3, 7.3e-3, 7.1e-3])
    for rpm, close in zip((2000.0, 2500.0, 2750.0, 3000.0), (480.0, 490.0, 500.0, 503.0)):
        assert row_closing_deg(m, rpm, 0.6, V) == pytest.approx(close, abs=1e-9)
