"""Kernel caches of other sources are removed once no run has used them for two weeks; nothing else is.

Each source edit or version gets its own cache folder (valve_actuator/_jit.py), about 100 MB with the closed
loop's linear parts. The test works in a temporary XDG_CACHE_HOME (NUMBA_CACHE_DIR unset for the call), so it
neither depends on nor touches the user's cache.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from valve_actuator import _jit

DAY_S = 86400.0


def _folder(parent: Path, name: str, age_days: float, now: float, *, marked: bool) -> Path:
    d = parent / name
    (d / "fast_0123").mkdir(parents=True)
    (d / "fast_0123" / "index.nbi").write_bytes(b"x")
    t = now - age_days * DAY_S
    if marked:
        (d / _jit.USED_MARK).touch()
        os.utime(d / _jit.USED_MARK, (t, t))
    for p in (d / "fast_0123" / "index.nbi", d / "fast_0123", d):
        os.utime(p, (t, t))
    return d


def test_only_other_sources_unused_for_two_weeks_are_removed(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    now = time.time()
    current = _jit.cache_dir()
    assert current.parent == tmp_path / "camless" / "numba"
    parent = current.parent
    parent.mkdir(parents=True)
    old_marked = _folder(parent, "aaaaaaaaaaaaaaaa", 20, now, marked=True)
    old_unmarked = _folder(parent, "bbbbbbbbbbbbbbbb", 15, now, marked=False)  # from before the marks: its files' times
    recent = _folder(parent, "cccccccccccccccc", 13, now, marked=True)
    not_a_cache = _folder(parent, "notes", 100, now, marked=False)  # not named by a hash: not ours to judge
    stray_file = parent / "dddddddddddddddd"
    stray_file.write_text("a file, not a folder")
    os.utime(stray_file, (now - 100 * DAY_S,) * 2)

    removed = _jit.prune_stale_caches(now=now)

    assert sorted(removed) == sorted([old_marked, old_unmarked])
    assert not old_marked.exists() and not old_unmarked.exists()
    assert recent.exists() and not_a_cache.exists() and stray_file.exists()
    assert (current / _jit.USED_MARK).exists()  # this run's use, marked
    assert now - (current / _jit.USED_MARK).stat().st_mtime < 60.0  # s: touched just now, whatever the clock's grain
    # an unmarked folder in use: a file in it written today keeps it (numba's index, a new linear part)
    in_use = _folder(parent, "eeeeeeeeeeeeeeee", 30, now, marked=False)
    (in_use / "linear-parts-x").mkdir()
    assert _jit.prune_stale_caches(now=now) == [] and in_use.exists()


def test_an_explicit_numba_cache_dir_is_left_alone(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    parent = tmp_path / "camless" / "numba"
    parent.mkdir(parents=True)
    old = _folder(parent, "aaaaaaaaaaaaaaaa", 100, time.time(), marked=True)
    assert _jit.prune_stale_caches() == []
    assert old.exists() and not (tmp_path / "mine").exists()
