"""Scenario files: what one ``camless run`` simulates. TOML, validated by pydantic (``extra="forbid"``).

A scenario composes the roles' own configuration schemas (``engine.geometry.EngineGeometry``,
``scheduler.timing_map.TimingMaps``): those two are leaf modules that import nothing of ours but
``camless.runtime.keys``, the one place where ``camless`` imports from a role package (docs/architecture.md).

Example (``scenarios/default.toml`` is the full one)::

    name = "i4-ramp"
    duration_s = 3.0
    [engine]
    cylinders = 4                      # firing order 1-3-4-2 by default
    speed = { t_s = [0, 3], engine_speed_rpm = [1000, 3000] }
    load  = { t_s = [0, 3], load = [0.5, 1.0] }
    [valves]
    intake_per_cylinder = 1
    exhaust_per_cylinder = 1

``load_scenario`` raises :class:`ScenarioError` whose message names every bad field.

The timing maps (``[timing]``, the shipped calibration when left out) are the run's first
strategy, so they pass the same four checks as a strategy sent at run time
(``scheduler.strategy.validate_strategy``: schema, engine sense, actuator feasibility,
valve-to-piston clash), with the scenario's cylinders, engine geometry and actuator drive
(``SchedulerConfig``) and at its starting, lowest and highest speed (a revert is checked at the
speed of the moment, which lies between). A reason is reported as ``timing: <layer>: ...``.

``[strategy]`` (optional) is a whole strategy document, the schema of ``camless strategy send``
(per-cylinder overrides and deactivation included), that the run starts with in place of
``[timing]``: like every strategy it patches the shipped calibration, so a scenario gives one or
the other. It passes the same four checks. Sweeps use it for their strategy axis (``camless sweep``).
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from camless.runtime.documents import MAX_DEPTH, DocumentError, read_document, tree_too_deep
from camless.runtime.keys import ValveKind
from camless.runtime.messages import CosimMode, ValveId, describe
from engine.config import EngineConfig, GasRunConfig, LoadProfile, SpeedProfile
from engine.firing import cylinder_phases_deg, validate_firing_order
from engine.geometry import EngineGeometry
from scheduler.charge_control import ChargeControlConfig
from scheduler.config import SchedulerConfig
from scheduler.strategy import Strategy, validate_strategy
from scheduler.timing_map import TimingMaps, default_maps
from valve_actuator.config import ActuatorConfig
from valve_actuator.capability import SCHEDULE_VOLTAGES_V

DEFAULT_FIRING_ORDERS = {1: [1], 2: [1, 2], 3: [1, 3, 2], 4: [1, 3, 4, 2], 6: [1, 5, 3, 6, 2, 4]}
# A scenario file: the largest one the schema allows (six timing maps at the size limits, speed and
# load profiles of 256 knots, every number to full precision) is about 100 KiB written compactly and
# about 250 KiB with one number a line; a larger file is no scenario.
MAX_SCENARIO_BYTES = 512 * 1024
STRATEGIES_DIR = Path(__file__).resolve().parent / "scenarios" / "strategies"  # the shipped presets
MAX_DESCRIPTION_CHARS = 1000  # a line or a paragraph; every role gets the scenario (run/info), so it stays small


class ScenarioError(ValueError):
    """A scenario file that cannot be run; the message names each bad field."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class EngineSpec(_Model):
    cylinders: int = Field(4, ge=1, le=12)
    firing_order: list[int] | None = Field(None, description="default: I4 1-3-4-2, I6 1-5-3-6-2-4, ...")
    geometry: EngineGeometry = EngineGeometry()
    speed: SpeedProfile
    load: LoadProfile = LoadProfile()

    @model_validator(mode="after")
    def _order(self) -> "EngineSpec":
        order = self.firing_order
        if order is None:
            if self.cylinders not in DEFAULT_FIRING_ORDERS:
                raise ValueError(f"give firing_order: there is no default for {self.cylinders} cylinders")
            object.__setattr__(self, "firing_order", list(DEFAULT_FIRING_ORDERS[self.cylinders]))
        else:
            if len(order) != self.cylinders:
                raise ValueError(f"firing_order has {len(order)} entries for {self.cylinders} cylinders")
            validate_firing_order(order)
        return self


