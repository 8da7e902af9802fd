"""Piecewise-linear profiles of time: engine speed, load, anything a scenario prescribes.

A profile is a list of knots ``(t_s[i], values[i])``; between knots it is linear, before the first
knot it holds ``values[0]`` and after the last it holds ``values[-1]``. A single knot is a
constant. Everything here is exact for that definition: :meth:`PiecewiseLinear.knots` returns the
exact piecewise-linear representation on an interval and :meth:`PiecewiseLinear.integral` sums
its trapezoids (so the crank angle from a speed profile is exact, not quadrature).
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

__all__ = ["PiecewiseLinear"]


def _check_time(name: str, t: float) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"{name} must be finite, got {t!r}")
    return t


@dataclass(frozen=True)
class PiecewiseLinear:
    """Linear between knots, constant beyond both ends.

    ``t_s`` (s) strictly increasing, ``values`` the same length (>= 1), all finite. Lists are
    accepted and stored as tuples of floats, so a profile is hashable.
    """

    t_s: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        try:
            t = tuple(float(x) for x in self.t_s)
            v = tuple(float(x) for x in self.values)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"t_s and values must be sequences of numbers: {exc}") from None
        if len(t) != len(v):
            raise ValueError(f"t_s and values must have the same length, got {len(t)} and {len(v)}")
        if len(t) < 1:
            raise ValueError("a profile needs at least one knot (t_s and values are empty)")
        for name, seq in (("t_s", t), ("values", v)):
            bad = [i for i, x in enumerate(seq) if not math.isfinite(x)]
            if bad:
                raise ValueError(f"{name} must be finite; index {bad[0]} is {seq[bad[0]]!r}")
        for i in range(1, len(t)):
            if not t[i] > t[i - 1]:
                raise ValueError(
                    f"t_s must be strictly increasing; t_s[{i - 1}] = {t[i - 1]!r} >= t_s[{i}] = {t[i]!r}"
                )
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "values", v)

    @classmethod
    def constant(cls, value: float) -> PiecewiseLinear:
        """The profile equal to ``value`` at all times (one knot at t = 0)."""
        return cls(t_s=(0.0,), values=(float(value),))

    def value_at(self, t_s: float) -> float:
        """The profile at time ``t_s`` (s): linear between knots, clamped beyond both ends."""
        t = _check_time("t_s", t_s)
        ts, vs = self.t_s, self.values
        if t <= ts[0]:
            return vs[0]
        if t >= ts[-1]:
            return vs[-1]
        i = bisect.bisect_right(ts, t)  # ts[i-1] <= t < ts[i], 1 <= i <= len-1
        t0, t1 = ts[i - 1], ts[i]
        v0, v1 = vs[i - 1], vs[i]
        if t == t0:
            return v0
        w = (t - t0) / (t1 - t0)
        return v0 + w * (v1 - v0)

    def knots(self, t0_s: float, t1_s: float) -> list[tuple[float, float]]:
        """Exact piecewise-linear representation on ``[t0_s, t1_s]``.

        ``(t0, v(t0))``, then every breakpoint strictly inside ``(t0, t1)`` with its value, then
        ``(t1, v(t1))``. Linear interpolation between consecutive returned points reproduces
        :meth:`value_at` everywhere on the interval. ``t0_s == t1_s`` gives two equal points.
        """
        t0 = _check_time("t0_s", t0_s)
        t1 = _check_time("t1_s", t1_s)
        if t1 < t0:
            raise ValueError(f"knots needs t0_s <= t1_s, got t0_s = {t0!r} > t1_s = {t1!r}")
        ts, vs = self.t_s, self.values
        lo = bisect.bisect_right(ts, t0)  # first breakpoint > t0
        hi = bisect.bisect_left(ts, t1)  # first breakpoint >= t1
        inner = [(ts[i], vs[i]) for i in range(lo, hi)]
        return [(t0, self.value_at(t0)), *inner, (t1, self.value_at(t1))]

    def integral(self, t0_s: float, t1_s: float) -> float:
        """Exact integral of the profile from ``t0_s`` to ``t1_s`` (value x s).

        One trapezoid per linear piece of :meth:`knots` (exact for a linear function), the
        clamped ends included. ``t1_s < t0_s`` gives minus the integral from ``t1_s`` to ``t0_s``.
        """
        t0 = _check_time("t0_s", t0_s)
        t1 = _check_time("t1_s", t1_s)
        if t1 < t0:
            return -self.integral(t1, t0)
        pts = self.knots(t0, t1)
        return math.fsum(0.5 * (va + vb) * (tb - ta) for (ta, va), (tb, vb) in itertools.pairwise(pts))
