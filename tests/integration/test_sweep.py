"""Sweeps with the real engine: on a Ray head started here, on this machine's worker processes, and
each point again on its own.

```
 sweep.toml: single-cylinder x strategy {scenario, eivc} x {1000, 1500} rpm x load {0.5, 0.8}   (8 points)
             + one point the strategy checks refuse (10 mm at 3000 rpm does not fit the window)
                 |
   Ray head on 127.0.0.1 (this test's child)      this process, one point at a time
   2 CPUs: run_point as Ray tasks                 run_in_process(point.scenario)
                 |                                        |
   points.parquet / points.csv  ------ bit for bit ------ outcomes(summary)
                 |
   a local sweep of the same file, stopped after two points (as Ctrl-C stops it), then resumed:
   it runs only the rest, and every row equals the Ray sweep's
```
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from camless.app.inprocess import run_in_process
from camless.app.scenario import ScenarioError
from camless.app.sweep import RESULTS, load_sweep, outcomes, run_sweep
from tests.support.ray_head import local_ray_head, ray_missing

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SWEEP = """
name = "test-sweep"
scenario = "single-cylinder"
[set]
duration_s = 0.16            # the first gas-exchange window (local 180-900 deg) closes at 0.15 s at 1000 rpm
"gas.warmup_cycles" = 0      # so that it counts: the gas figures are outcomes too
[grid]
strategy = ["scenario", "eivc"]
engine_speed_rpm = [1000, 1500]
load = [0.5, 0.8]
[[points]]                   # 10 mm at every speed: refused by the actuator-feasibility check, the sweep goes on
strategy = "tall.toml"
engine_speed_rpm = 3000
"""
TALL = 'name = "tall"\n[intake]\nlift_m = 0.010\n'
N_GRID = 8


class Stop(Exception):
    """What a Ctrl-C raises inside run_sweep's check (the CLI's cooperative_stop raises Interrupted)."""


def _require_ray() -> None:
    reason = ray_missing()
    if reason is None:
        return
    if os.environ.get("CAMLESS_REQUIRE_RAY") == "1":
        pytest.fail(f"CAMLESS_REQUIRE_RAY=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    (d / "tall.toml").write_text(TALL)
    (d / "sweep.toml").write_text(SWEEP)
    return d / "sweep.toml"


@pytest.fixture(scope="module")
def ray_sweep(sweep_file, tmp_path_factory):
    _require_ray()
    out = tmp_path_factory.mktemp("ray") / "out"
    # the Ray workers import camless from this checkout, as the test process does
    with local_ray_head(num_cpus=2, extra_env={"PYTHONPATH": str(ROOT)}) as address:
        result = run_sweep(load_sweep(sweep_file), out, ray_address=address, figures=False)
    return result


def _results(row: dict) -> dict:
    return {k: row[k] for k in RESULTS}


def test_a_ray_sweep_has_a_row_per_point_and_a_failing_point_says_why(ray_sweep) -> None:
    rows = ray_sweep.rows
    assert [r["index"] for r in rows] == list(range(N_GRID + 1)) and ray_sweep.ran == N_GRID + 1
    grid, bad = rows[:N_GRID], rows[N_GRID]
    assert all(r["status"] == "done" for r in grid), [r["error"] for r in grid]
    assert bad["status"] == "failed" and "timing: actuator:" in bad["error"] and "does not fit" in bad["error"]
    assert all(bad[k] is None for k in RESULTS)
    assert {(r["strategy"], r["engine_speed_rpm"], r["load"]) for r in grid} == {
        (s, rpm, load) for s in ("scenario", "eivc") for rpm in (1000, 1500) for load in (0.5, 0.8)}
    for r in grid:
        assert r["events_executed"] >= 2 and r["events_lost"] == 0 and r["gas_cycles"] >= 1
        assert 0.0 < r["open_error_max_abs_deg"] < 0.2 and 0.0 < r["close_error_max_abs_deg"] < 0.8  # the lockstep tolerance (README)
        assert r["volumetric_efficiency"] > 0.0 and r["pmep_bar"] < 0.0 < r["imep_net_bar"]
    # early intake closing traps less charge than the shipped timing at the same speed and part load
    by = {(r["strategy"], r["engine_speed_rpm"], r["load"]): r for r in grid}
    assert by[("eivc", 1000, 0.5)]["trapped_air_mg"] < by[("scenario", 1000, 0.5)]["trapped_air_mg"]
    workers = {r["worker"] for r in grid}
    assert all(w.split(":")[1] != str(os.getpid()) for w in workers)  # Ray's worker processes ran them, not this one


def test_the_table_files_hold_the_rows(ray_sweep) -> None:
    parquet = pq.read_table(ray_sweep.out_dir / "points.parquet").to_pylist()
    csv = pacsv.read_csv(ray_sweep.out_dir / "points.csv").to_pylist()
    assert len(parquet) == len(csv) == N_GRID + 1
    for row, p, c in zip(ray_sweep.rows, parquet, csv):
        assert p == row  # Parquet keeps every float exactly
        assert c["key"] == row["key"] and c["status"] == row["status"] and c["events_commanded"] == row["events_commanded"]
    journal = [json.loads(line) for line in (ray_sweep.out_dir / "points.jsonl").read_text().splitlines()]
    assert sorted(j["index"] for j in journal) == list(range(N_GRID + 1))


def test_every_point_equals_the_same_point_run_alone_bit_for_bit(ray_sweep, sweep_file, tmp_path) -> None:
    sweep = load_sweep(sweep_file)
    for point, row in zip(sweep.points[:N_GRID], ray_sweep.rows):
        res = run_in_process(point.scenario, tmp_path / f"p{point.index}", say=lambda text: None, install_signal_handlers=False,
                             merge=False)
        assert res.summary["status"] == "done"
        assert outcomes(res.summary) == _results(row), point.label()  # every result column, == on floats
        shutil.rmtree(tmp_path / f"p{point.index}")
    with pytest.raises(ScenarioError) as refused:
        run_in_process(sweep.points[N_GRID].scenario, tmp_path / "bad", say=lambda text: None, install_signal_handlers=False)
    assert str(refused.value).splitlines()[1:] == ray_sweep.rows[N_GRID]["error"].splitlines()[1:]  # the same reasons


def test_a_stopped_local_sweep_keeps_its_points_and_a_resumed_one_runs_only_the_rest(ray_sweep, sweep_file, tmp_path) -> None:
    sweep = load_sweep(sweep_file)
    out = tmp_path / "local"
    seen: list[dict] = []

    def stop_after_two() -> None:
        if len(seen) >= 2:
            raise Stop

    with pytest.raises(Stop):
        run_sweep(sweep, out, workers=1, on_row=lambda row, p: seen.append(row), check_stop=stop_after_two, figures=False)
    pid = int(seen[0]["worker"].split(":")[1])
    assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2]  # the worker was ended
    table = pq.read_table(out / "points.parquet").to_pylist()
    assert [r["status"] for r in table].count("not run") == len(sweep.points) - len(seen)  # the finished points are written
    assert not [p for p in (out / "points").glob("*")]  # nothing half-done is left (the point in flight when it stopped)

    resumed = run_sweep(sweep, out, workers=1, figures=True, points_per_worker=4)
    assert resumed.skipped == len(seen) and resumed.ran == len(sweep.points) - len(seen)
    ran_now = [r for r in resumed.rows if r["key"] not in {s["key"] for s in seen}]
    assert len({r["worker"] for r in ran_now}) == 2  # 7 points, 4 a worker: the first worker was replaced once
    for a, b in zip(resumed.rows, ray_sweep.rows):
        assert a["key"] == b["key"] and a["status"] == b["status"] and _results(a) == _results(b)  # locally as on Ray, bit for bit
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figures == ["engine_speed_rpm.png", "load.png", "strategy.png"] and all((out / "figures" / f).stat().st_size > 10_000 for f in figures)

    again = run_sweep(sweep, out, workers=1, figures=False)  # the failed point is a result too: not run again unless asked
    assert again.ran == 0 and again.skipped == len(sweep.points)
