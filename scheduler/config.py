"""What the scheduler role is given to run: its typed configuration, taken from the run info."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from camless.runtime.messages import CosimMode, ValveId
from engine.geometry import EngineGeometry

from .charge_control import ChargeControlConfig
from .strategy import Strategy
from .timing_map import TimingMaps


class SchedulerConfig(BaseModel):
    """Firing order, the valves to command, the timing maps in force at the start, and the engine
    geometry and starting speed that strategy validation needs (the clash and feasibility checks)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    firing_order: list[int] = Field(min_length=1, max_length=12)
    valves: list[ValveId] = Field(min_length=1)
    timing: TimingMaps
    strategy: Strategy | None = Field(None, description="the strategy the run starts with (version 1) in place of `timing`: "
                                      "a whole strategy document, per-cylinder overrides and deactivation included")
    geometry: EngineGeometry
    mode: CosimMode
    step_s: float = Field(gt=0.0, le=0.05)
    initial_engine_speed_rpm: float = Field(gt=0.0, description="the speed before the first forecast arrives, rpm")
    actuator_voltage_V: float = Field(1000.0, ge=700.0, le=1500.0, description="the actuators' drive: the clash check's envelope depends on it, V")
    actuator_control: Literal["open_loop", "closed_loop"] = Field("open_loop", description="the actuators' controller: the clash check's envelope depends on it")
    actuator_opening: Literal["plain", "scheduled"] = Field("plain", description="scheduled: the actuators' closed loop runs the "
                                                            "opening schedule, so each lift is stepped down to one of its rows that fits")
    charge_control: ChargeControlConfig | None = Field(None, description="load from timing: trim each cylinder's intake closing "
                                                        "to its trapped-air demand from the engine's feedback (None: off)")

    @property
    def cylinders(self) -> int:
        return len(self.firing_order)


__all__ = ["SchedulerConfig"]
