"""The closed loop's close lead per lift, measured: the table ``valve_actuator.capability`` embeds.

    .venv/bin/python -m valve_actuator.paper.close_leads

The closed loop (docs/model.md section 22) closes under its descent-speed law, so its close lead (close
command to the 1 mm crossing going down) is not proportional to the lift as the open loop's is: it is
2-4.5 ms, with steps where the descent profile and the brake's floor zone change (near 3 and 7 mm), and
it moves by +-0.3-0.5 ms with how long the valve held before the close (where the hold's ringing is at
the command). For each lift (2.5-12 mm in 0.5 mm steps) and drive (700, 1000, 1500 V) one event from
rest at 3000 rpm (the landing speed's schedule; it acts below 1 mm) is closed at nine instants from 0.3 to
6 ms after the latch. Printed per lift: the mean lead (the lead tables' seed in ``valve_actuator.core``)
and the largest (what the holdable lift budgets: ``capability.holdable_lift_m``), over drives and holds.

    .venv/bin/python -m valve_actuator.paper.close_leads --holds

measures the lead against the hold instead, finely enough to follow the ringing (``valve_actuator.close_seed``,
which seeds each new operating point of the learned close): per lift (2.5-12 mm in 0.25 mm steps) and drive, one
event from rest at 3000 rpm closed every 50 us from 0.5 ms before to 10 ms after the latch and every 100 us to 20 ms,
and the latch's time; written to ``valve_actuator/model/data/cl_close_lead_holds.npz`` (about two minutes on two
cores).

    .venv/bin/python -m valve_actuator.paper.close_leads --holds --scheduled

the same for the closed loop with its opening schedule (``paper.closed_loop.SCHEDULED``), at the schedule's rows
only: ``cl_close_lead_holds_scheduled.npz``.
"""

from __future__ import annotations

import numpy as np

LIFTS_MM = tuple(float(x) for x in np.arange(2.5, 12.0 + 1e-9, 0.5))
VOLTAGES_V = (700.0, 1000.0, 1500.0)
HOLDS_AFTER_LATCH_S = tuple(float(x) for x in np.linspace(0.3e-3, 6e-3, 9))
RPM = 3000.0


def measure() -> tuple[list[float], list[float]]:
    """(mean, largest) close lead per lift of LIFTS_MM, s."""
    from .closed_loop import event_figures, run_event

    means, highs = [], []
    for lift_mm in LIFTS_MM:
        leads = []
        for v in VOLTAGES_V:
            probe = event_figures(run_event(lift_mm * 1e-3, v, rpm=RPM, hold_s=20e-3)[0])
            latch = probe.open_to_target_s if np.isfinite(probe.open_to_target_s) else 8e-3  # beyond reach: never latches
            for dh in HOLDS_AFTER_LATCH_S:
                leads.append(event_figures(run_event(lift_mm * 1e-3, v, rpm=RPM, hold_s=latch + dh)[0]).close_to_1mm_s)
        leads = np.array(leads)
        means.append(float(leads.mean()))
        highs.append(float(leads.max()))
        print(f"{lift_mm:5.1f} mm: mean {leads.mean() * 1e3:.3f} ms, largest {leads.max() * 1e3:.3f} ms", flush=True)
    return means, highs


HOLD_LIFTS_MM = tuple(float(x) for x in np.arange(2.5, 12.0 + 1e-9, 0.25))
# every 50 us to 10 ms after the latch, then every 100 us to 20 ms: the ringing decays, the lead's slope against the
# hold falls from up to 3.8 in the first 5 ms to under 1.2 after 10 and 0.7 after 15 (9 and 10 mm at 1000 V)
HOLD_AFTER_LATCH_S = tuple(float(x) for x in np.concatenate([np.arange(-0.5e-3, 10.0e-3 + 1e-9, 50e-6),
                                                             np.arange(10.1e-3, 20.0e-3 + 1e-9, 100e-6)]))
HOLDS_FILE = "cl_close_lead_holds.npz"
SCHEDULED_HOLDS_FILE = "cl_close_lead_holds_scheduled.npz"  # the same for the opening schedule's rows (--holds --scheduled)


