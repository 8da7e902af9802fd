"""camless.runtime.thinning: the kept samples reconstruct the trace within the tolerance, keep what
they are told to, and are few where the trace is simple."""

from __future__ import annotations

import numpy as np
import pytest

from camless.runtime.thinning import crossings, extrema, keep_linear, max_deviation, run_peaks

N = 4000


def _signal(seed: int = 0) -> np.ndarray:
    """A trace with what a valve's has: rest, a fast rise with ringing, a hold, steps, a little noise."""
    rng = np.random.default_rng(seed)
    i = np.arange(N)
    rise = np.clip((i - 800) / 60.0, 0.0, 1.0)
    ring = 0.05 * np.exp(-np.clip(i - 860, 0, None) / 300.0) * np.sin(i / 3.0) * (i > 860)
    fall = np.clip((2600 - i) / 200.0, 0.0, 1.0)
    steps = 0.2 * ((i // 500) % 2)
    return 10e-3 * (np.minimum(rise, fall) + ring + steps) + 1e-7 * rng.standard_normal(N)


def _interp_error(v: np.ndarray, keep: np.ndarray) -> np.ndarray:
    i = np.arange(v.size)
    return np.abs(np.interp(i, i[keep], v[keep]) - v)


@pytest.mark.parametrize("tol", [1e-6, 5e-6, 20e-6, 100e-6])
def test_the_kept_samples_reconstruct_the_trace_within_the_tolerance(tol):
    v = _signal()
    keep = keep_linear(v, tol)
    assert keep[0] and keep[-1]
    assert _interp_error(v, keep).max() <= tol
    assert keep.sum() < 0.5 * N  # it thins: a trace that is mostly straight needs few of its samples


def test_a_looser_tolerance_keeps_fewer_samples_and_rest_costs_almost_nothing():
    v = _signal()
    counts = [int(keep_linear(v, tol).sum()) for tol in (1e-6, 5e-6, 20e-6, 100e-6)]
    assert counts == sorted(counts, reverse=True) and counts[-1] < counts[0] / 3
    flat = np.zeros(N)
    assert np.flatnonzero(keep_linear(flat, 1e-6)).tolist() == [0, N - 1]  # a valve at rest: its two ends


def test_forced_samples_are_kept_and_the_tolerance_still_holds():
    v = _signal(1)
    forced = np.zeros(N, dtype=bool)
    forced[np.random.default_rng(2).choice(N, 50, replace=False)] = True
    keep = keep_linear(v, 20e-6, forced)
    assert keep[forced].all()
    assert _interp_error(v, keep).max() <= 20e-6


def test_a_tolerance_per_sample_is_met_sample_by_sample():
    v = _signal(3)
    tol = np.maximum(5e-6, 0.01 * np.abs(v))  # relative with a floor, as a valve's lift is thinned
    keep = keep_linear(v, tol)
    assert np.all(_interp_error(v, keep) <= tol)
    assert keep.sum() < keep_linear(v, 5e-6).sum()  # looser where the value is large


def test_zero_tolerance_keeps_both_samples_of_every_change_and_nothing_else():
    v = np.repeat([0.0, 1000.0, -1000.0, 0.0, 1000.0, 0.0], [100, 3, 4, 50, 1, 200])  # a drive voltage
    keep = keep_linear(v, 0.0)
    changes = np.flatnonzero(np.diff(v) != 0.0)
    expected = sorted({0, v.size - 1, *changes.tolist(), *(changes + 1).tolist()})
    assert np.flatnonzero(keep).tolist() == expected
    assert np.array_equal(np.interp(np.arange(v.size), np.flatnonzero(keep), v[keep]), v)  # exact


def test_columns_of_a_curve_each_stay_within_their_own_tolerance():
    theta = np.linspace(0.0, 4.0 * np.pi, N)
    curve = np.column_stack([500.0 * (1.0 - np.cos(theta)), 1.0 + 40.0 * np.exp(-((theta - 2.0 * np.pi) ** 2))])  # a p-V loop's shape
    tol = np.array([2.0, 0.02])
    keep = keep_linear(curve, tol)
    for c in (0, 1):
        assert _interp_error(curve[:, c], keep).max() <= tol[c]
    # a zero-tolerance column is kept exactly beside a loose one
    mixed = np.column_stack([curve[:, 0], np.repeat([0.0, 1.0], N // 2)])
    keep = keep_linear(mixed, [2.0, 0.0])
    assert keep[N // 2 - 1] and keep[N // 2]


def test_bad_input_is_refused_with_a_reason():
    with pytest.raises(ValueError, match="finite"):
        keep_linear(np.array([0.0, np.nan, 1.0]), 1e-3)
    with pytest.raises(ValueError, match="not negative"):
        keep_linear(np.zeros(10), -1.0)
    with pytest.raises(ValueError, match="mask of shape"):
        keep_linear(np.zeros(10), 1.0, np.zeros(9, dtype=bool))
    with pytest.raises(ValueError, match="1-D or 2-D"):
        keep_linear(np.zeros((2, 2, 2)), 1.0)
    with pytest.raises(ValueError, match="do not fit"):
        keep_linear(np.zeros((10, 2)), [1.0, 2.0, 3.0])
    assert keep_linear(np.array([1.0, 2.0]), 1.0).tolist() == [True, True]  # two samples are their own line


def test_key_instants_crossings_peaks_and_extrema():
    v = np.array([0.0, 0.5, 1.5, 2.0, 1.2, 0.4, 0.0, 1.0, 3.0, 3.0, 0.2])
    assert np.flatnonzero(crossings(v, 1.0)).tolist() == [1, 2, 4, 5, 6, 7, 9, 10]
    assert np.flatnonzero(run_peaks(v, 1.0)).tolist() == [3, 8]  # the first of a flat top
    assert np.flatnonzero(extrema(v)).tolist() == [3, 6, 8]
    assert not extrema(np.arange(10.0)).any() and not run_peaks(v, 5.0).any()


def test_max_deviation_is_what_interpolation_misses():
    t = np.arange(5.0)
    assert max_deviation(t, np.array([0.0, 1.0, 0.0, 1.0, 0.0]), t[[0, 4]], np.array([0.0, 0.0])) == 1.0
