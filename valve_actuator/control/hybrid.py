"""Event handling of the hybrid model and the simulation loop around the RK4 kernel.

:class:`Simulator` owns the state (Eq. 18), the mode vector and time. ``run`` alternates
between :func:`valve_actuator.solvers.rk4.advance` (smooth stretches) and the transition rules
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

import threading
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..model import transitions
from ..model.rhs import event_functions
from ..model.parameters import Consts, ValveTrainParameters, consts
from ..model.ratchet import pawl_torques
from ..model.slider_crank import crank_kinematics
from ..solvers.rk4 import advance
from ..solvers.status import Status
from ..model.state import (
    CLUTCH_VALUE,
    E_IMPACT,
    E_LEVEL,
    E_SWITCH,
    EVENT_NAMES,
    M_CLUTCH,
    M_BRAKE,
    M_LEVEL_DIR,
    M_ETA0,
    M_SEATED,
    M_THRA0,
    M_V,
    N_EVENT,
    N_STATE,
    SENSE_DRIVE,
    SENSE_ESCAPE,
    TH_G1,
    THD_G1,
    X_RA,
    X_V,
    XD_RA,
    ClutchState,
    PawlMode,
    SolverName,
    initial_mode,
    rest_state,
)

_C_RECORDS: dict = {}  # Consts -> its one-row structured array (Simulator._c_record)
_BUFFERS = threading.local()  # the compiled loop's buffers a new simulator of this thread starts with
KEEP_ROWS = 1 << 14  # a simulator keeps its compiled loop's sample buffers between runs up to this many rows
DT_PAPER = 5e-7  # s, Section 4: "Delta t = 5 x 10^-7 s with a fourth-order Runge-Kutta algorithm"


@dataclass(frozen=True)
class EventRecord:
    """One located event: time, name, and what it carried (e.g. the seating velocity)."""

    t_s: float
    name: str
    value: float = 0.0


@dataclass
class Trajectory:
    """Samples at every RK4 step end; ``v_a_V``, ``clutch`` and ``brake`` hold during the step ending there.

    ``brake``: the closing brake's level, a fraction of its full coil current (C_brake at 1).
    """

    t_s: np.ndarray
    x: np.ndarray
    v_a_V: np.ndarray
    clutch: np.ndarray
    events: list[EventRecord] = field(default_factory=list)
    brake: np.ndarray | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        from ..model.state import STATE_NAMES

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
        solver: SolverName = "rk4",
        keep_events: bool = True,
    ) -> None:
        self.params = params
        self.c: Consts = consts(params)
        # the compiled loop's table of linear parts; None: the one the process shares
        # (fast.CompiledCache.shared). See ActuatorCore for why a simulator may bring its own.
        self.compiled_cache = None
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
        # False: the compiled loop's located events are not kept as EventRecords (the Python loop keeps
        # them always: its controller reads the last one). A simulator that lives as long as a run, as
        # ActuatorCore's, would otherwise grow without bound (124,000 records per minute of a closed-loop
        # valve at 3000 rpm) and spend 5 % of its CPU building records nobody reads.
        self.keep_events = keep_events
        if solver not in ("rk4", "fast", "numpy", "python", "radau", "lsoda"):
            raise ValueError(
                f"unknown solver {solver!r}: expected 'rk4' (the paper's, the reference), 'fast', or a baseline: "
                "'numpy' (the paper's matrix form), 'python' (scalar right-hand side), 'radau' or 'lsoda' (scipy solve_ivp)"
            )
        self.solver = solver
        self._linear_parts = None
        self._buffers: tuple[np.ndarray, ...] | None = None  # the compiled loop's sample and event buffers
        self._c_rec: tuple[np.ndarray, Consts] | None = None  # (the constants' record, the Consts it was made from)
        self._ramp = True  # the fast solver's first steps after an event are short

    # --- inputs ------------------------------------------------------------------------
    def set_voltage(self, v_a_V: float) -> None:
        self.m[M_V] = float(v_a_V)

    def set_clutch(self, state: ClutchState, *, pawls: PawlMode = "drive", brake: bool = False) -> None:
        """Change the clutch, the pawl flanks and the closing brake (rules in :mod:`valve_actuator.model.transitions`)."""
        sense = SENSE_ESCAPE if pawls == "escapement" else SENSE_DRIVE
        if transitions.set_clutch(self.x, self.m, self.c, CLUTCH_VALUE[state], sense, 1.0 if brake else 0.0):
            self.log("pawl_engage")

    def log(self, name: str, value: float = 0.0) -> None:
        self.events.append(EventRecord(self.t, name, float(value)))

    # --- queries -----------------------------------------------------------------------
    def pawl_deflection(self) -> float:
        th, f1, _f2, _S = crank_kinematics(self.c, self.x[X_RA])
        return float(pawl_torques(self.c, self.m, th, f1, self.x[XD_RA], self.x[TH_G1], self.x[THD_G1])[2])

    # --- loop --------------------------------------------------------------------------
    def run(
        self,
        t_end_s: float,
        controller: Controller | None = None,
        *,
        progress: Callable[[float], None] | None = None,
        stop_at_phase: str | None = None,
    ) -> Trajectory:
        """Advance to t_end_s; return the samples of this call. ``progress(t_s)`` is called every ~2 ms of model time.

        ``stop_at_phase`` (fast solver, compiled controller only): return early, at the instant the
        controller enters that phase (the actuator core starts its next event where the valve seats).
        """
        if self.solver == "fast" and getattr(controller, "compiled", False):
            return self._run_compiled(t_end_s, controller, progress, stop_at_phase)
        if stop_at_phase is not None:
            raise ValueError("stop_at_phase needs the fast solver and a compiled controller")
        max_dt = getattr(controller, "max_dt_s", None)
        # (the fast solver from this Python loop locates events and finishes stretches with RK4 at dt too)
        if max_dt is not None and self.solver in ("rk4", "fast", "numpy", "python") and self.dt > max_dt * (1.0 + 1e-12):
            raise ValueError(f"dt = {self.dt:g} s is beyond RK4's stability bound with this controller's brake (at most {max_dt:g} s)")
        n_cap = int(min(max((t_end_s - self.t) / self.dt, 0) + 64, 2_000_000)) if self.record else 1
        chunks_t: list[np.ndarray] = []
        chunks_x: list[np.ndarray] = []
        chunks_v: list[np.ndarray] = []
        chunks_c: list[np.ndarray] = []
        chunks_b: list[np.ndarray] = []
        buf_t = np.empty(n_cap)
        buf_x = np.empty((n_cap, N_STATE))
        n = 0
        seg_start = 0
        v_now, c_now, b_now = self.m[M_V], self.m[M_CLUTCH], self.m[M_BRAKE]
        events_here = 0
        t_window = self.t
        budget = self.max_events_per_ms

        def flush_segment(upto: int) -> None:
            nonlocal seg_start
            if self.record and upto > seg_start:
                chunks_v.append(np.full(upto - seg_start, v_now))
                chunks_c.append(np.full(upto - seg_start, c_now))
                chunks_b.append(np.full(upto - seg_start, b_now))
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
                n, t_new, status, ev = self._advance(t_stop, buf_t, buf_x, n)
                self.t = float(t_new)
                if not np.isfinite(self.x).all():
                    raise InstabilityError(
                        f"state is not finite at t = {self.t:.9f} s with dt = {self.dt:g} s: RK4 is unstable for "
                        "this parameter set (its fastest real eigenvalue times dt must stay above -2.78)"
                    )
                if status == Status.BUFFER_FULL:
                    flush_buffer()
                    continue
                if status == Status.EVENT:
                    self._handle_event(ev, controller)
                    events_here += 1
                    if self.t - t_window > 1e-3:
                        t_window, events_here = self.t, 0
                    elif events_here > budget:
                        raise ZenoError(f"more than {budget} events within 1 ms at t = {self.t:.9f} s (last: {EVENT_NAMES[ev]})")
                elif controller is not None and self.t >= controller.next_time(self) and self.t < t_end_s:
                    controller.on_time(self)
            if self.m[M_V] != v_now or self.m[M_CLUTCH] != c_now or self.m[M_BRAKE] != b_now:
                flush_segment(n)
                v_now, c_now, b_now = self.m[M_V], self.m[M_CLUTCH], self.m[M_BRAKE]
            if not self.record:
                n = 0
                seg_start = 0
        flush_buffer()
        if not chunks_t:
            return Trajectory(np.empty(0), np.empty((0, N_STATE)), np.empty(0), np.empty(0), [], np.empty(0))
        return Trajectory(
            np.concatenate(chunks_t), np.concatenate(chunks_x), np.concatenate(chunks_v), np.concatenate(chunks_c), self.events,
            np.concatenate(chunks_b),
        )

    def _c_record(self) -> np.ndarray:
        """The constants as one record (a structured array of one row) for the compiled loop: numba passes a
        record to the kernels it calls as a pointer, the NamedTuple as its 45 floats, copied at every call."""
        rec = self._c_rec
        if rec is None or rec[1] is not self.c:
            # one per parameter set in a process, shared by its simulators: no kernel writes it (numba would let one,
            # read-only or not; tests/unit/valve_actuator/solvers/test_fast.py checks the record after runs)
            arr = _C_RECORDS.get(self.c)
            if arr is None:
                arr = np.array([tuple(self.c)], dtype=[(name, np.float64) for name in type(self.c)._fields])
                arr.flags.writeable = False
                _C_RECORDS[self.c] = arr
            self._c_rec = rec = (arr, self.c)
        return rec[0]

    def _run_compiled(self, t_end_s: float, controller, progress, stop_at_phase: str | None = None) -> Trajectory:
        """The fast solver with the valve-event controller inside one compiled loop (solvers/fast/event_loop.py)."""
        from ..solvers.fast import event_loop
        from ..solvers.fast.etd import H_ACTIVE_S, H_QUIET_S
        from ..solvers.fast.linear_parts import BIN_M

        cache = self.compiled_cache or event_loop.CompiledCache.shared(self.c, H_ACTIVE_S, H_QUIET_S, BIN_M)
        cap = int(min(max((t_end_s - self.t) / H_ACTIVE_S, 0) * 2 + 4096, 2_000_000)) if self.record else 4096
        # the buffers are the simulator's, kept between calls (the core runs many short stretches, and a
        # fresh ~1 MB per call cost page faults and frees): what is returned is always a copy
        # (up to KEEP_ROWS rows, 3 MB: a long run's buffer is not held on to). A new simulator takes its
        # thread's last ones: a sweep or a benchmark makes one per event, and a fresh 1.2 MB mapped, faulted
        # in page by page and unmapped again took up to 0.7 ms of a 1 ms cycle. Never the ones a run of this
        # thread is using (a progress callback that runs another simulator gets its own).
        bufs = self._buffers
        if bufs is None:
            bufs = getattr(_BUFFERS, "last", None)
        if bufs is None or bufs[0].shape[0] < cap or any(b is bufs for b in getattr(_BUFFERS, "busy", ())):
            bufs = (np.empty(cap), np.empty((cap, N_STATE)), np.empty((cap, 3)),
                    np.empty(4096), np.empty(4096, dtype=np.int64), np.empty(4096))
        if cap <= KEEP_ROWS:
            self._buffers = _BUFFERS.last = bufs
        busy = getattr(_BUFFERS, "busy", ())
        _BUFFERS.busy = (*busy, bufs)
        try:
            return self._run_compiled_in(bufs, cap, t_end_s, controller, progress, stop_at_phase, cache)
        finally:
            _BUFFERS.busy = busy

    def _run_compiled_in(self, bufs, cap, t_end_s, controller, progress, stop_at_phase, cache) -> Trajectory:
        from ..solvers.fast import event_loop
        from ..solvers.fast.etd import H_ACTIVE_S, H_QUIET_S
        from ..solvers.fast.linear_parts import BIN_M

        # the loop sees exactly cap rows (where it stops for a full buffer is part of its result)
        buf_t, buf_x, buf_u, (ev_t, ev_k, ev_v) = bufs[0][:cap], bufs[1][:cap], bufs[2][:cap], bufs[3:]
        # the event locator's RK4 sub-steps inside the stability bound of the brake the controller may use
        dt_ref = min(self.dt, getattr(controller, "max_dt_s", None) or self.dt)
        settings = event_loop.StepSettings(dt_ref, self.t_tol, H_ACTIVE_S, H_QUIET_S, BIN_M, self.max_events_per_ms)
        samples, log = event_loop.Samples(buf_t, buf_x, buf_u), event_loop.EventLog(ev_t, ev_k, ev_v)
        chunks: list[tuple[np.ndarray, ...]] = []
        n = 0
        first_event = len(self.events)
        while self.t < t_end_s:
            t_stop = min(t_end_s, self.t + 2e-3) if progress is not None else t_end_s
            if progress is not None:
                progress(self.t)
            n, ne, t_new, status = event_loop.run_valve_compiled(
                self.t, self.x, t_stop, self.m, self._c_record(), controller.ctrl, settings, cache.table(), samples, n, log, 0
            )
            self.t = float(t_new)
            if ne and self.keep_events:
                self.events += map(EventRecord, ev_t[:ne].tolist(), [EVENT_NAMES[k] for k in ev_k[:ne].tolist()], ev_v[:ne].tolist())
            controller.note_phase(self.t)
            if status == Status.NEED_KEY:
                cache.add(self.t, self.m, self.x[X_RA], H_ACTIVE_S, H_QUIET_S, BIN_M)
            elif status == Status.INSTABLE:
                raise InstabilityError(f"state is not finite at t = {self.t:.9f} s (fast solver)")
            elif status == Status.ZENO:
                raise ZenoError(f"more than {self.max_events_per_ms} events within 1 ms at t = {self.t:.9f} s")
            if status == Status.BUFFER_FULL or (not self.record and n > cap // 2):
                if self.record:
                    chunks.append((buf_t[:n].copy(), buf_x[:n].copy(), buf_u[:n].copy()))
                n = 0
            if status == Status.PHASE and controller.phase == stop_at_phase:
                break
        if not self.record or not (chunks or n):
            return Trajectory(np.empty(0), np.empty((0, N_STATE)), np.empty(0), np.empty(0), self.events[first_event:], np.empty(0))
        if not chunks:  # the usual case: one stretch in the buffer, copied once
            t_s, x, u = buf_t[:n].copy(), buf_x[:n].copy(), buf_u[:n]
        else:
            if n:
                chunks.append((buf_t[:n], buf_x[:n], buf_u[:n]))
            t_s, x, u = (np.concatenate([ch[i] for ch in chunks]) for i in range(3))
        return Trajectory(t_s, x, u[:, 0].copy(), u[:, 1].copy(), self.events, u[:, 2].copy())

    def _advance(self, t_stop: float, buf_t: np.ndarray, buf_x: np.ndarray, n: int):
        """One smooth stretch up to t_stop or the next event, with the chosen solver."""
        if self.solver == "rk4":
            return advance(self.t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
        if self.solver == "numpy":  # the plain-numpy baseline of the same RK4 (for the benchmark)
            from ..solvers.numpy_rk4 import advance_numpy

            return advance_numpy(self.t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
        if self.solver == "python":  # the same RK4 in plain Python, scalar right-hand side (benchmark baseline)
            from ..solvers.python_rk4 import advance_python

            return advance_python(self.t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
        if self.solver in ("radau", "lsoda"):  # scipy solve_ivp, events located by solve_ivp (benchmark baselines)
            from ..solvers.scipy_ivp import METHODS, advance_ivp

            return advance_ivp(METHODS[self.solver], self.t, self.x, t_stop, self.m, self.c, buf_t, buf_x, n)
        from ..solvers.fast.etd import H_ACTIVE_S, H_QUIET_S, advance_etd
        from ..solvers.fast.linear_parts import LinearParts, is_affine, is_autonomous_affine

        if self._linear_parts is None:
            self._linear_parts = LinearParts.shared(self.c)
        t = self.t
        while True:
            affine = is_affine(self.m)
            h = H_QUIET_S if affine else H_ACTIVE_S
            if t + h > t_stop:  # less than one step left: the reference RK4 finishes it
                return advance(t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
            A, Phi, G1, G2h, lo, hi = self._linear_parts.get(t, self.m, self.x[X_RA], h)
            n, t, status, ev = advance_etd(
                t, self.x, t_stop, h, self.m, self.c, A, Phi, G1, G2h, lo, hi, buf_t, buf_x, n, self.t_tol, self.dt, is_autonomous_affine(self.m),
                np.empty((10, N_STATE)), np.empty((4, N_EVENT)), self._ramp,
            )
            self._ramp = status == Status.EVENT
            if status == Status.FINISH:
                return advance(t, self.x, t_stop, self.dt, self.m, self.c, buf_t, buf_x, n, self.t_tol)
            if status == Status.RELINEARIZE:
                continue
            return n, t, status, ev

    # --- transitions ---------------------------------------------------------------------
    def _handle_event(self, ev: int, controller: Controller | None) -> None:
        name = EVENT_NAMES[ev]
        x, m = self.x, self.m
        if ev in (E_SWITCH, E_LEVEL):
            self.log(name, x[X_V])
            if controller is not None:
                controller.on_event(self, name)
            elif ev == E_SWITCH:
                m[M_V] = -m[M_V]  # the bare square wave of Section 4
            else:
                m[M_LEVEL_DIR] = 0.0
            return
        value, engaged = transitions.apply_transition(ev, x, m, self.c, self.t)
        self.log(name, value)
        if engaged:
            self.log("pawl_engage")
        if ev == E_IMPACT and controller is not None:
            controller.on_event(self, name)


__all__ = ["Simulator", "Trajectory", "EventRecord", "Controller", "DT_PAPER", "ZenoError", "InstabilityError", "N_EVENT", "event_functions", "initial_mode"]
