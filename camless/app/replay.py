"""``camless replay RUN_DIR``: run a recorded run again from what it recorded, and compare.

The inputs come from ``RUN_DIR/inputs.jsonl`` (camless/app/inputs.py): the scenario, every strategy
request with the step after which the scheduler handled it, and every fault with the step where the
engine saw the valve go down and the step where a new incarnation was admitted. The replay runs the
scenario in lockstep in this process (camless/app/inprocess.py: the same role code over the
in-memory bus, which gives the multi-process results bit for bit) and, between two steps, puts
each input back where it was:

- a **strategy request** goes to the scheduler after the step it was handled after, as a client's
  query on ``strategy/request`` with the same id, sender and document: the scheduler is then in the
  state it was in, so it validates and applies the request the same way (its answer is checked
  against the recorded one);
- a **fault**: after the step where the engine saw the valve down, the valve's actuator is stopped
  as a kill leaves it (token gone, journal and recording part on disk, no part file); before the
  step where the restarted incarnation was admitted, that incarnation is started. What the killed
  process did inside its last step is not known (its last batch of samples died with it), so its
  last event and samples can differ; every other valve's must not.
- a **real-time run** replays in lockstep: its strategy changes take effect at the cycles where
  they took effect in the run (``SchedulerCore.set_strategy(from_cycles=...)``). A real-time
  scheduler commits further ahead, and its valves compute late steps together, so the commands
  and the physics are not those of a lockstep run: the comparison says where they part.

Then every valve's events (summary.json's ``events``: every field of every report) and traces
(every recorded scalar series under the valve, sample by sample; for a lockstep run every other
series too: engine, gas, strategy version) are compared: identical, or the first difference.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import inputs as run_inputs

VALVE_SERIES = re.compile(r"^/?cyl/\d+/(intake|exhaust)/\d+/")


class ReplayError(RuntimeError):
    """A run that cannot be replayed (the message says why)."""


@dataclass
class Difference:
    what: str  # "events", "traces", "requests"
    where: str
    recorded: Any
    replayed: Any
    t_s: float | None = None

    def text(self) -> str:
        at = f" at t = {self.t_s:.6f} s" if self.t_s is not None else ""
        return f"{self.what}: {self.where}{at}: recorded {_show(self.recorded)}, replayed {_show(self.replayed)}"


@dataclass
class ReplayReport:
    run_dir: Path
    replay_dir: Path
    mode: str  # the recorded run's
    requests: int = 0
    faults: int = 0
    events: int = 0  # event reports compared
    series: int = 0  # scalar series compared
    samples: int = 0
    differences: list[Difference] = field(default_factory=list)  # the earliest of each kind
    every: list[Difference] = field(default_factory=list)  # the first difference of every series and every valve's events
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return not self.differences

    def as_dict(self) -> dict:
        return {"run_dir": str(self.run_dir), "replay_dir": str(self.replay_dir), "mode": self.mode, "identical": self.identical,
                "requests": self.requests, "faults": self.faults, "events": self.events, "series": self.series,
                "samples": self.samples, "differences": [d.__dict__ | {"text": d.text()} for d in self.differences],
                "every_difference": [d.__dict__ | {"text": d.text()} for d in self.every],
                "notes": self.notes}


def _show(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    text = json.dumps(v, default=str) if not isinstance(v, str) else v
    return text if len(text) <= 160 else text[:157] + "..."


# --- putting the inputs back -------------------------------------------------------------------


def _plan(inp: run_inputs.RunInputs) -> dict[int, list[tuple[str, Any]]]:
    """What to do after each step (-1: before the first), in the order it happened."""
    plan: dict[int, list[tuple[str, Any]]] = {}
    events: list[tuple[int, str, Any]] = []  # (after step, kind, input): requests in the order handled, then faults
    events += [(r.after_step, "request", r) for r in inp.strategy_requests]
    for f in inp.faults:
        events.append((f.down_after_step, "down", f))
        if f.back_before_step is not None:
            events.append((f.back_before_step - 1, "up", f))
    for step, kind, item in sorted(events, key=lambda e: e[0]):  # stable: the order within a step is kept
        plan.setdefault(step, []).append((kind, item))
    return plan


def _injector(inp: run_inputs.RunInputs, report: ReplayReport) -> Callable:
    from camless.runtime.messages import BadMessage, StrategyReply, StrategyRequest, decode, encode

    plan = _plan(inp)
    realtime = inp.run.mode != "lockstep"

    def after_step(run, k: int) -> None:
        for kind, item in plan.get(k, []):
            if kind == "request":
                req = StrategyRequest(action=item.action, request_id=item.request_id, sender=item.sender, strategy=item.strategy)
                if realtime:  # the change where it took effect in the run, not where lockstep would put it
                    try:
                        reply = run.scheduler.handle_request(req, from_cycles=dict(item.effective_cycles) if item.accepted
                                                             and not item.repeat else None)
                    except ValueError as err:
                        d = Difference("requests", f"request {item.request_id} after step {k}", "applied", f"cannot be placed: {err}")
                        report.every.append(d)
                        if not any(x.what == "requests" for x in report.differences):
                            report.differences.append(d)
                        continue
                else:
                    replies = run.bus.query(run.keys.strategy_request(), encode(req), timeout_s=5.0)
                    try:
                        reply = decode(StrategyReply, replies[0].payload) if replies and replies[0].ok else None
                    except BadMessage:
                        reply = None
                got = None if reply is None else (reply.accepted, reply.version, dict(reply.effective_cycles) if reply.accepted else {})
                want = (item.accepted, item.version, dict(item.effective_cycles))
                if got != want:
                    d = Difference("requests", f"request {item.request_id} ({item.action} {item.name!r}) after step {k}",
                                   {"accepted": want[0], "version": want[1], "effective_cycles": want[2]},
                                   None if got is None else {"accepted": got[0], "version": got[1], "effective_cycles": got[2]})
                    report.every.append(d)
                    if not any(x.what == "requests" for x in report.differences):
                        report.differences.append(d)
            elif kind == "down":
                if item.valve in run.actuators:
                    run.stop_actuator(item.valve)
            elif kind == "up":
                run.start_actuator(item.valve, item.new_incarnation or item.incarnation + 1)

    return after_step


# --- comparing ---------------------------------------------------------------------------------


def _scalars(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar series of a run: from run.rrd, or from its parts (a valve's incarnations joined)."""
    from camless.runtime.recording import read_scalars

    merged = run_dir / "run.rrd"
    if merged.is_file():
        return read_scalars(merged)
    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for part in sorted((run_dir / "parts").glob("*.rrd")):
        for ent, series in read_scalars(part).items():
            out.setdefault(ent, []).append(series)
    joined = {}
    for ent, pieces in out.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        joined[ent] = (t[order], v[order])
    return joined


