"""The closed-loop valve controller's settings: brake hardware, stem sensor, estimator and control law.

The rules themselves are compiled in :mod:`valve_actuator.control.rules` (``cl_*``), so the Python loop,
the reference RK4 and the fast solver's compiled loop run the same controller. Every value here is an
assumption with its reason in docs/model.md (section 22 and the A-list, A42 on).

What the controller sees: the stem sensor's samples (:class:`StemSensor`: rate, noise, resolution,
latency), the slider position the square wave already switches on, and the engine speed (an encoder),
through which the landing speed is scheduled. What it sets: the drive voltage, the clutch, and the brake
coil's current command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import rules
from ..model.parameters import ValveTrainParameters

RK4_REAL_BOUND = 2.785  # |lambda dt| on the negative real axis inside which classical RK4 is stable


@dataclass(frozen=True)
class StemSensor:
    """An eddy-current (or LVDT) valve stem position sensor (A43): sampled, noisy, quantised, late."""

    rate_Hz: float = 20e3
    noise_rms_m: float = 2e-6
    resolution_m: float = 1e-6
    latency_s: float = 50e-6  # a whole number of sample periods (the controller's delay line)
    seed: int = 1  # the noise is a function of (seed, sample number): runs replay bit for bit

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_Hz

    @property
    def latency_samples(self) -> int:
        n = int(round(self.latency_s * self.rate_Hz))
        if abs(n / self.rate_Hz - self.latency_s) > 1e-12 or not 0 <= n < rules.MAX_LATENCY_SAMPLES:
            raise ValueError(f"latency must be 0-{rules.MAX_LATENCY_SAMPLES - 1} sample periods, got {self.latency_s} s")
        return n


@dataclass(frozen=True)
class EddyBrake:
    """The eddy-current brake on shaft G (A42): C = C_max (i/i_max)^2 at low slip; coil current with a
    first-order lag tau, saturating at i_max, set in steps of i_max/current_steps."""

    C_max_Nms: float = 20.0  # N m s/rad at i_max
    tau_s: float = 0.2e-3  # coil current time constant with a voltage-forcing current driver
    current_steps: int = 64


def alpha_beta_gains(tracking_index: float) -> tuple[float, float]:
    """Steady-state alpha-beta gains (Kalata 1984) for a tracking index Lambda = sigma_a T^2 / sigma_n."""
    lam = tracking_index
    r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
    alpha = 1.0 - r * r
    beta = 2.0 * (2.0 - alpha) - 4.0 * math.sqrt(1.0 - alpha)
    return alpha, beta


@dataclass(frozen=True)
class OpeningSetting:
    """The opening's settings for one command (lift, drive voltage), measured (docs/model.md section 22.4):
    the reduced last stroke, the approach brake and the slider sensor that lets the braked strokes switch.
    The controller knows the command's lift and voltage, so a table of these is a schedule it may follow."""

    lift_m: float
    voltage_V: float
    last_stroke_zone_m: float = 0.0
    last_stroke_fraction: float = 1.0
    approach_zone_m: float = 0.0
    approach_current_start: float = 0.0
    approach_current: float = 0.0
    slider_resolution_m: float = 0.0

    def matches(self, lift_m: float, voltage_V: float) -> bool:
        # a row holds only for the command it was measured at (A54): 1 um of lift is far below the 4 um encoder
        # count (A50) the rules act on, 0.5 V far below the table's 300 V spacing of drives
        return abs(lift_m - self.lift_m) <= 1e-6 and abs(voltage_V - self.voltage_V) <= 0.5


