"""Thinning sampled traces for the recording: keep the samples a piecewise-linear reconstruction needs.

A trace on a uniform grid (the actuators' 0.1 ms, the engine's 0.5 ms) spends most of its samples
where nothing happens: a valve that rests or holds. :func:`keep_linear` chooses the samples to keep so
that the straight lines between kept samples (linear interpolation, what the viewer draws and
``numpy.interp`` computes) stay within a tolerance of every sample of the full trace, and keeps
every sample asked for (``keep``: the key instants). A tolerance of 0 keeps both samples of every
change, which is exact for a step signal (a drive voltage, a clutch command).

:func:`crossings` and :func:`run_peaks` find key instants: both samples around every crossing of
a level (read back with linear interpolation, a crossing is then exactly where the full trace puts
it), the largest sample of every run above a level (the peak is kept as it is), and :func:`extrema`,
every local maximum and minimum (a piston's dead centres, a cylinder's peak pressure).

Everything is vectorised numpy over a batch, with a bounded number of passes (no per-sample Python
loop): it runs in every actuator on every batch, where its cost counts against the valve's physics.

How the samples are chosen: a sample's neighbourhood needs a kept sample every ``sqrt(8 tol / c)``
samples, where ``c`` is the largest second difference nearby (a parabola's chord deviates by
``c L^2 / 8`` over ``L`` samples); the samples are placed at half that density, every segment is
then checked against the full trace and one that deviates by more than its tolerance is split at
its worst sample (repeated until none does), and finally kept samples are dropped, every other one
at a time, twice, wherever the longer segment that results still holds. The result is within the
tolerance by construction (the check is the definition); measured on actuator traces it keeps
within 3 % of the samples Ramer-Douglas-Peucker keeps, at about a tenth of the cost of RDP
vectorised the same way (whose recursion depth makes it 30 passes over a batch).
"""

from __future__ import annotations

import numpy as np

__all__ = ["crossings", "extrema", "keep_linear", "keep_linear_each", "max_deviation", "run_peaks"]

_MAX_SPLITS = 64  # split passes before what still deviates is kept whole (measured: 1-3 passes are needed)
# The first placement at half the density the curvature asks for, then two every-other-sample
# removal passes: on actuator traces as few samples as a full placement with four passes (and within
# 2 % of Ramer-Douglas-Peucker), at two thirds of its cost; more passes save under 3 % more.
_DENSITY = 0.5
_DROP_PASSES = 2
_TINY = 1e-200  # a zero tolerance in a signal thinned with others: deviations above this count


def keep_linear(values: np.ndarray, tol, keep: np.ndarray | None = None) -> np.ndarray:
    """The samples to keep (a boolean mask) so that linear interpolation between them stays within ``tol``.

    ``values`` is 1-D (one signal) or ``(n, k)`` (k signals on the same instants, such as the points
    of a curve; every column stays within its own tolerance). ``tol`` is a number, one number per
    column, or an array of ``values``' shape (a tolerance per sample, e.g. relative to the value).
    The first and the last sample and every sample of ``keep`` are kept. A tolerance of 0 keeps
    both samples of every change (exact for a step signal).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim not in (1, 2):
        raise ValueError(f"values must be 1-D or 2-D, not of shape {v.shape}")
    n = v.shape[0]
    out = np.zeros(n, dtype=bool) if keep is None else np.array(keep, dtype=bool)
    if out.shape != (n,):
        raise ValueError(f"keep must be a boolean mask of shape ({n},), not {out.shape}")
    if not np.isfinite(v).all():
        raise ValueError("values must be finite")
    v2 = v.reshape(n, -1)
    t = np.asarray(tol, dtype=np.float64)
    if v.ndim == 1 and t.ndim == 1:
        t = t[:, None]  # a tolerance per sample of the one signal
    try:
        t = np.broadcast_to(t, v2.shape)
    except ValueError:
        raise ValueError(f"tolerances of shape {np.shape(tol)} do not fit values of shape {v.shape}") from None
    if not np.isfinite(t).all() or (t < 0.0).any():
        raise ValueError("tolerances must be finite and not negative")
    if n <= 2:
        out[:] = True
        return out
    out[0] = out[-1] = True
    exact = (t == 0.0).all(axis=0)
    if exact.any():  # both sides of every change: exact under linear interpolation
        changed = (v2[1:, exact] != v2[:-1, exact]).any(axis=1)
        out[1:] |= changed
        out[:-1] |= changed
        if exact.all():
            return out
    loose = ~exact
    vl, tl = (v2[:, 0], t[:, 0]) if v2.shape[1] == 1 else (v2[:, loose], t[:, loose])
    if vl.ndim == 1 and np.ptp(vl) <= tl.min():
        return out  # flat within the tolerance (a valve at rest): no line through any two samples strays further
    inv = 1.0 / np.maximum(tl, _TINY)  # a zero tolerance (of some samples): any deviation is too much
    forced = out.copy()  # never dropped below
    # a first placement from the local curvature (the largest second difference of each neighbourhood)
    c = np.zeros_like(vl)
    c[1:-1] = np.abs(vl[:-2] - 2.0 * vl[1:-1] + vl[2:])
    c[1:] = np.maximum(c[1:], c[:-1])
    c[:-1] = np.maximum(c[:-1], c[1:])
    density = np.sqrt(c * (0.125 * _DENSITY**2 * inv))
    if density.ndim == 2:
        density = density.max(axis=1)
    marks = np.floor(np.cumsum(density))
    out[1:] |= marks[1:] != marks[:-1]
    # split every segment that deviates at its worst sample, until none does
    for _ in range(_MAX_SPLITS):
        dev, k, seg = _deviation(vl, inv, out)
        bad = dev > 1.0
        if not bad.any():
            break
        worst = np.maximum.reduceat(np.where(bad, dev, 0.0), k[:-1])
        out[bad & (dev == worst[seg])] = True
    else:
        dev, k, seg = _deviation(vl, inv, out)
        failing = np.zeros(k.size, dtype=bool)
        failing[seg[dev > 1.0]] = True
        out |= failing[seg]  # what still deviates is kept whole
    # drop every other kept sample where the longer segment holds
    for p in range(_DROP_PASSES):
        k = np.flatnonzero(out)
        cand = k[1 + p % 2 : -1 : 2]
        cand = cand[~forced[cand]]
        if not cand.size:
            continue
        trial = out.copy()
        trial[cand] = False
        dev, kt, seg = _deviation(vl, inv, trial)
        bad = dev > 1.0
        if bad.any():
            failing = np.zeros(kt.size, dtype=bool)
            failing[seg[bad]] = True
            trial[cand[failing[np.cumsum(trial)[cand] - 1]]] = True  # each dropped sample lies in one new segment
        out = trial
    return out


def keep_linear_each(values: np.ndarray, tol, keep: np.ndarray | None = None) -> np.ndarray:
    """:func:`keep_linear` of each column of ``values`` (n, k) on its own: a mask per column, (n, k).

    ``tol`` is one number per column or an (n, k) array; ``keep`` an (n, k) mask or None. The
    columns are thinned in one pass over their concatenation (each column's ends kept, so no
    segment spans two columns), which shares numpy's per-call cost among them.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values must be 2-D (samples x signals), not of shape {v.shape}")
    n, k = v.shape
    try:
        t = np.broadcast_to(np.asarray(tol, dtype=np.float64), (n, k))
    except ValueError:
        raise ValueError(f"tolerances of shape {np.shape(tol)} do not fit values of shape {v.shape}") from None
    forced = np.zeros((n, k), dtype=bool) if keep is None else np.array(keep, dtype=bool)
    if forced.shape != (n, k):
        raise ValueError(f"keep must be a boolean mask of shape {(n, k)}, not {forced.shape}")
    out = np.ones((n, k), dtype=bool)
    if n <= 2 or k == 0:
        return out
    exact = (t == 0.0).all(axis=0)
    for c in np.flatnonzero(exact):
        out[:, c] = keep_linear(v[:, c], 0.0, forced[:, c])
    loose = np.flatnonzero(~exact)
    if loose.size:
        ends = np.zeros((n, loose.size), dtype=bool)
        ends[0] = ends[-1] = True
        flat = keep_linear(v[:, loose].T.ravel(), t[:, loose].T.ravel(), (forced[:, loose] | ends).T.ravel())
        out[:, loose] = flat.reshape(loose.size, n).T
    return out


