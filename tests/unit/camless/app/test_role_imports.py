"""A role process keeps pandas out: pyarrow would import it on the first array rerun builds."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

PROBE = """
import sys, time
from camless.app.cli import _keep_pandas_out
_keep_pandas_out()
import numpy as np, rerun as rr
rr.TimeColumn("sim_time", duration=np.arange(3).astype("timedelta64[ns]"))
rr.TimeColumn("crank_angle", sequence=np.arange(3))
print("pandas" in sys.modules)
"""


@pytest.mark.skipif(importlib.util.find_spec("pandas") is None, reason="pandas is not installed: nothing to keep out")
def test_a_role_builds_rerun_columns_without_importing_pandas() -> None:
    control = subprocess.run([sys.executable, "-c", PROBE.replace("_keep_pandas_out()", "pass")],
                             capture_output=True, text=True, timeout=120, check=True)
    assert control.stdout.strip() == "True"  # the premise: without the finder, pyarrow imports pandas
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr
