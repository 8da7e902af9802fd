"""What the engine role is given to run: its typed configuration, taken from the run info.

The scenario (``camless.app.scenario``) composes these schemas; a role never sees the whole
scenario. The speed and load profiles are the engine's own schema: piecewise linear in time.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from camless.runtime.messages import CosimMode, ValveId

from .geometry import EngineGeometry

MAX_ENGINE_SPEED_RPM = 6000.0  # the shipped maps end there, and at 6000 rpm the actuator holds 4 mm at most


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def _check_knots(t_s: list[float], values: list[float]) -> None:
    if len(values) != len(t_s):
        raise ValueError(f"needs one value per knot time: {len(values)} values for {len(t_s)} times")
    if t_s[0] != 0.0:
        raise ValueError("the first knot time must be 0")
    for a, b in zip(t_s, t_s[1:]):
        if not b > a:
            raise ValueError(f"t_s must be strictly increasing ({a} then {b})")


class SpeedProfile(_Model):
    """Engine speed, piecewise linear in time, constant after the last knot."""

    t_s: list[float] = Field(min_length=1, max_length=256, description="knot times, s, strictly increasing, first at 0")
    engine_speed_rpm: list[float] = Field(min_length=1, max_length=256)

    @model_validator(mode="after")
    def _check(self) -> "SpeedProfile":
        _check_knots(self.t_s, self.engine_speed_rpm)
        bad = [v for v in self.engine_speed_rpm if not 100.0 <= v <= MAX_ENGINE_SPEED_RPM]
        if bad:
            raise ValueError(f"engine speeds must lie in [100, {MAX_ENGINE_SPEED_RPM:g}] rpm (got {bad})")
        return self


class LoadProfile(_Model):
    """Engine load 0..1, piecewise linear in time."""

    t_s: list[float] = Field([0.0], min_length=1, max_length=256, description="knot times, s, strictly increasing, first at 0")
    load: list[float] = Field([0.5], min_length=1, max_length=256)

    @model_validator(mode="after")
    def _check(self) -> "LoadProfile":
        _check_knots(self.t_s, self.load)
        bad = [v for v in self.load if not 0.0 <= v <= 1.0]
        if bad:
            raise ValueError(f"loads must lie in [0, 1] (got {bad})")
        return self


class ChargeDemandConfig(_Model):
    """Load as a trapped-air demand, met by the valve timing with an open intake (docs/model.md section 21).

    The demand of a cycle is ``trapped_air_mg`` if given, else the load x the default engine's
    full-load trapped air at the cycle's speed (``engine.charge_demand``). With ``feedback`` the
    engine tells the scheduler each settled cycle's trapped air on its next step, and the scheduler
    trims that cylinder's intake closing (``scheduler.charge_control``).
    """

    enabled: bool = Field(False, description="needs load_control = 'valves'")
    trapped_air_mg: float | None = Field(None, gt=0.0, le=2000.0, description="a fixed demand per cycle and cylinder, mg; "
                                         "None: load x the full-load reference at the cycle's speed")
    feedback: bool = Field(True, description="close the loop on the intake closing (else the maps alone)")
    gain: float = Field(0.6, gt=0.0, le=1.0, description="share of each cycle's error corrected at once (1: all of it; less passes on less of the cycle-to-cycle scatter)")
    max_trim_deg: float = Field(30.0, gt=0.0, le=60.0, description="largest trim of the intake closing, crank deg either way")
    deadband: float = Field(0.0, ge=0.0, le=0.1, description="a cycle that trapped within this share of its aim leaves the "
                            "trim it was commanded with (0: every error moves it)")


class GasRunConfig(_Model):
    """Whether and how the engine integrates each cylinder's gas exchange (engine.gas_run; docs/model.md section 19)."""

    enabled: bool = Field(True, description="lockstep runs only: real-time steps carry no lift samples")
    load_control: Literal["throttle", "valves"] = Field(
        "throttle", description="throttle: the intake manifold pressure follows the load (the conventional baseline); "
        "valves: ambient intake, the timing sets the charge")
    warmup_cycles: int = Field(3, ge=0, le=50, description="cycles of each cylinder left out of the summary's figures: "
                               "the first starts from an assumed exhaust-filled state")
    valve_force: bool = Field(False, description="couple back: each actuator's valve equation feels the gas force on its "
                              "head, forecast from the cylinder's previous window (docs/model.md section 20); off by default")

    seated_below_m: float = Field(
        20e-6, ge=0.0, le=0.5e-3, description="a valve's simulated lift below this counts as on its seat for the gas: the "
        "model's valve spring has no preload (A10), so a valve the clutch locks rests up to 15 um above the seat, a gap no "
        "preloaded valve has (docs/model.md section 19.9, A56); 0 takes every sample as it is")
    demand: ChargeDemandConfig = ChargeDemandConfig()

    @model_validator(mode="after")
    def _needs_gas(self) -> "GasRunConfig":
        if self.valve_force and not self.enabled:
            raise ValueError("valve_force needs the gas exchange: enabled = true")
        if self.demand.enabled and not self.enabled:
            raise ValueError("demand.enabled needs the gas exchange (enabled = true): the trapped air is what it computes")
        if self.demand.enabled and self.load_control != "valves":
            raise ValueError("demand.enabled needs load_control = 'valves': with a throttle the load sets the intake "
                             "pressure, not a trapped-air demand for the valve timing")
        return self


class EngineConfig(_Model):
    """The crank, the communication steps and who takes part."""

    speed: SpeedProfile
    load: LoadProfile
    firing_order: list[int] = Field(min_length=1, max_length=12)
    geometry: EngineGeometry
    mode: CosimMode
    step_s: float = Field(gt=0.0, le=0.05)
    duration_s: float = Field(gt=0.0)
    forecast_horizon_s: float = Field(gt=0.0)
    barrier_timeout_s: float = Field(gt=0.0)
    valves: list[ValveId] = Field(min_length=1, description="the valves whose actuators the engine steps")
    gas: GasRunConfig = GasRunConfig()


__all__ = ["ChargeDemandConfig", "EngineConfig", "GasRunConfig", "LoadProfile", "SpeedProfile", "MAX_ENGINE_SPEED_RPM"]
