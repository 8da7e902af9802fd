"""PiecewiseLinear: hand-made cases, clamping, exact knots and integrals, validation."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from engine.profiles import PiecewiseLinear

# 0 -> 1000 rpm over 1 s, hold to 3 s, down to 600 rpm at 4 s.
P = PiecewiseLinear(t_s=(0.0, 1.0, 3.0, 4.0), values=(0.0, 1000.0, 1000.0, 600.0))


def test_value_at_knots_is_exact() -> None:
    for t, v in zip(P.t_s, P.values):
        assert P.value_at(t) == v  # a knot returns its stored value, no arithmetic


def test_value_at_between_knots() -> None:
    # rel=1e-15: one interpolation, a few ulp of round-off at most.
    assert P.value_at(0.25) == pytest.approx(250.0, rel=1e-15)
    assert P.value_at(2.0) == pytest.approx(1000.0, rel=1e-15)
    assert P.value_at(3.5) == pytest.approx(800.0, rel=1e-15)


def test_value_at_clamps_beyond_both_ends() -> None:
    assert P.value_at(-5.0) == 0.0
    assert P.value_at(1e9) == 600.0


def test_lists_are_stored_as_float_tuples() -> None:
    p = PiecewiseLinear(t_s=[0, 1], values=[2, 3])  # type: ignore[arg-type]
    assert p.t_s == (0.0, 1.0) and p.values == (2.0, 3.0)
    assert all(isinstance(x, float) for x in p.t_s + p.values)
    hash(p)  # frozen and hashable
    with pytest.raises(AttributeError):
        p.t_s = (5.0,)  # type: ignore[misc]


def test_constant() -> None:
    p = PiecewiseLinear.constant(1500.0)
    assert p.value_at(-1.0) == p.value_at(0.0) == p.value_at(7.0) == 1500.0
    # rel=1e-15: one product, round-off only.
    assert p.integral(-2.0, 5.0) == pytest.approx(1500.0 * 7.0, rel=1e-15)
    assert p.knots(1.0, 2.0) == [(1.0, 1500.0), (2.0, 1500.0)]


def test_knots_hand_made() -> None:
    assert P.knots(0.5, 3.5) == [(0.5, 500.0), (1.0, 1000.0), (3.0, 1000.0), (3.5, 800.0)]
    # Breakpoints at the ends are not repeated: only those strictly inside (t0, t1).
    assert P.knots(1.0, 3.0) == [(1.0, 1000.0), (3.0, 1000.0)]
    # Beyond the ends: the first/last knots are inside, the values clamp.
    assert P.knots(-1.0, 5.0) == [(-1.0, 0.0), (0.0, 0.0), (1.0, 1000.0), (3.0, 1000.0), (4.0, 600.0), (5.0, 600.0)]
    assert P.knots(6.0, 7.0) == [(6.0, 600.0), (7.0, 600.0)]
    assert P.knots(2.0, 2.0) == [(2.0, 1000.0), (2.0, 1000.0)]


def test_knots_rejects_a_reversed_interval() -> None:
    with pytest.raises(ValueError, match="t0_s <= t1_s"):
        P.knots(2.0, 1.0)


def test_integral_hand_made() -> None:
    # Areas: ramp 0..1 s: 500; hold 1..3 s: 2000; ramp down 3..4 s: 800; clamp 4..5 s: 600;
    # before 0 the value is 0. rel=1e-15: a sum of exact trapezoids, round-off only.
    assert P.integral(0.0, 4.0) == pytest.approx(3300.0, rel=1e-15)
    assert P.integral(-3.0, 5.0) == pytest.approx(3900.0, rel=1e-15)
    assert P.integral(0.5, 1.5) == pytest.approx(0.5 * (500 + 1000) * 0.5 + 500.0, rel=1e-15)
    assert P.integral(2.0, 2.0) == 0.0
    assert P.integral(5.0, -3.0) == -P.integral(-3.0, 5.0)


@pytest.mark.parametrize(
    ("t_s", "values", "match"),
    [
        ((0.0, 1.0), (1.0,), "same length"),
        ((), (), "at least one knot"),
        ((0.0, math.nan), (1.0, 2.0), "t_s must be finite"),
        ((0.0, 1.0), (1.0, math.inf), "values must be finite"),
        ((0.0, 1.0, 1.0), (1.0, 2.0, 3.0), "strictly increasing"),
        ((0.0, 2.0, 1.0), (1.0, 2.0, 3.0), "strictly increasing"),
        (("a",), (1.0,), "sequences of numbers"),
    ],
)
def test_validation(t_s, values, match) -> None:
    with pytest.raises(ValueError, match=match):
        PiecewiseLinear(t_s=t_s, values=values)


def test_non_finite_query_times_are_rejected() -> None:
    with pytest.raises(ValueError, match="finite"):
        P.value_at(math.nan)
    with pytest.raises(ValueError, match="finite"):
        P.integral(0.0, math.inf)


_finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@st.composite
def profiles(draw) -> PiecewiseLinear:
    n = draw(st.integers(min_value=1, max_value=8))
    gaps = draw(st.lists(st.floats(min_value=1e-3, max_value=10.0), min_size=n, max_size=n))
    t0 = draw(st.floats(min_value=-20.0, max_value=20.0))
    t = [t0]
    for g in gaps[1:]:
        t.append(t[-1] + g)
    values = draw(st.lists(_finite, min_size=n, max_size=n))
    return PiecewiseLinear(t_s=tuple(t), values=tuple(values))


def _interp(pts: list[tuple[float, float]], t: float) -> float:
    for (ta, va), (tb, vb) in itertools.pairwise(pts):
        if ta <= t <= tb:
            return va if tb == ta else va + (t - ta) / (tb - ta) * (vb - va)
    raise AssertionError("t outside the knots")


@given(p=profiles(), a=st.floats(-40.0, 120.0), b=st.floats(-40.0, 120.0), u=st.floats(0.0, 1.0))
def test_knots_reproduce_value_at(p: PiecewiseLinear, a: float, b: float, u: float) -> None:
    t0, t1 = min(a, b), max(a, b)
    pts = p.knots(t0, t1)
    ts = [t for t, _ in pts]
    assert ts[0] == t0 and ts[-1] == t1 and ts == sorted(ts)
    assert all(t0 < t < t1 for t in ts[1:-1])
    assert [t for t in p.t_s if t0 < t < t1] == ts[1:-1]
    t = t0 + u * (t1 - t0)
    t = min(max(t, t0), t1)
    # atol: values are <= 1e3 and the two interpolations differ by round-off of a few
    # operations on them (~1e-13); 1e-9 leaves room without hiding a wrong segment (errors of O(1)).
    assert _interp(pts, t) == pytest.approx(p.value_at(t), abs=1e-9)


@given(p=profiles(), a=st.floats(-40.0, 120.0), m=st.floats(-40.0, 120.0), b=st.floats(-40.0, 120.0))
def test_integral_is_additive(p: PiecewiseLinear, a: float, m: float, b: float) -> None:
    # abs=1e-8: integrands <= 1e3 over <= 160 s give terms up to 1.6e5, whose round-off is ~1e-11;
    # the margin covers the few-term sums on each side.
    assert p.integral(a, b) == pytest.approx(p.integral(a, m) + p.integral(m, b), abs=1e-8)
