"""The ``camless`` command line: a thin edge that parses, validates and calls library functions.

Subcommands:
  camless paper [--out DIR] ...                 reproduce the paper's 1000 RPM study (Section 4)
  camless run [SCENARIO] [--out DIR] ...        run an engine scenario as real processes over Zenoh
  camless view DIR | DIR/run.rrd [--bind ADDR]  open a run's recording in the rerun viewer (its server on 127.0.0.1)
  camless merge DIR                             merge a run's recording parts into DIR/run.rrd
  camless export DIR --to mdf4|parquet|csv      a run's recording and events in the formats other tools read
  camless report RUN_DIR [--out FILE]           one self-contained HTML page of a finished run (tables, figures)
  camless strategy send FILE | show | revert | status ID    change valve timing of a running run (--run-dir DIR)
  camless strategy check FILE [--scenario S]    validate a strategy file without a run
  camless sweep SWEEP.toml [--out DIR] [--ray ADDRESS] ...   run a scenario at many points, a table of their outcomes
  camless replay RUN_DIR [--out DIR]            re-execute a recorded run from its inputs and compare, bit for bit
  camless engine|scheduler|actuator --connect ENDPOINT --run RUN_ID ...
                                                one role alone, joining a run (possibly on another host)

Exit codes: 0 success, 1 the run failed, 2 bad arguments (argparse and validation; a bad scenario
file, whatever is wrong with it: nothing is started), 4 the run ended but commanded valve events
were lost (not executed), 130 Ctrl-C. ``camless sweep``: 0 every point done, 1 some point failed (the
table says why), 2 a bad sweep file or arguments (nothing run), 130 Ctrl-C. ``camless replay``: 0 identical,
1 it differs (the first difference printed), 2 not a run folder that can be replayed. ``camless strategy``: 0 accepted, 1 rejected or not applied,
2 a bad file (unreadable, not TOML/JSON, over a size or depth limit) or arguments, 3 no answer.
``camless report``: 0 written, 2 no readable camless summary.json in RUN_DIR, or --out cannot be written.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from pydantic import ValidationError

from camless import __version__

from .live import VIEW_BIND  # the viewer's own server (gRPC, 9876) listens on every interface unless told: this host only


def _clip(text: str, n: int = 80) -> str:
    """A value as it appears in a message: what was typed can be any length."""
    return text if len(text) <= n else text[:n] + f"... ({len(text)} characters)"


def _validation_message(err: ValidationError, flags: dict[str, tuple[str, object]] | None = None) -> str:
    """One line per rejected field; ``flags`` maps a field to the (flag, value) the user typed."""
    lines = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "input"
        if flags and where in flags:
            flag, typed = flags[where]
            lines.append(f"  {flag} {typed}: {e['msg']} (field {where} = {_clip(repr(e.get('input')))})")
        else:
            lines.append(f"  {where}: {e['msg']} (got {_clip(repr(e.get('input')))})")
    return "\n".join(lines)


class Interrupted(Exception):
    """A stop was asked for (Ctrl-C or SIGTERM) and honoured at a safe point."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def cooperative_stop():
    """Turn SIGINT/SIGTERM into a flag that long work polls at safe points (``check()``).

    A signal never lands inside compiled code or a half-written file: the work stops at its next
    check. A second signal stops at once.
    """
    asked: list[int] = []
    main = threading.current_thread() is threading.main_thread()

    def handler(signum, _frame):
        if asked:
            raise KeyboardInterrupt
        asked.append(signum)

    def check() -> None:
        if asked:
            raise Interrupted(asked[0])

    old = {}
    if main:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)
    try:
        yield check
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _add_paper(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's Section 4 study (cam vs PZT valve at 1000 RPM)",
        description="Run the Section 4 study over one engine cycle and write traces.csv, summary.json, "
        "the figures equivalent to Figs. 11-18 and a rerun recording paper.rrd into --out.",
    )
    p.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder (default: out/paper)")
    p.add_argument("--rpm", type=float, default=1000.0, help="engine speed, RPM (default: 1000, the paper's)")
    p.add_argument("--lift-mm", type=float, default=10.0, help="PZT valve lift, mm (default: 10, the paper's)")
    p.add_argument("--voltage-v", type=float, default=None, help="square-wave amplitude, V (default: the model's)")
    p.add_argument("--dt-s", type=float, default=5e-7, help="RK4 step, s (default: 5e-7, the paper's)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-recording", action="store_true", help="skip paper.rrd")
    p.set_defaults(func=_cmd_paper)


