"""A process the launcher spawns gets the kernel-source hash from it and does not parse the package again.

Each actuator needs the hash (its linear-parts store is keyed on it); parsing the package for it cost
about a third of a CPU second in each of up to 16 processes starting at once (valve_actuator/_jit.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

from camless.app.launch import Supervisor
from valve_actuator import _jit

# The child: a hash computed from the sources would go through _kernel_sources, which here raises.
PROBE = """
import valve_actuator._jit as jit

def parsed_again(root=None):
    raise AssertionError("the spawned process parsed the package sources again")

jit._kernel_sources = parsed_again
from valve_actuator.model.parameters import consts, load_parameters
from valve_actuator.solvers.fast.linear_parts import _disk_dir
print(_disk_dir(consts(load_parameters())).name, jit._source_hash())
"""


def test_a_spawned_role_takes_the_hash_from_the_launcher(tmp_path) -> None:
    (tmp_path / "logs").mkdir()
    sup = Supervisor(tmp_path)
    try:
        p = sup.spawn("probe", [sys.executable, "-c", PROBE])
        assert p.wait(timeout=120) == 0, (tmp_path / "logs" / "probe.log").read_text()
    finally:
        sup.stop_all()
    name, child_hash = (tmp_path / "logs" / "probe.log").read_text().split()
    assert child_hash == _jit._source_hash(Path(_jit.__file__).parent)  # the hash of these sources, not a stale one
    assert name.startswith("linear-parts-")
