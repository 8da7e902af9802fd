"""Firing order, cylinder phases, local angle and cycle index (the convention of engine.firing)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.firing import (
    FIRING_ORDERS,
    _cycle_and_start,
    cycle_index,
    cycle_start_abs_deg,
    cylinder_phases_deg,
    local_angle_deg,
    validate_firing_order,
)


def test_i4_phases() -> None:
    phases = cylinder_phases_deg(FIRING_ORDERS["I4"])
    assert phases == {1: 0.0, 3: 180.0, 4: 360.0, 2: 540.0}
    assert list(phases) == [1, 3, 4, 2]  # in firing order


def test_i6_phases_every_120_deg() -> None:
    phases = cylinder_phases_deg(FIRING_ORDERS["I6"])
    assert phases == {1: 0.0, 5: 120.0, 3: 240.0, 6: 360.0, 2: 480.0, 4: 600.0}
    assert np.all(np.diff(list(phases.values())) == 120.0)  # multiples of 120 are exact floats


def test_single_cylinder() -> None:
    assert validate_firing_order([1]) == (1,)
    assert cylinder_phases_deg([1]) == {1: 0.0}


@pytest.mark.parametrize(
    ("order", "match"),
    [
        ((), "empty"),
        ((1, 3, 3, 2), r"duplicate cylinder\(s\) \[3\]"),
        ((1, 3, 3, 2), r"missing cylinder\(s\) \[4\]"),
        ((1, 2, 5), r"outside 1..3"),
        ((0, 1), r"outside 1..2"),
        ((1, 2.0), "must be integers"),
        ((True,), "must be integers"),
        ("1342", "string"),
        (None, "sequence"),
    ],
)
def test_bad_firing_orders_name_the_problem(order, match) -> None:
    with pytest.raises(ValueError, match=match):
        validate_firing_order(order)
    with pytest.raises(ValueError, match=match):
        cylinder_phases_deg(order)


def test_validate_accepts_numpy_ints_and_returns_plain_ints() -> None:
    out = validate_firing_order(np.array([1, 3, 4, 2]))
    assert out == (1, 3, 4, 2) and all(type(c) is int for c in out)


def test_local_angle_hand_made() -> None:
    assert local_angle_deg(0.0, 0.0) == 0.0
    assert local_angle_deg(0.0, 180.0) == 540.0  # cylinder 3 of an I4 is 180 deg before its firing TDC
    assert local_angle_deg(900.0, 180.0) == 0.0
    assert local_angle_deg(-1.0, 0.0) == 719.0
    assert local_angle_deg(720.0 * 1000 + 5.0, 0.0) == 5.0
    a = np.array([-1440.0, -720.5, 0.0, 719.5, 720.0, 1e6])
    out = local_angle_deg(a, 120.0)
    assert isinstance(out, np.ndarray) and out.shape == a.shape
    # atol=1e-9 deg: 1e6 deg carries an ulp of 1.2e-10 deg; the others are exact.
    np.testing.assert_allclose(out, np.mod(a - 120.0, 720.0), rtol=0.0, atol=1e-9)


def test_local_angle_never_returns_720() -> None:
    # np.mod(-1e-14, 720.0) rounds to exactly 720.0: the guard keeps it below 720 and in cycle -1.
    assert np.mod(-1e-14, 720.0) == 720.0
    x = local_angle_deg(-1e-14, 0.0)
    assert 0.0 <= x < 720.0
    assert cycle_index(-1e-14, 0.0) == -1
    tiny = np.array([-1e-14, -1e-300, -5e-324, 720.0 - 1e-13, 1440.0 * (1 - 1e-16)])
    out = local_angle_deg(tiny, 0.0)
    assert np.all((out >= 0.0) & (out < 720.0))


_angles = st.floats(min_value=-1e7, max_value=1e7, allow_nan=False, allow_infinity=False)
_phases = st.sampled_from([0.0, 120.0, 180.0, 240.0, 360.0, 480.0, 540.0, 600.0])


@given(a=_angles, phase=_phases)
def test_cycle_index_and_start_are_consistent(a: float, phase: float) -> None:
    k = cycle_index(a, phase)
    assert isinstance(k, int)
    start = cycle_start_abs_deg(k, phase)
    assert start <= a < cycle_start_abs_deg(k + 1, phase)  # exact: the cycles partition the line
    local = local_angle_deg(a, phase)
    assert 0.0 <= local < 720.0
    # abs: |a| <= 1e7 deg has an ulp of 1.9e-9 deg; start + local re-adds two such numbers.
    assert start + local == pytest.approx(a, abs=4e-9)


@given(a=st.floats(-1e-9, 1e-9) | _angles, phase=_phases)
def test_local_angle_in_range_and_vectorised_like_scalar(a: float, phase: float) -> None:
    s = local_angle_deg(a, phase)
    v = local_angle_deg(np.array([a, a]), phase)
    assert 0.0 <= s < 720.0
    assert np.all(v == s)


def test_cycle_boundaries() -> None:
    assert cycle_index(0.0, 0.0) == 0
    assert cycle_index(719.999, 0.0) == 0
    assert cycle_index(720.0, 0.0) == 1
    assert cycle_index(0.0, 180.0) == -1  # phase > 0 starts the run in cycle -1
    assert cycle_index(180.0, 180.0) == 0
    assert cycle_index(-720.0, 0.0) == -1
    assert cycle_index(-720.0 - 1e-9, 0.0) == -2
    assert cycle_start_abs_deg(0, 180.0) == 180.0
    assert cycle_start_abs_deg(-1, 180.0) == -540.0
    assert cycle_start_abs_deg(3, 540.0) == 540.0 + 2160.0


def test_non_finite_and_array_inputs_are_rejected_where_meaningless() -> None:
    with pytest.raises(ValueError, match="finite"):
        local_angle_deg(np.nan, 0.0)
    with pytest.raises(ValueError, match="finite"):
        cycle_index(0.0, np.inf)
    with pytest.raises(ValueError, match="one crank angle"):
        cycle_index(np.array([0.0, 1.0]), 0.0)  # type: ignore[arg-type]


@given(st.floats(-1e7, 1e7, allow_nan=False), st.floats(0.0, 720.0, allow_nan=False))
@settings(database=None, max_examples=400, deadline=None)
def test_the_scalar_cycle_index_is_the_vectorised_one(a: float, phase: float) -> None:
    """cycle_index computes on Python floats: the cycle of local_angle_deg's arrays, boundaries included."""
    _a, k, _start = _cycle_and_start(np.array([a, phase + 720.0 * round((a - phase) / 720.0)]), phase)
    assert cycle_index(a, phase) == int(k[0])
    b = float(phase + 720.0 * round((a - phase) / 720.0))  # a cycle boundary as cycle_start_abs_deg computes it
    assert cycle_index(b, phase) == int(k[1])
    assert cycle_index(np.nextafter(b, -np.inf), phase) == int(_cycle_and_start(np.nextafter(b, -np.inf), phase)[1])
