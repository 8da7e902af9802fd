"""The linear parts of the fast solver: A and its exponential functions per mode and slider bin, cached.

In memory per process (:class:`LinearParts`) and on disk, next to the numba cache, for the next processes.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..._jit import jit
from ...model.state import CONTACT_STICK, M_BRAKE, M_CLUTCH, M_CONTACT, M_GAS_N, M_PAWL, M_SEATED, M_SENSE, M_SOURCE, N_STATE
from .etd import H_ACTIVE_S, H_QUIET_S, LEVELS
from .jacobian import jacobian

BIN_M = 0.25e-3  # m, slider travel after which the linear part is re-evaluated


@jit
def is_affine(m):
    """True where the model is exactly affine: the PZT train with the slider held (stick)."""
    return m[M_SOURCE] == 0.0 and m[M_SENSE] != 0.0 and m[M_CONTACT] == CONTACT_STICK


@jit
def is_autonomous_affine(m):
    """Affine with a remainder N that is also constant in time, so that the exponential step alone is
    exact: not while a gas force (a function of time) acts on an unseated valve. The cache key keeps
    using :func:`is_affine` (the linear part is the same either way); only the step's correction differs."""
    return is_affine(m) and (m[M_SEATED] != 0.0 or m[M_GAS_N] < 2.0)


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
        self.misses = 0  # entries computed here (in neither this process's memory nor the store on disk)
        self._dir = None  # the store's folder, found at the first lookup

    def key(self, m: np.ndarray, x_ra: float, h: float) -> tuple:
        affine = is_affine(m)
        b = 0 if affine else int(np.floor(x_ra / self.bin_m + 0.5))
        return (m[M_SOURCE], m[M_SENSE], m[M_CONTACT], m[M_PAWL], m[M_CLUTCH], m[M_BRAKE], m[M_SEATED], b, h, self.bin_m)

    def get(self, t: float, m: np.ndarray, x_ra: float, h: float):
        """(A, e^{hA}, h phi_1(hA), h phi_2(hA), x_lo, x_hi) for this mode and slider bin."""
        k = self.key(m, x_ra, h)
        hit = self._cache.get(k)
        if hit is None:
            if self._dir is None:
                self._dir = _disk_dir(self.c)
            hit = _read(self._dir, k)
            if hit is None:
                hit = self._compute(t, m, k, h)
                _write(self._dir, k, hit)
            self._cache[k] = hit
        return hit

    def _compute(self, t: float, m: np.ndarray, k: tuple, h: float):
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
        return (np.ascontiguousarray(A.T), PhiL, G1L, G2hL, lo, hi)


# --- the linear parts on disk -----------------------------------------------------------------
# Each entry costs six 60 x 60 matrix exponentials (several ms each here); an entry is a function
# of its key, the parameters and the kernel sources only, so processes share them through a folder
# next to the numba cache: one file per entry, read when a process first meets its key and written
# (atomically) by the process that computed it. A process reads the few dozen entries its valve meets,
# not the whole store: one file of every entry (1480 after a test suite, 90 MB) had cost each actuator
# 0.2-0.3 CPU seconds and 90 MB of memory to load at its start, and was rewritten whole by each
# process that added to it.

_N = N_STATE * N_STATE
_ENTRY_FLOATS = _N * (1 + 3 * (LEVELS + 1)) + 2  # A^T, then e^{hA}, h phi_1 and h phi_2 at every level, x_lo, x_hi


def cache_folder_and_hash() -> tuple["Path", str]:
    """The compiled kernels' cache folder and their sources' hash, for other files cached beside them (a module that
    imported the jit module itself would count as a kernel module, and its imports as kernel sources)."""
    from pathlib import Path

    from ..._jit import _source_hash, cache_dir

    return Path(cache_dir()), _source_hash()


def _disk_dir(c) -> "Path":
    import hashlib
    from pathlib import Path

    from ..._jit import _source_hash, cache_dir

    h = hashlib.sha256(repr((tuple(c), H_ACTIVE_S, H_QUIET_S, LEVELS, _source_hash())).encode()).hexdigest()[:16]
    return Path(cache_dir()) / f"linear-parts-{h}"


def _entry_file(folder, k: tuple):
    import hashlib

    name = hashlib.sha256(repr(tuple(float(v) for v in k)).encode()).hexdigest()[:32]
    return folder / f"{name}.f64"


def _read(folder, k: tuple):
    """The entry of key ``k`` from the store, or None (not there, or not whole: then it is computed again)."""
    try:
        flat = np.fromfile(_entry_file(folder, k), dtype=np.float64)
    except OSError:
        return None
    if flat.size != _ENTRY_FLOATS:
        return None
    n, lev = N_STATE, LEVELS + 1
    A_T = flat[:_N].reshape(n, n)
    PhiL, G1L, G2hL = (flat[_N * (1 + i * lev) : _N * (1 + (i + 1) * lev)].reshape(lev, n, n) for i in range(3))
    return (A_T, PhiL, G1L, G2hL, float(flat[-2]), float(flat[-1]))


def _write(folder, k: tuple, entry) -> None:
    import os

    A_T, PhiL, G1L, G2hL, lo, hi = entry
    flat = np.concatenate([A_T.ravel(), PhiL.ravel(), G1L.ravel(), G2hL.ravel(), [lo, hi]])
    path = _entry_file(folder, k)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        flat.tofile(tmp)
        os.replace(tmp, path)  # a reader finds the whole entry or none; two writers of a key write the same bytes
    except OSError:
        pass  # a read-only or full cache folder: the entry stays in this process's memory
