"""The compiled loop of the fast solver: steps, events, transitions and the valve-event controller in one call.

The controller's rules (:mod:`valve_actuator.control.rules`) are compiled into this loop, so a whole
valve event runs without returning to Python but for a missing linear part (:class:`CompiledCache`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..._jit import borrow, jit, keep
from ...control.rules import K_CL, K_PHASE, K_QUIET, K_RAMP, ctrl_next_time, ctrl_on_event, ctrl_on_time
from ...model.state import E_ENGAGE, E_IMPACT, E_LEVEL, E_SWITCH, M_BRAKE, M_CLUTCH, M_CONTACT, M_GAS_F, M_PAWL, M_SEATED, M_SENSE, M_SOURCE, M_V, N_EVENT, N_STATE, X_RA, X_V
from ...model.transitions import apply_transition
from ..rk4 import advance
from ..status import Status
from .etd import LEVELS, advance_etd_given, sparse_columns
from .linear_parts import LinearParts, is_affine, is_autonomous_affine

KEY_WIDTH = 9
BRAKE_KEY_STEPS = 64  # brake levels are multiples of 1/64 of the full coil current (the controller quantises them)


# --- the compiled loop's arguments, as records (numba passes NamedTuples of scalars and arrays by value)


class StepSettings(NamedTuple):
    """How the compiled loop steps: the reference RK4 and the ETD steps, the slider bin, the chatter guard."""

    dt_ref: float  # s, reference RK4 step (event location, last slivers)
    t_tol: float  # s, event location tolerance
    h_active: float  # s, ETD step while a pawl drives
    h_quiet: float  # s, ETD step in affine modes
    bin_m: float  # m, slider bin of a linear part
    max_events_per_ms: int  # more events than this within 1 ms of model time is chatter (status ZENO)


class LinearTable(NamedTuple):
    """The linear parts known so far (rows [:count] of :class:`CompiledCache`'s arrays)."""

    keys: np.ndarray  # int64[capacity, KEY_WIDTH]
    count: int
    A: np.ndarray  # [capacity, N_STATE, N_STATE], transposed
    Phi: np.ndarray  # [capacity, LEVELS + 1, N_STATE, N_STATE], e^{hA} per level, transposed
    G1: np.ndarray  # h phi_1(hA)
    G2h: np.ndarray  # h phi_2(hA)
    lohi: np.ndarray  # [capacity, 2], slider range of each entry
    index: np.ndarray  # int64[4 capacity]: an open-addressing hash of the keys (row, or -1 where empty)


class Samples(NamedTuple):
    """Output rows: time, state and the inputs (voltage, clutch, brake level) held during the step ending there."""

    t: np.ndarray  # [cap]
    x: np.ndarray  # [cap, N_STATE]
    u: np.ndarray  # [cap, 3]


class EventLog(NamedTuple):
    """Located events: time, index into EVENT_NAMES, and the value each carried."""

    t: np.ndarray  # [cap]
    k: np.ndarray  # int64[cap]
    v: np.ndarray  # [cap]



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
    out[5] = np.int64(np.floor(m[M_BRAKE] * BRAKE_KEY_STEPS + 0.5))  # brake coil current, quantised
    out[6] = np.int64(m[M_SEATED])
    out[7] = np.int64(b)
    out[8] = np.int64(h_index)


@jit
def _key_hash(key):
    """FNV-1a over the key's fields (each far below 2^40 in magnitude)."""
    h = np.uint64(14695981039346656037)
    for j in range(KEY_WIDTH):
        h = (h ^ np.uint64(key[j] & 0xFFFFFFFFFF)) * np.uint64(1099511628211)
    return h


@jit
def find_slot(keys, index, key):
    """Row of key in keys, or -1: a hash lookup (the closed loop's brake levels make a table of a few hundred
    keys, which a linear scan at every step made a third of the step's cost). ``index`` has more slots than
    keys, so the probe meets an empty slot and ends."""
    mask = np.int64(index.shape[0] - 1)
    h = np.int64(_key_hash(key) & np.uint64(mask))
    for _ in range(index.shape[0]):
        r = index[h]
        if r < 0:
            return -1
        same = True
        for j in range(KEY_WIDTH):
            if keys[r, j] != key[j]:
                same = False
                break
        if same:
            return r
        h = (h + np.int64(1)) & mask
    return -1


@jit
def _index_insert(index, key, row):
    mask = np.int64(index.shape[0] - 1)
    h = np.int64(_key_hash(key) & np.uint64(mask))
    while index[h] >= 0:
        h = (h + np.int64(1)) & mask
    index[h] = row


@jit
def _log(ev_t, ev_k, ev_v, ne, t, k, v):
    ev_t[ne] = t
    ev_k[ne] = k
    ev_v[ne] = v
    return ne + 1


@jit
def _same(a, b, k):
    """a[:k] and b[:k] hold the same numbers (a nan matches a nan: unused slots of the mode are nan)."""
    for i in range(k):
        if a[i] != b[i] and not (a[i] != a[i] and b[i] != b[i]):
            return False
    return True


@jit
def run_valve_compiled(t, x, t_end, m, c, ctrl, settings, table, samples, n0, log, ne0):
    """Run the valve event (ctrl) from (t, x, m) to t_end entirely in compiled code.

    ``settings`` is a :class:`StepSettings`, ``table`` the :class:`LinearTable` of the known linear
    parts, ``samples`` and ``log`` the output buffers (:class:`Samples`, :class:`EventLog`), filled
    from rows n0 and ne0 on.
    ``c`` is the constants as a one-row structured array (``Simulator._c_record``): its row, a record, reaches
    every kernel below as a pointer, where the Consts NamedTuple went as 45 floats copied at each call.
    Returns (rows, events logged, t, status) and stops early on a phase change, a missing linear
    part (status NEED_KEY: the caller computes it and calls again), full buffers, a non-finite state
    or event chatter.

    The closed loop's sensor samples are scheduled stops every 50 us (docs/model.md section 9c, "the
    closed loop"): there a gap shorter than one step is taken by the exact binary sub-steps and an RK4
    sliver, as the last partial step of any stretch, instead of by the reference RK4 all along, and a
    sample that changed nothing goes on with the stretch as if it had not stopped. A controller whose
    ``ctrl[K_RAMP]`` is not nan (the closed loop's) has its step ramp carried across the returns to
    Python, so its results do not depend on what the table held. The open loop keeps its steps.
    """
    dt_ref, t_tol, h_active, h_quiet, bin_m, max_events_per_ms = settings
    # every array below is a borrowed view (camless.runtime.kernels.borrow): the helpers take a dozen arrays each, and numba's
    # reference counting of them was a third to a half of the loop's time. The caller holds the arguments;
    # the scratch's owners are kept to the end (keep, below).
    x, m, ctrl = borrow(x), borrow(m), borrow(ctrl)
    c = c[0]
    keys, n_keys, A_all, Phi_all, G1_all, G2h_all, lohi_all, index = table
    keys, A_all, Phi_all, G1_all, G2h_all = borrow(keys), borrow(A_all), borrow(Phi_all), borrow(G1_all), borrow(G2h_all)
    lohi_all, index = borrow(lohi_all), borrow(index)
    buf_t, buf_x, buf_u = samples
    buf_t, buf_x, buf_u = borrow(buf_t), borrow(buf_x), borrow(buf_u)
    ev_t, ev_k, ev_v = log
    ev_t, ev_k, ev_v = borrow(ev_t), borrow(ev_k), borrow(ev_v)
    n = n0
    ne = ne0
    phase0 = ctrl[K_PHASE]
    sc_own, se_own, key_own = np.empty((10, N_STATE)), np.empty((4, N_EVENT)), np.empty(KEY_WIDTH, dtype=np.int64)
    sc, se, key = borrow(sc_own), borrow(se_own), borrow(key_own)
    # scratch of the stretches, allocated once per call: a closed loop's samples end a stretch every 50 us.
    # A's nonzeros are listed again only when the linear part changes (they are a function of A alone).
    spi_own, spj_own, spv_own = np.empty(N_STATE * N_STATE, np.int64), np.empty(N_STATE * N_STATE, np.int64), np.empty(N_STATE * N_STATE)
    sp_i, sp_j, sp_v = borrow(spi_own), borrow(spj_own), borrow(spv_own)
    sp_slot = -1
    nnz = 0
    gcache_own, gvalid_own, memo_own = np.empty((LEVELS + 1, N_STATE)), np.zeros(LEVELS + 1, np.bool_), np.full(5, np.nan)
    gcache, gvalid, memo = borrow(gcache_own), borrow(gvalid_own), borrow(memo_own)
    closed_loop = ctrl[K_CL] == 1.0
    # where the last stretch ended on an exact step (the closed loop only): its time, linear part, mode and state
    t_carry = math.nan
    slot_carry = -1
    # (the mode's slots before the gas force's knots: those are the core's input, set between runs only)
    mc_own, xc_own = np.empty(M_GAS_F), np.empty(N_STATE)
    m_carry, x_carry = borrow(mc_own), borrow(xc_own)
    # a run starts after a command or an event; a controller that keeps the ramp (K_RAMP not nan: the closed
    # loop's, and its core's idle one) says where its steps are, so that a return to Python changes nothing
    keeps_ramp = ctrl[K_RAMP] == ctrl[K_RAMP]
    ramp = ctrl[K_RAMP] != 0.0 if keeps_ramp else True
    window_t = t
    window_n = 0
    out = Status.END
    while t < t_end:
        t_next = ctrl_next_time(ctrl)
        if t_next <= t:
            engaged_now = ctrl_on_time(t, x, m, c, ctrl)
            if ctrl[K_QUIET] != 1.0:  # a mere brake level change (a sample of the closed loop) keeps the step ramp
                ramp = True
            if engaged_now:
                if ne >= ev_t.shape[0]:
                    out = Status.EVENTS_FULL
                    break
                ne = _log(ev_t, ev_k, ev_v, ne, t, E_ENGAGE, 0.0)
            if ctrl[K_PHASE] != phase0:
                out = Status.PHASE
                break
            continue
        t_stop = min(t_end, t_next)
        affine = is_affine(m)
        # long exact steps where the model is affine (slider held), accuracy-limited ones elsewhere
        h_index = 1 if affine else 0
        h = h_quiet if h_index == 1 else h_active
        n_before = n
        if t + h > t_stop and not closed_loop:
            n, t, status, ev = advance(t, x, t_stop, dt_ref, m, c, buf_t, buf_x, n, t_tol)
        else:
            make_key(m, x[X_RA], bin_m, h_index, key)
            slot = find_slot(keys, index, key)
            if slot < 0:
                out = Status.NEED_KEY
                break
            if slot != sp_slot:
                nnz = sparse_columns(A_all[slot], sp_i, sp_j, sp_v)
                sp_slot = slot
            # a sensor sample that changed nothing (the hold, a brake level that stayed) does not restart the stretch
            carry = t == t_carry and slot == slot_carry and not ramp and _same(m, m_carry, M_GAS_F) and _same(x, x_carry, N_STATE)
            n, t, status, ev = advance_etd_given(
                t, x, t_stop, h, m, c, nnz, sp_i, sp_j, sp_v, Phi_all[slot], G1_all[slot], G2h_all[slot],
                lohi_all[slot, 0], lohi_all[slot, 1], buf_t, buf_x, n, t_tol, dt_ref, is_autonomous_affine(m), sc, se, ramp,
                gcache, gvalid, memo, carry,
            )
            ramp = False
            t_carry = math.nan
            if status == Status.FINISH:
                if closed_loop and t < t_stop and t_stop - t <= 1e-6 * h:
                    # two steps from one sample land on the next but for the round-off of the sum (the
                    # sensor's clock is t_open + k T_s): the stop is taken as reached, as a step that passes
                    # it by up to 1e-6 h is (advance_etd_given), instead of an RK4 step of 1e-19 s
                    t = t_stop
                    if n > n_before:
                        buf_t[n - 1] = t  # the row of that state
                if t < t_stop:
                    n, t, status, ev = advance(t, x, t_stop, dt_ref, m, c, buf_t, buf_x, n, t_tol)
                else:  # the steps landed on t_stop (or a round-off past it): nothing is left for the reference
                    status = Status.END
                    if closed_loop:
                        t_carry, slot_carry = t, slot
                        m_carry[:] = m[:M_GAS_F]
                        x_carry[:] = x
            elif status == Status.RELINEARIZE:
                status = Status.END
        for i in range(n_before, n):
            buf_u[i, 0] = m[M_V]
            buf_u[i, 1] = m[M_CLUTCH]
            buf_u[i, 2] = m[M_BRAKE]
        finite = True
        for i in range(N_STATE):
            if not math.isfinite(x[i]):
                finite = False
        if not finite:
            out = Status.INSTABLE
            break
        if status == Status.BUFFER_FULL:
            out = Status.BUFFER_FULL
            break
        if status != Status.EVENT:
            continue
        ramp = True
        if ne + 3 > ev_t.shape[0]:
            out = Status.EVENTS_FULL
            break
        if ev == E_SWITCH or ev == E_LEVEL:
            value = x[X_V]
            engaged = 0.0
        else:
            value, engaged = apply_transition(ev, x, m, c, t)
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
            out = Status.ZENO
            break
        if ctrl[K_PHASE] != phase0:
            out = Status.PHASE
            break
    if keeps_ramp:
        ctrl[K_RAMP] = 1.0 if ramp else 0.0
    keep(sc_own, se_own, key_own, spi_own, spj_own, spv_own, gcache_own, gvalid_own, memo_own, mc_own, xc_own)
    return n, ne, t, out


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

    def copy(self) -> "CompiledCache":
        """An independent table with the same entries (a simulator that must not see others' additions)."""
        new = CompiledCache.__new__(CompiledCache)
        new.c, new.count = self.c, self.count
        new.A, new.Phi, new.G1, new.G2h = self.A.copy(), self.Phi.copy(), self.G1.copy(), self.G2h.copy()
        new.lohi, new.keys, new.index = self.lohi.copy(), self.keys.copy(), self.index.copy()
        return new

    def _alloc(self, capacity: int) -> None:
        old = None if not hasattr(self, "A") else (self.A, self.Phi, self.G1, self.G2h, self.lohi, self.keys)
        self.A = np.zeros((capacity, N_STATE, N_STATE))
        self.Phi = np.zeros((capacity, LEVELS + 1, N_STATE, N_STATE))
        self.G1 = np.zeros_like(self.Phi)
        self.G2h = np.zeros_like(self.Phi)
        self.lohi = np.zeros((capacity, 2))
        self.keys = np.zeros((capacity, KEY_WIDTH), dtype=np.int64)
        self.index = np.full(4 * capacity, -1, dtype=np.int64)  # capacity is a power of two: so is this
        if old is not None:
            k = self.count
            self.A[:k], self.Phi[:k], self.G1[:k], self.G2h[:k], self.lohi[:k], self.keys[:k] = (o[:k] for o in old)
            for r in range(k):
                _index_insert(self.index, self.keys[r], r)

    def add(self, t: float, m: np.ndarray, x_ra: float, h_active: float, h_quiet: float, bin_m: float) -> None:
        h_index = 1 if is_affine(m) else 0
        h = h_quiet if h_index == 1 else h_active
        key = np.empty(KEY_WIDTH, dtype=np.int64)
        make_key(m, x_ra, bin_m, h_index, key)
        if find_slot(self.keys, self.index, key) >= 0:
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
        _index_insert(self.index, key, k)
        self.count += 1

    def table(self) -> LinearTable:
        """The known entries as the compiled loop takes them (the arrays may be reallocated by add)."""
        return LinearTable(self.keys, self.count, self.A, self.Phi, self.G1, self.G2h, self.lohi, self.index)

