"""The one place that decides how kernels are compiled.

``jit`` is numba's ``njit`` with the on-disk cache (a new process loads, not recompiles) and
without ``fastmath`` (results stay bit-reproducible across runs). ``NUMBA_DISABLE_JIT=1`` runs
the same kernels as plain Python, which is how they are debugged.

Numba keys a cached function on its own source file only: a kernel that calls a changed kernel
in another module would load stale machine code. So the cache lives in a folder named by a hash
of every source file of this package but the orchestration modules that no kernel reads
(:data:`_NOT_READ_BY_KERNELS`); any edit to the others gives a fresh folder. An explicit
``NUMBA_CACHE_DIR`` is respected (then clearing it after edits is the user's job).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba
from numba import njit


# modules that only drive kernels: no kernel imports a function or constant from them
_NOT_READ_BY_KERNELS = frozenset({"core.py", "study.py", "figures.py", "design.py", "numpy_rk4.py", "__init__.py"})


def _source_hash() -> str:
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if path.name not in _NOT_READ_BY_KERNELS:
            h.update(path.name.encode())
            h.update(path.read_bytes())
    h.update(numba.__version__.encode())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where compiled kernels are cached for the current sources."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "camless" / "numba" / _source_hash()


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(cache_dir())

jit = njit(cache=True, nogil=True, error_model="numpy")  # x/0 gives inf/nan like numpy, no raise: faster divisions
