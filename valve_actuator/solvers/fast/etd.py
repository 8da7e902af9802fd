"""The fast solver's step: exponential integration of the stiff linear part, located events, long quiet steps.

Why it works (docs/model.md, "Fast solver"): between events the model is x' = f(x) with almost
all of its stiffness linear (rotational dampers on small inertias, eigenvalues near -5e6 1/s) and
only a few mild nonlinear terms (slider-crank kinematics, the pawl contact through theta_ra(x_ra)).
Split f(x) = A x + N(x) with A the Jacobian of the current mode (evaluated at the slider position,
re-evaluated when the slider moves more than ``bin_m`` from it): the exponential of A carries the
stiff part exactly, so the step is limited by accuracy, not by stability.

Step (exponential time differencing, Cox & Matthews ETD2RK, second order):
    a       = e^{hA} x_n + h phi_1(hA) N(x_n)
    x_{n+1} = a + h phi_2(hA) (N(a) - N(x_n))
with phi_1(z) = (e^z - 1)/z, phi_2(z) = (e^z - 1 - z)/z^2, taken from one exponential of a block
matrix. Modes in which the model is affine (the slider held by its pawls: hold, closed) are
propagated exactly, with long steps (``h_quiet``); moving modes use ``h_active``.

Events: the same event functions as the reference, checked at every step end. A crossing inside
a step is bracketed by halving the step with exact exponential sub-steps (down to h/2^LEVELS),
then located by the reference RK4 on that last bracket, the crossing placed on the RK4 step's
cubic Hermite interpolant (``rk4.advance(..., hermite_location=True)``). The last partial
step before a scheduled time is finished with the reference RK4. An event function that crosses
and recrosses within one step is not seen (docs/model.md, "Fast solver", says which ones).
"""

from __future__ import annotations

import numpy as np

from ..._jit import jit, jit_inline
from ...model.rhs import NO_KINEMATICS, event_functions_given, rhs_given
from ...model.slider_crank import crank_kinematics
from ...model.state import M_SOURCE, N_EVENT, N_STATE, X_RA
from ..rk4 import advance, first_triggered
from ..status import Status

H_ACTIVE_S = 25e-6  # s, while a pawl drives: accuracy-limited (docs/model.md, "Fast solver")
H_QUIET_S = 25e-6  # s, affine modes: exact propagation; the step sets how often events are checked
LEVELS = 5  # an event inside a step is bracketed down to h / 2^LEVELS by exact sub-steps
RAMP_LEVEL = 3  # after an event the steps grow from h / 2^RAMP_LEVEL (3 us) to h


assert N_STATE == 20  # the products below are written out for twenty states

# rows of a stretch's scratch (sc: 10 x N_STATE, se: 4 x N_EVENT, allocated once by the compiled loop): N(x), f(x),
# f and N at the predictor a, a, the two candidate ends of a step (x1 the full step, xb a bracketing sub-step), two temporaries
R_N0, R_F0, R_FA, R_NA, R_A, R_X1, R_XB, R_TMP, R_TMP2 = 0, 1, 2, 3, 4, 5, 6, 7, 8
R_G0, R_G1, R_GB, R_DIR = 0, 1, 2, 3  # event values at x, at x1, at xb; each event's direction


@jit
def _matvec(MT, v, out):
    """out = M v for M given TRANSPOSED (MT = M.T, C-contiguous).

    Every out[i] is summed over j in ascending order, exactly as the plain column sweep
    ``out[i] += MT[j, i] * v[j]`` (fastmath stays off, results stay reproducible), but ten columns
    per pass, so the partial sums stay in registers instead of going through memory at each column.
    A block whose ten entries of v are all zero is skipped: it would add exact zeros (the remainder
    N is zero in the ten position rows, so half of every product with N).
    """
    v0, v1, v2, v3, v4, v5, v6, v7, v8, v9 = v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9]
    if v0 != 0.0 or v1 != 0.0 or v2 != 0.0 or v3 != 0.0 or v4 != 0.0 or v5 != 0.0 or v6 != 0.0 or v7 != 0.0 or v8 != 0.0 or v9 != 0.0:
        for i in range(20):
            out[i] = (0.0 + MT[0, i] * v0 + MT[1, i] * v1 + MT[2, i] * v2 + MT[3, i] * v3 + MT[4, i] * v4
                      + MT[5, i] * v5 + MT[6, i] * v6 + MT[7, i] * v7 + MT[8, i] * v8 + MT[9, i] * v9)
    else:
        for i in range(20):
            out[i] = 0.0
    v0, v1, v2, v3, v4, v5, v6, v7, v8, v9 = v[10], v[11], v[12], v[13], v[14], v[15], v[16], v[17], v[18], v[19]
    if v0 != 0.0 or v1 != 0.0 or v2 != 0.0 or v3 != 0.0 or v4 != 0.0 or v5 != 0.0 or v6 != 0.0 or v7 != 0.0 or v8 != 0.0 or v9 != 0.0:
        for i in range(20):
            out[i] = (out[i] + MT[10, i] * v0 + MT[11, i] * v1 + MT[12, i] * v2 + MT[13, i] * v3 + MT[14, i] * v4
                      + MT[15, i] * v5 + MT[16, i] * v6 + MT[17, i] * v7 + MT[18, i] * v8 + MT[19, i] * v9)