def _cmd_paper(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from valve_actuator.paper.study import PaperStudyConfig, run_paper_study, write_outputs

    from .report import paper_summary_table

    console = Console(stderr=True)
    fields = {"engine_speed_rpm": args.rpm, "pzt_lift_m": args.lift_mm * 1e-3, "dt_s": args.dt_s}
    flags = {
        "engine_speed_rpm": ("--rpm", args.rpm), "pzt_lift_m": ("--lift-mm", args.lift_mm),
        "dt_s": ("--dt-s", args.dt_s), "voltage_V": ("--voltage-v", args.voltage_v),
    }
    if args.voltage_v is not None:
        fields["voltage_V"] = args.voltage_v
    try:
        config = PaperStudyConfig(**fields)
    except ValidationError as err:
        print(f"camless paper: invalid arguments:\n{_validation_message(err, flags)}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    with cooperative_stop() as check, Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"), TimeElapsedColumn(),
        console=console, transient=False, disable=not console.is_terminal,
    ) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, fraction: float) -> None:
            check()
            if stage not in tasks:
                for other in tasks.values():
                    bar.update(other, completed=100)
                tasks[stage] = bar.add_task(stage, total=100)
                if not console.is_terminal and stage != "done":  # no live bar in a log: name each stage
                    print(f"camless paper: {stage} ...", file=sys.stderr, flush=True)
            bar.update(tasks[stage], completed=min(100.0, 100.0 * fraction))

        study = run_paper_study(config, progress=progress)
        progress("writing outputs", 0.0)
        check()
        written = write_outputs(study, args.out, figures=not args.no_figures, recording=not args.no_recording)
        progress("done", 1.0)
    Console().print(paper_summary_table(study.summary))
    print(f"wrote {len(written)} files into {args.out} in {time.perf_counter() - t0:.1f} s:")
    for path in written:
        print(f"  {path}")
    return 0


SCENARIOS = Path(__file__).resolve().parent / "scenarios"  # shipped in the package (the repo's scenarios/ links here)


