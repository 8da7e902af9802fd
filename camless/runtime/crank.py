"""Crank angle <-> time, shared by every role: the engine's forecast and a timeline of them.

The engine owns the crank. With each communication step it sends a forecast: the absolute crank
angle at ``t_s`` (cumulative from the run start, never wrapped) and the engine speed as knots
``(t_s, engine_speed_rpm)``, linear between knots and constant after the last. With a piecewise
linear speed profile the forecast is exact, and the angle is a quadratic in time on each segment:

    theta(t) = theta_a + 6 * (n_a * tau + 0.5 * a * tau**2),  tau = t - t_a, a = dn/dt   (deg, rpm)

(6 deg/s per rpm). ``time_at`` inverts it in closed form, in the cancellation-free form
``tau = 2 d / (n_a + sqrt(n_a**2 + 2 a d))`` with ``d = dtheta / 6``.

A :class:`CrankTimeline` keeps recent forecasts so a process can map any recent or coming instant
to a crank angle and back: each instant uses the newest forecast that starts at or before it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np

DEG_PER_S_PER_RPM = 6.0  # 360 deg per revolution / 60 s per minute


class ForecastError(ValueError):
    """A forecast that cannot be evaluated (non-positive speed, time before its start, ...)."""


def angle_at(t0_s: float, angle0_deg: float, knots: Sequence[tuple[float, float]], t_s: float) -> float:
    """Crank angle at ``t_s >= t0_s`` of the forecast (t0, angle0, knots)."""
    if t_s < t0_s:
        raise ForecastError(f"t_s = {t_s} is before the forecast start {t0_s}")
    theta = angle0_deg
    t_a, n_a = t0_s, knots[0][1]
    for t_b, n_b in knots[1:]:
        if t_b <= t_a:
            continue
        if t_s <= t_b:
            break
        theta += DEG_PER_S_PER_RPM * 0.5 * (n_a + n_b) * (t_b - t_a)
        t_a, n_a = t_b, n_b
    else:
        return theta + DEG_PER_S_PER_RPM * n_a * (t_s - t_a)  # constant speed after the last knot
    slope = (t_b - t_a) and (n_b - n_a) / (t_b - t_a)
    tau = t_s - t_a
    return theta + DEG_PER_S_PER_RPM * (n_a * tau + 0.5 * slope * tau * tau)


def rpm_at(t0_s: float, knots: Sequence[tuple[float, float]], t_s: float) -> float:
    t_a, n_a = t0_s, knots[0][1]
    for t_b, n_b in knots[1:]:
        if t_s <= t_b and t_b > t_a:
            return n_a + (n_b - n_a) * (t_s - t_a) / (t_b - t_a)
        t_a, n_a = max(t_a, t_b), n_b
    return n_a


def time_at(t0_s: float, angle0_deg: float, knots: Sequence[tuple[float, float]], angle_deg: float) -> float:
    """The instant the crank reaches ``angle_deg >= angle0_deg`` (speeds must stay positive)."""
    if angle_deg < angle0_deg:
        raise ForecastError(f"angle {angle_deg} deg is before the forecast start {angle0_deg} deg")
    theta = angle0_deg
    t_a, n_a = t0_s, knots[0][1]
    for t_b, n_b in [*knots[1:], (math.inf, math.nan)]:
        if t_b <= t_a:
            continue
        if n_a <= 0.0:
            raise ForecastError(f"engine speed {n_a} rpm at t = {t_a} s: the crank does not advance")
        if math.isinf(t_b):
            return t_a + (angle_deg - theta) / (DEG_PER_S_PER_RPM * n_a)
        seg = DEG_PER_S_PER_RPM * 0.5 * (n_a + n_b) * (t_b - t_a)
        if theta + seg >= angle_deg:
            d = (angle_deg - theta) / DEG_PER_S_PER_RPM
            a = (n_b - n_a) / (t_b - t_a)
            disc = max(n_a * n_a + 2.0 * a * d, 0.0)
            return t_a + 2.0 * d / (n_a + math.sqrt(disc))
        theta += seg
        t_a, n_a = t_b, n_b
    raise AssertionError("unreachable")  # the inf sentinel returns


class CrankTimeline:
    """Recent forecasts, newest last; maps instants to angles and back."""

    def __init__(self, keep_s: float = 2.0) -> None:
        self.keep_s = keep_s
        # forecasts covering instants from here on are kept whatever their age: an owner that lags
        # behind the crank (a real-time valve catching up) still needs them
        self.hold_from_s = math.inf
        self._t0: list[float] = []
        self._a0: list[float] = []
        self._knots: list[list[tuple[float, float]]] = []
        self._arrays: list[tuple[np.ndarray, ...] | None] = []  # per forecast, its segments as arrays (angles_at), once asked

    def add(self, t0_s: float, angle0_deg: float, knots: Sequence[tuple[float, float]]) -> None:
        if self._t0 and t0_s < self._t0[-1]:
            raise ForecastError(f"forecast at t = {t0_s} s is older than the newest one ({self._t0[-1]} s)")
        if not knots or knots[0][0] != t0_s:
            raise ForecastError("a forecast's first speed knot must be at its start time")
        if self._t0 and t0_s == self._t0[-1]:
            self._a0[-1], self._knots[-1], self._arrays[-1] = angle0_deg, list(knots), None
        else:
            self._t0.append(t0_s)
            self._a0.append(angle0_deg)
            self._knots.append(list(knots))
            self._arrays.append(None)
        while len(self._t0) > 2 and self._t0[1] < min(t0_s - self.keep_s, self.hold_from_s):
            del self._t0[0], self._a0[0], self._knots[0], self._arrays[0]

    @property
    def empty(self) -> bool:
        return not self._t0

    @property
    def oldest_t_s(self) -> float:
        return self._t0[0]

    @property
    def latest_t_s(self) -> float:
        return self._t0[-1]

    def _index_t(self, t_s: float) -> int:
        i = bisect.bisect_right(self._t0, t_s) - 1
        if i < 0:
            raise ForecastError(f"no forecast covers t = {t_s} s (oldest starts at {self._t0[0] if self._t0 else None})")
        return i

    def angle_at(self, t_s: float) -> float:
        i = self._index_t(t_s)
        return angle_at(self._t0[i], self._a0[i], self._knots[i], t_s)

    def _segments(self, i: int) -> tuple[np.ndarray, ...]:
        """Forecast ``i``'s knots as arrays: times (an inf appended), speeds (the last repeated), the angle at each
        knot and each segment's slope; built once per forecast (a valve asks at every step, for the same few).
        Built on Python floats (a forecast has a few knots: numpy's per-call cost was 20 us a forecast), in the
        same operations and order as the array form, so the same to the last bit."""
        arr = self._arrays[i]
        if arr is None:
            kt = [k[0] for k in self._knots[i]] + [math.inf]
            kn = [k[1] for k in self._knots[i]]
            kn.append(kn[-1])
            base, theta = [self._a0[i]], 0.0
            slope = []
            for j in range(len(kt) - 1):
                width = kt[j + 1] - kt[j]
                if j < len(kt) - 2:  # np.cumsum's running sum, in its order
                    theta += DEG_PER_S_PER_RPM * 0.5 * (kn[j] + kn[j + 1]) * width
                    base.append(self._a0[i] + theta)
                dn = kn[j + 1] - kn[j]
                if not math.isfinite(width):
                    slope.append(0.0)
                elif width:
                    slope.append(dn / width)
                else:  # two knots at one instant: numpy's x / 0.0 (never looked up: the later knot's segment is)
                    slope.append(math.copysign(math.inf, dn) if dn else math.nan)
            arr = self._arrays[i] = (np.array(kt), np.array(kn), np.array(base), np.array(slope))
        return arr

    def _angles_in(self, i: int, ts: np.ndarray) -> np.ndarray:
        kt, kn, base, slope = self._segments(i)
        if kt.size == 2:  # one knot (constant speed): every instant on its one segment
            tau = ts - kt[0]
            return base[0] + DEG_PER_S_PER_RPM * (kn[0] * tau + 0.5 * slope[0] * tau * tau)
        j = np.clip(np.searchsorted(kt, ts, side="right") - 1, 0, kt.size - 2)
        tau = ts - kt[j]
        return base[j] + DEG_PER_S_PER_RPM * (kn[j] * tau + 0.5 * slope[j] * tau * tau)

    def angles_at(self, t_s: np.ndarray) -> np.ndarray:
        """``angle_at`` for an array of instants (vectorised per forecast and segment)."""
        t_s = np.asarray(t_s, dtype=float)
        if not t_s.size:
            return np.empty(t_s.shape)
        lo, hi = float(t_s.min()), float(t_s.max())
        first = bisect.bisect_right(self._t0, lo) - 1
        if first < 0:
            raise ForecastError(f"no forecast covers t = {lo} s")
        last = bisect.bisect_right(self._t0, hi) - 1
        if first == last:  # the usual case: one forecast covers them all
            return self._angles_in(first, t_s)
        out = np.empty(t_s.shape)
        which = first + np.searchsorted(np.asarray(self._t0[first:last + 1]), t_s, side="right") - 1
        for i in np.unique(which):
            sel = which == i
            out[sel] = self._angles_in(int(i), t_s[sel])
        return out

    def rpm_at(self, t_s: float) -> float:
        i = self._index_t(t_s)
        return rpm_at(self._t0[i], self._knots[i], t_s)

    def time_at(self, angle_deg: float) -> float:
        i = bisect.bisect_right(self._a0, angle_deg) - 1
        if i < 0:
            raise ForecastError(f"no forecast covers crank angle {angle_deg} deg")
        return time_at(self._t0[i], self._a0[i], self._knots[i], angle_deg)
