"""Reading an export back with each format's own reader, and checking it against the recording.

Each reader returns ``{table name: {column name: ReadColumn}}`` so that one check covers the three
formats: MDF4 through ``asammdf.MDF`` (a table per channel group, by acquisition name; a table whose
series are recorded at several time bases has several groups of one name, kept apart as a list),
Parquet through ``pyarrow.parquet``, CSV through the ``csv`` module and ``float()``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from camless.runtime.recording import read_scalars


@dataclass
class ReadColumn:
    values: np.ndarray  # float64, int64 or object (str)
    valid: np.ndarray  # bool: False where the format holds no value (null, empty cell)
    unit: str | None  # the unit field (MDF4, Parquet metadata); None for CSV, which has only the name


def read_mdf4(path: Path) -> dict[str, list[dict[str, ReadColumn]]]:
    """{acquisition name: [one {channel: column} per group of that name]}; ``t_s`` is the group's master."""
    from asammdf import MDF

    out: dict[str, list[dict[str, ReadColumn]]] = {}
    mdf = MDF(path)
    try:
        for g, group in enumerate(mdf.groups):
            master, *channels = group.channels
            cols: dict[str, ReadColumn] = {}
            for ch in channels:
                s = mdf.get(ch.name, group=g)  # always with group=: names repeat across groups (lift_m in each valve's)
                if not cols:
                    cols["t_s"] = ReadColumn(np.asarray(s.timestamps), np.ones(len(s.timestamps), bool), master.unit)
                v = s.samples
                if v.dtype.kind == "S":
                    v = np.array([x.decode("utf-8") for x in v], dtype=object)
                valid = ~np.isnan(v) if v.dtype.kind == "f" else np.ones(len(v), bool)
                cols[ch.name] = ReadColumn(v, valid, s.unit)
            out.setdefault(group.channel_group.acq_name, []).append(cols)
    finally:
        mdf.close()
    return out


def read_parquet(folder: Path) -> dict[str, dict[str, ReadColumn]]:
    import pyarrow.parquet as pq

    out = {}
    for p in sorted(Path(folder).glob("*.parquet")):
        table = pq.read_table(p)
        cols = {}
        for f, col in zip(table.schema, table.columns, strict=True):
            arr = col.combine_chunks()
            valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
            if f.type == "string":
                v = np.array(arr.to_pylist(), dtype=object)
            else:
                v = arr.fill_null(0).to_numpy(zero_copy_only=False)
            unit = (f.metadata or {}).get(b"unit")
            cols[f.name] = ReadColumn(v, valid, None if unit is None else unit.decode())
        out[p.stem] = cols
    return out


def read_csv(folder: Path, text_columns: frozenset[str]) -> dict[str, dict[str, ReadColumn]]:
    """Every CSV file: a column in ``text_columns`` as str, any other as float64 (an empty cell: no value)."""
    out = {}
    for p in sorted(Path(folder).glob("*.csv")):
        with p.open(newline="") as f:
            rows = list(csv.reader(f))
        header, body = rows[0], rows[1:]
        cols = {}
        for j, name in enumerate(header):
            cells = [r[j] for r in body]
            if name in text_columns:
                cols[name] = ReadColumn(np.array(cells, dtype=object), np.ones(len(cells), bool), None)
            else:
                valid = np.array([c != "" for c in cells], dtype=bool)
                cols[name] = ReadColumn(np.array([float(c) if c else 0.0 for c in cells]), valid, None)
        out[p.stem] = cols
    return out


def expected_series(rrd: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{entity: (t_s, crank_angle_deg, values)} as ``read_scalars`` gives them (1-D entities)."""
    by_t = read_scalars(rrd)
    by_crank = read_scalars(rrd, timeline="crank_angle")
    out = {}
    for ent, (t, v) in by_t.items():
        # both reads sort rows the same way here (the crank never stands still in these recordings)
        crank, v2 = by_crank[ent]
        assert np.array_equal(v, v2), f"{ent}: the two timelines order the rows differently"
        out[ent] = (t, crank, v)
    return out


def assert_series_in(table: dict[str, ReadColumn], ent: str, column: str, expected: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """The series ``ent`` is column ``column`` of ``table``: on the rows where it has a value, the same
    instants, crank angles and values as in the recording, bit for bit (float64 in each format; CSV
    holds the shortest text that reads back to the same float64, and ``float()`` rounds correctly)."""
    t, crank, v = expected
    assert column in table, f"{ent}: no column {column!r} (columns: {sorted(table)})"
    col = table[column]
    rows = col.valid
    assert int(rows.sum()) == len(v), f"{ent}: {int(rows.sum())} rows with a value, the recording has {len(v)}"
    np.testing.assert_array_equal(table["t_s"].values[rows], t, err_msg=f"{ent}: instants")
    np.testing.assert_array_equal(table["crank_angle_deg"].values[rows], crank, err_msg=f"{ent}: crank angles")
    np.testing.assert_array_equal(col.values[rows].astype(np.float64), v, err_msg=f"{ent}: values")


def documented_place(entity: str) -> tuple[str, str]:
    """(table, column) of a recorded series as docs/architecture.md ("Export") lays them out: a valve's
    ``cyl/<n>/<kind>/<i>/<rest...>/<leaf>`` in ``c<n>-<kind>-<i>[.<rest>]``, a cylinder's ``cyl/<n>/<rest...>/<leaf>``
    in ``cyl<n>[.<rest>]``, anything else in its parent path with dots; a series named like an index
    column is prefixed with its table's name (``engine/crank_angle_deg`` -> ``engine_crank_angle_deg``)."""
    parts = entity.strip("/").split("/")
    *parent, leaf = parts
    if len(parent) >= 4 and parent[0] == "cyl" and parent[2] in ("intake", "exhaust"):
        table = ".".join([f"c{parent[1]}-{parent[2]}-{parent[3]}", *parent[4:]])
    elif len(parent) >= 2 and parent[0] == "cyl":
        table = ".".join([f"cyl{parent[1]}", *parent[2:]])
    else:
        table = ".".join(parent)
    column = f"{table.replace('.', '_').replace('-', '_')}_{leaf}" if leaf in ("t_s", "crank_angle_deg", "cycle", "cylinder_crank_angle_deg") else leaf
    return table, column
