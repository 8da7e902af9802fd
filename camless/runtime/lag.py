"""How far a process's computed time trails the engine's crank, measured with local clocks only.

In real-time mode the engine puts step ``k`` (engine time ``t_s``) on ``engine/state`` when the
wall clock reaches it, so the engine's time *now* is about the newest step's ``t_s`` plus the wall
time since that step arrived. A process that has computed up to ``t_done`` trails the crank by
``lag = engine time now - t_done`` (0 when it is ahead: it computes a step from its start). No
clock is compared across processes or hosts; the only error is the step's delivery delay
(well under a millisecond on loopback), which makes the lag read small.

A process that hears a step late (it was frozen, or its threads were starved) would stamp it on
arrival and read no lag. So a step that carries the engine's send time is corrected by how much
later than the fastest step of the run it arrived: transit = arrival (this clock) - sent (the
engine's clock) includes the offset between the two clocks, which the least transit seen cancels;
the excess over that least transit is taken as delay, and the step counted as heard that much
earlier. The clocks' offset need not be small, only steady over the run.
"""

from __future__ import annotations

import math
import statistics
import time

DEG_PER_S_PER_RPM = 6.0


class LagMeter:
    def __init__(self) -> None:
        self._newest: tuple[float, float] | None = None  # (engine t_s of the newest step heard, wall when it arrived)
        self._least_transit_s = math.inf  # the least (arrival - sent) of the steps heard: the clocks' offset, no delay
        self.lags_s: list[float] = []
        self.worst_s = 0.0
        self.worst_deg = 0.0
        self.worst_at_t_s = 0.0

    def heard(self, step_t_s: float, arrived_wall_s: float, transit_s: float | None = None) -> float:
        """A step heard at ``arrived_wall_s`` (monotonic); ``transit_s``: its arrival on this host's wall clock minus the
        engine's send time on its own (None: the step carries none). Returns when it could have been heard (monotonic)."""
        if transit_s is not None:
            self._least_transit_s = min(self._least_transit_s, transit_s)
            arrived_wall_s -= transit_s - self._least_transit_s  # heard that much later than it could have been
        if self._newest is None or step_t_s > self._newest[0]:
            self._newest = (step_t_s, arrived_wall_s)
        return arrived_wall_s

    def engine_time_now(self, now_wall_s: float | None = None) -> float | None:
        if self._newest is None:
            return None
        t, arrived = self._newest
        return t + ((time.monotonic() if now_wall_s is None else now_wall_s) - arrived)

    def done_to(self, t_done_s: float, engine_speed_rpm: float, now_wall_s: float | None = None) -> float:
        """Note that the process has computed up to ``t_done_s``; its lag behind the crank, s."""
        now = self.engine_time_now(now_wall_s)
        if now is None:
            return 0.0
        lag = max(0.0, now - t_done_s)
        self.lags_s.append(lag)
        if lag > self.worst_s:
            self.worst_s, self.worst_at_t_s = lag, t_done_s
            self.worst_deg = lag * DEG_PER_S_PER_RPM * engine_speed_rpm
        return lag

    def summary(self) -> dict:
        return {
            "worst_ms": self.worst_s * 1e3, "worst_deg": self.worst_deg, "worst_at_t_s": self.worst_at_t_s,
            "median_ms": statistics.median(self.lags_s) * 1e3 if self.lags_s else 0.0, "samples": len(self.lags_s),
        }


def transit_s(sent_unix_s: float | None, arrived_monotonic_s: float) -> float | None:
    """A step's arrival on this host's wall clock minus the engine's send time (None if it carries none)."""
    if sent_unix_s is None:
        return None
    return time.time() - (time.monotonic() - arrived_monotonic_s) - sent_unix_s


__all__ = ["LagMeter", "transit_s"]
