"""Shared fixtures: the Table 1 parameter set and its flat constants tuple; the order test files are handed out."""

from __future__ import annotations

from pathlib import Path

import pytest

from valve_actuator.model.parameters import Consts, ValveTrainParameters, consts, load_parameters

ROOT = Path(__file__).resolve().parents[1]

# The longest test files, longest first (seconds per file summed from `--durations=0`, a full run of
# 2026-12-23 on a loaded 2-core machine). bin/test hands whole files to two xdist workers as they free
# up (--dist loadfile, --no-loadscope-reorder); xdist's own order (most tests first) handed these
# long files with few tests out last, so one worker ran the wheel or the numba cold compile alone for
# minutes at the end while the other had nothing left. Longest first, the short files fill in the
# end. The numba cache test goes first although it is a little shorter than the next two: its cold
# compile is into a folder of its own, so while it compiles, the other worker's first run alone
# compiles this checkout's kernels (on a fresh checkout), not both workers' first runs at once.
# Only the wall time depends on this list: a file missing from it still runs, after these.
SLOW_FILES_FIRST = (
    # the two cold compiles first, one on each worker: the real-time tests (test_run, test_faults) then run on a
    # machine that is not compiling (a killed actuator's restart in real time missed its 9 s run behind a compile)
    "tests/integration/test_numba_cache.py",  # 202 s: a cold compile into an empty cache, then a warm process
    "tests/integration/test_wheel.py",  # 201 s: a wheel built, installed, and its first run's cold compile
    "tests/integration/test_run.py",  # 234 s: real-time and 16-valve runs
    "tests/integration/test_faults.py",  # 211 s: killed, frozen and stopped processes
    "tests/integration/test_sweep.py",  # 128 s: a Ray head and a stopped and resumed sweep
    "tests/integration/test_secure.py",  # 84 s
    "tests/integration/test_in_process.py",  # 72 s
    "tests/integration/test_live_view.py",  # 67 s
    "tests/integration/test_paper_cli.py",  # 59 s
    "tests/integration/test_strategy_limits.py",  # 57 s
    "tests/unit/valve_actuator/test_capability.py",  # 56 s
    "tests/integration/test_gas_coupling.py",  # 55 s
    "tests/unit/valve_actuator/control/test_closed_loop.py",  # 41 s
    "tests/integration/test_strategies.py",  # ~40 s (25 s in its three longest tests)
    "tests/integration/test_report_in_browser.py",  # 39 s
    "tests/integration/test_load_from_timing.py",  # ~55 s: seven one-cylinder lockstep runs
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files of SLOW_FILES_FIRST first, in its order; every file's tests stay together and in their order."""
    missing = [f for f in SLOW_FILES_FIRST if not (ROOT / f).is_file()]
    if missing:  # a renamed file would quietly lose its place
        raise pytest.UsageError(f"tests/conftest.py SLOW_FILES_FIRST names files that do not exist: {missing}")
    rank = {f: i for i, f in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable


@pytest.fixture(scope="session")
def params() -> ValveTrainParameters:
    """Table 1 plus the named assumptions, as shipped in valve_actuator/model/data/table1.toml."""
    return load_parameters()


@pytest.fixture(scope="session")
def c(params: ValveTrainParameters) -> Consts:
    """Flat constants for the compiled kernels."""
    return consts(params)
