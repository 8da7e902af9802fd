"""Shared fixtures: the Table 1 parameter set and its flat constants tuple."""

from __future__ import annotations

import pytest

from valve_actuator.model.parameters import Consts, ValveTrainParameters, consts, load_parameters


@pytest.fixture(scope="session")
def params() -> ValveTrainParameters:
    """Table 1 plus the named assumptions, as shipped in valve_actuator/model/data/table1.toml."""
    return load_parameters()


@pytest.fixture(scope="session")
def c(params: ValveTrainParameters) -> Consts:
    """Flat constants for the compiled kernels."""
    return consts(params)
