"""The sweep file (``camless sweep SWEEP.toml``): which points to run, validated before any runs.

A sweep is a base scenario and the points to run it at: the cartesian product of ``[grid]``'s axes,
then the points listed under ``[[points]]``, each with what ``[set]`` gives every point::

    name = "speed-load-strategy"
    scenario = "default"                  # a shipped scenario's name, or a file (relative to this one)
    [set]                                 # every point
    duration_s = 1.0
    [grid]                                # every combination; the last axis varies fastest
    strategy = ["scenario", "eivc", "livc"]     # "scenario": the base scenario's own timing
    engine_speed_rpm = [1000, 2000, 3000]       # a constant speed
    load = [0.4, 1.0]                           # a constant load
    [[points]]                            # and these (any of the same keys)
    strategy = "cylinder-deactivation"
    engine_speed_rpm = 1500
    "actuator.voltage_V" = 1200           # any scenario field, by its dotted path

Keys: ``strategy`` (a preset of ``scenarios/strategies/`` by name, a TOML/JSON strategy file, or
``"scenario"``; the point's run starts with it, in place of the scenario's ``[timing]``),
``engine_speed_rpm`` (the speed profile becomes that one speed), ``load`` (likewise) and any field of
the scenario by its dotted path (``duration_s``, ``actuator.voltage_V``, ``cosim.step_s``,
``gas.load_control``, ``engine.speed`` as a whole table...).

Every point is a lockstep run (virtual time: its results depend on its inputs only), so a
point's identity is its scenario: ``Point.key``, a digest of the scenario as JSON, is what a
resumed sweep recognises a finished point by. The file is refused as a whole, each bad field
named with the point it belongs to, when it is unreadable, has an unknown key, a point whose
scenario fails the schema, or a strategy file that cannot be read or fails the strategy schema;
whether a strategy passes the other three checks (engine sense, actuator feasibility, clash) at
a point's speeds is a result of that point: it fails with the reasons, and the sweep goes on.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from camless.runtime.documents import DocumentError, read_document
from camless.runtime.messages import describe
from scheduler.strategy import Strategy

from ..scenario import Scenario, ScenarioError, load_scenario

MAX_SWEEP_BYTES = 256 * 1024  # a sweep file lists axes and points, not data: a few kB
MAX_POINTS = 10_000  # at about 10 s a point (the default engine, 1 s at 3000 rpm) this is a day on 2 cores
MAX_ERRORS = 20  # a sweep with a mistake in every point says the first few
SCENARIOS_DIR = Path(__file__).resolve().parents[1] / "scenarios"  # the shipped ones (the repository's scenarios/ links here)
STRATEGIES_DIR = SCENARIOS_DIR / "strategies"
SPECIAL_KEYS = ("strategy", "engine_speed_rpm", "load")
NO_STRATEGY = "scenario"  # the strategy axis' value for the base scenario's own timing


class SweepError(ValueError):
    """A sweep file that cannot be run; the message names each bad field (nothing was run)."""


Value = bool | int | float | str | list[Any] | dict[str, Any]


class SweepFile(BaseModel):
    """The document as written (``extra="forbid"``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,48}$")
    description: str = Field("", max_length=1000)
    scenario: str = Field("default", min_length=1, max_length=1000, description="a shipped scenario's name or a scenario file")
    set: dict[str, Value] = Field(default_factory=dict, description="scenario fields every point gets")
    grid: dict[str, list[Value]] = Field(default_factory=dict, description="axes: every combination is a point")
    points: list[dict[str, Value]] = Field(default_factory=list, description="points listed one by one")


@dataclass(frozen=True)
class Point:
    index: int
    params: dict[str, Any]  # what the sweep file says of this point: the swept keys and their values
    scenario: Scenario
    key: str  # a digest of the point's scenario: a resumed sweep recognises a finished point by it

    def label(self) -> str:
        return ", ".join(f"{k}={_short(v)}" for k, v in self.params.items()) or "the base scenario"


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: Path
    base: Scenario
    axes: list[str]  # the keys that vary (grid axes and the keys of listed points), in order
    points: list[Point] = field(default_factory=list)


