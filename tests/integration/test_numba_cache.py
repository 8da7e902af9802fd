"""The on-disk numba cache works: a second process loads every kernel it needs, compiles none.

Two fresh processes share a temporary NUMBA_CACHE_DIR (valve_actuator/_jit.py respects an
explicit one, so the test neither depends on nor pollutes the user's cache): the first compiles
and writes the cache, the second runs the same short fast-solver work and must find everything in
it. Evidence: numba's per-dispatcher statistics (``Dispatcher.stats``: cache_path and the
Counters cache_hits / cache_misses keyed by signature, numba 0.68), summed over every kernel of
the package. A kernel that is only called from inside another compiled kernel is not dispatched
at all in the second process (its code is inside its caller's cached library), so it shows
neither hits nor misses there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]

# The child: import, then the work, timed; then the stats of every dispatcher of the package.
# Work: one short valve event with the fast solver (the compiled loop, fast.event_loop.run_valve_compiled;
# the first call's end is "the first step"), then a short square-wave run with the fast solver
# (the Python loop: fast.etd.advance_etd and rk4.advance called from Python).
PROBE = r"""
import json, sys, time
t_start = time.time()
import numba
from numba.core import event as nb_event
from numba.core.dispatcher import Dispatcher
with nb_event.install_recorder("numba:compile") as recorder:  # every compilation, numba's own too
    from valve_actuator.control.drive import SquareWave, ValveCommand, simulate_valve_event
    from valve_actuator.control.hybrid import Simulator
    from valve_actuator.model.parameters import load_parameters
    t_import = time.time()
    params = load_parameters()
    first = simulate_valve_event(ValveCommand(10e-3, 0.0, 5e-3), 1e-4, params=params, solver="fast")
    t_first = time.time()
    event = simulate_valve_event(ValveCommand(10e-3, 0.0, 5e-3), 20e-3, params=params, solver="fast")
    Simulator(params, solver="fast").run(1e-3, SquareWave(1000.0))
    t_done = time.time()
compiles, depth, t_open = [], 0, 0.0  # outermost compilations: (module.function, seconds)
for t, ev in recorder.buffer:
    if ev.is_start:
        if depth == 0:
            t_open, f = t, ev.data["dispatcher"].py_func
            name = f"{f.__module__}.{f.__qualname__}"
        depth += 1
    else:
        depth -= 1
        if depth == 0:
            compiles.append((name, t - t_open))
stats = {}
for name, mod in list(sys.modules.items()):
    if not name.startswith("valve_actuator"):
        continue
    for attr, obj in vars(mod).items():
        if isinstance(obj, Dispatcher) and obj.__module__ == name:
            s = obj.stats
            stats[f"{name}.{attr}"] = {
                "hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()), "path": str(s.cache_path),
            }
