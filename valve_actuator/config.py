"""What an actuator role is given to run: its typed configuration, taken from the run info."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from camless.runtime.messages import CosimMode
from engine.geometry import EngineGeometry


class ActuatorConfig(BaseModel):
    """The drive, the recording grid, and what the clearance guard needs: each cylinder's phase
    (crank angle of its firing TDC, deg) and the engine geometry (piston kinematics, pockets)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    voltage_V: float = Field(ge=700.0, le=1500.0, description="square-wave amplitude, V")
    timing: Literal["trials", "learned"] = Field("trials", description="how the core finds its command instants (valve_actuator.core)")
    control: Literal["open_loop", "closed_loop"] = Field("open_loop", description="the valve controller (valve_actuator.core)")
    opening: Literal["plain", "scheduled"] = Field("plain", description="closed loop: 'scheduled' runs the opening schedule "
                                                   "(valve_actuator.paper.closed_loop.OPENING_SCHEDULE) on the commands it has rows for")
    sample_s: float = Field(gt=0.0, le=1e-3, description="recording grid of the valve traces, s")
    mode: CosimMode
    cylinder_phase_deg: dict[int, float] = Field(min_length=1, description="cylinder -> crank angle of its firing TDC, deg")
    geometry: EngineGeometry


__all__ = ["ActuatorConfig"]
