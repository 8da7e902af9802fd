"""The scheduler role: timing maps and strategies (their four validation layers), the events of each
engine cycle, and the core that commits them. (``scheduler`` is also an unrelated PyPI package:
never a dependency; tests/unit/test_layout.py pins this one inside the repository.)"""

from camless.runtime._exports import lazy

_PUBLIC = {
    "SchedulerConfig": "scheduler.config",
    "SchedulerCore": "scheduler.core",
    "StepPlan": "scheduler.core",
    "StrategyOutcome": "scheduler.core",
    "Strategy": "scheduler.strategy",
    "validate_strategy": "scheduler.strategy",
    "TimingMaps": "scheduler.timing_map",
    "default_maps": "scheduler.timing_map",
    "SchedulerNode": "scheduler.node",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)
