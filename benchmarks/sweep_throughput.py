"""Sweep throughput: points per hour and memory per point on this machine (``camless sweep``).

    .venv/bin/python benchmarks/sweep_throughput.py [--points N] [--processes-points M] [--out DIR]

The point is the default engine (scenarios/default.toml: the I4 with 8 valves) at a constant
3000 rpm for 1 s of engine time, lockstep, over a load axis (0.4 to 1.0, so every point is a
different run). Two sweeps of it through ``camless.app.sweep.run_sweep``:

- **in process** (the default of ``camless sweep``): one spawn worker per core, each running
  point after point over the in-memory bus;
- **multi-process** (``--processes``): one point at a time, each the full co-simulation (Zenoh
  router, engine, scheduler, 8 actuator processes), as ``camless run`` does it.

Per sweep: the wall time of the whole sweep (worker start-up and kernel loading included) and
points per hour from it, points per hour in steady state (from the points after each worker's
first: what a long sweep approaches), and memory per point: in process the worker's peak
resident memory (a worker holds one point at a time), multi-process the peak of the memory summed
over the point's processes (the worker and everything below it, sampled every 0.1 s), each
process counted by its proportional set size (shared library pages divided among the processes
that map them; their resident sizes summed would count them once per process). Prints a table and, as its last line, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from camless.app.sweep import load_sweep, run_sweep  # noqa: E402

SWEEP = """
name = "throughput"
scenario = "default"
[set]
duration_s = 1.0
engine_speed_rpm = 3000
[grid]
load = [{loads}]
"""


def _loads(n: int) -> str:
    return ", ".join(f"{0.4 + 0.6 * i / max(1, n - 1):.4f}" for i in range(n))


def _pss_kib(pid: int) -> int:
    """The process's proportional set size: its resident pages, each shared page divided among its sharers
    (ten role processes map the same libraries: their RSS summed would count those ten times)."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], list(children.get(root, []))
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


class TreeMemory:
    """The peak, over samples every ``every_s``, of the memory (PSS) summed over this process's descendants."""

    def __init__(self, every_s: float = 0.1) -> None:
        self.every_s, self.peak_kib, self._stop = every_s, 0, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.peak_kib = max(self.peak_kib, sum(_pss_kib(p) for p in _descendants(os.getpid())))

    def __enter__(self) -> "TreeMemory":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(timeout=5.0)


def measure(n: int, processes: bool, out: Path, workers: int | None) -> dict:
    path = out / f"sweep-{'processes' if processes else 'inprocess'}.toml"
    path.write_text(SWEEP.format(loads=_loads(n)))
    sweep = load_sweep(path)
    t0 = time.monotonic()
    with TreeMemory() as mem:
        res = run_sweep(sweep, out / path.stem, processes=processes, workers=workers, figures=False)
    wall = time.monotonic() - t0
    rows = [r for r in res.rows if r["status"] == "done"]
    if len(rows) != n:
        raise SystemExit(f"{n - len(rows)} point(s) failed: {[r['error'] for r in res.rows if r['status'] != 'done']}")
    by_worker: dict[str, list[dict]] = {}
    for r in rows:  # in the order they finished on each worker: the journal's order
        by_worker.setdefault(r["worker"], []).append(r)
    journal = [json.loads(line) for line in (out / path.stem / "points.jsonl").read_text().splitlines()]
    order = {j["key"]: i for i, j in enumerate(journal)}
    steady = [r["wall_s"] for rs in by_worker.values() for r in sorted(rs, key=lambda r: order[r["key"]])[1:]]
    n_workers = len(by_worker)
    out_row = {
        "how": "multi-process" if processes else "in process",
        "points": n,
        "workers": n_workers,
        "sweep_wall_s": wall,
        "points_per_hour": 3600.0 * n / wall,
        "point_wall_s_first": statistics.mean(sorted(rs, key=lambda r: order[r["key"]])[0]["wall_s"] for rs in by_worker.values()),
        "point_wall_s_steady": statistics.mean(steady) if steady else None,
        "points_per_hour_steady": 3600.0 * n_workers / statistics.mean(steady) if steady else None,
        "memory_per_point_MiB": (max(r["peak_rss_MiB"] for r in rows) if not processes else mem.peak_kib / 1024.0 / n_workers),
        "worker_peak_rss_MiB": max(r["peak_rss_MiB"] for r in rows),
        "tree_peak_pss_MiB": mem.peak_kib / 1024.0,
        "events_per_point": statistics.mean(r["events_executed"] for r in rows),
    }
    return out_row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=6, help="in-process points (default 6: three per worker on 2 cores)")
    ap.add_argument("--processes-points", type=int, default=3, help="multi-process points (default 3)")
    ap.add_argument("--workers", type=int, default=None, help="in-process workers (default: one per core)")
    ap.add_argument("--out", type=Path, default=None, help="keep the sweeps' folders here (default: a temporary folder)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="sweep-throughput-"))
    out.mkdir(parents=True, exist_ok=True)
    load_avg = os.getloadavg()
    results = [measure(args.points, False, out, args.workers)]
    if args.processes_points > 0:
        results.append(measure(args.processes_points, True, out, None))
    print(f"default engine (I4, 8 valves), 3000 rpm, 1 s of engine time a point; {os.cpu_count()} cores, load average "
          f"{load_avg[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
    print(f"{'how':<14} {'points':>6} {'workers':>7} {'sweep s':>8} {'points/h':>9} {'first s':>8} {'steady s':>9} "
          f"{'steady points/h':>16} {'MiB/point':>10}")
    for r in results:
        steady = "-" if r["point_wall_s_steady"] is None else f"{r['point_wall_s_steady']:.1f}"
        steady_h = "-" if r["points_per_hour_steady"] is None else f"{r['points_per_hour_steady']:.0f}"
        print(f"{r['how']:<14} {r['points']:>6} {r['workers']:>7} {r['sweep_wall_s']:>8.1f} {r['points_per_hour']:>9.0f} "
              f"{r['point_wall_s_first']:>8.1f} {steady:>9} {steady_h:>16} {r['memory_per_point_MiB']:>10.0f}")
    print(json.dumps({"machine": platform.node(), "cpus": os.cpu_count(), "load_average_start": load_avg[0],
                      "load_average_end": os.getloadavg()[0], "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
