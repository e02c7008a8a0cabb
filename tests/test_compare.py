"""sph compare: the error measures, the bounds failing on a wrong backend, the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backends import cupy_problem
from backends.numpy_ref import NumpyBackend
from sph.cli import main
from sph.compare import compare_case, format_report, relative_errors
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


@pytest.fixture
def emulation():
    from backends.cupy.emulate import compiler

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")


def test_compare_command_on_emulated_kernels(emulation, tiny_case, tmp_path, capsys):
    out = tmp_path / "report.json"
    code = main(["compare", str(tiny_case), "--steps", "5", "--emulate", "--json", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "test cupy (" in text and "against reference numpy (CPU (NumPy reference))" in text
    for quantity in ("density", "pressure", "acceleration", "position", "velocity"):
        assert quantity in text
    report = json.loads(out.read_text())
    assert report["passed"] and {row["step"] for row in report["rows"]} == {1, 5}
    assert (report["reference_backend"], report["test_backend"]) == ("numpy", "cupy")


def test_bounds_come_from_the_reference_backend_on_either_side(emulation, tiny_case, tmp_path):
    """With the CUDA kernels as the reference side, the bounds come from the test side's reference backend:
    the same bounds as the other way round, and the same errors (relative to the other side)."""
    forward, backward = tmp_path / "forward.json", tmp_path / "backward.json"
    assert main(["compare", str(tiny_case), "--steps", "3", "--emulate", "--json", str(forward)]) == 0
    assert main(["compare", str(tiny_case), "--steps", "3", "--emulate", "--reference", "cupy", "--test", "numpy",
                 "--json", str(backward)]) == 0
    forward, backward = json.loads(forward.read_text()), json.loads(backward.read_text())
    assert (backward["reference_backend"], backward["test_backend"]) == ("cupy", "numpy")
    for f, b in zip(forward["rows"], backward["rows"]):
        assert (f["step"], f["quantity"], f["bound_l2"], f["bound_max"]) == (b["step"], b["quantity"], b["bound_l2"],
                                                                              b["bound_max"])
        assert f["rel_l2"] == pytest.approx(b["rel_l2"], rel=1e-3, abs=1e-12)


@pytest.mark.parametrize("arguments, message", [
    (["--reference", "numpy", "--test", "numpy"], "--reference and --test are both numpy"),
    (["--test", "reference-gpu", "--emulate"], "--emulate stands in for the cupy backend"),
])
def test_compare_refuses_a_pair_it_cannot_compare(tiny_case, capsys, arguments, message):
    assert main(["compare", str(tiny_case), "--steps", "2", *arguments]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_compare_case_needs_a_reference_backend_on_one_side(tiny_case):
    from backends.protocol import Backend

    class Opaque(Backend):
        name, dtype = "opaque", np.dtype(np.float64)

    with pytest.raises(ValueError, match="reference backend"):
        compare_case(load_case(tiny_case), Opaque(), Opaque(), steps=1)


@pytest.mark.skipif(cupy_problem() is None, reason="a GPU works here")
@pytest.mark.parametrize("arguments, name", [([], "cupy"), (["--test", "reference-gpu"], "reference-gpu")])
def test_compare_without_gpu_is_one_clear_message(tiny_case, capsys, arguments, name):
    code = main(["compare", str(tiny_case), "--steps", "2", *arguments])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"the {name} backend cannot run" in err and "Traceback" not in err


def test_compare_on_the_gpu(gpu, tiny_case, capsys):
    assert main(["compare", str(tiny_case), "--steps", "20"]) == 0, capsys.readouterr().out
    assert main(["compare", str(tiny_case), "--steps", "20", "--dtype", "float64"]) == 0


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("other", [["--reference", "numpy"], ["--reference", "cupy"]])
def test_reference_on_cupy_against_numpy_and_cuda(gpu, tiny_case, capsys, tmp_path, dtype, other):
    """The reference's own code on CuPy arrays (reference-gpu) within sph compare's bounds of the NumPy
    reference and of the CUDA kernels, and on the GPU indeed."""
    out = tmp_path / "report.json"
    code = main(["compare", str(tiny_case), "--steps", "20", "--dtype", dtype, "--test", "reference-gpu", *other,
                 "--json", str(out)])
    assert code == 0, capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["test_backend"] == "reference-gpu" and "(reference on CuPy)" in report["test_device"]
    assert report["reference_backend"] == other[1]


@pytest.mark.gpu
@pytest.mark.parametrize("case_file", ["dam_break.toml", "hydrostatic.toml", "sphere_in_box.toml",
                                       "sphere_on_terrain.toml"])
def test_reference_on_cupy_is_the_numpy_reference_on_shipped_cases(gpu, cases_dir, case_file):
    """The same code on CuPy arrays: every shipped case, float64, within the bounds of the NumPy run, and the
    state lives on the GPU."""
    import cupy

    from backends import get_backend
    from sph.seeding import seed_particles

    case = load_case(cases_dir / case_file)
    on_gpu = get_backend("reference-gpu")
    assert on_gpu.dtype == np.float64
    report = compare_case(case, on_gpu, NumpyBackend("float64"), steps=20)
    assert report.passed, format_report(report)
    assert isinstance(on_gpu.upload(seed_particles(case)).position, cupy.ndarray)
