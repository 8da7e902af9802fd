"""Every message that crosses a process boundary: pydantic models, versioned, validated on receipt.

On the wire a message is its JSON (``encode``); ``decode(Model, payload)`` validates it and raises
:class:`BadMessage` (a ``ValueError``) that says field by field what is wrong. Every model forbids
unknown fields and carries ``schema_version``; a message of another version is rejected, not guessed
at. Units are in the field names. Which key carries which message: docs/architecture.md ("Keys").
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .documents import MAX_DEPTH, json_too_deep, place
from .keys import ValveKind, valve_name, valve_path

SCHEMA_VERSION = 1
CosimMode = Literal["lockstep", "realtime"]
RoleName = Literal["engine", "scheduler", "actuator"]
MAX_STEP_S = 1.0  # a communication step longer than this is an error or an attack: it would stall every role
Finite = Annotated[float, Field(allow_inf_nan=False)]


class BadMessage(ValueError):
    """A payload that is not a valid message of the expected type."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Message(_Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    # limits checked by decode() on the payload before it is parsed (None: none beyond the parser's own)
    max_payload_bytes: ClassVar[int | None] = None
    max_depth: ClassVar[int | None] = None


class ValveId(_Model):
    cylinder: int = Field(ge=1, le=16)
    kind: ValveKind
    index: int = Field(ge=0, le=3)

    @property
    def path(self) -> str:
        return valve_path(self.cylinder, self.kind, self.index)

    @property
    def name(self) -> str:
        """A key-chunk-safe name: ``c1-intake-0``."""
        return valve_name(self.cylinder, self.kind, self.index)


class CrankForecast(_Model):
    """The crank from ``t_s`` on: angle there and the speed as piecewise-linear knots (camless.runtime.crank)."""

    t_s: Finite = Field(ge=0.0)
    crank_angle_deg: Finite = Field(ge=0.0, description="absolute, cumulative from the run start")
    load: Finite = Field(ge=0.0, le=1.0)
    speed_knots: list[tuple[Finite, Finite]] = Field(min_length=1, max_length=64, description="(t_s, engine_speed_rpm)")

    @model_validator(mode="after")
    def _knots(self) -> "CrankForecast":
        if self.speed_knots[0][0] != self.t_s:
            raise ValueError("the first speed knot must be at t_s")
        for (ta, _), (tb, _) in zip(self.speed_knots, self.speed_knots[1:]):
            if tb <= ta:
                raise ValueError("speed knot times must increase")
        if any(n <= 0.0 or n > 20000.0 for _, n in self.speed_knots):
            raise ValueError("engine speeds must lie in (0, 20000] rpm")
        return self


class GasForceForecast(_Model):
    """The gas force on the heads of one cylinder's valves of one kind over a cycle window, from the engine's
    gas exchange (docs/model.md section 20): ``force_N[i]`` at cylinder-local ``start_local_deg + i step_deg``."""

    cylinder: int = Field(ge=1, le=16)
    kind: ValveKind
    window_cycle: int = Field(description="the engine cycle whose window (local 180-900 deg) the trace comes from")
    start_local_deg: Finite = Field(ge=0.0, lt=720.0)
    step_deg: Finite = Field(gt=0.0, le=10.0)
    force_N: list[Finite] = Field(min_length=2, max_length=2048, description="positive opens the valve")


class TrappedCharge(_Model):
    """What one cylinder's settled cycle window trapped, against its demand (load from timing, docs/model.md section 21)."""

    cylinder: int = Field(ge=1, le=16)
    cycle: int = Field(ge=-1, description="the cylinder's engine cycle whose intake event trapped it")
    trapped_air_mg: Finite = Field(ge=0.0, le=5000.0, description="fresh air in the cylinder at the start of combustion, mg")
    demand_air_mg: Finite = Field(gt=0.0, le=5000.0, description="what the cycle should have trapped, mg")
    reference_air_mg: Finite = Field(gt=0.0, le=5000.0, description="load 1's trapped air at the cycle's speed, mg (the demand's scale)")
    demand_load: Finite | None = Field(None, ge=0.0, le=1.0, description="the load the demand was set from (the window's, "
                                       "docs/model.md A34); None for a fixed demand, which no load moves")


