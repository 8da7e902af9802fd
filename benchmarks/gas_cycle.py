"""Cost and convergence of the 0D gas-exchange model (engine/gas.py): one cylinder, one cycle window.

    .venv/bin/python benchmarks/gas_cycle.py [--repeats 21]

Cases: the default engine (86 x 86 mm, one intake and one exhaust valve) with the shipped timing
(scheduler/timing_map.py) at full load and 1000, 2000, 3000, 4000 and 6000 rpm, unthrottled; and
part load 0.4 at 2000 rpm throttled (the full-load timing, the intake at 0.585 bar), with the
idealised lift of engine.gas.idealised_lift_m. Each case is first run to its periodic cycle.

Cost: the wall time of one ``run_cycle`` from the periodic state (the compiled integration plus the
Python that builds the figures, the lifts already resampled), median of ``--repeats``, cases
interleaved (the machine is shared: medians of interleaved runs, as benchmarks/ elsewhere); and
the time ``prepare_lifts`` takes (resampling the lift histories, once per cycle when the lifts
change, as the actuators' would). The compile (first call in a process with an empty numba
cache) and the cached load are printed once.

Convergence: each case run to its periodic cycle at base steps of 2, 1 (the default), 0.5 and
0.25 deg; the relative change of the trapped mass and of the net IMEP when the step is halved,
and of the pumping mep as a fraction of the net IMEP.

Figures: the full-load cycle at each speed (one and two valves per kind), the volumetric
efficiency with the intake closing moved to the model's best (the search of
``camless.app.load_timing full-load``, which the shipped full-load closings come from), and part load at 2000 rpm
throttled against the same trapped air with an unthrottled intake that closes early (EIVC, the
closing found by brentq). The last line is one JSON object. docs/model.md section 19 quotes the output.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from camless.app.load_timing import FullLoadModel, best_full_load_closing  # noqa: E402
from engine.gas import GasExchangeModel, idealised_valve_lifts  # noqa: E402
from engine.gas_config import GasExchangeConfig, Numerics  # noqa: E402
from engine.geometry import EngineGeometry  # noqa: E402
from scheduler.timing_map import default_maps  # noqa: E402

CASES = [  # (label, rpm, load, load control)
    ("1000 rpm full", 1000.0, 1.0, "valves"),
    ("2000 rpm full", 2000.0, 1.0, "valves"),
    ("3000 rpm full", 3000.0, 1.0, "valves"),
    ("4000 rpm full", 4000.0, 1.0, "valves"),
    ("6000 rpm full", 6000.0, 1.0, "valves"),
    ("2000 rpm 0.4 throttled", 2000.0, 0.4, "throttle"),
]
STEPS_DEG = [2.0, 1.0, 0.5, 0.25]

_COMPILE = """
import time
t = time.perf_counter()
from engine.gas import GasExchangeModel, idealised_valve_lifts
from engine.geometry import EngineGeometry
m = GasExchangeModel(EngineGeometry()); c = m.config
t1 = time.perf_counter()
m.run_cycle(2000.0, c.manifold_states(1.0, "valves"), idealised_valve_lifts(c.valves, (349, 584, 0.01), (137, 371, 0.01)))
print(time.perf_counter() - t1)
"""


def _first_call_s(env: dict) -> float:
    out = subprocess.run([sys.executable, "-c", _COMPILE], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _setup(model: GasExchangeModel, rpm: float, load: float, control: str):
    maps = default_maps()
    man = model.config.manifold_states(load, control)  # type: ignore[arg-type]
    lifts = idealised_valve_lifts(model.config.valves, tuple(maps.intake.at(rpm, 1.0)), tuple(maps.exhaust.at(rpm, 1.0)))
    return man, lifts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()

    import os
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        cold, warm = _first_call_s(env), _first_call_s(env)
    print(f"first cycle in a new process: {cold:.2f} s with an empty numba cache (compile), {warm:.2f} s cached")

    geometry = EngineGeometry()
    model = GasExchangeModel(geometry, GasExchangeConfig())
    prepared = []
    for label, rpm, load, control in CASES:
        man, lifts = _setup(model, rpm, load, control)
        prep = model.prepare_lifts(lifts)
        per = model.run_to_periodic(rpm, man, prep, rel_tol=1e-10)
        prepared.append((label, rpm, man, lifts, prep, per))
    cycle_s = {p[0]: [] for p in prepared}
    prep_s = {p[0]: [] for p in prepared}
    for _ in range(args.repeats):  # interleaved
        for label, rpm, man, lifts, prep, per in prepared:
            t0 = time.perf_counter()
            model.run_cycle(rpm, man, prep, per.start_state)
            t1 = time.perf_counter()
            model.prepare_lifts(lifts)
            t2 = time.perf_counter()
            cycle_s[label].append(t1 - t0)
            prep_s[label].append(t2 - t1)

    print(f"\ncost per cylinder-cycle (default step {model.config.numerics.step_deg:g} deg, median of {args.repeats}, interleaved)")
    print(f"{'case':24s} {'cycle ms':>9s} {'lifts ms':>9s} {'RK4 steps':>10s} {'us/step':>8s} {'cycles to periodic':>19s}")
    results: dict = {"first_call_s": {"compile": cold, "cached": warm}, "cases": {}}
    for label, rpm, man, lifts, prep, per in prepared:
        c = statistics.median(cycle_s[label])
        p = statistics.median(prep_s[label])
        n = per.figures.rk4_steps
        print(f"{label:24s} {c * 1e3:9.2f} {p * 1e3:9.2f} {n:10d} {c / n * 1e6:8.2f} {per.cycles_run:19d}")
        results["cases"][label] = {"cycle_ms": c * 1e3, "prepare_lifts_ms": p * 1e3, "rk4_steps": n, "cycles_to_periodic": per.cycles_run}

    print("\nconvergence: relative change when the base step is halved (each run to its periodic cycle)")
    print(f"{'case':24s} {'step deg':>11s} {'trapped mass':>13s} {'imep net':>10s} {'pmep/imep':>10s}   VE       imep net bar")
    for label, rpm, load, control in CASES:
        prev = None
        rows = []
        for h in STEPS_DEG:
            m = GasExchangeModel(geometry, GasExchangeConfig(numerics=Numerics(step_deg=h)))
            man, lifts = _setup(m, rpm, load, control)
            f = m.run_to_periodic(rpm, man, lifts, rel_tol=1e-10).figures
            if prev is None:
                d = ("", "", "")
            else:
                d = (f"{abs(f.trapped_mass_kg / prev.trapped_mass_kg - 1):13.1e}", f"{abs(f.imep_net_Pa / prev.imep_net_Pa - 1):10.1e}",
                     f"{abs(f.pmep_Pa - prev.pmep_Pa) / abs(f.imep_net_Pa):10.1e}")
                rows.append({"step_deg": h, "trapped_mass": abs(f.trapped_mass_kg / prev.trapped_mass_kg - 1),
                             "imep_net": abs(f.imep_net_Pa / prev.imep_net_Pa - 1)})
            step = f"{h:g}" if prev is None else f"{2 * h:g} -> {h:g}"
            print(f"{label:24s} {step:>11s} {d[0]:>13s} {d[1]:>10s} {d[2]:>10s}   {f.volumetric_efficiency:.4f}   {f.imep_net_Pa / 1e5:.4f}")
            prev = f
        results["cases"][label]["halving"] = rows
    results["figures"] = figures(geometry)
    print(json.dumps(results))
    return 0


def figures(geometry: EngineGeometry) -> dict:
    from scipy.optimize import brentq

    maps = default_maps()
    out: dict = {"full_load": {}, "part_load_2000": {}}
    print("\nfull load, unthrottled, shipped timing (periodic cycles)")
    print(f"{'valves':>6s} {'rpm':>5s} {'IVC':>4s} {'VE':>6s} {'VE best':>8s} {'at IVC':>7s} {'resid':>6s} {'imep g':>7s} {'pmep':>7s}"
          f" {'p max':>6s} {'at':>5s} {'eta g':>6s} {'T exh':>6s} {'ECR':>5s}")
    for n in (1, 2):
        cfg = GasExchangeConfig.for_valves(n, n)
        model = GasExchangeModel(geometry, cfg)
        man = cfg.manifold_states(1.0, "valves")
        for rpm in (1000.0, 2000.0, 3000.0, 4000.0, 6000.0):
            ti, te = tuple(maps.intake.at(rpm, 1.0)), tuple(maps.exhaust.at(rpm, 1.0))
            f = model.run_to_periodic(rpm, man, idealised_valve_lifts(cfg.valves, ti, te)).figures
            # the closing of best eta_v as the maps' calibration finds it (each closing with the lift the actuator holds
            # in its window, whole degrees): the shipped full-load row is that of 1 + 1 valves
            top, _ = best_full_load_closing(FullLoadModel(n, n, maps=maps), rpm)
            best, ve_best = int(top.intake_close_deg), top.volumetric_efficiency
            print(f"{n:6d} {rpm:5.0f} {ti[1]:4.0f} {f.volumetric_efficiency:6.3f} {ve_best:8.3f} {best:7d} {f.residual_fraction:6.3f}"
                  f" {f.imep_gross_Pa / 1e5:7.2f} {f.pmep_Pa / 1e5:7.3f} {f.peak_pressure_Pa / 1e5:6.1f} {f.peak_pressure_deg_atdc:5.1f}"
                  f" {f.gross_indicated_efficiency:6.3f} {f.exhaust_mean_T_K:6.0f} {f.effective_compression_ratio:5.2f}")
            out["full_load"][f"{n}x{rpm:.0f}"] = {"ve": f.volumetric_efficiency, "ve_best": ve_best, "ivc_best_deg": best,
                                                 "residual": f.residual_fraction, "imep_gross_bar": f.imep_gross_Pa / 1e5,
                                                 "pmep_bar": f.pmep_Pa / 1e5, "p_max_bar": f.peak_pressure_Pa / 1e5}
    cfg = GasExchangeConfig()
    model = GasExchangeModel(geometry, cfg)
    rpm = 2000.0
    ti, te = tuple(maps.intake.at(rpm, 1.0)), tuple(maps.exhaust.at(rpm, 1.0))
    print("\npart load at 2000 rpm: throttled with the full-load timing, against EIVC at ambient intake pressure, same trapped air")
    print(f"{'load':>5s} {'p_i bar':>8s} {'air mg':>7s} | {'resid':>6s} {'pmep':>7s} {'imep n':>7s} | {'IVC':>6s} {'resid':>6s} {'pmep':>7s}"
          f" {'imep n':>7s} {'ECR':>5s} | {'imep n gain':>11s}")
    for load in (0.2, 0.4, 0.6):
        man = cfg.manifold_states(load, "throttle")
        base = model.run_to_periodic(rpm, man, idealised_valve_lifts(cfg.valves, ti, te), rel_tol=1e-9).figures
        amb = cfg.manifold_states(load, "valves")

        def run(ivc: float):
            return model.run_to_periodic(rpm, amb, idealised_valve_lifts(cfg.valves, (ti[0], ivc, ti[2]), te), rel_tol=1e-9).figures

        ivc = brentq(lambda a: run(a).trapped_air_kg - base.trapped_air_kg, 400.0, 540.0, xtol=0.01)
        e = run(ivc)
        gain = e.imep_net_Pa / base.imep_net_Pa - 1.0
        print(f"{load:5.1f} {man.intake_p_Pa / 1e5:8.3f} {base.trapped_air_kg * 1e6:7.1f} | {base.residual_fraction:6.3f} {base.pmep_Pa / 1e5:7.3f}"
              f" {base.imep_net_Pa / 1e5:7.3f} | {ivc:6.1f} {e.residual_fraction:6.3f} {e.pmep_Pa / 1e5:7.3f} {e.imep_net_Pa / 1e5:7.3f}"
              f" {e.effective_compression_ratio:5.2f} | {100 * gain:10.1f}%")
        out["part_load_2000"][f"{load:g}"] = {"p_intake_bar": man.intake_p_Pa / 1e5, "pmep_throttled_bar": base.pmep_Pa / 1e5,
                                              "pmep_eivc_bar": e.pmep_Pa / 1e5, "ivc_deg": ivc, "imep_net_gain": gain}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
