"""Drive and command: the open-loop square wave of Section 4 and a full valve event.

Square wave (Section 4): the voltage is +-V and flips polarity when the slider passes
|x_ra| = 0.4 mm in the direction it is being driven ("when the ratchet wheel is rotated one
step"). The amplitude is not printed; :data:`DEFAULT_VOLTAGE_V` is chosen as described in
docs/model.md ("Drive amplitude").

Valve event (docs/model.md, "Valve event"): open, hold, close as one command.
- open at t_open: clutch open, pawls drive, square wave from +V;
- stop rule: when the settled lift G_static * beta (the lift at which the train comes to rest
  if held now, read from the bevel-side angle of shaft G) rises through the target, the clutch
  locks (hold) and the voltage goes to zero in the same instant, so no further stroke reaches
  the valve; the valve rings about the target and settles on it;
- close at t_close: clutch close (bevel 5: the same forward wheel motion now lowers the valve)
  with the eddy-current brake on shaft G engaged, square wave again. The brake turns the valve
  spring's aiding torque into a net resisting one, so the pawls keep driving and the valve
  closes in ratchet steps instead of slamming (``close_mode="brake"``, the default).
  ``close_mode="escapement"`` flips the pawls to restrain the wheel instead, with no brake: it
  is kept because it is the first design the paper's mechanism suggests, and docs/model.md
  shows why it was rejected (its drops slam the valve at several m/s);
- seated: at the first seat contact the voltage goes to zero and the clutch locks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import rules
from .closed_loop import ClosedLoop, fill_ctrl, stable_rk4_step_s
from .hybrid import DT_PAPER, Simulator, Trajectory
from ..model.state import EVENT_NAMES
from ..model.parameters import ValveTrainParameters, load_parameters
from ..model.state import SolverName, M_V, M_X_SWITCH, X_V, XD_V

CloseMode = Literal["brake", "escapement"]
DEFAULT_VOLTAGE_V = 1000.0
SWITCH_STROKE_M = 0.4e-3  # Section 4: polarity changes when |x_ra| > 0.4 (mm)
TIMING_LIFT_M = 1e-3  # valve timing is read where the lift passes 1 mm


class SquareWave:
    """Section 4's open-loop drive: flip the polarity at each switching stroke, forever.

    It switches the voltage on at the time the run first asks it (no separate start call).
    """

    def __init__(self, voltage_V: float = DEFAULT_VOLTAGE_V, switch_stroke_m: float = SWITCH_STROKE_M) -> None:
        self.voltage_V = voltage_V
        self.switch_stroke_m = switch_stroke_m
        self.started = False

    def start(self, sim: Simulator) -> None:
        sim.m[M_X_SWITCH] = self.switch_stroke_m
        sim.set_voltage(self.voltage_V)
        self.started = True

    def next_time(self, sim: Simulator) -> float:
        return sim.t if not self.started else math.inf

    def on_time(self, sim: Simulator) -> None:
        if not self.started:
            self.start(sim)

    def on_event(self, sim: Simulator, name: str) -> None:
        if name == "drive_switch":
            sim.set_voltage(-sim.m[M_V])


@dataclass(frozen=True)
class Landing:
    """The soft landing (docs/model.md, "Landing"): descend fast, then step the valve onto its seat.

    The close starts with the brake at ``brake_descent`` of its full coil current; when the stem
    sensor reads the lift falling through ``level_m`` the controller, ``delay_s`` later (the
    sensor's latency), sets the drive to ``voltage_V`` and the brake to ``brake_land``.
    """

    level_m: float
    voltage_V: float
    brake_descent: float
    brake_land: float
    delay_s: float = 50e-6

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return (self.level_m, self.voltage_V, self.brake_descent, self.brake_land, self.delay_s)


@dataclass(frozen=True)
class ValveCommand:
    """One commanded valve event: reach ``lift_m`` from ``t_open_s``, start closing at ``t_close_s``."""

    lift_m: float
    t_open_s: float
    t_close_s: float
    voltage_V: float = DEFAULT_VOLTAGE_V
    switch_stroke_m: float = SWITCH_STROKE_M
    close_mode: CloseMode = "brake"
    landing: "Landing | None" = None  # None: Section 4's open-loop close with the full brake
    # "closed_loop": the sampled controller of docs/model.md section 22 (settings: closed_loop, or its defaults)
    control: Literal["open_loop", "closed_loop"] = "open_loop"
    closed_loop: "ClosedLoop | None" = None

    def __post_init__(self) -> None:
        if not (0.0 < self.lift_m and 0.0 <= self.t_open_s < self.t_close_s and self.voltage_V > 0.0):
            raise ValueError(f"invalid valve command {self!r}")
        if self.control not in ("open_loop", "closed_loop"):
            raise ValueError(f"control must be 'open_loop' or 'closed_loop', got {self.control!r}")
        if self.control == "closed_loop" and (self.landing is not None or self.close_mode != "brake"):
            raise ValueError("the closed loop has its own landing and closes with the brake")


class ValveEventController:
    """Follows one :class:`ValveCommand` through open, hold, close (rules in :mod:`rules`).

    Its state is the float array ``ctrl``, shared with the compiled loop of the fast solver.
    """

    compiled = True  # the fast solver may run it inside its compiled loop

    def __init__(self, command: ValveCommand, params: ValveTrainParameters | None = None) -> None:
        self.command = command
        self.ctrl = rules.make_ctrl(
            command.lift_m, command.t_open_s, command.t_close_s, command.voltage_V, command.switch_stroke_m,
            command.close_mode == "escapement", None if command.landing is None else command.landing.as_tuple(),
        )
        self.phases: list[tuple[float, str]] = []
        # the reference RK4's largest stable step with the brake this controller may use (None: C_brake's,
        # which the paper's step is sized for)
        self.max_dt_s: float | None = None
        if command.control == "closed_loop":
            params = params or load_parameters()
            cl = command.closed_loop or ClosedLoop()
            fill_ctrl(self.ctrl, cl, params)
            self.max_dt_s = min(DT_PAPER, stable_rk4_step_s(params, cl.brake.C_max_Nms / params.C_brake))

    @property
    def phase(self) -> str:
        return rules.PHASE_NAMES[int(self.ctrl[rules.K_PHASE])]

    @property
    def t_target_s(self) -> float:
        return float(self.ctrl[rules.K_T_TARGET])

    @property
    def t_seated_s(self) -> float:
        return float(self.ctrl[rules.K_T_SEATED])

    @property
    def seating_velocity_m_s(self) -> float:
        return float(self.ctrl[rules.K_V_SEAT])

    def note_phase(self, t_s: float) -> None:
        """Record a phase change (called after any rule that may change the phase)."""
        if not self.phases or self.phases[-1][1] != self.phase:
            self.phases.append((t_s, self.phase))

    def next_time(self, sim: Simulator) -> float:
        return float(rules.ctrl_next_time(self.ctrl))

    def on_time(self, sim: Simulator) -> None:
        if rules.ctrl_on_time(sim.t, sim.x, sim.m, sim.c, self.ctrl):
            sim.log("pawl_engage")
        self.note_phase(sim.t)

    def on_event(self, sim: Simulator, name: str) -> None:
        ev = EVENT_NAMES.index(name)
        value = sim.events[-1].value if sim.events else 0.0
        if rules.ctrl_on_event(sim.t, sim.x, sim.m, sim.c, self.ctrl, ev, value):
            sim.log("pawl_engage")
        self.note_phase(sim.t)


@dataclass
class ValveEventResult:
    """What one open-hold-close event produced, with the figures a reader checks."""

    trajectory: Trajectory
    command: ValveCommand
    t_target_s: float
    peak_lift_m: float
    t_open_1mm_s: float
    t_close_1mm_s: float
    t_seated_s: float
    seating_velocity_m_s: float
    phases: list[tuple[float, str]]


def crossing_times(t: np.ndarray, y: np.ndarray, level: float) -> tuple[float, float]:
    """First upward and last downward crossing of ``level``, linearly interpolated (nan if none)."""
    above = y >= level
    up = np.flatnonzero(~above[:-1] & above[1:])
    down = np.flatnonzero(above[:-1] & ~above[1:])

    def interp(i: int) -> float:
        return float(t[i] + (level - y[i]) * (t[i + 1] - t[i]) / (y[i + 1] - y[i]))

    return (interp(up[0]) if up.size else math.nan, interp(down[-1]) if down.size else math.nan)


def simulate_valve_event(
    command: ValveCommand,
    t_end_s: float,
    *,
    params: ValveTrainParameters | None = None,
    dt_s: float = DT_PAPER,
    t0_s: float = 0.0,
    solver: SolverName = "rk4",
) -> ValveEventResult:
    """Run one commanded valve event from rest (reference RK4 unless ``solver="fast"``)."""
    params = params or load_parameters()
    ctl = ValveEventController(command, params)
    if ctl.max_dt_s is not None and solver == "rk4":
        dt_s = min(dt_s, ctl.max_dt_s)  # the reference inside the stability bound of the brake in use
    sim = Simulator(params, dt_s=dt_s, t0_s=t0_s, solver=solver)
    traj = sim.run(t_end_s, ctl)
    t_up, t_down = crossing_times(traj.t_s, traj.x[:, X_V], TIMING_LIFT_M)
    return ValveEventResult(
        trajectory=traj,
        command=command,
        t_target_s=ctl.t_target_s,
        peak_lift_m=float(traj.x[:, X_V].max()) if traj.t_s.size else 0.0,
        t_open_1mm_s=t_up,
        t_close_1mm_s=t_down,
        t_seated_s=ctl.t_seated_s,
        seating_velocity_m_s=ctl.seating_velocity_m_s,
        phases=ctl.phases,
    )


__all__ = [
    "SquareWave", "Landing", "ValveCommand", "ValveEventController", "ValveEventResult", "simulate_valve_event",
    "crossing_times", "plan_valve_event", "DEFAULT_VOLTAGE_V", "SWITCH_STROKE_M", "TIMING_LIFT_M", "XD_V",
]


def plan_valve_event(
    lift_m: float,
    t_open_1mm_s: float,
    t_close_1mm_s: float,
    *,
    params: ValveTrainParameters | None = None,
    voltage_V: float = DEFAULT_VOLTAGE_V,
    dt_s: float = DT_PAPER,
) -> tuple[ValveCommand, float, float]:
    """Command times that make the valve pass 1 mm at the wanted opening and closing times.

    The actuator needs a lead: from the open command to 1 mm of lift, and from the close
    command down to 1 mm. Both come from one calibration event from rest with the same model
    (deterministic, so the planned event reproduces them). Returns (command, open lead, close lead).
    """
    params = params or load_parameters()
    probe_close = 0.01  # s after the open command: long enough to reach any lift and settle
    probe = simulate_valve_event(
        ValveCommand(lift_m, 0.0, probe_close, voltage_V=voltage_V), probe_close + 0.03, params=params, dt_s=dt_s
    )
    if math.isnan(probe.t_target_s):
        raise ValueError(f"the actuator does not reach {lift_m * 1e3:.3f} mm at {voltage_V:g} V")
    open_lead = probe.t_open_1mm_s
    close_lead = probe.t_close_1mm_s - probe_close
    t_open = t_open_1mm_s - open_lead
    t_close = t_close_1mm_s - close_lead
    if t_open < 0.0 or t_close <= t_open + probe.t_target_s:
        raise ValueError("the requested window is too short for the actuator to open, hold and close")
    return ValveCommand(lift_m, t_open, t_close, voltage_V=voltage_V), open_lead, close_lead
