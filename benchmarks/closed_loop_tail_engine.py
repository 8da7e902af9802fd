"""The closed loop's landing tail in the engine: one cylinder, lockstep, in process, the eivc-closed-loop preset, the
loop on the intake closing off (docs/model.md sections 22.4 and 23).

    PYTHONPATH=. python benchmarks/closed_loop_tail_engine.py [--nodes 1000:0.8 3000:0.6] [--set tau_x_s=1e-3 ...]

Per node: the settled cycles' demand_error (mean, min, max, spread), and from the recorded intake lift per settled
cycle the crank angle from its 1 mm close crossing to the last instant above 0.1 mm and above 20 um, and the
lift 20, 40, 60 and 120 deg after the crossing (a valve hovering above its seat shows there). ``--set`` runs the
engine's closed loop with other ClosedLoop fields (the core's default ClosedLoop replaced in this process), so a
candidate law is checked in the engine before it becomes the default.
"""

from __future__ import annotations

import argparse
import functools
import json
import tomllib
from pathlib import Path

import numpy as np

AFTER_DEG = (20.0, 40.0, 60.0, 120.0)


def run_node(doc: dict, rpm: float, load: float, out: Path) -> dict:
    from camless.app.inprocess import run_in_process
    from camless.app.load_trim import node_scenario
    from camless.app.scenario import parse_scenario

    sc = node_scenario(doc, rpm, load, "closed_loop")
    sc["gas"]["demand"]["feedback"] = False
    res = run_in_process(parse_scenario(sc), out, say=lambda *a, **k: None, install_signal_handlers=False)
    if res.exit_code != 0:
        raise RuntimeError(f"{rpm:g} rpm, load {load:g}: the run failed: {res.message}")
    return json.loads((out / "parts" / "engine.json").read_text())


def intake_tails(out: Path, cylinder: int = 1) -> list[dict]:
    """Per intake close in the recording: the 1 mm crossing's angle, the tails (deg) and the lift after it (mm)."""
    from camless.runtime.keys import parse_valve_name, valve_path
    from camless.runtime.recording import read_scalars

    path = valve_path(*parse_valve_name(f"c{cylinder}-intake-0"))
    a, lift = read_scalars(out / "run.rrd", timeline="crank_angle", entities=[f"/{path}/lift_m"])[f"/{path}/lift_m"]
    a, lift = np.asarray(a, float), np.asarray(lift, float)
    rows = []
    down = np.flatnonzero((lift[:-1] >= 1e-3) & (lift[1:] < 1e-3))
    up = np.flatnonzero((lift[:-1] < 1e-3) & (lift[1:] >= 1e-3))
    for i in down:
        nxt = up[up > i]
        end = nxt[0] if nxt.size else lift.size - 1  # the next opening's 1 mm crossing (or the run's end)
        a1 = a[i] + (1e-3 - lift[i]) * (a[i + 1] - a[i]) / (lift[i + 1] - lift[i])
        seg_a, seg_x = a[i:end], lift[i:end]
        # the next opening starts rising below 1 mm before its crossing: the tail is read up to the lowest point
        stop = int(np.argmin(seg_x) if seg_x.size else 0)
        seg_a, seg_x = seg_a[: stop + 1], seg_x[: stop + 1]
        tail = {}
        for name, level in (("high", 0.1e-3), ("seated", 20e-6)):
            above = np.flatnonzero(seg_x > level)
            tail[name] = float(seg_a[above[-1]] - a1) if above.size else 0.0
        rows.append({"cross_deg": float(a1), "tail_high_deg": tail["high"], "tail_seated_deg": tail["seated"],
                     **{f"lift_{d:g}_mm": float(np.interp(a1 + d, a, lift)) * 1e3 for d in AFTER_DEG}})
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nodes", nargs="*", default=["1000:0.8", "3000:0.6", "3000:0.8", "4000:1.0"], help="rpm:load")
    ap.add_argument("--set", nargs="*", default=[], help="ClosedLoop field=value for the engine's closed loop")
    ap.add_argument("--out", type=Path, default=Path("/tmp/closed-loop-tail-engine"), help="the runs' output folders")
    ap.add_argument("--cycles", action="store_true", help="print every settled cycle too")
    a = ap.parse_args(argv)
    if a.set:
        import valve_actuator.control.closed_loop as cl_mod
        import valve_actuator.control.drive as drive_mod
        import valve_actuator.core as core_mod

        kw = {k: float(v) for k, v in (s.split("=", 1) for s in a.set)}
        patched = functools.partial(cl_mod.ClosedLoop, **kw)
        core_mod.ClosedLoop = patched
        drive_mod.ClosedLoop = patched
    doc = tomllib.loads(Path("camless/app/scenarios/strategies/eivc-closed-loop.toml").read_text())
    label = "_".join(a.set) or "default"
    print(f"ClosedLoop: {label}")
    for node in a.nodes:
        rpm, load = (float(x) for x in node.split(":"))
        out = a.out / label / f"{rpm:g}-{load:g}"
        eng = run_node(doc, rpm, load, out)
        cycles = [c for c in eng["gas"]["cycles"] if c["settled"] and c["cylinder"] == 1]
        err = np.array([c["demand_error"] for c in cycles]) * 100.0
        tails = intake_tails(out)
        # each settled cycle's intake close (cylinder 1's cycle k spans crank angle 720 k to 720 (k + 1))
        by_cycle = {int(r["cross_deg"] // 720.0): r for r in tails}
        cycles = [c for c in cycles if c["cycle"] in by_cycle]
        err = np.array([c["demand_error"] for c in cycles]) * 100.0
        t = [by_cycle[c["cycle"]] for c in cycles]
        hi = np.array([r["tail_high_deg"] for r in t])
        se = np.array([r["tail_seated_deg"] for r in t])
        lifts = {d: np.array([r[f"lift_{d:g}_mm"] for r in t]) for d in AFTER_DEG}
        print(f"{rpm:5.0f} rpm load {load:.1f}: {len(cycles)} settled cycles, demand_error mean {err.mean():+.2f} % "
              f"min {err.min():+.2f} max {err.max():+.2f} spread {err.max() - err.min():.2f} %; 1 mm at "
              f"{np.mean([r['cross_deg'] % 720 for r in t]):.1f} deg; tail > 0.1 mm {hi.min():.1f}-{hi.max():.1f} deg, "
              f"> 20 um {se.min():.1f}-{se.max():.1f} deg; lift after 1 mm (mm, min-max): "
              + ", ".join(f"+{d:g} {v.min():.3f}-{v.max():.3f}" for d, v in lifts.items()), flush=True)
        if a.cycles:
            for c, r in zip(cycles, t):
                print(f"    cycle {c['cycle']}: demand_error {c['demand_error'] * 100:+.2f} %, tail > 0.1 mm "
                      f"{r['tail_high_deg']:.1f} deg, > 20 um {r['tail_seated_deg']:.1f} deg, lift +20/+40/+60 "
                      f"{r['lift_20_mm']:.3f}/{r['lift_40_mm']:.3f}/{r['lift_60_mm']:.3f} mm")


if __name__ == "__main__":
    main()