def _scenario_path(text: str) -> Path:
    """A scenario file, or the name of a shipped one (``default``, ``i4-16valve``, ``single-cylinder``)."""
    path = Path(text)
    if not path.exists() and path.suffix == "" and len(path.parts) == 1 and (SCENARIOS / f"{text}.toml").exists():
        return SCENARIOS / f"{text}.toml"
    return path


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run an engine scenario: engine, scheduler and one actuator process per valve, over Zenoh",
        description="Start Zenoh (a router session on 127.0.0.1, no separate server) and the role processes of "
        "SCENARIO, follow the run, stop every process, merge the recording into DIR/run.rrd, write DIR/summary.json "
        "and print the per-valve table. DIR/run.json tells tools how to reach the running run.",
    )
    shipped = ", ".join(sorted(p.stem for p in SCENARIOS.glob("*.toml")))
    p.add_argument("scenario", nargs="?", type=_scenario_path, default=SCENARIOS / "default.toml",
                   help=f"scenario TOML, or the name of a shipped one ({shipped}); default: default, an I4 with 8 valves on a speed ramp")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/<scenario name>)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="lockstep: virtual time, reproducible bit for bit (the default); realtime: paced to the wall clock")
    p.add_argument("--duration-s", type=float, default=None, help="engine time to simulate, s (default: the scenario's)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the run's router (default: tcp/127.0.0.1 on a free port)")
    p.add_argument("--secure", type=Path, default=None, metavar="CERT_DIR",
                   help="mutual TLS and access control (deploy/secure/): certificates made by deploy/secure/make_certs.sh")
    p.add_argument("--on-lag", choices=("warn", "stop"), default="warn",
                   help="real time: when a valve falls more than an engine cycle behind the crank, say so and go on "
                   "(warn, the default) or stop the run (stop)")
    p.add_argument("--in-process", action="store_true",
                   help="every role in this one process over the in-memory bus (no Zenoh, no processes): "
                   "the same results as the multi-process run, on one core")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--view", action="store_true",
                      help="open the rerun viewer (its server on 127.0.0.1) and stream the run into it while it goes; "
                      "DIR/run.rrd is written as usual, and the viewer stays open when the run ends")
    live.add_argument("--view-url", default=None, metavar="URL",
                      help="stream the run into a viewer that is already open, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.set_defaults(func=_cmd_run)


def _live_viewer(args: argparse.Namespace, out: Path):
    """(viewer url or None, the viewer opened here or None, an error message or None) for ``--view``/``--view-url``."""
    from .live import ViewerError, check_viewer_url, open_viewer

    if args.view_url is not None:
        why = check_viewer_url(args.view_url)
        return (args.view_url, None, None) if why is None else (None, None, f"--view-url {_clip(why, 300)}")
    if not args.view:
        return None, None, None
    try:
        viewer = open_viewer(out / "viewer.log")
    except ViewerError as err:
        return None, None, (f"--view: the viewer did not open: {err}\n  nothing was started; without --view the run is recorded "
                            f"as usual and `camless view {out}` opens it afterwards")
    return viewer.url, viewer, None


def _cmd_run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .launch import RunOptions, run
    from .scenario import ScenarioError, load_scenario
    from .summary import demand_line, energy_line, gas_table, lag_line, relearn_lines, speed_table, valve_table

    try:
        scenario = load_scenario(args.scenario).with_overrides(mode=args.mode, duration_s=args.duration_s)
    except ScenarioError as err:
        print(f"camless run: {err}", file=sys.stderr)
        return 2
    except ValidationError as err:
        flags = {"duration_s": ("--duration-s", args.duration_s), "cosim.mode": ("--mode", args.mode)}
        print(f"camless run: invalid arguments:\n{_validation_message(err, flags)}", file=sys.stderr)
        return 2
    if args.in_process and (args.secure is not None or args.listen is not None):
        return _usage_error("run", "--in-process runs without Zenoh: it takes neither --secure nor --listen")
    if args.secure is not None:
        from .secure import check_cert_dir

        try:
            check_cert_dir(args.secure, [v.name for v in scenario.valve_ids()])
        except FileNotFoundError as err:
            print(f"camless run: --secure {args.secure}: {err}", file=sys.stderr)
            return 2
    out = args.out or Path("out") / scenario.name
    view_url, viewer, why = _live_viewer(args, out)
    if why is not None:
        print(f"camless run: {why}", file=sys.stderr)
        return 2
    console = Console(stderr=True)
    with cooperative_stop() as check, Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[sim]}"), TimeElapsedColumn(),
        console=console, disable=not console.is_terminal,
    ) as bar:
        task = bar.add_task("engine time", total=scenario.duration_s, sim="")
        last_print = [0.0]

        def progress(t_s: float, total_s: float) -> None:
            bar.update(task, completed=t_s, sim=f"{t_s:.2f} / {total_s:g} s")
            if not console.is_terminal and time.monotonic() - last_print[0] > 5.0:
                last_print[0] = time.monotonic()
                print(f"camless run: {t_s:.2f} / {total_s:g} s of engine time", file=sys.stderr, flush=True)

        def say(text: str) -> None:
            console.print(text)

        if args.in_process:
            from .inprocess import run_in_process

            result = run_in_process(scenario, out, say=say, progress=progress, viewer_url=view_url)
        else:
            result = run(RunOptions(scenario=scenario, out_dir=out, listen=args.listen, secure=args.secure, on_lag=args.on_lag,
                                    viewer_url=view_url), check_stop=check, progress=progress, say=say)
    if result.summary is not None:
        out_console = Console(width=None if Console().is_terminal else 140)
        out_console.print(valve_table(result.summary))
        out_console.print(speed_table(result.summary))
        if (gt := gas_table(result.summary)) is not None:
            out_console.print(gt)
        elif (why := (result.summary.get("gas") or {}).get("why")):
            print(f"gas exchange: not run: {why}")
        if (line := demand_line(result.summary)) is not None:
            print(line)
        if (line := energy_line(result.summary)) is not None:
            print(line)
        for line in relearn_lines(result.summary):
            print(line)
        w = result.summary["wall"]
        if w.get("engine_run_s"):
            print(f"simulated {result.summary['simulated_s']:.3f} s in {w['engine_run_s']:.1f} s of wall time "
                  f"(real-time factor {w['real_time_factor']:.3f}); launcher total {w['launcher_s']:.1f} s")
        if result.summary["mode"] == "realtime":
            over = w.get("overruns") or {}
            print(f"real-time overruns (steps a process computed late and caught up): {sum(over.values())}"
                  + (f" ({', '.join(f'{n} {k}' for n, k in sorted(over.items()))})" if over else ""))
            if (line := lag_line(result.summary)) is not None:
                print(line)
            if (late := w.get("engine_post_late")) is not None:
                print(f"the engine's steps went out {late['median_ms']:.1f} ms after their due time (median), at worst "
                      f"{late['max_ms']:.0f} ms; {late['over_1_step']} of {late['steps']} more than a step late")
        lost = result.summary.get("events_lost", 0)
        if lost:
            out_console.print(f"[red]{lost} due event(s) were not executed[/red] (skipped, refused, never "
                              f"acknowledged or never commanded by a scheduler behind the crank: the 'lost' column; "
                              f"summary.json has every event)")
    if result.message:
        print(f"camless run: {result.message}", file=sys.stderr)
    print(f"recording: {result.out_dir / 'run.rrd'} (camless view {result.out_dir / 'run.rrd'}); summary: {result.out_dir / 'summary.json'}")
    if viewer is not None:
        from .live import viewer_running

        print(f"the viewer (pid {viewer.pid}, {viewer.url}) stays open with the live recording; close its window when done"
              if viewer_running(viewer) else "the viewer was closed during the run; the whole recording is in run.rrd")
    elif view_url is not None:
        print(f"streamed into the viewer at {view_url}")
    return result.exit_code