class EngineStep(Message):
    """One communication step: every process advances from ``t_s`` to ``t_end_s``."""

    run_id: str
    engine_incarnation: int = Field(ge=0, description="the engine that sends it (its liveliness token): another is refused")
    step: int = Field(ge=0)
    t_s: Finite = Field(ge=0.0)
    t_end_s: Finite
    forecast: CrankForecast
    final: bool = False
    down: list[str] = Field(default_factory=list, description="valves whose actuator is down (a fault): their cylinders are shut")
    incarnations: dict[str, int] = Field(default_factory=dict, description="valve -> the actuator incarnation the engine accepts")
    due_unix_s: Finite | None = Field(None, description="real time: when the engine's clock makes the step due (wall clock, s)")
    sent_unix_s: Finite | None = Field(None, description="real time: when the engine sent the step (its wall clock, s): a receiver "
                                       "reads how late it heard it from the spread of (arrival - sent), not from the two clocks")
    gas_forces: list[GasForceForecast] = Field(default_factory=list, max_length=64,
                                               description="new gas force forecasts since the last step (lockstep, [gas] valve_force)")


    charges: list[TrappedCharge] = Field(default_factory=list, max_length=64,
                                         description="cycles whose trapped air the engine learned since its last step (a trapped-air demand's feedback)")

    @model_validator(mode="after")
    def _order(self) -> "EngineStep":
        if not self.t_end_s > self.t_s or self.forecast.t_s != self.t_s:
            raise ValueError("a step needs t_end_s > t_s and a forecast starting at t_s")
        if self.t_end_s - self.t_s > MAX_STEP_S:
            raise ValueError(f"a step may not be longer than {MAX_STEP_S:g} s (scenarios allow 0.05 s)")
        return self


class ValveEventCommand(_Model):
    """One valve event of one engine cycle: pass 1 mm going up at the open angle, going down at the close angle."""

    cycle: int = Field(ge=-1)
    open_local_deg: Finite = Field(ge=0.0, lt=720.0)
    close_local_deg: Finite = Field(ge=0.0, lt=720.0)
    open_crank_deg: Finite = Field(ge=0.0, description="absolute crank angle of the opening")
    close_crank_deg: Finite = Field(description="absolute crank angle of the closing")
    lift_m: Finite = Field(gt=0.0)
    strategy_version: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _order(self) -> "ValveEventCommand":
        if not self.close_crank_deg > self.open_crank_deg:
            raise ValueError("close_crank_deg must come after open_crank_deg")
        return self


class ValveCommand(Message):
    """The scheduler's commands for one valve (answered by a :class:`CommandAck`)."""

    run_id: str
    scheduler_incarnation: int = Field(ge=0, description="the scheduler that sends it (its liveliness token): another is refused")
    valve: ValveId
    # one event a cycle: a real-time scheduler's first step commits up to 16 at 6000 rpm (two steps of 0.05 s and
    # scheduler.core.REALTIME_LOOKAHEAD_S); twice that bounds the message (about 6 kB) with room to spare
    events: list[ValveEventCommand] = Field(default_factory=list, max_length=32)
    cancel_pending: bool = Field(False, description="drop every event not yet started (a fault shut the cylinder)")

    @model_validator(mode="after")
    def _something(self) -> "ValveCommand":
        if not self.events and not self.cancel_pending:
            raise ValueError("events: a command needs at least one event, or cancel_pending")
        return self


class CommandAck(Message):
    valve: ValveId
    incarnation: int = Field(ge=0, description="the actuator that answers: the scheduler books only the one the engine accepts")
    accepted_cycles: list[int]
    rejected: list[str] = Field(default_factory=list, description="one reason per refused event")


EventStatus = Literal["ok", "lift_short", "late_open", "late_close", "skipped", "gas_blocked"]


class EventReport(_Model):
    """What one commanded valve event achieved (timing read where the lift passes 1 mm)."""

    cycle: int
    engine_speed_rpm: Finite
    commanded_open_local_deg: Finite
    commanded_close_local_deg: Finite
    commanded_lift_m: Finite
    achieved_open_local_deg: Finite | None
    achieved_close_local_deg: Finite | None
    open_error_deg: Finite | None = Field(description="achieved minus commanded, crank degrees")
    close_error_deg: Finite | None
    peak_lift_m: Finite
    hold_ripple_m: Finite | None = Field(None, ge=0.0, description="peak to peak lift from 2 ms after the latch to the close "
                                         "command, m (None: not run, or no hold that long)")
    seating_velocity_m_s: Finite | None
    status: list[EventStatus]
    note: str = ""
    strategy_version: int = 0
    # from the open command to the seat (valve_actuator/model/energy.py); None for an event not run
    electrical_energy_J: Finite | None = Field(None, description="drawn by a drive without charge recovery, J")
    electrical_energy_recovered_J: Finite | None = Field(None, description="drawn by a drive that recovers charge, J")
    mechanical_work_J: Finite | None = Field(None, description="net work of the piezo force on the mechanism, J")
    brake_energy_J: Finite | None = Field(None, description="dissipated in the closing brake, J")
    # the gas force on the head (docs/model.md section 20); None when the event ran without one
    gas_force_at_open_N: Finite | None = Field(None, description="forecast gas force at the commanded opening, N, + opens")
    gas_window_cycle: int | None = Field(None, description="the engine cycle window the force forecast came from")


