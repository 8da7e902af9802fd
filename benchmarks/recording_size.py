"""How big a run's recording is, what thinning it costs and saves, and how fast the viewer opens it.

    .venv/bin/python benchmarks/recording_size.py cost [--repeats 5]
    .venv/bin/python benchmarks/recording_size.py size RUN_DIR [--groups] [--viewer]

``cost``: a real ActuatorCore follows an event a cycle at 1000 and 3000 rpm; its samples (the
steps as the actuator gets them, replayed five times over, later each time, so the file's fixed
costs weigh as little as in a run) are then recorded by a real PartRecorder in the actuator's
batches (valve_actuator/node.py), once whole and once thinned (valve_actuator/thinning.py). Printed
per simulated second, in process CPU time (rerun encodes and writes on threads of its own): the
physics, the recording whole, the recording thinned and of that the thinning itself (keep_linear
and the key instants, timed alone over the same batches), and the bytes of each part file.
The least of ``--repeats`` (the machine is shared: the least is the cost without the others'
load), the two ways interleaved after a first round of each that is not counted.

``size``: run.rrd of a finished run in bytes per valve-second (the file over valves x simulated
seconds), and apart the data (the file less the layout, parts/launcher.rrd: the blueprint, written
once whatever the run's length) and the layout, the merge time (summary.json, ``wall.merge_s``); ``--groups`` adds the bytes of each kind
of entity (each dropped in turn with ``rerun rrd filter``, the difference in file size: what it
costs in the file, its share of chunk overhead included); ``--viewer`` opens the file in the
headless rerun viewer (tests/support/viewer.py) and prints how long it took to load.
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from camless.runtime.messages import ValveEventCommand  # noqa: E402
from camless.runtime.recording import PartRecorder, rerun_cli, tolerance_of  # noqa: E402
from camless.runtime.thinning import keep_linear_each  # noqa: E402
from valve_actuator.core import ActuatorCore, warm_up  # noqa: E402
from valve_actuator.node import RECORD_BATCH_S  # noqa: E402
from valve_actuator.thinning import VALVE_THINNING  # noqa: E402

SAMPLE_S = 1e-4
STEP_S = 0.02
SIGNALS = ("lift_m", "commanded_lift_m", "velocity_m_s", "voltage_V", "clutch")
REPLAYS = 5  # the simulated seconds recorded over again (later each time), for a run's worth of batches
VIEWER_ATTEMPTS = 3


def _actuator_output(rpm: float, cycles: int):
    core = ActuatorCore(sample_s=SAMPLE_S)
    duration = cycles * 720.0 / (6.0 * rpm)
    core.timeline.add(0.0, 0.0, [(0.0, rpm), (duration + 1.0, rpm)])
    core.add_events([ValveEventCommand(cycle=k, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=720.0 * k + 350.0,
                                       close_crank_deg=720.0 * k + 580.0, lift_m=10e-3) for k in range(cycles)])
    outs, t, c0 = [], 0.0, time.process_time()
    while t < duration - 1e-12:
        outs.append(core.do_step(min(t + STEP_S, duration)))
        t += STEP_S
    return outs, duration, time.process_time() - c0


def _record(steps, path: Path, thinned: bool, batch_s: float = RECORD_BATCH_S) -> tuple[float, int]:
    """Process CPU of recording ``steps`` (the file opened and its first step sent beforehand: once per process)."""
    rec = PartRecorder(path, recording_id="bench", flush_samples=int(round(batch_s / SAMPLE_S)))
    thinning = VALVE_THINNING if thinned else None
    t, crank, values = steps[0]
    rec.scalar_group("cyl/1/intake/0", t, crank, values, thinning=thinning)
    rec.flush()
    c0 = time.process_time()
    for t, crank, values in steps[1:]:
        rec.scalar_group("cyl/1/intake/0", t, crank, values, thinning=thinning)
    rec.close()
    return time.process_time() - c0, path.stat().st_size


def _replayed(outs, duration: float, crank_span: float, times: int):
    """The actuator's steps ``times`` over, each pass later by ``duration`` (a long run's worth of
    batches from a short simulation; the fixed costs of a file then weigh as little as in a run)."""
    steps = []
    for r in range(times):
        for o in outs:
            steps.append((o.t_s + r * duration, o.crank_angle_deg + r * crank_span, {n: getattr(o, n) for n in SIGNALS}))
    return steps


def _thinning_alone(steps, batch_s: float = RECORD_BATCH_S) -> float:
    """The thinning's own cost over the actuator's batches: the key instants and keep_linear_each, as
    PartRecorder calls them before it sends (the rounding of the values left out)."""
    n = int(round(batch_s / SAMPLE_S))
    cat = {name: np.concatenate([v[name] for _, _, v in steps]).astype(float) for name in SIGNALS}
    c0 = time.process_time()
    state: dict = {}
    for i in range(0, cat["lift_m"].size, n):
        batch = {name: v[max(i - 1, 0): i + n] for name, v in cat.items()}
        keys = VALVE_THINNING.key_instants(batch, state)
        tols = np.column_stack([np.broadcast_to(tolerance_of(batch[name], VALVE_THINNING.tolerances[name]), batch[name].shape)
                                for name in SIGNALS])
        forced = np.column_stack([keys.get(name, np.zeros(batch[name].size, dtype=bool)) for name in SIGNALS])
        keep_linear_each(np.column_stack([batch[name] for name in SIGNALS]), tols, forced)
    return time.process_time() - c0


def cost(repeats: int, batch_s: float = RECORD_BATCH_S) -> dict:
    warm_up()
    out = {}
    for rpm, cycles in ((1000.0, 16), (3000.0, 40)):  # about 2 s and 1.6 s of engine time
        outs, simulated, physics_s = _actuator_output(rpm, cycles)
        steps = _replayed(outs, simulated, 6.0 * rpm * simulated, REPLAYS)
        duration = simulated * REPLAYS
        whole, thin, alone, sizes = [], [], [], {}
        with tempfile.TemporaryDirectory() as tmp:
            for thinned in (False, True):  # a first round unmeasured: the first use of each code path costs more
                _record(steps[: len(steps) // REPLAYS], Path(tmp) / f"warm-{thinned}.rrd", thinned, batch_s)
            for r in range(repeats):
                for thinned, acc in ((False, whole), (True, thin)):
                    cpu, size = _record(steps, Path(tmp) / f"{thinned}-{r}.rrd", thinned, batch_s)
                    acc.append(cpu)
                    sizes[thinned] = size
                alone.append(_thinning_alone(steps, batch_s))
        row = {
            "rpm": rpm, "simulated_s": duration,
            "physics_cpu_ms_per_s": 1e3 * physics_s / simulated,
            "record_whole_cpu_ms_per_s": 1e3 * min(whole) / duration,
            "record_thinned_cpu_ms_per_s": 1e3 * min(thin) / duration,
            "thinning_alone_cpu_ms_per_s": 1e3 * min(alone) / duration,
            "part_whole_kB_per_s": sizes[False] / duration / 1e3,
            "part_thinned_kB_per_s": sizes[True] / duration / 1e3,
        }
        out[f"{rpm:.0f}"] = row
        print(f"{rpm:.0f} rpm, one valve, {simulated:.2f} s of engine time recorded {REPLAYS} times over, batches of "
              f"{batch_s:g} s, per simulated second (process CPU, least of {repeats}):")
        print(f"  physics {row['physics_cpu_ms_per_s']:.0f} ms (the first run of a process: the plant's trials included)")
        print(f"  recording whole {row['record_whole_cpu_ms_per_s']:.1f} ms, thinned {row['record_thinned_cpu_ms_per_s']:.1f} ms "
              f"(of it the thinning {row['thinning_alone_cpu_ms_per_s']:.1f} ms): saves "
              f"{row['record_whole_cpu_ms_per_s'] - row['record_thinned_cpu_ms_per_s']:.1f} ms")
        print(f"  part file {row['part_whole_kB_per_s']:.0f} kB whole, {row['part_thinned_kB_per_s']:.0f} kB thinned "
              "(before the merge compacts its chunks)")
    return out


def _group(entity: str) -> str:
    p = entity.strip("/").split("/")
    if p[0] == "cyl" and len(p) > 2 and p[2] in ("intake", "exhaust"):
        return "valve/" + "/".join(p[4:])
    if p[0] == "cyl":
        return "cylinder/" + "/".join(p[2:])
    return p[0] if p[0] in ("container", "blueprint_panel", "view", "viewport") else "/".join(p[:2])


def size(run_dir: Path, groups: bool, viewer: bool) -> dict:
    rrd = run_dir / "run.rrd"
    summary = json.loads((run_dir / "summary.json").read_text())
    valve_s = summary["valve_count"] * summary["simulated_s"]
    total = rrd.stat().st_size
    launcher = run_dir / "parts" / "launcher.rrd"  # the layout: the blueprint and static scales, written once
    layout = launcher.stat().st_size if launcher.is_file() else None
    out = {"run_rrd_bytes": total, "valve_count": summary["valve_count"], "simulated_s": summary["simulated_s"],
           "bytes_per_valve_s": total / valve_s, "merge_s": summary.get("wall", {}).get("merge_s"), "layout_bytes": layout,
           "data_bytes_per_valve_s": None if layout is None else (total - layout) / valve_s}
    merge = f", merged in {out['merge_s']:.1f} s" if out["merge_s"] is not None else ""
    print(f"{rrd}: {total / 1e6:.2f} MB, {summary['valve_count']} valves x {summary['simulated_s']:g} s: "
          f"{out['bytes_per_valve_s'] / 1e3:.1f} kB per valve-second{merge}")
    if layout is not None:
        print(f"  data {out['data_bytes_per_valve_s'] / 1e3:.1f} kB per valve-second; layout (parts/launcher.rrd) "
              f"{layout / 1e6:.2f} MB, {layout / valve_s / 1e3:.1f} kB per valve-second of this run")
    if groups:
        from rerun.chunk import RrdReader

        members = collections.defaultdict(list)
        for entity in sorted({c.entity_path for c in RrdReader(rrd).stream()}):
            members[_group(entity)].append(entity)
        rows = []
        with tempfile.TemporaryDirectory() as tmp:
            for g, ents in members.items():
                args = [str(rerun_cli()), "rrd", "filter", str(rrd), "-o", f"{tmp}/f.rrd"]
                for e in ents:
                    args += ["--drop-entity", e]
                subprocess.run(args, check=True, capture_output=True, timeout=600)
                rows.append((total - Path(f"{tmp}/f.rrd").stat().st_size, g, len(ents)))
        out["groups_bytes_per_valve_s"] = {}
        for b, g, n in sorted(rows, reverse=True):
            out["groups_bytes_per_valve_s"][g] = b / valve_s
            print(f"  {g:44s} {n:4d} entities {b / valve_s / 1e3:7.2f} kB per valve-second ({100 * b / total:4.1f} %)")
    if viewer:
        from tests.support.viewer import inspect_in_viewer, viewer_available

        why = viewer_available()
        if why:
            print(f"  viewer: not run ({why})")
        else:
            for attempt in range(1, VIEWER_ATTEMPTS + 1):
                try:
                    with tempfile.TemporaryDirectory() as tmp:
                        report = inspect_in_viewer(rrd, screenshot_dir=tmp, timeout_s=120)
                    break
                except TimeoutError as err:  # a screenshot can time out on a loaded machine (lavapipe renders on the CPU)
                    print(f"  headless viewer, attempt {attempt}: {err}")
            else:
                return out
            drawn = sum(1 for v in report.views if v.coloured_pixels > 0)
            out["viewer_load_s"] = report.load_s
            print(f"  headless viewer: loaded in {report.load_s:.2f} s (started in {report.startup_s:.2f} s); "
                  f"{drawn} of {len(report.views)} views drew something")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cost", help="what thinning costs and saves per simulated second")
    c.add_argument("--repeats", type=int, default=5)
    c.add_argument("--batch-s", type=float, default=RECORD_BATCH_S, help=f"engine time per batch sent (the actuator's: {RECORD_BATCH_S:g} s)")
    s = sub.add_parser("size", help="bytes per valve-second of a run's recording")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--groups", action="store_true", help="bytes per kind of entity")
    s.add_argument("--viewer", action="store_true", help="time the headless viewer's load")
    args = ap.parse_args()
    if args.what == "cost":
        if args.repeats < 1:
            ap.error("--repeats must be at least 1")
        if not 1e-3 <= args.batch_s <= 10.0:
            ap.error("--batch-s must be within 0.001 and 10 s")
        result = cost(args.repeats, args.batch_s)
    else:
        if not (args.run_dir / "run.rrd").is_file() or not (args.run_dir / "summary.json").is_file():
            ap.error(f"{args.run_dir}: no run.rrd and summary.json (a finished run's folder)")
        result = size(args.run_dir, args.groups, args.viewer)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