@dataclass(frozen=True)
class ClosedLoop:
    """Settings of the closed-loop controller (``ValveCommand(control="closed_loop")``)."""

    sensor: StemSensor = field(default_factory=StemSensor)
    brake: EddyBrake = field(default_factory=EddyBrake)
    engine_speed_rpm: float = 1000.0  # from the crank encoder: schedules the landing speed
    # the estimator: model-mismatch acceleration it is tuned for (the train's ringing, the coil's lag)
    accel_rms_m_s2: float = 200.0
    # the descent: braking curve s_ref(x) = sqrt(v_land^2 + 2 a x), tracked with gain k_loop
    decel_m_s2: float = 3000.0
    tau_x_s: float = 1.0e-3  # near the seat the profile is v_land + x / tau_x: an exponential approach
    k_loop_1_s: float = 2000.0
    min_speed_m_s: float = 0.02  # the law divides by the descent speed: not by less than this
    close_voltage_V: float = 0.0  # the spring drives the descent; the pawls are free
    # the pawls lifted off the wheel for the descent and dropped back at the lock, the released slider held and
    # brought back to 0 by the drive (A59): no pawl catches the wheel, so the close is a continuous function of its command
    pawl_release: bool = True
    # the opening: the latch looks ahead by t_lead (the lift the valve will coast to), the brake is
    # scheduled on the lift over the last approach_zone below the target
    latch: str = "encoder"  # "encoder": the settled lift from the clutch shaft's angle (the open loop's stop rule); "stem"
    t_lead_s: float = 0.2e-3  # the stem latch's look-ahead
    approach_zone_m: float = 0.0
    approach_current: float = 0.0  # fraction of i_max at the target
    approach_current_start: float = 0.0  # ... from this at the zone's start (0: a ramp; approach_current: constant)
    slider_resolution_m: float = 0.0  # > 0: the slider position sensor, sampled, flips a stalled stroke (0: off)
    hold_current: float = 1.0  # after the latch, clutch still open: the brake damps the coast
    t_lock_s: float = 0.0  # then the clutch locks (hold); 0: at the latch
    brake_floor_level: float = 0.05  # of C_brake: the least brake while descending (damps the train's ringing)
    brake_floor_seat_level: float = 0.2  # ... rising to this at the seat (0.4 before the pawl release, A59)
    floor_zone_m: float = 2.0e-3  # ... over this last lift
    # the last stroke at a reduced drive (off at 0): a stroke starting less than last_stroke_zone_m below the
    # target (the encoder's settled lift) runs at last_stroke_fraction of the drive; a stroke that stalls short
    # of the target gets the full drive back
    last_stroke_zone_m: float = 0.0
    last_stroke_fraction: float = 1.0
    # a schedule of the opening on (lift, drive voltage): a command with a row here runs that row's last stroke,
    # approach brake and slider sensor in place of the fields above; a command with none runs them as set above
    opening_schedule: tuple[OpeningSetting, ...] = ()
    encoder_resolution_rad: float = 2.0 * math.pi / 2**17  # the clutch shaft encoder's count (17 bit, A50)
    # the opening's shaped drive (docs/model.md section 18; off at 0: the square wave): each polarity reversal
    # (and, with shaped_open_edge, the open command's 0 -> V) is a staircase of shaped_steps equal steps over
    # shaped_rise_s (the steps shaped_rise_s / shaped_steps apart, the first at the switch), so the edge does not
    # set the stack ringing (a rise time of the stack's ringing period cancels it)
    shaped_steps: int = 0
    shaped_rise_s: float = 0.0
    shaped_open_edge: bool = True
    settle_current: float = 0.5  # on the seat, before the clutch locks
    t_settle_s: float = 1.0e-3

    # the landing speed at 1000 rpm ... and at 6000 rpm, linear between (A46): the same, since with the seat's
    # restitution (A3) only a landing under 0.033 m/s ends in one impact above 0.01 m/s; with the pawls released
    # (A59) the slower approach costs at most 10.2 ms from the close command to the seat at 6000 rpm (0.1 m/s: 7.3)
    landing_idle_m_s: float = 0.03
    landing_rated_m_s: float = 0.03

    def landing_speed_m_s(self) -> float:
        """The landing speed scheduled on the engine speed (A46), clamped to 1000-6000 rpm."""
        rpm = min(max(self.engine_speed_rpm, 1000.0), 6000.0)
        return self.landing_idle_m_s + (rpm - 1000.0) / 5000.0 * (self.landing_rated_m_s - self.landing_idle_m_s)


def reflected_mass_kg(p: ValveTrainParameters) -> float:
    """The train below shaft G and the wheel seen at the valve while the pawls are free (closing):
    m_v + (m_lr + m_p + m_l + m_c)/lambda^2 + (I_g2 + I_g1 rho^2)/(lambda r_g1)^2, rho = r_g2/r_g1."""
    lam = p.b_r / p.a_r
    rho = p.r_g2 / p.r_g1
    return p.m_v + (p.m_lr + p.m_p + p.m_l + p.m_c) / lam**2 + (p.I_g2 + p.I_g1 * rho**2) / (lam * p.r_g1) ** 2