class ActuatorStepReply(Message):
    """An actuator's answer to an :class:`EngineStep`: where its valve stands at ``t_s`` and what finished."""

    valve: ValveId
    incarnation: int
    step: int
    t_s: Finite
    lift_m: Finite
    velocity_m_s: Finite
    voltage_V: Finite
    clutch: int = Field(ge=-1, le=1)
    events: list[EventReport] = Field(default_factory=list)
    # the valve's lift over the step on the recording grid (the engine's gas exchange runs on it)
    samples_t0_s: Finite | None = Field(None, ge=0.0, description="time of the first sample")
    samples_dt_s: Finite | None = Field(None, gt=0.0, le=1e-3, description="the grid's spacing")
    samples_lift_m: list[Finite] = Field(default_factory=list, max_length=100_000, description="lift at t0 + k dt, m")


class TelemetryBatch(Message):
    """Samples of one valve on a uniform grid (published for live tools; the recording has them all)."""

    valve: ValveId
    t_s: list[Finite]
    lift_m: list[Finite]
    velocity_m_s: list[Finite]
    voltage_V: list[Finite]
    clutch: list[int]

    @field_validator("lift_m", "velocity_m_s", "voltage_V", "clutch")
    @classmethod
    def _same_length(cls, v, info):
        if len(v) != len(info.data.get("t_s", v)):
            raise ValueError("every column must have as many samples as t_s")
        return v


class LagReport(Message):
    """Real time: a valve's computation trails the crank by more than an engine cycle (said while it runs)."""

    valve: ValveId
    t_s: Finite = Field(ge=0.0, description="engine time the valve has computed up to")
    lag_s: Finite = Field(ge=0.0)
    lag_deg: Finite = Field(ge=0.0)
    cycles: Finite = Field(ge=0.0, description="the lag in engine cycles (720 deg)")


class SchedulerStepReply(Message):
    incarnation: int = Field(ge=0, description="the scheduler that answers: the engine takes only the live one's")
    step: int = Field(ge=0)
    commanded: int = Field(ge=0, description="valve events committed in this step")


class Control(Message):
    """Run control, put on ``control``: every role ends its work and exits when told to stop."""

    command: Literal["stop"]
    reason: str = Field("", max_length=1000)
    incarnation: int | None = Field(None, ge=0, description="on engine/end: the engine's incarnation (checked against its token)")


def _finite_tree(value: Any, max_depth: int | None = None) -> Any:
    """Free-form tables (scenario, strategy documents) may hold no NaN or infinity: JSON cannot carry them.

    With ``max_depth``, neither tables nor arrays nested deeper than that. A walk with its own
    stack: it never recurses, whatever it is given.
    """
    stack: list[tuple[Any, int, tuple]] = [(value, 1, ())]
    while stack:
        v, depth, path = stack.pop()
        if isinstance(v, float):
            if not math.isfinite(v):
                raise ValueError(f"{place(path) if path else 'a value'} is {v!r}: numbers must be finite")
            continue
        if isinstance(v, dict):
            items = list(v.items())
        elif isinstance(v, list):
            items = list(enumerate(v))
        else:
            continue
        if max_depth is not None and depth > max_depth:
            raise ValueError(f"{place(path) if path else 'the table'}: tables and arrays may nest at most {max_depth} deep")
        stack.extend((child, depth + 1, path + (k,)) for k, child in reversed(items))  # reversed: the first bad one is named
    return value


# A request's payload: the largest strategy the other limits allow is about 300 KiB as the compact
# JSON a request carries; a strategy file within its limit (camless.app.strategy, 768 KiB) fits but
# for numbers JSON writes longer than TOML did (the client then refuses it with the size). Refused
# before it is parsed.
MAX_REQUEST_BYTES = 768 * 1024
# Request ids: made by the client (a uuid4's 32 hex digits), safe as a key chunk and in a file name.
REQUEST_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"


