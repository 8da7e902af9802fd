"""The gas force on the valve heads (docs/model.md section 20): convergence as the communication step shrinks.

Runs one cylinder at 2000 rpm and full load, in process, with ``[gas] valve_force`` on at 20, 10 and
5 ms steps (and once off), and prints per step: the exhaust's forecast force at its opening, its
opening error and peak lift, the drive energy per exhaust event, and the gas figures (means of the
settled windows). Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/gas_coupling.py [OUT_DIR]``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

SCENARIO = """name = "gas-coupling-{tag}"
duration_s = 0.6
[engine]
cylinders = 1
speed = {{ t_s = [0.0], engine_speed_rpm = [2000.0] }}
load = {{ t_s = [0.0], load = [1.0] }}
[valves]
intake_per_cylinder = 1
exhaust_per_cylinder = 1
[cosim]
step_s = {step}
[gas]
valve_force = {force}
"""
FIGURES = ("volumetric_efficiency", "trapped_air_mg", "residual_fraction", "imep_net_bar", "pmep_bar")


def run(out: Path, tag: str, step: float, force: bool) -> dict:
    sc = out / f"{tag}.toml"
    sc.write_text(SCENARIO.format(tag=tag, step=step, force=str(force).lower()))
    subprocess.run([sys.executable, "-m", "camless", "run", str(sc), "--in-process", "--out", str(out / tag)], check=True,
                   stdout=subprocess.DEVNULL)
    return json.loads((out / tag / "summary.json").read_text())


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="gas-coupling-"))
    out.mkdir(parents=True, exist_ok=True)
    cases = [("off-20ms", 0.02, False), ("on-20ms", 0.02, True), ("on-10ms", 0.01, True), ("on-5ms", 0.005, True)]
    rows = {}
    for tag, step, force in cases:
        s = run(out, tag, step, force)
        ex = [r for r in s["events"]["c1-exhaust-0"] if r["cycle"] >= 4]  # settled: the forecast from a settled window
        g = s["gas"]["by_cylinder"][0] if isinstance(s["gas"]["by_cylinder"], list) else s["gas"]["by_cylinder"]["1"]
        rows[tag] = {
            "exhaust_force_at_open_N": [r.get("gas_force_at_open_N") for r in ex],
            "exhaust_open_error_deg": [round(r["open_error_deg"], 3) for r in ex],
            "exhaust_peak_lift_mm": [round(r["peak_lift_m"] * 1e3, 3) for r in ex],
            "exhaust_drive_J": sum(r["electrical_energy_J"] for r in ex) / len(ex),
            **{k: g[k] for k in FIGURES},
        }
    print(json.dumps(rows, indent=1))
    ref = rows["on-5ms"]
    for tag in ("on-20ms", "on-10ms"):
        print(tag, "vs on-5ms:", {k: f"{abs(rows[tag][k] - ref[k]) / abs(ref[k]):.2e}" for k in (*FIGURES, "exhaust_drive_J")})
    print("off vs on-5ms:", {k: f"{abs(rows['off-20ms'][k] - ref[k]) / abs(ref[k]):.2e}" for k in (*FIGURES, "exhaust_drive_J")})


if __name__ == "__main__":
    main()