def valve_damping_per_level(p: ValveTrainParameters) -> float:
    """N s/m at the valve per unit of brake level (C_brake at 1): C_brake / (lambda r_g1)^2."""
    lam = p.b_r / p.a_r
    return p.C_brake / (lam * p.r_g1) ** 2


def opening_setting(cl: ClosedLoop, lift_m: float, voltage_V: float) -> OpeningSetting:
    """The opening's settings for a command: the schedule's row for it, or the ClosedLoop's own fields."""
    for row in cl.opening_schedule:
        if row.matches(lift_m, voltage_V):
            return row
    return OpeningSetting(lift_m, voltage_V, cl.last_stroke_zone_m, cl.last_stroke_fraction, cl.approach_zone_m,
                          cl.approach_current_start, cl.approach_current, cl.slider_resolution_m)


def fill_ctrl(ctrl: np.ndarray, cl: ClosedLoop, p: ValveTrainParameters) -> None:
    s, b = cl.sensor, cl.brake
    o = opening_setting(cl, float(ctrl[rules.K_LIFT]), float(ctrl[rules.K_V]))
    ts = s.period_s
    ctrl[rules.K_CL] = 1.0
    ctrl[rules.K_TS] = ts
    ctrl[rules.K_SEED] = float(s.seed)
    ctrl[rules.K_NOISE] = s.noise_rms_m
    ctrl[rules.K_RES] = s.resolution_m
    ctrl[rules.K_LAT] = float(s.latency_samples)
    for j in range(rules.MAX_LATENCY_SAMPLES):
        ctrl[rules.K_Y0 + j] = 0.0
    noise = max(s.noise_rms_m, s.resolution_m / math.sqrt(12.0), 1e-9)
    ctrl[rules.K_ALPHA], ctrl[rules.K_BETA] = alpha_beta_gains(cl.accel_rms_m_s2 * ts * ts / noise)
    ctrl[rules.K_I] = 0.0
    ctrl[rules.K_A_COIL] = math.exp(-ts / b.tau_s) if b.tau_s > 0.0 else 0.0
    ctrl[rules.K_LEVEL_MAX] = b.C_max_Nms / p.C_brake
    ctrl[rules.K_I_STEPS] = float(b.current_steps)
    ctrl[rules.K_VLAND] = cl.landing_speed_m_s()
    ctrl[rules.K_ADEC] = cl.decel_m_s2
    ctrl[rules.K_KLOOP] = cl.k_loop_1_s
    ctrl[rules.K_TAU_X] = cl.tau_x_s
    ctrl[rules.K_MEFF] = reflected_mass_kg(p)
    ctrl[rules.K_KSPR] = p.K_v
    ctrl[rules.K_GAIN_C] = valve_damping_per_level(p)
    ctrl[rules.K_SMIN] = cl.min_speed_m_s
    ctrl[rules.K_T_LEAD] = cl.t_lead_s
    ctrl[rules.K_APP_ZONE] = o.approach_zone_m
    ctrl[rules.K_APP_B] = o.approach_current
    ctrl[rules.K_APP_B0] = o.approach_current_start
    ctrl[rules.K_V_CL_CLOSE] = cl.close_voltage_V
    ctrl[rules.K_RELEASE] = 1.0 if cl.pawl_release else 0.0
    if cl.latch not in ("encoder", "stem"):
        raise ValueError(f"latch must be 'encoder' or 'stem', got {cl.latch!r}")
    ctrl[rules.K_LATCH_ENC] = 1.0 if cl.latch == "encoder" else 0.0
    ctrl[rules.K_I_FLOOR] = cl.brake_floor_level  # a level; rules._floor_current makes it a current
    ctrl[rules.K_FLOOR_HI] = cl.brake_floor_seat_level
    ctrl[rules.K_X_FLOOR] = cl.floor_zone_m
    ctrl[rules.K_I_HOLD] = cl.hold_current
    ctrl[rules.K_T_LOCK] = cl.t_lock_s
    ctrl[rules.K_I_SETTLE] = cl.settle_current
    ctrl[rules.K_T_SETTLE] = cl.t_settle_s
    ctrl[rules.K_STALL_EPS] = o.slider_resolution_m if o.slider_resolution_m > 0.0 else math.nan
    ctrl[rules.K_STALL_N] = 0.0
    ctrl[rules.K_T_SAMPLE] = math.inf
    if o.last_stroke_zone_m > 0.0 and not 0.0 < o.last_stroke_fraction <= 1.0:
        raise ValueError(f"last_stroke_fraction must be in (0, 1], got {o.last_stroke_fraction}")
    ctrl[rules.K_LAST_ZONE] = o.last_stroke_zone_m
    ctrl[rules.K_LAST_FRAC] = o.last_stroke_fraction
    ctrl[rules.K_ENC_RES] = cl.encoder_resolution_rad
    ctrl[rules.K_LAST_ON], ctrl[rules.K_LAST_DONE] = 0.0, 0.0
    ctrl[rules.K_RAMP] = 1.0  # the event starts with a command: the fast solver's steps start short
    if cl.shaped_steps != 0:  # the default leaves these slots nan: the square wave, its rules untouched
        if cl.shaped_steps < 2 or not cl.shaped_rise_s > 0.0:
            raise ValueError(f"a shaped drive needs at least 2 steps over a rise time > 0, got {cl.shaped_steps} "
                             f"over {cl.shaped_rise_s} s")
        ctrl[rules.K_SHAPE_N] = float(cl.shaped_steps)
        ctrl[rules.K_SHAPE_DT] = cl.shaped_rise_s / cl.shaped_steps
        ctrl[rules.K_SHAPE_OPEN] = 1.0 if cl.shaped_open_edge else 0.0
        ctrl[rules.K_SHAPE_T] = math.inf