def _hold_row(voltage_V: float, lift_mm: float, closed_loop=None) -> tuple[float, np.ndarray]:
    """(latch time, lead at each of HOLD_AFTER_LATCH_S) of one drive and lift; NaN where there is none."""
    from .closed_loop import event_figures, run_event

    dh = np.array(HOLD_AFTER_LATCH_S)
    leads = np.full(dh.size, np.nan)
    kw = {"rpm": RPM, "closed_loop": closed_loop}
    t_latch = event_figures(run_event(lift_mm * 1e-3, voltage_V, hold_s=20e-3, **kw)[0]).open_to_target_s
    if np.isfinite(t_latch):  # else it never latches at this drive
        for k, h in enumerate(dh):
            if t_latch + h > 0.0:
                leads[k] = event_figures(run_event(lift_mm * 1e-3, voltage_V, hold_s=t_latch + h, **kw)[0]).close_to_1mm_s
    return float(t_latch), leads


def measure_holds(path=None, workers: int = 2, voltages: tuple[float, ...] = VOLTAGES_V, quiet: bool = False,
                  check=None, closed_loop=None) -> dict:
    """The close lead against the hold after the latch, per drive and lift (NaN: no such event, e.g. a lift the
    drive never latches at, or no 1 mm crossing going down), over ``workers`` processes (in this one for 1); written
    to ``path`` if given. ``voltages``: the drives (the shipped table's three unless given). ``check``: called at
    least every quarter second (between rows in this process); what it raises stops the work, workers ended.
    ``closed_loop``: the settings (the default ClosedLoop unless given); with an opening schedule only the lifts that
    are its rows at a drive are measured (a lift off the schedule runs the plain closed loop, whose table is the
    default settings' one), the others left NaN."""
    from concurrent.futures import ProcessPoolExecutor

    from ..close_seed import settings_key
    from ..control.closed_loop import ClosedLoop

    cl = closed_loop or ClosedLoop()
    dh = np.array(HOLD_AFTER_LATCH_S)
    latch = np.full((len(voltages), len(HOLD_LIFTS_MM)), np.nan)
    leads = np.full((len(voltages), len(HOLD_LIFTS_MM), dh.size), np.nan)
    cells = [(i, j) for i in range(len(voltages)) for j in range(len(HOLD_LIFTS_MM))
             if not cl.opening_schedule or any(r.matches(HOLD_LIFTS_MM[j] * 1e-3, voltages[i]) for r in cl.opening_schedule)]
    args = ([voltages[i] for i, _ in cells], [HOLD_LIFTS_MM[j] for _, j in cells], [closed_loop] * len(cells))
    check = check or (lambda: None)
    if workers <= 1:
        rows = []
        for a in zip(*args):
            check()
            rows.append(_hold_row(*a))
    else:
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, wait

        # spawned, not forked: the caller may be a launcher with threads and sessions of its own
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        try:
            futures = [pool.submit(_hold_row, *a) for a in zip(*args)]
            pending = set(futures)
            while pending:
                check()
                _, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
            rows = [f.result() for f in futures]
        except BaseException:
            for proc in list(getattr(pool, "_processes", {}).values()):  # stop now, not after the queued rows
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    for (i, j), (t_latch, row) in zip(cells, rows):
        latch[i, j], leads[i, j] = t_latch, row
    for i, v in enumerate(voltages):
        if not quiet:
            print(f"{v:6.0f} V: {np.isfinite(latch[i]).sum()} of {len(HOLD_LIFTS_MM)} lifts latch", flush=True)
    table = {"voltages_V": np.array(voltages, dtype=float), "lifts_m": np.array(HOLD_LIFTS_MM) * 1e-3, "hold_after_latch_s": dh,
             "latch_s": latch, "leads_s": leads.astype(np.float32), "rpm": np.array(RPM),
             "closed_loop": np.array(settings_key(cl))}
    if path is not None:
        np.savez_compressed(path, **table)
    return table


def main() -> int:
    import sys
    from pathlib import Path

    if "--holds" in sys.argv[1:]:
        scheduled = "--scheduled" in sys.argv[1:]  # the rows of the opening schedule (paper.closed_loop.SCHEDULED)
        path = Path(__file__).resolve().parents[1] / "model" / "data" / (SCHEDULED_HOLDS_FILE if scheduled else HOLDS_FILE)
        if scheduled:
            from .closed_loop import SCHEDULED

            measure_holds(path, closed_loop=SCHEDULED)
        else:
            measure_holds(path)
        print(f"wrote {path}")
        return 0
    means, highs = measure()
    print("CL_CLOSE_LEAD_LIFTS_M = (" + ", ".join(f"{x * 1e-3:.4g}" for x in LIFTS_MM) + ")")
    print("CL_CLOSE_LEAD_MEAN_S = (" + ", ".join(f"{x:.4g}" for x in means) + ")")
    print("CL_CLOSE_LEAD_MAX_S = (" + ", ".join(f"{x:.4g}" for x in highs) + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