@jit
def sparse_columns(AT, sp_i, sp_j, sp_v):
    """The nonzero entries of A (given transposed, AT[j, i] = A[i, j]) column by column, rows ascending:
    A x then costs its ~60 nonzeros instead of 400 products, each row still summed over j ascending."""
    k = 0
    for j in range(N_STATE):
        for i in range(N_STATE):
            a = AT[j, i]
            if a != 0.0:
                sp_i[k] = i
                sp_j[k] = j
                sp_v[k] = a
                k += 1
    return k


@jit_inline
def _kinematics(c, m, x, memo):
    """The slider-crank's (theta_ra, f_1, f_2, S) at x[X_RA], remembered for the last x_ra asked (memo: x_ra and
    the four): the event functions and the right-hand side of a step's end share them, and where the slider is
    held (hold, seated) they never change. The same function of the same number: the same bits."""
    if m[M_SOURCE] != 0.0:
        return NO_KINEMATICS
    x_ra = x[X_RA]
    if x_ra != memo[0]:  # (a NaN memo, as a stretch starts, never matches)
        memo[1], memo[2], memo[3], memo[4] = crank_kinematics(c, x_ra)
        memo[0] = x_ra
    return memo[1], memo[2], memo[3], memo[4]


@jit_inline
def event_functions(t, x, m, c, g, direction, memo):
    event_functions_given(t, x, m, c, g, direction, _kinematics(c, m, x, memo))


@jit_inline
def _residual(t, x, m, c, nnz, sp_i, sp_j, sp_v, sc, r_f, r_n, memo):
    """f = rhs(x) into sc[r_f]; N = f - A x into sc[r_n], A as :func:`sparse_columns` lists it (the same sums
    as the dense product). The scratch goes as one array and row numbers: each array argument is seven words
    passed, and a test of its (borrowed, null) reference count at the callee's entry and exit."""
    f, Nout, tmp = sc[r_f], sc[r_n], sc[R_TMP]
    rhs_given(t, x, m, c, f, _kinematics(c, m, x, memo))
    for i in range(N_STATE):
        tmp[i] = 0.0
    for k in range(nnz):
        tmp[sp_i[k]] += sp_v[k] * x[sp_j[k]]
    for i in range(N_STATE):
        Nout[i] = f[i] - tmp[i]


@jit_inline
def _g1n(affine, k, G1L, N0, gcache, gvalid):
    """h phi_1(hA) N0 at level k. In an affine mode N0 is constant over the stretch: computed once per level."""
    if not (affine and gvalid[k]):
        _matvec(G1L[k], N0, gcache[k])
        gvalid[k] = affine
    return gcache[k]


@jit_inline
def etd_step(t, x, h, m, c, Phi, G1N0, G2h, affine, nnz, sp_i, sp_j, sp_v, sc, r_out, memo):
    """One ETD2RK step of length h from x (N0 = N(x) in sc[R_N0] and G1N0 = h phi_1(hA) N0 given) into sc[r_out].
    Matrices transposed."""
    N0, a, Na, tmp, tmp2, out = sc[R_N0], sc[R_A], sc[R_NA], sc[R_TMP], sc[R_TMP2], sc[r_out]
    _matvec(Phi, x, a)
    for i in range(N_STATE):
        a[i] += G1N0[i]
    if affine:  # f = A x + N with N constant: the exponential step is exact, no correction
        for i in range(N_STATE):
            out[i] = a[i]
        return
    _residual(t + h, a, m, c, nnz, sp_i, sp_j, sp_v, sc, R_FA, R_NA, memo)
    for i in range(N_STATE):
        tmp2[i] = Na[i] - N0[i]
    _matvec(G2h, tmp2, tmp)
    for i in range(N_STATE):
        out[i] = a[i] + tmp[i]


