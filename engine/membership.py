"""Who takes part in a run: the engine's bookkeeping of actuator incarnations and faults (no network).

Every actuator process runs as an *incarnation* (a number in its liveliness token and its
replies). The first incarnation seen of a valve is accepted. A token that goes away (a kill:
milliseconds; a freeze: the lease) marks the valve down and its incarnation dead: a dead one that
comes back is refused, never silently let in again. A new incarnation of a valve that is down
(the launcher's restart) waits in ``rejoining`` and is admitted at the next step boundary, so a
step never sees a valve change hands halfway. A valve that does not answer a step is down too.
Once the run is over, processes leaving are no faults. Thread-safe: liveliness news arrives on
the bus's threads while the engine steps.
"""

from __future__ import annotations

import threading
import time


class Membership:
    def __init__(self, valve_names: list[str], *, scheduler: str = "scheduler") -> None:
        self.valve_names = list(valve_names)
        self.expected = {f"scheduler/{scheduler}"} | {f"actuator/{n}" for n in self.valve_names}
        self.alive: set[str] = set()  # "<role>/<name>" with a token now
        self.accepted: dict[str, int] = {}  # valve -> the incarnation the run accepts
        self.down: set[str] = set()
        self.dead: set[tuple[str, int]] = set()  # (valve, incarnation) declared dead: may not come back
        self.rejoining: dict[str, int] = {}  # valve -> a restarted incarnation, admitted at the next step
        self.faults: list[dict] = []
        self.stale_rejoins = 0
        self.scheduler_gone = False
        self.finished = False
        self.t_now = 0.0  # engine time of the step in progress: when a fault was detected
        self._lock = threading.Lock()

    def on_token(self, role: str, name: str, incarnation: int, present: bool) -> None:
        with self._lock:
            (self.alive.add if present else self.alive.discard)(f"{role}/{name}")
            if role == "scheduler" and not present:
                self.scheduler_gone = True
            if role != "actuator" or name not in self.valve_names:
                return
            if present:
                if (name, incarnation) in self.dead:
                    self.stale_rejoins += 1
                elif name not in self.accepted:
                    self.accepted[name] = incarnation
                elif self.accepted[name] != incarnation and name in self.down:
                    self.rejoining[name] = incarnation
            elif self.accepted.get(name) == incarnation and name not in self.down and not self.finished:
                self._declare_down(name, incarnation, self.t_now)

    def _declare_down(self, name: str, incarnation: int, t_s: float, how: str | None = None) -> None:
        self.down.add(name)
        self.dead.add((name, incarnation))
        fault = {"valve": name, "incarnation": incarnation, "detected_unix_s": time.time(), "detected_t_s": t_s}
        if how is not None:
            fault["how"] = how
        self.faults.append(fault)

    def begin_step(self, t_s: float) -> tuple[list[str], dict[str, int]]:
        """Admit restarted actuators at this step boundary; (the valves down, the accepted incarnations)."""
        with self._lock:
            self.t_now = t_s
            for name, inc in list(self.rejoining.items()):
                self.accepted[name] = inc
                self.down.discard(name)
                for f in reversed(self.faults):
                    if f["valve"] == name and "resumed_t_s" not in f:
                        f.update(resumed_t_s=t_s, resumed_unix_s=time.time(), new_incarnation=inc)
                        break
                del self.rejoining[name]
            return sorted(self.down), dict(self.accepted)

    def snapshot(self) -> tuple[list[str], dict[str, int]]:
        with self._lock:
            return sorted(self.down), dict(self.accepted)

    def missing_roles(self) -> set[str]:
        with self._lock:
            return self.expected - self.alive

    def waiting_for(self) -> set[str]:
        """The valves whose answer a step still needs (every valve not down)."""
        with self._lock:
            return set(self.valve_names) - self.down

    def accepted_incarnation(self, name: str) -> int | None:
        with self._lock:
            return self.accepted.get(name)

    def unanswered(self, answered: set[str], t_s: float, errors: list[str]) -> bool:
        """Declare down every live valve that did not answer a step; whether every valve is now down."""
        with self._lock:
            for name in sorted(set(self.valve_names) - self.down - answered):
                self._declare_down(name, self.accepted.get(name, -1), t_s,
                                   "no answer to a step" + (f" ({'; '.join(errors)})" if errors else ""))
            return len(self.down) == len(self.valve_names)

    def finish(self) -> None:
        with self._lock:
            self.finished = True


__all__ = ["Membership"]
