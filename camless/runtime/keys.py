"""Key expressions of a run, built in one place: ``camless/<run_id>/...``.

Zenoh keys and rerun entity paths share their shape (``cyl/<n>/<kind>/<index>``); both, and a
valve's short name (``c1-intake-0``), are built here and nowhere else. Documented in docs/architecture.md ("Keys").
"""

from __future__ import annotations

import re
from typing import Literal

ValveKind = Literal["intake", "exhaust"]
ROOT = "camless"
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
_VALVE_NAME = re.compile(r"^c(?P<cylinder>[0-9]+)-(?P<kind>intake|exhaust)-(?P<index>[0-9]+)$")


def _chunk(value: str | int, what: str) -> str:
    text = str(value)
    if not _CHUNK.match(text):
        raise ValueError(f"{what} {text!r} is not a valid key chunk (letters, digits, _ . - only)")
    return text


def valve_path(cylinder: int, kind: ValveKind, index: int) -> str:
    """``cyl/<cylinder>/<kind>/<index>``: the valve's place, shared by keys and entity paths."""
    if cylinder < 1 or index < 0:
        raise ValueError(f"cylinder numbers start at 1 and valve indices at 0 (got {cylinder}, {index})")
    if kind not in ("intake", "exhaust"):
        raise ValueError(f"valve kind must be 'intake' or 'exhaust' (got {kind!r})")
    return f"{cylinder_path(cylinder)}/{kind}/{index}"


def cylinder_path(cylinder: int) -> str:
    """``cyl/<cylinder>``: a cylinder's place (its valves and its own signals live below it)."""
    if cylinder < 1:
        raise ValueError(f"cylinder numbers start at 1 (got {cylinder})")
    return f"cyl/{cylinder}"


def valve_name(cylinder: int, kind: ValveKind, index: int) -> str:
    """A key-chunk-safe name of a valve: ``c1-intake-0`` (process names, part files, tables)."""
    valve_path(cylinder, kind, index)  # the same checks
    return f"c{cylinder}-{kind}-{index}"


def parse_valve_name(text: str) -> tuple[int, ValveKind, int]:
    """``c1-intake-0`` -> (1, "intake", 0); a ValueError says what was expected."""
    m = _VALVE_NAME.match(text)
    if not m:
        raise ValueError(f"{text!r} is not a valve name: expected c<cylinder>-<intake|exhaust>-<index>, e.g. c1-intake-0")
    return int(m["cylinder"]), m["kind"], int(m["index"])  # type: ignore[return-value]


class RunKeys:
    """Every key expression of one run."""

    def __init__(self, run_id: str) -> None:
        self.run_id = _chunk(run_id, "run id")
        self.base = f"{ROOT}/{self.run_id}"

    def engine_state(self) -> str:
        return f"{self.base}/engine/state"

    def engine_end(self) -> str:
        """The engine's word that the crank has stopped (only the engine puts here; ``control`` is the operator's)."""
        return f"{self.base}/engine/end"

    def valve_command(self, cylinder: int, kind: ValveKind, index: int) -> str:
        return f"{self.base}/command/{valve_path(cylinder, kind, index)}"

    def valve_telemetry(self, cylinder: int, kind: ValveKind, index: int) -> str:
        return f"{self.base}/telemetry/{valve_path(cylinder, kind, index)}"

    def actuator_step(self, cylinder: int, kind: ValveKind, index: int) -> str:
        return f"{self.base}/step/{valve_path(cylinder, kind, index)}"

    def valve_lag(self, cylinder: int, kind: ValveKind, index: int) -> str:
        return f"{self.base}/lag/{valve_path(cylinder, kind, index)}"

    def all_lag(self) -> str:
        return f"{self.base}/lag/**"

    def all_actuator_steps(self) -> str:
        return f"{self.base}/step/**"

    def scheduler_step(self) -> str:
        return f"{self.base}/scheduler/step"

    def control(self) -> str:
        return f"{self.base}/control"

    def run_info(self) -> str:
        return f"{self.base}/run/info"

    def strategy_request(self) -> str:
        return f"{self.base}/strategy/request"

    def strategy_active(self) -> str:
        return f"{self.base}/strategy/active"

    def alive(self, role: str, name: str, incarnation: int) -> str:
        return f"{self.base}/alive/{_chunk(role, 'role')}/{_chunk(name, 'name')}/{int(incarnation)}"

    def all_alive(self) -> str:
        return f"{self.base}/alive/**"


def matches(pattern: str, key: str) -> bool:
    """Whether a concrete key lies in a key expression with ``*`` (one chunk) and ``**`` (any).

    The in-memory bus uses this; Zenoh does its own matching (``$*`` sub-chunk wildcards are not
    supported here and are not used by camless).
    """
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j]) and rec(i + 1, j + 1)

    return rec(0, 0)


# The error a role's handler answers a call with when it came as the process was stopping: the call was not taken
# (camless.runtime.node.MainThread); the summary tells such a command from a lost one (camless.app.summary)
STOPPING = "the process is stopping"
