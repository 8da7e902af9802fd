"""Firing order and cylinder phases of a four-stroke engine.

Convention (every role of a run uses it):

- ``crank_angle_deg``, the absolute crank angle, is cumulative from the run start: monotonic,
  never wrapped. Absolute 0 is the firing TDC of cylinder ``firing_order[0]``.
- Cylinder ``firing_order[j]`` of an n-cylinder engine has phase ``j * 720 / n`` deg: it reaches
  its firing TDC at absolute angles ``phase + 720 k``. An I4 fires every 180 deg, an I6 every 120.
- The cylinder-local angle is ``(crank - phase) mod 720`` in [0, 720); 0 is that cylinder's
  firing TDC (so intake is around 360-540, compression 540-720, expansion 0-180).
- The cylinder's cycle index is ``floor((crank - phase) / 720)``; cycle ``k`` spans the absolute
  angles ``[phase + 720 k, phase + 720 (k + 1))``. Cylinders with a phase > 0 therefore start the
  run (crank 0) in cycle -1.

Round-off: the cycle index is the one whose span, as computed by :func:`cycle_start_abs_deg`,
holds the angle, and the local angle is the angle minus that cycle's start, so the two always
agree (``cycle_start_abs_deg(k, phase) + local`` is the absolute angle to round-off, never 720 deg
off) and the local angle is never 720.0.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from numbers import Integral

import numpy as np
import numpy.typing as npt

__all__ = [
    "CYCLE_DEG",
    "FIRING_ORDERS",
    "cycle_index",
    "cycle_start_abs_deg",
    "cylinder_phases_deg",
    "local_angle_deg",
    "validate_firing_order",
]

CYCLE_DEG = 720.0  # deg: one four-stroke cycle, two crank revolutions

FIRING_ORDERS: dict[str, tuple[int, ...]] = {
    "I4": (1, 3, 4, 2),  # fires every 180 deg
    "I6": (1, 5, 3, 6, 2, 4),  # fires every 120 deg
}

_BELOW_720 = float(np.nextafter(CYCLE_DEG, 0.0))  # the largest float < 720


def validate_firing_order(order: Sequence[int]) -> tuple[int, ...]:
    """The order as a tuple, after checking it is a permutation of 1..n (n >= 1).

    Raises ValueError naming what is wrong: not integers, duplicates, cylinders out of range,
    missing cylinders.
    """
    if isinstance(order, (str, bytes)):
        raise ValueError(f"firing order must be a sequence of cylinder numbers, got the string {order!r}")
    try:
        items = list(order)
    except TypeError:
        raise ValueError(f"firing order must be a sequence of cylinder numbers, got {order!r}") from None
    n = len(items)
    if n < 1:
        raise ValueError("firing order is empty: it needs at least one cylinder")
    not_int = [x for x in items if isinstance(x, bool) or not isinstance(x, Integral)]
    if not_int:
        raise ValueError(f"firing order {items!r}: cylinder numbers must be integers, got {not_int!r}")
    cyls = [int(x) for x in items]
    problems = []
    dups = sorted(c for c, k in Counter(cyls).items() if k > 1)
    if dups:
        problems.append(f"duplicate cylinder(s) {dups}")
    outside = sorted({c for c in cyls if not 1 <= c <= n})
    if outside:
        problems.append(f"cylinder(s) {outside} outside 1..{n}")
    missing = sorted(set(range(1, n + 1)) - set(cyls))
    if missing:
        problems.append(f"missing cylinder(s) {missing}")
    if problems:
        raise ValueError(f"firing order {tuple(cyls)} is not a permutation of 1..{n}: " + "; ".join(problems))
    return tuple(cyls)


def cylinder_phases_deg(order: Sequence[int]) -> dict[int, float]:
    """Cylinder number -> phase in deg (``j * 720 / n`` for ``order[j]``), in firing order."""
    cyls = validate_firing_order(order)
    n = len(cyls)
    return {c: j * CYCLE_DEG / n for j, c in enumerate(cyls)}


def _cycle_and_start(crank_abs_deg: npt.ArrayLike, phase_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angle, cycle index as floats, cycle start) with start(k) <= angle < start(k + 1) exactly."""
    a = np.asarray(crank_abs_deg, dtype=float)
    phase = float(phase_deg)
    if not math.isfinite(phase):
        raise ValueError(f"phase_deg must be finite, got {phase!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError("crank_abs_deg must be finite")
    k = np.floor((a - phase) / CYCLE_DEG)
    # The division rounds: near a cycle boundary k can be one off. Fix it against the starts as
    # cycle_start_abs_deg computes them (two passes cover any one-off error).
    for _ in range(2):
        k = np.where(phase + CYCLE_DEG * k > a, k - 1.0, k)
        k = np.where(phase + CYCLE_DEG * (k + 1.0) <= a, k + 1.0, k)
    return a, k, phase + CYCLE_DEG * k


def local_angle_deg(crank_abs_deg: npt.ArrayLike, phase_deg: float) -> float | npt.NDArray[np.float64]:
    """Cylinder-local angle ``(crank - phase) mod 720`` in [0, 720), deg (vectorised).

    Computed as the angle minus the start of its cycle (see :func:`cycle_index`); the rare
    round-off result of exactly 720.0 is returned as the largest float below 720, so it stays
    in the cycle :func:`cycle_index` reports.
    """
    a, _k, start = _cycle_and_start(crank_abs_deg, phase_deg)
    local = a - start  # >= 0: start <= a exactly
    local = np.where(local >= CYCLE_DEG, _BELOW_720, local)
    return float(local) if local.ndim == 0 else local


def cycle_index(crank_abs_deg: float, phase_deg: float) -> int:
    """``floor((crank - phase) / 720)``: the cycle k with start(k) <= crank < start(k + 1)."""
    if np.ndim(crank_abs_deg) != 0:
        raise ValueError("cycle_index takes one crank angle; use local_angle_deg for arrays")
    # _cycle_and_start's arithmetic on Python floats (the same IEEE doubles, the same result): the scheduler asks
    # for every cylinder at every step, and numpy's per-call cost on a scalar was a tenth of its planning
    a, phase = float(crank_abs_deg), float(phase_deg)
    if not math.isfinite(phase):
        raise ValueError(f"phase_deg must be finite, got {phase!r}")
    if not math.isfinite(a):
        raise ValueError("crank_abs_deg must be finite")
    k = float(math.floor((a - phase) / CYCLE_DEG))
    for _ in range(2):
        if phase + CYCLE_DEG * k > a:
            k -= 1.0
        if phase + CYCLE_DEG * (k + 1.0) <= a:
            k += 1.0
    return int(k)


def cycle_start_abs_deg(cycle: int, phase_deg: float) -> float:
    """Absolute crank angle of the firing TDC that opens cycle ``cycle``: ``phase + 720 cycle``."""
    return float(phase_deg) + CYCLE_DEG * int(cycle)
