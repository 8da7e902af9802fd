"""The runtime every role stands on: bus, keys, messages, crank timeline, node runtime, recording.

It imports no role package and nothing of the application (tests/unit/test_layout.py).
"""

from ._exports import lazy

_PUBLIC = {
    "Bus": "camless.runtime.bus",
    "InMemoryBus": "camless.runtime.bus",
    "ZenohBus": "camless.runtime.bus",
    "Rejected": "camless.runtime.bus",
    "Reply": "camless.runtime.bus",
    "zenoh_config": "camless.runtime.bus",
    "RunKeys": "camless.runtime.keys",
    "ValveKind": "camless.runtime.keys",
    "valve_path": "camless.runtime.keys",
    "BadMessage": "camless.runtime.messages",
    "decode": "camless.runtime.messages",
    "encode": "camless.runtime.messages",
    "ValveId": "camless.runtime.messages",
    "EngineStep": "camless.runtime.messages",
    "RunInfo": "camless.runtime.messages",
    "CrankTimeline": "camless.runtime.crank",
    "Node": "camless.runtime.node",
    "NodeConfig": "camless.runtime.node",
    "RoleError": "camless.runtime.node",
    "MainThread": "camless.runtime.node",
    "Inline": "camless.runtime.node",
    "connect": "camless.runtime.node",
    "PartRecorder": "camless.runtime.recording",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)
