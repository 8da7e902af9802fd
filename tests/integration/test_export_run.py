"""camless export on a real run: the default scenario (I4, 8 valves) for 0.25 s in one process, exported
by the CLI to MDF4, Parquet and CSV and read back with asammdf, pyarrow and the csv module.

```
 camless run default --in-process --duration-s 0.25 --out DIR      (run.rrd, summary.json)
 camless export DIR --to mdf4 | parquet | csv                      (the README's commands)
   read back == read_scalars(DIR/run.rrd): every series, its instants, crank angles and values
   events == summary.json's, cylinder phases == the scenario's firing order
```
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from camless.app import cli
from camless.app.scenario import load_scenario
from engine.firing import cylinder_phases_deg
from tests.support.exports import ReadColumn, assert_series_in, documented_place, expected_series, read_csv, read_mdf4, read_parquet

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
TEXT_COLUMNS = frozenset({"valve", "kind", "status", "note", "entity", "level", "text"})


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    """The run, exported by the README's own commands (its `out/default` and `--out` put in a temporary folder)."""
    tmp = tmp_path_factory.mktemp("export-run")
    out = tmp / "default"
    res = subprocess.run([sys.executable, "-m", "camless", "run", "default", "--in-process", "--duration-s", "0.25", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    commands = [line.split("#")[0].split()[1:] for line in (ROOT / "README.md").read_text().splitlines()
                if line.startswith(".venv/bin/camless export ")]
    assert sorted(c[c.index("--to") + 1] for c in commands) == ["csv", "mdf4", "parquet"]
    folders = {}  # format -> the folder its command wrote
    for argv in commands:
        fmt = argv[argv.index("--to") + 1]
        argv = [str(out) if a == "out/default" else str(tmp / "other" / fmt) if a.startswith("/tmp/") else a for a in argv]
        assert cli.main(argv) == 0, argv
        folders[fmt] = Path(argv[argv.index("--out") + 1]) if "--out" in argv else out / "export" / fmt
    return out, folders


def _read(fmt: str, folder: Path) -> dict[str, list]:
    if fmt == "mdf4":
        return read_mdf4(folder / "run.mf4")
    tables = read_parquet(folder) if fmt == "parquet" else read_csv(folder, TEXT_COLUMNS)
    return {name: [cols] for name, cols in tables.items()}


@pytest.mark.parametrize("fmt", ["mdf4", "parquet", "csv"])
def test_the_export_holds_every_recorded_series_and_every_event(fmt: str, run) -> None:
    run, folders = run
    tables = _read(fmt, folders[fmt])
    recorded = expected_series(run / "run.rrd")
    assert any(e.endswith("/lift_m") for e in recorded) and "/engine/engine_speed_rpm" in recorded
    for ent, series in recorded.items():
        table, column = documented_place(ent)
        assert table in tables, f"{ent}: no table {table!r}"
        having = [g for g in tables[table] if column in g]
        assert len(having) == 1, f"{ent}: {column} in {len(having)} groups of {table}"
        assert_series_in(having[0], ent, column, series)
    summary = json.loads((run / "summary.json").read_text())
    for valve, reports in summary["events"].items():
        if fmt == "mdf4":
            rows = tables[f"events.{valve}"][0]
            cycles = rows["cycle"].values
        else:
            ev = tables["events"][0]
            cycles = ev["cycle"].values[ev["valve"].values == valve]
            rows = {k: ReadColumn(c.values[ev["valve"].values == valve], c.valid[ev["valve"].values == valve], c.unit) for k, c in ev.items()}
        assert sorted(cycles.astype(int)) == [r["cycle"] for r in reports]
        by_cycle = {int(k): i for i, k in enumerate(cycles)}
        for r in reports:
            i = by_cycle[r["cycle"]]
            for key in ("open_error_deg", "close_error_deg", "peak_lift_m", "seating_velocity_m_s", "electrical_energy_J"):
                assert rows[key].values[i] == r[key], f"{valve} cycle {r['cycle']} {key}"


def test_the_phases_found_in_the_recording_are_the_scenarios(run) -> None:
    out, folders = run
    manifest = json.loads((folders["parquet"] / "manifest.json").read_text())
    want = cylinder_phases_deg(load_scenario(ROOT / "scenarios" / "default.toml").engine.firing_order)
    assert manifest["cylinder_phases_deg"] == {str(c): p for c, p in sorted(want.items())}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"]["cylinder_phase_deg"] == {str(c): p for c, p in want.items()}  # what the export used
    # and the recording agrees on its own: the valves pass 1 mm where the reports say, at those phases only
    from camless.app.export import _SummaryEvents, _infer_phases
    from camless.runtime.recording import read_recording

    found, warnings = _infer_phases(read_recording(out / "run.rrd"), _SummaryEvents.model_validate(summary), len(want))
    assert found == want and not warnings
    assert not [w for w in manifest["warnings"] if "unit" in w or "phase" in w]
    c3 = read_parquet(folders["parquet"])["c3-intake-0"]
    # the export subtracts the cycle start instead of taking a modulo: equal to round-off of angles < 2000 deg
    np.testing.assert_allclose(c3["cylinder_crank_angle_deg"].values, (c3["crank_angle_deg"].values - want[3]) % 720.0, rtol=0, atol=1e-9)
