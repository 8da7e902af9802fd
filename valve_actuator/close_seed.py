"""The closed loop's close lead at the hold an event will have: the seed of the learned close.

The lead (close command to 1 mm down) is not one number per lift: it swings by about +-0.9 ms with where the
hold's ringing is at the command, over each ~1.5 ms of hold after the latch (docs/model.md section 23). The table
``model/data/cl_close_lead_holds.npz`` (``python -m valve_actuator.paper.close_leads --holds``) holds it against the
hold after the latch (to 20 ms, where the ringing has decayed), per drive and lift, from one event from rest each.
Once an event has latched, the time D from its latch to its target crossing is known, and a lead L meets it if
L = lead(D - L): :func:`seed` solves that on the table. The curve has several roots: the one nearest the lead the
point's last events were seeded with (the same branch, as a speed ramp moves the hold), else the one with the
widest margin (see :func:`seed`).

Only for the settings the table was measured with (the default :class:`ClosedLoop` at any engine speed, a drive
the table has): :func:`applies` says whether it does. The shipped table has 700, 1000 and 1500 V; another drive's is
measured once by :func:`ensure` (the launcher calls it before a run that needs it: about a minute on two cores) and
cached beside the compiled kernels (:func:`cache_file`), where :func:`applies` finds it.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

TABLE_PATH = Path(__file__).resolve().parent / "model" / "data" / "cl_close_lead_holds.npz"
# the same measurement for the closed loop with the shipped opening schedule, at its rows only (a lift off the
# schedule runs the plain closed loop: TABLE_PATH describes it)
SCHEDULED_TABLE_PATH = TABLE_PATH.with_name("cl_close_lead_holds_scheduled.npz")
VOLTAGE_MATCH_V = 0.5  # a drive the table has: the ringing's phase moves with the drive, so no interpolation across drives


@functools.cache
def table() -> dict[str, np.ndarray]:
    with np.load(TABLE_PATH) as f:
        return {k: f[k] for k in f.files}


@functools.cache
def scheduled_table() -> dict[str, np.ndarray] | None:
    return _cached(str(SCHEDULED_TABLE_PATH))


def has_rows(closed_loop, voltage_V: float) -> bool:
    """Whether the closed loop's opening schedule has rows at this drive (else its every event runs the plain loop)."""
    return any(abs(r.voltage_V - voltage_V) <= VOLTAGE_MATCH_V for r in closed_loop.opening_schedule)


def settings_key(closed_loop) -> str:
    """The settings the table depends on: all of ``ClosedLoop`` but the engine speed (which schedules only the landing
    speed below 1 mm: the lead moved by under 30 us between 3000 and 6000 rpm, 4 mm)."""
    return repr(sorted(asdict(replace(closed_loop, engine_speed_rpm=1000.0)).items()))


MEASURING_SOURCES = ("control/closed_loop.py", "control/drive.py", "control/hybrid.py", "paper/closed_loop.py",
                     "paper/close_leads.py")


def cache_file(voltage_V: float, closed_loop=None) -> Path:
    """Where the table of one drive the shipped table lacks is cached: beside the compiled kernels, keyed on the
    kernels' sources (the model and the controller), the valve train's parameters, the table's grid and the closed
    loop's settings (the default ``ClosedLoop`` unless given)."""
    from .control.closed_loop import ClosedLoop
    from .model.parameters import load_parameters
    from .paper import close_leads
    from .solvers.fast.linear_parts import cache_folder_and_hash

    folder, sources = cache_folder_and_hash()
    here = Path(__file__).resolve().parent
    # the Python that turns the settings into the controller's and runs the events is not in the kernels' hash
    measuring = b"".join((here / f).read_bytes() for f in MEASURING_SOURCES)
    key = repr((sources, hashlib.sha256(measuring).hexdigest(), repr(load_parameters()), close_leads.HOLD_LIFTS_MM,
                close_leads.HOLD_AFTER_LATCH_S, close_leads.RPM, settings_key(closed_loop or ClosedLoop())))
    return folder / f"cl-close-lead-holds-{voltage_V:.1f}V-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


@functools.cache
def _cached(path: str) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError):
        return None  # not measured yet (or a broken file: measured again by ensure)