print(json.dumps({
    "t_start": t_start, "t_import": t_import, "t_first": t_first, "t_done": t_done,
    "rows_first": int(first.trajectory.t_s.size), "seated": bool(event.t_seated_s < 20e-3),
    "numba": numba.__version__, "stats": stats, "compiles": compiles,
    "package": sys.modules["valve_actuator"].__file__,
}))
"""

# Every kernel the work above reaches from Python; each must be loaded (hit) in the second process.
DISPATCHED_FROM_PYTHON = (
    "valve_actuator.solvers.fast.event_loop.run_valve_compiled",  # the compiled valve-event loop
    "valve_actuator.solvers.fast.etd.advance_etd",  # the Python loop's fast steps
    "valve_actuator.solvers.rk4.advance",  # the reference RK4 finishing a stretch (Python loop)
    "valve_actuator.model.rhs.rhs",  # the Jacobian of each new mode (fast.jacobian.jacobian, from Python)
)


def _run_probe(cache_dir: Path, script: Path, timeout_s: float, tree: Path = ROOT) -> tuple[dict, float]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "NUMBA_DISABLE_JIT": "0"}
    if tree != ROOT:  # the packages of that tree, ahead of this checkout's editable install
        env["PYTHONPATH"] = str(tree)
    t_launch = time.time()
    # -W error: a numba warning that a kernel cannot be cached must fail the test, not scroll by
    proc = subprocess.run(
        [sys.executable, "-W", "error", str(script)], capture_output=True, text=True, timeout=timeout_s, cwd=tree, env=env
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, t_launch


@pytest.fixture(scope="module")
def probes(tmp_path_factory) -> tuple[dict, dict, Path, dict]:
    tmp = tmp_path_factory.mktemp("numba_cache")
    cache_dir = tmp / "cache"
    cache_dir.mkdir()
    script = tmp / "probe.py"
    script.write_text(PROBE)
    # 600 s / 180 s: a cold compile of the package's kernels takes ~20-60 s on 2 cores, a warm
    # process a few seconds; the bounds only stop a hung child
    cold, t0 = _run_probe(cache_dir, script, 600)
    # the cold process wrote the linear parts it computed beside the kernels (solvers/fast/linear_parts.py); without
    # them the warm one computes them again, so that the Jacobian's rhs is dispatched from Python there too and must load
    stores = list(cache_dir.rglob("linear-parts-*"))
    assert stores and all(any(d.iterdir()) for d in stores), stores
    for d in stores:
        shutil.rmtree(d)
    warm, t1 = _run_probe(cache_dir, script, 180)
    # the same sources at another place (another clone, worktree or install): the same cache, nothing compiled;
    # without the linear parts again, so that the Jacobian's rhs is dispatched from Python there too
    for d in cache_dir.rglob("linear-parts-*"):
        shutil.rmtree(d)
    elsewhere = tmp / "elsewhere"
    for pkg in ("camless", "engine", "scheduler", "valve_actuator"):
        shutil.copytree(ROOT / pkg, elsewhere / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    moved, _ = _run_probe(cache_dir, script, 180, tree=elsewhere)
    assert Path(moved["package"]).resolve().is_relative_to(elsewhere.resolve()), moved["package"]
    for out, t_launch, label in ((cold, t0, "cold"), (warm, t1, "warm")):
        print(
            f"{label}: process start -> imported {out['t_import'] - t_launch:.2f} s, -> first fast step done "
            f"{out['t_first'] - t_launch:.2f} s, -> all work done {out['t_done'] - t_launch:.2f} s"
        )
    return cold, warm, cache_dir, moved


def test_first_process_compiles_into_the_given_cache_dir(probes):
    cold, _warm, cache_dir, _moved = probes
    stats = cold["stats"]
    assert cold["rows_first"] > 0 and cold["seated"]  # the work ran: the event opened, closed and seated
    assert sum(s["misses"] for s in stats.values()) > 0  # an empty cache: it compiled
    for name in DISPATCHED_FROM_PYTHON:
        assert stats[name]["misses"] >= 1, name
        assert Path(stats[name]["path"]).resolve().is_relative_to(cache_dir.resolve()), stats[name]["path"]
    assert list(cache_dir.rglob("*.nbi")) and list(cache_dir.rglob("*.nbc"))  # index and machine code written


def _assert_loaded_and_nothing_compiled(out: dict, cache_dir: Path, who: str) -> None:
    stats = out["stats"]
    compiled = {name: s["misses"] for name, s in stats.items() if s["misses"]}
    assert not compiled, f"{who} compiled again despite a warm cache: {compiled}"
    for name in DISPATCHED_FROM_PYTHON:
        assert stats[name]["hits"] >= 1, f"{name} was not loaded from the cache: {stats[name]}"
        assert Path(stats[name]["path"]).resolve().is_relative_to(cache_dir.resolve()), stats[name]["path"]
    # numba's compile events say the same for every function of the package, dispatched or not
    ours = [(name, sec) for name, sec in out["compiles"] if name.startswith("valve_actuator")]
    assert not ours, f"package functions compiled in {who} despite a warm cache: {ours}"


def test_second_process_loads_everything_and_compiles_nothing(probes):
    _cold, warm, cache_dir, _moved = probes
    _assert_loaded_and_nothing_compiled(warm, cache_dir, "the second process")
    loaded = sorted(name for name, s in warm["stats"].items() if s["hits"])
    print(f"warm process loaded {len(loaded)} kernels from the cache: {', '.join(loaded)}")
    # reported: what numba still compiles in a warm process (its own helpers, e.g. numba.typed.Dict's
    # methods called from Python, which no on-disk cache covers)
    others: dict[str, float] = {}
    for name, sec in warm["compiles"]:
        others[name] = others.get(name, 0.0) + sec
    print(
        f"warm process still compiled {len(warm['compiles'])} numba-internal functions, {sum(others.values()):.2f} s: "
        + ", ".join(f"{n} {sec:.2f} s" for n, sec in sorted(others.items(), key=lambda kv: -kv[1]))
    )


def test_a_copy_of_the_sources_elsewhere_loads_the_same_cache(probes):
    """numba names a cache entry by the kernel file's absolute path: each clone compiled again (35-80 s) until
    valve_actuator._jit.PackageTreeLocator named it by its place in the package tree and its file's bytes."""
    _cold, _warm, cache_dir, moved = probes
    _assert_loaded_and_nothing_compiled(moved, cache_dir, "the copy")