class ValvesSpec(_Model):
    intake_per_cylinder: int = Field(1, ge=0, le=2)
    exhaust_per_cylinder: int = Field(1, ge=0, le=2)
    cylinders: list[int] | None = Field(None, description="cylinders that have actuators (default: all)")


class CosimSpec(_Model):
    mode: CosimMode = "lockstep"
    step_s: float = Field(0.02, ge=1e-3, le=0.05, description="communication step, s (events are stamped in crank angle and sent ahead: a coarse step costs no accuracy)")
    sample_s: float = Field(1e-4, ge=1e-5, le=1e-3, description="recording grid of the valve traces, s")
    forecast_horizon_s: float = Field(0.25, ge=0.05, le=2.0, description="how far ahead the engine's speed forecast reaches, s")
    barrier_timeout_s: float = Field(30.0, gt=0.0, le=300.0, description="longest wait for one step's replies, s")


class ActuatorSpec(_Model):
    voltage_V: float = Field(1000.0, ge=700.0, le=1500.0, description="square-wave amplitude (683 V is the least that reaches 10 mm)")
    timing: Literal["trials", "learned"] = Field(
        "trials",
        description="how command instants are found: 'trials' re-runs the plant from a saved state (on the angles, "
        "costlier); 'learned' runs it once, from lead tables learned from the measured crossings (docs/model.md)",
    )
    control: Literal["open_loop", "closed_loop"] = Field(
        "open_loop",
        description="'open_loop': the paper's square-wave drive and fixed brake; 'closed_loop': the sampled controller "
        "on the stem sensor, a descent-speed law on the eddy-current brake (docs/model.md sections 22-23)",
    )
    opening: Literal["plain", "scheduled"] = Field(
        "plain",
        description="closed loop only: 'scheduled' runs the opening schedule (overshoot <= 3 %, ripple <= 0.2 mm at its rows: "
        "2.5, 4, 5, 7.5, 8, 10 mm at 700, 1000 or 1500 V), and the scheduler steps each lift down to the largest row that "
        "fits its window (docs/model.md 22.4)",
    )

    @model_validator(mode="after")
    def _opening(self) -> "ActuatorSpec":
        if self.opening == "scheduled":
            if self.control != "closed_loop":
                raise ValueError("opening = 'scheduled' needs control = 'closed_loop': the schedule is the closed loop's")
            if not any(abs(self.voltage_V - v) <= 0.5 for v in SCHEDULE_VOLTAGES_V):
                raise ValueError(f"opening = 'scheduled' has rows at {', '.join(f'{v:g}' for v in SCHEDULE_VOLTAGES_V)} V only "
                                 f"(got voltage_V = {self.voltage_V:g})")
        return self



PresetName = Annotated[str, Field(pattern=r"^[a-z0-9-]{1,48}$")]


