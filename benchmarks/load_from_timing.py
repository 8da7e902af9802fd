"""Load from timing, side by side: the throttled baseline against EIVC with an open intake, at equal trapped air.

    PYTHONPATH=. .venv/bin/python benchmarks/load_from_timing.py [--rpm 1000 2000 3000] [--load 0.5 0.7 0.9]

At each speed and load the demand is load x the default engine's full-load trapped air there
(engine/data/full_load_air.toml). The baseline keeps the default timing at that load and throttles
the intake to the pressure that traps the demand (brentq); the camless engine keeps the intake at
ambient and closes the intake early, with the calibrated eivc preset's opening and lift and the
closing that traps the demand (the calibration's own search). Same air, same fuel: the table gives
trapped air, intake pressure or closing, PMEP, IMEP gross and net, and the net gain. The gas model
of docs/model.md section 19 with the PZT valve's ramps (camless.app.load_timing, A38); the last line
is one JSON object. docs/model.md section 20 and the README quote the output.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from camless.app.load_timing import compare, comparison_rows  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rpm", type=float, nargs="+", default=[1000.0, 2000.0, 3000.0])
    ap.add_argument("--load", type=float, nargs="+", default=[0.5, 0.7, 0.9])
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = comparison_rows(compare(args.rpm, args.load))
    print("| rpm | load | trapped air (mg) | throttled: intake (bar), pmep, imep gross, imep net (bar) "
          "| eivc: IVC (deg), trapped (mg), pmep, imep gross, imep net (bar) | imep net gain |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['engine_speed_rpm']:.0f} | {r['load']:.2f} | {r['demand_air_mg']:.1f} | {r['throttled_intake_bar']:.3f}, "
              f"{r['throttled_pmep_bar']:.3f}, {r['throttled_imep_gross_bar']:.3f}, {r['throttled_imep_net_bar']:.3f} | "
              f"{r['eivc_intake_close_deg']:.1f}, {r['eivc_trapped_air_mg']:.1f}, {r['eivc_pmep_bar']:.3f}, "
              f"{r['eivc_imep_gross_bar']:.3f}, {r['eivc_imep_net_bar']:.3f} | {100 * r['imep_net_gain']:.1f} % |")
    print(f"({time.perf_counter() - t0:.1f} s)")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