def stack_ringing_period_s(p: ValveTrainParameters) -> float:
    """The period of the stack's own mode while it drives (clutch open, pawls driving, valve off its seat): the
    linear part's complex mode in which x_a moves most. A voltage step sets it ringing (docs/model.md section 18);
    the shaped drive's rise time is this period."""
    from ..model.parameters import consts
    from ..model.state import CLUTCH_OPEN, M_CLUTCH, M_CONTACT, M_SEATED, X_A, initial_mode
    from ..solvers.fast.jacobian import jacobian

    m = initial_mode()
    m[M_CLUTCH], m[M_CONTACT], m[M_SEATED] = CLUTCH_OPEN, 1.0, 0.0
    lam, vec = np.linalg.eig(jacobian(0.0, m, consts(p), 0.0))
    osc = np.flatnonzero(lam.imag > 0.0)
    share = np.abs(vec[X_A, osc]) / np.abs(vec[:, osc]).max(axis=0)  # x_a's part of each mode's largest amplitude
    return float(2.0 * math.pi / lam[osc[int(np.argmax(share))]].imag)


def stable_rk4_step_s(p: ValveTrainParameters, brake_level: float, margin: float = 0.9) -> float:
    """The reference RK4's step inside its stability bound with the brake at brake_level (of C_brake):
    margin times 2.785 over the spectral radius of the linear part in the closing mode with that brake."""
    from ..model.parameters import consts

    # each event's controller asks (one a cycle per valve): the parameter set's constants are built and hashed once
    hit = _STABLE_BY_ID.get((id(p), brake_level, margin))
    if hit is not None and hit[0] is p:
        return hit[1]
    step = _stable_step(consts(p), brake_level, margin)
    _STABLE_BY_ID[(id(p), brake_level, margin)] = (p, step)  # p kept: its id is not reused while it is here
    return step


_STABLE: dict = {}
_STABLE_BY_ID: dict = {}


def _stable_step(c, brake_level: float, margin: float) -> float:
    from ..model.state import CLUTCH_CLOSE, CONTACT_FREE, M_BRAKE, M_CLUTCH, M_CONTACT, M_SEATED, initial_mode
    from ..solvers.fast.jacobian import jacobian

    key = (c, brake_level, margin)
    if key not in _STABLE:
        radius = 0.0
        for contact in (CONTACT_FREE, 1.0):  # pawls free (the descent) or driving
            m = initial_mode()
            m[M_CLUTCH], m[M_CONTACT], m[M_SEATED], m[M_BRAKE] = CLUTCH_CLOSE, contact, 0.0, brake_level
            radius = max(radius, float(np.abs(np.linalg.eigvals(jacobian(0.0, m, c, 0.0))).max()))
        _STABLE[key] = margin * RK4_REAL_BOUND / radius
    return _STABLE[key]