class Scenario(_Model):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,48}$")
    description: str = Field("", max_length=MAX_DESCRIPTION_CHARS)
    duration_s: float = Field(gt=0.0, le=600.0, description="engine time to simulate, s")
    engine: EngineSpec
    valves: ValvesSpec = ValvesSpec()
    cosim: CosimSpec = CosimSpec()
    actuator: ActuatorSpec = ActuatorSpec()
    timing: TimingMaps = Field(default_factory=default_maps)
    # a preset's name (laid over the shipped calibration as the run's timing) or a whole strategy table (the run's
    # first strategy, per-cylinder overrides and deactivation included: a sweep's strategy axis)
    strategy: PresetName | Strategy | None = Field(None, description="a strategy preset of scenarios/strategies/ (its name, e.g. "
                                                   "'eivc') laid over the shipped calibration as the run's timing, instead of "
                                                   "[timing]; or a [strategy] table, a whole strategy document the run starts with")
    gas: GasRunConfig = GasRunConfig()

    @model_validator(mode="after")
    def _strategy(self) -> "Scenario":
        if not isinstance(self.strategy, str):
            return self  # none, or a whole strategy (checked with the valves, below)
        path = STRATEGIES_DIR / f"{self.strategy}.toml"
        if not path.is_file():
            names = ", ".join(sorted(p.stem for p in STRATEGIES_DIR.glob("*.toml")))
            raise ValueError(f"strategy: no preset {self.strategy!r} (there are {names})")
        preset = Strategy.model_validate(read_document(path, what=f"strategy {path.name}", max_bytes=MAX_SCENARIO_BYTES, fmt="toml"))
        if preset.cylinders:
            raise ValueError(f"strategy: {self.strategy!r} has per-cylinder overrides, which a scenario's timing cannot hold; send it at run time")
        # the preset's own maps given as [timing] too are what a scenario saved whole holds (inputs.jsonl, a sweep's
        # points): the same run; other maps are a contradiction
        if "timing" in self.model_fields_set and self.timing != preset.maps():
            raise ValueError("give either [timing] or strategy, not both: the preset is the run's timing")
        object.__setattr__(self, "timing", preset.maps())
        return self

    @model_validator(mode="after")
    def _valves(self) -> "Scenario":
        cyl = self.valves.cylinders
        if cyl is not None:
            bad = [c for c in cyl if not 1 <= c <= self.engine.cylinders]
            if bad or len(set(cyl)) != len(cyl):
                raise ValueError(f"valves.cylinders must be distinct cylinders 1..{self.engine.cylinders} (got {cyl})")
        if not self.valve_ids():
            raise ValueError("the scenario has no valves (intake_per_cylinder and exhaust_per_cylinder are both 0)")
        if isinstance(self.strategy, Strategy) and self.timing != default_maps():  # the shipped maps are what a strategy patches anyway
            raise ValueError("give [timing] or [strategy], not both: a strategy patches the shipped calibration, not the scenario's maps")
        return self

    def valve_ids(self) -> list[ValveId]:
        cyls = self.valves.cylinders or list(range(1, self.engine.cylinders + 1))
        kinds: list[tuple[ValveKind, int]] = [("intake", self.valves.intake_per_cylinder), ("exhaust", self.valves.exhaust_per_cylinder)]
        return [ValveId(cylinder=c, kind=k, index=i) for c in sorted(cyls) for k, n in kinds for i in range(n)]

    # --- what each role is given (RunInfo.roles): its own typed configuration, not the scenario
    def engine_config(self) -> EngineConfig:
        e, c = self.engine, self.cosim
        return EngineConfig(
            speed=e.speed, load=e.load, firing_order=e.firing_order, geometry=e.geometry, mode=c.mode, step_s=c.step_s,
            duration_s=self.duration_s, forecast_horizon_s=c.forecast_horizon_s, barrier_timeout_s=c.barrier_timeout_s,
            valves=self.valve_ids(), gas=self.gas,
        )

    def scheduler_config(self) -> SchedulerConfig:
        e = self.engine
        return SchedulerConfig(
            firing_order=e.firing_order, valves=self.valve_ids(), timing=self.timing, geometry=e.geometry,
            mode=self.cosim.mode, step_s=self.cosim.step_s, initial_engine_speed_rpm=e.speed.engine_speed_rpm[0],
            actuator_voltage_V=self.actuator.voltage_V, actuator_control=self.actuator.control, charge_control=self._charge_control(),
            actuator_opening=self.actuator.opening, strategy=self.strategy if isinstance(self.strategy, Strategy) else None,
        )

    def _charge_control(self) -> ChargeControlConfig | None:
        d = self.gas.demand
        if not (d.enabled and self.cosim.mode == "lockstep"):
            return None
        # with the loop off the scheduler still books each cycle's charge against its command (no trim): which
        # cycles a load step reached after their command is then known to the summary either way
        return ChargeControlConfig(gain=d.gain, max_trim_deg=d.max_trim_deg, deadband=d.deadband, feedback=d.feedback)

    def actuator_config(self) -> ActuatorConfig:
        return ActuatorConfig(
            voltage_V=self.actuator.voltage_V, timing=self.actuator.timing, control=self.actuator.control, opening=self.actuator.opening,
            sample_s=self.cosim.sample_s, mode=self.cosim.mode,
            cylinder_phase_deg=cylinder_phases_deg(self.engine.firing_order), geometry=self.engine.geometry,
        )

    def role_configs(self) -> dict[str, dict]:
        """``RunInfo.roles``: each role's configuration as JSON."""
        return {
            "engine": self.engine_config().model_dump(mode="json"),
            "scheduler": self.scheduler_config().model_dump(mode="json"),
            "actuator": self.actuator_config().model_dump(mode="json"),
        }

    def timing_reasons(self) -> list[str]:
        """Why the timing maps would be refused as a strategy, each as ``timing: <layer>: ...`` ([]: they pass).

        The document is the one the scheduler starts with (and a revert goes back to); the
        speeds are the profile's first, lowest and highest. A problem found at several speeds is
        reported once, at the first of them.
        """
        cfg = self.scheduler_config()
        first = cfg.strategy if cfg.strategy is not None else Strategy.from_maps("scenario", cfg.timing)  # a preset is in the timing
        doc = first.model_dump(mode="json", exclude_none=True)
        rpm = self.engine.speed.engine_speed_rpm
        reasons: list[str] = []
        for current_rpm in dict.fromkeys([cfg.initial_engine_speed_rpm, min(rpm), max(rpm)]):
            _, found = validate_strategy(doc, cylinders=cfg.cylinders, geometry=cfg.geometry, current_rpm=current_rpm,
                                         voltage_V=cfg.actuator_voltage_V, control=cfg.actuator_control)
            # a layer's reason for a valve kind at another speed is the same problem said again: the engine
            # rules do not depend on the speed, the actuator and clash layers give one reason per kind
            said = {_AT_SPEED.split(r, maxsplit=1)[0] for r in reasons}
            reasons += [r for r in found if _AT_SPEED.split(r, maxsplit=1)[0] not in said]
        return [f"timing: {r}" for r in reasons]

    def with_overrides(self, *, mode: str | None = None, duration_s: float | None = None) -> "Scenario":
        data = self.model_dump()
        if mode is not None:
            data["cosim"]["mode"] = mode
        if duration_s is not None:
            data["duration_s"] = duration_s
        if data.get("strategy") is not None:
            data.pop("timing")  # the preset gives it again
        return Scenario.model_validate(data)


