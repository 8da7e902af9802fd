"""Each finished valve event's lift against cylinder-local crank angle, for the recording's review view.

The actuator keeps its recent lift samples (:class:`RecentLift`); when an event has ended, the samples
around it are cut out, put on the cylinder-local angle of its command and thinned to the points that
carry its shape (:func:`event_curve`), and the commanded event is drawn beside it as a box
(:func:`commanded_box`): open and close angle (where the lift is to pass 1 mm) and the commanded lift.
numpy and one small compiled kernel, no I/O.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit

PAD_DEG = 40.0  # crank deg shown before the commanded opening and after the closing: the ramps and the seat
KEEP_DEG = 1440.0  # the samples of the last two cycles are kept: an event lasts at most 360 deg (engine sense)
MAX_KEEP_SAMPLES = 100_000  # and never more than this many (a very slow crank)
SIMPLIFY_TOL_MM = 0.05  # the thinned curve stays this close to every sample: about a pixel of a 10 mm plot 200 px tall


class RecentLift:
    """The lift samples of the last :data:`KEEP_DEG` of crank angle (absolute deg, m), in order."""

    def __init__(self, keep_deg: float = KEEP_DEG, max_samples: int = MAX_KEEP_SAMPLES) -> None:
        self.keep_deg, self.max_samples = keep_deg, max_samples
        self._crank = np.zeros(0)
        self._lift = np.zeros(0)

    def add(self, crank_deg: np.ndarray, lift_m: np.ndarray) -> None:
        crank, lift = np.asarray(crank_deg, float), np.asarray(lift_m, float)
        if crank.shape != lift.shape or crank.ndim != 1:
            raise ValueError(f"crank_deg and lift_m must be 1-D of one length (got {crank.shape} and {lift.shape})")
        if not crank.size:
            return
        self._crank = np.concatenate([self._crank, crank])
        self._lift = np.concatenate([self._lift, lift])
        keep = max(int(np.searchsorted(self._crank, self._crank[-1] - self.keep_deg)), self._crank.size - self.max_samples)
        self._crank, self._lift = self._crank[keep:], self._lift[keep:]

    def between(self, from_deg: float, to_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """(absolute crank deg, lift m) of the samples from ``from_deg`` to ``to_deg`` (those still kept)."""
        i = int(np.searchsorted(self._crank, from_deg, side="left"))
        j = int(np.searchsorted(self._crank, to_deg, side="right"))
        return self._crank[i:j].copy(), self._lift[i:j].copy()


def simplify(x: np.ndarray, y: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the points of (x, y) that keep the polyline within ``tol`` of every point, in y.

    Douglas-Peucker with the vertical distance (x increasing): a point is kept where the straight line
    between its kept neighbours would miss it by more than ``tol``. First and last are always kept.
    Compiled (:func:`_simplify`): the segment-by-segment loop in numpy took about 0.4 ms per event,
    a seventh of what the closed loop's physics costs an actuator at 3000 rpm.
    """
    x, y = np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be 1-D of one length (got {x.shape} and {y.shape})")
    n = x.size
    if n <= 2:
        return np.arange(n)
    return np.flatnonzero(_simplify(x, y, float(tol)))


@jit
def _simplify(x, y, tol):
    """The kept points of :func:`simplify` as a mask. Segments are taken last in, first out, at most n of them,
    each point's miss computed as ``y[i] + (y[j] - y[i]) * ((x[k] - x[i]) / span)`` against ``y[k]``, the first of
    the largest misses kept: the numpy version's operations, element by element, so the same points."""
    n = x.size
    keep = np.zeros(n, dtype=np.bool_)
    keep[0] = True
    keep[n - 1] = True
    stack_i = np.empty(2 * n, dtype=np.int64)
    stack_j = np.empty(2 * n, dtype=np.int64)
    stack_i[0], stack_j[0] = 0, n - 1
    top = 1
    for _ in range(n):  # every pass keeps one more point or closes a segment
        if top == 0:
            break
        top -= 1
        i, j = stack_i[top], stack_j[top]
        if j - i < 2:
            continue
        span = x[j] - x[i]
        best, k_best = -1.0, -1
        for k in range(i + 1, j):
            line = y[i] + (y[j] - y[i]) * ((x[k] - x[i]) / span if span > 0 else 0.0)
            err = abs(y[k] - line)
            if err > best:
                best, k_best = err, k
        if best > tol:
            keep[k_best] = True
            stack_i[top], stack_j[top] = i, k_best
            stack_i[top + 1], stack_j[top + 1] = k_best, j
            top += 2
    return keep


def event_curve(recent: RecentLift, open_crank_deg: float, open_local_deg: float, close_crank_deg: float,
                pad_deg: float = PAD_DEG, tol_mm: float = SIMPLIFY_TOL_MM) -> np.ndarray:
    """The achieved lift of one event as an (n, 2) array of (cylinder-local deg, mm), thinned.

    The local angle is the command's: ``open_local_deg`` at ``open_crank_deg``, counting on past 720 for
    an event that closes in the next cycle (as the actuator reports its angles). Empty when the samples
    of the event are no longer kept.
    """
    crank, lift = recent.between(open_crank_deg - pad_deg, close_crank_deg + pad_deg)
    if crank.size < 2:
        return np.zeros((0, 2))
    local = open_local_deg + (crank - open_crank_deg)
    lift_mm = lift * 1e3
    keep = simplify(local, lift_mm, tol_mm)  # the seated stretches at both ends become one segment each
    return np.column_stack([local[keep], lift_mm[keep]])


def commanded_box(open_local_deg: float, close_local_deg: float, lift_m: float) -> np.ndarray:
    """The commanded event as (deg, mm) corners: up at the open angle, the lift, down at the close angle."""
    close = close_local_deg if close_local_deg > open_local_deg else close_local_deg + 720.0  # closes in the next cycle
    mm = lift_m * 1e3
    return np.array([[open_local_deg, 0.0], [open_local_deg, mm], [close, mm], [close, 0.0]])


__all__ = ["PAD_DEG", "RecentLift", "commanded_box", "event_curve", "simplify"]