@jit_inline
def _accept(t, x, r_new, m, c, nnz, sp_i, sp_j, sp_v, affine, sc, se, r_gnew, buf_t, buf_x, n, memo):
    """Take sc[r_new] as the state at t: refresh N (moving modes), the event values (from se[r_gnew]), record a row."""
    x_new, g0, g_new = sc[r_new], se[R_G0], se[r_gnew]
    for i in range(N_STATE):
        x[i] = x_new[i]
    if not affine:
        _residual(t, x, m, c, nnz, sp_i, sp_j, sp_v, sc, R_F0, R_N0, memo)
    for i in range(N_EVENT):
        g0[i] = g_new[i]
    buf_t[n] = t
    buf_x[n, :] = x
    return n + 1


@jit
def advance_etd(t, x, t_end, h, m, c, A, PhiL, G1L, G2hL, x_lo, x_hi, buf_t, buf_x, n0, t_tol, dt_ref, affine, sc, se, ramp):
    """ETD2RK steps of length h from (t, x) until an event, the slider leaving [x_lo, x_hi],
    a full buffer, or too little time left for a whole step (the caller finishes with RK4).

    PhiL, G1L, G2hL hold the exponential functions for h / 2^k, k = 0..LEVELS (transposed).
    An event inside a step is bracketed by halving the step with exact exponential sub-steps
    (k = 1..LEVELS), then located with the reference RK4 on the last bracket (a few 0.5 us steps,
    the crossing placed on the Hermite interpolant of the RK4 step).
    Returns (rows written up to, t reached, status, event index or -1); x is updated in place.
    """
    sp_i, sp_j, sp_v = np.empty(N_STATE * N_STATE, np.int64), np.empty(N_STATE * N_STATE, np.int64), np.empty(N_STATE * N_STATE)
    nnz = sparse_columns(A, sp_i, sp_j, sp_v)
    levels = PhiL.shape[0] - 1
    gcache, gvalid = np.empty((levels + 1, N_STATE)), np.zeros(levels + 1, np.bool_)
    memo = np.full(5, np.nan)
    return advance_etd_given(t, x, t_end, h, m, c, nnz, sp_i, sp_j, sp_v, PhiL, G1L, G2hL, x_lo, x_hi, buf_t, buf_x, n0, t_tol, dt_ref,
                             affine, sc, se, ramp, gcache, gvalid, memo, False)


