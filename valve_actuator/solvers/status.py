"""What a solver call reports when it returns: the one definition of the status codes.

An :class:`enum.IntEnum`: numba compiles its members as integer constants (a member compares and
returns like an int64 inside the kernels, no cost), they are cached on disk like any other
global, and from Python a status prints by name. This module imports nothing compiled, so the
plain-numpy baseline (:mod:`valve_actuator.solvers.numpy_rk4`) can use it too.
"""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Why an ``advance`` (RK4, ETD) or the compiled valve-event loop stopped."""

    END = 0  # reached t_end
    EVENT = 1  # an event function crossed: the state is just past it, the caller applies its rule
    BUFFER_FULL = 2  # the sample buffer is full: the caller flushes it and calls again
    FINISH = 3  # ETD: less than a whole step left, the reference RK4 finishes the stretch
    RELINEARIZE = 4  # ETD: the slider left the bin of its linear part
    # 5 is unused (the values are kept as they were when the codes lived in three modules)
    PHASE = 6  # compiled loop: the valve-event controller changed phase
    NEED_KEY = 7  # compiled loop: no linear part for this mode yet, the caller computes it
    EVENTS_FULL = 8  # compiled loop: the event log is full
    INSTABLE = 9  # compiled loop: the state is not finite
    ZENO = 10  # compiled loop: too many events within 1 ms


__all__ = ["Status"]