def _add_run_locator(g) -> None:
    """How to find a running run: the same flags for the roles and for ``camless strategy``."""
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of the run's router, e.g. tcp/10.0.0.1:7447 (repeatable)")
    g.add_argument("--run", dest="run_id", default=None, metavar="RUN_ID", help="the run's id (see DIR/run.json)")
    g.add_argument("--run-dir", type=Path, default=None, metavar="DIR",
                   help="a run's output folder: read the run id and endpoint from DIR/run.json")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh client configuration (deploy/zenoh/client.json5; the secure profile's has a certificate)")


def _add_merge(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("merge", help="merge a run's recording parts into DIR/run.rrd (after a run stopped before it merged them)")
    p.add_argument("run_dir", type=Path, metavar="DIR", help="the run's output folder (it holds parts/*.rrd)")
    p.set_defaults(func=_cmd_merge)


def _cmd_merge(args: argparse.Namespace) -> int:
    from camless.runtime.recording import merge_parts

    parts = sorted((args.run_dir / "parts").glob("*.rrd"))
    if not parts:
        return _usage_error("merge", f"{args.run_dir}: no recording parts in {args.run_dir / 'parts'}")
    t0 = time.perf_counter()
    merge_parts(parts, args.run_dir / "run.rrd")
    print(f"merged {len(parts)} parts into {args.run_dir / 'run.rrd'} in {time.perf_counter() - t0:.1f} s")
    return 0


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="write one self-contained HTML page of a finished run: its tables and figures, for reading without a viewer",
        description="Read RUN_DIR (summary.json, run.rrd, parts/) and write one HTML file with every figure embedded: the run's "
        "identity, the per-valve and per-speed tables, timing error and seating velocity against speed, lift against "
        "crank angle per speed band, the strategy history, faults and the gas exchange. It loads nothing from anywhere.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a finished run's folder, e.g. out/default")
    p.add_argument("--out", type=Path, default=None, metavar="FILE", help="the page to write (default: RUN_DIR/report.html)")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args: argparse.Namespace) -> int:
    from .html_report import ReportError, write_report

    t0 = time.perf_counter()
    try:
        path = write_report(args.run_dir, args.out)
    except ReportError as err:
        print(f"camless report: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB) in {time.perf_counter() - t0:.1f} s")
    return 0


def _add_role_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("joining a run")
    _add_run_locator(g)
    g.add_argument("--out", type=Path, default=None, help="where this process writes its part files (default: the run's)")
    g.add_argument("--incarnation", type=int, default=0, help=argparse.SUPPRESS)


