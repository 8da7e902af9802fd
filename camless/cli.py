"""The ``camless`` command line: a thin edge that parses, validates and calls library functions.

Subcommands:
  camless paper [--out DIR] ...   reproduce the paper's 1000 RPM study (Section 4)

Exit codes: 0 success, 1 the run failed, 2 bad arguments (argparse and validation), 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from pydantic import ValidationError

from camless import __version__


def _validation_message(err: ValidationError, flags: dict[str, tuple[str, object]] | None = None) -> str:
    """One line per rejected field; ``flags`` maps a field to the (flag, value) the user typed."""
    lines = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "input"
        if flags and where in flags:
            flag, typed = flags[where]
            lines.append(f"  {flag} {typed}: {e['msg']} (field {where} = {e.get('input')!r})")
        else:
            lines.append(f"  {where}: {e['msg']} (got {e.get('input')!r})")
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

    from valve_actuator.study import PaperStudyConfig, run_paper_study, write_outputs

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="camless", description="Co-simulation of camless engines driven by PZT ratchet valve actuators."
    )
    parser.add_argument("--version", action="version", version=f"camless {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_paper(sub)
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
