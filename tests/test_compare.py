"""sph compare: the error measures, the bounds failing on a wrong backend, the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backends import cupy_problem
from backends.numpy_ref import NumpyBackend
from sph.cli import main
from sph.compare import compare_case, relative_errors
from sph.config import load_case

TINY = """
[case]
name = "tiny_drop"
[fluid]
particle_mass = 0.0008
stiffness = 16.0
viscosity = 1.0
support_radius = 0.0161527
[[body]]
shape = "sphere"
center = [0.1, 0.1, 0.08]
radius = 0.045
velocity = [0.2, 0.0, -0.5]
[domain]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.2, 0.2]
[time]
dt = 0.0005
end = 0.01
[output]
interval = 0.005
"""


@pytest.fixture
def tiny_case(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def test_relative_errors():
    reference = np.array([3.0, -4.0])
    l2, mx = relative_errors(reference + np.array([0.0, 0.5]), reference)
    assert l2 == pytest.approx(0.5 / 5.0)
    assert mx == pytest.approx(0.5 / 4.0)
    assert relative_errors(reference, reference) == (0.0, 0.0)
    assert relative_errors(np.array([np.nan, 1.0]), reference) == (math.inf, math.inf)


class SlightlyWrong(NumpyBackend):
    """The reference with its density off by 1e-4 relative: far above float64 rounding."""

    def density_pressure(self, state, params, workspace):
        super().density_pressure(state, params, workspace)
        state.density *= 1.0 + 1e-4
        state.pressure[:] = params.stiffness * (state.density - params.rest_density)


def test_bounds_catch_a_wrong_backend(tiny_case):
    case = load_case(tiny_case)
    good = compare_case(case, NumpyBackend("float64"), NumpyBackend("float64"), steps=3)
    assert good.passed and all(row.rel_l2 == 0.0 for row in good.rows)
    bad = compare_case(case, SlightlyWrong("float64"), NumpyBackend("float64"), steps=3)
    assert not bad.passed
    failed = {row.quantity for row in bad.rows if not row.passed}
    assert {"density", "pressure"} <= failed


def test_compare_command_on_emulated_kernels(tiny_case, tmp_path, capsys):
    from backends.cupy.emulate import compiler

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    out = tmp_path / "report.json"
    code = main(["compare", str(tiny_case), "--steps", "5", "--emulate", "--json", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    for quantity in ("density", "pressure", "acceleration", "position", "velocity"):
        assert quantity in text
    report = json.loads(out.read_text())
    assert report["passed"] and {row["step"] for row in report["rows"]} == {1, 5}


@pytest.mark.skipif(cupy_problem() is None, reason="a GPU works here")
def test_compare_without_gpu_is_one_clear_message(tiny_case, capsys):
    code = main(["compare", str(tiny_case), "--steps", "2"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "the cupy backend cannot run" in err and "Traceback" not in err


def test_compare_on_the_gpu(gpu, tiny_case, capsys):
    assert main(["compare", str(tiny_case), "--steps", "20"]) == 0, capsys.readouterr().out
    assert main(["compare", str(tiny_case), "--steps", "20", "--dtype", "float64"]) == 0
