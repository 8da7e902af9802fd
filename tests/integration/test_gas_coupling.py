"""The gas force on the valve heads in a run (docs/model.md section 20): lockstep stays bit for bit.

    camless run gas-coupled (processes, Zenoh)     camless run gas-coupled --in-process
      engine: window k -> force trace k --EngineStep.gas_forces--> actuators: events after it
    the two summary.json files must be equal (but for the run id and wall-clock figures)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


def _run(out: Path, *extra: str) -> dict:
    res = subprocess.run([sys.executable, "-m", "camless", "run", "gas-coupled", "--out", str(out), *extra],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    s = json.loads((out / "summary.json").read_text())
    for k in ("run_id", "wall"):
        s.pop(k, None)
    return s


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    base = tmp_path_factory.mktemp("gas-coupling")
    return {"processes": _run(base / "processes"), "in_process": _run(base / "in_process", "--in-process")}


def test_the_coupled_run_is_the_same_on_both_buses(runs) -> None:
    assert runs["processes"]["status"] == "done"
    assert json.dumps(runs["processes"], sort_keys=True) == json.dumps(runs["in_process"], sort_keys=True)


def test_the_exhaust_opens_against_blowdown(runs) -> None:
    ex = runs["in_process"]["events"]["c1-exhaust-0"]
    forced = [r for r in ex if r["gas_window_cycle"] is not None]
    assert len(forced) >= 2 and forced[0]["gas_window_cycle"] == forced[0]["cycle"] - 2  # the previous window's
    # the full-load blowdown on the 32 mm head: 4-5 bar in the cylinder, some -300 N (docs/model.md 19.2)
    assert all(-450.0 < r["gas_force_at_open_N"] < -200.0 for r in forced)
    assert all(r["status"] == ["ok"] for r in ex)  # and the 1000 V drive opens it on its angle
    intake = runs["in_process"]["events"]["c1-intake-0"]
    assert all(abs(r["gas_force_at_open_N"]) < 50.0 for r in intake if r["gas_window_cycle"] is not None)
