"""The package's public surface: every name of __all__ resolves, and importing the package compiles nothing."""

from __future__ import annotations

import subprocess
import sys

import valve_actuator


def test_every_public_name_resolves():
    for name in valve_actuator.__all__:
        assert getattr(valve_actuator, name) is not None, name


def test_importing_the_package_loads_no_kernels():
    code = "import sys, valve_actuator; from valve_actuator import capability; assert 'numba' not in sys.modules, 'numba imported'"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