def test_report_time_to_first_step(probes):
    cold, warm, _, _ = probes
    # reported, not asserted tightly: it is machine- and load-dependent. The one bound: a warm start
    # must be faster than a cold one (or the cache saved nothing).
    cold_s, warm_s = cold["t_first"] - cold["t_start"], warm["t_first"] - warm["t_start"]
    print(f"import to first fast step: cold {cold_s:.2f} s, warm {warm_s:.2f} s")
    assert warm_s < cold_s


# --- what the cache folder is keyed on (valve_actuator/_jit.py): no processes needed ---------------

# kernels live in sub-packages and import each other relatively (from ..model.rhs) or absolutely;
# these modules are reached only through such imports, and an edit to any of them must be seen
KERNEL_DEPENDENCIES = (
    "model/rhs.py", "model/state.py", "model/parameters.py", "model/transitions.py", "solvers/rk4.py",
    "solvers/status.py", "solvers/fast/etd.py", "solvers/fast/jacobian.py", "solvers/fast/event_loop.py", "control/rules.py",
)
ORCHESTRATION = ("control/hybrid.py", "control/drive.py", "core.py", "node.py", "paper/study.py")


def test_kernel_sources_cover_every_kernel_module_and_their_imports():
    from valve_actuator import _jit

    root = Path(_jit.__file__).parent
    sources = {p.relative_to(root).as_posix() for p in _jit._kernel_sources()}
    kernels = {p.relative_to(root).as_posix() for p in root.rglob("*.py") if "@jit" in p.read_text()}
    assert kernels and kernels <= sources
    assert set(KERNEL_DEPENDENCIES) <= sources
    assert not set(ORCHESTRATION) & sources  # editing the orchestration keeps the cache


def test_an_edit_to_any_kernel_source_gives_a_fresh_cache_folder(tmp_path):
    import shutil

    from valve_actuator import _jit

    copy = tmp_path / "valve_actuator"
    shutil.copytree(Path(_jit.__file__).parent, copy, ignore=shutil.ignore_patterns("__pycache__"))
    before = _jit._source_hash(copy)
    assert before == _jit._source_hash(Path(_jit.__file__).parent)
    for rel in (*KERNEL_DEPENDENCIES, *ORCHESTRATION):
        path = copy / rel
        text = path.read_text()
        path.write_text(text + "\n# an edit\n")
        changed = _jit._source_hash(copy) != before
        path.write_text(text)
        assert changed == (rel in KERNEL_DEPENDENCIES), rel