def _drive_of(t: dict[str, np.ndarray], closed_loop, voltage_V: float) -> int | None:
    if settings_key(closed_loop) != str(t["closed_loop"]):
        return None
    i = np.flatnonzero(np.abs(t["voltages_V"] - voltage_V) <= VOLTAGE_MATCH_V)
    return int(i[0]) if i.size else None


def applies(closed_loop, voltage_V: float):
    """The drive to look up for these settings: the index of the shipped table's drive, or (a cached table, its
    index) for a drive measured by :func:`ensure`; None where no table describes the event."""
    i = _drive_of(table(), closed_loop, voltage_V)
    if i is not None:
        return i
    s = scheduled_table()
    if s is not None and (j := _drive_of(s, closed_loop, voltage_V)) is not None:
        return s, j
    t = _cached(str(cache_file(voltage_V, closed_loop)))
    if t is None:
        return None
    j = _drive_of(t, closed_loop, voltage_V)
    return None if j is None else (t, j)


def ensure(voltage_V: float, workers: int = 2, say=print, check=None, closed_loop=None) -> bool:
    """Measure and cache the table of a drive the shipped tables lack (the settings ``closed_loop``, the default
    ClosedLoop's unless given; the shipped grid); nothing if there is one. True if it measured. The file is written
    whole or not at all (a temporary file, then renamed), so processes that start meanwhile find either none or all
    of it. ``check`` (Ctrl-C's flag) is polled while it measures: what it raises stops the measurement, nothing
    written."""
    from .control.closed_loop import ClosedLoop
    from .paper import close_leads

    cl = closed_loop or ClosedLoop()
    if applies(cl, voltage_V) is not None:
        return False
    if cl.opening_schedule and not has_rows(cl, voltage_V):
        return False  # no row at this drive: every event runs the plain loop, whose table is the default settings'
    path = cache_file(voltage_V, cl)
    what = " (the opening schedule's rows)" if cl.opening_schedule else ""
    say(f"the closed loop's close leads at {voltage_V:g} V{what} are not measured yet: measuring them once (about a minute "
        f"on 2 cores, {workers} process{'es' if workers != 1 else ''} here), cached in {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    try:
        close_leads.measure_holds(tmp, workers=workers, voltages=(float(voltage_V),), quiet=True, check=check,
                                  closed_loop=closed_loop)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _cached.cache_clear()
    return True


def _resolve(drive) -> tuple[dict[str, np.ndarray], int]:
    """(table, index) of what :func:`applies` returned: an index of the shipped table, or a cached table's pair."""
    return (table(), drive) if isinstance(drive, (int, np.integer)) else drive


# a root where the lead moves more than this per unit of hold is passed over if there is another: there an error of
# some us in where the engine's event rings (it does not start from rest) is an error of several times that in its
# close. 1.5 against 2, 3 and 4: the same over the maps' grid and the ramp, more events on their angles where a charge
# loop moves the closing every cycle (load-from-timing-closed-loop learned: 345 of 396 against 345, 336, 338; measured
# before docs/model.md section 22.7's landing)
STEEP_LEAD_SLOPE = 1.5
LATCH_MATCH_S = 0.1e-3  # a node latched within this of the event did the same strokes (one stroke is about 0.3 ms)
NODE_REACH_M = 0.5e-3  # ... looked for this far from the event's lift


def leads_after_latch(lift_m: float, drive, latch_s: float | None = None) -> np.ndarray | None:
    """The lead at each of the table's holds after the latch, interpolated in lift between its nodes (0.25 mm); NaN
    where either node has none; None outside the table's lifts.

    With ``latch_s`` (the event's open command to its latch): only nodes that latched within LATCH_MATCH_S of it. An
    event near a lift where the drive needs one stroke more (6 mm at 1000 V: the 6.0 mm node latches at 2.37 ms from
    rest, the 6.25 mm one at 2.71) takes either number of strokes with where the last event left the slider, and the
    ringing after the latch is that of the strokes it took; None if no node within NODE_REACH_M did the same."""
    t, drive = _resolve(drive)
    lifts = t["lifts_m"]
    if not lifts[0] <= lift_m <= lifts[-1]:
        return None
    rows = t["leads_s"][drive]  # (stored as float32: each row used is taken as float64, not the whole table per call)
    j = min(int(np.searchsorted(lifts, lift_m, side="right")) - 1, lifts.size - 2)
    w = (lift_m - lifts[j]) / (lifts[j + 1] - lifts[j])
    if latch_s is None:
        return (1.0 - w) * rows[j].astype(float) + w * rows[j + 1].astype(float)
    latch = t["latch_s"][drive]
    same = np.flatnonzero((np.abs(lifts - lift_m) <= NODE_REACH_M) & (np.abs(latch - latch_s) <= LATCH_MATCH_S)).tolist()
    if j in same and j + 1 in same:
        return (1.0 - w) * rows[j].astype(float) + w * rows[j + 1].astype(float)
    if not same:
        return None
    return rows[min(same, key=lambda i: (abs(lifts[i] - lift_m), i))].astype(float)  # the nearest node that did the same strokes


def seed(lift_m: float, drive, latch_to_target_s: float, near_s: float | None = None,
         latch_s: float | None = None, steep_too: bool = False) -> tuple[float, float] | None:
    """(lead, slope of the measured lead against the lead used) for an event that latched ``latch_to_target_s``
    before its target 1 mm crossing going down; None if the table has no root there (the close then comes from the
    mean table). Only holds of 0 or more after the latch: the command is not due before now. ``steep_too`` (with
    ``near_s``): the root nearest ``near_s`` among all roots, the steep ones included (the branch a valve was seen on)."""
    leads = leads_after_latch(lift_m, drive, latch_s)
    if leads is None:
        return None
    dh = _resolve(drive)[0]["hold_after_latch_s"]
    keep = np.flatnonzero((dh >= 0.0) & np.isfinite(leads))
    dh, leads = dh[keep], leads[keep]
    g = leads - (latch_to_target_s - dh)  # > 0: the lead this hold needs is longer than the time the hold leaves
    k = np.flatnonzero(((g[:-1] > 0.0) != (g[1:] > 0.0)) & (np.diff(keep) == 1))  # sign changes between neighbours
    if not k.size:
        return None
    root_dh = dh[k] - g[k] * (dh[k + 1] - dh[k]) / (g[k + 1] - g[k])
    d_lead = (leads[k + 1] - leads[k]) / (dh[k + 1] - dh[k])  # d lead / d hold
    gentle = np.abs(d_lead) <= STEEP_LEAD_SLOPE
    if gentle.any() and not gentle.all() and not (steep_too and near_s is not None):
        k, root_dh, d_lead = k[gentle], root_dh[gentle], d_lead[gentle]
    if near_s is not None:  # the branch of the curve the point's events were on (a speed ramp moves along it)
        i = int(np.argmin(np.abs(latch_to_target_s - root_dh - near_s)))
    else:
        # the root with the largest margin: how far g must move up or down before the root is gone (the extremes of
        # g on either side of it, up to its next turn or the table's end). The engine's events do not start from
        # rest, so their curve is the table's moved by some tens of us: a root near a turn of g may not be there
        rising = np.diff(g) > 0.0
        margins = []
        for j in k:
            a = j
            while a > 0 and rising[a - 1] == rising[j]:
                a -= 1
            b = j + 1
            while b < g.size - 1 and rising[b] == rising[j]:
                b += 1
            margins.append(min(abs(g[a]), abs(g[b])))
        i = int(np.argmax(margins))
    return float(latch_to_target_s - root_dh[i]), float(-d_lead[i])  # a longer lead is a shorter hold


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m valve_actuator.close_seed",
                                 description="measure and cache the closed loop's close-lead table of a drive the shipped table lacks")
    ap.add_argument("--drive", type=float, required=True, help="the drive voltage, V (700-1500)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--opening", choices=("plain", "scheduled"), default="plain",
                    help="the closed loop's opening ([actuator] opening): 'scheduled' measures the opening schedule's rows "
                         "too (a lift off the schedule runs the plain loop, whose table is measured as well)")
    args = ap.parse_args(argv)
    if not 700.0 <= args.drive <= 1500.0:
        ap.error(f"--drive {args.drive:g}: the actuator takes 700 to 1500 V")
    settings = [None]
    if args.opening == "scheduled":
        from .paper.closed_loop import SCHEDULED

        settings.insert(0, SCHEDULED)
    for cl in settings:
        if cl is not None and not has_rows(cl, args.drive):
            print(f"{args.drive:g} V: the opening schedule has no rows at this drive (its events run the plain loop)")
            continue
        what = " (the opening schedule's rows)" if cl is not None else ""
        if not ensure(args.drive, workers=args.workers, closed_loop=cl):
            print(f"{args.drive:g} V{what}: a table is there already")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
