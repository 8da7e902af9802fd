"""Design figures quoted in docs/model.md, recomputed: ``python -m valve_actuator.paper.design``.

- the fastest eigenvalues of the linear part (why dt = 5e-7 s sits near RK4's bound);
- the smallest square-wave amplitude that still reaches 10 mm, and the margin of the default;
- the closing designs compared: escapement vs brake, seating velocity and closing time;
- step halving of a whole valve event.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.drive import DEFAULT_VOLTAGE_V, ValveCommand, simulate_valve_event
from ..control.hybrid import DT_PAPER
from ..model.rhs import rhs
from ..model.parameters import consts, load_parameters
from ..model.state import CLUTCH_OPEN, M_CLUTCH, N_STATE, SENSE_LITERAL, X_V, initial_mode, rest_state

RK4_REAL_AXIS_BOUND = 2.785293563405282  # |lambda dt| limit of classical RK4 on the negative real axis


def jacobian_at_rest(params=None, eps: float = 1e-7) -> np.ndarray:
    """Numerical Jacobian of the paper's literal model (Eq. 17) at rest, central differences."""
    c = consts(params or load_parameters())
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_CLUTCH] = CLUTCH_OPEN
    x0 = rest_state()
    J = np.empty((N_STATE, N_STATE))
    fp, fm = np.empty(N_STATE), np.empty(N_STATE)
    for j in range(N_STATE):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        rhs(0.0, xp, m, c, fp)
        rhs(0.0, xm, m, c, fm)
        J[:, j] = (fp - fm) / (2 * eps)
    return J


def minimum_voltage(lift_m: float = 10e-3, lo: float = 100.0, hi: float = 3000.0, tol: float = 5.0, params=None) -> float:
    """Smallest square-wave amplitude (V) with which the valve reaches ``lift_m`` within 20 ms."""

    def reaches(v: float) -> bool:
        r = simulate_valve_event(ValveCommand(lift_m, 0.0, 0.02, voltage_V=v), 0.02, params=params)
        return math.isfinite(r.t_target_s)

    if not reaches(hi):
        return math.inf
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if reaches(mid) else (mid, hi)
    return hi


def closing_designs(params_brakes=(1.0, 2.0, 3.0, 5.0, 6.0), t_close: float = 0.01):
    """Rows (design, C_brake, ms from close command to 1 mm, seating velocity m/s)."""
    rows = []
    base = load_parameters()
    r = simulate_valve_event(ValveCommand(10e-3, 0.0, t_close, close_mode="escapement"), t_close + 0.04, params=base)
    rows.append(("escapement", 0.0, (r.t_close_1mm_s - t_close) * 1e3, r.seating_velocity_m_s))
    for cb in params_brakes:
        p = load_parameters(C_brake=cb)
        try:
            r = simulate_valve_event(ValveCommand(10e-3, 0.0, t_close), t_close + 0.04, params=p)
            rows.append(("brake", cb, (r.t_close_1mm_s - t_close) * 1e3, r.seating_velocity_m_s))
        except RuntimeError as err:
            rows.append(("brake", cb, math.nan, f"fails: {type(err).__name__}"))
    return rows


def step_halving(t_close: float = 0.008, t_end: float = 0.03):
    """Max valve-lift difference between dt and dt/2 over one event, and the two seating velocities."""
    a = simulate_valve_event(ValveCommand(10e-3, 0.0, t_close), t_end, dt_s=DT_PAPER)
    b = simulate_valve_event(ValveCommand(10e-3, 0.0, t_close), t_end, dt_s=DT_PAPER / 2)
    grid = np.linspace(0.0, t_end, 30001)
    diff = np.interp(grid, a.trajectory.t_s, a.trajectory.x[:, X_V]) - np.interp(grid, b.trajectory.t_s, b.trajectory.x[:, X_V])
    return float(np.abs(diff).max()), a.seating_velocity_m_s, b.seating_velocity_m_s, a, b


def main() -> None:
    p = load_parameters()
    J = jacobian_at_rest(p)
    ev = np.linalg.eigvals(J)
    fastest = ev[np.argmin(ev.real)]
    print(f"fastest eigenvalue of the linear part: {fastest.real:.4g} {fastest.imag:+.4g}j 1/s")
    print(f"RK4 real-axis bound: dt < {RK4_REAL_AXIS_BOUND / -fastest.real:.3g} s (paper: {DT_PAPER:g} s)")
    v_min = minimum_voltage(params=p)
    print(f"smallest amplitude reaching 10 mm: {v_min:.0f} V; default {DEFAULT_VOLTAGE_V:.0f} V = {DEFAULT_VOLTAGE_V / v_min:.2f} x")
    for design, cb, t_ms, v in closing_designs():
        vs = f"{v:.3f} m/s" if isinstance(v, float) else v
        print(f"close by {design:10s} C_brake = {cb:4.1f} N m s/rad: 1 mm after {t_ms:6.2f} ms, seating {vs}")
    d, va, vb, a, b = step_halving()
    print(f"step halving, one event: max |dx_v| = {d * 1e9:.3f} nm; seating {va:.4f} vs {vb:.4f} m/s;"
          f" t(1 mm up) {a.t_open_1mm_s * 1e3:.5f} vs {b.t_open_1mm_s * 1e3:.5f} ms")


if __name__ == "__main__":
    main()
