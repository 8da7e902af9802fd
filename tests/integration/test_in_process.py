"""The same scenario over both buses: real processes over Zenoh, and every role in one process.

```
 camless run default                     camless run default --in-process
   launcher + Zenoh router (127.0.0.1)      one process, InMemoryBus
   |-- engine    (process)                  engine, scheduler and 8 actuators:
   |-- scheduler (process)                  the same role code, handed the
   '-- 8 actuators (processes)              in-memory bus and the Inline dispatcher
                 \\                             /
                  summary.json  ==  summary.json  ==  tests/data/default_lockstep_summary.json
```

The reference was made by the multi-process lockstep run before the code was split into the
runtime, role and application layers; the engine's results depend on the messages only. The two
runs here must agree bit for bit (same machine, same libraries); against the stored reference
every field but the run id and the wall-clock figures must match, floats within what a change of
the numerical libraries moves them (below).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from camless.runtime.recording import read_scalars

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "tests" / "data" / "default_lockstep_summary.json"
NOT_RESULTS = ("run_id", "wall")  # the run's name and wall-clock figures: everything else is a result
LAYOUT_LIMIT_B = 2_000_000  # bytes: the blueprint's fixed size (1.51 MB measured), whatever the run's length
# bytes of run.rrd per valve-second besides the layout (docs/architecture.md, "Recordings that stay small"): the
# 100 kB asked for. 91.6-93.4 kB measured over six runs of this 3 s run, the shortest the recording is held to,
# where the ~3 kB each of a valve's 8 entities costs weighs most (the 60 s 16-valve run: 88.7 kB, see the docs).
# The run is lockstep and its samples the same bit for bit; the 2 % spread is rerun packing the same rows a
# little differently from run to run, and the rest of the margin is for small changes in what is recorded.
RECORDING_LIMIT_B = 100_000


def results(summary_path: Path) -> dict:
    s = json.loads(summary_path.read_text())
    for k in NOT_RESULTS:
        s.pop(k, None)
    return json.loads(json.dumps(s, sort_keys=True))


@pytest.fixture(scope="module")
def both_runs(tmp_path_factory) -> dict[str, Path]:
    outs = {}
    for how, extra in (("processes", []), ("in_process", ["--in-process"])):
        out = tmp_path_factory.mktemp(how) / "default"
        res = subprocess.run([sys.executable, "-m", "camless", "run", "default", "--out", str(out), *extra],
                             capture_output=True, text=True, timeout=900, cwd=ROOT)
        assert res.returncode == 0, res.stdout + res.stderr
        outs[how] = out
    return outs


# How far a float may move with the numerical libraries' builds (numpy's SIMD sin/cos/exp, scipy's expm,
# which differ by an ulp between releases) and not with the model: a fresh venv on 2026-12-23 (numpy
# 2.4.6, scipy 1.17.1, numba 0.68.1) moved every float of the reference, at most by 5.4e-4 deg of a close
# angle, 6.3e-8 m of peak lift, 2.0e-4 m/s of seating velocity and 1.9e-4 of an event's energy (the trials
# accept a crossing within 0.2 deg, so an ulp can tip a trial and shift an event by that much). The
# tolerances are 5-20 times those and far below any change of the model worth a look (0.01 deg, 1 um).
ABS_TOL = {"_deg": 0.01, "_m": 1e-6, "_m_s": 2e-3, "_rpm": 1e-3}  # by the unit at the end of the field's name
REL_TOL = 2e-3  # everything else (energies, powers, counts as floats)


def _close(a: float, b: float, where: str) -> bool:
    name = where.rsplit(".", 1)[-1].split("[", 1)[0]
    abs_tol = next((tol for unit, tol in ABS_TOL.items() if name.endswith(unit)), 0.0)
    return math.isclose(a, b, rel_tol=REL_TOL if abs_tol == 0.0 else 0.0, abs_tol=abs_tol)


def differences(ref, got, where: str = "") -> list[str]:
    """Where ``got`` differs from ``ref`` in what ``ref`` holds (fields added since are not compared);
    floats within the tolerances above, everything else exactly."""
    if isinstance(ref, dict) and isinstance(got, dict):
        return [d for k in ref for d in (differences(ref[k], got[k], f"{where}.{k}") if k in got else [f"{where}.{k} missing"])]
    if isinstance(ref, list) and isinstance(got, list) and len(ref) == len(got):
        return [d for i, (a, b) in enumerate(zip(ref, got)) for d in differences(a, b, f"{where}[{i}]")]
    if isinstance(ref, float) and isinstance(got, float) and _close(ref, got, where):
        return []
    return [] if ref == got else [f"{where}: {ref!r} != {got!r}"]


@pytest.mark.parametrize("how", ["processes", "in_process"])
def test_the_default_scenario_gives_the_reference_summary(both_runs, how: str) -> None:
    got, ref = results(both_runs[how] / "summary.json"), results(REFERENCE)
    assert got["status"] == "done" and got["events_commanded"] == ref["events_commanded"] > 300
    diff = differences(ref, got)
    assert not diff, f"{how}: differs from the reference: {diff[:5]}"


def test_both_buses_give_the_same_summary(both_runs) -> None:
    a, b = (results(both_runs[how] / "summary.json") for how in ("processes", "in_process"))
    assert a == b  # every field, those added after the reference too
    assert a["events_lost"] == 0 and all(v["executed"] + v["pending_at_end"] == v["commanded"] for v in a["valves"])


def test_both_buses_record_the_same_telemetry(both_runs) -> None:
    a, b = (read_scalars(both_runs[how] / "run.rrd") for how in ("processes", "in_process"))
    assert set(a) == set(b) and any(p.endswith("intake/0/lift_m") for p in a)
    for path in a:
        assert np.array_equal(a[path][0], b[path][0]) and np.array_equal(a[path][1], b[path][1]), path  # bit for bit


def test_the_in_process_run_started_no_process_and_no_router(both_runs) -> None:
    out = both_runs["in_process"]
    assert not (out / "run.json").exists()  # run.json tells tools how to reach a run over Zenoh: there is none
    assert sorted(p.name for p in (out / "parts").glob("*.json"))[:2] == ["c1-exhaust-0@1.json", "c1-intake-0@1.json"]
    assert not any((out / "logs").iterdir())  # no process wrote a log


def test_the_gas_exchange_ran_on_every_cylinder_from_the_simulated_lift(both_runs) -> None:
    s = results(both_runs["processes"] / "summary.json")
    g = s["gas"]
    assert g["run"] and g["skipped_windows"] == 0 and sorted(g["by_cylinder"]) == ["1", "2", "3", "4"]
    for c in g["by_cylinder"].values():
        # 3 s from 1000 to 3000 rpm: about 50 cycles a cylinder, 3 of them warm-up; a throttled engine's
        # charge (VE against the manifold's density; docs/model.md section 19 gives 0.84-0.89 at full load, 1000-3000 rpm)
        assert c["cycles"] >= 40 and 0.6 < c["volumetric_efficiency"] < 0.95
        assert c["pmep_bar"] < 0.0 < c["imep_net_bar"] < c["imep_gross_bar"] and 20.0 < c["peak_pressure_max_bar"] < 120.0
    scalars = read_scalars(both_runs["processes"] / "run.rrd")
    assert any(p.endswith("cyl/1/gas/pressure_bar") for p in scalars)
    wall = json.loads((both_runs["processes"] / "summary.json").read_text())["wall"]
    # what the integration cost the engine: CPU on its worker thread, never more than the wall time around the same
    # calls (10 ms: the two clocks read one after the other at each end, over ~200 windows) nor than the whole process
    assert 0.0 < wall["engine_gas_cpu_s"] <= wall["engine_gas_s"] + 0.01, wall
    assert wall["engine_gas_cpu_s"] < wall["engine_cpu_s"], wall
    assert any(p.endswith("cyl/4/gas/cycle/volumetric_efficiency") for p in scalars)


@pytest.mark.parametrize("how", ["processes", "in_process"])
def test_the_recording_stays_small_per_valve_second(both_runs, how: str) -> None:
    s = results(both_runs[how] / "summary.json")
    valve_s = s["valve_count"] * s["simulated_s"]
    size = (both_runs[how] / "run.rrd").stat().st_size
    # the review layout (the blueprint, written once by the launcher: about 470 chunks, one per view
    # property) is a fixed cost, not one that grows with the run: the limit is on the rest
    layout = (both_runs[how] / "parts" / "launcher.rrd").stat().st_size
    per = (size - layout) / valve_s
    print(f"{how}: run.rrd {size / 1e6:.2f} MB for {valve_s:g} valve-seconds, {layout / 1e6:.2f} MB of it the layout: "
          f"{per / 1e3:.1f} kB per valve-second besides, {1 - per / RECORDING_LIMIT_B:.0%} under the limit")
    assert layout < LAYOUT_LIMIT_B
    assert per < RECORDING_LIMIT_B
