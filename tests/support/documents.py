"""Walking and editing JSON documents, for the fuzz tests (tests/unit/camless/test_decoders_fuzz.py and
tests/unit/valve_actuator/test_node_bad_input.py)."""

from __future__ import annotations

import copy
from typing import Any


def paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every place in a document (dict keys and list items, at every depth), the root excluded."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out += paths(v, prefix + (k,))
    return out


def at(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def replaced(doc: Any, path: tuple, value: Any) -> Any:
    """A deep copy of ``doc`` with the value at ``path`` replaced."""
    doc = copy.deepcopy(doc)
    at(doc, path[:-1])[path[-1]] = value
    return doc
