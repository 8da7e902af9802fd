"""The application on top of the roles: CLI, launcher, in-process runner, scenario, summary, reports,
secure profile, strategy client. It may import every role; nothing below imports it."""

from camless.runtime._exports import lazy

_PUBLIC = {
    "main": "camless.app.cli",
    "RunOptions": "camless.app.launch",
    "RunResult": "camless.app.launch",
    "run": "camless.app.launch",
    "stop_run": "camless.app.launch",
    "run_in_process": "camless.app.inprocess",
    "Scenario": "camless.app.scenario",
    "ScenarioError": "camless.app.scenario",
    "load_scenario": "camless.app.scenario",
    "build_summary": "camless.app.summary",
    "export_run": "camless.app.export",
    "ExportError": "camless.app.export",
    "StrategyClient": "camless.app.strategy",
    "StrategyError": "camless.app.strategy",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)
