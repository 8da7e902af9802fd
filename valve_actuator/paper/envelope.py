"""The lift envelope of the clash checks, measured on the actuator core: writes ``model/data/envelope.json``.

    .venv/bin/python -m valve_actuator.paper.envelope

The valve-to-piston checks (the scheduler's strategy validation and the actuator's own guard)
bound the lift of an event by :func:`valve_actuator.capability.lift_envelope_m`. Its two measured
parts come from here, per drive voltage:

- ``rise``: the highest lift any event reached t + ``RISE_LEAD_S`` seconds after its commanded
  opening angle minus the timing slack (``capability.TIMING_SLACK_DEG``), on a 0.1 ms grid: how
  fast the valve can rise;
- ``overshoot``: per commanded lift, the most the lift exceeded the command: the last stroke's
  kinetic energy carries the valve past the held lift when the stop rule latches.

Each is measured over engine speeds, windows and commanded lifts, three cycles each on an
``ActuatorCore`` (the valve as the engine runs it), and a margin is added (``MARGIN_M``).
tests/unit/valve_actuator/test_capability.py then checks the envelope against a different sweep,
the shipped maps' own events included. Regenerate this file when the controller or the model changes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from camless.runtime.messages import ValveEventCommand

OUT = Path(__file__).resolve().parents[1] / "model" / "data" / "envelope.json"
VOLTAGES_V = (700.0, 850.0, 1000.0, 1250.0, 1500.0)  # the scenario accepts 700-1500 V
# every half millimetre: the overshoot is the last stroke's, and where the stroke falls moves with the lift (a
# 9.5 mm event with the closed loop at 700 V overshot 0.68 mm, more than at 9 or 10 mm, 0.61 and 0.58)
LIFTS_M = tuple(round(1e-3 * (1.5 + 0.5 * k), 6) for k in range(22))  # 1.5 ... 12 mm
SPEEDS_RPM = (1000.0, 2000.0, 3000.0, 4500.0, 6000.0)
WINDOWS_DEG = (200.0, 260.0)
RISE_GRID_S = np.arange(0.0, 8e-3 + 1e-12, 0.1e-3)
MARGIN_M = 0.2e-3  # above every measured value: events between the measured ones (other states at the command) may reach a little higher
RISE_LEAD_S = 0.2e-3  # and the rise taken this much earlier: the open lead varies by +-0.1 ms with where the slider rests
CYCLES = 3


def steady_events(rpm: float, lift_m: float, voltage_V: float, open_deg: float, close_deg: float, *, cycles: int = CYCLES,
                  sample_s: float = 1e-5, control: str = "open_loop", opening: str = "plain") -> tuple[np.ndarray, np.ndarray]:
    """(crank angle, lift) of ``cycles`` events of one timing at a steady speed, run on an ActuatorCore as the engine runs it
    (``opening = "scheduled"``: the closed loop with its opening schedule, as ``[actuator] opening`` runs it)."""
    from ..core import ActuatorCore

    closed_loop = None
    if opening == "scheduled":
        from ..control.closed_loop import ClosedLoop
        from .closed_loop import OPENING_SCHEDULE

        if control != "closed_loop":
            raise ValueError("the opening schedule is the closed loop's")
        closed_loop = ClosedLoop(opening_schedule=OPENING_SCHEDULE)
    core = ActuatorCore(voltage_V=voltage_V, sample_s=sample_s, control=control, closed_loop=closed_loop)
    dps = 6.0 * rpm
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    core.add_events([ValveEventCommand(cycle=k, open_local_deg=open_deg, close_local_deg=close_deg % 720.0,
                                       open_crank_deg=720.0 * k + open_deg, close_crank_deg=720.0 * k + close_deg, lift_m=lift_m)
                     for k in range(cycles)])
    outs, t = [], 0.0
    while t < cycles * 720.0 / dps + 0.02:
        core.timeline.add(t, dps * t, [(t, rpm)])
        outs.append(core.do_step(t + 0.01))
        t += 0.01
    return np.concatenate([o.crank_angle_deg for o in outs]), np.concatenate([o.lift_m for o in outs])


def measure() -> dict:
    from .. import capability as cap

    table = {"voltages_V": list(VOLTAGES_V), "lifts_m": list(LIFTS_M), "rise_grid_s": RISE_GRID_S.tolist(), "margin_m": MARGIN_M,
             "rise_m": [], "overshoot_m": []}
    for voltage in VOLTAGES_V:
        rise = np.zeros_like(RISE_GRID_S)
        over = np.zeros(len(LIFTS_M))
        for i, lift_m in enumerate(LIFTS_M):
            for rpm in SPEEDS_RPM:
                for window in WINDOWS_DEG:
                    for control in cap.CONTROLS:  # one table bounds both controllers: the larger of the two
                        crank, lift = steady_events(rpm, lift_m, voltage, 350.0, 350.0 + window, control=control)
                        over[i] = max(over[i], float(lift.max()) - lift_m)
                        for k in range(CYCLES):
                            t = (crank - (720.0 * k + 350.0 - cap.TIMING_SLACK_DEG)) / (6.0 * rpm)
                            sel = (t >= 0.0) & (t <= RISE_GRID_S[-1])
                            idx = np.ceil(t[sel] / (RISE_GRID_S[1] - RISE_GRID_S[0]) - 1e-9).astype(int)  # the grid point at or after
                            np.maximum.at(rise, idx, lift[sel])
        rise = np.maximum.accumulate(rise)  # a bound must not fall: the highest lift reached by then
        lead = int(round(RISE_LEAD_S / (RISE_GRID_S[1] - RISE_GRID_S[0])))
        rise = np.concatenate([rise[lead:], np.full(lead, rise[-1])])
        table["rise_m"].append((rise + MARGIN_M).tolist())
        table["overshoot_m"].append((np.maximum(over, 0.0) + MARGIN_M).tolist())
        print(f"{voltage:6.0f} V: overshoot up to {over.max() * 1e3:.2f} mm; rise to 5 mm within {RISE_GRID_S[np.argmax(rise >= 5e-3)] * 1e3:.2f} ms", flush=True)
    return table


def main() -> int:
    table = measure()
    OUT.write_text(json.dumps(table, indent=None) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
