"""The reference solver: the paper's fixed-step RK4 (Section 4, dt = 5e-7 s) with located events.

``advance`` integrates one smooth stretch of the hybrid model: fixed RK4 steps of ``dt`` from
``t`` towards ``t_end`` (the last step shortened to land on it), checking the event functions at
every step end. When one crosses in its direction, the crossing time inside that step is found
by bisection on the step length (each trial re-integrates the step from its start with one RK4
step of the trial length) down to ``t_tol`` s, and the stretch ends just past the crossing. So
the integration never steps across a voltage switch, a pawl event or a seat impact; what the
event changes is decided by the caller (:mod:`valve_actuator.control.hybrid`).
"""

from __future__ import annotations

import numpy as np

from .._jit import borrow, jit, keep
from ..model.rhs import event_functions, rhs
from ..model.state import N_EVENT, N_STATE
from .status import Status



@jit
def rk4_step(t, x, h, m, c, out, k1, k2, k3, k4, tmp):
    """One classical RK4 step of length h from (t, x) into out."""
    n = x.shape[0]
    rhs(t, x, m, c, k1)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * h * k1[i]
    rhs(t + 0.5 * h, tmp, m, c, k2)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * h * k2[i]
    rhs(t + 0.5 * h, tmp, m, c, k3)
    for i in range(n):
        tmp[i] = x[i] + h * k3[i]
    rhs(t + h, tmp, m, c, k4)
    for i in range(n):
        out[i] = x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@jit
def first_triggered(g0, g1, direction):
    """Index of the first event whose function crossed in its direction, or -1.

    Rising: from <= 0 to > 0; falling: from > 0 to <= 0. Falling contact functions carry a tiny
    offset (rhs.EPS_POSITION), so a contact that starts a stretch exactly at zero is caught
    when it really falls, and not by round-off.
    """
    for i in range(g0.shape[0]):
        d = direction[i]
        if d > 0.0 and g0[i] <= 0.0 and g1[i] > 0.0:
            return i
        if d < 0.0 and g0[i] > 0.0 and g1[i] <= 0.0:
            return i
    return -1


@jit
def hermite(x0, f0, x1, f1, h, s, out):
    s2 = s * s
    s3 = s2 * s
    h00 = 2.0 * s3 - 3.0 * s2 + 1.0
    h10 = s3 - 2.0 * s2 + s
    h01 = -2.0 * s3 + 3.0 * s2
    h11 = s3 - s2
    for i in range(x0.shape[0]):
        out[i] = h00 * x0[i] + h10 * h * f0[i] + h01 * x1[i] + h11 * h * f1[i]


@jit
def advance(t, x, t_end, dt, m, c, buf_t, buf_x, n0, t_tol, hermite_location=False):
    """Integrate from (t, x) until t_end, an event, or a full buffer.

    x is updated in place. Step ends are written to buf_t/buf_x from row n0 on.
    Returns (rows written up to, t reached, status, event index or -1).

    A crossing inside a step is located by bisection on the step length, each trial one RK4 step
    from the step's start (the reference), or with ``hermite_location`` on the cubic Hermite
    interpolant of the step (two right-hand sides, regula falsi; the fast solver's last bracket).
    """
    w_own, wg_own = np.empty((8, N_STATE)), np.empty((3, N_EVENT))
    out = _advance(t, x, t_end, dt, m, c, buf_t, buf_x, n0, t_tol, hermite_location, borrow(w_own), borrow(wg_own))
    keep(w_own, wg_own)
    return out


@jit
def _advance(t, x, t_end, dt, m, c, buf_t, buf_x, n0, t_tol, hermite_location, w, wg):
    """:func:`advance` with its scratch given (borrowed views, camless.runtime.kernels: rk4_step and the event
    functions take a dozen arrays per call, which numba would reference-count at each)."""
    x, m, buf_t, buf_x = borrow(x), borrow(m), borrow(buf_t), borrow(buf_x)
    k1, k2, k3, k4, tmp, x1, f1, xm = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]
    g0, g1, direction = wg[0], wg[1], wg[2]
    event_functions(t, x, m, c, g0, direction)
    n = n0
    cap = buf_t.shape[0]
    while t < t_end:
        if n >= cap:
            return n, t, Status.BUFFER_FULL, -1
        h = dt
        if t + h > t_end - 1e-3 * dt:  # land exactly on t_end, never leave a sliver
            h = t_end - t
        rk4_step(t, x, h, m, c, x1, k1, k2, k3, k4, tmp)
        event_functions(t + h, x1, m, c, g1, direction)
        ev = first_triggered(g0, g1, direction)
        if ev >= 0 and hermite_location:
            rhs(t + h, x1, m, c, f1)
            # regula falsi (Illinois) on the crossing function along the Hermite interpolant,
            # keeping the bracket [lo, hi] with the crossing in it; bisection as the fallback
            lo, hi = 0.0, 1.0
            glo = direction[ev] * g0[ev]
            ghi = direction[ev] * g1[ev]
            side = 0
            for _it in range(60):
                if (hi - lo) * h <= t_tol:
                    break
                if ghi != glo:
                    mid = hi - ghi * (hi - lo) / (ghi - glo)
                else:
                    mid = 0.5 * (lo + hi)
                if not (lo < mid < hi) or _it % 8 == 7:
                    mid = 0.5 * (lo + hi)
                hermite(x, k1, x1, f1, h, mid, xm)
                event_functions(t + mid * h, xm, m, c, g1, direction)
                e = first_triggered(g0, g1, direction)
                if e >= 0:
                    hi = mid
                    ev = e
                    ghi = direction[ev] * g1[ev]
                    if side == 1:
                        glo *= 0.5
                    side = 1
                else:
                    lo = mid
                    glo = direction[ev] * g1[ev]
                    if side == -1:
                        ghi *= 0.5
                    side = -1
            hermite(x, k1, x1, f1, h, hi, xm)
            for i in range(N_STATE):
                x1[i] = xm[i]
            hi = hi * h  # from here on, as in the bisection branch: the landing step length
        elif ev >= 0:
            lo = 0.0
            hi = h
            while hi - lo > t_tol:
                mid = 0.5 * (lo + hi)
                rk4_step(t, x, mid, m, c, x1, k1, k2, k3, k4, tmp)
                event_functions(t + mid, x1, m, c, g1, direction)
                e = first_triggered(g0, g1, direction)
                if e >= 0:
                    hi = mid
                    ev = e
                else:
                    lo = mid
            rk4_step(t, x, hi, m, c, x1, k1, k2, k3, k4, tmp)
            event_functions(t + hi, x1, m, c, g1, direction)
            e = first_triggered(g0, g1, direction)
            if e >= 0:
                ev = e
        if ev >= 0:  # land just past the crossing and hand the event to the caller
            t = t + hi
            for i in range(N_STATE):
                x[i] = x1[i]
            buf_t[n] = t
            buf_x[n, :] = x
            n += 1
            return n, t, Status.EVENT, ev
        t = t + h
        for i in range(N_STATE):
            x[i] = x1[i]
        for i in range(N_EVENT):
            g0[i] = g1[i]
        buf_t[n] = t
        buf_x[n, :] = x
        n += 1
    return n, t, Status.END, -1