@jit
def advance_etd_given(t, x, t_end, h, m, c, nnz, sp_i, sp_j, sp_v, PhiL, G1L, G2hL, x_lo, x_hi, buf_t, buf_x, n0, t_tol, dt_ref,
                      affine, sc, se, ramp, gcache, gvalid, memo, carry):
    """:func:`advance_etd` with its scratch given by a caller that runs many stretches: A's nonzeros as
    :func:`sparse_columns` lists them (nnz, sp_i, sp_j, sp_v: the same for every stretch of one linear part),
    the per-level cache of h phi_1(hA) N0 (gcache, gvalid), the slider-crank memo (memo: the same function
    of the same x_ra gives the same bits in any stretch).

    ``carry``: this stretch goes on from where the previous one ended on its last exact step, with the same
    linear part, mode and state (a sensor sample that changed nothing): the remainder N0, the event values
    g0 and the phi_1 cache in the scratch are still this state's, so the steps go on exactly as if the
    stretch had not stopped. Otherwise they are evaluated afresh."""
    n = n0
    cap = buf_t.shape[0]
    # scratch rows (sc: 10 x N_STATE, se: 4 x N_EVENT), allocated once by the caller
    N0, x1, xb = sc[R_N0], sc[R_X1], sc[R_XB]
    g0, g1, gb, direction = se[R_G0], se[R_G1], se[R_GB], se[R_DIR]
    levels = PhiL.shape[0] - 1
    if not carry:
        gvalid[:] = False
        event_functions(t, x, m, c, g0, direction, memo)
        _residual(t, x, m, c, nnz, sp_i, sp_j, sp_v, sc, R_F0, R_N0, memo)
    # after an event the train carries fast transients (a hop off the seat, a re-impact, a pawl
    # re-engaging within microseconds): the first steps grow from h/2^RAMP_LEVEL to h
    level = min(levels, RAMP_LEVEL) if ramp else 0
    while True:
        if level > 0:
            hk = h / 2.0**level
            if t + hk <= t_end + 1e-6 * hk and n < cap - 2 * levels - 64:
                etd_step(t, x, hk, m, c, PhiL[level], _g1n(affine, level, G1L, N0, gcache, gvalid), G2hL[level], affine, nnz, sp_i, sp_j, sp_v, sc, R_X1, memo)
                event_functions(t + hk, x1, m, c, g1, direction, memo)
                ev = first_triggered(g0, g1, direction)
                if ev >= 0:  # locate it with the reference on this short step
                    n, t, status, ev = advance(t, x, t + hk, dt_ref, m, c, buf_t, buf_x, n, t_tol, True)
                    if status == Status.EVENT:
                        return n, t, Status.EVENT, ev
                    event_functions(t, x, m, c, g0, direction, memo)
                    _residual(t, x, m, c, nnz, sp_i, sp_j, sp_v, sc, R_F0, R_N0, memo)
                    gvalid[:] = False
                    level -= 1
                    continue
                t = t + hk
                n = _accept(t, x, R_X1, m, c, nnz, sp_i, sp_j, sp_v, affine, sc, se, R_G1, buf_t, buf_x, n, memo)
            level -= 1
            continue
        if t + h > t_end + 1e-6 * h:
            # less than a step left: exact binary sub-steps h/2, h/4, ... while they fit, the
            # reference RK4 finishes the last sliver (or any sub-step in which an event falls)
            width = h
            for k in range(1, levels + 1):
                width = 0.5 * width
                if t + width > t_end + 1e-6 * width:
                    continue
                if n >= cap - 1:
                    break
                etd_step(t, x, width, m, c, PhiL[k], _g1n(affine, k, G1L, N0, gcache, gvalid), G2hL[k], affine, nnz, sp_i, sp_j, sp_v, sc, R_XB, memo)
                event_functions(t + width, xb, m, c, gb, direction, memo)
                if first_triggered(g0, gb, direction) >= 0:
                    break
                t = t + width
                n = _accept(t, x, R_XB, m, c, nnz, sp_i, sp_j, sp_v, affine, sc, se, R_GB, buf_t, buf_x, n, memo)
            return n, t, Status.FINISH, -1
        if n >= cap - 2 * levels - 64:
            return n, t, Status.BUFFER_FULL, -1
        etd_step(t, x, h, m, c, PhiL[0], _g1n(affine, 0, G1L, N0, gcache, gvalid), G2hL[0], affine, nnz, sp_i, sp_j, sp_v, sc, R_X1, memo)
        event_functions(t + h, x1, m, c, g1, direction, memo)
        ev = first_triggered(g0, g1, direction)
        if ev >= 0:
            # bracket the crossing by halving with exact sub-steps from the bracket's start (x, t)
            width = h
            for k in range(1, levels + 1):
                width = 0.5 * width
                etd_step(t, x, width, m, c, PhiL[k], _g1n(affine, k, G1L, N0, gcache, gvalid), G2hL[k], affine, nnz, sp_i, sp_j, sp_v, sc, R_XB, memo)
                event_functions(t + width, xb, m, c, gb, direction, memo)
                if first_triggered(g0, gb, direction) < 0:
                    t = t + width  # not yet: the crossing is in the second half
                    n = _accept(t, x, R_XB, m, c, nnz, sp_i, sp_j, sp_v, affine, sc, se, R_GB, buf_t, buf_x, n, memo)
            # the reference locates it within the last bracket
            n, t, status, ev = advance(t, x, t + width, dt_ref, m, c, buf_t, buf_x, n, t_tol, True)
            if status == Status.EVENT:
                return n, t, Status.EVENT, ev
            # the reference does not cross in this bracket (it differs from the sub-steps by the
            # step error): carry on from there
            event_functions(t, x, m, c, g0, direction, memo)
            _residual(t, x, m, c, nnz, sp_i, sp_j, sp_v, sc, R_F0, R_N0, memo)
            gvalid[:] = False
            continue
        t = t + h
        n = _accept(t, x, R_X1, m, c, nnz, sp_i, sp_j, sp_v, affine, sc, se, R_G1, buf_t, buf_x, n, memo)
        if x[X_RA] < x_lo or x[X_RA] > x_hi:
            return n, t, Status.RELINEARIZE, -1

