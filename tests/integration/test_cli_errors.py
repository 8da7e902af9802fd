"""Bad command lines get a clear message naming what is wrong and exit code 2, and start nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "args, says",
    [
        (["run", "--mode", "fast"], "--mode: invalid choice"),
        (["run", "--duration-s", "abc"], "--duration-s: invalid float"),
        (["run", "--duration-s", "0"], "--duration-s"),
        (["run", "no-such.toml"], "cannot read scenario"),
        (["run", "--secure", "/nonexistent"], "make_certs.sh"),
        (["run", "--in-process", "--listen", "tcp/127.0.0.1:7447"], "--in-process runs without Zenoh"),
        (["run", "no-such-scenario"], "cannot read scenario no-such-scenario"),
        (["actuator", "--valve", "c9-intake-x", "--run", "r", "--connect", "tcp/127.0.0.1:1"], "--valve c9-intake-x"),
        (["engine"], "--run RUN_ID"),
        (["strategy", "send"], "required: file"),
        (["strategy", "show"], "say which run"),
        (["paper", "--rpm", "-5"], "--rpm"),
    ],
)
def test_bad_arguments_exit_2_with_the_reason(args, says, tmp_path):
    res = subprocess.run([sys.executable, "-m", "camless", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 2, res.stderr
    assert says in res.stderr
    assert not (tmp_path / "out").exists()  # nothing started, nothing written
