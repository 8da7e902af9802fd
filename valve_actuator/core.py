"""The actuator core: one valve following commanded events, stepped by the co-simulation (no network).

``ActuatorCore.do_step(t_end_s)`` advances the valve train (fast solver, compiled valve-event
controller) to ``t_end_s`` and returns the samples on a uniform grid and the reports of the events
that finished. Commands arrive as :class:`camless.runtime.messages.ValveEventCommand` (absolute crank angles
at which the valve must pass 1 mm going up and going down); the crank comes from the engine's
forecasts in a :class:`camless.runtime.crank.CrankTimeline`.

Hitting a crank angle (docs/model.md, "Following commanded events"): the actuator needs a lead
(about 0.85 ms from the open command to 1 mm, 3-12 ms from the close command down to 1 mm) and
the lead varies from event to event with where the slider and pawls rest and how far the valve
has risen. The model is deterministic, so the core finds the command instant by trial: it saves
its state a little before the instant, runs the event on, reads where the lift crossed 1 mm, and
if that misses the commanded instant it restores the saved state and tries again with the command
moved by the miss (secant steps for the close, whose lead depends on the command time). The trial
that hits is kept, so it costs one extra run of the short stretch, not a separate simulation. The
core therefore computes a little ahead of the step it was asked for and reports samples step by
step. Results depend only on the commands and forecasts it received: two runs are identical.

``timing="learned"`` (docs/model.md section 16, not yet the default) runs the plant once per
event instead: the command instants come from lead tables per operating point (feed-forward
from the capability model, corrected from the valve's measured 1 mm crossings), the open lead
corrected for where the slider rests, and the brake trimmed once during the descent.

``control="closed_loop"`` (with ``timing="learned"``; docs/model.md sections 22 and 23) runs each event
under the sampled controller of ``control/closed_loop.py``: the close is its descent-speed law on the
eddy-current brake (no trim), the landing speed scheduled on the engine speed the crank forecast gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from camless.runtime.crank import CrankTimeline, ForecastError
from camless.runtime.messages import EventReport, ValveEventCommand

from . import capability, close_seed
from .control import rules as control
from .capability import MAX_LIFT_M, MIN_LIFT_M, REACH_OFFSET_S
from .control.closed_loop import ClosedLoop
from .control.drive import DEFAULT_VOLTAGE_V, TIMING_LIFT_M, ValveCommand, ValveEventController
from .control.hybrid import Simulator, Trajectory
from .model.parameters import ValveTrainParameters, load_parameters
from .model import energy
from .model.state import M_GAS_DT, M_GAS_F, M_GAS_N, M_GAS_T0, MAX_GAS_KNOTS, THD_G2, X_A, X_RA, X_V, XD_V
from .model.valve_train import gas_force
from .solvers.fast.etd import H_ACTIVE_S, H_QUIET_S
from .solvers.fast.linear_parts import BIN_M

_COMPILED_TABLE = (H_ACTIVE_S, H_QUIET_S, BIN_M)
_CLOSED_LOOP_TABLES: dict = {}  # parameter constants -> the one table of the process's closed-loop valves


def _compiled_table(c, closed_loop: bool):
    """The linear parts' table of a new core: its own copy of the process's (open loop), or the one table the
    process's closed-loop cores share, itself a copy made once (its entries never reach the open loop's)."""
    from .solvers.fast.event_loop import CompiledCache

    if not closed_loop:
        return CompiledCache.shared(c, *_COMPILED_TABLE).copy()
    table = _CLOSED_LOOP_TABLES.get(c)
    if table is None:
        table = _CLOSED_LOOP_TABLES[c] = CompiledCache.shared(c, *_COMPILED_TABLE).copy()
    return table
HOLD_BACK_S = 0.1  # the forecasts kept behind the valve's own time (its reports look back at the event start)
TIMING_TOLERANCE_DEG = 1.0  # the requirement: the 1 mm crossing within 1 crank degree of the commanded angle
LIFT_SHORT_FRACTION = 0.95  # a peak below 95 % of the commanded lift is reported as short
OPEN_MARGIN_S = 0.3e-3  # checkpoint this long before the planned open command
CLOSE_MARGIN_S = 2.0e-3  # and this long before the planned close command (its lead varies by ~0.5 ms)
TRIAL_TOL_DEG = 0.2  # accept a trial whose 1 mm crossing misses by less: a 5x margin to the 1 deg aim
MAX_TRIALS = 5
MAX_CLOSE_TRIALS = 8
# the closed loop's crossing(t_command) is continuous (its pawls are released for the descent, docs/model.md 22.6) but
# steep and not monotone after a short hold (slopes down to about -15): its bracket may need a few more halvings
CL_MAX_CLOSE_TRIALS = 12
CL_STEP_JUMP = 40.0  # ... and a slope of 20 across a narrow bracket is still a slope (the open loop's steps are steeper)
CLOSE_RETRY_FACTOR = 2.5  # a close that misses by more than this many times the trial tolerance (0.5 deg) ...
CLOSE_RETRY_VOLTAGE_FRACTION = 0.85  # ... is searched once more with the close drive at this fraction of the voltage
# ... and that search's close is taken only where it misses by at most this fraction of the first's: the lower drive
# closes the valve another way (where the close command comes while the valve still rises, it cuts the peak: 6.04 ->
# 5.67 mm in a 3000 rpm eivc event, 6 % less air trapped) for what may be a gain of a tenth of a degree (-0.58 -> -0.49)
CLOSE_RETRY_GAIN = 0.5
REACH_ROW_FLOOR = 0.5  # a row's learned reach rate, at least this fraction of capability.REACH_S_PER_M (_learned_reach_s_per_m)
STEP_WIDTH_S = 20e-6  # a bracket this narrow across which the error jumps by more than ...
STEP_JUMP = 10.0  # ... this many times its width is a step of crossing(t_command), not a slope: stop
CHUNK_S = 0.5e-3  # trials run on in chunks of this length until the crossing is seen
FIRST_LEG_PAST_S = 0.1e-3  # a trial's first leg ends this far past its target
LIFT_BIN_M = 0.25e-3  # the lead tables' operating points: lift bins of this width ...
RPM_BIN = 250.0  # ... by engine speed bins of this width
Timing = Literal["trials", "learned"]
TIMINGS = ("trials", "learned")
Control = Literal["open_loop", "closed_loop"]
CONTROLS = capability.CONTROLS
OPEN_LEAD_S_PER_M_SLIDER = 0.29  # s per m of slider rest position: d(open lead)/d(x_ra), fitted (docs/model.md)
TRIM_FRACTION = 0.5  # the close trim acts where the lift falls through this fraction of the held lift ...
TRIM_MIN_M = 1.3e-3  # ... but not below this: the trim needs some descent left to act on
LEARN_GAIN = 0.5  # iterative learning: each event moves its operating point's lead half way to what it measured
# ... the closed loop's close lead by secant (Newton) steps on the root of f(lead) = measured(lead) - lead (the
# close's miss), safeguarded by a bracket. The miss varies little from event to event at a point (a few us) but
# steeply with the lead, since the lead sets how long the valve held and where the hold's ringing is at the close:
# measured(lead) swings by about +-0.9 ms over each 1.5 ms of hold (4 mm, from rest), so its slope runs from about
# -4 to +2 and f is not monotone (docs/model.md section 23). Each step uses the slope of the point's last two
# events (kept while the steps are too small to give one), bounded to CL_SLOPE_BOUNDS; once two events missed on
# opposite sides, a step that would leave the leads between them is replaced by regula falsi inside them (a root
# lies between, continuous or not monotone), whose far side is forgotten after CL_BRACKET_STALE events on one side
CL_SLOPE_BOUNDS = (-2.0, 0.5)  # the steps are then 1/3-2 times the miss (a steeper fall over-steps: the bracket catches it)
# ... unless the slope of measured(lead) is clearly above 1 (the miss grows with the lead, as on the near side of a
# root of the curve that only touches zero): then the root lies the other way, and the bound of 0.5 would step away
# from it every event (shipped maps, exhaust, load 0.7, 5000 rpm: the lead walked 3211 -> 2258 us, misses to 13.5 deg,
# before it found the other root). Such a slope is kept within these bounds (1 +- 0.5 would be a step of twice the
# miss or more). Above 1.2 against 1.3: 48 of 48 grid points against 47 (docs/model.md 23)
CL_RISING_MISS_SLOPE = 1.2
CL_RISING_SLOPE_BOUNDS = (1.5, 3.0)
# two leads closer than this give no slope (the last is kept): at one lead the miss scatters by a few us from event
# to event, a slope error of 0.3 and more over a smaller step (it took an overshoot for a turn of the curve, 4000 rpm)
CL_SLOPE_MIN_DU_S = 15e-6
# a point whose search has had this many events has found the branch its valve is on: a new point near it seeds on the
# same branch even if it is a steep root (close_seed.seed's steep_too); after fewer, steep roots are passed over (a
# ramp's points have one event each). 3 and 6: the same figures (docs/model.md 23)
CL_SEED_ESTABLISHED_EVENTS = 3
# The hold table's error that a point with one or two events learned holds near the hold it was learned at only: the
# table is from rest, an engine's event rings with another phase, and the error moves with the hold as the ringing
# does (period ~1.75 ms, the lead's slope against the hold up to 3.8). So a seed at another hold takes such an error
# times exp(-(dD/this)^2), dD the change of the hold (latch to the target crossing), this a quarter of the ringing's
# period: on a speed ramp the hold moves 1-2 ms an event and the error carried from the last event was noise
# (closed-loop.toml, 9 mm at 1400-1600 rpm: -69, +31, -90 us in turn; 3 of 396 closes off, none with it). An
# established point's error is the branch its valve is on and is kept whole: shrunk too, a strategy change at 6000 rpm
# took 89 events to relearn instead of 1 (docs/model.md 23)
CL_SEED_ERROR_HOLD_S = 0.45e-3
# The close follows the latch (docs/model.md 23): at 5000-6000 rpm the latch comes about 20 us early on a few events
# and such an event's crossing moves by k times that at the same command (k fitted -6.8 and -4.7 on the closed-loop
# preset's intake and exhaust at 6000 rpm, +0.6 on the shipped maps' 3.5 mm intake there); a command later by d moves the crossing by
# (1 + f') d, f' the close's rise with the hold (the hold table's, -seed slope). So the command is moved by
# -k off / (1 + f'), k fitted per point from its latest events (the miss without the shift's own effect, against
# the latch's offset from the point's usual one), and only where that is a jitter about a usual latch:
LATCH_MEMORY = 9  # latches per point the usual one is the median of (robust to the few early ones; the latches may
#                   fall in two groups some 20 us apart, intake 5000 rpm load 0.4: the linear shift holds about the median)
LATCH_SHIFT_MAX_S = 40e-6  # a latch further off than this is no jitter the linear fit is of (late latches of 100-240 us,
#                            exhaust 5000 rpm, close as if on time); the shift is bounded to it too
LATCH_FIT_MIN = 8  # events in a point's fit before it shifts anything ...
# ... and their latches' spread (rms) at least this, or the slope is noise: the latch is an edge the encoder's counts
# time to well under a microsecond, and a point's crossing can move by 25-35 us per us of latch (intake, load 0.4,
# 5000-6000 rpm, latches within 1-2 us); 3 us, as first set, left those points unshifted (docs/model.md 23)
LATCH_FIT_MIN_SPREAD_S = 0.5e-6
LATCH_FIT_MEMORY = 24  # the fit's latest events (the slope may move with the point's search)
CL_BRACKET_STALE = 3  # events missing on one side before the other side's lead is dropped (the root moved)
# ... and all of it (bracket, slope) only at one speed: an event more than 0.5 % faster or slower than the point's
# last (the hold 35 us shorter or longer in a 7 ms event) starts the search again from the lead it was given (with
# the hold table's seed, below, from that seed). The default scenario's ramp, learned, with the mean seed: 278 of 396
# events on their angles, 258 with the search kept across speeds, 263 with the secant before
CL_SAME_SPEED_REL = 0.005
# ... or a window (commanded 1 mm up to 1 mm down) more than this longer or shorter: a strategy or a charge loop that
# moves the closing each cycle moves the hold, and with it the miss's curve
CL_SAME_WINDOW_S = 10e-6
RIPPLE_FROM_S = 2e-3  # the hold ripple (peak to peak) is read from this long after the latch to the close command,
# as the paper study reads it (docs/model.md section 14): the latch's own overshoot and its first swing are the peak's
# the gas force on the head (docs/model.md section 20): each event's table spans its window and these margins
GAS_BEFORE_S = 3e-3  # before the commanded opening: more than the open lead and the trial's checkpoint (1.2 ms)
GAS_AFTER_S = 5e-3  # after the commanded closing: the valve has landed (1 mm to the seat takes about 1 ms)
GAS_KNOT_S = 20e-6  # the table's finest spacing (the fast solver steps 25 us), coarser for long events
OPEN_WITHIN_S = 10e-3  # a trial that has not passed 1 mm this long after its open command has not opened


@dataclass(frozen=True)
class GasForceTrace:
    """The forecast gas force on this valve's head over one cycle window, against cylinder-local crank angle.

    ``force_N[i]`` is at ``start_local_deg + i * step_deg`` (the window 180-900 deg, unwrapped past 720);
    positive opens. ``window_cycle`` names the window it was computed from (the engine's previous one).
    """

    window_cycle: int
    start_local_deg: float
    step_deg: float
    force_N: np.ndarray


@dataclass
class StepOutput:
    """Samples on the uniform grid up to the step end, and the events that finished."""

    t_s: np.ndarray
    crank_angle_deg: np.ndarray
    lift_m: np.ndarray
    velocity_m_s: np.ndarray
    voltage_V: np.ndarray
    clutch: np.ndarray
    commanded_lift_m: np.ndarray
    reports: list[EventReport] = field(default_factory=list)


@dataclass
class _Active:
    cmd: ValveEventCommand
    stage: str = "wait_open"  # wait_open -> wait_close -> closing
    t_command_s: float = math.nan  # the open command
    t_close_command_s: float = math.nan
    t_up_s: float = math.nan
    t_down_s: float = math.nan
    target_up_s: float = math.nan
    target_down_s: float = math.nan
    x_ra0_m: float = 0.0  # slider position when the open was planned
    close_seed_s: float = math.nan  # the closed loop's close: the lead the hold table gave (valve_actuator.close_seed)
    latch_shift_s: float = 0.0  # the close command moved with this event's latch against its point's usual one
    latch_judged: bool = False  # the latch has been taken into the point's record (once per event)
    latch_off_s: float = math.nan  # this event's latch against its point's usual one (nan: not judged)
    hold_slope: float = math.nan  # the hold table's rise of the close with the hold (latch to close command) here
    late_open: bool = False
    late_close: bool = False
    peak_m: float = 0.0  # peak lift of samples already dropped from the raw buffer
    hold_lo_m: float = math.inf  # lowest and highest lift in the hold (RIPPLE_FROM_S after the latch to the close
    hold_hi_m: float = -math.inf  # command) of samples already dropped
    energy: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # (+work, -work, brake, charging) J of dropped samples
    energy_upto_s: float = -math.inf  # the energy of the steps ending up to here is in ``energy``
    lift_m: float = math.nan  # the lift aimed at: the commanded one, or less when the window is too short
    gas_window: int | None = None  # the window whose gas force the event ran with (None: no force)
    gas_at_open_N: float | None = None  # the gas force at the commanded opening
    gas_blocked: bool = False  # the valve could not be opened against it


class _Part(tuple):
    """One run's samples: (t, lift, velocity, voltage, clutch), with what the step energies need kept aside."""

    def __new__(cls, tr: Trajectory, prev):
        self = super().__new__(cls, (tr.t_s, tr.x[:, X_V].copy(), tr.x[:, XD_V].copy(), tr.v_a_V, tr.clutch))
        self.raw = (tr.x[:, X_A].copy(), tr.x[:, THD_G2].copy(), tr.brake if tr.brake is not None else np.zeros(tr.t_s.size), prev)
        self.steps = None  # (piezo work, brake, charging) per step, computed when first asked (trial runs never are)
        self.sums = None  # energy_split's four sums over all of the part's steps, once asked
        return self


class _Chunks:
    """Raw solver samples (valve lift, velocity, voltage, clutch), appended run by run, and their step energies."""

    def __init__(self, params) -> None:
        self.params = params
        self.parts: list[_Part] = []
        self.prev: tuple[float, float, float, float] | None = None  # (t, x_a, thd_g2, v_a) of the last sample

    def add(self, tr: Trajectory) -> None:
        if tr.t_s.size:
            part = _Part(tr, self.prev)
            self.parts.append(part)
            self.prev = (float(tr.t_s[-1]), float(part.raw[0][-1]), float(part.raw[1][-1]), float(tr.v_a_V[-1]))

    def _steps(self, p: _Part):
        if p.steps is None:
            x_a, thd, brake, prev = p.raw
            p.steps = energy.integrate(self.params, p[0], x_a, thd, p[3], brake, prev)
        return p.steps

    def energy_split(self, t0: float, t1: float, parts=None) -> tuple[float, float, float, float]:
        """(positive piezo work, negative piezo work, brake, charging) of the steps ending in (t0, t1], J."""
        pos = neg = brake = charge = 0.0
        for p in self.parts if parts is None else parts:
            if p[0][-1] <= t0 or p[0][0] > t1:
                continue
            if p[0][0] > t0 and p[0][-1] <= t1:  # all of the part: its sums, the same as with an all-true selection
                if p.sums is None:
                    work, brake_J, charging = self._steps(p)
                    p.sums = (float(work[work > 0.0].sum()), float(work[work < 0.0].sum()), float(brake_J.sum()), float(charging.sum()))
                dp, dn, db, dc = p.sums
                pos += dp
                neg += dn
                brake += db
                charge += dc
                continue
            sel = (p[0] > t0) & (p[0] <= t1)
            if sel.any():
                work, brake_J, charging = self._steps(p)
                w = work[sel]
                pos += float(w[w > 0.0].sum())
                neg += float(w[w < 0.0].sum())
                brake += float(brake_J[sel].sum())
                charge += float(charging[sel].sum())
        return pos, neg, brake, charge

    def since(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        ts = [p[0] for p in self.parts if p[0][-1] >= t_s]
        xs = [p[1] for p in self.parts if p[0][-1] >= t_s]
        if not ts:
            return np.empty(0), np.empty(0)
        t, x = np.concatenate(ts), np.concatenate(xs)
        keep = t >= t_s
        return t[keep], x[keep]


def _crossing(t: np.ndarray, y: np.ndarray, level: float, up: bool) -> float:
    """First crossing of ``level`` in the given direction, linearly interpolated (nan if none)."""
    if t.size < 2:
        return math.nan
    above = y >= level
    idx = np.flatnonzero(~above[:-1] & above[1:]) if up else np.flatnonzero(above[:-1] & ~above[1:])
    if not idx.size:
        return math.nan
    i = int(idx[0])
    return float(t[i] + (level - y[i]) * (t[i + 1] - t[i]) / (y[i + 1] - y[i]))


@dataclass
class _RootSearch:
    """One operating point's search for the close lead whose miss is 0 (``LeadTable(secant=True)``)."""

    last: tuple[float, float] | None = None  # (lead used, miss) of the point's last event
    slope: float = 0.0  # of measured(lead), from the last two events far enough apart
    bracket: dict[int, list[float] | None] = field(default_factory=lambda: {1: None, -1: None})  # side -> [lead, miss]
    side: int = 0  # the sign of the last miss (+1 late) ...
    streak: int = 0  # ... and how many events in a row missed on that side
    rpm: float = 0.0  # the speed these events ran at ...
    window_s: float = math.nan  # ... and their window, commanded 1 mm up to 1 mm down
    events: int = 0


class LeadTable:
    """Command leads per operating point (lift bin x speed bin): feed-forward plus iterative learning.

    A point never measured takes the capability model's figure, scaled by how far off that model
    was at the nearest point measured (the leads vary smoothly with lift and speed); each event
    then moves its point's lead by ``LEARN_GAIN`` of the difference to what it measured (the first
    measurement is taken whole), or with ``secant`` by a safeguarded secant step towards the lead whose miss
    is 0 (the closed loop's close, whose lead moves with the command's instant: ``_root_step``).
    """

    def __init__(self, seed, secant: bool = False) -> None:
        self.seed = seed  # seed(lift_m, rpm) -> lead, s
        self.secant = secant  # the closed loop's safeguarded secant (_root_step) instead of the gain
        self.leads: dict[tuple[int, int], float] = {}
        self._roots: dict[tuple[int, int], _RootSearch] = {}  # the secant's state per point

    @staticmethod
    def key(lift_m: float, rpm: float) -> tuple[int, int]:
        return (int(math.floor(lift_m / LIFT_BIN_M + 0.5)), int(math.floor(rpm / RPM_BIN + 0.5)))

    def _centre(self, k: tuple[int, int]) -> tuple[float, float]:
        return k[0] * LIFT_BIN_M, k[1] * RPM_BIN

    def get(self, lift_m: float, rpm: float) -> float:
        k = self.key(lift_m, rpm)
        if k in self.leads:
            return self.leads[k]
        if not self.leads:
            return self.seed(lift_m, rpm)
        near = min(self.leads, key=lambda j: (abs(j[0] - k[0]) + abs(j[1] - k[1]), j))
        lift0, rpm0 = self._centre(near)
        return self.seed(lift_m, rpm) * self.leads[near] / self.seed(lift0, rpm0)

    def has(self, lift_m: float, rpm: float) -> bool:
        return self.key(lift_m, rpm) in self.leads

    def searching_at(self, lift_m: float, rpm: float, window_s: float = math.nan) -> bool:
        """Whether the point's search has run at this speed and window (``_same``): its lead is for this event."""
        r = self._roots.get(self.key(lift_m, rpm))
        return r is not None and r.events > 0 and self._same(r, rpm, window_s)

    @staticmethod
    def _same(r: _RootSearch, rpm: float, window_s: float) -> bool:
        """The same curve of the miss: a speed within CL_SAME_SPEED_REL and a window (commanded 1 mm up to 1 mm down)
        within CL_SAME_WINDOW_S of the search's (a window not given, nan, is taken as the same)."""
        return abs(rpm - r.rpm) <= CL_SAME_SPEED_REL * rpm and not abs(window_s - r.window_s) > CL_SAME_WINDOW_S

    def prime(self, lift_m: float, rpm: float, slope: float, window_s: float = math.nan) -> None:
        """A search starts with an event commanded from a model that gives the slope of measured(lead) there."""
        lo, hi = CL_SLOPE_BOUNDS
        self._roots[self.key(lift_m, rpm)] = _RootSearch(rpm=rpm, window_s=window_s, slope=min(max(slope, lo), hi))

    def _root_step(self, k: tuple[int, int], used_s: float, miss_s: float, rpm: float, window_s: float = math.nan) -> float:
        """The next lead at point ``k`` after an event at ``rpm`` commanded with ``used_s`` crossed ``miss_s`` late."""
        r = self._roots.get(k)
        if r is None or not self._same(r, rpm, window_s):
            r = self._roots[k] = _RootSearch(rpm=rpm, window_s=window_s)  # another speed or window in the bin: another curve
        r.events += 1
        side = 1 if miss_s > 0.0 else -1
        if r.events > 1:  # the first event at a point came from another point's end state: a step, not a point of the curve
            r.streak = r.streak + 1 if side == r.side else 1
            r.side = side
            r.bracket[side] = [used_s, miss_s]
            if r.streak > CL_BRACKET_STALE:
                r.bracket[-side] = None
            if r.last is not None and abs(used_s - r.last[0]) > CL_SLOPE_MIN_DU_S:
                slope = 1.0 + (miss_s - r.last[1]) / (used_s - r.last[0])  # of measured(lead)
                if slope > CL_RISING_MISS_SLOPE:  # the miss grows with the lead: Newton's step turns round
                    r.slope = min(max(slope, CL_RISING_SLOPE_BOUNDS[0]), CL_RISING_SLOPE_BOUNDS[1])
                else:
                    r.slope = min(max(slope, CL_SLOPE_BOUNDS[0]), CL_SLOPE_BOUNDS[1])
            r.last = (used_s, miss_s)
        lead = used_s + miss_s / (1.0 - r.slope)  # Newton on f = measured - lead, f' = slope - 1
        late, early = r.bracket[1], r.bracket[-1]
        if late is not None and early is not None and not min(late[0], early[0]) < lead < max(late[0], early[0]):
            lead = late[0] - late[1] * (early[0] - late[0]) / (early[1] - late[1])  # regula falsi
            if r.streak >= 2:
                r.bracket[-side][1] *= 0.5  # Illinois: the side kept twice counts half, so the next step leaves it
        return lead

    def learn(self, lift_m: float, rpm: float, measured_s: float, used_s: float | None = None, window_s: float = math.nan) -> None:
        """``used_s``: the lead the event was commanded with (the secant steps need it)."""
        k = self.key(lift_m, rpm)
        old = self.leads.get(k)
        if self.secant and used_s is not None:
            self.leads[k] = self._root_step(k, used_s, measured_s - used_s, rpm, window_s)
            return
        self.leads[k] = measured_s if old is None else old + LEARN_GAIN * (measured_s - old)


class ActuatorCore:
    """One valve: state, pending commands, and the stepping that follows them."""

    def __init__(
        self,
        params: ValveTrainParameters | None = None,
        *,
        voltage_V: float = DEFAULT_VOLTAGE_V,
        sample_s: float = 5e-5,
        guard=None,
        timing: Timing = "trials",
        cylinder_phase_deg: float = 0.0,
        control: Control = "open_loop",
        closed_loop: ClosedLoop | None = None,
    ) -> None:
        if timing not in TIMINGS:
            raise ValueError(f"unknown timing {timing!r}: expected one of {', '.join(TIMINGS)}")
        if control not in CONTROLS:
            raise ValueError(f"unknown control {control!r}: expected one of {', '.join(CONTROLS)}")
        self.timing = timing
        self.control = control
        self.closed_loop = (closed_loop or ClosedLoop()) if control == "closed_loop" else None
        self.params = params or load_parameters()
        self.voltage_V = float(voltage_V)
        self.guard = guard  # guard(event, engine_speed_rpm) -> a reason to refuse it, or None
        self.sample_s = float(sample_s)
        self.cylinder_phase_deg = float(cylinder_phase_deg)  # crank angle of the cylinder's firing TDC: local angles
        self.gas_trace: GasForceTrace | None = None  # the latest gas force forecast (None: no coupling)
        # the core reads what it needs of the located events from its controller (seating velocity, phases):
        # the simulator keeps no event records, which would grow with the run
        self.sim = Simulator(self.params, solver="fast", record=True, keep_events=False)
        # The compiled loop stops where its table lacks a linear part and resumes once it is added;
        # every controller keeps its step ramp across those stops (ctrl[K_RAMP]), so results do not
        # depend on what the table held (docs/model.md 9b). The closed loop's valves share one table
        # per process (each brake level's entries added once, not once per valve); an open-loop valve
        # still takes its own copy of the process's table, which its results no longer need.
        self.sim.compiled_cache = _compiled_table(self.sim.c, control == "closed_loop")
        self.ctl = self._idle_controller()
        self.timeline = CrankTimeline()
        self.pending: dict[int, ValveEventCommand] = {}
        self._unguarded: set[int] = set()  # accepted before any forecast: the guard has not seen them yet
        self.late_refusals: list[str] = []  # what guard_deferred refused (the node reports each once)
        self.active: _Active | None = None
        self.open_lead_s = capability.OPEN_LEAD_S  # the latest measured rates, for the holdable lift
        self.close_lead_s_per_m = capability.CLOSE_LEAD_S_PER_M  # the open loop's, learned; the closed loop's is a table
        # the leads per operating point, seeded by the capability model, learned from the crossings
        self.open_leads = LeadTable(lambda lift_m, rpm: capability.OPEN_LEAD_S)
        self.close_leads = LeadTable(lambda lift_m, rpm: capability.CLOSE_LEAD_S_PER_M * lift_m)
        if self.closed_loop is not None:  # its close lead per lift, measured (capability.CL_CLOSE_LEAD_*)
            self.close_leads = LeadTable(lambda lift_m, rpm: float(capability.cl_close_lead_s(lift_m, "mean")), secant=True)
        # ... and where a search starts (a new point, or the speed or window moved in one), once the event has latched,
        # from the lead at the hold it will have (valve_actuator.close_seed), where the table describes these settings
        # (None: the mean above)
        self._seed_drive = close_seed.applies(self.closed_loop, self.voltage_V) if self.closed_loop is not None else None
        # a command off the opening schedule runs the plain closed loop (A54): its close is the plain loop's, whose
        # table describes it (a table of the scheduled settings, where there is one, describes its rows)
        self._seed_drive_plain = None
        if self.closed_loop is not None and self.closed_loop.opening_schedule:
            self._seed_drive_plain = close_seed.applies(replace(self.closed_loop, opening_schedule=()), self.voltage_V)
        # ... then each point learns the table's error (its lead less the table's), which carries over to the next
        # event's hold on a speed ramp, where the table's lead moves with the hold
        self._latches: dict[tuple[int, int], list[float]] = {}  # per point: the latest latches after the open command
        self._latch_fits: dict[tuple[int, int], list[tuple[float, float]]] = {}  # per point: (latch off, miss without the shift)
        # (error, the root it is against, established, the hold it was learned at)
        self._seed_errors: dict[tuple[int, int], tuple[float, float, bool, float]] = {}
        self.trim_leads = LeadTable(lambda lift_m, rpm: capability.CLOSE_LEAD_S_PER_M * (self._trim_level(lift_m) - TIMING_LIFT_M))
        self.chunks = _Chunks(self.params)
        self._next_k = 0  # next grid index to emit
        self._windows: list[tuple[float, float, float]] = []  # (t_up, t_down, lift) targets, for the commanded trace
        self._reports: list[EventReport] = []
        self.trials = 0  # plant runs over an event's stretch: one per event when learned, more with trials
        self._close_slope = 1.0  # trials: d(crossing)/d(close command), 1 from a settled hold
        self._close_memory: tuple[float, float] | None = None  # trials: (window, command offset after t_up) of the last close
        self._close_last_miss_s = 0.0  # trials: how far the last close missed (nonzero at a step of the function)
        self.reach_s_per_m = capability.REACH_S_PER_M  # open command to the hold latch: REACH_OFFSET_S + this * lift

    # --- commands ------------------------------------------------------------------------
    def add_events(self, events: list[ValveEventCommand]) -> tuple[list[int], list[str]]:
        """Queue commanded events. Returns (accepted cycles, one reason per refused event).

        Refused, whatever the sender validated: a lift outside [MIN_LIFT_M, MAX_LIFT_M]; an event of
        the cycle being executed; an event whose opening angle the crank has already passed; an
        event the ``guard`` objects to (the process installs a valve-to-piston clearance check).
        """
        accepted, rejected = [], []
        now_deg = self.timeline.angle_at(self.sim.t) if not self.timeline.empty else 0.0
        for ev in events:
            if not MIN_LIFT_M <= ev.lift_m <= MAX_LIFT_M:
                rejected.append(
                    f"cycle {ev.cycle}: lift {ev.lift_m * 1e3:.3f} mm is outside what the actuator can make "
                    f"({MIN_LIFT_M * 1e3:g} to {MAX_LIFT_M * 1e3:g} mm)"
                )
            elif self.active is not None and self.active.cmd.cycle == ev.cycle:
                rejected.append(f"cycle {ev.cycle}: that event is already being executed")
            elif ev.open_crank_deg <= now_deg:
                rejected.append(
                    f"cycle {ev.cycle}: opening at {ev.open_crank_deg:.3f} deg is already past (crank at {now_deg:.3f} deg)"
                )
            elif self.guard is not None and not self.timeline.empty and (why := self.guard(ev, self._rpm_for(ev))):
                rejected.append(f"cycle {ev.cycle}: {why}")
            else:
                self.pending[ev.cycle] = ev
                accepted.append(ev.cycle)
                if self.guard is not None and self.timeline.empty:
                    # no crank forecast yet, so no speed to check it at (the envelope depends on it: at 3000 rpm a
                    # closed-loop exhaust event passes that fails at 1000): checked when the first forecast comes
                    self._unguarded.add(ev.cycle)
        return accepted, rejected

    @property
    def has_close_seed(self) -> bool:
        """Whether the learned close has a table of close leads for this core's drive and settings to seed from (with
        an opening schedule: for its rows and for the plain closed loop that runs a lift off the schedule)."""
        if self.closed_loop is not None and self.closed_loop.opening_schedule:
            rows_here = close_seed.has_rows(self.closed_loop, self.voltage_V)
            return (self._seed_drive is not None or not rows_here) and self._seed_drive_plain is not None
        return self._seed_drive is not None

    def _on_row(self, lift_m: float) -> bool:
        """Whether a command of this lift runs a row of the closed loop's opening schedule (else the plain closed loop)."""
        schedule = self.closed_loop.opening_schedule if self.closed_loop is not None else ()
        return any(r.matches(lift_m, self.voltage_V) for r in schedule)

    def _seed_drive_for(self, lift_m: float):
        """The close-lead table that describes an event of this lift (None: seed from the mean)."""
        if self._seed_drive_plain is not None and not self._on_row(lift_m):
            return self._seed_drive_plain
        return self._seed_drive

    def _learned_reach_s_per_m(self, a: _Active, t_hold: float) -> float:
        """The reach (open command to the latch) this event shows, as the rate per metre the holdable lift takes. A
        row's without the time the row adds, which is no rate per metre (_lift_to_hold adds it back); that time is
        measured from rest, and after some start states a row latches sooner than it says (the 2.5 mm row's is 2.25
        ms): its rate is then kept at least REACH_ROW_FLOOR of the capability model's, not taken as a free reach."""
        extra = self._row_extra_s(a.lift_m)
        rate = max(t_hold - a.t_command_s - REACH_OFFSET_S - extra, 0.0) / a.lift_m
        return max(rate, REACH_ROW_FLOOR * capability.REACH_S_PER_M) if extra > 0.0 else rate

    def _row_extra_s(self, lift_m: float) -> float:
        """The time a row of the opening schedule adds to the plain closed loop's event (capability.SCHEDULE_EXTRA_S,
        measured on the shipped schedule); 0 for a lift off the schedule."""
        if not self._on_row(lift_m):
            return 0.0
        return next((e for (v, r), e in capability.SCHEDULE_EXTRA_S.items()
                     if abs(v - self.voltage_V) <= 0.5 and abs(r - lift_m) <= 1e-6), 0.0)

    def guard_deferred(self) -> list[str]:
        """The guard on the events accepted before any crank forecast (``add_events``), once there is one: those it
        objects to leave the queue; one reason per refused event. The node calls it after each forecast it adds
        (nothing to do once the first has come); ``_start_next`` calls it too, so none starts unchecked."""
        if not self._unguarded or self.timeline.empty:
            return []
        out = []
        for cycle in sorted(self._unguarded):
            ev = self.pending.get(cycle)
            if ev is not None and (why := self.guard(ev, self._rpm_for(ev))):
                del self.pending[cycle]
                out.append(f"cycle {cycle}: {why} (checked at the first crank forecast; accepted before it)")
        self._unguarded.clear()
        self.late_refusals += out
        return out

    def _rpm_for(self, ev: ValveEventCommand) -> float:
        """The speed the guard judges an event at: the forecast's at its opening (callers have a forecast)."""
        try:
            return self.timeline.rpm_at(self.timeline.time_at(ev.open_crank_deg))
        except ForecastError:
            return self.timeline.rpm_at(self.timeline.latest_t_s)

    def set_gas_force(self, trace: GasForceTrace | None) -> None:
        """The engine's latest forecast of the gas force on this valve's head; each event takes the one
        in force when its opening is planned (docs/model.md section 20)."""
        if trace is not None:
            f = np.asarray(trace.force_N, dtype=float)
            if f.ndim != 1 or f.size < 2 or not np.isfinite(f).all() or not trace.step_deg > 0.0:
                raise ValueError("a gas force trace needs at least two finite values and a positive step")
        self.gas_trace = trace

    def _load_gas_table(self, a: _Active) -> None:
        """Put the gas force over this event (its window and margins) into the plant's table, on a
        uniform time grid from the crank forecast; no forecast yet: no force."""
        m = self.sim.m
        m[M_GAS_N] = 0.0
        tr = self.gas_trace
        if tr is None:
            return
        t_from = max(self.timeline.time_at(a.cmd.open_crank_deg) - GAS_BEFORE_S, self.timeline.oldest_t_s)
        t_to = self.timeline.time_at(a.cmd.close_crank_deg) + GAS_AFTER_S
        n = int(min(MAX_GAS_KNOTS, math.ceil((t_to - t_from) / GAS_KNOT_S) + 1))
        dt = (t_to - t_from) / (n - 1)
        t = t_from + dt * np.arange(n)
        local = np.mod(self.timeline.angles_at(t) - self.cylinder_phase_deg, 720.0)
        w = np.where(local < tr.start_local_deg, local + 720.0, local)  # into the window, as the trace runs
        angles = tr.start_local_deg + tr.step_deg * np.arange(tr.force_N.size)
        f = np.interp(w, angles, tr.force_N)
        a.gas_window = tr.window_cycle
        if not f.any():
            a.gas_at_open_N = 0.0
            return  # no force is no table: the solver takes the uncoupled model's steps, bit for bit
        m[M_GAS_F : M_GAS_F + n] = f
        m[M_GAS_T0], m[M_GAS_DT], m[M_GAS_N] = t_from, dt, float(n)
        a.gas_at_open_N = float(gas_force(m, self.timeline.time_at(a.cmd.open_crank_deg)))

    def unfinished(self) -> list[int]:
        """Cycles accepted but not (yet) reported: the event in progress and those still waiting."""
        return sorted({*self.pending, *([self.active.cmd.cycle] if self.active is not None else [])})

    def cancel_pending(self) -> list[int]:
        """Drop every event not yet started (the one in progress closes as planned); returns their cycles."""
        dropped = sorted(self.pending)
        self.pending.clear()
        return dropped

    def resync(self, t_s: float) -> None:
        """Start at ``t_s`` (a restarted process joining a running engine): the valve rests on its seat."""
        if self.chunks.parts or self.sim.t >= t_s:
            return
        self.sim.t = float(t_s)
        self._next_k = int(math.ceil(t_s / self.sample_s - 1e-9))

    # --- stepping ------------------------------------------------------------------------
    def do_step(self, t_end_s: float) -> StepOutput:
        """Advance to ``t_end_s`` (the timeline must hold a forecast covering the step).

        ``timing="learned"``: the plant runs once; each command instant is planned from the lead
        tables and the latest crank forecast when it falls due, and the valve's measured 1 mm
        crossings update the leads when the event ends. ``timing="trials"``: each command instant is
        searched by re-running the plant from a saved state. Either way a valve that seats starts
        its next event at once, not at the end of the step (docs/model.md, "Following commanded events").
        """
        self.timeline.hold_from_s = self.sim.t - HOLD_BACK_S  # what this step may still look up
        for _ in range(256):  # each pass issues a command, finishes an event or reaches t_end: bounded
            if self.active is None and not self._start_next():
                self._run_to(t_end_s)
                break
            a = self.active
            assert a is not None
            if a.stage == "wait_open" and self.timing == "trials":
                a.target_up_s = self.timeline.time_at(a.cmd.open_crank_deg)
                t_plan = a.target_up_s - self.open_lead_s - OPEN_MARGIN_S
                if t_plan > t_end_s:
                    self._run_to(t_end_s)
                    break
                self._load_gas_table(a)
                self._run_to(t_plan)
                self._open_trials(a)
                if a.gas_blocked:
                    self._finish(a)
            elif a.stage == "wait_close" and self.timing == "trials":
                a.target_down_s = self.timeline.time_at(a.cmd.close_crank_deg)
                t_plan = a.target_down_s - self._close_lead_s(a.lift_m) - CLOSE_MARGIN_S
                if t_plan > t_end_s:
                    self._run_to(t_end_s)
                    break
                self._run_to(t_plan)
                self._close_trials(a)
            elif a.stage == "wait_open":
                a.target_up_s = self.timeline.time_at(a.cmd.open_crank_deg)
                a.target_down_s = self.timeline.time_at(a.cmd.close_crank_deg)
                rpm = self.timeline.rpm_at(a.target_up_s)
                a.lift_m = self._lift_to_hold(a)
                # the slider rests where the last close left it; the first stroke, and with it the lead,
                # is longer the farther it sits on the -x side (docs/model.md): the sensor reading corrects it
                a.x_ra0_m = float(self.sim.x[X_RA])
                t_cmd = a.target_up_s - self.open_leads.get(a.lift_m, rpm) - OPEN_LEAD_S_PER_M_SLIDER * a.x_ra0_m
                if t_cmd > t_end_s:
                    self._run_to(t_end_s)
                    break
                self._load_gas_table(a)
                self._run_to(t_cmd)
                a.late_open = t_cmd < self.sim.t
                a.t_command_s = max(t_cmd, self.sim.t)
                self.ctl = self._event_controller(a.lift_m, a.t_command_s, rpm)
                self._windows.append((a.target_up_s, a.target_down_s, a.cmd.lift_m))
                self.trials += 1
                a.stage = "wait_close"
            elif a.stage == "wait_close":
                # the close instant from the latest forecast (the engine may have changed speed since the open)
                a.target_down_s = self.timeline.time_at(a.cmd.close_crank_deg)
                rpm = self.timeline.rpm_at(a.target_down_s)
                t_cmd = a.target_down_s - self.close_leads.get(a.lift_m, rpm)
                seeded = None
                table_slope = math.nan  # the hold table's slope of measured(lead) at this event's root
                seed_drive = self._seed_drive_for(a.lift_m)
                if seed_drive is not None:
                    if self.ctl.phase in ("idle", "opening"):  # wait for the latch (if it comes before the mean's command)
                        self._run_to(min(t_cmd, t_end_s), stop_at_phase="holding")
                        if self.ctl.phase in ("idle", "opening") and self.sim.t >= t_end_s:
                            break
                    error, seed_before, established, error_hold = self._seed_error(a.lift_m, rpm)
                    if not math.isnan(self.ctl.t_target_s):
                        hold = a.target_down_s - self.ctl.t_target_s
                        seeded = close_seed.seed(a.lift_m, seed_drive, hold, near_s=seed_before,
                                                 latch_s=self.ctl.t_target_s - a.t_command_s, steep_too=established)
                        if not established and not math.isnan(error_hold):  # one event's error holds near its hold only
                            error *= math.exp(-(((hold - error_hold) / CL_SEED_ERROR_HOLD_S) ** 2))
                    if seeded is not None:
                        a.close_seed_s = seeded[0]
                        table_slope = seeded[1]
                        if self.close_leads.searching_at(a.lift_m, rpm, a.target_down_s - a.target_up_s):
                            seeded = None  # the point's own search goes on
                        else:  # a new point, or the speed moved in it
                            t_cmd = a.target_down_s - seeded[0] - error
                if seeded is None and seed_drive is not None and not math.isnan(self.ctl.t_target_s):
                    if not a.latch_judged:  # once per event: a close command past the step's end comes back here
                        a.latch_shift_s = self._latch_shift(a, rpm, table_slope)
                        a.latch_judged = True
                    t_cmd += a.latch_shift_s
                if t_cmd > t_end_s:
                    self._run_to(t_end_s)
                    break
                self._run_to(t_cmd)
                a.late_close = t_cmd < self.sim.t
                a.t_close_command_s = max(t_cmd, self.sim.t)
                self.ctl.ctrl[control.K_T_CLOSE] = a.t_close_command_s
                if seeded is not None:  # the search starts here: its first step takes the table's slope
                    self.close_leads.prime(a.lift_m, rpm, slope=seeded[1], window_s=a.target_down_s - a.target_up_s)
                self._windows[-1] = (a.target_up_s, a.target_down_s, a.cmd.lift_m)
                a.stage = "closing"
                if self.closed_loop is not None:
                    continue  # the closed loop's descent law meters the close itself: no trim
                # the close trim: where the lift falls through the trim level the brake is rescaled so the
                # rest of the descent takes the time left to the commanded instant (control/rules.py)
                level = self._trim_level(a.lift_m)
                c = self.ctl.ctrl
                c[control.K_TRIM_LEVEL] = level
                c[control.K_TRIM_T1] = a.target_down_s
                # a point not measured yet is not trimmed (a seeded guess would only disturb it)
                c[control.K_TRIM_D] = self.trim_leads.get(a.lift_m, rpm) if self.trim_leads.has(a.lift_m, rpm) else math.nan
            else:  # closing: run until seated, then the next event may start at once
                if self.ctl.phase == "closed":
                    self._finish(a)
                    continue
                if self.sim.t >= t_end_s:
                    break
                self._run_to(t_end_s, stop_at_phase="closed")
                if self.ctl.phase != "closed":
                    break
        return self._emit(t_end_s)

    def _start_next(self) -> bool:
        """Take the earliest pending event; events whose window has passed are reported skipped."""
        self.guard_deferred()
        while self.pending:
            cycle = min(self.pending, key=lambda k: self.pending[k].open_crank_deg)
            cmd = self.pending.pop(cycle)
            now_deg = self.timeline.angle_at(self.sim.t)
            if cmd.close_crank_deg <= now_deg:
                self._reports.append(self._report(_Active(cmd), skipped=True))
                continue
            self.active = _Active(cmd)
            return True
        return False

    def _run_to(self, t_s: float, stop_at_phase: str | None = None) -> None:
        if t_s > self.sim.t:
            self.chunks.add(self.sim.run(t_s, self.ctl, stop_at_phase=stop_at_phase))

    def _observe(self) -> None:
        """Read the active event's 1 mm crossings from the stem sensor's samples, as soon as they are there."""
        a = self.active
        if a is None or math.isnan(a.t_command_s):
            return
        if math.isnan(a.t_up_s):
            t, y = self.chunks.since(a.t_command_s)
            a.t_up_s = _crossing(t, y, TIMING_LIFT_M, True)
        if math.isnan(a.t_down_s) and not math.isnan(a.t_close_command_s):
            t, y = self.chunks.since(max(a.t_close_command_s, a.t_up_s if not math.isnan(a.t_up_s) else -math.inf))
            a.t_down_s = _crossing(t, y, TIMING_LIFT_M, False)

    def _lift_to_hold(self, a: _Active) -> float:
        """The command's lift, cut to what the window holds by the learned rates. A command that is a row of the closed
        loop's opening schedule is cut to the largest row at its drive that fits, not to a lift between rows: a lift
        off the schedule runs the plain closed loop (A54), whose opening overshoots 5-15 % (docs/model.md 22.4; the
        first 10 mm event on a speed ramp after 8 mm events was cut to about 9.6 mm and rang 1.5 mm in its hold)."""
        window_s = a.target_down_s - a.target_up_s
        cut = min(a.cmd.lift_m, max(self.holdable_lift_m(window_s), MIN_LIFT_M))
        if not self._on_row(a.cmd.lift_m):
            return cut
        # a row fits where the window less the time the row adds holds it, as the scheduler steps the lift
        # (capability.scheduled_lift_m); the learned reach is the plain loop's rate (the rows' extra taken out of it)
        schedule = self.closed_loop.opening_schedule
        rows = [r.lift_m for r in schedule if r.matches(r.lift_m, self.voltage_V) and r.lift_m <= a.cmd.lift_m + 1e-9
                and r.lift_m <= self.holdable_lift_m(window_s - self._row_extra_s(r.lift_m)) + 1e-9]
        return max(rows) if rows else cut

    def holdable_lift_m(self, window_s: float) -> float:
        """The largest lift the valve can reach and hold before it must close (valve_actuator.capability), from the learned rates."""
        close = {"close_lead_table": True} if self.closed_loop is not None else {"close_lead_s_per_m": self.close_lead_s_per_m}
        return capability.holdable_lift_m(window_s, open_lead_s=self.open_lead_s, reach_s_per_m=self.reach_s_per_m, **close)

    def _seed_error(self, lift_m: float, rpm: float) -> tuple[float, float | None, bool, float]:
        """(the hold table's error, the table's root it is against, whether that point's search is established, the hold
        it was learned at) at this point, else at the nearest point that has them; (0, None, False, nan) before any. The
        next seed is the table's root nearest that root: the same branch of the curve (among the steep roots too when
        the point is established)."""
        if not self._seed_errors:
            return 0.0, None, False, math.nan
        k = LeadTable.key(lift_m, rpm)
        near = min(self._seed_errors, key=lambda j: (abs(j[0] - k[0]) + abs(j[1] - k[1]), j))
        return self._seed_errors[near]

    def _latch_shift(self, a: _Active, rpm: float, table_slope: float = math.nan) -> float:
        """How much to move this event's close command for its latch against its point's usual one (the median of
        the point's latest). The crossing moves with the latch by k (fitted at the point from its latest events) and
        with the command by 1 + f' (f' the close's rise with the hold, the hold table's): the shift cancels k."""
        k = LeadTable.key(a.lift_m, rpm)
        latch = self.ctl.t_target_s - a.t_command_s
        seen = self._latches.setdefault(k, [])
        seen.append(latch)
        del seen[:-LATCH_MEMORY]
        off = latch - float(np.median(seen))
        if math.isnan(table_slope) or table_slope >= 0.0 or abs(off) > LATCH_SHIFT_MAX_S:
            return 0.0
        a.latch_off_s, a.hold_slope = off, -table_slope
        fit = self._latch_fits.get(k, [])
        if len(fit) < LATCH_FIT_MIN:
            return 0.0
        x = np.array([f[0] for f in fit])
        y = np.array([f[1] for f in fit])
        var = float(np.var(x))
        if var < LATCH_FIT_MIN_SPREAD_S**2:
            return 0.0
        slope = float(np.mean((x - x.mean()) * (y - y.mean()))) / var
        shift = -slope * off / (1.0 + a.hold_slope)
        return min(max(shift, -LATCH_SHIFT_MAX_S), LATCH_SHIFT_MAX_S)

    def _fit_latch(self, a: _Active, rpm: float) -> None:
        if math.isnan(a.latch_off_s) or math.isnan(a.t_down_s) or a.late_close:
            return
        miss = a.t_down_s - a.target_down_s
        fit = self._latch_fits.setdefault(LeadTable.key(a.lift_m, rpm), [])
        fit.append((a.latch_off_s, miss - (1.0 + a.hold_slope) * a.latch_shift_s))
        del fit[:-LATCH_FIT_MEMORY]

    def _close_lead_s(self, lift_m: float) -> float:
        """The close lead (command to 1 mm down) to plan with: the open loop's latest per metre, the closed loop's table."""
        if self.closed_loop is not None:
            return float(capability.cl_close_lead_s(lift_m, "mean"))
        return self.close_lead_s_per_m * lift_m

    def _event_controller(self, lift_m: float, t_open_s: float, rpm: float, t_close_s: float = math.inf) -> ValveEventController:
        """The controller of one event: open at t_open_s; the close instant is set when it is planned."""
        if self.closed_loop is None:
            return ValveEventController(ValveCommand(lift_m, t_open_s, t_close_s, voltage_V=self.voltage_V))
        cl = replace(self.closed_loop, engine_speed_rpm=rpm)  # the encoder's speed schedules the landing
        return ValveEventController(ValveCommand(lift_m, t_open_s, t_close_s, voltage_V=self.voltage_V,
                                                 control="closed_loop", closed_loop=cl), self.params)

    @staticmethod
    def _trim_level(lift_m: float) -> float:
        return max(TRIM_FRACTION * lift_m, TRIM_MIN_M)

    def _learn(self, a: _Active) -> None:
        """Iterative learning from this event's measured crossings (nothing is learned from a late command)."""
        if self.timing != "learned":
            return  # the trials keep their own rates
        rpm_up = self.timeline.rpm_at(a.target_up_s)
        if not math.isnan(a.t_up_s) and not a.late_open:
            lead = a.t_up_s - a.t_command_s
            self.open_leads.learn(a.lift_m, rpm_up, lead - OPEN_LEAD_S_PER_M_SLIDER * a.x_ra0_m)
            self.open_lead_s = lead
        if not math.isnan(a.t_down_s) and not a.late_close:
            rpm_down = self.timeline.rpm_at(a.target_down_s)
            lead = a.t_down_s - a.t_close_command_s
            t_level, b = self.ctl.ctrl[control.K_TRIM_T], self.ctl.ctrl[control.K_TRIM_B]
            if not math.isnan(t_level) and t_level < a.t_down_s:
                # what the descent would have taken at the untrimmed brake (descent time ~ brake^beta)
                rest = (a.t_down_s - t_level) / b**control.TRIM_BETA
                self.trim_leads.learn(a.lift_m, rpm_down, rest)
                lead = t_level - a.t_close_command_s + rest
            # the search's lead is the one before the latch's shift: the shift takes the latch's jitter out of its miss
            self.close_leads.learn(a.lift_m, rpm_down, lead + a.latch_shift_s, used_s=a.target_down_s - a.t_close_command_s + a.latch_shift_s,
                                   window_s=a.target_down_s - a.target_up_s)
            self._fit_latch(a, rpm_down)
            if not math.isnan(a.close_seed_s):
                self._learn_seed_error(a, rpm_down)
            if self.closed_loop is None:  # the closed loop's holdable lift keeps its fixed-plus-per-metre form
                self.close_lead_s_per_m = lead / a.lift_m
        t_hold = self.ctl.t_target_s  # the hold latched (nan if the close came first)
        if not math.isnan(t_hold):
            self.reach_s_per_m = self._learned_reach_s_per_m(a, t_hold)

    def _learn_seed_error(self, a: _Active, rpm: float) -> None:
        """The hold table's error at this event's point, against the table's root nearest the lead the point has
        learned (steep roots too: at 6000 rpm the valve's own branch can be the steep one the seed passes over), so that
        a point carries the error of the branch its valve is on, and whether the point's search is established."""
        k = LeadTable.key(a.lift_m, rpm)
        learned = self.close_leads.leads[k]
        root = a.close_seed_s
        if not math.isnan(self.ctl.t_target_s):
            on = close_seed.seed(a.lift_m, self._seed_drive_for(a.lift_m), a.target_down_s - self.ctl.t_target_s, near_s=learned,
                                 latch_s=self.ctl.t_target_s - a.t_command_s, steep_too=True)
            if on is not None:
                root = on[0]
        r = self.close_leads._roots.get(k)
        self._seed_errors[k] = (learned - root, root, r is not None and r.events >= CL_SEED_ESTABLISHED_EVENTS,
                                a.target_down_s - self.ctl.t_target_s)

    # --- trials --------------------------------------------------------------------------
    def _tol_s(self, t_s: float) -> float:
        return TRIAL_TOL_DEG / (6.0 * self.timeline.rpm_at(t_s))  # 6 deg/s per rpm

    def _snapshot(self) -> tuple:
        s = self.sim
        return (
            s.x.copy(), s.m.copy(), s.t, self.ctl, self.ctl.ctrl.copy(), len(s.events), list(self.chunks.parts),
            list(self.ctl.phases), self.chunks.prev,
        )

    def _restore(self, snap: tuple) -> None:
        x, m, t, ctl, ctrl, n_events, parts, phases, prev = snap
        s = self.sim
        s.x[:] = x
        s.m[:] = m
        s.t = t
        self.ctl = ctl
        ctl.ctrl[:] = ctrl
        del s.events[n_events:]
        self.chunks.parts = list(parts)
        self.chunks.prev = prev
        ctl.phases[:] = phases

    def _run_until_crossing(self, t_from: float, up: bool, horizon_s: float, expect_s: float) -> float:
        """Run on until the lift crosses 1 mm after ``t_from`` (nan if not by ``t_from + horizon_s``).

        The first leg goes straight to just past ``expect_s`` (the target: a trial lands near it), then
        chunks; running past the crossing costs time, never correctness (the first crossing after
        ``t_from`` is read from the samples).
        """
        self.trials += 1
        t_limit = t_from + horizon_s
        self._run_to(min(max(expect_s + FIRST_LEG_PAST_S, t_from), t_limit))
        while True:
            t, y = self.chunks.since(t_from)
            tc = _crossing(t, y, TIMING_LIFT_M, up)
            if not math.isnan(tc):
                return tc
            if (not up and self.ctl.phase == "closed") or self.sim.t >= t_limit:
                break
            self._run_to(min(max(self.sim.t, t_from) + CHUNK_S, t_limit))
        return math.nan

    def _open_trials(self, a: _Active) -> None:
        a.target_down_s = self.timeline.time_at(a.cmd.close_crank_deg)
        a.lift_m = self._lift_to_hold(a)
        t_a = self.sim.t
        base = self._snapshot()
        t_far = max(a.target_up_s, t_a) + 10.0  # the close instant is planned later
        t_cmd = a.target_up_s - self.open_lead_s
        best = None
        for _ in range(MAX_TRIALS):
            t_try = max(t_cmd, t_a)
            self._restore(base)
            self.ctl = self._event_controller(a.lift_m, t_try, self.timeline.rpm_at(a.target_up_s), t_far)
            t_up = self._run_until_crossing(t_try, True, OPEN_WITHIN_S, a.target_up_s)
            if math.isnan(t_up):
                break
            err = t_up - a.target_up_s
            if best is None or abs(err) < abs(best[0]):
                best = (err, t_try, t_up, self._snapshot())
            if abs(err) <= self._tol_s(a.target_up_s) or (t_try == t_a and err > 0.0):
                break
            t_cmd = t_try - err  # from rest the lead does not depend on when the command comes
        if best is None and a.gas_window is not None:
            # the gas force holds the valve shut: the drive is not started (the trial showed it stall), the
            # valve stays on its seat, and the report says so
            self._restore(base)
            self.ctl = self._idle_controller()
            a.gas_blocked = True
            return
        if best is None:
            raise RuntimeError(f"cycle {a.cmd.cycle}: the valve did not reach 1 mm within 10 ms of the open command")
        err, t_try, t_up, snap = best
        self._restore(snap)
        a.t_command_s, a.t_up_s = t_try, t_up
        a.late_open = t_try == t_a and err > 0.0
        self.open_lead_s = t_up - t_try
        self._windows.append((a.target_up_s, a.target_down_s, a.cmd.lift_m))
        a.stage = "wait_close"

    def _close_trials(self, a: _Active) -> None:
        """Find the close command whose 1 mm down-crossing hits the target: a bracketed root search.

        From a settled hold the lead hardly depends on when the command comes (slope 1), so the
        learned lead per metre of lift is a close first guess. If the close must come while the
        valve still rises, crossing(t_cmd) is steep (slope 3-7) with plateaus where a ratchet
        stroke more or less fits: secant steps until the root is bracketed, then Illinois regula
        falsi, stopping at the tolerance or when the bracket is narrower than a microsecond (a
        step of the function: the best trial is kept).
        """
        t_a = self.sim.t
        base = self._snapshot()
        t_cmd = a.target_down_s - self._close_lead_s(a.lift_m)
        if self._close_memory is not None:
            # the last event's accepted command, as an offset after its up-crossing, moved by the
            # change of the window (slope 1 from a hold): at a steady speed this lands within ~20 us
            window0, offset0 = self._close_memory
            t_cmd = a.t_up_s + offset0 + (a.target_down_s - a.t_up_s - window0)
        def search(t_cmd: float, v_close: float, slope: float | None = None):
            """One bracketed search at this close drive, its first secant steps at ``slope`` (d crossing / d command;
            the last event's unless given); returns (best, tried)."""
            best = None
            tried: list[tuple[float, float]] = []
            raw: dict[float, float] = {}  # the errors as measured (the bracket's may be halved)
            lo: tuple[float, float] | None = None  # (t_cmd, err) with err < 0
            hi: tuple[float, float] | None = None  # with err > 0
            slope = slope or self._close_slope  # d(crossing)/d(command), from the last event's closest trials
            step_jump = STEP_JUMP if self.closed_loop is None else CL_STEP_JUMP
            side = 0
            for _ in range(MAX_CLOSE_TRIALS if self.closed_loop is None else CL_MAX_CLOSE_TRIALS):
                t_try = max(t_cmd, t_a)
                self._restore(base)
                self.ctl.ctrl[control.K_T_CLOSE] = t_try
                self.ctl.ctrl[control.K_V_CLOSE] = v_close
                t_down = self._run_until_crossing(t_try, False, 40e-3, a.target_down_s)
                if math.isnan(t_down):
                    break
                err = t_down - a.target_down_s
                tried.append((t_try, err))
                raw[t_try] = err
                if best is None or abs(err) < abs(best[0]):
                    best = (err, t_try, t_down, self._snapshot())
                if abs(err) <= self._tol_s(a.target_down_s) or (t_try == t_a and err > 0.0):
                    break
                if self.closed_loop is None and len(tried) == 1 and self._close_memory is not None and abs(err) <= self._close_last_miss_s + 2e-6:
                    break  # as close as the last event got with the same offset: it sits at the same step
                if err < 0.0:
                    if side == -1 and hi is not None:
                        hi = (hi[0], hi[1] / 2.0)  # Illinois: the same end kept twice, halve the other's weight
                    lo, side = (t_try, err), -1
                else:
                    if side == 1 and lo is not None:
                        lo = (lo[0], lo[1] / 2.0)
                    hi, side = (t_try, err), 1
                if lo is not None and hi is not None:
                    width = abs(hi[0] - lo[0])
                    raw_lo, raw_hi = raw[lo[0]], raw[hi[0]]
                    if width < 1e-6 or (width < STEP_WIDTH_S and raw_hi - raw_lo > step_jump * width):
                        break  # a step of the function (a ratchet stroke more or less): no instant hits
                    t_cmd = lo[0] - lo[1] * (hi[0] - lo[0]) / (hi[1] - lo[1])  # regula falsi ...
                    if not width / 8.0 < abs(t_cmd - lo[0]) < 7.0 * width / 8.0:
                        t_cmd = 0.5 * (lo[0] + hi[0])  # ... or bisection where it would crawl (a step of the function)
                else:
                    t_cmd = t_try - err / slope
                    slope = max(slope / 1.5, 0.5)  # no bracket yet: take longer steps each time
            return best, tried

        best, tried = search(t_cmd, self.voltage_V)
        if self.closed_loop is None and best is not None and abs(best[0]) > self._tol_s(a.target_down_s) * CLOSE_RETRY_FACTOR and not (best[1] == t_a and best[0] > 0.0):
            # no instant hit: the target sits at a step of crossing(t_command), where one ratchet stroke
            # more or less fits. A lower close drive strokes at another rate and moves the steps: search again
            # the other drive moves the crossing by up to a millisecond at the same command, the whole descent's
            # stroke rate: the first steps at slope 1 (the lead is the drive's), not at the last event's slope,
            # which a short hold makes steep (at 4077 rpm a retry at slope ~8 spent its trials 0.9 ms off, 2.3 deg)
            again, tried2 = search(best[1], CLOSE_RETRY_VOLTAGE_FRACTION * self.voltage_V, slope=1.0)
            if again is not None and abs(again[0]) < CLOSE_RETRY_GAIN * abs(best[0]):
                best, tried = again, tried2
        near = sorted(tried, key=lambda p: abs(p[1]))[:2]
        if len(near) == 2 and near[0][0] != near[1][0]:
            self._close_slope = min(max((near[1][1] - near[0][1]) / (near[1][0] - near[0][0]), 1.0), 10.0)
        if best is None:
            raise RuntimeError(f"cycle {a.cmd.cycle}: the valve did not come down through 1 mm within 40 ms")
        err, t_try, t_down, snap = best
        self._restore(snap)
        a.t_down_s = t_down
        a.late_close = t_try == t_a and err > 0.0
        self.close_lead_s_per_m = (t_down - t_try) / a.lift_m
        if not a.late_close:
            self._close_memory = (a.target_down_s - a.t_up_s, t_try - a.t_up_s)
            self._close_last_miss_s = abs(err)
        t_hold = self.ctl.t_target_s  # the hold latched (nan if the close came first)
        if not math.isnan(t_hold):
            self.reach_s_per_m = self._learned_reach_s_per_m(a, t_hold)
        self._windows[-1] = (a.target_up_s, a.target_down_s, a.cmd.lift_m)  # the close instant, refreshed
        a.stage = "closing"

    # --- results -------------------------------------------------------------------------
    def _local(self, cmd: ValveEventCommand, t_s: float) -> float | None:
        if math.isnan(t_s):
            return None
        # the local angle continues past 720 for a closing in the next cycle; wrap it like the command
        return (cmd.open_local_deg + self.timeline.angle_at(t_s) - cmd.open_crank_deg) % 720.0

    def _report(self, a: _Active, skipped: bool = False) -> EventReport:
        cmd = a.cmd
        open_err = close_err = None
        peak = 0.0
        v_seat = None
        ripple = None
        status: list = []
        figures: dict[str, float] = {}
        note = "the previous event was still running when this one's window closed" if skipped else ""
        if a.gas_blocked:
            skipped = True  # nothing ran: no crossings, no energy
            status = ["gas_blocked"]
            rpm = self.timeline.rpm_at(a.target_up_s)
            note = (f"not opened: the gas force ({a.gas_at_open_N:.0f} N at the commanded opening, window {a.gas_window}) "
                    f"holds the valve shut against the {self.voltage_V:.0f} V drive (it would not pass 1 mm within "
                    f"{OPEN_WITHIN_S * 1e3:.0f} ms of the open command)")
        elif skipped:
            status = ["skipped"]
            rpm = self.timeline.rpm_at(self.sim.t)
        else:
            # no crossing at all (the valve never passed 1 mm) is reported as a missed angle
            open_err = None if math.isnan(a.t_up_s) else self.timeline.angle_at(a.t_up_s) - cmd.open_crank_deg
            close_err = None if math.isnan(a.t_down_s) else self.timeline.angle_at(a.t_down_s) - cmd.close_crank_deg
            t, y = self.chunks.since(a.t_command_s)
            peak = max(a.peak_m, float(y.max()) if y.size else 0.0)
            held = y[self._in_hold(t)]
            lo, hi = a.hold_lo_m, a.hold_hi_m
            if held.size:
                lo, hi = min(lo, float(held.min())), max(hi, float(held.max()))
            ripple = hi - lo if hi >= lo else None  # None: no hold that long (the close came within RIPPLE_FROM_S of the latch)
            v_seat = -self.ctl.seating_velocity_m_s if not math.isnan(self.ctl.seating_velocity_m_s) else None
            if open_err is None or abs(open_err) > TIMING_TOLERANCE_DEG:
                status.append("late_open")
            if close_err is None or abs(close_err) > TIMING_TOLERANCE_DEG:
                status.append("late_close")
            if peak < LIFT_SHORT_FRACTION * cmd.lift_m:
                status.append("lift_short")
            status = status or ["ok"]
            if "late_open" in status and a.gas_at_open_N is not None and a.gas_at_open_N < 0.0:
                note = f"opened late against the gas force ({a.gas_at_open_N:.0f} N at the commanded opening, window {a.gas_window})"
            rpm = self.timeline.rpm_at(a.target_up_s if math.isnan(a.t_up_s) else a.t_up_s)
            # from the open command to the seat (model/energy.py)
            rest = self.chunks.energy_split(max(a.energy_upto_s, a.t_command_s), self.sim.t)
            pos, neg, brake, charge = (e + g for e, g in zip(a.energy, rest))
            figures = energy.totals(np.array([pos, neg]), np.array([brake]), np.array([charge]))
        return EventReport(**figures,
            cycle=cmd.cycle,
            engine_speed_rpm=rpm,
            commanded_open_local_deg=cmd.open_local_deg,
            commanded_close_local_deg=cmd.close_local_deg,
            commanded_lift_m=cmd.lift_m,
            achieved_open_local_deg=None if skipped else self._local(cmd, a.t_up_s),
            achieved_close_local_deg=None if skipped else self._local(cmd, a.t_down_s),
            open_error_deg=open_err,
            close_error_deg=close_err,
            peak_lift_m=peak,
            hold_ripple_m=ripple,
            seating_velocity_m_s=v_seat,
            status=status,
            note=note,
            strategy_version=cmd.strategy_version,
            gas_force_at_open_N=a.gas_at_open_N,
            gas_window_cycle=a.gas_window,
        )

    def _in_hold(self, t: np.ndarray) -> np.ndarray:
        """Which of these sample times lie in the active event's hold (its controller is ``self.ctl``): RIPPLE_FROM_S
        after the latch (none before it latched) up to the close command (any time while none is set: the samples are
        all before it)."""
        t_from = self.ctl.t_target_s + RIPPLE_FROM_S
        t_to = float(self.ctl.ctrl[control.K_T_CLOSE])  # the event's close command (trials or learned), inf until set
        if math.isnan(t_from):
            return np.zeros(t.size, dtype=bool)
        return (t >= t_from) & (t <= t_to)

    def _finish(self, a: _Active) -> None:
        self._observe()
        self._learn(a)
        self._reports.append(self._report(a))
        self.active = None

    def _idle_controller(self) -> ValveEventController:
        ctl = ValveEventController(ValveCommand(MIN_LIFT_M, 0.0, 1.0))
        ctl.ctrl[control.K_PHASE] = control.PHASE_CLOSED  # no event: the valve rests on its seat
        return ctl

    def _emit(self, t_end_s: float) -> StepOutput:
        self._observe()  # before the samples behind the grid are dropped
        k1 = int(math.floor(t_end_s / self.sample_s + 1e-9))
        ks = np.arange(self._next_k, k1 + 1)
        self._next_k = k1 + 1
        g = ks * self.sample_s
        reports, self._reports = self._reports, []
        if not self.chunks.parts:  # nothing ran yet: the rest state
            n = g.size
            z = np.zeros(n)
            return StepOutput(g, self._angles(g), z, z.copy(), z.copy(), np.zeros(n, dtype=np.int64), z.copy(), reports)
        t = np.concatenate([p[0] for p in self.chunks.parts])
        cols = [np.concatenate([p[i] for p in self.chunks.parts]) for i in range(1, 5)]
        lift = np.interp(g, t, cols[0])
        vel = np.interp(g, t, cols[1])
        i = np.clip(np.searchsorted(t, g, side="right") - 1, 0, t.size - 1)  # piecewise constant inputs
        volt, clutch = cols[2][i], cols[3][i].astype(np.int64)
        commanded = np.zeros(g.size)
        for t_up, t_down, lift_m in self._windows:
            commanded[(g >= t_up) & (g <= t_down)] = lift_m
        self._windows = [w for w in self._windows if w[1] >= t_end_s]
        # keep only the samples still needed: the part that reaches back to the last grid point
        keep_from = g[-1] if g.size else t_end_s
        parts = [p for p in self.chunks.parts if p[0][-1] >= keep_from] or self.chunks.parts[-1:]
        a = self.active
        if a is not None and not math.isnan(a.t_command_s):  # remember the peak and the energy of what is dropped
            dropped = self.chunks.parts[: len(self.chunks.parts) - len(parts)]
            for p in dropped:
                after = p[1][p[0] >= a.t_command_s]
                if after.size:
                    a.peak_m = max(a.peak_m, float(after.max()))
                held = p[1][self._in_hold(p[0])]
                if held.size:
                    a.hold_lo_m, a.hold_hi_m = min(a.hold_lo_m, float(held.min())), max(a.hold_hi_m, float(held.max()))
            if dropped:
                upto = float(dropped[-1][0][-1])
                got = self.chunks.energy_split(max(a.energy_upto_s, a.t_command_s), upto, dropped)
                a.energy = [e + g for e, g in zip(a.energy, got)]
                a.energy_upto_s = upto
        self.chunks.parts = parts
        return StepOutput(g, self._angles(g), lift, vel, volt, clutch, commanded, reports)

    def _angles(self, g: np.ndarray) -> np.ndarray:
        if self.timeline.empty:
            return np.zeros(g.size)
        before = g < self.timeline.oldest_t_s  # before the first forecast the crank had not started
        out = np.zeros(g.size)
        out[~before] = self.timeline.angles_at(g[~before])
        return out


__all__ = ["ActuatorCore", "LeadTable", "StepOutput", "TIMING_TOLERANCE_DEG", "MAX_LIFT_M", "MIN_LIFT_M", "warm_up"]


_warmed = False


def warm_up() -> float:
    """Run one short event so every kernel the actuator uses is compiled and cached; returns seconds.

    The launcher calls it before spawning actuators: many processes compiling at once on an empty
    cache all compile the same kernels, and race to write the same cache files.
    """
    import time

    global _warmed
    if _warmed:
        return 0.0  # once per process: a second run would change the table every core copies
    t0 = time.perf_counter()
    core = ActuatorCore()
    core.sim.compiled_cache = None  # warm the process's table itself: every later core starts from a copy
    rpm = 3000.0
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    core.add_events([ValveEventCommand(cycle=0, open_local_deg=30.0, close_local_deg=260.0, open_crank_deg=30.0,
                                       close_crank_deg=260.0, lift_m=8e-3)])
    core.do_step(0.03)
    from .event_curve import simplify

    simplify(np.arange(3.0), np.zeros(3), 1.0)  # the node thins each event's lift curve with it
    _warmed = True
    return time.perf_counter() - t0
