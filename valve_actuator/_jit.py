"""The one place that decides how kernels are compiled.

``jit`` is numba's ``njit`` with the on-disk cache (a new process loads, not recompiles) and
without ``fastmath`` (results stay bit-reproducible across runs). ``NUMBA_DISABLE_JIT=1`` runs
the same kernels as plain Python, which is how they are debugged.

Numba keys a cached function on its own source file only: a kernel that calls a changed kernel
in another module would load stale machine code. So the cache lives in a folder named by a hash
of the kernel modules and every module of ours they import (:func:`_kernel_sources`); an edit
to one of them gives a fresh folder, while editing the orchestration modules keeps the cache. An explicit
``NUMBA_CACHE_DIR`` is respected (then clearing it after edits is the user's job).
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import numba
from numba import njit


def _kernel_sources() -> list[Path]:
    """The kernel modules (they import ``jit`` from here) and every module of ours they import."""
    here = Path(__file__).parent
    files = {here / "_jit.py"}
    todo = [p for p in here.glob("*.py") if b"from ._jit import jit" in p.read_bytes()]
    while todo:
        p = todo.pop()
        if p in files:
            continue
        files.add(p)
        for name in re.findall(rb"^from \.(\w+) import", p.read_bytes(), flags=re.M):
            dep = here / f"{name.decode()}.py"
            if dep.exists() and dep not in files:
                todo.append(dep)
    return sorted(files)


def _source_hash() -> str:
    h = hashlib.sha256()
    for path in _kernel_sources():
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
