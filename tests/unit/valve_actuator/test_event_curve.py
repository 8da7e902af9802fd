"""valve_actuator.event_curve: an event's lift against cylinder-local angle, cut from recent samples and thinned."""

from __future__ import annotations

import numpy as np
import pytest

from valve_actuator.event_curve import PAD_DEG, SIMPLIFY_TOL_MM, RecentLift, commanded_box, event_curve, simplify

DEG_PER_SAMPLE = 0.6  # 1000 rpm on the 0.1 ms recording grid


def ringing_event(angle_deg: np.ndarray, open_deg: float, close_deg: float, lift_m: float = 0.01) -> np.ndarray:
    """A valve event shaped like the actuator's: a 20 deg ramp up, a ringing hold, a 30 deg ramp down, seated elsewhere."""
    up = np.clip((angle_deg - (open_deg - 10.0)) / 20.0, 0.0, 1.0)
    down = np.clip(((close_deg + 15.0) - angle_deg) / 30.0, 0.0, 1.0)
    ring = 0.05 * np.exp(-(angle_deg - open_deg) / 30.0) * np.sin((angle_deg - open_deg) / 3.0) * (angle_deg > open_deg + 10.0)
    return lift_m * np.minimum(up, down) * (1.0 + ring)


def test_simplify_stays_within_its_tolerance_of_every_sample_with_far_fewer_points() -> None:
    x = np.arange(0.0, 720.0, DEG_PER_SAMPLE)
    y = ringing_event(x, 350.0, 580.0) * 1e3  # mm
    keep = simplify(x, y, 0.02)
    assert keep[0] == 0 and keep[-1] == x.size - 1 and np.all(np.diff(keep) > 0)
    rebuilt = np.interp(x, x[keep], y[keep])
    assert np.abs(rebuilt - y).max() <= 0.02 + 1e-12  # mm: the promise itself, up to rounding
    assert keep.size < x.size / 4, (keep.size, x.size)  # the seated stretches and the ramps collapse


def test_simplify_keeps_short_and_straight_lines_whole_or_at_their_ends() -> None:
    assert list(simplify(np.array([0.0]), np.array([1.0]), 0.1)) == [0]
    assert list(simplify(np.array([0.0, 1.0]), np.array([1.0, 5.0]), 0.1)) == [0, 1]
    x = np.linspace(0.0, 10.0, 50)
    assert list(simplify(x, 2.0 * x + 1.0, 1e-9)) == [0, 49]


def test_recent_lift_keeps_only_the_last_two_cycles_and_refuses_ragged_input() -> None:
    recent = RecentLift(keep_deg=1440.0)
    for k in range(10):  # ten 360 deg batches
        a = np.arange(k * 360.0, (k + 1) * 360.0, DEG_PER_SAMPLE)
        recent.add(a, np.full(a.size, float(k)))
    crank, lift = recent.between(-1.0, 1e9)
    assert crank[-1] == pytest.approx(3600.0 - DEG_PER_SAMPLE)
    assert crank[-1] - crank[0] == pytest.approx(1440.0, abs=DEG_PER_SAMPLE)  # deg: two cycles, to within a sample
    assert set(np.unique(lift)) <= {5.0, 6.0, 7.0, 8.0, 9.0}
    with pytest.raises(ValueError, match="one length"):
        recent.add(np.zeros(3), np.zeros(2))


def test_event_curve_is_on_the_commands_local_angle_and_reaches_its_peak() -> None:
    cylinder_start = 720.0 * 3 + 180.0  # cycle 3 of a cylinder whose firing TDC is 180 deg after the crank's
    open_local, close_local = 350.0, 580.0
    a = np.arange(cylinder_start, cylinder_start + 720.0, DEG_PER_SAMPLE)
    lift = ringing_event(a - cylinder_start, open_local, close_local)
    recent = RecentLift()
    recent.add(a, lift)
    curve = event_curve(recent, cylinder_start + open_local, open_local, cylinder_start + 580.0)
    assert curve.shape[1] == 2
    # deg: the cut runs PAD_DEG either side of the commanded angles, to within a sample
    assert curve[0, 0] == pytest.approx(open_local - PAD_DEG, abs=DEG_PER_SAMPLE)
    assert curve[-1, 0] == pytest.approx(close_local + PAD_DEG, abs=DEG_PER_SAMPLE)
    assert curve[:, 1].max() == pytest.approx(lift.max() * 1e3, abs=SIMPLIFY_TOL_MM)  # mm: within the thinning tolerance
    # the achieved curve crosses 1 mm near the commanded open angle of this shape (10 deg before + 2 deg of ramp)
    rising = curve[: int(np.argmax(curve[:, 1])) + 1]
    up = np.interp(1.0, rising[:, 1], rising[:, 0])
    assert up == pytest.approx(open_local - 8.0, abs=1.0)  # deg: the shape's own crossing, to within the thinning


def test_event_curve_of_samples_no_longer_kept_is_empty() -> None:
    recent = RecentLift()
    recent.add(np.arange(0.0, 100.0, 1.0), np.zeros(100))
    assert event_curve(recent, 5000.0, 350.0, 5230.0).shape == (0, 2)


def test_an_event_closing_in_the_next_cycle_runs_past_720() -> None:
    start = 720.0 * 5
    a = np.arange(start, start + 1440.0, DEG_PER_SAMPLE)
    lift = ringing_event(a - start, 600.0, 800.0)
    recent = RecentLift()
    recent.add(a, lift)
    curve = event_curve(recent, start + 600.0, 600.0, start + 800.0)
    assert curve[-1, 0] == pytest.approx(840.0, abs=DEG_PER_SAMPLE) and np.all(np.diff(curve[:, 0]) > 0)
    box = commanded_box(600.0, 80.0, 0.008)  # the command wraps: close 80 deg of the next cycle
    assert box.tolist() == [[600.0, 0.0], [600.0, 8.0], [800.0, 8.0], [800.0, 0.0]]


def _simplify_numpy(x, y, tol):
    """The numpy Douglas-Peucker the compiled kernel replaced (the same operations, segment by segment)."""
    n = len(x)
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    todo = [(0, n - 1)]
    for _ in range(n):
        if not todo:
            break
        i, j = todo.pop()
        if j - i < 2:
            continue
        xs, ys = x[i + 1 : j], y[i + 1 : j]
        span = x[j] - x[i]
        line = y[i] + (y[j] - y[i]) * ((xs - x[i]) / span if span > 0 else 0.0)
        err = np.abs(ys - line)
        k = int(np.argmax(err))
        if err[k] > tol:
            m = i + 1 + k
            keep[m] = True
            todo += [(i, m), (m, j)]
    return np.flatnonzero(keep)


def test_the_compiled_simplify_keeps_the_points_the_numpy_one_kept() -> None:
    rng = np.random.default_rng(11)
    for case in range(200):
        n = int(rng.integers(1, 300))
        x = np.cumsum(rng.random(n))
        if case % 5 == 0:
            x[: n // 3] = x[0]  # runs of equal angles: segments of zero span
        y = np.cumsum(rng.normal(size=n)) * rng.random()
        tol = float(rng.random() * 0.5)
        assert np.array_equal(simplify(x, y, tol), _simplify_numpy(x, y, tol)), case
