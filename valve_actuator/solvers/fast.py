"""The fast solver: exponential integration of the stiff linear part, located events, long quiet steps.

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
cubic Hermite interpolant (``solver.advance(..., hermite_location=True)``). The last partial
step before a scheduled time is finished with the reference RK4. An event function that crosses
and recrosses within one step is not seen (docs/model.md, "Fast solver", says which ones).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from .._jit import jit
from ..control.rules import K_PHASE, ctrl_next_time, ctrl_on_event, ctrl_on_time
from ..model.rhs import event_functions, rhs
from .rk4 import advance, first_triggered
from .status import Status
from ..model.transitions import apply_transition
from ..model.state import (
    M_HOLD_TH1,
    M_CLUTCH_B,
    M_ETA0,
    M_THRA0,
    TH_G1,
    CONTACT_STICK,
    E_ENGAGE,
    E_IMPACT,
    E_LEVEL,
    E_SWITCH,
    M_V,
    X_V,
    M_BRAKE,
    M_CLUTCH,
    M_CONTACT,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_SOURCE,
    N_EVENT,
    N_STATE,
    X_RA,
)


H_ACTIVE_S = 25e-6  # s, while a pawl drives: accuracy-limited (docs/model.md, "Fast solver")
H_QUIET_S = 25e-6  # s, affine modes: exact propagation; the step sets how often events are checked
LEVELS = 5  # an event inside a step is bracketed down to h / 2^LEVELS by exact sub-steps
RAMP_LEVEL = 3  # after an event the steps grow from h / 2^RAMP_LEVEL (3 us) to h
BIN_M = 0.25e-3  # m, slider travel after which the linear part is re-evaluated


@jit
def _matvec(MT, v, out):
    """out = M v for M given TRANSPOSED (MT = M.T, C-contiguous): column sweeps, which vectorise
    without reordering any sum (fastmath stays off, results stay reproducible)."""
    n = v.shape[0]
    for i in range(n):
        out[i] = 0.0
    for j in range(n):
        vj = v[j]
        for i in range(n):
            out[i] += MT[j, i] * vj


@jit
def _residual(t, x, m, c, A, f, Nout, tmp):
    """f = rhs(x); N = f - A x."""
    rhs(t, x, m, c, f)
    _matvec(A, x, tmp)
    for i in range(x.shape[0]):
        Nout[i] = f[i] - tmp[i]


@jit
def etd_step(t, x, h, m, c, A, Phi, G1, G2h, N0, affine, out, a, fa, Na, tmp, tmp2):
    """One ETD2RK step of length h from x (N0 = N(x) given) into out. Matrices transposed."""
    _matvec(Phi, x, a)
    _matvec(G1, N0, tmp)
    for i in range(N_STATE):
        a[i] += tmp[i]
    if affine:  # f = A x + N with N constant: the exponential step is exact, no correction
        for i in range(N_STATE):
            out[i] = a[i]
        return
    _etd_correct(t, h, m, c, A, G2h, N0, a, out, fa, Na, tmp, tmp2)


@jit
def _etd_correct(t, h, m, c, A, G2h, N0, a, out, fa, Na, tmp, tmp2):
    _residual(t + h, a, m, c, A, fa, Na, tmp)
    for i in range(N_STATE):
        tmp2[i] = Na[i] - N0[i]
    _matvec(G2h, tmp2, tmp)
    for i in range(N_STATE):
        out[i] = a[i] + tmp[i]


@jit
def _accept(t, x, x_new, m, c, A, affine, f0, N0, tmp, g0, g_new, buf_t, buf_x, n):
    """Take x_new as the state at t: refresh N (moving modes), the event values, record a row."""
    for i in range(N_STATE):
        x[i] = x_new[i]
    if not affine:
        _residual(t, x, m, c, A, f0, N0, tmp)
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
    n = n0
    cap = buf_t.shape[0]
    # scratch rows (sc: 10 x N_STATE, se: 4 x N_EVENT), allocated once by the caller
    N0, f0, fa, Na, a, x1, xb, tmp, tmp2 = sc[0], sc[1], sc[2], sc[3], sc[4], sc[5], sc[6], sc[7], sc[8]
    g0, g1, gb, direction = se[0], se[1], se[2], se[3]
    event_functions(t, x, m, c, g0, direction)
    _residual(t, x, m, c, A, f0, N0, tmp)
    levels = PhiL.shape[0] - 1
    # after an event the train carries fast transients (a hop off the seat, a re-impact, a pawl
    # re-engaging within microseconds): the first steps grow from h/2^RAMP_LEVEL to h
    level = min(levels, RAMP_LEVEL) if ramp else 0
    while True:
        if level > 0:
            hk = h / 2.0**level
            if t + hk <= t_end + 1e-6 * hk and n < cap - 2 * levels - 64:
                etd_step(t, x, hk, m, c, A, PhiL[level], G1L[level], G2hL[level], N0, affine, x1, a, fa, Na, tmp, tmp2)
                event_functions(t + hk, x1, m, c, g1, direction)
                ev = first_triggered(g0, g1, direction)
                if ev >= 0:  # locate it with the reference on this short step
                    n, t, status, ev = advance(t, x, t + hk, dt_ref, m, c, buf_t, buf_x, n, t_tol, True)
                    if status == Status.EVENT:
                        return n, t, Status.EVENT, ev
                    event_functions(t, x, m, c, g0, direction)
                    _residual(t, x, m, c, A, f0, N0, tmp)
                    level -= 1
                    continue
                t = t + hk
                n = _accept(t, x, x1, m, c, A, affine, f0, N0, tmp, g0, g1, buf_t, buf_x, n)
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
                etd_step(t, x, width, m, c, A, PhiL[k], G1L[k], G2hL[k], N0, affine, xb, a, fa, Na, tmp, tmp2)
                event_functions(t + width, xb, m, c, gb, direction)
                if first_triggered(g0, gb, direction) >= 0:
                    break
                t = t + width
                n = _accept(t, x, xb, m, c, A, affine, f0, N0, tmp, g0, gb, buf_t, buf_x, n)
            return n, t, Status.FINISH, -1
        if n >= cap - 2 * levels - 64:
            return n, t, Status.BUFFER_FULL, -1
        etd_step(t, x, h, m, c, A, PhiL[0], G1L[0], G2hL[0], N0, affine, x1, a, fa, Na, tmp, tmp2)
        event_functions(t + h, x1, m, c, g1, direction)
        ev = first_triggered(g0, g1, direction)
        if ev >= 0:
            # bracket the crossing by halving with exact sub-steps from the bracket's start (x, t)
            width = h
            for k in range(1, levels + 1):
                width = 0.5 * width
                etd_step(t, x, width, m, c, A, PhiL[k], G1L[k], G2hL[k], N0, affine, xb, a, fa, Na, tmp, tmp2)
                event_functions(t + width, xb, m, c, gb, direction)
                if first_triggered(g0, gb, direction) < 0:
                    t = t + width  # not yet: the crossing is in the second half
                    n = _accept(t, x, xb, m, c, A, affine, f0, N0, tmp, g0, gb, buf_t, buf_x, n)
            # the reference locates it within the last bracket
            n, t, status, ev = advance(t, x, t + width, dt_ref, m, c, buf_t, buf_x, n, t_tol, True)
            if status == Status.EVENT:
                return n, t, Status.EVENT, ev
            # the reference does not cross in this bracket (it differs from the sub-steps by the
            # step error): carry on from there
            event_functions(t, x, m, c, g0, direction)
            _residual(t, x, m, c, A, f0, N0, tmp)
            continue
        t = t + h
        n = _accept(t, x, x1, m, c, A, affine, f0, N0, tmp, g0, g1, buf_t, buf_x, n)
        if x[X_RA] < x_lo or x[X_RA] > x_hi:
            return n, t, Status.RELINEARIZE, -1


@jit
def is_affine(m):
    """True where the model is exactly affine: the PZT train with the slider held (stick)."""
    return m[M_SOURCE] == 0.0 and m[M_SENSE] != 0.0 and m[M_CONTACT] == CONTACT_STICK


class LinearParts:
    """Cache of the linear part A and its exponential functions per mode and slider position."""

    _shared: dict = {}

    @classmethod
    def shared(cls, c) -> "LinearParts":
        """One cache per parameter set, shared by every simulator of this process."""
        parts = cls._shared.get(c)
        if parts is None:
            parts = cls._shared[c] = cls(c)
        return parts

    def __init__(self, c, bin_m: float = BIN_M) -> None:
        self.c = c
        self.bin_m = bin_m
        self._cache: dict[tuple, tuple[np.ndarray, ...]] = {}
        self.misses = 0
        self._unsaved = 0
        self._cache.update(_load_disk(c))

    def save(self) -> None:
        """Add this process's new entries to the on-disk cache (merged, written atomically)."""
        if self._unsaved:
            _save_disk(self.c, self._cache)
            self._unsaved = 0

    def key(self, m: np.ndarray, x_ra: float, h: float) -> tuple:
        affine = is_affine(m)
        b = 0 if affine else int(np.floor(x_ra / self.bin_m + 0.5))
        return (m[M_SOURCE], m[M_SENSE], m[M_CONTACT], m[M_PAWL], m[M_CLUTCH], m[M_BRAKE], m[M_SEATED], b, h, self.bin_m)

    def get(self, t: float, m: np.ndarray, x_ra: float, h: float):
        """(A, e^{hA}, h phi_1(hA), h phi_2(hA), x_lo, x_hi) for this mode and slider bin."""
        k = self.key(m, x_ra, h)
        hit = self._cache.get(k)
        if hit is None:
            self.misses += 1
            b = k[7]
            x_c = b * self.bin_m
            A = jacobian(t, m, self.c, x_c)
            n = N_STATE
            PhiL = np.empty((LEVELS + 1, n, n))
            G1L, G2hL = np.empty_like(PhiL), np.empty_like(PhiL)
            for lev in range(LEVELS + 1):
                hk = h / 2**lev
                M = np.zeros((3 * n, 3 * n))
                M[:n, :n] = A * hk
                M[:n, n : 2 * n] = np.eye(n)
                M[n : 2 * n, 2 * n :] = np.eye(n)
                E = scipy.linalg.expm(M)
                # stored transposed for _matvec
                PhiL[lev] = E[:n, :n].T  # e^{hA}
                G1L[lev] = (E[:n, n : 2 * n] * hk).T  # h phi_1(hA)
                G2hL[lev] = (E[:n, 2 * n :] * hk).T  # h phi_2(hA)
            if is_affine(m):
                lo, hi = -np.inf, np.inf
            else:
                lo, hi = x_c - self.bin_m, x_c + self.bin_m
            hit = (np.ascontiguousarray(A.T), PhiL, G1L, G2hL, lo, hi)
            self._cache[k] = hit
            self._unsaved += 1
        return hit


