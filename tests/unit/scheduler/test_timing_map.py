"""Map2D interpolation and validation, ValveTimingMap/TimingMaps, and the default calibration."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from scheduler.timing_map import (
    MAX_LOAD_POINTS,
    MAX_MAP_RPM,
    MAX_RPM_POINTS,
    Map2D,
    TimingMaps,
    ValveTiming,
    ValveTimingMap,
    as_map,
    default_maps,
)

# database=None: no example database in the repo (hypothesis still caches .hypothesis/constants).
FAST = settings(database=None, max_examples=100, deadline=None)

RPM = [1000.0, 2000.0, 3000.0, 4000.0, 6000.0]
LOAD = [0.2, 0.5, 1.0]
VALUES = [[10.0, 11.0, 13.0, 16.0, 20.0], [20.0, 22.0, 25.0, 29.0, 34.0], [30.0, 33.0, 37.0, 42.0, 48.0]]
GRID = Map2D(rpm=RPM, load=LOAD, values=VALUES)


def _raises_on(field: str, **kw) -> ValidationError:
    with pytest.raises(ValidationError) as exc:
        Map2D(**kw)
    assert exc.value.errors()[0]["loc"][0] == field
    return exc.value


# --- interpolation ------------------------------------------------------------------------------


def test_nodes_are_reproduced_exactly() -> None:
    for i, load in enumerate(LOAD):
        for j, rpm in enumerate(RPM):
            assert GRID.at(rpm, load) == VALUES[i][j]  # exact: the weight is 0 at a node


def test_cell_midpoint_is_the_mean_of_its_corners() -> None:
    expected = (VALUES[0][0] + VALUES[0][1] + VALUES[1][0] + VALUES[1][1]) / 4
    assert GRID.at(1500.0, 0.35) == pytest.approx(expected, rel=1e-12)  # rounding of a few flops


coef = st.floats(-1e3, 1e3, allow_nan=False)


@FAST
@given(
    a=coef,
    b=coef,
    c=coef,
    d=coef,
    rpm=st.floats(RPM[0], RPM[-1]),
    load=st.floats(LOAD[0], LOAD[-1]),
)
def test_bilinear_functions_are_reproduced_inside_the_grid(a, b, c, d, rpm, load) -> None:
    def f(r: float, q: float) -> float:
        return a + b * r + c * q + d * r * q

    m = Map2D(rpm=RPM, load=LOAD, values=[[f(r, q) for r in RPM] for q in LOAD])
    # Exact in exact arithmetic; the float error is a few ulps of the largest term (|b|*rpm or
    # |d|*rpm*load ~ 6e6), so 1e-9 relative to that scale is far above rounding, far below a bug.
    scale = abs(a) + (abs(b) + abs(d)) * RPM[-1] + abs(c) + 1.0
    assert abs(m.at(rpm, load) - f(rpm, load)) <= 1e-9 * scale


@pytest.mark.parametrize(
    ("rpm", "load", "node"),
    [
        (500.0, 0.5, (1, 0)),  # below the rpm axis: first column
        (9000.0, 0.5, (1, 4)),  # above the rpm axis: last column
        (3000.0, 0.0, (0, 2)),  # below the load axis: first row
        (3000.0, 1.0, (2, 2)),  # load axis end
        (10.0, 0.0, (0, 0)),  # both below: corner
        (1e5, 1.0, (2, 4)),  # both above: corner
    ],
)
def test_clamped_outside_the_grid(rpm: float, load: float, node: tuple[int, int]) -> None:
    assert GRID.at(rpm, load) == VALUES[node[0]][node[1]]  # exact: the edge node, weight 0


def test_clamped_along_an_edge_interpolates_the_other_axis() -> None:
    assert GRID.at(500.0, 0.35) == GRID.at(1000.0, 0.35)  # exact: same arithmetic after clamping
    assert GRID.at(2500.0, 0.05) == GRID.at(2500.0, 0.2)


def test_one_point_axes() -> None:
    const = Map2D(rpm=[3000.0], load=[0.5], values=[[7.0]])
    for rpm in (100.0, 3000.0, 8000.0):
        for load in (0.0, 0.5, 1.0):
            assert const.at(rpm, load) == 7.0  # exact: the only node
    along_rpm = Map2D(rpm=[1000.0, 3000.0], load=[0.5], values=[[1.0, 3.0]])
    assert along_rpm.at(2000.0, 0.0) == along_rpm.at(2000.0, 1.0) == pytest.approx(2.0, rel=1e-15)
    along_load = Map2D(rpm=[2000.0], load=[0.0, 1.0], values=[[1.0], [3.0]])
    assert along_load.at(500.0, 0.25) == along_load.at(9000.0, 0.25) == pytest.approx(1.5, rel=1e-15)


def test_monotone_between_nodes_for_monotone_data() -> None:
    # VALUES increases along both axes. Allow 1e-12 relative: the lerp's rounding near a node
    # can be an ulp off the node value; a real overshoot would be of the order of the steps (1).
    tol = 1e-12 * 50.0
    rpms = [800.0 + 5300.0 * k / 400 for k in range(401)]
    loads = [0.1 + 0.95 * k / 100 for k in range(101)]
    for load in (0.1, 0.33, 0.5, 0.77, 1.0):
        row = [GRID.at(r, load) for r in rpms]
        assert all(b >= a - tol for a, b in itertools.pairwise(row))
    for rpm in (900.0, 1500.0, 3333.0, 5000.0, 6000.0):
        col = [GRID.at(rpm, q) for q in loads]
        assert all(b >= a - tol for a, b in itertools.pairwise(col))


def test_lookup_rejects_nan() -> None:
    with pytest.raises(ValueError, match="finite"):
        GRID.at(math.nan, 0.5)
    with pytest.raises(ValueError, match="finite"):
        GRID.at(2000.0, math.inf)


# --- validation ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "field", "words"),
    [
        ({"rpm": [2000.0, 1000.0]}, "rpm", "strictly increasing"),
        ({"rpm": [1000.0, 1000.0]}, "rpm", "strictly increasing"),
        ({"rpm": []}, "rpm", "at least 1 point"),
        ({"rpm": [0.0, 1000.0]}, "rpm", "must be >= 10"),
        ({"rpm": [1e-300, 1000.0]}, "rpm", "rpm[0] = 1e-300 must be >= 10"),  # no engine is that slow, and the checks overflowed
        ({"rpm": [math.nan, 1000.0]}, "rpm", "not finite"),
        ({"load": [0.5, 0.2]}, "load", "strictly increasing"),
        ({"load": [0.5, 0.5]}, "load", "strictly increasing"),
        ({"load": []}, "load", "at least 1 point"),
        ({"load": [-0.1, 0.5]}, "load", ">= 0"),
        ({"load": [0.5, 1.2]}, "load", "<= 1"),
        ({"values": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]}, "values", "3 rows but load has 2 points"),
        ({"values": [[1.0, 2.0], [3.0]]}, "values", "values[1] has 1 entries but rpm has 2 points"),
        ({"values": [[1.0, math.nan], [3.0, 4.0]]}, "values", "values[0][1]"),
        ({"values": [[1.0, 2.0], [math.inf, 4.0]]}, "values", "not finite"),
    ],
)
def test_validators_name_the_field(kw: dict, field: str, words: str) -> None:
    base = {"rpm": [1000.0, 2000.0], "load": [0.2, 1.0], "values": [[1.0, 2.0], [3.0, 4.0]]}
    err = _raises_on(field, **(base | kw))
    assert words in err.errors()[0]["msg"]


# --- size limits -----------------------------------------------------------------------------------


def _axis_map(n_rpm: int, n_load: int) -> dict:
    rpm = [1000.0 + 10.0 * j for j in range(n_rpm)]
    load = [i / max(n_load, 2) for i in range(n_load)]
    return {"rpm": rpm, "load": load, "values": [[350.0] * n_rpm for _ in range(n_load)]}


def test_the_largest_map_is_accepted() -> None:
    m = Map2D.model_validate(_axis_map(MAX_RPM_POINTS, MAX_LOAD_POINTS))
    assert len(m.rpm) == MAX_RPM_POINTS and len(m.load) == MAX_LOAD_POINTS


@pytest.mark.parametrize(
    ("n_rpm", "n_load", "field", "limit"),
    [(MAX_RPM_POINTS + 1, 3, "rpm", MAX_RPM_POINTS), (3, MAX_LOAD_POINTS + 1, "load", MAX_LOAD_POINTS), (600, 100, "rpm", MAX_RPM_POINTS)],
)
def test_an_axis_longer_than_its_limit_is_named(n_rpm: int, n_load: int, field: str, limit: int) -> None:
    err = _raises_on(field, **_axis_map(n_rpm, n_load))
    assert f"at most {limit} items" in err.errors()[0]["msg"]


def test_a_values_table_larger_than_the_axes_allow_is_refused_at_values() -> None:
    big = {"rpm": [1000.0], "load": [1.0], "values": [[1.0] * (MAX_RPM_POINTS + 1)]}
    err = _raises_on("values", **big)
    assert "at most" in err.errors()[0]["msg"]
    err = _raises_on("values", rpm=[1000.0], load=[1.0], values=[[1.0]] * (MAX_LOAD_POINTS + 1))
    assert "at most" in err.errors()[0]["msg"]


@pytest.mark.parametrize("rpm", [MAX_MAP_RPM * 1.0001, 1e308])
def test_an_rpm_node_above_any_engine_speed_is_refused_with_its_own_value(rpm: float) -> None:
    err = _raises_on("rpm", rpm=[1000.0, rpm], load=[1.0], values=[[350.0, 350.0]])
    msg = err.errors()[0]["msg"]
    assert f"rpm[1] = {rpm!r} must be <= {MAX_MAP_RPM:g}" in msg  # the node as written, not a speed derived from it


def test_an_rpm_node_at_the_limit_is_accepted() -> None:
    Map2D(rpm=[1000.0, MAX_MAP_RPM], load=[1.0], values=[[350.0, 350.0]])


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 10**400])
def test_a_number_that_is_no_finite_float_is_refused_where_it_was_written(value) -> None:
    with pytest.raises(ValidationError) as exc:
        ValveTimingMap.model_validate({"open_deg": value, "close_deg": 580.0, "lift_m": 0.01})
    e = exc.value.errors()[0]
    assert e["loc"] == ("open_deg",)
    assert "finite" in e["msg"] or "too large" in e["msg"]


# --- many points at once: the same numbers as one at a time ---------------------------------------


@FAST
@given(
    rpm=st.lists(st.floats(10.0, MAX_MAP_RPM), min_size=1, max_size=6, unique=True).map(sorted),
    load=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=4, unique=True).map(sorted),
    data=st.data(),
)
def test_at_many_is_at_bit_for_bit(rpm: list[float], load: list[float], data: st.DataObject) -> None:
    values = [[data.draw(st.floats(-1e3, 1e3)) for _ in rpm] for _ in load]
    m = Map2D(rpm=rpm, load=load, values=values)
    # the nodes, the midpoints, outside on both sides, and random points
    xs = rpm + [a + 0.5 * (b - a) for a, b in zip(rpm, rpm[1:])] + [0.5 * rpm[0], 2.0 * rpm[-1]]
    xs += data.draw(st.lists(st.floats(0.1, 3 * MAX_MAP_RPM), max_size=10))
    ys = load + [0.0, 1.0] + data.draw(st.lists(st.floats(-0.5, 1.5), max_size=10))
    r = np.array([x for x in xs for _ in ys])
    l = np.array([y for _ in xs for y in ys])
    many = m.at_many(r, l)
    one = np.array([m.at(a, b) for a, b in zip(r, l)])
    assert np.array_equal(many, one)


def test_unknown_keys_are_rejected() -> None:
    err = _raises_on("rmp", rpm=[1000.0], load=[1.0], values=[[1.0]], rmp=[1.0])
    assert err.errors()[0]["type"] == "extra_forbidden"


def test_map_is_frozen() -> None:
    with pytest.raises(ValidationError):
        GRID.rpm = [1.0]  # type: ignore[misc]


def test_constant_and_as_map() -> None:
    c = Map2D.constant(350.0)
    assert c.at(500.0, 0.0) == c.at(7000.0, 1.0) == 350.0  # exact: one node
    assert as_map(350).at(2000.0, 0.5) == 350.0
    assert as_map(2.5e-3).at(2000.0, 0.5) == 2.5e-3
    assert as_map(GRID) is GRID
    from_dict = as_map({"rpm": RPM, "load": LOAD, "values": VALUES})
    assert from_dict == GRID
    with pytest.raises(ValidationError):
        as_map({"rpm": RPM, "load": LOAD})
    with pytest.raises(TypeError):
        as_map(True)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        as_map("350")  # type: ignore[arg-type]


# --- ValveTimingMap / TimingMaps ----------------------------------------------------------------


def test_valve_timing_map_accepts_numbers_and_tables() -> None:
    close_table = {"rpm": [1000.0, 6000.0], "load": [1.0], "values": [[580.0, 600.0]]}
    vtm = ValveTimingMap.model_validate({"open_deg": 350, "close_deg": close_table, "lift_m": 0.01})
    timing = vtm.at(3500.0, 0.7)
    assert isinstance(timing, ValveTiming)
    assert timing.open_deg == 350.0 and timing.lift_m == 0.01  # exact: constant maps
    assert timing.close_deg == pytest.approx(590.0, rel=1e-12)  # halfway along rpm; rounding only


@pytest.mark.parametrize(
    ("kw", "loc"),
    [
        ({"open_deg": 720.0}, ("open_deg",)),
        ({"close_deg": -1.0}, ("close_deg",)),
        ({"lift_m": 0.0}, ("lift_m",)),
        ({"lift_m": {"rpm": [1000.0], "load": [1.0], "values": [[0.01]], "extra": 1}}, ("lift_m", "extra")),
        ({"open_deg": {"rpm": [1000.0], "load": [1.0, 0.5], "values": [[1.0], [2.0]]}}, ("open_deg", "load")),
        ({"opn_deg": 350.0}, ("opn_deg",)),
    ],
)
def test_valve_timing_map_validation(kw: dict, loc: tuple) -> None:
    base = {"open_deg": 350.0, "close_deg": 580.0, "lift_m": 0.01}
    with pytest.raises(ValidationError) as exc:
        ValveTimingMap.model_validate(base | kw)
    assert exc.value.errors()[0]["loc"] == loc


def test_timing_maps_for_kind() -> None:
    maps = default_maps()
    assert maps.for_kind("intake") is maps.intake
    assert maps.for_kind("exhaust") is maps.exhaust
    with pytest.raises(ValueError, match="intake"):
        maps.for_kind("inlet")  # type: ignore[arg-type]
    with pytest.raises(ValidationError) as exc:
        TimingMaps.model_validate({"intake": maps.intake, "exhaust": maps.exhaust, "spark": 1})
    assert exc.value.errors()[0]["loc"] == ("spark",)


def test_timing_maps_round_trip_through_a_dict() -> None:
    maps = default_maps()
    assert TimingMaps.model_validate(maps.model_dump()) == maps


# --- the default calibration --------------------------------------------------------------------


def test_default_maps_invariants_over_a_dense_sweep() -> None:
    maps = default_maps()
    rpms = [500.0 + 6500.0 * k / 64 for k in range(65)]  # beyond both ends of the grid
    loads = [k / 25 for k in range(26)]
    for kind in ("intake", "exhaust"):
        vtm = maps.for_kind(kind)
        for rpm in rpms:
            for load in loads:
                t = vtm.at(rpm, load)
                assert 0.0 <= t.open_deg < t.close_deg < 720.0, (kind, rpm, load, t)
                # the shortest node event is the intake's at 1000 rpm, load 0.2 (139 deg); the length is bilinear
                # between nodes, so nothing is shorter (and all of it is far above the engine-sense 90 deg)
                assert t.close_deg - t.open_deg >= 139.0, (kind, rpm, load, t)
                assert 0.0 < t.lift_m <= 12e-3, (kind, rpm, load, t)


def test_default_maps_base_values_and_shape() -> None:
    maps = default_maps()
    intake, exhaust = maps.intake, maps.exhaust
    # Base values at 1000 rpm, full load (exact: grid nodes).
    assert intake.at(1000.0, 1.0) == ValveTiming(350.0, 532.0, 10e-3)
    assert exhaust.at(1000.0, 1.0) == ValveTiming(140.0, 370.0, 10e-3)
    # Full load: the earliest closing within 0.003 of the best volumetric efficiency in lockstep runs (load_timing full-load;
    # tests/integration/test_full_load_in_run.py holds it there), near BDC at 1000 rpm and later with speed, 610 at 6000 rpm.
    ivc_full = [intake.close_deg.at(r, 1.0) for r in RPM]
    assert ivc_full == sorted(ivc_full) and 530.0 <= ivc_full[0] <= 550.0 and ivc_full[-1] == 610.0
    # Early intake closing as load control: earlier at part load, 492 at 1000 rpm, load 0.2.
    for r in RPM:
        assert intake.close_deg.at(r, 0.2) < intake.close_deg.at(r, 0.5) < intake.close_deg.at(r, 1.0)
    assert intake.close_deg.at(1000.0, 0.2) == 492.0
    # Blow-down: EVO earlier with speed, 140 -> 125 at full load.
    evo_full = [exhaust.open_deg.at(r, 1.0) for r in RPM]
    assert evo_full == sorted(evo_full, reverse=True) and evo_full[-1] == 125.0
    # IVO and EVC nearly fixed: within 5 deg of base everywhere on the grid.
    for q in LOAD:
        for r in RPM:
            assert abs(intake.open_deg.at(r, q) - 350.0) <= 5.0
            assert abs(exhaust.close_deg.at(r, q) - 370.0) <= 5.0
    # Lift: at most 10 mm at load >= 0.5 and 7 mm at 0.2, and where the window is short, what the rule of
    # the map's comment gives (95 % of what the actuator can reach, hold and close in it, in 0.5 mm steps),
    # so an edit of a closing without its lift fails here; falling with speed.
    from camless.app.load_timing import map_lift_m
    from valve_actuator.capability import holdable_lift_m, window_s

    for vtm in (intake, exhaust):
        assert vtm.lift_m.at(1000.0, 0.5) == vtm.lift_m.at(1000.0, 1.0) == 10e-3
        assert vtm.lift_m.at(1000.0, 0.2) == 7e-3
        for q in LOAD:
            for r in RPM:
                t = vtm.at(r, q)
                assert t.lift_m == pytest.approx(map_lift_m(t.open_deg, t.close_deg, r, 7e-3 if q < 0.5 else 10e-3), abs=1e-12), (r, q)
        for q in LOAD:
            lifts = [vtm.lift_m.at(r, q) for r in RPM]
            assert lifts == sorted(lifts, reverse=True)
            for r in RPM:
                t = vtm.at(r, q)
                assert t.lift_m <= holdable_lift_m(window_s(t.open_deg, t.close_deg, r))