_AT_SPEED = re.compile(r" at [-+.\de]+ rpm, load ")  # where a strategy reason names its operating point


def check_scenario(scenario: Scenario, source: str = "scenario") -> Scenario:
    """The scenario, if its timing passes the strategy checks; else :class:`ScenarioError` with every reason."""
    reasons = scenario.timing_reasons()
    if reasons:
        if scenario.strategy is None and scenario.timing == default_maps():  # most likely the file has no [timing]: say whose maps these are
            reasons.append("timing: these are the shipped calibration's maps (scheduler/timing_map.py, what a scenario without "
                           "[timing] runs); give [timing] maps that pass for this engine, drive and speed range")
        raise ScenarioError(f"{source} is not a valid scenario:\n" + "\n".join(reasons))
    return scenario


def parse_scenario(data: dict, source: str = "scenario") -> Scenario:
    where = tree_too_deep(data, MAX_DEPTH)  # a table made in Python can be as deep as it likes: refuse before pydantic recurses
    if where is not None:
        raise ScenarioError(f"{source} is not a valid scenario: {where}: tables and arrays may nest at most {MAX_DEPTH} deep")
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{source} is not a valid scenario:\n{describe(err)}") from None
    return check_scenario(scenario, source)


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from a TOML file (UTF-8 whatever the locale), within the size and depth limits; :class:`ScenarioError` else."""
    path = Path(path)
    try:
        data = read_document(path, what=f"scenario {path}", max_bytes=MAX_SCENARIO_BYTES, fmt="toml")
    except DocumentError as err:
        raise ScenarioError(str(err)) from None
    return parse_scenario(data, str(path))
