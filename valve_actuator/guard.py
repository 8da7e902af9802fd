"""The actuator's own clearance guard: it refuses an event that would bring its valve near the piston.

The scheduler checks every strategy for valve-to-piston clash, but the actuator does not rely on
whoever sent a command: the guard runs on what the core will execute, the absolute crank angles,
turned into the cylinder's local ones (0 = firing TDC). An event whose stated local angles disagree
with its absolute ones, or that would stay open a whole cycle, is refused outright. Pure (no
kernels, no network); the lift envelope and the clearance limits are :mod:`valve_actuator.capability`'s.
"""

from __future__ import annotations

from camless.runtime.keys import ValveKind
from camless.runtime.messages import ValveEventCommand
from engine.geometry import EngineGeometry

from .capability import MAX_VOLTAGE_V, MIN_CLEARANCE_M, min_valve_clearance

CYCLE_DEG = 720.0
ANGLE_MATCH_DEG = 1e-6  # stated and computed local angles come from the same float arithmetic
REMEMBERED = 256  # clearances kept per guard: at a steady speed every cycle asks the same one


class ClearanceGuard:
    def __init__(self, cylinder: int, kind: ValveKind, phase_deg: float, geometry: EngineGeometry, voltage_V: float = MAX_VOLTAGE_V,
                 control: str = "open_loop") -> None:
        self.cylinder, self.kind, self.phase_deg, self.geometry = cylinder, kind, phase_deg, geometry
        self.voltage_V = voltage_V  # the drive: how fast and how far past its command the valve can rise
        self.control = control  # the controller: how late and fast it closes
        self.pocket_m = geometry.intake_pocket_depth_m if kind == "intake" else geometry.exhaust_pocket_depth_m
        self.limit_m = MIN_CLEARANCE_M[kind]
        # (local open, local close, lift, speed) -> min_valve_clearance's answer. The scheduler commands the same
        # event every cycle at a steady speed and load, and the full check (1440 crank angles, three envelopes) was
        # most of a command's cost, on the path every lockstep step waits for; the key is everything it depends on
        # besides the guard's own fixed settings, so a remembered answer is the same bits
        self._clearances: dict[tuple[float, float, float, float], tuple[float, float]] = {}

    def __call__(self, ev: ValveEventCommand, engine_speed_rpm: float) -> str | None:
        """None if the event is safe, else why it is refused."""
        window = ev.close_crank_deg - ev.open_crank_deg
        if not 0.0 < window < CYCLE_DEG:
            return f"unsafe: the valve would stay open {window:g} deg (a cycle is 720)"
        open_local = (ev.open_crank_deg - self.phase_deg) % CYCLE_DEG
        close_local = (open_local + window) % CYCLE_DEG
        for stated, actual in ((ev.open_local_deg, open_local), (ev.close_local_deg, close_local)):
            if abs((stated - actual + 360.0) % CYCLE_DEG - 360.0) > ANGLE_MATCH_DEG:
                return (f"inconsistent: local angle {stated:g} deg does not match the crank angles "
                        f"{ev.open_crank_deg:g}-{ev.close_crank_deg:g} ({actual:g} deg in cylinder {self.cylinder})")
        clearance, at_deg = self.clearance(open_local, close_local, ev.lift_m, engine_speed_rpm)
        if clearance < self.limit_m:
            return (f"unsafe: the valve would come within {clearance * 1e3:.2f} mm of the piston at {at_deg:g} deg "
                    f"(the actuator keeps at least {self.limit_m * 1e3:g} mm)")
        return None

    def clearance(self, open_local_deg: float, close_local_deg: float, lift_m: float, engine_speed_rpm: float) -> tuple[float, float]:
        """:func:`min_valve_clearance` of this valve's event (remembered: the same arguments give the same answer)."""
        key = (open_local_deg, close_local_deg, lift_m, engine_speed_rpm)
        got = self._clearances.get(key)
        if got is None:
            got = min_valve_clearance(self.geometry.head_gap_m, self.pocket_m, open_local_deg, close_local_deg, lift_m,
                                      engine_speed_rpm, self.voltage_V, self.control)
            if len(self._clearances) >= REMEMBERED:
                self._clearances.clear()  # a ramp asks a new speed every cycle: the oldest are of no more use
            self._clearances[key] = got
        return got


__all__ = ["ClearanceGuard"]
