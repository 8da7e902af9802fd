"""``DIR/inputs.jsonl``: everything a run took from outside, in the order it came; what ``camless replay`` re-executes.

A lockstep run depends on its inputs only: the scenario, the strategy requests (each at the step
after which the scheduler handled it) and the faults (where the engine saw a valve go down and
come back). One JSON object a line:

```
{"run": {"schema_version": 1, "run_id": ..., "mode": "lockstep", "step_s": 0.02, "status": "done", "steps": 150, "scenario": {...}}}
{"strategy_request": {"after_step": 17, "t_s": 0.34, "action": "send", "request_id": ..., "sender": ...,
                      "strategy": {...}, "accepted": true, "version": 2, "effective_cycles": {"1": 4, ...}, "reasons": []}}
{"fault": {"valve": "c1-intake-0", "incarnation": 1, "down_after_step": 40, "detected_t_s": 0.8,
           "back_before_step": 152, "resumed_t_s": 3.04, "new_incarnation": 2, "how": ""}}
```

The launcher writes it at the end of every run (``launch.finish_run``) from the scenario, the
scheduler's journal of requests (``parts/scheduler.inputs.jsonl``, appended as each request is
handled) and the engine's faults (``parts/engine.json``). ``after_step = -1``: before the first step.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from camless.runtime.messages import describe

SCHEMA_VERSION = 1
FILE = "inputs.jsonl"


class InputsError(ValueError):
    """A run folder whose inputs cannot be read: the message says which line and field."""


class _M(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class RunHeader(_M):
    schema_version: int = Field(ge=1, le=SCHEMA_VERSION)
    run_id: str
    mode: str
    step_s: float = Field(gt=0.0)
    status: str = Field(description="how the run ended: done, interrupted (stopped), failed")
    steps: int | None = Field(None, ge=0, description="the engine's steps begun (a stopped run's last one may be partial)")
    scenario: dict[str, Any]


class StrategyInput(_M):
    after_step: int = Field(ge=-1, description="the scheduler handled it after this step (-1: before the first)")
    t_s: float
    action: str
    request_id: str
    sender: str = ""
    strategy: dict[str, Any] | None = None
    accepted: bool
    repeat: bool = False
    version: int
    name: str = ""
    effective_cycles: dict[int, int] = Field(default_factory=dict)
    reasons: list[str] = Field(default_factory=list)


class FaultInput(_M):
    valve: str
    incarnation: int
    down_after_step: int = Field(ge=-1, description="the engine saw the valve down during this step (or at its end)")
    detected_t_s: float
    back_before_step: int | None = Field(None, description="a new incarnation was admitted at the start of this step (None: never)")
    resumed_t_s: float | None = None
    new_incarnation: int | None = None
    how: str = ""


class RunInputs(_M):
    run: RunHeader
    strategy_requests: list[StrategyInput] = Field(default_factory=list)
    faults: list[FaultInput] = Field(default_factory=list)


def _step(t_s: float, step_s: float) -> int:
    return int(round(t_s / step_s))


def collect(out: Path, run_id: str, scenario: dict[str, Any], status: str) -> RunInputs:
    """The run's inputs, from what its roles wrote into ``out/parts``."""
    mode, step_s = scenario["cosim"]["mode"], float(scenario["cosim"]["step_s"])
    requests = []
    journal = out / "parts" / "scheduler.inputs.jsonl"
    if journal.exists():
        for line in journal.read_text(errors="replace").splitlines():
            try:
                requests.append(StrategyInput.model_validate(json.loads(line)["request"]))
            except (json.JSONDecodeError, KeyError, TypeError, ValidationError):
                continue  # a line cut short by a kill: the request after it never happened as far as the run knows
    faults = []
    try:
        engine = json.loads((out / "parts" / "engine.json").read_text())
    except (OSError, json.JSONDecodeError):
        engine = {}
    for f in engine.get("faults", []):
        back = f.get("resumed_t_s")
        faults.append(FaultInput(valve=f["valve"], incarnation=f["incarnation"], down_after_step=_step(f["detected_t_s"], step_s),
                                 detected_t_s=f["detected_t_s"], back_before_step=None if back is None else _step(back, step_s),
                                 resumed_t_s=back, new_incarnation=f.get("new_incarnation"), how=f.get("how", "")))
    header = RunHeader(schema_version=SCHEMA_VERSION, run_id=run_id, mode=mode, step_s=step_s, status=status,
                       steps=engine.get("steps"), scenario=scenario)
    return RunInputs(run=header, strategy_requests=requests, faults=faults)


def write(out: Path, inputs: RunInputs) -> Path:
    lines = [{"run": inputs.run.model_dump(mode="json")}]
    lines += [{"strategy_request": r.model_dump(mode="json")} for r in inputs.strategy_requests]
    lines += [{"fault": f.model_dump(mode="json")} for f in inputs.faults]
    path = Path(out) / FILE
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(line) + "\n" for line in lines))
    tmp.replace(path)
    return path


def read(run_dir: Path) -> RunInputs:
    """``run_dir/inputs.jsonl``, validated line by line; :class:`InputsError` naming the line and field."""
    path = Path(run_dir) / FILE
    if not path.is_file():
        raise InputsError(f"{path}: no such file (a run records its inputs since camless recorded them; this run did not, "
                          f"or {run_dir} is not a run folder)")
    header, requests, faults = None, [], []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or len(rec) != 1:
                raise InputsError(f"{path}:{n}: a line holds one object with one key (run, strategy_request or fault)")
            (kind, body), = rec.items()
            if kind == "run":
                header = RunHeader.model_validate(body)
            elif kind == "strategy_request":
                requests.append(StrategyInput.model_validate(body))
            elif kind == "fault":
                faults.append(FaultInput.model_validate(body))
            else:
                raise InputsError(f"{path}:{n}: unknown record {kind!r} (run, strategy_request or fault)")
        except json.JSONDecodeError as err:
            raise InputsError(f"{path}:{n}: not JSON: {err}") from None
        except ValidationError as err:
            raise InputsError(f"{path}:{n}: {kind}: " + describe(err).replace("\n", f"\n{path}:{n}: {kind}: ")) from None
    if header is None:
        raise InputsError(f"{path}: no 'run' line (the scenario and how the run was made)")
    return RunInputs(run=header, strategy_requests=requests, faults=faults)


__all__ = ["FILE", "FaultInput", "InputsError", "RunHeader", "RunInputs", "StrategyInput", "collect", "read", "write"]
