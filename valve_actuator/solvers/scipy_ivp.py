"""scipy's ``solve_ivp`` (Radau, LSODA) on the hybrid model: the off-the-shelf baselines.

:func:`advance_ivp` has the signature and statuses of :func:`valve_actuator.solvers.rk4.advance`, so the
hybrid loop (:class:`valve_actuator.control.hybrid.Simulator`, ``solver="radau"`` or ``"lsoda"``)
runs it like every other solver: one smooth stretch from (t, x) to t_end or the first event; the
loop then applies the same transition rules (:func:`valve_actuator.model.transitions.apply_transition`)
and the same controller hooks (``ValveEventController.on_event`` / ``on_time``) and calls again,
which restarts ``solve_ivp`` from the new state and mode.

- Right-hand side and event functions: the model's own kernels as plain Python
  (:data:`valve_actuator.solvers.python_rk4.rhs_py`, :func:`~valve_actuator.solvers.python_rk4.pure`), as in
  the plain-Python RK4 baseline; nothing is compiled for the integration. The Jacobian is
  solve_ivp's own finite-difference estimate (Radau) or LSODA's internal one.
- Events: every event armed in the stretch's mode (direction != 0 in
  :func:`valve_actuator.model.rhs.event_functions`; the directions depend on the mode only) is a
  terminal ``solve_ivp`` event with that direction, located by solve_ivp (brentq on the step's
  dense output, to ~4 machine epsilons of t). solve_ivp counts a zero as a crossing
  (``g <= 0 <= g_new``), the reference only a strict one (rising: from <= 0 to > 0; falling: from
  > 0 to <= 0; an event function can sit at exactly 0, e.g. the lift-off force of a valve at rest
  on its seat); so the events are given as ``g - TINY`` (``TINY`` = 1e-300, below every physical
  value and invisible in the sum with any of them), which makes solve_ivp's test the reference's.
  The state is then moved just past the crossing on the same dense output, as the reference
  ends a stretch just past it (so the restart does not see the same crossing again).
- Samples: the solver's own step ends (the accepted steps), then the event point. When the
  buffer cannot take them all, the stretch ends at the last row that fits (``BUFFER_FULL``) and
  the next call restarts solve_ivp there; so ``Simulator(record=False)``, whose buffer holds one
  row, restarts at every step: these baselines are meant to be run recording.
- Tolerances: ``rtol = RTOL[method]`` and ``atol = rtol * STATE_SCALE`` (per state, its typical
  magnitude): chosen so that a valve cycle's lift agrees with the converged reference as closely
  as the fast solver's does (the benchmark's accuracy column, which measures it every run).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ..model.state import N_EVENT, N_STATE
from .python_rk4 import event_functions_py, plain_consts, rhs_py
from .status import Status

METHODS = {"radau": "Radau", "lsoda": "LSODA"}

# Typical magnitude of each state in a valve event (velocities m/s, rad/s; positions m, rad; the
# order of model.state: 10 velocities, then 10 positions). The stack and link move microns, the
# slider and wheel fractions of a mm / rad, the valve train up to 10 mm.
STATE_SCALE = np.array(
    [1e-2, 1e-2, 1e-1, 1.0, 1.0, 1e-1, 1e-1, 1e-1, 1e-1, 1e-1] + [1e-6, 1e-6, 5e-4, 1e-1, 1e-1] + [1e-2] * 5
)
# Per method: rtol, and atol = rtol * STATE_SCALE. The loosest decade (1e-3, 1e-4, 1e-5, ...) at
# which a whole valve cycle (10 mm, 1000 and 6000 RPM) keeps its lift within the fast solver's
# error from the converged reference (0.40 um), so that the baselines are timed at the accuracy
# of what they are compared with. Measured (max |x_v - reference| at the samples, um, 1000/6000 RPM):
#   Radau 1e-3: 0.14/0.14 (chosen); 1e-4: 0.005/0.005;  LSODA 1e-3: 0.40/0.31; 1e-4: 0.17/0.17 (chosen)
# (LSODA at 1e-3 is over the fast solver's 0.395 at 1000 RPM.)
RTOL = {"Radau": 1e-3, "LSODA": 1e-4}

TINY = 1e-300  # see the module docstring: makes solve_ivp's crossing test the reference's strict one


def _past(d: float, g: float) -> bool:
    """g is on the far side of its crossing (the reference's strict test: rising > 0, falling <= 0)."""
    return g > 0.0 if d > 0.0 else g <= 0.0


def advance_ivp(method, t, x, t_end, m, c, buf_t, buf_x, n0, *, rtol=None, atol=None):
    """One smooth stretch with solve_ivp's ``method`` ("Radau", "LSODA", ...), from (t, x) to t_end or an event.

    x is updated in place; the step ends are written to buf_t/buf_x from row n0 on.
    Returns (rows written up to, t reached, status, event index or -1), as rk4.advance.
    """
    if n0 >= buf_t.shape[0]:
        return n0, t, Status.BUFFER_FULL, -1
    rtol = RTOL[method] if rtol is None else rtol
    atol = rtol * STATE_SCALE if atol is None else atol
    ms = m.tolist()  # constant within the stretch
    cs = plain_consts(c)
    t = float(t)

    def fun(tt, y):
        out = [0.0] * N_STATE
        rhs_py(tt, y.tolist(), ms, cs, out)
        return out

    g, direction = [0.0] * N_EVENT, [0.0] * N_EVENT
    event_functions_py(t, x.tolist(), ms, cs, g, direction)
    armed = [k for k in range(N_EVENT) if direction[k] != 0.0]
    last = [None, None]  # (t, y bytes) -> g: solve_ivp asks every event at the same point in turn

    def g_at(tt, y):
        key = (tt, y.tobytes())
        if last[0] != key:
            gg, dd = [0.0] * N_EVENT, [0.0] * N_EVENT
            event_functions_py(tt, y.tolist(), ms, cs, gg, dd)
            last[0], last[1] = key, gg
        return last[1]

    def make_event(k):
        def ev(tt, y):
            return g_at(tt, y)[k] - TINY

        ev.terminal = True
        ev.direction = direction[k]
        return ev

    events = [make_event(k) for k in armed]
    res = solve_ivp(
        fun, (t, float(t_end)), np.array(x, dtype=float), method=method, rtol=rtol, atol=atol,
        events=events or None, dense_output=bool(events),
    )
    if res.status < 0:
        raise RuntimeError(f"solve_ivp ({method}) failed at t = {t:.9f} s: {res.message}")
    ts, ys = res.t[1:], res.y[:, 1:].T  # step ends (the start is the previous stretch's last row)
    ev = -1
    if res.status == 1:  # a terminal event: the last sample is its root; put it just past the crossing
        ev = armed[next(i for i, te in enumerate(res.t_events) if te.size)]
        te = t_root = float(ts[-1])
        y_ev = ys[-1]
        t_step_end = float(res.sol.interpolants[-1].t)  # the dense output is valid up to the end of the step
        step = max(4e-16 * abs(te), 1e-18)
        while not _past(direction[ev], g_at(te, y_ev)[ev]):
            te = t_root + step
            step *= 2.0
            if te > t_step_end:  # the interpolant does not cross where the step end did: keep the root
                te, y_ev = t_root, ys[-1]
                break
            y_ev = res.sol(te)
        ts = np.append(ts[:-1], te)
        ys = np.vstack([ys[:-1], y_ev])
    cap = buf_t.shape[0]
    k = len(ts)
    if n0 + k > cap:  # what does not fit is integrated again from the last row that does
        k = cap - n0
        buf_t[n0 : n0 + k] = ts[:k]
        buf_x[n0 : n0 + k] = ys[:k]
        x[:] = ys[k - 1]
        return n0 + k, float(ts[k - 1]), Status.BUFFER_FULL, -1
    buf_t[n0 : n0 + k] = ts
    buf_x[n0 : n0 + k] = ys
    x[:] = ys[-1]
    if ev >= 0:
        return n0 + k, float(ts[-1]), Status.EVENT, ev
    return n0 + k, float(t_end), Status.END, -1


__all__ = ["advance_ivp", "METHODS", "RTOL", "STATE_SCALE", "TINY"]
