"""The one place that decides how kernels are compiled.

``jit`` is numba's ``njit`` with the on-disk cache (a new process loads, not recompiles) and
without ``fastmath`` (results stay bit-reproducible across runs). ``NUMBA_DISABLE_JIT=1`` runs
the same kernels as plain Python, which is how they are debugged.

Numba keys a cached function on its own source file only: a kernel that calls a changed kernel
in another module would load stale machine code. So the cache lives in a folder named by a hash
of the kernel modules and every module of ours they import (:func:`_kernel_sources`); an edit
to one of them gives a fresh folder, while editing the orchestration modules keeps the cache. An explicit
``NUMBA_CACHE_DIR`` is respected (then clearing it after edits is the user's job). Each folder holds about 100 MB
(the kernels and the closed loop's linear parts): :func:`prune_stale_caches`, which every run calls, removes those of
other sources (an older checkout, an earlier version) that no run has used for :data:`STALE_CACHE_S`. Inside the
folder an entry is named by the kernel's place in the package tree (:class:`PackageTreeLocator`), not by numba's hash
of its absolute path: every clone or install of the same sources shares one compile.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
import re
import shutil
import time
from pathlib import Path

import numba
from numba import njit
from numba.core import caching as _caching

from camless.runtime import kernels as _shared_kernels
from camless.runtime.kernels import borrow, keep  # noqa: F401  (the kernels' borrowed views)


def _module_file(root: Path, dotted: str) -> Path | None:
    """The file of module ``valve_actuator.<dotted>`` (a module or a package's __init__), or None."""
    base = root.joinpath(*dotted.split(".")) if dotted else root
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _import_statements(tree: ast.AST):
    """Every import statement of a parsed module, at any nesting (in functions, classes, if/try blocks).

    Imports are statements and no expression holds a statement, so only the statement lists are
    walked, not every expression node (ast.walk): the same imports, found about 6x faster."""
    todo = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
            continue
        for _field, value in ast.iter_fields(node):
            if isinstance(value, list):
                todo.extend(v for v in value if isinstance(v, (ast.stmt, ast.excepthandler, ast.match_case)))


# (package name, importing module's package parts, source bytes) -> the dotted modules it names, below the
# package. A pure function of its key: an edited file has other bytes and is parsed again. Parsing is most of
# the hash's cost, and each module is reached twice in one hash (as a candidate kernel and as a dependency).
_IMPORTS_MEMO: dict[tuple[str, tuple[str, ...], bytes], frozenset[str]] = {}


def _imported_names(root_name: str, pkg: tuple[str, ...], source: bytes, filename: str) -> frozenset[str]:
    key = (root_name, pkg, source)
    if key in _IMPORTS_MEMO:
        return _IMPORTS_MEMO[key]
    targets: list[str] = []
    for node in _import_statements(ast.parse(source, filename=filename)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                up = pkg[: len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                if node.level - 1 > len(pkg):
                    continue  # above the package: not ours
                base = ".".join((*up, *(node.module.split(".") if node.module else ())))
            elif node.module and (node.module == root_name or node.module.startswith(root_name + ".")):
                base = node.module[len(root_name) + 1 :]
            else:
                continue
            targets.append(base)
            targets += [f"{base}.{a.name}" if base else a.name for a in node.names]  # `from pkg import module`
        else:
            targets += [a.name[len(root_name) + 1 :] for a in node.names if a.name.startswith(root_name + ".")]
    _IMPORTS_MEMO[key] = names = frozenset(targets)
    return names


def _imported_files(root: Path, path: Path) -> set[Path]:
    """Our modules that ``path`` imports, relatively (``from .x``, ``from ..y.z``, ``from . import w``)
    or absolutely (``valve_actuator.x.y``), at any depth of the package."""
    pkg = path.parent.relative_to(root).parts  # the importing module's package, below the root
    out: set[Path] = set()
    for dotted in _imported_names(root.name, pkg, path.read_bytes(), str(path)):
        f = _module_file(root, dotted)
        if f is not None:
            out.add(f)
    return out


def _kernel_sources(root: Path | None = None) -> list[Path]:
    """The kernel modules (they import ``jit`` from here) and every module of ours they import.

    Walks the whole package (sub-packages too) and follows relative and absolute imports, so an
    edit to any module a kernel depends on gives a fresh cache folder. ``root``: a copy of the
    package to look at instead of this one (tests).
    """
    root = root or Path(__file__).parent
    here = (root / "_jit.py").resolve()
    # a module that imports _jit names it in its text ("_jit" in every spelling of such an import), so only
    # those are parsed to look: the same modules, without parsing the 26 others
    kernels = [p for p in root.rglob("*.py") if p.resolve() != here and b"_jit" in p.read_bytes()
               and here in {f.resolve() for f in _imported_files(root, p)}]
    files = {root / "_jit.py"}
    todo = list(kernels)
    while todo:
        p = todo.pop()
        if p in files:
            continue
        files.add(p)
        todo += [dep for dep in _imported_files(root, p) if dep not in files]
    return sorted(files)


_THIS_HASH: list[str] = []  # the installed package's hash, computed once per process (it parses every module)
# The launcher hands the hash it computed to the processes it spawns (with NUMBA_CACHE_DIR): each
# actuator needs it for its linear-parts file and would otherwise parse the package again, a third
# of a CPU second for each of up to 16 processes starting at once. Nothing else sets it.
HASH_ENV = "CAMLESS_KERNEL_SOURCE_HASH"


def _source_hash(root: Path | None = None) -> str:
    if root is None:
        if not _THIS_HASH:
            _THIS_HASH.append(os.environ.get(HASH_ENV) or _source_hash(Path(__file__).parent))
        return _THIS_HASH[0]
    h = hashlib.sha256()
    for path in _kernel_sources(root):
        h.update(path.relative_to(root).as_posix().encode())  # the place too: a move is an edit
        h.update(path.read_bytes())
    h.update(Path(_shared_kernels.__file__).read_bytes())  # borrow's code is compiled into the kernels that call it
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

_TREE = Path(__file__).resolve().parents[1]  # the folder that holds our packages: a checkout, or site-packages
_OURS = frozenset({"camless", "engine", "scheduler", "valve_actuator"})


@functools.lru_cache(maxsize=None)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    """A file's bytes hashed, once per process and version of it (each kernel of a module asks for its file's)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class PackageTreeLocator(_caching.UserProvidedCacheLocator):
    """numba's locator for a cache directory, but a kernel's entry is named by its place in our package tree
    (``valve_actuator/solvers/fast``), not by a hash of its absolute path, and its freshness is the hash of its
    file's bytes, not the file's time: two checkouts, worktrees or installs of the same sources share one compile.

    That is safe because the folder is already named by the hash of every kernel module and what they import
    (:func:`_source_hash`): the same folder means the same sources, wherever they lie. numba's own locator would
    compile every copy again (each fresh clone and the installed wheel of the test suite: 35-80 s each here).
    """

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._cache_path = os.path.join(numba.config.CACHE_DIR, "tree", *Path(py_file).resolve().parent.relative_to(_TREE).parts)

    def get_source_stamp(self):
        st = os.stat(self._py_file)
        return _file_digest(self._py_file, st.st_mtime_ns, st.st_size)

    @classmethod
    def from_function(cls, py_func, py_file):
        try:
            rel = Path(py_file).resolve().relative_to(_TREE)
        except ValueError:
            return None  # not ours: numba's own locators
        if not rel.parts or rel.parts[0] not in _OURS or not numba.config.CACHE_DIR:
            return None
        return super().from_function(py_func, py_file)


# numba (0.68 and later) takes its locators from this setting, read when a kernel is decorated (the kernel modules
# import this one first); an older numba, or a user's own NUMBA_CACHE_LOCATOR_CLASSES, keeps numba's locators
if hasattr(numba.config, "CACHE_LOCATOR_CLASSES") and not os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
    numba.config.CACHE_LOCATOR_CLASSES = ",".join(
        [f"{__name__}.PackageTreeLocator", *(c.__name__ for c in getattr(getattr(_caching, "CacheImpl", None), "_locator_classes", ()))])

# Two weeks: a checkout or version not run for that long pays one compile (20-40 s) if it comes back; every source
# edit makes a new folder, so without a bound a developer's cache grows by about 100 MB an edit.
STALE_CACHE_S = 14 * 86400.0
USED_MARK = ".last-used"  # touched by every run that uses the folder (its mtime is the folder's last use)
_HASH_DIR = re.compile(r"[0-9a-f]{16}")


def _last_used(folder: Path) -> float:
    """When a run last used ``folder``: its mark's mtime, or (a folder from before the marks) the newest mtime of it
    and its subfolders (numba rewrites its index files and the linear parts add files there as they are used). The
    mark wins: a folder is named by the hash of sources that include this module, so whatever uses a marked folder
    marks it."""
    try:
        return (folder / USED_MARK).stat().st_mtime
    except OSError:
        pass
    times = [folder.stat().st_mtime]
    for sub in folder.iterdir():
        try:
            times.append(sub.stat().st_mtime)
        except OSError:
            pass  # removed meanwhile
    return max(times)


def prune_stale_caches(max_age_s: float = STALE_CACHE_S, now: float | None = None) -> list[Path]:
    """Mark this sources' cache folder used and remove its siblings (other sources' folders, named by their hash) that
    no run has used for ``max_age_s``; the folders removed. Nothing is touched under an explicit ``NUMBA_CACHE_DIR``."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return []
    current = cache_dir()
    current.mkdir(parents=True, exist_ok=True)
    (current / USED_MARK).touch()
    now = time.time() if now is None else now
    removed = []
    for folder in sorted(current.parent.iterdir()):
        if folder == current or not folder.is_dir() or not _HASH_DIR.fullmatch(folder.name):
            continue
        try:
            stale = now - _last_used(folder) > max_age_s
        except OSError:
            continue  # removed by another run meanwhile
        if stale:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed

jit = njit(cache=True, nogil=True, error_model="numpy")  # x/0 gives inf/nan like numpy, no raise: faster divisions
# For the small helpers of the hot loop that take many arrays, where the call itself (each array passed as
# its seven fields) costs about what the helper computes, numba's inline="always" was tried: the compiled
# loop ran 1.3-1.45x faster, but the first compile of every kernel took 130 s instead of 37 (warm_up into an
# empty cache, this machine), on every fresh machine, after every source edit, three times in the test
# suite (+5 min) and in an installed camless's first run. Not worth it: the helpers are plain kernels.
jit_inline = jit
