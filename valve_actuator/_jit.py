"""The one place that decides how kernels are compiled.

``jit`` is numba's ``njit`` with the on-disk cache (a new process loads, not recompiles) and
without ``fastmath`` (results stay bit-reproducible across runs). ``NUMBA_DISABLE_JIT=1`` runs
the same kernels as plain Python, which is how they are debugged.
"""

from numba import njit

jit = njit(cache=True, nogil=True)
