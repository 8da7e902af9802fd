"""camless.runtime.crank: the crank forecast (angle <-> time) and the CrankTimeline of forecasts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from camless.runtime.crank import CrankTimeline, ForecastError, angle_at, rpm_at, time_at

# database=None: no example database in the repo.
FAST = settings(database=None, max_examples=200, deadline=None)

# Angles are sums of a few products of numbers below ~1e6; 1e-9 relative is ~1e4 ulps, far
# below any crank angle that matters (a valve event is read to ~0.01 deg) yet far above the
# rounding of the few additions these formulas make.
REL_ANGLE = 1e-9


# --- closed forms ------------------------------------------------------------------------------


@pytest.mark.parametrize("t0, angle0, rpm", [(0.0, 0.0, 1000.0), (1.25, 4321.5, 3000.0), (7.0, 1e5, 150.0)])
def test_constant_speed_is_6_deg_per_s_per_rpm(t0: float, angle0: float, rpm: float) -> None:
    knots = [(t0, rpm)]
    for dt in (0.0, 1e-3, 0.01, 0.37, 2.0):
        expected = angle0 + 6.0 * rpm * dt
        assert angle_at(t0, angle0, knots, t0 + dt) == pytest.approx(expected, rel=REL_ANGLE, abs=1e-12)
        # abs=1e-12 deg: only for the dt = 0 case with angle0 = 0
    # one revolution at 1000 rpm takes 60 ms: 360 deg
    assert angle_at(0.0, 0.0, [(0.0, 1000.0)], 0.06) == pytest.approx(360.0, rel=REL_ANGLE)


def test_linear_ramp_is_the_integral_of_the_speed() -> None:
    # 1000 -> 3000 rpm over 2 s: a = 1000 rpm/s; angle = 6 (n0 tau + a tau^2 / 2)
    t0, angle0, n0, a = 0.5, 100.0, 1000.0, 1000.0
    knots = [(t0, n0), (t0 + 2.0, n0 + 2.0 * a)]
    for tau in (0.0, 0.1, 0.5, 1.0, 1.999, 2.0):
        expected = angle0 + 6.0 * (n0 * tau + 0.5 * a * tau * tau)
        assert angle_at(t0, angle0, knots, t0 + tau) == pytest.approx(expected, rel=REL_ANGLE)
    # after the last knot the speed holds at 3000 rpm
    at_end = angle0 + 6.0 * (n0 * 2.0 + 0.5 * a * 4.0)
    assert angle_at(t0, angle0, knots, t0 + 3.0) == pytest.approx(at_end + 6.0 * 3000.0 * 1.0, rel=REL_ANGLE)


def test_deceleration_ramp_closed_form() -> None:
    knots = [(0.0, 4000.0), (0.1, 2000.0)]  # a = -20000 rpm/s
    tau = 0.07
    expected = 6.0 * (4000.0 * tau - 0.5 * 20000.0 * tau * tau)
    assert angle_at(0.0, 0.0, knots, tau) == pytest.approx(expected, rel=REL_ANGLE)
    assert time_at(0.0, 0.0, knots, expected) == pytest.approx(tau, rel=1e-12)  # s; round-off of the inverse


def test_rpm_at_is_linear_between_knots_and_holds_after() -> None:
    knots = [(1.0, 1000.0), (2.0, 3000.0), (4.0, 2000.0)]
    assert rpm_at(1.0, knots, 1.0) == 1000.0
    assert rpm_at(1.0, knots, 1.5) == pytest.approx(2000.0, rel=1e-12)  # one interpolation's round-off
    assert rpm_at(1.0, knots, 2.0) == 3000.0
    assert rpm_at(1.0, knots, 3.0) == pytest.approx(2500.0, rel=1e-12)  # one interpolation's round-off
    assert rpm_at(1.0, knots, 10.0) == 2000.0


def test_time_at_of_the_start_angle_is_the_start_time() -> None:
    assert time_at(3.0, 720.0, [(3.0, 1500.0), (3.5, 2500.0)], 720.0) == 3.0


# --- inversion: a property over random piecewise-linear forecasts ------------------------------


@st.composite
def forecasts(draw: st.DrawFn) -> tuple[float, float, list[tuple[float, float]]]:
    """(t0, angle0, knots): 1 to 6 knots, increasing times, speeds in [50, 20000] rpm."""
    t0 = draw(st.floats(0.0, 100.0))
    angle0 = draw(st.floats(0.0, 1e6))
    n = draw(st.integers(1, 6))
    gaps = draw(st.lists(st.floats(1e-4, 0.5), min_size=n - 1, max_size=n - 1))
    speeds = draw(st.lists(st.floats(50.0, 20000.0), min_size=n, max_size=n))
    times = [t0]
    for g in gaps:
        times.append(times[-1] + g)
    assume(all(b > a for a, b in zip(times, times[1:])))  # a tiny gap on a large t0 can round away
    return t0, angle0, list(zip(times, speeds))


def _query_times(draw: st.DrawFn, t0: float, knots: list[tuple[float, float]]) -> list[float]:
    last = knots[-1][0]
    inside = draw(st.floats(t0, last)) if last > t0 else t0
    beyond = last + draw(st.floats(0.0, 2.0))
    return [t0, inside, beyond, *(t for t, _ in knots)]  # including exactly at every knot


@FAST
@given(fc=forecasts(), data=st.data())
def test_time_at_inverts_angle_at(fc: tuple[float, float, list[tuple[float, float]]], data: st.DataObject) -> None:
    t0, angle0, knots = fc
    for t in _query_times(data.draw, t0, knots):
        theta = angle_at(t0, angle0, knots, t)
        # Time tolerance: the angle carries ~1e-16 relative round-off (<= ~1e-10 deg on 1e6 deg);
        # dividing by the slowest crank speed in play (6 deg/s/rpm x 50 rpm = 300 deg/s) gives
        # < 1e-12 s, and the knot times themselves (up to ~103 s) carry ~1e-14 s. 1e-9 s is
        # therefore loose for round-off yet 1e-5 of the smallest knot gap, so a wrong segment or
        # a wrong root would fail.
        assert time_at(t0, angle0, knots, theta) == pytest.approx(t, abs=1e-9)


@FAST
@given(fc=forecasts(), extra_deg=st.floats(0.0, 5e4))
def test_angle_at_inverts_time_at(fc: tuple[float, float, list[tuple[float, float]]], extra_deg: float) -> None:
    t0, angle0, knots = fc
    target = angle0 + extra_deg
    t = time_at(t0, angle0, knots, target)
    assert t >= t0
    # The angle round trip: rel 1e-9 of angles up to ~1e6 deg (see REL_ANGLE), abs 1e-7 deg for
    # targets near 0 (a time error of 1e-12 s at 20000 rpm is 1.2e-7 deg).
    assert angle_at(t0, angle0, knots, t) == pytest.approx(target, rel=REL_ANGLE, abs=2e-7)


def test_time_at_exactly_at_knots_and_beyond_the_last() -> None:
    knots = [(0.0, 1000.0), (0.5, 1000.0), (2.5, 3000.0)]  # the default scenario's ramp
    at_05 = 6.0 * 1000.0 * 0.5  # 3000 deg
    at_25 = at_05 + 6.0 * 0.5 * (1000.0 + 3000.0) * 2.0  # + 24000 deg
    assert time_at(0.0, 0.0, knots, at_05) == pytest.approx(0.5, abs=1e-12)  # s, round-off
    assert time_at(0.0, 0.0, knots, at_25) == pytest.approx(2.5, abs=1e-12)  # s, round-off
    # beyond the last knot: 3000 rpm = 18000 deg/s, 1800 deg more is 0.1 s
    assert time_at(0.0, 0.0, knots, at_25 + 1800.0) == pytest.approx(2.6, abs=1e-12)  # s, round-off


# --- errors ------------------------------------------------------------------------------------


def test_angle_before_the_forecast_start_time_raises() -> None:
    with pytest.raises(ForecastError, match="before the forecast start"):
        angle_at(1.0, 0.0, [(1.0, 1000.0)], 0.999)


def test_time_at_an_angle_before_the_forecast_start_raises() -> None:
    with pytest.raises(ForecastError, match="before the forecast start"):
        time_at(0.0, 100.0, [(0.0, 1000.0)], 99.9)


@pytest.mark.parametrize(
    "knots, angle",
    [
        ([(0.0, 0.0)], 1.0),  # standing still
        ([(0.0, -500.0)], 1.0),  # running backwards
        ([(0.0, 1000.0), (0.1, 0.0)], 1e4),  # stops at 0.1 s after 300 deg: 1e4 deg is never reached
        ([(0.0, 1000.0), (0.1, 1000.0), (0.2, -1.0)], 1e4),  # a negative knot later on
    ],
)
def test_time_at_with_non_positive_speed_raises(knots: list[tuple[float, float]], angle: float) -> None:
    with pytest.raises(ForecastError, match="does not advance"):
        time_at(0.0, 0.0, knots, angle)


# --- CrankTimeline -----------------------------------------------------------------------------


def test_timeline_picks_the_newest_forecast_starting_at_or_before_t() -> None:
    tl = CrankTimeline()
    # Three forecasts that disagree on purpose (the angles are not continuous), so which one is
    # used is visible in the result.
    tl.add(0.0, 0.0, [(0.0, 1000.0)])
    tl.add(1.0, 10000.0, [(1.0, 2000.0)])
    tl.add(2.0, 50000.0, [(2.0, 500.0)])
    assert tl.angle_at(0.5) == pytest.approx(6.0 * 1000.0 * 0.5, rel=REL_ANGLE)  # the first
    assert tl.angle_at(1.0) == 10000.0  # exactly at a start: the new one
    assert tl.angle_at(1.5) == pytest.approx(10000.0 + 6.0 * 2000.0 * 0.5, rel=REL_ANGLE)
    assert tl.angle_at(3.0) == pytest.approx(50000.0 + 6.0 * 500.0 * 1.0, rel=REL_ANGLE)  # beyond all
    assert tl.rpm_at(0.9) == 1000.0 and tl.rpm_at(1.0) == 2000.0 and tl.rpm_at(2.5) == 500.0
    assert (tl.oldest_t_s, tl.latest_t_s, tl.empty) == (0.0, 2.0, False)
    # time_at uses the newest forecast whose start angle is at or below the angle
    assert tl.time_at(10000.0) == 1.0
    assert tl.time_at(3000.0) == pytest.approx(0.5, abs=1e-12)  # s, round-off
    assert tl.time_at(50000.0 + 3000.0) == pytest.approx(3.0, abs=1e-12)  # s, round-off


def test_timeline_replaces_a_forecast_with_the_same_start() -> None:
    tl = CrankTimeline()
    tl.add(0.0, 0.0, [(0.0, 1000.0)])
    tl.add(0.0, 0.0, [(0.0, 2000.0)])
    assert tl.angle_at(0.1) == pytest.approx(6.0 * 2000.0 * 0.1, rel=REL_ANGLE)


def test_timeline_forgets_forecasts_older_than_keep_s() -> None:
    tl = CrankTimeline(keep_s=1.0)
    for k in range(40):
        t = 0.1 * k
        tl.add(t, 6000.0 * t, [(t, 1000.0)])
    # the oldest kept one is the last that starts at or before latest - keep_s (it still covers it)
    assert tl.latest_t_s == pytest.approx(3.9, abs=1e-12)  # s, 0.1 * 39
    assert tl.oldest_t_s <= tl.latest_t_s - 1.0 < tl.oldest_t_s + 0.1 + 1e-12  # 1e-12 s: round-off of 0.1 k
    with pytest.raises(ForecastError, match="no forecast covers"):
        tl.angle_at(0.05)


def test_timeline_errors() -> None:
    tl = CrankTimeline()
    assert tl.empty
    with pytest.raises(ForecastError, match="no forecast covers"):
        tl.angle_at(0.0)
    tl.add(1.0, 6000.0, [(1.0, 1000.0)])
    with pytest.raises(ForecastError, match="no forecast covers t = 0.5"):
        tl.angle_at(0.5)  # time before the first forecast
    with pytest.raises(ForecastError, match="no forecast covers"):
        tl.angles_at(np.array([1.5, 0.5]))
    with pytest.raises(ForecastError, match="no forecast covers"):
        tl.rpm_at(0.5)
    with pytest.raises(ForecastError, match="no forecast covers crank angle"):
        tl.time_at(5999.0)  # angle before the first forecast's start
    with pytest.raises(ForecastError, match="first speed knot"):
        tl.add(2.0, 12000.0, [(2.1, 1000.0)])  # first knot not at t0
    with pytest.raises(ForecastError, match="first speed knot"):
        tl.add(2.0, 12000.0, [])
    with pytest.raises(ForecastError, match="older than the newest"):
        tl.add(0.5, 3000.0, [(0.5, 1000.0)])  # out of order
    # the failed adds left the timeline as it was
    assert (tl.oldest_t_s, tl.latest_t_s) == (1.0, 1.0)


def test_timeline_time_at_with_non_positive_speed_raises() -> None:
    tl = CrankTimeline()
    tl.add(0.0, 0.0, [(0.0, 0.0)])
    with pytest.raises(ForecastError, match="does not advance"):
        tl.time_at(1.0)


# --- angles_at (vectorised) equals angle_at ----------------------------------------------------


def _several_forecasts() -> CrankTimeline:
    tl = CrankTimeline()
    tl.add(0.0, 0.0, [(0.0, 1000.0), (0.5, 1000.0), (2.5, 3000.0)])
    tl.add(0.3, 1800.0, [(0.3, 1000.0), (0.35, 1000.0), (0.6, 1500.0), (0.8, 900.0)])
    tl.add(0.9, 6000.0, [(0.9, 4000.0)])
    tl.add(1.2, 9000.0, [(1.2, 4000.0), (1.21, 4100.0)])
    return tl


def test_angles_at_equals_angle_at_elementwise() -> None:
    tl = _several_forecasts()
    # every forecast start, every knot, points between, beyond the last knot of each forecast
    special = [0.0, 0.3, 0.35, 0.5, 0.6, 0.8, 0.9, 1.2, 1.21, 2.5, 3.0]
    t = np.concatenate([special, np.linspace(0.0, 4.0, 401), np.random.default_rng(7).uniform(0, 4, 200)])
    vec = tl.angles_at(t)
    scalar = np.array([tl.angle_at(float(x)) for x in t])
    assert vec.shape == t.shape
    np.testing.assert_allclose(vec, scalar, rtol=REL_ANGLE, atol=1e-12)  # atol only for t = 0 (angle 0)


def test_angles_at_keeps_the_shape_and_order() -> None:
    tl = _several_forecasts()
    t = np.array([[1.5, 0.1], [0.95, 0.4]])  # unsorted, several forecasts, 2-D
    vec = tl.angles_at(t)
    assert vec.shape == (2, 2)
    for idx in np.ndindex(t.shape):
        assert vec[idx] == pytest.approx(tl.angle_at(float(t[idx])), rel=REL_ANGLE)
    assert tl.angles_at(np.array([])).shape == (0,)


@FAST
@given(fcs=st.lists(forecasts(), min_size=1, max_size=4), data=st.data())
def test_angles_at_equals_angle_at_over_random_timelines(
    fcs: list[tuple[float, float, list[tuple[float, float]]]], data: st.DataObject
) -> None:
    fcs = sorted(fcs, key=lambda f: f[0])
    tl = CrankTimeline(keep_s=math.inf)
    for t0, a0, knots in fcs:
        tl.add(t0, a0, knots)
    t0_min = fcs[0][0]
    t = [t0_min, *[k[0] for f in fcs for k in f[2]], *data.draw(st.lists(st.floats(t0_min, t0_min + 110.0), max_size=20))]
    vec = tl.angles_at(np.array(t))
    for x, v in zip(t, vec):
        assert v == pytest.approx(tl.angle_at(x), rel=REL_ANGLE, abs=1e-9)  # abs 1e-9 deg for angles near 0


def test_forecasts_an_owner_still_needs_are_kept_however_old() -> None:
    tl = CrankTimeline(keep_s=2.0)
    for k in range(60):  # 6 s of forecasts every 0.1 s at 1000 rpm
        t = 0.1 * k
        if k == 10:
            tl.hold_from_s = 0.95  # an owner lagging at about 1 s of engine time
        tl.add(t, 6000.0 * t, [(t, 1000.0)])
    assert tl.oldest_t_s <= 0.95  # kept: 5 s old, beyond keep_s
    assert tl.angle_at(1.0) == pytest.approx(6000.0)  # deg: 1000 rpm for 1 s
    tl.hold_from_s = 10.0
    tl.add(6.0, 36000.0, [(6.0, 1000.0)])
    assert tl.oldest_t_s >= 6.0 - 2.0 - 0.1  # released: only keep_s of history again


def test_angles_at_follows_a_replaced_forecast() -> None:
    """angles_at keeps each forecast's segments as arrays once asked; a forecast replaced (the same start) is read anew."""
    tl = CrankTimeline()
    tl.add(0.0, 0.0, [(0.0, 1000.0)])
    t = np.array([0.01, 0.02])
    assert tl.angles_at(t) == pytest.approx([60.0, 120.0])
    tl.add(0.0, 10.0, [(0.0, 2000.0), (0.015, 3000.0)])  # 2000 -> 3000 rpm over 15 ms, then constant
    ramp = 10.0 + 6.0 * (2000.0 * 0.01 + 0.5 * (1000.0 / 0.015) * 0.01**2)  # theta_a + 6 (n_a tau + a tau^2 / 2)
    after = 10.0 + 6.0 * (0.5 * (2000.0 + 3000.0) * 0.015 + 3000.0 * 0.005)
    assert tl.angles_at(t) == pytest.approx([ramp, after], rel=REL_ANGLE)
