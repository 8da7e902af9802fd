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


def cache_folder_and_hash() -> tuple["Path", str]:
    """The compiled kernels' cache folder and their sources' hash, for other files cached beside them (a module that
    imported the jit module itself would count as a kernel module, and its imports as kernel sources)."""
    from pathlib import Path

    from ..._jit import _source_hash, cache_dir

    return Path(cache_dir()), _source_hash()


def _disk_file(c) -> "Path":
    import hashlib
    from pathlib import Path

    from ..._jit import _source_hash, cache_dir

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

