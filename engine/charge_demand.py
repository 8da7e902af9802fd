"""Load as a trapped-air demand: ``load x`` the default engine's full-load trapped air at the speed.

The reference (``data/full_load_air.toml``) is the trapped air per cycle and cylinder of the default
engine with the default timing at load 1 and an open intake, computed with the gas model
(``camless.app.load_timing calibrate --write`` writes it; docs/model.md section 21). Load 1 is then
what the conventional engine traps at full load, whatever controls the load, and a load of 0.5
asks for half of it. Linear between the speeds, clamped beyond them. Pure: no I/O but the file.
"""

from __future__ import annotations

import tomllib
from functools import cache
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

REFERENCE_FILE = Path(__file__).resolve().parent / "data" / "full_load_air.toml"


class ReferenceCurve(BaseModel):
    """Full-load trapped air per cycle against engine speed."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    rpm: list[float] = Field(min_length=1, max_length=64, description="engine speeds, rpm, strictly increasing")
    trapped_air_mg: list[float] = Field(min_length=1, max_length=64, description="trapped air per cycle and cylinder at each, mg")

    @model_validator(mode="after")
    def _check(self) -> "ReferenceCurve":
        if len(self.rpm) != len(self.trapped_air_mg):
            raise ValueError(f"needs one trapped_air_mg per rpm ({len(self.trapped_air_mg)} for {len(self.rpm)})")
        if any(not b > a for a, b in zip(self.rpm, self.rpm[1:])):
            raise ValueError("rpm must be strictly increasing")
        if any(not m > 0.0 for m in self.trapped_air_mg):
            raise ValueError("every trapped_air_mg must be > 0")
        return self

    def at(self, engine_speed_rpm: float) -> float:
        """The reference at this speed, mg (linear, clamped at the ends)."""
        return float(np.interp(engine_speed_rpm, self.rpm, self.trapped_air_mg))

    @classmethod
    def load(cls, intake_valves: int = 1, exhaust_valves: int = 1) -> "ReferenceCurve":
        return _load(intake_valves, exhaust_valves)


@cache
def _load(intake_valves: int, exhaust_valves: int) -> ReferenceCurve:
    doc = tomllib.loads(REFERENCE_FILE.read_text())
    key = f"valves_{intake_valves}_{exhaust_valves}"
    if key not in doc:
        raise ValueError(f"{REFERENCE_FILE.name} has no reference for {intake_valves} intake and {exhaust_valves} exhaust "
                         f"valves per cylinder (it has {', '.join(sorted(doc))})")
    return ReferenceCurve.model_validate(doc[key])


def demand_air_mg(engine_speed_rpm: float, load: float, reference: ReferenceCurve, fixed_mg: float | None = None) -> float:
    """The trapped air a cycle at this speed and load should hold, mg: ``fixed_mg``, or load x the reference."""
    if fixed_mg is not None:
        return fixed_mg
    return load * reference.at(engine_speed_rpm)


__all__ = ["REFERENCE_FILE", "ReferenceCurve", "demand_air_mg"]