def _deviation(v: np.ndarray, inv_tol: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample |value - interpolation between kept samples| / tolerance (the largest over the columns
    of a 2-D ``v``; above 1 is too far); the kept indices; each sample's segment."""
    k = np.flatnonzero(keep)
    seg = np.cumsum(keep) - 1  # the segment a sample is in, by the kept sample that opens it
    seg[-1] = k.size - 2  # the last sample closes the last segment
    a, b = k[seg], k[seg + 1]
    frac = (np.arange(keep.size) - a) / (b - a)
    va = v[a]
    if v.ndim == 2:
        frac = frac[:, None]
    ratio = np.abs(v - va - (v[b] - va) * frac) * inv_tol
    if ratio.ndim == 2:
        ratio = ratio.max(axis=1)
    return ratio, k, seg


def max_deviation(t_full: np.ndarray, v_full: np.ndarray, t_kept: np.ndarray, v_kept: np.ndarray) -> float:
    """The largest |full - linear interpolation of the kept samples| over the full trace's instants."""
    return float(np.max(np.abs(np.interp(t_full, t_kept, v_kept) - v_full))) if len(t_full) else 0.0


def crossings(values: np.ndarray, level: float) -> np.ndarray:
    """Both samples around every crossing of ``level`` (a boolean mask), either way."""
    v = np.asarray(values, dtype=np.float64)
    above = v >= level
    change = above[1:] != above[:-1]
    out = np.zeros(v.size, dtype=bool)
    out[:-1] |= change
    out[1:] |= change
    return out


def extrema(values: np.ndarray) -> np.ndarray:
    """The local maxima and minima (a boolean mask): where the slope changes sign; a flat top counts at its first sample."""
    v = np.asarray(values, dtype=np.float64)
    out = np.zeros(v.size, dtype=bool)
    if v.size < 3:
        return out
    s = np.sign(np.diff(v))
    nz = np.flatnonzero(s)  # flat stretches carry the slope before them
    if nz.size < 2:
        return out
    turn = s[nz[1:]] != s[nz[:-1]]
    out[nz[:-1][turn] + 1] = True  # the sample after the last step of the old slope
    return out


def run_peaks(values: np.ndarray, level: float) -> np.ndarray:
    """The largest sample of every run of samples at or above ``level`` (a boolean mask; the first of ties)."""
    v = np.asarray(values, dtype=np.float64)
    out = np.zeros(v.size, dtype=bool)
    idx = np.flatnonzero(v >= level)
    if not idx.size:
        return out
    starts = np.flatnonzero(np.diff(idx, prepend=-2) > 1)  # where a run begins, within idx
    run = np.cumsum(np.diff(idx, prepend=-2) > 1) - 1
    peak = np.maximum.reduceat(v[idx], starts)
    at = np.flatnonzero(v[idx] == peak[run])
    first = at[np.diff(run[at], prepend=-1) != 0]
    out[idx[first]] = True
    return out
