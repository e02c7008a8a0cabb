"""The Python API (sph/api.py, docs/python-api.md): the worked example runs as documented, and each piece
does what the command line's does."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import sph
from sph.errors import CaseError, SphError

ROOT = Path(__file__).resolve().parents[1]


def documented_example() -> str:
    text = (ROOT / "docs" / "python-api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1, "docs/python-api.md should hold one worked example"
    return blocks[0]


def test_the_worked_example_of_the_docs_runs(tmp_path, monkeypatch):
    (tmp_path / "cases").symlink_to(ROOT / "cases")
    monkeypatch.chdir(tmp_path)
    exec(compile(documented_example(), "docs/python-api.md", "exec"), {})
    assert (tmp_path / "pushed.vtu").is_file()
    assert (tmp_path / "runs" / "pushed_ball" / "summary.json").is_file()


@pytest.fixture
def small_case():
    return sph.load_case(ROOT / "cases" / "sphere_in_box.toml", {"time.end": 0.005}, output__interval=0.0025)


def test_a_simulation_equals_the_solver_stepped_by_hand(small_case):
    """Simulation.advance is the run's solver: the same steps from the same state give the same numbers."""
    from backends import get_backend
    from sph.solver import Solver

    sim = sph.Simulation(small_case, backend="numpy").advance(6)
    solver = Solver(small_case, get_backend("numpy"))
    solver.advance(6)
    expected = solver.host_state().sorted_by_id()
    got = sim.host_state()
    np.testing.assert_array_equal(got.position, expected.position)
    np.testing.assert_array_equal(got.velocity, expected.velocity)
    assert (sim.step, sim.time) == (6, pytest.approx(6 * small_case.time.dt))
    sim.advance(until=0.004)
    assert sim.step == 8


def test_set_array_writes_in_place_and_the_next_steps_use_it(small_case):
    sim = sph.Simulation(small_case, backend="numpy")
    before = sim.array("velocity")
    push = np.zeros((sim.count, 3))
    push[:, 1] = 2.0
    sim.set_array("velocity", push)
    assert sim.array("velocity") is before and np.all(before[:, 1] == 2.0)
    sim.advance(4)
    moved = sim.host_state().position[:, 1] - sph.Simulation(small_case, backend="numpy").host_state().position[:, 1]
    assert np.allclose(moved.mean(), 4 * small_case.time.dt * 2.0, rtol=0.05)  # it went 2 m/s sideways


def test_bad_calls_get_one_clear_message(small_case):
    sim = sph.Simulation(small_case, backend="numpy")
    with pytest.raises(SphError, match="no state array 'speed'"):
        sim.array("speed")
    with pytest.raises(SphError, match=r"shape \(3,\) given"):
        sim.set_array("density", [1.0, 2.0, 3.0])
    with pytest.raises(SphError, match="one of the two"):
        sim.advance()
    with pytest.raises(SphError, match="cannot go back"):
        sim.advance(-1)
    with pytest.raises(CaseError, match=r"fluid\.viscosty"):
        sph.load_case(ROOT / "cases" / "sphere_in_box.toml", fluid__viscosty=1.0)


def test_a_run_of_an_overridden_case_resumes_with_its_overrides(tmp_path, small_case):
    """sph.simulate keeps the case as it was run (with its overrides) in the run folder, so --resume
    continues that case and not the file's."""
    from sph.run import load_resume

    summary = sph.simulate(small_case, tmp_path / "run", backend="numpy")
    assert summary["steps"] == 10 and summary["frames"] == 3
    resumed_case, checkpoint = load_resume(tmp_path / "run")
    assert resumed_case.time.end == 0.005 and resumed_case.output.interval == 0.0025
    assert checkpoint.step == 10


def test_compare_backends_sets_two_backends_side_by_side(small_case):
    """The reference against itself: every difference is zero, within any bound."""
    report = sph.compare_backends(small_case, reference="numpy", test="numpy", steps=2, dtype="float64")
    assert report.passed
    assert report.rows and all(row.rel_l2 == 0.0 and row.rel_max == 0.0 for row in report.rows)


@pytest.mark.gpu
def test_on_the_gpu_the_arrays_are_cupy_arrays_and_travel_by_dlpack(gpu, small_case):
    """On the CuPy backend the state's arrays are device arrays: written from another array through DLPack,
    exported without a copy, and stepped like the NumPy run within the bounds of sph compare."""
    import cupy

    sim = sph.Simulation(small_case, backend="cupy")
    velocity = sim.array("velocity")
    assert isinstance(velocity, cupy.ndarray)
    shared = cupy.from_dlpack(velocity)                       # the same memory, another owner
    assert shared.data.ptr == velocity.data.ptr
    sim.set_array("velocity", cupy.from_dlpack(cupy.full(velocity.shape, 0.25, dtype=velocity.dtype)))
    assert float(velocity[:, 0].min()) == 0.25
    sim.advance(4)
    reference = sph.Simulation(small_case, backend="numpy", dtype="float32")
    reference.set_array("velocity", np.full((reference.count, 3), 0.25))
    reference.advance(4)
    np.testing.assert_allclose(sim.host_state().position, reference.host_state().position, rtol=0, atol=1e-5)
