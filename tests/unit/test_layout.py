"""The layout rules of docs/architecture.md, checked."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("package", ["camless", "valve_actuator", "engine", "scheduler"])
def test_packages_resolve_inside_the_repo(package: str) -> None:
    # `scheduler` is also an unrelated PyPI package: ours must be the one imported.
    mod = __import__(package)
    assert Path(mod.__file__).resolve().is_relative_to(ROOT)


# The one exception (docs/architecture.md): the scenario schema composes the roles' configuration
# schemas, which are leaves that import nothing of ours but camless.keys.
SCHEMA_IMPORTS = {"scenario.py": {"engine.geometry", "scheduler.timing_map"}}


def _module_imports(path: Path) -> list[str]:
    out = []
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


@pytest.mark.parametrize("module", sorted({m for ms in SCHEMA_IMPORTS.values() for m in ms}))
def test_role_schemas_that_camless_reads_are_leaves(module: str) -> None:
    path = ROOT / (module.replace(".", "/") + ".py")
    ours = {"camless", "valve_actuator", "engine", "scheduler"}
    deps = {m for m in _module_imports(path) if m.split(".")[0] in ours}
    assert deps <= {"camless.keys"}


def test_camless_imports_no_role_package_at_module_level() -> None:
    roles = {"valve_actuator", "engine", "scheduler"}
    offenders = []
    for path in (ROOT / "camless").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in tree.body:  # module level only; lazy imports inside functions are allowed
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            allowed = SCHEMA_IMPORTS.get(path.name, set())
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in roles and n not in allowed]
    assert not offenders


def test_only_recording_imports_rerun() -> None:
    importers = []
    for path in ROOT.glob("*/**/*.py"):
        if ".venv" in path.parts or "tests" in path.parts:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            if any(m.split(".")[0] == "rerun" for m in mods):
                importers.append(path.relative_to(ROOT).as_posix())
    assert set(importers) == {"camless/recording.py"}
