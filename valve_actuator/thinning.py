"""What the run recording keeps of a valve's per-step samples (docs/architecture.md, "Recordings that stay small").

The actuator's samples on the 0.1 ms recording grid go to the recording thinned
(:mod:`camless.runtime.thinning`, :class:`camless.runtime.recording.GroupThinning`): per signal,
the samples that linear interpolation needs to stay within the tolerance below, and always the
event's key instants. The figures of an event (its timing, peak lift, seating velocity, energy)
come from the core, never from the recording, and the step replies to the engine keep every
sample (the gas exchange integrates them): only the recording is thinned.

Tolerances, and why:

- ``lift_m``: 1 % of the lift, and at least 5 um. What the valve does to the engine goes with its
  curtain area, pi D L: 1 % of the lift is 1 % of the flow area at every lift, the measure the gas
  exchange sees. Near the seat the 5 um keep the landing and its rebounds (up to about 25 um)
  visible. At full lift it is 0.1 mm, a fifth of the ringing after the opening. Tighter costs
  more than the whole file may hold: 1 um alone would be about 3200 samples, 80 kB, per
  valve-second (docs/architecture.md has the table).
- ``velocity_m_s``: 0.5 m/s. Between its samples the 0.1 ms grid itself misses the solver's
  velocity by up to 0.58 m/s (the ratchet's strokes and the ringing are faster than 0.1 ms), so a
  tighter tolerance would mostly reproduce the grid's aliasing; 0.5 m/s is 10 % of the 5 m/s the
  valve reaches. At the seat the samples are kept as they are.
- ``voltage_V``, ``clutch``, ``commanded_lift_m``: 0, exact: both samples of every change (they are
  step signals: a drive switch or a command is neither moved nor blurred).

Key instants, kept as they are in ``lift_m``: both samples around every crossing of 1 mm (the
timing level: a crossing read from the recording with linear interpolation is where the full trace
puts it), the largest sample of every stretch above 1 mm (the peak), and the seat: both samples
around the first passage below ``SEAT_LEVEL_M`` after each closing 1 mm crossing, which are kept
in ``velocity_m_s`` too (the landing speed on the grid).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from camless.runtime.recording import GroupThinning
from camless.runtime.thinning import crossings, run_peaks

from .control.drive import TIMING_LIFT_M

__all__ = ["LIFT_TOLERANCE_M", "SEAT_LEVEL_M", "VALVE_THINNING", "VELOCITY_TOLERANCE_M_S", "key_instants"]

LIFT_TOLERANCE_M = (5e-6, 0.01)
VELOCITY_TOLERANCE_M_S = 0.5
# The valve lands at about 0.3-0.5 m/s, 30-50 um per 0.1 ms sample, and rebounds by up to ~25 um:
# below 10 um it is on its seat to within a third of a sample's travel.
SEAT_LEVEL_M = 10e-6


def key_instants(values: Mapping[str, np.ndarray], state: dict) -> dict[str, np.ndarray]:
    """The samples of a batch always recorded: in lift the 1 mm crossings, peaks and seats, in velocity the seats.

    ``values`` starts with the last sample of the batch before (when there was one);
    ``state["closing"]`` carries a closing 1 mm crossing whose seat is still to come into the next batch.
    """
    lift = np.asarray(values["lift_m"], dtype=np.float64)
    down = np.flatnonzero((lift[:-1] >= TIMING_LIFT_M) & (lift[1:] < TIMING_LIFT_M)) + 1  # closing crossings
    below_seat = np.flatnonzero((lift[:-1] >= SEAT_LEVEL_M) & (lift[1:] < SEAT_LEVEL_M)) + 1
    starts = np.concatenate([[0], down]).astype(np.int64) if state.get("closing", False) else down
    at = np.searchsorted(below_seat, starts)  # the first passage below the seat level after each
    seat = np.zeros(lift.size, dtype=bool)
    first_below = below_seat[at[at < below_seat.size]]
    seat[first_below] = True
    seat[first_below - 1] = True
    state["closing"] = bool(starts.size) and bool(at[-1] == below_seat.size)  # the last one's seat is still to come
    keys = {"lift_m": crossings(lift, TIMING_LIFT_M) | run_peaks(lift, TIMING_LIFT_M) | seat}
    if "velocity_m_s" in values:
        keys["velocity_m_s"] = seat
    return keys


VALVE_THINNING = GroupThinning(
    tolerances={
        "lift_m": LIFT_TOLERANCE_M,
        "velocity_m_s": VELOCITY_TOLERANCE_M_S,
        "voltage_V": 0.0,
        "clutch": 0.0,
        "commanded_lift_m": 0.0,
    },
    key_instants=key_instants,
)