# --- the linear parts on disk -----------------------------------------------------------------
# Each entry costs six 60 x 60 matrix exponentials (several ms each here); an entry is a function
# of its key, the parameters and the kernel sources only, so processes share them through a file
# next to the numba cache: a new actuator process loads instead of recomputing.


def _disk_file(c) -> "Path":
    import hashlib
    from pathlib import Path

    from .._jit import _source_hash, cache_dir

    h = hashlib.sha256(repr((tuple(c), H_ACTIVE_S, H_QUIET_S, LEVELS, _source_hash())).encode()).hexdigest()[:16]
    return Path(cache_dir()) / f"linear-parts-{h}.pickle"


def _load_disk(c) -> dict:
    import pickle

    try:
        with open(_disk_file(c), "rb") as f:
            data = pickle.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError):
        return {}  # no cache yet, or a broken one: recompute


def _save_disk(c, entries: dict) -> None:
    import os
    import pickle

    path = _disk_file(c)
    merged = _load_disk(c)
    merged.update(entries)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        pickle.dump(merged, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def jacobian(t: float, m: np.ndarray, c, x_ra: float) -> np.ndarray:
    """Central-difference Jacobian of rhs in mode m at rest but for the slider at x_ra.

    The linearisation point is canonical, a function of the cache key only: the pawl tips and the
    hold anchored where the wheel, crank and first gear are at that point (no deflection), the
    bevel offset and the voltage zero.
    With the anchors of whatever state first asked, an entry depended on the history of the
    process, and a cache shared between processes would have changed results bit by bit.
    """
    from ..model.slider_crank import crank_kinematics

    x0 = np.zeros(N_STATE)
    x0[X_RA] = x_ra
    m = m.copy()
    m[M_ETA0] = x0[TH_G1]
    m[M_THRA0] = crank_kinematics(c, x_ra)[0]
    m[M_CLUTCH_B] = 0.0
    m[M_HOLD_TH1] = x0[TH_G1]  # the hold anchored where the first gear is: no deflection either
    m[M_V] = 0.0  # the drive is an affine input: it only moves the finite differences' round-off
    J = np.empty((N_STATE, N_STATE))
    fp, fm = np.empty(N_STATE), np.empty(N_STATE)
    for j in range(N_STATE):
        eps = 1e-9 if j >= 10 else 1e-6  # m or rad for positions, m/s or rad/s for velocities
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        rhs(t, xp, m, c, fp)
        rhs(t, xm, m, c, fm)
        J[:, j] = (fp - fm) / (2.0 * eps)
    return J


# --- the compiled loop: steps, events, transitions and the valve-event controller in one call ----



KEY_WIDTH = 9


@jit
def make_key(m, x_ra, bin_m, h_index, out):
    """Cache key of the linear part into out (int64[9]): discrete mode, slider bin, step kind."""
    affine = is_affine(m)
    b = 0 if affine else int(np.floor(x_ra / bin_m + 0.5))
    out[0] = np.int64(m[M_SOURCE])
    out[1] = np.int64(m[M_SENSE] + 1.0)
    out[2] = np.int64(m[M_CONTACT])
    out[3] = np.int64(m[M_PAWL] + 1.0)
    out[4] = np.int64(m[M_CLUTCH] + 1.0)
    out[5] = np.int64(m[M_BRAKE])
    out[6] = np.int64(m[M_SEATED])
    out[7] = np.int64(b)
    out[8] = np.int64(h_index)


@jit
def find_slot(keys, count, key):
    """Row of key in keys[:count], or -1 (a linear scan: a valve event uses a few dozen keys)."""
    for r in range(count):
        same = True
        for j in range(KEY_WIDTH):
            if keys[r, j] != key[j]:
                same = False
                break
        if same:
            return r
    return -1


@jit
def _log(ev_t, ev_k, ev_v, ne, t, k, v):
    ev_t[ne] = t
    ev_k[ne] = k
    ev_v[ne] = v
    return ne + 1


@jit
def run_valve_compiled(
    t, x, t_end, m, c, ctrl, dt_ref, t_tol, h_active, h_quiet, bin_m,
    keys, n_keys, A_all, Phi_all, G1_all, G2h_all, lohi_all,
    buf_t, buf_x, buf_u, n0, ev_t, ev_k, ev_v, ne0, max_events_per_ms,
):
    """Run the valve event (ctrl) from (t, x, m) to t_end entirely in compiled code.

    Returns (rows, events logged, t, status, key-needed flag) and stops early on a phase change,
    a missing linear part (the caller computes it and calls again), full buffers, a non-finite
    state or event chatter.
    """
    n = n0
    ne = ne0
    phase0 = ctrl[K_PHASE]
    sc = np.empty((10, N_STATE))
    se = np.empty((4, N_EVENT))
    key = np.empty(KEY_WIDTH, dtype=np.int64)
    ramp = True  # a run starts after a command or an event
    window_t = t
    window_n = 0
    while t < t_end:
        t_next = ctrl_next_time(ctrl)
        if t_next <= t:
            ramp = True
            if ctrl_on_time(t, x, m, c, ctrl):
                if ne >= ev_t.shape[0]:
                    return n, ne, t, Status.EVENTS_FULL
                ne = _log(ev_t, ev_k, ev_v, ne, t, E_ENGAGE, 0.0)
            if ctrl[K_PHASE] != phase0:
                return n, ne, t, Status.PHASE
            continue
        t_stop = min(t_end, t_next)
        affine = is_affine(m)
        # long exact steps where the model is affine (slider held), accuracy-limited ones elsewhere
        h_index = 1 if affine else 0
        h = h_quiet if h_index == 1 else h_active
        n_before = n
        if t + h > t_stop:
            n, t, status, ev = advance(t, x, t_stop, dt_ref, m, c, buf_t, buf_x, n, t_tol)
        else:
            make_key(m, x[X_RA], bin_m, h_index, key)
            slot = find_slot(keys, n_keys, key)
            if slot < 0:
                return n, ne, t, Status.NEED_KEY
            n, t, status, ev = advance_etd(
                t, x, t_stop, h, m, c, A_all[slot], Phi_all[slot], G1_all[slot], G2h_all[slot],
                lohi_all[slot, 0], lohi_all[slot, 1], buf_t, buf_x, n, t_tol, dt_ref, affine, sc, se, ramp,
            )
            ramp = False
            if status == Status.FINISH:
                n, t, status, ev = advance(t, x, t_stop, dt_ref, m, c, buf_t, buf_x, n, t_tol)
            elif status == Status.RELINEARIZE:
                status = Status.END
        for i in range(n_before, n):
            buf_u[i, 0] = m[M_V]
            buf_u[i, 1] = m[M_CLUTCH]
        for i in range(N_STATE):
            if not math.isfinite(x[i]):
                return n, ne, t, Status.INSTABLE
        if status == Status.BUFFER_FULL:
            return n, ne, t, Status.BUFFER_FULL
        if status != Status.EVENT:
            continue
        ramp = True
        if ne + 3 > ev_t.shape[0]:
            return n, ne, t, Status.EVENTS_FULL
        if ev == E_SWITCH or ev == E_LEVEL:
            value = x[X_V]
            engaged = 0.0
        else:
            value, engaged = apply_transition(ev, x, m, c)
        ne = _log(ev_t, ev_k, ev_v, ne, t, ev, value)
        if engaged != 0.0:
            ne = _log(ev_t, ev_k, ev_v, ne, t, E_ENGAGE, 0.0)
        if ev == E_SWITCH or ev == E_LEVEL or ev == E_IMPACT:
            if ctrl_on_event(t, x, m, c, ctrl, ev, value):
                ne = _log(ev_t, ev_k, ev_v, ne, t, E_ENGAGE, 0.0)
        window_n += 1
        if t - window_t > 1e-3:
            window_t = t
            window_n = 0
        elif window_n > max_events_per_ms:
            return n, ne, t, Status.ZENO
        if ctrl[K_PHASE] != phase0:
            return n, ne, t, Status.PHASE
    return n, ne, t, Status.END


class CompiledCache:
    """The linear parts in arrays the compiled loop can index, filled on demand from Python."""

    _shared: dict = {}

    @classmethod
    def shared(cls, c, h_active: float, h_quiet: float, bin_m: float) -> "CompiledCache":
        """One cache per parameter set and step/bin choice, shared by every simulator of the process."""
        k = (c, h_active, h_quiet, bin_m, LEVELS)
        cache = cls._shared.get(k)
        if cache is None:
            cache = cls._shared[k] = cls(c)
        return cache

    def __init__(self, c, capacity: int = 64) -> None:
        self.c = c
        self.count = 0
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        old = None if not hasattr(self, "A") else (self.A, self.Phi, self.G1, self.G2h, self.lohi, self.keys)
        self.A = np.zeros((capacity, N_STATE, N_STATE))
        self.Phi = np.zeros((capacity, LEVELS + 1, N_STATE, N_STATE))
        self.G1 = np.zeros_like(self.Phi)
        self.G2h = np.zeros_like(self.Phi)
        self.lohi = np.zeros((capacity, 2))
        self.keys = np.zeros((capacity, KEY_WIDTH), dtype=np.int64)
        if old is not None:
            k = self.count
            self.A[:k], self.Phi[:k], self.G1[:k], self.G2h[:k], self.lohi[:k], self.keys[:k] = (o[:k] for o in old)

    def add(self, t: float, m: np.ndarray, x_ra: float, h_active: float, h_quiet: float, bin_m: float) -> None:
        h_index = 1 if is_affine(m) else 0
        h = h_quiet if h_index == 1 else h_active
        key = np.empty(KEY_WIDTH, dtype=np.int64)
        make_key(m, x_ra, bin_m, h_index, key)
        if find_slot(self.keys, self.count, key) >= 0:
            return
        if self.count == self.A.shape[0]:
            self._alloc(2 * self.count)
        parts = LinearParts.shared(self.c)
        parts.bin_m = bin_m
        A, Phi, G1, G2h, lo, hi = parts.get(t, m, x_ra, h)
        k = self.count
        self.A[k], self.Phi[k], self.G1[k], self.G2h[k] = A, Phi, G1, G2h
        self.lohi[k] = (lo, hi)
        self.keys[k] = key
        self.count += 1
