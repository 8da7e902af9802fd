"""The layers of docs/architecture.md, checked: runtime <- roles <- application.

Every import counts: module level, inside functions (lazy), ``importlib.import_module("...")`` and
``__import__("...")`` with a literal name, and the lazy package surfaces (``_PUBLIC`` maps in the
``__init__`` files). The allowed exceptions are listed here and nowhere else.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROLES = ("engine", "scheduler", "valve_actuator")
RUNTIME, APP = "camless.runtime", "camless.app"

# A role imports the runtime and itself; another role's module only when it is listed here, and
# then only a pure leaf (checked below): one definition of each of these facts for every role.
ROLE_EXCEPTIONS: dict[str, set[str]] = {
    "scheduler": {
        "engine.firing",  # cylinder phases and cycle arithmetic: the scheduler's events and the engine's crank agree
        "engine.geometry",  # piston kinematics: the strategy clash check
        "valve_actuator.capability",  # the actuator's stroke rates and lift envelope: the feasibility check
    },
    "valve_actuator": {
        "engine.geometry",  # piston kinematics: the actuator's own clearance guard
    },
    "engine": set(),
}
LEAVES = sorted({m for ms in ROLE_EXCEPTIONS.values() for m in ms})


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _sources() -> list[Path]:
    out = []
    for top in ("camless", *ROLES):
        out += list((ROOT / top).rglob("*.py"))
    return sorted(out)


def imports_of(path: Path) -> set[str]:
    """Every module of ours that ``path`` imports, however it does."""
    tree = ast.parse(path.read_text())
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found |= {f"{mod}.{a.name}" for a in node.names}  # `from pkg import module`
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "__import__"):
                found.add(node.args[0].value)
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_PUBLIC" for t in node.targets):
            found |= {v.value for v in ast.walk(node.value) if isinstance(v, ast.Constant) and isinstance(v.value, str) and "." in v.value}
    ours = ("camless", *ROLES)
    real = set()
    for m in found:
        if m.split(".")[0] not in ours:
            continue
        # keep the longest prefix that is a module or package of ours (drops imported names)
        parts = m.split(".")
        while parts and not ((ROOT / "/".join(parts)).with_suffix(".py").exists() or (ROOT / "/".join(parts) / "__init__.py").exists()):
            parts.pop()
        if parts:
            real.add(".".join(parts))
    return real - {_module_name(path)}


def layer(module: str) -> str:
    if module == RUNTIME or module.startswith(RUNTIME + "."):
        return "runtime"
    if module.split(".")[0] in ROLES:
        return module.split(".")[0]
    return "app"  # camless, camless.app.*, camless.__main__


def allowed(importer: str, imported: str) -> bool:
    src, dst = layer(importer), layer(imported)
    if src == "app":
        return True
    if imported == "camless":  # the namespace's own surface (lazy): only the application may use it
        return False
    if src == "runtime":
        return dst == "runtime"
    if dst in ("runtime", src):
        return True
    return imported in ROLE_EXCEPTIONS[src]


MATRIX = {_module_name(p): imports_of(p) for p in _sources()}


def test_the_sources_were_found() -> None:
    assert {"camless.runtime.bus", "camless.app.cli", "engine.node", "scheduler.node", "valve_actuator.node"} <= set(MATRIX)
    assert "camless.runtime.messages" in MATRIX["engine.node"]  # the parser sees imports at all
    assert "engine.node" in MATRIX["camless.app.inprocess"]  # and lazy ones inside functions


@pytest.mark.parametrize("importer", sorted(MATRIX))
def test_imports_go_one_way(importer: str) -> None:
    bad = sorted(m for m in MATRIX[importer] if not allowed(importer, m))
    assert not bad, f"{importer} may not import {bad} (docs/architecture.md, 'Layout')"


@pytest.mark.parametrize("leaf", LEAVES)
def test_modules_other_roles_import_are_leaves(leaf: str) -> None:
    """A listed exception imports nothing of ours but the runtime: no cycle between roles."""
    assert leaf in MATRIX, f"{leaf} is listed as an exception but does not exist"
    deps = {m for m in MATRIX[leaf] if layer(m) != "runtime"}
    assert not deps, f"{leaf} imports {deps}"


def test_importing_the_roles_loads_no_application() -> None:
    """At run time too: a role process imports nothing of camless.app (nor the package surfaces pull it in)."""
    code = (
        "import sys, camless.runtime.node, engine.node, scheduler.node, valve_actuator.node, valve_actuator.core\n"
        "print(sorted(m for m in sys.modules if m.startswith('camless.app')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_a_bad_import_would_be_caught() -> None:
    """The checker itself refuses what the layers forbid."""
    assert not allowed("engine.node", "scheduler.core")
    assert not allowed("camless.runtime.node", "camless.app.scenario")
    assert not allowed("valve_actuator.core", "engine.firing")
    assert allowed("scheduler.core", "engine.firing") and allowed("camless.app.cli", "engine.node")


@pytest.mark.parametrize("package", ["camless", *ROLES])
def test_packages_resolve_inside_the_repo(package: str) -> None:
    # `scheduler` is also an unrelated PyPI package: ours must be the one imported.
    mod = __import__(package)
    assert Path(mod.__file__).resolve().is_relative_to(ROOT)


# the public surfaces: the roles, the namespace and its two layers (valve_actuator's sub-packages are
# its internal layers: their modules are their surface)
PACKAGES = ["camless", RUNTIME, APP, *ROLES]


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_names_its_public_surface(package: str) -> None:
    import importlib

    mod = importlib.import_module(package)
    names = getattr(mod, "__all__", None)
    assert names, f"{package} has no __all__"
    assert len(set(names)) == len(names)
    for name in names:
        assert getattr(mod, name) is not None, f"{package}.{name} does not resolve"


def test_only_recording_imports_rerun() -> None:
    importers = []
    for path in _sources():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            if any(m.split(".")[0] == "rerun" for m in mods):
                importers.append(path.relative_to(ROOT).as_posix())
    assert set(importers) == {"camless/runtime/recording.py"}
