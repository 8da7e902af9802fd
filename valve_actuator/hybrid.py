"""Event handling of the hybrid model and the simulation loop around the RK4 kernel.

:class:`Simulator` owns the state (Eq. 18), the mode vector and time. ``run`` alternates
between :func:`valve_actuator.solver.advance` (smooth stretches) and the transition rules
below, and hands the drive events (square-wave switch, watched lift level) and scheduled times
to a :class:`Controller`. Results come back as a :class:`Trajectory`.

Transition rules (docs/model.md, "Ratchet" and "Valve seat"):
- pawl_reversal: slider stops. Drive: the other pawl takes over if the net slider force beats
  what it must push (-p F_k > f_1 tau), else both pawls hold the slider (stick). Escapement: the
  other pallet always takes over. The pawl tip re-anchors where it is (eta continuous).
- pawl_loss: contact free. pawl_engage: slip with the pawl of the slider's direction (stick if
  the slider is at rest, in drive), tip anchored at the wheel angle (delta = 0).
- stick_exit_pos / _neg: slip with pawl +1 / -1.
- seat_impact: the seating velocity is recorded; rebound xd_v -> -e xd_v, or rest on the seat
  when slower than the rest speed. seat_liftoff: the valve leaves the seat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from .model import event_functions
from .parameters import Consts, ValveTrainParameters, consts
from .ratchet import pawl_state, pawl_torques
from .slider_crank import crank_kinematics
from .link import slider_spring_force
from .solver import STATUS_BUFFER_FULL, STATUS_EVENT, advance
from .state import (
    CLUTCH_VALUE,
    CONTACT_FREE,
    CONTACT_SLIP,
    CONTACT_STICK,
    E_ENGAGE,
    E_IMPACT,
    E_LEVEL,
    E_LIFTOFF,
    E_LOSS,
    E_REVERSAL,
    E_STICK_NEG,
    E_STICK_POS,
    E_SWITCH,
    EVENT_NAMES,
    M_CLUTCH,
    M_LEVEL_DIR,
    M_CLUTCH_B,
    M_CONTACT,
    M_ETA0,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_THRA0,
    M_V,
    N_EVENT,
    N_STATE,
    SENSE_DRIVE,
    SENSE_ESCAPE,
    SENSE_LITERAL,
    TH_G1,
    THD_G1,
    X_M1,
    X_RA,
    X_V,
    XD_M1,
    XD_RA,
    XD_V,
    ClutchState,
    PawlMode,
    M_BRAKE,
    M_HOLD_TH1,
    initial_mode,
    rest_state,
)

DT_PAPER = 5e-7  # s, Section 4: "Delta t = 5 x 10^-7 s with a fourth-order Runge-Kutta algorithm"


@dataclass(frozen=True)
class EventRecord:
    """One located event: time, name, and what it carried (e.g. the seating velocity)."""

    t_s: float
    name: str
    value: float = 0.0


@dataclass
class Trajectory:
    """Samples at every RK4 step end; ``v_a_V`` and ``clutch`` hold during the step ending there."""

    t_s: np.ndarray
    x: np.ndarray
    v_a_V: np.ndarray
    clutch: np.ndarray
    events: list[EventRecord] = field(default_factory=list)

    def __getitem__(self, name: str) -> np.ndarray:
        from .state import STATE_NAMES

        return self.x[:, STATE_NAMES.index(name)]

    def events_named(self, name: str) -> list[EventRecord]:
        return [e for e in self.events if e.name == name]


class Controller(Protocol):
    """What drives the model: scheduled actions and reactions to drive events."""

    def next_time(self, sim: "Simulator") -> float: ...

    def on_time(self, sim: "Simulator") -> None: ...

    def on_event(self, sim: "Simulator", name: str) -> None: ...


class ZenoError(RuntimeError):
    """Too many events without time advancing: the hybrid model chattered."""


class InstabilityError(RuntimeError):
    """The state left the finite numbers: the step is beyond the explicit solver's stability bound."""


