"""Every shipped case loads, and a short run of it stays finite, inside its domain, with constant mass."""

import math

import numpy as np
import pytest

from backends import get_backend
from sph.config import load_case
from sph.solver import Solver

from conftest import CASES

SHIPPED = sorted(CASES.glob("*.toml"))


def test_there_are_shipped_cases():
    assert SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_case_short_run_stays_finite(path):
    case = load_case(path)
    solver = Solver(case, get_backend("numpy"))
    before = solver.diagnostics()
    solver.advance(10)
    after = solver.diagnostics()
    assert after["non_finite"] == 0 and after["out_of_domain"] == 0
    assert after["total_mass"] == before["total_mass"]
    state = solver.host_state()
    assert np.all(np.isfinite(state.density)) and np.all(state.density > 0)
    assert math.isfinite(after["kinetic_energy"])