def _node_config(args: argparse.Namespace, prog: str):
    from camless.runtime.node import NodeConfig

    run_id, connect = args.run_id, list(args.connect)
    if args.run_dir is not None:
        try:
            info = json.loads((args.run_dir / "run.json").read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise SystemExit(_usage_error(prog, f"--run-dir {args.run_dir}: cannot read run.json ({err})"))
        run_id = run_id or info["run_id"]
        connect = connect or [info["endpoint"]]
    if not run_id:
        raise SystemExit(_usage_error(prog, "give --run RUN_ID or --run-dir DIR"))
    if not connect and not args.zenoh_config:
        raise SystemExit(_usage_error(prog, "give --connect ENDPOINT, --zenoh-config FILE or --run-dir DIR"))
    return NodeConfig(run_id=run_id, connect=tuple(connect), zenoh_config_file=args.zenoh_config,
                      out_dir=str(args.out) if args.out else None, incarnation=args.incarnation)


def _usage_error(prog: str, text: str) -> int:
    print(f"camless {prog}: {text}", file=sys.stderr)
    return 2


class _NoPandas:
    """A finder that says pandas is not installed (pyarrow then skips its pandas checks)."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError("a role process does without pandas", name=name)
        return None


def _keep_pandas_out() -> None:
    """A role never needs pandas, but pyarrow imports it, when installed (asammdf brings it, for
    `camless export`), on the first array it builds: rerun builds one at the first batch of samples,
    0.3-0.6 s of CPU in every process of a run, on its first step. (``sys.modules["pandas"] = None``
    does not do: pyarrow's compiled import takes the None for the module.)"""
    if "pandas" not in sys.modules and not any(isinstance(f, _NoPandas) for f in sys.meta_path):
        sys.meta_path.insert(0, _NoPandas())


def _run_role(prog: str, fn) -> int:
    from camless.runtime.node import RoleError

    _keep_pandas_out()

    try:
        return int(fn())
    except RoleError as err:
        print(f"camless {prog}: {err}", file=sys.stderr)
        return 1


def _add_roles(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser("engine", help="the engine role alone (owns the crank and the lockstep)")
    _add_role_flags(e)
    e.set_defaults(func=_cmd_engine)
    s = sub.add_parser("scheduler", help="the scheduler role alone (timing maps to valve events)")
    _add_role_flags(s)
    s.set_defaults(func=_cmd_scheduler)
    v = sub.add_parser("actuator", help="one valve actuator alone (the PZT ratchet valve train)")
    v.add_argument("--valve", required=True, metavar="NAME", help="which valve: c<cylinder>-<intake|exhaust>-<index>, e.g. c1-intake-0")
    _add_role_flags(v)
    v.set_defaults(func=_cmd_actuator)


def _cmd_engine(args: argparse.Namespace) -> int:
    from engine.node import main as engine_main

    return _run_role("engine", lambda: engine_main(_node_config(args, "engine")))


def _cmd_scheduler(args: argparse.Namespace) -> int:
    from scheduler.node import main as scheduler_main

    return _run_role("scheduler", lambda: scheduler_main(_node_config(args, "scheduler")))


def _parse_valve(text: str):
    from camless.runtime.keys import parse_valve_name
    from camless.runtime.messages import ValveId

    try:
        c, kind, index = parse_valve_name(text)
        return ValveId(cylinder=c, kind=kind, index=index)
    except (ValueError, ValidationError):
        return None


def _cmd_actuator(args: argparse.Namespace) -> int:
    valve = _parse_valve(args.valve)
    if valve is None:
        return _usage_error("actuator", f"--valve {args.valve}: expected c<cylinder>-<intake|exhaust>-<index>, e.g. c1-intake-0")
    from valve_actuator.node import main as actuator_main

    return _run_role("actuator", lambda: actuator_main(_node_config(args, "actuator"), valve))


def _add_strategy(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "strategy",
        help="send, check, show or revert a timing strategy of a running run",
        description="Talk to a running run's scheduler over Zenoh. Find the run by --run-dir DIR (its run.json) or "
        "--connect ENDPOINT --run RUN_ID. A strategy is validated (schema, engine sense, actuator feasibility, "
        "valve-to-piston clash) and takes effect for each cylinder at its next cycle boundary; a rejected one changes "
        "nothing. Every request has an id: a request whose answer is lost is asked for by id, and a repeat of an id "
        "is answered, not applied twice. Exit codes: 0 accepted, 1 rejected or not applied (every reason printed; the "
        "run is unchanged), 2 bad arguments or a bad file (unreadable, not TOML/JSON, over a size or depth limit: "
        "nothing was sent), 3 no answer (the request may or may not have been applied: ask with `status ID`).",
    )
    ss = p.add_subparsers(dest="strategy_command", metavar="ACTION", required=True)
    send = ss.add_parser("send", help="send a strategy file (TOML or JSON), e.g. scenarios/strategies/eivc.toml")
    send.add_argument("file", type=Path)
    check = ss.add_parser("check", help="validate a strategy file without a run, against a scenario's engine (exit 0 valid, 1 rejected, 2 bad file)")
    check.add_argument("file", type=Path)
    check.add_argument("--scenario", type=_scenario_path, default=SCENARIOS / "default.toml", metavar="SCENARIO",
                       help="the engine to check against: a scenario TOML or a shipped one's name (default: default)")
    check.add_argument("--json", action="store_true", help="print the result as JSON")
    show = ss.add_parser("show", help="print the strategy in force and its history")
    revert = ss.add_parser("revert", help="go back to the strategy the run started with")
    status = ss.add_parser("status", help="what became of an earlier request, by its id (printed by send and revert)")
    status.add_argument("request_id", metavar="ID")
    for q in (send, revert):
        q.add_argument("--request-id", default=None, metavar="ID",
                       help="send under this id (default: a new one); a repeat of an id gets the first answer and applies nothing twice")
    for q in (send, show, revert, status):
        _add_run_locator(q.add_argument_group("finding the run"))
        q.add_argument("--json", action="store_true", help="print the reply as JSON")
    for q in (send, show, revert, status, check):
        q.set_defaults(func=_cmd_strategy)


def _print_reply(reply, as_json: bool) -> int:
    if as_json:
        print(reply.model_dump_json(indent=1))
        return 0 if reply.accepted else 1
    if reply.repeat and reply.known:
        print(f"request {reply.request_id} was handled before; its answer (nothing was applied again):", file=sys.stderr)
    if not reply.known:
        print(f"unknown: the scheduler has no record of request {reply.request_id} (it never arrived, could not be read, or "
              f"is older than the requests the scheduler remembers); the run keeps version {reply.version} {reply.name!r}",
              file=sys.stderr)
        return 1
    if reply.accepted:
        print(f"accepted: version {reply.version} {reply.name!r}" + (f" (request {reply.request_id})" if reply.request_id else ""))
        for cyl, cycle in sorted(reply.effective_cycles.items()):
            t = reply.effective_t_s.get(cyl)
            state = " (deactivated: both valves stay shut)" if cyl in reply.deactivated else ""
            print(f"  cylinder {cyl}: from engine cycle {cycle}" + (f" (t = {t:.3f} s)" if t is not None else "") + state)
        return 0
    print(f"rejected: the run keeps version {reply.version} {reply.name!r}; {len(reply.reasons)} reason(s):", file=sys.stderr)
    for r in reply.reasons:
        print(f"  {r}", file=sys.stderr)
    return 1


def _locator_text(args: argparse.Namespace) -> str:
    """The flags that found the run, for a command to type next."""
    flags = [f"--run-dir {args.run_dir}"] if args.run_dir is not None else [
        *(f"--connect {c}" for c in args.connect), *([f"--run {args.run_id}"] if args.run_id else [])]
    if args.zenoh_config:
        flags.append(f"--zenoh-config {args.zenoh_config}")
    return " ".join(flags)


def _not_sent(err) -> int:
    """A strategy the client refused before sending it: every reason, exit 1."""
    print(f"camless strategy: rejected before sending (nothing was sent); {len(err.reasons)} reason(s):", file=sys.stderr)
    for r in err.reasons:
        print(f"  {r}", file=sys.stderr)
    return 1


def _cmd_strategy_check(args: argparse.Namespace) -> int:
    from scheduler.strategy import validate_strategy

    from .scenario import ScenarioError, load_scenario
    from .strategy import StrategyError, load_strategy_file

    try:
        doc = load_strategy_file(args.file)
    except StrategyError as err:
        print(f"camless strategy: {err}", file=sys.stderr)
        return 2
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as err:
        print(f"camless strategy check: --scenario: {err}", file=sys.stderr)
        return 2
    strategy, reasons = validate_strategy(doc, cylinders=sc.engine.cylinders, geometry=sc.engine.geometry,
                                          voltage_V=sc.actuator.voltage_V, control=sc.actuator.control)
    if args.json:
        print(json.dumps({"valid": strategy is not None, "name": strategy.name if strategy else None, "reasons": reasons}, indent=1))
    elif strategy is not None:
        print(f"valid: {strategy.name!r} passes every check against {sc.name} ({sc.engine.cylinders} cylinders)")
    else:
        print(f"rejected: {args.file} does not pass against {sc.name}; {len(reasons)} reason(s):", file=sys.stderr)
        for r in reasons:
            print(f"  {r}", file=sys.stderr)
    return 0 if strategy is not None else 1


def _cmd_strategy(args: argparse.Namespace) -> int:
    import re

    from camless.runtime.messages import REQUEST_ID_PATTERN

    from camless.runtime.messages import encode

    from .strategy import (StrategyClient, StrategyError, StrategyFileError, StrategyNotApplied, StrategyNotSent, StrategyUnknown,
                           check_payload, load_strategy_file, make_request, resolve_run)

    if args.strategy_command == "check":
        return _cmd_strategy_check(args)
    rid = args.request_id if args.strategy_command in ("send", "revert", "status") else None
    if rid is not None and not re.fullmatch(REQUEST_ID_PATTERN, rid):
        return _usage_error("strategy", f"request id {rid[:80]!r}: 8 to 64 letters, digits, '_' or '-'")
    try:
        doc = load_strategy_file(args.file) if args.strategy_command == "send" else None
        if doc is not None:
            check_payload(encode(make_request("send", doc)))  # what cannot be sent is said before connecting
        resolve_run(args.run_dir, args.connect, args.run_id)
    except StrategyNotSent as err:
        return _not_sent(err)
    except StrategyError as err:
        print(f"camless strategy: {err}", file=sys.stderr)
        return 2
    try:
        client = StrategyClient(run_dir=args.run_dir, connect=args.connect, run_id=args.run_id, zenoh_config_file=args.zenoh_config)
    except StrategyError as err:
        print(f"camless strategy: {err}", file=sys.stderr)
        return 3
    try:
        if args.strategy_command == "show":
            active = client.show()
            if args.json:
                print(active.model_dump_json(indent=1))
                return 0
            print(f"version {active.version} {active.name!r}; per cylinder from cycle: "
                  + ", ".join(f"{c}: {k}" for c, k in sorted(active.effective_cycles.items())))
            for h in active.history:
                print(f"  v{h['version']} {h['name']!r} ({h['action']}{' by ' + h['sender'] if h.get('sender') else ''}, t = {h['t_s']:.3f} s)")
            print(json.dumps(active.strategy, indent=1))
            return 0
        if args.strategy_command == "status":
            reply = client.status(rid)
        elif args.strategy_command == "send":
            reply = client.send(doc, request_id=rid)
        else:
            reply = client.revert(request_id=rid)
        return _print_reply(reply, args.json)
    except StrategyNotSent as err:
        return _not_sent(err)
    except StrategyNotApplied as err:
        print(f"camless strategy: not applied: {err}", file=sys.stderr)
        return 1
    except StrategyUnknown as err:
        print(f"camless strategy: {err.why}; unknown: the request {err.request_id} may or may not have been applied; ask with "
              f"`camless strategy status {err.request_id} {_locator_text(args)}` (or send it again with --request-id "
              f"{err.request_id}: a repeat is answered, not applied twice)", file=sys.stderr)
        return 3
    except StrategyError as err:  # a StrategyFileError here is a limit found on encoding: a bad file
        print(f"camless strategy: {err}", file=sys.stderr)
        return 2 if isinstance(err, StrategyFileError) else 3
    finally:
        client.close()


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a scenario at many points (strategies, speeds, loads, any scenario field): a table of their outcomes",
        description="Run every point of SWEEP (a grid of axes and/or a list of points over a base scenario; see "
        "camless/app/sweep/spec.py) as a lockstep run, in parallel on this machine's cores or on a Ray cluster. Writes "
        "DIR/points.parquet and DIR/points.csv (a row per point: its values and outcomes: timing errors, lift, seating "
        "velocity, energy, gas exchange), DIR/figures/*.png, DIR/points.jsonl (the journal: a sweep run again skips the "
        "points it has). A failing point is a row with its error; the sweep goes on. Exit codes: 0 every point done, "
        "1 some point failed, 2 a bad sweep file or arguments (nothing run), 130 Ctrl-C (the finished points are written).",
    )
    p.add_argument("sweep", type=Path, metavar="SWEEP", help="the sweep file (TOML)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/sweeps/<sweep name>)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="points at a time on this machine (default: one per core; with --processes, 1)")
    p.add_argument("--processes", action="store_true",
                   help="run each point as the full multi-process co-simulation (processes over Zenoh, as `camless run`) "
                   "instead of in process; the same results, slower")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the points on the Ray cluster at ADDRESS (e.g. 127.0.0.1:6379; needs pip install 'camless[ray]')")
    p.add_argument("--keep", action="store_true", help="keep each point's run folder (run.rrd, summary.json, inputs.jsonl) in DIR/points/")
    p.add_argument("--retry-failed", action="store_true", help="run again the points that failed before (done ones are always skipped)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .sweep import SweepError, load_sweep, run_sweep

    if args.workers is not None and args.workers < 1:
        return _usage_error("sweep", f"--workers {args.workers}: at least 1")
    if args.ray is not None and args.workers is not None:
        return _usage_error("sweep", "--workers is for this machine; with --ray the cluster's CPUs decide")
    try:
        sweep = load_sweep(args.sweep)
    except SweepError as err:
        print(f"camless sweep: {err}", file=sys.stderr)
        return 2
    if args.ray is not None:
        from .sweep.execute import import_ray

        try:
            import_ray(args.ray)
        except RuntimeError as err:
            return _usage_error("sweep", str(err))
    out = args.out or Path("out") / "sweeps" / sweep.name
    console = Console(stderr=True)
    where = f"on the Ray cluster at {args.ray}" if args.ray else "on this machine"
    counts = {"done": 0, "failed": 0}
    with cooperative_stop() as check, Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[failed]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not console.is_terminal,
    ) as bar:
        task = bar.add_task("points", total=None, failed="")

        def on_start(to_run: int, skipped: int) -> None:
            bar.update(task, total=to_run)
            console.print(f"sweep {sweep.name}: {len(sweep.points)} points, {to_run} to run {where}"
                          + (f" ({skipped} done before: skipped)" if skipped else "") + f"; output in {out}", soft_wrap=True)

        def on_row(row: dict, point) -> None:
            counts["done" if row["status"] == "done" else "failed"] += 1
            bar.update(task, advance=1, failed=f"[red]{counts['failed']} failed[/red]" if counts["failed"] else "")
            if not console.is_terminal:
                print(f"camless sweep: point {point.index} ({point.label()}): {row['status']} in {row['wall_s']:.1f} s",
                      file=sys.stderr, flush=True)

        try:
            result = run_sweep(sweep, out, workers=args.workers, processes=args.processes, ray_address=args.ray, keep=args.keep,
                               retry_failed=args.retry_failed, on_row=on_row, on_start=on_start, check_stop=check,
                               figures=not args.no_figures)
        except Interrupted as stop:
            bar.stop()
            print(f"camless sweep: interrupted ({stop}); the {counts['done'] + counts['failed']} points finished are in "
                  f"{Path(out) / 'points.parquet'} (run the sweep again to go on)", file=sys.stderr)
            return 128 + stop.signum
        except RuntimeError as err:  # Ray: the cluster cannot be reached
            print(f"camless sweep: {err}", file=sys.stderr)
            return 1
    failed = result.failed
    done = sum(1 for r in result.rows if r["status"] == "done")
    print(f"sweep {sweep.name}: {len(result.rows)} points: {done} done, {len(failed)} failed ({result.ran} run now, "
          f"{result.skipped} from before)")
    for r in failed[:10]:
        first = (r["error"] or "").strip().splitlines()
        print(f"  point {r['index']} failed: {first[0] if first else 'no reason given'}"
              + (f" (+{len(first) - 1} lines in the table)" if len(first) > 1 else ""))
    if len(failed) > 10:
        print(f"  ... and {len(failed) - 10} more (the table has every error)")
    print("table: " + ", ".join(str(f) for f in result.files if f.suffix in (".parquet", ".csv")))
    figs = [f for f in result.files if f.suffix == ".png"]
    if figs:
        print(f"figures: {figs[0].parent}/ ({', '.join(f.name for f in figs)})")
    return 1 if failed else 0


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="re-execute a recorded run from its inputs (scenario, strategy requests, faults) and compare, bit for bit",
        description="Run the scenario recorded in RUN_DIR/inputs.jsonl again, in lockstep and in this process, with every "
        "strategy request sent after the step the scheduler handled it after and every fault placed where the engine saw it, "
        "then compare every valve's events (summary.json) and traces (the recording): identical, or the first difference. "
        "A real-time run replays in lockstep with its strategy changes at the cycles where they took effect. Exit codes: "
        "0 identical, 1 differs, 2 RUN_DIR cannot be replayed.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run's output folder (it holds inputs.jsonl, summary.json, run.rrd)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="keep the replay's run folder here (default: a temporary one, removed)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    from .replay import ReplayError, replay

    if args.out is not None and args.out.resolve() == args.run_dir.resolve():
        return _usage_error("replay", "--out must not be RUN_DIR: the replay would overwrite what it compares with")
    if not args.json:
        print(f"camless replay: re-executing {args.run_dir} ...", file=sys.stderr, flush=True)
    try:
        report = replay(args.run_dir, args.out)
    except ReplayError as err:
        print(f"camless replay: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.as_dict(), indent=1))
        return 0 if report.identical else 1
    print(f"replayed {args.run_dir} ({report.mode}): {report.requests} strategy request(s), {report.faults} fault(s) put back "
          f"where they happened")
    for note in report.notes:
        print(f"  note: {note}")
    what = f"{report.events} events, {report.series} recorded series ({report.samples} samples)"
    if report.identical:
        print(f"identical: every valve's events and traces, bit for bit ({what})")
        return 0
    print(f"differs ({what} compared); the first difference of each kind:")
    for d in report.differences:
        print(f"  {d.text()}")
    if args.out is not None:
        print(f"the replay's run is in {args.out}")
    return 1


EXPORT_FORMATS = ("mdf4", "parquet", "csv")  # export.FORMATS (a test holds them equal): the parser loads no exporter


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a run's recording and events as MDF4 (INCA, CANape, asammdf), Parquet or CSV",
        description="Read RUN_DIR/run.rrd (whole: a file cut short is refused) and RUN_DIR/summary.json (or a .rrd alone) "
        "and write every recorded "
        "series with its instants and crank angle, a table per valve, the engine and the cylinders, every valve event "
        "and the text log, with a unit on every column (docs/architecture.md, 'Export'). Exit codes: 0 written, 2 bad "
        "input (nothing written), 1 writing failed.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run's folder (it holds run.rrd), or a .rrd file")
    p.add_argument("--to", required=True, choices=EXPORT_FORMATS, help="the format")
    p.add_argument("--out", type=Path, default=None, metavar="PATH",
                   help="output folder (default: RUN_DIR/export/<format>/; an earlier export there is replaced); "
                   "for mdf4 also a .mf4 file")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import ExportError, export_run

    try:
        result = export_run(args.run_dir, args.to, args.out)
    except ExportError as err:
        print(f"camless export: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"camless export: writing failed: {err}", file=sys.stderr)
        return 1
    for w in result.warnings:
        print(f"camless export: {w}", file=sys.stderr)
    print(f"wrote {result.tables} {'channel groups' if result.format == 'mdf4' else 'tables'} ({result.rows} rows) "
          f"as {result.format} into {result.out} in {result.seconds:.1f} s")
    return 0


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="open a run's recording (DIR, or DIR/run.rrd, or any .rrd) in the rerun viewer")
    p.add_argument("rrd", type=Path, metavar="DIR|FILE", help="a run's output folder (opens DIR/run.rrd) or an .rrd file, e.g. out/default")
    p.add_argument("--bind", default=VIEW_BIND, metavar="ADDR",
                   help=f"the address the viewer's server listens on (default: {VIEW_BIND}, this host only; 0.0.0.0 is every interface)")
    p.set_defaults(func=_cmd_view)


def view_argv(rrd: Path, bind: str = VIEW_BIND) -> list[str]:
    """The rerun command that opens a recording, its server bound to ``bind`` (rerun's own default is 0.0.0.0)."""
    from .live import viewer_argv

    return viewer_argv(bind=bind, files=(rrd,))


def view_target(path: Path) -> tuple[Path | None, str | None]:
    """(the .rrd to open, None) for a file or a run folder, or (None, why not): a folder opens its run.rrd."""
    if path.is_file():
        return path, None
    if not path.is_dir():
        return None, f"{path}: no such file or folder"
    if (path / "run.rrd").is_file():
        return path / "run.rrd", None
    parts = sorted((path / "parts").glob("*.rrd"))
    if parts:
        return None, (f"{path} has no run.rrd, only the recording's {len(parts)} parts ({path / 'parts'}/*.rrd): merge them with "
                      f"`camless merge {path}`, then `camless view {path}` (a run that is still going merges them itself when it ends)")
    return None, f"{path}: a folder with no run.rrd and no parts/*.rrd (`camless run --out {path}` writes one)"


def _cmd_view(args: argparse.Namespace) -> int:
    import subprocess

    from .live import check_bind

    rrd, why = view_target(args.rrd)
    if rrd is None:
        return _usage_error("view", why)
    if (why := check_bind(args.bind)) is not None:
        return _usage_error("view", f"--bind {why}")
    return subprocess.call(view_argv(rrd, args.bind))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="camless", description="Co-simulation of camless engines driven by PZT ratchet valve actuators."
    )
    parser.add_argument("--version", action="version", version=f"camless {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_paper(sub)
    _add_run(sub)
    _add_view(sub)
    _add_merge(sub)
    _add_export(sub)
    _add_report(sub)
    _add_strategy(sub)
    _add_sweep(sub)
    _add_replay(sub)
    _add_roles(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except Interrupted as stop:
        print(f"camless: interrupted ({stop}); nothing was written", file=sys.stderr)
        return 128 + stop.signum
    except KeyboardInterrupt:
        print("camless: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
