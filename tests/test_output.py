"""A run's folder: frames read back with meshio, the .pvd/.series indices, the summary, and the run-folder
reader (sph/io/run_folder.py) against what the solver computed, with one message for each kind of bad folder."""

import json
import re
import xml.etree.ElementTree as ElementTree

import meshio
import numpy as np
import pytest

from backends import get_backend
from sph.cli import main as cli_main
from sph.config import case_from_dict, load_case
from sph.io.run_folder import (
    CASE_COPY,
    CHECKPOINT_NAME,
    FRAME_STEM,
    SUMMARY_NAME,
    RunFolder,
    RunFolderError,
    frame_name,
)
from sph.run import run_case
from sph.seeding import seed_particles
from sph.solver import Solver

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


# ---- the run-folder reader ---------------------------------------------------------------------------------


def toml_text(document: dict) -> str:
    """TOML text of a case document: tables of numbers, strings and lists; 'body' as an array of tables."""
    def value(v):
        return json.dumps(v) if isinstance(v, (str, list)) else repr(v)

    lines = []
    for section, table in document.items():
        for entry in (table if section == "body" else [table]):
            lines.append(f"[[{section}]]" if section == "body" else f"[{section}]")
            lines += [f"{key} = {value(v)}" for key, v in entry.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run folder written by run_case from a case file (so that it holds the case copy)."""
    folder = tmp_path_factory.mktemp("reader")
    case_file = folder / "tiny.toml"
    case_file.write_text(toml_text(CASE))
    run_case(load_case(case_file), get_backend("numpy"), folder / "run", progress=False)
    return folder / "run", case_file


def test_reader_gives_the_frames_the_solver_computed(tiny_run):
    """Times from the index, frame 0 as seeded, the last frame as a Solver stepped on its own gives it."""
    run_dir, case_file = tiny_run
    case = load_case(case_file)
    run = RunFolder(run_dir)
    assert [entry.name for entry in run.frames] == [frame_name(k) for k in range(5)]
    np.testing.assert_allclose(run.times, [0.0, 0.0025, 0.005, 0.0075, 0.01], rtol=1e-15)

    seeded = seed_particles(case).sorted_by_id()
    first = run.read_frame(0)
    assert first.time == 0.0
    np.testing.assert_array_equal(first.position, seeded.position)   # float64 positions, written exactly
    np.testing.assert_allclose(first.velocity, np.float32(seeded.velocity))
    np.testing.assert_array_equal(first.point_data["id"], np.arange(seeded.count))
    assert first.field("acceleration") is None     # not among the case's output fields

    solver = Solver(case, get_backend("numpy"))
    solver.advance(20)
    final = solver.host_state().sorted_by_id()
    last = run.read_frame(-1)
    assert last.time == run.times[-1] == pytest.approx(final.time)
    np.testing.assert_allclose(last.position, final.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(last.density, np.float32(final.density), rtol=1e-6)
    np.testing.assert_allclose(last.pressure, np.float32(final.pressure), rtol=1e-6, atol=1e-3)
    assert [frame.time for frame in run.iter_frames([1, 3])] == [0.0025, 0.0075]

    assert run.case.case.name == "tiny" and (run.case.fluid, run.case.time) == (case.fluid, case.time)
    assert run.case_path == run_dir / CASE_COPY
    assert run.case_document()["output"]["interval"] == 0.0025
    assert run.summary()["steps"] == 20 and run.summary()["frames"] == len(run)
    assert run.terrain_path is None
    assert run.checkpoint_path == run_dir / CHECKPOINT_NAME


def test_reader_falls_back_to_the_pvd_index(tiny_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny_run[0], copy)
    expected = RunFolder(copy).frames
    (copy / f"{FRAME_STEM}.vtu.series").unlink()
    assert RunFolder(copy).frames == expected


def damage(kind: str, folder):
    """Make ``folder`` (a copy of a run folder) bad in one way; returns the path to open and the message."""
    series = folder / f"{FRAME_STEM}.vtu.series"
    if kind == "missing folder":
        return folder / "nowhere", f"no run folder at {folder / 'nowhere'}"
    if kind == "a file":
        return series, "is a file, not a run folder"
    if kind == "no index":
        series.unlink()
        (folder / f"{FRAME_STEM}.pvd").unlink()
        return folder, "holds no frame index (particles.vtu.series or particles.pvd)"
    if kind == "index not JSON":
        series.write_text('{"files": [')
        return folder, f"cannot read the frame index {series}"
    if kind == "empty index":
        series.write_text('{"file-series-version": "1.0", "files": []}')
        return folder, "lists no frames"
    if kind == "frame missing":
        (folder / frame_name(3)).unlink()
        return folder, f"lists 1 frame file(s) that are not there, e.g. {frame_name(3)}"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing folder", "a file", "no index", "index not JSON", "empty index",
                                  "frame missing"])
def test_bad_run_folder_is_one_message(tiny_run, tmp_path, capsys, kind):
    """The reader raises RunFolderError with the message; validate and render both print it on one line."""
    import shutil

    folder = tmp_path / "bad"
    shutil.copytree(tiny_run[0], folder)
    path, message = damage(kind, folder)
    with pytest.raises(RunFolderError, match=re.escape(message)):
        RunFolder(path)
    for command in (["validate", "dam-break"], ["render"]):
        assert cli_main([*command, str(path)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_damaged_frame_and_missing_case_are_one_message(tiny_run, tmp_path):
    import shutil

    folder = tmp_path / "bad"
    shutil.copytree(tiny_run[0], folder)
    frame = folder / frame_name(2)
    frame.write_bytes(frame.read_bytes()[:200])          # a truncated frame
    run = RunFolder(folder)
    run.read_frame(1)
    with pytest.raises(RunFolderError, match=re.escape(f"cannot read the frame {frame}")):
        run.read_frame(2)
    (folder / CASE_COPY).unlink()
    with pytest.raises(RunFolderError, match=re.escape(f"no case file {folder / CASE_COPY}")):
        RunFolder(folder).case
    (folder / SUMMARY_NAME).write_text("{")
    with pytest.raises(RunFolderError, match="cannot read"):
        run.summary()


def test_paraview_script_names_the_files_the_reader_reads():
    """tools/paraview_load.py runs under ParaView's Python and cannot import the package: its file names
    must still be the run folder's."""
    import ast
    from pathlib import Path

    from sph.io.run_folder import TERRAIN_NAME

    script = Path(__file__).resolve().parent.parent / "tools" / "paraview_load.py"
    names = {node.targets[0].id: node.value.value for node in ast.parse(script.read_text()).body
             if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant)
             and isinstance(node.targets[0], ast.Name)}
    assert names["PVD_INDEX"] == f"{FRAME_STEM}.pvd"
    assert names["CASE_COPY"] == CASE_COPY and names["TERRAIN_NAME"] == TERRAIN_NAME
