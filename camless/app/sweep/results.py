"""A sweep's output folder: the journal of finished points, the table, the figures.

```
OUT/sweep.json        the sweep as run: every point's index, key, swept values and scenario
OUT/points.jsonl      the journal: one row per finished point, appended (and flushed) as each comes in;
                      what a resumed sweep reads to skip the points it already has
OUT/points.parquet    the table: a row per point of the sweep, in the sweep's order (points.csv: the same)
OUT/figures/<axis>.png  the main outcomes against each swept axis, a line per value of the other axes
OUT/points/<index>-<key>/  a point's run folder (summary.json, run.rrd, inputs.jsonl), with --keep
```
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from .outcomes import MAIN, NOT_RESULTS, RESULTS
from .spec import Point, Sweep

JOURNAL = "points.jsonl"
MAX_LINES = 12  # lines per panel of a figure: more would be unreadable (the table has them all)


def axis_column(axis: str) -> str:
    return f"point.{axis}" if axis in ("index", "key", "status", "error", *RESULTS, *NOT_RESULTS) else axis


def write_sweep_json(sweep: Sweep, out: Path) -> None:
    doc = {"name": sweep.name, "description": sweep.description, "source": str(sweep.source), "axes": sweep.axes,
           "points": [{"index": p.index, "key": p.key, "params": p.params, "scenario": p.scenario.model_dump(mode="json")}
                      for p in sweep.points]}
    tmp = out / "sweep.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out / "sweep.json")


def read_journal(out: Path) -> dict[str, dict]:
    """key -> the newest row of that point in the journal (a line cut short by a kill is skipped)."""
    rows: dict[str, dict] = {}
    path = out / JOURNAL
    if not path.exists():
        return rows
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("key"), str):
            rows[row["key"]] = row
    return rows


class Journal:
    """Rows appended one line each, flushed to disk as they come: a stopped sweep keeps every finished point."""

    def __init__(self, out: Path) -> None:
        self._f = open(out / JOURNAL, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def add(self, row: dict) -> None:
        self._f.write(json.dumps(row, allow_nan=False, default=_plain) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def _plain(v: Any) -> Any:
    if hasattr(v, "item"):  # a numpy scalar
        return v.item()
    raise TypeError(f"not JSON: {type(v).__name__}")


def table_rows(sweep: Sweep, done: dict[str, dict]) -> list[dict]:
    """A row per point of the sweep, in its order: its swept values, then what the journal has of it."""
    rows = []
    for p in sweep.points:
        got = done.get(p.key)
        row: dict[str, Any] = {"index": p.index, "key": p.key}
        row.update({axis_column(a): p.params.get(a) for a in sweep.axes})
        row["status"] = got["status"] if got else "not run"
        row["error"] = got.get("error", "") if got else ""
        row.update({k: got.get(k) if got else None for k in (*RESULTS, *NOT_RESULTS)})
        row["run_dir"] = got.get("run_dir") if got else None
        rows.append(row)
    return rows


NUMERIC = {*RESULTS, "wall_s", "peak_rss_MiB", "children_peak_rss_MiB"}


def _column(name: str, values: list[Any]):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if not present:  # nothing to infer from (no point got that far): the column's kind
        return pa.array(values, type=pa.float64() if name in NUMERIC else pa.string())
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.bool_())
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.int64())
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], type=pa.float64())
    return pa.array([None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values], type=pa.string())


def write_table(rows: list[dict], out: Path) -> list[Path]:
    """points.parquet and points.csv (written to a temporary name, then renamed)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    names = list(rows[0]) if rows else ["index", "key", "status", "error", *RESULTS, *NOT_RESULTS]
    table = pa.table({n: _column(n, [r.get(n) for r in rows]) for n in names})
    paths = []
    for name, write in (("points.parquet", lambda t, p: pq.write_table(t, p)), ("points.csv", lambda t, p: pacsv.write_csv(t, p))):
        tmp = out / f"{name}.tmp"
        write(table, str(tmp))
        tmp.replace(out / name)
        paths.append(out / name)
    return paths


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def write_figures(sweep: Sweep, rows: list[dict], out: Path) -> list[Path]:
    """For each swept axis with more than one value: the main outcomes against it, a line per
    combination of the other axes' values (at most ``MAX_LINES``); failed points are gaps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["status"] == "done"]
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    for old in figs.glob("*.png"):
        old.unlink()
    written = []
    outcomes = [m for m in MAIN if any(_number(r.get(m)) for r in done)]
    if not done or not outcomes:
        return written
    for axis in sweep.axes:
        col = axis_column(axis)
        values = list(dict.fromkeys(json.dumps(r[col], sort_keys=True) for r in rows if r[col] is not None))
        if len(values) < 2:
            continue
        numeric = all(_number(r[col]) for r in rows if r[col] is not None)
        xs = sorted({r[col] for r in rows if r[col] is not None}) if numeric else [json.loads(v) for v in values]
        others = [a for a in sweep.axes if a != axis]
        groups: dict[str, list[dict]] = {}
        for r in done:
            label = ", ".join(f"{a}={_text(r[axis_column(a)])}" for a in others if r[axis_column(a)] is not None)
            groups.setdefault(label, []).append(r)
        n = len(outcomes)
        ncols = 3 if n > 4 else 2
        nrows = math.ceil(n / ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 2.9 * nrows), squeeze=False)
        for ax, name in zip(axes.flat, outcomes):
            for label, grp in list(groups.items())[:MAX_LINES]:
                pts = sorted(((r[col] if numeric else xs.index(r[col]), r.get(name)) for r in grp if r[col] is not None),
                             key=lambda p: p[0])
                ax.plot([p[0] for p in pts], [p[1] if _number(p[1]) else math.nan for p in pts], marker="o", ms=3, label=label or None)
            ax.set_title(name, fontsize=9)
            ax.set_xlabel(axis, fontsize=7)
            ax.tick_params(labelsize=7)
            if not numeric:
                ax.set_xticks(range(len(xs)), [_text(x) for x in xs], rotation=20)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        handles, labels = axes.flat[0].get_legend_handles_labels()
        if labels:
            extra = f" (first {MAX_LINES} of {len(groups)})" if len(groups) > MAX_LINES else ""
            fig.legend(handles, labels, loc="lower center", ncol=min(3, len(labels)), fontsize=7, title=f"other axes{extra}",
                       title_fontsize=7, bbox_to_anchor=(0.5, 0.0))
        fig.suptitle(f"sweep {sweep.name}: outcomes against {axis}", fontsize=10)
        legend_rows = math.ceil(len(labels) / 3) + 1 if labels else 0
        # fixed margins: tight_layout measured every tick label and took half the time of a figure
        fig.subplots_adjust(left=0.08, right=0.98, top=1.0 - 0.8 / fig.get_figheight(), hspace=0.55, wspace=0.28,
                            bottom=(0.45 + 0.16 * legend_rows) / fig.get_figheight())
        path = figs / f"{_file_part(axis)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def _text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return v if isinstance(v, str) else json.dumps(v)


def _file_part(axis: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in axis)


def point_dir(out: Path, p: Point) -> Path:
    return out / "points" / f"{p.index:04d}-{p.key}"


__all__ = ["JOURNAL", "Journal", "axis_column", "point_dir", "read_journal", "table_rows", "write_figures", "write_sweep_json",
           "write_table"]