class Simulator:
    """A valve train at one point in time, advanced by the reference RK4 with located events."""

    def __init__(
        self,
        params: ValveTrainParameters,
        *,
        x0: np.ndarray | None = None,
        mode: np.ndarray | None = None,
        t0_s: float = 0.0,
        dt_s: float = DT_PAPER,
        t_tol_s: float = 1e-12,
        record: bool = True,
        max_events_per_ms: int = 20_000,
    ) -> None:
        self.params = params
        self.c: Consts = consts(params)
        self.x = rest_state() if x0 is None else np.array(x0, dtype=float)
        if mode is None:
            self.m = initial_mode()
            # pawl tips seated on the wheel where it is: no initial contact deflection
            self.m[M_ETA0] = self.x[TH_G1]
            self.m[M_THRA0] = crank_kinematics(self.c, self.x[X_RA])[0]
            self.m[M_SEATED] = 1.0 if self.x[X_V] <= 0.0 else 0.0  # a lifted valve starts off its seat
        else:
            self.m = np.array(mode, dtype=float)
        self.t = float(t0_s)
        self.dt = float(dt_s)
        self.t_tol = float(t_tol_s)
        self.record = record
        self.max_events_per_ms = max_events_per_ms
        self.events: list[EventRecord] = []

    # --- inputs ------------------------------------------------------------------------
    def set_voltage(self, v_a_V: float) -> None:
        self.m[M_V] = float(v_a_V)

    def set_clutch(self, state: ClutchState, *, pawls: PawlMode = "drive", brake: bool = False) -> None:
        """Change the clutch, the pawl flanks and the closing brake.

        The mesh deflection stays continuous (the clutch locks where it is). When the pawls
        change flanks they leave the wheel and re-engage by the engage rule; the elastic energy
        of the old contact, if any, is dissipated.
        """
        new = CLUTCH_VALUE[state]
        old = self.m[M_CLUTCH]
        beta = old * self.x[TH_G1] + self.m[M_CLUTCH_B]
        self.m[M_CLUTCH_B] = beta - new * self.x[TH_G1]
        self.m[M_CLUTCH] = new
        self.m[M_HOLD_TH1] = self.x[TH_G1]
        self.m[M_BRAKE] = 1.0 if brake else 0.0
        if self.m[M_SENSE] == SENSE_LITERAL:
            return
        sense = SENSE_ESCAPE if pawls == "escapement" else SENSE_DRIVE
        if sense != self.m[M_SENSE]:
            self.m[M_SENSE] = sense
            self.m[M_CONTACT] = CONTACT_FREE
            self._engage_if_due()

    def _engage_if_due(self) -> None:
        """A free pawl whose tip already outruns the wheel (drive) or is outrun (escapement) engages now."""
        if self.m[M_CONTACT] != CONTACT_FREE or self.m[M_SENSE] == SENSE_LITERAL:
            return
        _th, f_1, _f2, _S = crank_kinematics(self.c, self.x[X_RA])
        if self.m[M_SENSE] * (f_1 * abs(self.x[XD_RA]) - self.x[THD_G1]) > 0.0:
            self._handle_event(E_ENGAGE, None)

    def log(self, name: str, value: float = 0.0) -> None:
        self.events.append(EventRecord(self.t, name, float(value)))

    # --- queries -----------------------------------------------------------------------
    def pawl_deflection(self) -> float:
        th, f1, _f2, _S = crank_kinematics(self.c, self.x[X_RA])
        return float(pawl_torques(self.c, self.m, th, f1, self.x[XD_RA], self.x[TH_G1], self.x[THD_G1])[2])

    # --- loop --------------------------------------------------------------------------
    def run(
        self, t_end_s: float, controller: Controller | None = None, *, progress: Callable[[float], None] | None = None
    ) -> Trajectory:
        """Advance to t_end_s; return the samples of this call. ``progress(t_s)`` is called every ~2 ms of model time."""
        n_cap = int(min(max((t_end_s - self.t) / self.dt, 0) + 64, 2_000_000)) if self.record else 1
        chunks_t: list[np.ndarray] = []
        chunks_x: list[np.ndarray] = []
        chunks_v: list[np.ndarray] = []
        chunks_c: list[np.ndarray] = []
        buf_t = np.empty(n_cap)
        buf_x = np.empty((n_cap, N_STATE))
        n = 0
        seg_start = 0
        v_now, c_now = self.m[M_V], self.m[M_CLUTCH]
        events_here = 0
        t_window = self.t
        budget = self.max_events_per_ms

        def flush_segment(upto: int) -> None:
            nonlocal seg_start
            if self.record and upto > seg_start:
                chunks_v.append(np.full(upto - seg_start, v_now))
                chunks_c.append(np.full(upto - seg_start, c_now))
            seg_start = upto

        def flush_buffer() -> None:
            nonlocal n, seg_start
            flush_segment(n)
            if self.record and n:
                chunks_t.append(buf_t[:n].copy())
                chunks_x.append(buf_x[:n].copy())
            n = 0
            seg_start = 0

        while self.t < t_end_s:
            t_stop = t_end_s
            if controller is not None:
                t_stop = min(t_stop, max(controller.next_time(self), self.t))
            if progress is not None:
                progress(self.t)
                t_stop = min(t_stop, self.t + 2e-3)
            if t_stop <= self.t:
                controller.on_time(self)  # type: ignore[union-attr]
            else:
                if not self.record:
                    n = 0
                n, t_new, status, ev = advance(self.t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
                self.t = float(t_new)
                if not np.isfinite(self.x).all():
                    raise InstabilityError(
                        f"state is not finite at t = {self.t:.9f} s with dt = {self.dt:g} s: RK4 is unstable for "
                        "this parameter set (its fastest real eigenvalue times dt must stay above -2.78)"
                    )
                if status == STATUS_BUFFER_FULL:
                    flush_buffer()
                    continue
                if status == STATUS_EVENT:
                    self._handle_event(ev, controller)
                    events_here += 1
                    if self.t - t_window > 1e-3:
                        t_window, events_here = self.t, 0
                    elif events_here > budget:
                        raise ZenoError(f"more than {budget} events within 1 ms at t = {self.t:.9f} s (last: {EVENT_NAMES[ev]})")
                elif controller is not None and self.t >= controller.next_time(self) and self.t < t_end_s:
                    controller.on_time(self)
            if self.m[M_V] != v_now or self.m[M_CLUTCH] != c_now:
                flush_segment(n)
                v_now, c_now = self.m[M_V], self.m[M_CLUTCH]
            if not self.record:
                n = 0
                seg_start = 0
        flush_buffer()
        if not chunks_t:
            return Trajectory(np.empty(0), np.empty((0, N_STATE)), np.empty(0), np.empty(0), [])
        return Trajectory(
            np.concatenate(chunks_t), np.concatenate(chunks_x), np.concatenate(chunks_v), np.concatenate(chunks_c), self.events
        )

    # --- transitions ---------------------------------------------------------------------
    def _handle_event(self, ev: int, controller: Controller | None) -> None:
        name = EVENT_NAMES[ev]
        c, x, m = self.c, self.x, self.m
        if ev in (E_SWITCH, E_LEVEL):
            self.log(name, x[X_V])
            if controller is not None:
                controller.on_event(self, name)
            elif ev == E_SWITCH:
                m[M_V] = -m[M_V]  # the bare square wave of Section 4
            else:
                m[M_LEVEL_DIR] = 0.0
            return
        if ev == E_IMPACT:
            v_seat = float(x[XD_V])
            self.log(name, v_seat)
            x[X_V] = 0.0
            if abs(v_seat) > c.seat_v_rest:
                x[XD_V] = -c.seat_e * v_seat
            else:
                x[XD_V] = 0.0
                m[M_SEATED] = 1.0
            if controller is not None:
                controller.on_event(self, name)
            return
        if ev == E_LIFTOFF:
            m[M_SEATED] = 0.0
            self.log(name)
            return
        theta_ra, f_1, _f_2, _S = crank_kinematics(c, x[X_RA])
        if ev == E_REVERSAL:
            eta, _ = pawl_state(c, m, theta_ra, f_1, 0.0)
            m[M_ETA0], m[M_THRA0] = eta, theta_ra
            s, p = m[M_SENSE], m[M_PAWL]
            F_k = slider_spring_force(c, x[X_M1], x[XD_M1], x[X_RA], 0.0)
            tau = c.K_g1 * s * (eta - x[TH_G1]) - c.C_g1 * s * x[THD_G1]
            if tau <= 0.0:
                m[M_CONTACT] = CONTACT_FREE  # nothing to hold: the pawls leave the wheel
            elif s == SENSE_ESCAPE or -p * F_k > f_1 * tau:
                m[M_PAWL] = -p
                m[M_CONTACT] = CONTACT_SLIP
            else:
                m[M_CONTACT] = CONTACT_STICK
                x[XD_RA] = 0.0
        elif ev == E_LOSS:
            m[M_CONTACT] = CONTACT_FREE
            self.log(name)
            self._engage_if_due()
            return
        elif ev in (E_STICK_POS, E_STICK_NEG):
            eta, _ = pawl_state(c, m, theta_ra, f_1, 0.0)
            m[M_ETA0], m[M_THRA0] = eta, theta_ra
            m[M_PAWL] = 1.0 if ev == E_STICK_POS else -1.0
            m[M_CONTACT] = CONTACT_SLIP
        elif ev == E_ENGAGE:
            m[M_ETA0], m[M_THRA0] = x[TH_G1], theta_ra
            xd = x[XD_RA]
            if xd == 0.0 and m[M_SENSE] == SENSE_DRIVE:
                m[M_CONTACT] = CONTACT_STICK
            else:
                if xd == 0.0:
                    F_k = slider_spring_force(c, x[X_M1], x[XD_M1], x[X_RA], 0.0)
                    xd = F_k if F_k != 0.0 else 1.0
                m[M_PAWL] = math.copysign(1.0, xd)
                m[M_CONTACT] = CONTACT_SLIP
        self.log(name)




__all__ = ["Simulator", "Trajectory", "EventRecord", "Controller", "DT_PAPER", "ZenoError", "InstabilityError", "N_EVENT", "event_functions", "initial_mode"]
