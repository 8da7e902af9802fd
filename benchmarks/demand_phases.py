"""How the trapped air followed its demand, phase by phase, in a run of the I4 load-from-timing scenario.

    bin/camless run load-from-timing --in-process --out OUT
    PYTHONPATH=. .venv/bin/python benchmarks/demand_phases.py OUT [--moved-from LOOP_ON_OUT]

A settled cycle belongs to a phase by its window's start and end (the cycles whose window straddles a
phase boundary are left out). A cycle that the scheduler commanded at another load than its window's
(a load step reached it in the two or three cycles between its command and its window: the loop's
history in parts/scheduler.json says which) is counted apart: it misses by the step. Errors are
(trapped - demand) / demand, in per cent (docs/model.md section 21).
"""
import argparse
import json
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("out", type=Path, help="the run's folder (camless run --out)")
ap.add_argument("--moved-from", type=Path, default=None, help="take which cycles a load step reached after their command from "
                "this run of the same scenario with the loop on (a run with the loop off keeps no loop history)")
args = ap.parse_args()
out = args.out
eng = json.loads((out / "parts/engine.json").read_text())
sch = json.loads(((args.moved_from or out) / "parts/scheduler.json").read_text()).get("charge_control", [])
moved = {(h["cylinder"], h["cycle"]) for h in sch if h.get("load_moved")}
# the phases of scenarios/load-from-timing.toml (t_s from, to)
phases = {"1000 rpm, load 0.5": (0.0, 0.5), "1000 rpm, load 0.8": (0.6, 1.0), "ramp 1000 -> 3000 rpm, load 0.8": (1.0, 2.0),
          "3000 rpm, load 0.8": (2.0, 2.4), "3000 rpm after the step to 0.6": (2.5, 3.0)}
cyc = [c for c in eng["gas"]["cycles"] if c["settled"]]
print("| phase | cycles | mean, each | within 3 % | commanded before a load step reached them |")
print("|---|---|---|---|---|")
for name, (a, b) in phases.items():
    rs = [c for c in cyc if c["t_start_s"] >= a and c["t_end_s"] <= b]
    keep = [100 * c["demand_error"] for c in rs if (c["cylinder"], c["cycle"]) not in moved]
    mv = [100 * c["demand_error"] for c in rs if (c["cylinder"], c["cycle"]) in moved]
    if keep:
        moved_txt = ", ".join(f"{e:+.1f} %" for e in mv) or "none"
        print(f"| {name} | {len(keep)} | {sum(keep) / len(keep):+.2f} %, {min(keep):+.1f} .. {max(keep):+.1f} % "
              f"| {sum(abs(e) <= 3.0 for e in keep)} | {len(mv)}: {moved_txt} |")
mv = [100 * c["demand_error"] for c in cyc if (c["cylinder"], c["cycle"]) in moved]
print(f"commanded before a load step reached them, over the run: {len(mv)} cycles" + (f", {min(mv):+.1f} .. {max(mv):+.1f} %" if mv else ""))
rest = [100 * c["demand_error"] for c in cyc if (c["cylinder"], c["cycle"]) not in moved]
print(f"the other settled cycles: {len(rest)}, {sum(abs(e) <= 3.0 for e in rest)} within 3 %")