def _first_trace_difference(name: str, a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> Difference | None:
    (ta, va), (tb, vb) = a, b
    n = min(len(ta), len(tb))
    same_t = ta[:n] == tb[:n]
    same_v = (va[:n] == vb[:n]) if va.ndim == 1 else np.all(va[:n] == vb[:n], axis=tuple(range(1, va.ndim)))
    bad = np.flatnonzero(~(same_t & same_v))
    if bad.size:
        i = int(bad[0])
        if ta[i] != tb[i]:
            return Difference("traces", f"{name} sample {i}", f"t = {float(ta[i])!r} s", f"t = {float(tb[i])!r} s", float(min(ta[i], tb[i])))
        return Difference("traces", name, _value(va[i]), _value(vb[i]), float(ta[i]))
    if len(ta) != len(tb):
        longer, t = ("recorded", ta[n]) if len(ta) > len(tb) else ("replayed", tb[n])
        return Difference("traces", f"{name}: {len(ta)} recorded samples, {len(tb)} replayed; from sample {n} only the {longer} run has them",
                          len(ta), len(tb), float(t))
    return None


def _value(v) -> Any:
    return float(v) if np.ndim(v) == 0 else [float(x) for x in np.ravel(v)]


def _before(series: dict, t_end_s: float | None) -> dict:
    if t_end_s is None:
        return series
    out = {}
    for name, (t, v) in series.items():
        keep = t < t_end_s - 1e-12  # s: samples of the steps before t_end_s (a step's samples start at its own start)
        if keep.any():
            out[name] = (t[keep], v[keep])
    return out


def _lost_with_kills(recorded: dict, replayed: dict, kills: list[tuple[str, float, float]], report: ReplayReport) -> dict:
    """``replayed`` without the samples a kill took with it: a killed process never sent its last batch
    (valve_actuator.node.RECORD_BATCH_S of engine time) nor the step it was in. For each kill (valve
    path, t_lo, t_hi), a replayed sample of that valve in (t_lo, t_hi] that the recording lacks is
    set aside and counted in a note; every other sample is compared as usual."""
    if not kills:
        return replayed
    out = dict(replayed)
    for path, lo, hi in kills:
        dropped, first, last = 0, math.inf, -math.inf
        for name, (t, v) in replayed.items():
            if not name.lstrip("/").startswith(path + "/") or name not in recorded:
                continue
            gone = (t > lo) & (t <= hi) & ~np.isin(t, recorded[name][0])
            if gone.any():
                out[name] = (t[~gone], v[~gone])
                dropped += int(gone.sum())
                first, last = min(first, float(t[gone].min())), max(last, float(t[gone].max()))
        if dropped:
            report.notes.append(f"{path}: {dropped} samples from t = {first:.4f} to {last:.4f} s are only in the replay: the kill "
                                "took them with the process (its last batch, never sent); not compared")
    return out


def compare_traces(recorded: dict, replayed: dict, report: ReplayReport, *, valves_only: bool,
                   t_end_s: float | None = None, kills: list[tuple[str, float, float]] = ()) -> list[Difference]:
    """The first difference of every series that differs, the earliest in sim time first (valves first at a tie);
    ``t_end_s``: only the samples before it; ``kills``: what each kill took with it is set aside (``_lost_with_kills``)."""
    recorded, replayed = _before(recorded, t_end_s), _before(replayed, t_end_s)
    replayed = _lost_with_kills(recorded, replayed, list(kills), report)
    names = sorted(set(recorded) | set(replayed))
    if valves_only:
        names = [n for n in names if VALVE_SERIES.match(n)]
    found: list[Difference] = []
    for name in names:
        if name not in recorded or name not in replayed:
            which = "replay" if name in replayed else "recording"
            t = float((replayed if name in replayed else recorded)[name][0][0]) if len((replayed if name in replayed else recorded)[name][0]) else None
            found.append(Difference("traces", f"{name}: only in the {which}", name in recorded, name in replayed, t))
            continue
        report.series += 1
        report.samples += len(recorded[name][0])
        d = _first_trace_difference(name, recorded[name], replayed[name])
        if d is not None:
            found.append(d)
    return sorted(found, key=lambda d: (math.inf if d.t_s is None else d.t_s, not VALVE_SERIES.match(d.where), d.where))


MAX_UNCOMPARED_EVENTS = 2  # a stopped run's last step may have finished an event the replay stops short of (one a cycle: two at most)


def compare_events(recorded: dict, replayed: dict, report: ReplayReport, *, truncated: bool = False) -> list[Difference]:
    """Every valve's event reports, field by field: the first difference of each valve, in cycle order.
    ``truncated``: the recording may end with a few events more (those its last, partial, step finished)."""
    found: list[tuple[float, Difference]] = []
    for valve in sorted(set(recorded) | set(replayed)):
        a, b = recorded.get(valve, []), replayed.get(valve, [])
        if truncated and len(b) <= len(a) <= len(b) + MAX_UNCOMPARED_EVENTS:
            a = a[:len(b)]
        report.events += len(a)
        for i in range(max(len(a), len(b))):
            if i >= len(a) or i >= len(b):
                extra = (b if i >= len(a) else a)[i]
                found.append((float(extra.get("cycle", 0)), Difference(
                    "events", f"{valve} event {i} (cycle {extra.get('cycle')}): only in the {'replay' if i >= len(a) else 'recording'}",
                    len(a), len(b))))
                break
            if a[i] != b[i]:
                key = next(k for k in sorted(set(a[i]) | set(b[i])) if a[i].get(k) != b[i].get(k))
                found.append((float(a[i].get("cycle", 0)), Difference("events", f"{valve} event {i} (cycle {a[i].get('cycle')}): {key}",
                                                                       a[i].get(key), b[i].get(key))))
                break
    return [d for _, d in sorted(found, key=lambda x: (x[0], x[1].where))]


# --- the replay --------------------------------------------------------------------------------


def replay(run_dir: str | Path, out_dir: str | Path | None = None, *, say=print, install_signal_handlers: bool = True) -> ReplayReport:
    """Re-execute the run recorded in ``run_dir`` (into ``out_dir``, a temporary folder when None,
    removed afterwards) and compare its events and traces with the recorded ones."""
    from .inprocess import run_in_process
    from .scenario import ScenarioError, Scenario

    run_dir = Path(run_dir).resolve()
    try:
        inp = run_inputs.read(run_dir)
    except run_inputs.InputsError as err:
        raise ReplayError(str(err)) from None
    try:
        recorded_summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ReplayError(f"{run_dir / 'summary.json'}: {err} (the recorded events are read from it)") from None
    from pydantic import ValidationError

    from camless.runtime.messages import describe

    try:
        scenario = Scenario.model_validate(inp.run.scenario)
    except ValidationError as err:
        raise ReplayError("the recorded scenario is not one this camless can run:\n" + describe(err)) from None
    if scenario.cosim.mode != "lockstep":
        scenario = scenario.with_overrides(mode="lockstep")
    temp = out_dir is None
    out = Path(tempfile.mkdtemp(prefix="camless-replay-")) if temp else Path(out_dir).resolve()
    report = ReplayReport(run_dir=run_dir, replay_dir=out, mode=inp.run.mode, requests=len(inp.strategy_requests), faults=len(inp.faults))
    if inp.run.mode != "lockstep":
        report.notes.append("a real-time run, replayed in lockstep with its strategy changes at the cycles where they took effect: "
                            "its scheduler committed further ahead and its valves computed late steps together, so its commands "
                            "and physics need not match a lockstep run's; the valves' traces and events are compared")
    if inp.faults:
        report.notes.append(f"{len(inp.faults)} fault(s) placed at the step boundary after the step where the engine saw the valve "
                            "down: what the killed process did inside that step is not known (its last batch of samples died with "
                            "it), so its last event and samples can differ")
    stop_after = None  # a run that stopped before its end: replay the steps it surely finished, compare up to there
    planned = math.ceil(scenario.duration_s / inp.run.step_s - 1e-9)  # engine.core.EngineCore.n_steps
    if inp.run.steps is not None and inp.run.steps < planned:
        stop_after = max(inp.run.steps - 2, -1)
        report.notes.append(f"the recorded run stopped in its step {inp.run.steps - 1} of {planned} ({inp.run.status}), which its "
                            f"valves may not all have finished: replayed to the end of step {stop_after}, the valves' events "
                            f"compared up to t = {(stop_after + 1) * inp.run.step_s:g} s and their traces up to the start of "
                            "the recording batch that holds it (a batch is thinned over all its samples)")
    inject = _injector(inp, report)
    stopped_here = []

    def after_step(run, k: int) -> None:
        inject(run, k)
        if stop_after is not None and k == stop_after:
            stopped_here.append(k)
            run.stop()

    try:
        try:
            result = run_in_process(scenario, out, say=lambda text: None, install_signal_handlers=install_signal_handlers, merge=False,
                                    after_step=after_step)
        except ScenarioError as err:
            raise ReplayError(f"the recorded scenario is refused now: {err}") from None
        if result.exit_code == 130 and not stopped_here:
            raise KeyboardInterrupt
        replayed_summary = result.summary or {}
        from valve_actuator.node import RECORD_BATCH_S

        # a stopped run: the recorded valves' last batch was thinned over samples the replay does not make (they
        # ran on past the step replayed to), so their traces are compared up to the start of that batch
        t_end = None if stop_after is None else math.floor((stop_after + 1) * inp.run.step_s / RECORD_BATCH_S + 1e-9) * RECORD_BATCH_S
        events = compare_events(recorded_summary.get("events", {}), replayed_summary.get("events", {}), report,
                                truncated=stop_after is not None)
        from camless.runtime.keys import parse_valve_name, valve_path

        step_s = inp.run.step_s
        # a kill takes with it the step the valve was in (the replay stops it at that step's end) and the batch before
        ends = [(f.valve, (f.down_after_step + 1) * step_s) for f in inp.faults]
        kills = [(valve_path(*parse_valve_name(v)), end - RECORD_BATCH_S - step_s, end) for v, end in ends]
        traces = compare_traces(_scalars(run_dir), _scalars(out), report, t_end_s=t_end, kills=kills,
                                valves_only=inp.run.mode != "lockstep" or stop_after is not None)
        report.every += events + traces
        report.differences += [d for d in (events[:1] + traces[:1])]
        return report
    finally:
        if temp:
            shutil.rmtree(out, ignore_errors=True)


__all__ = ["Difference", "ReplayError", "ReplayReport", "compare_events", "compare_traces", "replay"]
