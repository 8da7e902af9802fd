"""camless: the shared runtime (CLI, reports, recording; later messages, bus and launcher).

Imports go one way: role packages (valve_actuator, engine, scheduler) may import camless,
camless never imports a role package at module level (the CLI imports them lazily, per command).
"""

__version__ = "0.1.0"
