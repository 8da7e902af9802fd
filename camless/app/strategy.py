"""Send, show and revert timing strategies of a running run, from Python (``camless strategy`` uses this).

::

    from camless.app.strategy import StrategyClient

    with StrategyClient(run_dir="out/default") as run:      # or connect="tcp/...", run_id="..."
        reply = run.send("scenarios/strategies/eivc.toml")   # a path, or the document as a dict
        if reply.accepted:
            print(reply.version, reply.effective_cycles)     # {cylinder: first engine cycle under it}
        else:
            print("\\n".join(reply.reasons))                  # every reason, with its validation layer
        run.show().name
        run.revert()                                         # back to the strategy the run started with

The scheduler validates (schema, engine sense, actuator feasibility, valve-to-piston clash) and
answers an explicit accept or reject; a rejected strategy changes nothing.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from collections.abc import Sequence
from typing import Any

from camless.runtime.bus import ZenohBus, zenoh_config
from camless.runtime.keys import RunKeys
from camless.runtime.messages import ActiveStrategy, BadMessage, StrategyReply, StrategyRequest, decode, encode


class StrategyError(RuntimeError):
    """No answer, or an answer that is not a reply (the run is gone, or the request was malformed)."""


def load_strategy_file(path: str | Path) -> dict[str, Any]:
    """A strategy document from a TOML or JSON file (by suffix; TOML otherwise)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise StrategyError(f"cannot read {path}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise StrategyError(f"{path} is not a text (UTF-8) file") from None
    try:
        doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise StrategyError(f"{path} is not valid {'JSON' if path.suffix == '.json' else 'TOML'}: {err}") from None
    if not isinstance(doc, dict):
        raise StrategyError(f"{path}: a strategy is a table (object), not {type(doc).__name__}")
    return doc


def resolve_run(run_dir: str | Path | None, connect: str | Sequence[str] | None, run_id: str | None) -> tuple[list[str], str]:
    """(endpoints, run id) from a run folder's run.json, or as given (one endpoint or several)."""
    endpoints = [connect] if isinstance(connect, str) else list(connect or [])
    if run_dir is not None:
        try:
            info = json.loads((Path(run_dir) / "run.json").read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise StrategyError(f"{run_dir}: no readable run.json ({err})") from None
        return endpoints or [info["endpoint"]], run_id or info["run_id"]
    if not endpoints or not run_id:
        raise StrategyError("say which run: a run folder (--run-dir DIR / run_dir=) or its endpoint and id (--connect ENDPOINT --run RUN_ID / connect=, run_id=)")
    return endpoints, run_id


class StrategyClient:
    def __init__(
        self,
        *,
        run_dir: str | Path | None = None,
        connect: str | Sequence[str] | None = None,
        run_id: str | None = None,
        timeout_s: float = 15.0,
        sender: str | None = None,
        zenoh_config_file: str | Path | None = None,
    ) -> None:
        """``zenoh_config_file``: a client configuration (the secure profile's, with the operator's certificate)."""
        endpoints, rid = resolve_run(run_dir, connect, run_id)
        self.keys = RunKeys(rid)
        self.timeout_s = timeout_s
        self.sender = sender or f"{os.environ.get('USER', 'user')}@{os.uname().nodename}"[:64]
        try:
            if zenoh_config_file is not None:
                import zenoh

                conf = zenoh.Config.from_file(str(zenoh_config_file))
                conf.insert_json5("connect/endpoints", json.dumps(endpoints))
            else:
                conf = zenoh_config(mode="client", connect=endpoints)
            self.bus = ZenohBus(conf)
        except Exception as err:  # noqa: BLE001 - zenoh's error type: no router there
            why = str(err).split("  at ")[0].strip()  # drop zenoh's source location
            raise StrategyError(f"cannot reach the run at {', '.join(endpoints)} (is it still running?): {why}") from None

    def _ask(self, key: str, payload: bytes, model):
        replies = self.bus.query(key, payload, timeout_s=self.timeout_s)
        for r in replies:
            if r.ok:
                try:
                    return decode(model, r.payload)
                except BadMessage as err:
                    raise StrategyError(f"the scheduler's answer is not a {model.__name__}: {err}") from None
        if replies:
            raise StrategyError("the scheduler refused the request: " + "; ".join(r.payload.decode(errors="replace") for r in replies))
        raise StrategyError(f"no scheduler answered on {key} within {self.timeout_s:g} s (is the run still going?)")

    def send(self, strategy: dict[str, Any] | str | Path) -> StrategyReply:
        doc = strategy if isinstance(strategy, dict) else load_strategy_file(strategy)
        req = StrategyRequest(action="send", strategy=doc, sender=self.sender)
        return self._ask(self.keys.strategy_request(), encode(req), StrategyReply)

    def revert(self) -> StrategyReply:
        req = StrategyRequest(action="revert", sender=self.sender)
        return self._ask(self.keys.strategy_request(), encode(req), StrategyReply)

    def show(self) -> ActiveStrategy:
        return self._ask(self.keys.strategy_active(), b"", ActiveStrategy)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> "StrategyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["StrategyClient", "StrategyError", "load_strategy_file", "resolve_run"]
