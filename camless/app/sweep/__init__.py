"""Design of experiments: ``camless sweep SWEEP.toml`` runs a scenario at many points (strategies,
speeds, loads, any scenario field) and puts the outcomes of every point in one table.

- :mod:`.spec`: the sweep file and its points (validated before anything runs);
- :mod:`.execute`: one point (:func:`~.execute.run_point`), the local pool, Ray;
- :mod:`.outcomes`: a point's row from its run's summary;
- :mod:`.results`: the journal (resume), the table (Parquet, CSV), the figures.

From Python::

    from camless.app.sweep import load_sweep, run_sweep

    result = run_sweep(load_sweep("my-sweep.toml"), "out/sweeps/my-sweep")   # or ray_address="127.0.0.1:6379"
    result.rows          # a dict per point, in the sweep's order; result.table: the Parquet file
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .execute import POINTS_PER_WORKER, LocalPool, PointTask, run_on_ray
from .outcomes import MAIN, NOT_RESULTS, RESULTS, outcomes
from .results import Journal, point_dir, read_journal, table_rows, write_figures, write_sweep_json, write_table
from .spec import MAX_POINTS, Point, Sweep, SweepError, load_sweep, parse_sweep


@dataclass
class SweepResult:
    out_dir: Path
    rows: list[dict]  # one per point of the sweep, in its order
    ran: int = 0  # points run now
    skipped: int = 0  # points the journal already had (a resumed sweep)
    interrupted: bool = False
    files: list[Path] = field(default_factory=list)  # the table and the figures

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "failed"]

    @property
    def table(self) -> Path:
        return self.out_dir / "points.parquet"


def default_workers(processes: bool) -> int:
    """In process a point uses one core: one worker per core. A multi-process point already spreads
    over every core (one process per valve): one at a time."""
    return 1 if processes else max(1, os.cpu_count() or 1)


def _warm_kernels() -> None:
    """Compile (or load) the kernels here before the workers start, as the launcher does before its actuators:
    workers compiling at once on an empty cache compile the same kernels and race to write the same files."""
    from engine.gas import warm_up as warm_up_gas
    from valve_actuator.core import warm_up

    warm_up()
    warm_up_gas()


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    processes: bool = False,
    ray_address: str | None = None,
    keep: bool = False,
    retry_failed: bool = False,
    on_row: Callable[[dict, Point], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    check_stop: Callable[[], None] = lambda: None,
    figures: bool = True,
    points_per_worker: int | None = None,
) -> SweepResult:
    """Run the points of ``sweep`` that ``out_dir``'s journal does not have yet (``retry_failed``: and
    those that failed), locally on ``workers`` processes or on the Ray cluster at ``ray_address``.

    ``points_per_worker``: a local worker is replaced after this many (``execute.POINTS_PER_WORKER``).
    ``on_start(to_run, skipped)`` is called once, ``on_row(row, point)`` as each point finishes.
    ``check_stop`` raising (Ctrl-C) stops the workers; the points finished by then are in the
    journal and the table, and the exception propagates. The table is written at the end in
    every case, the figures when the sweep was not stopped.
    """
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    write_sweep_json(sweep, out)
    done = read_journal(out)
    todo = [p for p in sweep.points if p.key not in done or (retry_failed and done[p.key].get("status") == "failed")]
    by_index = {p.index: p for p in todo}
    if on_start is not None:
        on_start(len(todo), len(sweep.points) - len(todo))
    tasks = [PointTask(index=p.index, key=p.key, scenario=p.scenario.model_dump(mode="json"), out_dir=str(point_dir(out, p)),
                       keep=keep, processes=processes) for p in todo]
    result = SweepResult(out_dir=out, rows=[], skipped=len(sweep.points) - len(todo))
    journal = Journal(out)

    def take(row: dict) -> None:
        p = by_index[row["index"]]
        row["run_dir"] = str(point_dir(out, p).relative_to(out)) if keep else None
        journal.add(row)
        done[row["key"]] = row
        result.ran += 1
        if on_row is not None:
            on_row(row, p)

    if tasks:
        _warm_kernels()
    try:
        if ray_address is not None:
            run_on_ray(ray_address, tasks, take, check_stop=check_stop, cpus_per_point=2.0 if processes else 1.0)
        elif tasks:
            LocalPool(workers or default_workers(processes), points_per_worker or POINTS_PER_WORKER).run(tasks, take, check_stop=check_stop)
    except BaseException:
        result.interrupted = True
        raise
    finally:
        journal.close()
        result.rows = table_rows(sweep, done)
        result.files = write_table(result.rows, out)
        if figures and not result.interrupted:  # a stop should be quick; a resumed sweep draws them
            result.files += write_figures(sweep, result.rows, out)
    return result


__all__ = ["MAIN", "MAX_POINTS", "NOT_RESULTS", "RESULTS", "Point", "Sweep", "SweepError", "SweepResult", "default_workers",
           "load_sweep", "outcomes", "parse_sweep", "run_sweep"]