def _short(v: Any) -> str:
    text = v if isinstance(v, str) else json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


def point_key(scenario: Scenario) -> str:
    doc = json.dumps(scenario.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def _field_path_error(path: str) -> str | None:
    """Why ``path`` is no scenario field one can set (None: it is one)."""
    model: type[BaseModel] | None = Scenario
    parts = path.split(".")
    for i, part in enumerate(parts):
        if model is None:
            return f"{'.'.join(parts[:i])} is not a table of the scenario"
        fields = model.model_fields
        if part not in fields:
            known = ", ".join(sorted(fields))
            return f"{'.'.join(parts[: i + 1])} is not a scenario field (known here: {known})"
        ann = fields[part].annotation
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    return None


def _check_key(key: str, where: str) -> str | None:
    if key in SPECIAL_KEYS:
        return None
    if key == "timing":
        return f"{where}: timing: sweep strategies with the 'strategy' key (a strategy file); [timing] belongs in the scenario file"
    why = _field_path_error(key)
    return f"{where}: {key}: {why}" if why else None


def _resolve_scenario(text: str, base_dir: Path) -> Path:
    path = Path(text)
    if not path.is_absolute():
        near = base_dir / path
        if near.exists() or path.suffix:
            return near
    if not path.exists() and path.suffix == "" and len(path.parts) == 1 and (SCENARIOS_DIR / f"{text}.toml").exists():
        return SCENARIOS_DIR / f"{text}.toml"
    return path


class _Strategies:
    """Strategy files, each read and schema-checked once; ``"scenario"`` is the base scenario's timing."""

    def __init__(self, base_dir: Path) -> None:
        self.base_dir = base_dir
        self.docs: dict[str, dict[str, Any] | None] = {NO_STRATEGY: None}

    def get(self, text: str) -> dict[str, Any] | None:
        if text in self.docs:
            return self.docs[text]
        from ..strategy import StrategyFileError, load_strategy_file

        path = Path(text)
        if not path.is_absolute() and (self.base_dir / path).exists():
            path = self.base_dir / path
        elif not path.exists() and path.suffix == "" and len(path.parts) == 1 and (STRATEGIES_DIR / f"{text}.toml").exists():
            path = STRATEGIES_DIR / f"{text}.toml"
        try:
            doc = load_strategy_file(path)
        except StrategyFileError as err:
            presets = ", ".join(sorted(p.stem for p in STRATEGIES_DIR.glob("*.toml")))
            raise ValueError(f"{err} (a strategy is a file, a preset: {presets}, or {NO_STRATEGY!r})") from None
        try:
            Strategy.model_validate(doc)
        except ValidationError as err:
            raise ValueError(f"strategy {path} fails the strategy schema:\n    " + describe(err).replace("\n", "\n    ")) from None
        self.docs[text] = doc
        return doc


def _set_path(data: dict, path: str, value: Any) -> None:
    parts = path.split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.get(part)
        if not isinstance(nxt, dict):
            nxt = {}
            node[part] = nxt
        node = nxt
    node[parts[-1]] = value


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{key} must be a number (got {_short(value)})")
    return float(value)


def _point_scenario(base: dict, params: dict[str, Any], strategies: _Strategies) -> Scenario:
    data = json.loads(json.dumps(base))  # a deep copy of plain JSON
    for key, value in params.items():
        if key == "engine_speed_rpm":
            data["engine"]["speed"] = {"t_s": [0.0], "engine_speed_rpm": [_number(value, key)]}
        elif key == "load":
            data["engine"]["load"] = {"t_s": [0.0], "load": [_number(value, key)]}
        elif key == "strategy":
            if not isinstance(value, str):
                raise ValueError(f"strategy must be a preset's name, a file or {NO_STRATEGY!r} (got {_short(value)})")
            doc = strategies.get(value)
            if doc is not None:  # the run starts with it in place of the scenario's [timing] (it patches the shipped calibration)
                data.pop("timing", None)
                data["strategy"] = doc  # ("scenario": the base's own timing, or the preset it names, as it is)
        else:
            _set_path(data, key, value)
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as err:
        raise ValueError(describe(err)) from None
    if sc.cosim.mode != "lockstep":
        raise ValueError("cosim.mode: a sweep's points are lockstep runs (virtual time: results that depend on the inputs only)")
    return sc


def parse_sweep(data: dict, source: Path) -> Sweep:
    """The sweep and its points; :class:`SweepError` naming every bad field (the first ``MAX_ERRORS``)."""
    try:
        doc = SweepFile.model_validate(data)
    except ValidationError as err:
        raise SweepError(f"{source} is not a valid sweep:\n{describe(err)}") from None
    base_dir = source.parent
    errors: list[str] = []
    for where, keys in (("set", doc.set), ("grid", doc.grid), *((f"points[{i}]", p) for i, p in enumerate(doc.points))):
        errors += [e for k in keys if (e := _check_key(k, where))]
    errors += [f"grid: {k}: an axis needs at least one value" for k, vs in doc.grid.items() if not vs]
    try:
        base = load_scenario(_resolve_scenario(doc.scenario, base_dir))
    except ScenarioError as err:
        errors.append(f"scenario: {err}")
    if errors:
        raise SweepError(f"{source} is not a valid sweep:\n" + "\n".join(errors[:MAX_ERRORS]))
    n_grid = math.prod(len(v) for v in doc.grid.values()) if doc.grid else 0
    total = n_grid + len(doc.points)
    if total == 0:
        total, combos = 1, [{}]  # no axes: the base scenario (with [set]) once
    else:
        combos = []
    if total > MAX_POINTS:
        raise SweepError(f"{source} is not a valid sweep: it makes {total} points, more than the {MAX_POINTS} a sweep may have")
    if doc.grid:
        combos += [dict(zip(doc.grid, values)) for values in itertools.product(*doc.grid.values())]
    combos += [dict(p) for p in doc.points]
    axes = list(dict.fromkeys([*doc.grid, *(k for p in doc.points for k in p)]))
    base_data = base.model_dump(mode="json")
    strategies = _Strategies(base_dir)
    try:
        _point_scenario(base_data, doc.set, strategies)
    except ValueError as err:
        raise SweepError(f"{source} is not a valid sweep:\n" + "\n".join(f"set: {line}" for line in str(err).splitlines())) from None
    points: list[Point] = []
    for i, params in enumerate(combos):
        try:
            sc = _point_scenario(base_data, {**doc.set, **params}, strategies)
        except ValueError as err:
            label = ", ".join(f"{k}={_short(v)}" for k, v in params.items())
            errors += [f"point {i} ({label}): {line}" for line in str(err).splitlines()]
            if len(errors) >= MAX_ERRORS:
                break
            continue
        points.append(Point(index=i, params=params, scenario=sc, key=point_key(sc)))
    if errors:
        more = f"\n... (the first {MAX_ERRORS} reasons)" if len(errors) >= MAX_ERRORS else ""
        raise SweepError(f"{source} is not a valid sweep:\n" + "\n".join(errors[:MAX_ERRORS]) + more)
    return Sweep(name=doc.name, description=doc.description, source=source, base=base, axes=axes, points=points)


def load_sweep(path: str | Path) -> Sweep:
    """A sweep from a TOML (or JSON) file within the size and depth limits; :class:`SweepError` else."""
    path = Path(path)
    try:
        data = read_document(path, what=f"sweep {path}", max_bytes=MAX_SWEEP_BYTES, fmt="json" if path.suffix == ".json" else "toml")
    except DocumentError as err:
        raise SweepError(str(err)) from None
    return parse_sweep(data, path.resolve())


__all__ = ["MAX_POINTS", "NO_STRATEGY", "Point", "Sweep", "SweepError", "SweepFile", "load_sweep", "parse_sweep", "point_key"]
