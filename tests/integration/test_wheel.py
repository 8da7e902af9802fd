"""An installed wheel works on its own: it finds its default scenario and runs it.

The wheel is built from a copy of this work tree and installed, without its dependencies, into a
fresh venv; the dependencies come from the test's own environment through a path entry (a plain
.pth line: the directory joins sys.path, its own .pth files, among them this checkout's editable
install, are not run). ``camless run`` then starts in an empty folder, far from the repository.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SKIP = shutil.ignore_patterns(".git", ".venv", "out", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=SKIP, symlinks=True)
    dist = tmp / "dist"
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    wheel = next(dist.glob("camless-*.whl"))
    env_dir = tmp / "venv"
    # no pip of its own (ensurepip: ~6 s): this environment's pip installs into it (pip --python)
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    res = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", "--disable-pip-version-check",
                          str(wheel)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    (Path(site) / "zz_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env_dir


def test_the_wheel_holds_the_scenarios_and_the_data_files(installed: Path) -> None:
    code = ("import camless, camless.app.cli as cli, valve_actuator.model.parameters as p, engine.charge_demand as d; "
            "print(camless.__file__); print(sorted(x.name for x in cli.SCENARIOS.glob('*.toml'))); "
            "print(p.TABLE1_PATH.exists() and d.REFERENCE_FILE.exists())")  # the data files the code reads
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # a PYTHONPATH naming the checkout would shadow the wheel
    out = subprocess.run([str(installed / "bin" / "python"), "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=installed.parent, env=env, check=True).stdout.splitlines()
    assert Path(out[0]).is_relative_to(installed), f"camless was imported from {out[0]}, not the wheel"
    assert out[1] == str(sorted(p.name for p in (ROOT / "scenarios").glob("*.toml")))  # every scenario the repo ships
    assert "default.toml" in out[1]
    assert out[2] == "True"


def test_an_installed_camless_runs_its_default_scenario(installed: Path) -> None:
    work = installed.parent / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([str(installed / "bin" / "camless"), "run", "--duration-s", "0.2"], capture_output=True, text=True,
                         timeout=600, cwd=work, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((work / "out" / "default" / "summary.json").read_text())
    assert summary["scenario"] == "default" and summary["status"] == "done" and summary["valve_count"] == 8
    assert (work / "out" / "default" / "run.rrd").stat().st_size > 0
