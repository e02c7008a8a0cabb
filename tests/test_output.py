"""A run's folder: frames read back with meshio, the .pvd/.series indices, the summary."""

import json
import xml.etree.ElementTree as ElementTree

import meshio
import numpy as np

from backends import get_backend
from sph.config import case_from_dict
from sph.run import run_case

from test_physics import TABLE2

CASE = {
    "case": {"name": "tiny"},
    "fluid": {**TABLE2},
    "body": [{"shape": "sphere", "center": [0.1, 0.1, 0.08], "radius": 0.04, "velocity": [0.1, 0.0, 0.0]}],
    "domain": {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
    "time": {"dt": 0.0005, "end": 0.01},
    "output": {"interval": 0.0025},
}


def test_run_writes_frames_that_read_back(tmp_path):
    case = case_from_dict(CASE)
    summary = run_case(case, get_backend("numpy"), tmp_path / "run", progress=False)
    run = tmp_path / "run"
    series = json.loads((run / "particles.vtu.series").read_text())
    assert series["file-series-version"] == "1.0"
    times = [f["time"] for f in series["files"]]
    np.testing.assert_allclose(times, [0.0, 0.0025, 0.005, 0.0075, 0.01])

    pvd = ElementTree.parse(run / "particles.pvd").getroot()
    datasets = pvd.findall("./Collection/DataSet")
    assert [d.get("file") for d in datasets] == [f["name"] for f in series["files"]]
    np.testing.assert_allclose([float(d.get("timestep")) for d in datasets], times)

    n = summary["particles"]
    clamped_somewhere = False
    for entry in series["files"]:
        mesh = meshio.read(run / entry["name"])
        assert mesh.points.shape == (n, 3)
        assert mesh.cells[0].type == "vertex" and len(mesh.cells[0].data) == n
        assert set(mesh.point_data) == {"velocity", "density", "pressure", "id"}
        assert mesh.point_data["velocity"].shape == (n, 3)
        np.testing.assert_array_equal(np.sort(mesh.point_data["id"]), np.arange(n))
        rho = mesh.point_data["density"]
        # The default EOS clamps negative pressures: P = max(0, k (rho - rho0)).
        expected = np.maximum(16.0 * (rho - 1000.0), 0.0)
        np.testing.assert_allclose(mesh.point_data["pressure"], expected, rtol=1e-5, atol=1e-3)
        clamped_somewhere = bool(np.any(rho < 1000.0)) or clamped_somewhere
    assert clamped_somewhere  # the surface layer is below rho0: the clamp's branch was exercised
    first = meshio.read(run / series["files"][0]["name"])
    np.testing.assert_allclose(first.point_data["velocity"][:, 0], 0.1)

    written = json.loads((run / "summary.json").read_text())
    for key in ("case", "backend", "device", "particles", "steps", "simulated_time", "wall_time_s",
                "iterations_per_second", "diagnostics"):
        assert key in written
    assert written["steps"] == 20 and written["status"] == "completed"
    diagnostics = written["diagnostics"]
    for key in ("total_mass", "kinetic_energy", "min_density", "max_density", "out_of_domain"):
        assert key in diagnostics
    assert diagnostics["total_mass"] == n * 0.0008
    assert not list(run.glob("*.tmp")) and not list(run.glob(".*.tmp"))


def test_steps_and_t_end_override_case_end(tmp_path):
    case = case_from_dict(CASE)
    assert run_case(case, get_backend("numpy"), tmp_path / "a", steps=3, progress=False)["steps"] == 3
    summary = run_case(case, get_backend("numpy"), tmp_path / "b", t_end=0.004, progress=False)
    assert summary["steps"] == 8 and summary["frames"] == 3  # 0, 0.0025 and the end at 0.004