class StrategyRequest(Message):
    """To ``strategy/request``: send a strategy document (validated by the scheduler), revert to the run's first,
    or ask what became of an earlier request (``status``, by its ``request_id``).

    ``request_id`` names the request: the scheduler remembers the answers to the last requests
    (``scheduler.core.REMEMBERED_REQUESTS``) and answers a repeat of an id with the answer it gave,
    applying nothing twice; ``status`` is answered with that answer, or ``known = false``.
    """

    max_payload_bytes: ClassVar[int | None] = MAX_REQUEST_BYTES
    max_depth: ClassVar[int | None] = MAX_DEPTH + 1  # the strategy sits one level down, in the request

    action: Literal["send", "revert", "status"]
    request_id: str = Field(pattern=REQUEST_ID_PATTERN, description="the client's id for this request (a uuid4 in hex)")
    strategy: dict[str, Any] | None = Field(None, description="the strategy document (TOML/JSON as a table)")
    sender: str = Field("", max_length=64)

    @field_validator("strategy")
    @classmethod
    def _finite(cls, v):
        return None if v is None else _finite_tree(v, max_depth=MAX_DEPTH)

    @model_validator(mode="after")
    def _doc(self) -> "StrategyRequest":
        if (self.action == "send") != (self.strategy is not None):
            raise ValueError("'send' needs a strategy and 'revert' and 'status' take none")
        return self


class StrategyReply(Message):
    """The scheduler's explicit accept or reject; on reject, every reason with its validation layer."""

    accepted: bool
    version: int = Field(ge=1, description="the active version after this request")
    name: str
    effective_cycles: dict[int, int] = Field(default_factory=dict, description="cylinder -> first cycle under it")
    effective_t_s: dict[int, float] = Field(default_factory=dict, description="cylinder -> when that cycle starts (forecast)")
    deactivated: list[int] = Field(default_factory=list)
    reasons: list[str] = Field(default_factory=list)
    request_id: str = Field("", max_length=64, description="the request this answers")
    repeat: bool = Field(False, description="the answer given before to this request id: nothing was applied again")
    known: bool = Field(True, description="false: a status query for an id the scheduler has no answer for")


class ActiveStrategy(Message):
    """What ``strategy/active`` answers: the strategy in force and how it got there."""

    version: int = Field(ge=1)
    name: str
    strategy: dict[str, Any]
    effective_cycles: dict[int, int]
    history: list[dict[str, Any]]

    @field_validator("strategy", "history")
    @classmethod
    def _finite(cls, v):
        return _finite_tree(v, max_depth=MAX_DEPTH)
    t_s: float = Field(0.0, description="the scheduler's engine time now (start of its last step)")


#: a rerun viewer's gRPC address: rerun+http://HOST:PORT/proxy (rerun:// and rerun+https:// too)
VIEWER_URL_PATTERN = r"^rerun(\+https?)?://[A-Za-z0-9.\-\[\]:]{1,200}:[0-9]{1,5}/proxy$"


class RunInfo(Message):
    """What the launcher serves on ``run/info``: a role started alone learns its run from it."""

    run_id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,96}$")
    scenario: dict[str, Any] = Field(description="the scenario as run, for tools; roles read their own entry of roles")
    roles: dict[RoleName, dict[str, Any]] = Field(description="each role's own configuration (engine.config, scheduler.config, valve_actuator.config)")
    out_dir: str
    viewer_url: str | None = Field(None, pattern=VIEWER_URL_PATTERN, max_length=256,
                                   description="a rerun viewer the roles stream their recording into as well (camless run --view)")

    @field_validator("scenario", "roles")
    @classmethod
    def _finite(cls, v):
        return _finite_tree(v)


M = TypeVar("M", bound=BaseModel)


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json().encode()


MAX_DESCRIBED = 50  # at most this many fields in one description (a huge bad document gives a short answer)


def describe(err: ValidationError) -> str:
    """Field-by-field reasons, one per line: ``events.0.lift_m: Input should be greater than 0``."""
    lines = []
    errors = err.errors()
    for e in errors[:MAX_DESCRIBED]:
        loc = place(e["loc"]) if e["loc"] else "(message)"
        lines.append(f"{loc}: {e['msg']}")
    if len(errors) > MAX_DESCRIBED:
        lines.append(f"... and {len(errors) - MAX_DESCRIBED} more")
    return "\n".join(lines)


def decode(model: type[M], payload: bytes) -> M:
    """The message in ``payload``, or :class:`BadMessage`; a model's own limits are checked before the payload is parsed."""
    limit = getattr(model, "max_payload_bytes", None)
    if limit is not None and len(payload) > limit:
        raise BadMessage(f"not a valid {model.__name__}: the payload is {len(payload)} bytes, more than the {limit} a "
                         f"{model.__name__} may have")
    depth = getattr(model, "max_depth", None)
    if depth is not None and json_too_deep(bytes(payload), depth) is not None:
        raise BadMessage(f"not a valid {model.__name__}: tables and arrays nest more than {depth} deep")
    try:
        return model.model_validate_json(payload)
    except ValidationError as err:
        raise BadMessage(f"not a valid {model.__name__}:\n{describe(err)}") from None
