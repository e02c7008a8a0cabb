"""Nothing lost under faults and interrupts: checkpoints, --resume bit for bit, SIGINT/SIGTERM, blow-ups.

The reference of each resume test is an uninterrupted run of the same case on the same backend: a resumed
run must write the same frames, array for array, bit for bit, and end in the same checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import meshio
import numpy as np
import pytest

from backends.memory import (
    bytes_per_particle,
    check_device_memory,
    estimate_device_bytes,
)
from backends.numpy_ref import NumpyBackend, build_cell_table
from sph import cli
from sph.errors import (
    CheckpointError,
    DeviceMemoryError,
    RunInterrupted,
    SimulationDiverged,
)
from sph.io.checkpoint import Checkpoint, read_checkpoint, write_checkpoint
from sph.model import Grid, ParticleState
from sph.run import Pacer, StopRequest, load_resume, run_case
from sph.solver import Solver

REPO = Path(__file__).resolve().parent.parent

# A block of 5 x 5 x 5 particles sliding into a wall: 125 particles, about a millisecond a step.
TINY = {
    "case": {"name": "tiny"},
    "fluid": {"rest_density": 1000.0, "spacing": 0.01, "stiffness": 16.0, "viscosity": 1.0,
              "support_radius": 0.02},
    "body": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.05, 0.05, 0.05], "velocity": [0.3, 0.0, 0.0]}],
    "domain": {"min": [0.0, 0.0, 0.0], "max": [0.1, 0.1, 0.1]},
    "time": {"dt": 0.0005, "end": 0.02},          # 40 steps
    "output": {"interval": 0.0025, "checkpoint_every": 3},  # a frame every 5 steps
}


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(toml_value(v) for v in value) + "]"


def case_text(document: dict) -> str:
    """TOML text of a case document (tables of scalars and arrays; 'body' as an array of tables)."""
    lines = []
    for section, table in document.items():
        for entry in (table if section == "body" else [table]):
            lines.append(f"[[{section}]]" if section == "body" else f"[{section}]")
            lines += [f"{key} = {toml_value(value)}" for key, value in entry.items()]
            lines.append("")
    return "\n".join(lines)


def write_case(path: Path, changes: dict | None = None) -> Path:
    """TINY with ``changes`` merged section by section, written to ``path``."""
    document = {section: (list(table) if section == "body" else dict(table)) for section, table in TINY.items()}
    for section, values in (changes or {}).items():
        if section == "body":
            document["body"] = values
        else:
            document.setdefault(section, {}).update(values)
    path.write_text(case_text(document))
    return path


class ReorderingBackend(NumpyBackend):
    """The reference with the state's rows sorted by cell at every grid build, as a GPU backend may do.

    Summation order then depends on the row order, so a resume that does not restore the rows exactly as
    they were would not round the same way as the uninterrupted run."""

    name = "numpy"

    def build_grid(self, state, grid, workspace):
        order = build_cell_table(state.position, grid).order
        for name in ParticleState.ARRAYS:
            array = getattr(state, name)
            array[...] = array[order]
        super().build_grid(state, grid, workspace)


class StopAtStep:
    """Wraps a backend; once ``step`` steps have run, it signals this process (or just requests a stop)."""

    def __init__(self, backend, step: int, signal_number: int | None):
        self._backend, self.step, self.signal_number = backend, step, signal_number
        self.stop = StopRequest()
        self.taken = 0

    def __getattr__(self, name):
        return getattr(self._backend, name)

    def repeat(self, stages, steps):
        for _ in range(steps):
            stages()
            self.taken += 1
            if self.taken == self.step:
                if self.signal_number is None:
                    self.stop.request()
                else:
                    os.kill(os.getpid(), self.signal_number)  # caught by run_case's handler


def read_series(run: Path) -> list[tuple[str, float]]:
    """The .series entries, after checking the .pvd lists the same files and times and all exist."""
    series = json.loads((run / "particles.vtu.series").read_text())
    entries = [(f["name"], f["time"]) for f in series["files"]]
    datasets = ElementTree.parse(run / "particles.pvd").getroot().findall("./Collection/DataSet")
    assert [(d.get("file"), float(d.get("timestep"))) for d in datasets] == entries
    for name, _ in entries:
        assert (run / name).is_file(), name
    assert not list(run.glob(".*.tmp")), "a temporary file was left behind"
    return entries


def assert_same_runs(a: Path, b: Path) -> None:
    """Same index, same frames (every array bit for bit), same final checkpoint."""
    entries = read_series(a)
    assert read_series(b) == entries
    for name, _ in entries:
        frame_a, frame_b = meshio.read(a / name), meshio.read(b / name)
        np.testing.assert_array_equal(frame_a.points, frame_b.points, err_msg=name)
        assert set(frame_a.point_data) == set(frame_b.point_data)
        for key, values in frame_a.point_data.items():
            assert values.dtype == frame_b.point_data[key].dtype
            np.testing.assert_array_equal(values, frame_b.point_data[key], err_msg=f"{name}: {key}")
    with np.load(a / "checkpoint.npz") as ca, np.load(b / "checkpoint.npz") as cb:
        assert set(ca.files) == set(cb.files)
        for key in ca.files:
            if key != "case_dir":
                assert ca[key].dtype == cb[key].dtype, key
                np.testing.assert_array_equal(ca[key], cb[key], err_msg=key)


# ----------------------------------------------------------------------------------------------------------
# Checkpoint files.


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_checkpoint_round_trip_is_exact(tmp_path, dtype):
    rng = np.random.default_rng(1)
    n = 50
    state = ParticleState(
        position=rng.random((n, 3)).astype(dtype), velocity=rng.normal(size=(n, 3)).astype(dtype),
        density=rng.random(n).astype(dtype), pressure=rng.normal(size=n).astype(dtype),
        acceleration=rng.normal(size=(n, 3)).astype(dtype), id=rng.permutation(n).astype(np.int32),
        time=0.0125, step=25)
    written = Checkpoint(state=state, frames=(("particles_00000.vtu", 0.0), ("particles_00001.vtu", 0.0125)),
                         total_steps=100, steps_per_frame=25, backend="numpy", dtype=dtype,
                         case_sha256="ab" * 32, case_dir="/somewhere",
                         search_settings={"table_schedule": 2, "note": "kept", "exact": True})
    path = tmp_path / "checkpoint.npz"
    write_checkpoint(path, written)
    read = read_checkpoint(path)
    assert read.search_settings == written.search_settings
    for name in ParticleState.ARRAYS:
        assert getattr(read.state, name).dtype == getattr(state, name).dtype
        np.testing.assert_array_equal(getattr(read.state, name), getattr(state, name))  # row order kept
    assert (read.step, read.time, read.frames) == (25, 0.0125, written.frames)
    assert (read.total_steps, read.steps_per_frame, read.backend, read.dtype) == (100, 25, "numpy", dtype)
    assert (read.case_sha256, read.case_dir) == (written.case_sha256, written.case_dir)
    with np.load(path, allow_pickle=False) as data:  # nothing in it needs a pickle
        assert all(data[name].dtype != object for name in data.files)
    assert list(tmp_path.iterdir()) == [path]  # the temporary sibling is gone
    # Checkpoints written before the settings were general: none recorded, or the GPU's table schedule alone.
    with np.load(path, allow_pickle=False) as data:
        older = {name: data[name] for name in data.files if name != "search_settings"}
    np.savez(path, **older)
    assert read_checkpoint(path).search_settings == {}
    np.savez(path, **older, table_schedule=np.int64(3))
    assert read_checkpoint(path).search_settings == {"table_schedule": 3}
    np.savez(path, **older, table_schedule=np.int64(-3))
    with pytest.raises(CheckpointError, match="table_schedule"):
        read_checkpoint(path)
    for bad in ("[1, 2]", '{"table_schedule": [2]}', "{not json"):  # only an object of scalars by name
        np.savez(path, **older, search_settings=np.str_(bad))
        with pytest.raises(CheckpointError, match="search_settings"):
            read_checkpoint(path)


def test_a_checkpoint_of_rows_put_in_id_order_comes_back_in_the_backends_order(tmp_path):
    """A frame's copy of the GPU state has its rows in id order and the device's order beside it (row_order);
    its checkpoint comes back in the device's order, so a resumed run starts as the uninterrupted one is."""
    rng = np.random.default_rng(2)
    n = 40
    device_rows = ParticleState(
        position=rng.random((n, 3)), velocity=rng.normal(size=(n, 3)), density=rng.random(n),
        pressure=rng.normal(size=n), acceleration=rng.normal(size=(n, 3)), id=rng.permutation(n).astype(np.int32),
        previous_velocity=rng.normal(size=(n, 3)), boundary_density=rng.random(7), time=0.5, step=10)
    in_id_order = device_rows.sorted_by_id().replace(row_order=device_rows.id.copy())
    path = tmp_path / "checkpoint.npz"
    write_checkpoint(path, Checkpoint(state=in_id_order, frames=(), total_steps=20, steps_per_frame=5,
                                      backend="cupy", dtype="float64", case_sha256="ab" * 32, case_dir="/x"))
    read = read_checkpoint(path).state
    for name, value in device_rows.arrays().items():
        np.testing.assert_array_equal(getattr(read, name), value, err_msg=name)
    with np.load(path, allow_pickle=False) as data:
        contents = {name: data[name] for name in data.files}
    for bad in (np.zeros(n, dtype=np.int32), np.arange(n - 1, dtype=np.int32), np.arange(n) + 0.5):
        np.savez(path, **{**contents, "row_order": bad})
        with pytest.raises(CheckpointError, match="row_order"):
            read_checkpoint(path)


def test_damaged_checkpoints_are_refused_with_a_message(tmp_path):
    path = tmp_path / "checkpoint.npz"
    np.savez(path, position=np.array([{"a": 1}], dtype=object))  # a pickled object: never loaded
    with pytest.raises(CheckpointError, match=r"is damaged or not a checkpoint \(it holds Python objects\); "
                                              r"start the run again"):
        read_checkpoint(path)
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CheckpointError, match="is damaged or not a checkpoint"):
        read_checkpoint(path)
    np.savez(path, position=np.zeros((3, 3)))
    with pytest.raises(CheckpointError, match="missing"):
        read_checkpoint(path)


# ----------------------------------------------------------------------------------------------------------
# Resume equals an uninterrupted run.


def emulated_gpu_backend(dtype):
    """The GPU backend's kernels run on the CPU (backends/cupy/emulate.py); skips without g++."""
    from backends.cupy.emulate import compiler, emulated_backend

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    return emulated_backend(dtype)


def gpu_backend(dtype):
    """The GPU backend on the GPU; skips where none works."""
    from backends import cupy_problem

    problem = cupy_problem()
    if problem is not None:
        pytest.skip(f"GPU backend unavailable: {problem}")
    from backends.cupy import CupyBackend

    return CupyBackend(dtype)


@pytest.mark.parametrize("backend_class, dtype, stop_step, signal_number", [
    (NumpyBackend, "float64", 17, signal.SIGINT),    # mid-frame: an extra frame, cut on resume
    (ReorderingBackend, "float32", 17, signal.SIGTERM),
    (ReorderingBackend, "float64", 30, None),        # on a frame and a checkpoint boundary
    (emulated_gpu_backend, "float32", 17, signal.SIGINT),  # the GPU backend's own reorder and fluid grid
    pytest.param(gpu_backend, "float32", 17, signal.SIGTERM, marks=pytest.mark.gpu),
    pytest.param(gpu_backend, "float64", 30, None, marks=pytest.mark.gpu),
], ids=["numpy-sigint", "reordering-f32-sigterm", "reordering-f64-boundary", "emulated-gpu-sigint",
        "gpu-f32-sigterm", "gpu-f64-boundary"])
def test_resume_after_a_stop_writes_the_same_frames_bit_for_bit(tmp_path, monkeypatch, backend_class, dtype,
                                                                stop_step, signal_number):
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)  # one step per piece: the stop lands exactly on stop_step
    case_file = write_case(tmp_path / "tiny.toml")
    from sph.config import load_case

    case = load_case(case_file)
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    run_case(case, backend_class(dtype), straight, progress=False)
    if backend_class in (emulated_gpu_backend, gpu_backend):  # the GPU backend reports its neighbour grid
        grid = json.loads((straight / "summary.json").read_text())["neighbour_grid"]
        assert grid["cell_size"] >= 0.5 * grid["support_radius"] * (1 - 1e-6) and min(grid["dims"]) >= 1

    backend = StopAtStep(backend_class(dtype), stop_step, signal_number)
    with pytest.raises(RunInterrupted) as caught:
        run_case(case, backend, stopped, progress=False, stop=backend.stop)
    assert caught.value.exit_code == 128 + (signal_number or signal.SIGINT)
    assert f"at step {stop_step}" in str(caught.value) and "--resume" in str(caught.value)
    # The interrupted folder is valid on its own: index complete up to the final frame, a checkpoint of it.
    entries = read_series(stopped)
    assert entries[-1][1] == pytest.approx(stop_step * 0.0005)
    summary = json.loads((stopped / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["steps"] == stop_step
    checkpoint = read_checkpoint(stopped / "checkpoint.npz")
    assert checkpoint.step == stop_step and checkpoint.total_steps == 40
    assert len(checkpoint.frames) == stop_step // 5 + 1  # the regular frames only
    assert checkpoint.state.position.dtype == np.dtype(dtype)

    resumed_case, resumed_from = load_resume(stopped)
    summary = run_case(resumed_case, backend_class(dtype), stopped, progress=False, resume=resumed_from)
    assert summary["status"] == "completed" and summary["resumed_from_step"] == stop_step
    assert_same_runs(straight, stopped)


def test_resume_with_a_kept_cell_table_stops_where_the_table_is_built(tmp_path, monkeypatch):
    """The GPU backend keeps its cell table between builds (rebuild_every 2): a resumed run starts with a fresh
    table, so a stop waits for a step where the uninterrupted run builds one too (here one step: the stop asked
    at step 28 comes at 29), and the resumed run equals the uninterrupted one bit for bit. Every frame makes
    the next step build in every run (frames every 5 steps: steps 25, 27, 29 build, 26 and 28 keep), so a
    run cut short at once resumes from its last checkpoint bit for bit, so does one that crashed (from its
    last good frame), and so does a run extended beyond its end. The control: stopping at
    the asked step, the resumed run differs (the kept step sums in the old table's order, the resumed run's
    fresh table in another)."""
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    from sph.config import load_case

    backend_of = lambda: emulated_gpu_backend("float32")  # noqa: E731
    # Two blocks that meet head-on along a diagonal: particles cross rows of cells, and after they meet no
    # longer in order (a block moving rigidly visits its neighbours in the same order from either table).
    meeting = [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.04, 0.04, 0.05], "velocity": [1.0, 1.0, 0.0]},
               {"shape": "box", "min": [0.06, 0.06, 0.0], "max": [0.1, 0.1, 0.05], "velocity": [-1.0, -1.0, 0.0]}]
    case = load_case(write_case(tmp_path / "tiny.toml", {"body": meeting}))
    straight = tmp_path / "straight"
    run_case(case, backend_of(), straight, progress=False)
    assert backend_of().options()["rebuild_every"] == 2
    # In whole-frame pieces (replayed graphs of 4 steps, then direct steps) the run is the same.
    with monkeypatch.context() as pieces:
        pieces.setattr(Pacer, "SECONDS", 60.0)
        run_case(case, backend_of(), tmp_path / "pieces", progress=False)
    assert_same_runs(straight, tmp_path / "pieces")

    def stop_and_resume(folder):
        backend = StopAtStep(backend_of(), 28, None)
        with pytest.raises(RunInterrupted) as caught:
            run_case(case, backend, folder, progress=False, stop=backend.stop)
        resumed_case, resumed_from = load_resume(folder)
        run_case(resumed_case, backend_of(), folder, progress=False, resume=resumed_from)
        return resumed_from.step, str(caught.value)

    class RaiseAt(StopAtStep):
        """Raises ``error`` once ``step`` steps have run."""

        def __init__(self, backend, step, error):
            super().__init__(backend, step, None)
            self.error = error

        def repeat(self, stages, steps):
            for _ in range(steps):
                stages()
                self.taken += 1
                if self.taken == self.step:
                    raise self.error

    # A run cut short at once (a second Ctrl-C) resumes from its checkpoint of step 15; a crash keeps a
    # checkpoint of the last good frame (step 20, not a checkpoint frame). Both uninterrupted runs built their
    # table after those frames too.
    for folder, error, expected, checkpoint_step in (("cut", KeyboardInterrupt(), RunInterrupted, 15),
                                                     ("crash", RuntimeError("a device fault"), RuntimeError, 20)):
        with pytest.raises(expected):
            run_case(case, RaiseAt(backend_of(), 22, error), tmp_path / folder, progress=False)
        resumed_case, resumed_from = load_resume(tmp_path / folder)
        assert resumed_from.step == checkpoint_step
        run_case(resumed_case, backend_of(), tmp_path / folder, progress=False, resume=resumed_from)
        assert_same_runs(straight, tmp_path / folder)

    # A run of 20 steps, extended to the 40 of the case: the same run.
    run_case(case, backend_of(), tmp_path / "extended", steps=20, progress=False)
    resumed_case, resumed_from = load_resume(tmp_path / "extended")
    run_case(resumed_case, backend_of(), tmp_path / "extended", steps=40, progress=False, resume=resumed_from)
    assert_same_runs(straight, tmp_path / "extended")

    step, message = stop_and_resume(tmp_path / "stopped")
    assert step == 29 and "at step 29" in message
    assert_same_runs(straight, tmp_path / "stopped")

    monkeypatch.setattr(Solver, "resumable_now", lambda solver: True)  # stop at once, on a kept table
    step, _ = stop_and_resume(tmp_path / "at_once")
    assert step == 28
    assert read_series(tmp_path / "at_once") == read_series(straight)  # the same frames, other numbers:
    with np.load(straight / "checkpoint.npz") as a, np.load(tmp_path / "at_once" / "checkpoint.npz") as b:
        by_id_a, by_id_b = np.argsort(a["id"]), np.argsort(b["id"])
        assert a["step"] == b["step"]
        np.testing.assert_allclose(b["velocity"][by_id_b], a["velocity"][by_id_a], rtol=0, atol=1e-4)  # rounding
        assert not np.array_equal(a["velocity"][by_id_a], b["velocity"][by_id_b])


def test_resume_takes_up_the_table_schedule_chosen_at_the_last_frame(tmp_path, monkeypatch):
    """The GPU backend fits its neighbour search to the flow at every frame (Backend.start_interval): with
    keep_table_below 0.036 R and a frame every 10 steps, the meeting blocks' fastest particle steps 0.0356 R at
    the frame of step 30 (the table kept for two steps) and 0.0389 R at step 34, as they meet; from the frame
    of step 40 on (0.0465 R) the table is built every step, and the summary counts both. A stop asked at step
    34, where the table is built, comes at once; the resumed run takes up the schedule its checkpoint records
    and equals the uninterrupted run bit for bit. The control: choosing from its own state at step 34 (every
    step), it differs."""
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    from backends.cupy.emulate import compiler, emulated_backend
    from sph.config import load_case

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    backend_of = lambda: emulated_backend("float32", keep_table_below=0.036)  # noqa: E731
    meeting = [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.04, 0.04, 0.05], "velocity": [1.0, 1.0, 0.0]},
               {"shape": "box", "min": [0.06, 0.06, 0.0], "max": [0.1, 0.1, 0.05], "velocity": [-1.0, -1.0, 0.0]}]
    case = load_case(write_case(tmp_path / "tiny.toml", {"body": meeting, "time": {"end": 0.03},  # 60 steps
                                                         "output": {"interval": 0.005}}))
    straight = tmp_path / "straight"
    summary = run_case(case, backend_of(), straight, progress=False)
    assert summary["steps_by_table_schedule"] == {"built every 2 steps": 40, "built every step": 20}
    from sph.run import summary_text

    assert "cell table built every step for 20 steps, built every 2 steps for 40 steps" in summary_text(summary)

    def stop_and_resume(folder, forget_schedule=False):
        backend = StopAtStep(backend_of(), 34, None)
        with pytest.raises(RunInterrupted) as caught:
            run_case(case, backend, folder, progress=False, stop=backend.stop)
        resumed_case, resumed_from = load_resume(folder)
        assert resumed_from.step == 34 and "at step 34" in str(caught.value)
        assert resumed_from.search_settings == {"table_schedule": 2}
        if forget_schedule:  # as a checkpoint without the schedule would resume
            resumed_from = dataclasses.replace(resumed_from, search_settings={})
        run_case(resumed_case, backend_of(), folder, progress=False, resume=resumed_from)

    stop_and_resume(tmp_path / "stopped")
    assert_same_runs(straight, tmp_path / "stopped")
    stop_and_resume(tmp_path / "forgot", forget_schedule=True)
    with pytest.raises(AssertionError):
        assert_same_runs(straight, tmp_path / "forgot")


def test_resume_from_rows_in_another_order_would_differ(tmp_path, monkeypatch):
    """The control of the test above: the same state with its rows in another order (what a checkpoint
    that did not keep the backend's order would restore) sums neighbours in another order and rounds
    differently, so the bit-for-bit comparison can fail."""
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    from sph.config import load_case

    case = load_case(write_case(tmp_path / "tiny.toml"))
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    run_case(case, ReorderingBackend("float64"), straight, progress=False)
    backend = StopAtStep(ReorderingBackend("float64"), 17, None)
    with pytest.raises(RunInterrupted):
        run_case(case, backend, stopped, progress=False, stop=backend.stop)
    resumed_case, checkpoint = load_resume(stopped)
    rows = np.random.default_rng(0).permutation(checkpoint.state.count)
    shuffled = Checkpoint(**{**checkpoint.__dict__, "state": checkpoint.state.map_arrays(lambda a: a[rows])})
    run_case(resumed_case, ReorderingBackend("float64"), stopped, progress=False, resume=shuffled)
    with pytest.raises(AssertionError):
        assert_same_runs(straight, stopped)


def test_resume_through_the_command_line_reaches_the_original_end(tmp_path, capsys):
    case_file = write_case(tmp_path / "tiny.toml")
    run = tmp_path / "run"
    assert cli.main(["run", str(case_file), "--out", str(run), "--backend", "numpy", "--steps", "12",
                     "--no-progress"]) == 0
    assert cli.main(["run", "--resume", str(run)]) == 0
    assert "is complete" in capsys.readouterr().out
    assert cli.main(["run", "--resume", str(run), "--t-end", "0.01", "--no-progress"]) == 0  # 20 steps in all
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["steps"], summary["resumed_from_step"]) == (20, 12)
    times = [t for _, t in read_series(run)]
    np.testing.assert_allclose(times, [0.0, 0.0025, 0.005, 0.006, 0.0075, 0.01])  # the first run's end stays


def test_second_ctrl_c_stops_at_once_and_leaves_valid_files(tmp_path):
    from sph.config import load_case

    case = load_case(write_case(tmp_path / "tiny.toml"))

    class TwoSignals(StopAtStep):
        def repeat(self, stages, steps):
            for _ in range(steps):
                stages()
                self.taken += 1
                if self.taken in (self.step, self.step + 1):
                    os.kill(os.getpid(), signal.SIGINT)

    backend = TwoSignals(NumpyBackend(), 12, signal.SIGINT)
    with pytest.raises(RunInterrupted, match="at once"):
        run_case(case, backend, tmp_path / "run", progress=False, stop=backend.stop)
    entries = read_series(tmp_path / "run")
    assert len(entries) >= 1
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "interrupted"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


# ----------------------------------------------------------------------------------------------------------
# Real signals from outside, to the command line.


def _wait_for_frames(run: Path, count: int, process: subprocess.Popen, timeout: float = 60.0) -> None:
    series = run / "particles.vtu.series"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"the run ended before it was signalled: {process.communicate()}")
        try:
            if len(json.loads(series.read_text())["files"]) >= count:
                return
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass  # not written yet (it is replaced atomically, so never half-written)
        time.sleep(0.02)
    pytest.fail("no frames appeared")


@pytest.mark.parametrize("backend, signal_number, resume", [
    ("numpy", signal.SIGINT, False),
    ("numpy", signal.SIGTERM, True),
    pytest.param("cupy", signal.SIGINT, True, marks=pytest.mark.gpu),  # float32, graphs, the kept cell table
], ids=["SIGINT", "SIGTERM", "gpu-SIGINT"])
def test_signal_to_sph_run_writes_final_frame_and_checkpoint(tmp_path, backend, signal_number, resume):
    if backend == "cupy":
        gpu_backend("float32")  # skips without a GPU
    case_file = write_case(tmp_path / "tiny.toml", {"output": {"interval": 0.005, "checkpoint_every": 1000}})
    run = tmp_path / "run"
    # Long enough to be signalled after its third frame: about a second of stepping on NumPy; on the GPU the
    # frames (one every 10 steps) set the pace.
    steps = "1200" if backend == "numpy" else "20000"
    command = [sys.executable, "-m", "sph", "run", str(case_file), "--backend", backend, "--out", str(run),
               "--steps", steps, "--no-progress"]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_frames(run, 3, process)
    process.send_signal(signal_number)
    out, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal_number, err
    name = signal.Signals(signal_number).name
    assert f"sph run: error: stopped by {name} at step" in err and "Traceback" not in err
    assert f"sph run --resume {run}" in err
    entries = read_series(run)
    checkpoint = read_checkpoint(run / "checkpoint.npz")  # written although checkpoint_every was not reached
    assert entries[-1][1] == pytest.approx(checkpoint.time)
    assert json.loads((run / "summary.json").read_text())["status"] == "interrupted"
    if not resume:
        return
    # The resumed run reaches the original end and equals a run that was never stopped; on the GPU, so do two
    # runs that were never stopped.
    resumed = subprocess.run([sys.executable, "-m", "sph", "run", "--resume", str(run), "--no-progress"],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    straight = tmp_path / "straight"
    assert cli.main(["run", str(case_file), "--backend", backend, "--out", str(straight), "--steps", steps,
                     "--no-progress"]) == 0
    assert_same_runs(straight, run)
    if backend == "cupy":
        again = tmp_path / "again"
        assert cli.main(["run", str(case_file), "--backend", backend, "--out", str(again), "--steps", steps,
                         "--no-progress"]) == 0
        assert_same_runs(straight, again)


# ----------------------------------------------------------------------------------------------------------
# Blow-ups.


def test_blow_up_names_step_time_and_particles_and_keeps_the_last_good_state(tmp_path, capsys):
    """dt ten times the Courant limit (allowed explicitly): the block explodes within a few steps.

    The paper's forms (Mueller's pressure force, unclamped EOS) make the explosion fast and sure."""
    case_file = write_case(tmp_path / "blow.toml", {"time": {"dt": 0.005, "end": 0.5,
                                                             "ignore_stability_limits": True},
                                                    "fluid": {"pressure_force": "muller",
                                                              "negative_pressure": "keep"},
                                                    "output": {"interval": 0.005}})
    run = tmp_path / "run"
    code = cli.main(["run", str(case_file), "--backend", "numpy", "--out", str(run), "--no-progress"])
    err = capsys.readouterr().err
    assert code == SimulationDiverged.exit_code == 3
    assert err.count("\n") == 1 and err.startswith("sph run: error: the simulation blew up between step ")
    assert "(t = " in err and " of 125 particles " in err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "diverged" and "blew up" in summary["error"]
    entries = read_series(run)
    last_name, last_time = entries[-1]
    assert f"the last good frame {last_name} (t = {last_time:.6g} s)" in err
    checkpoint = read_checkpoint(run / "checkpoint.npz")
    assert checkpoint.time == pytest.approx(last_time) and len(checkpoint.frames) == len(entries)
    assert np.all(np.isfinite(checkpoint.state.position)) and np.all(np.isfinite(checkpoint.state.velocity))
    frame = meshio.read(run / last_name)
    assert np.all(np.isfinite(frame.points))
    assert summary["steps"] > checkpoint.step  # it went on past the good state, and stopped


# ----------------------------------------------------------------------------------------------------------
# Device memory, estimated before allocating.


def test_device_memory_estimate_and_check():
    grid = Grid.for_domain((0, 0, 0), (1, 1, 1), 0.01)  # 10^6 cells
    one = estimate_device_bytes(10**6, grid)
    two = estimate_device_bytes(2 * 10**6, grid)
    assert two - one == pytest.approx(1.25 * 10**6 * bytes_per_particle("float32"), rel=1e-9)
    assert estimate_device_bytes(10**6, grid, "float64") > one
    # At least the state twice over (11 floats and an int32 id per particle, and a reordering copy).
    assert bytes_per_particle("float32") >= 2 * (11 * 4 + 4)
    assert check_device_memory(10**6, grid, free_bytes=80 * 2**30) == one
    # A backend whose tables hold other than the grid's cells (the GPU's fluid grid) says how many.
    assert estimate_device_bytes(10**6, grid, cells=4 * 10**6) - one == pytest.approx(1.25 * 3 * 10**6 * 16, rel=1e-9)
    with pytest.raises(DeviceMemoryError, match=r"1,000,000 particles .* need about 0\.\d\d GiB .* only 0\.10 GiB"):
        check_device_memory(10**6, grid, free_bytes=int(0.1 * 2**30))


def test_run_refuses_a_case_too_large_for_the_device_before_allocating(tmp_path, monkeypatch, capsys):
    class SmallGpu(NumpyBackend):
        def fit_memory(self, count, grid, boundary, params=None):
            check_device_memory(count, grid, free_bytes=2**20, dtype=self.dtype)  # 1 MiB free
            return []

        def allocate(self, *args):
            raise AssertionError("allocated although the particles cannot fit")

    import sph.commands.run as command

    monkeypatch.setattr(command, "get_backend", lambda name, dtype: SmallGpu())
    code = cli.main(["run", str(write_case(tmp_path / "tiny.toml")), "--out", str(tmp_path / "run"),
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("sph run: error: 125 particles on a grid of 125 cells need about ")
    assert "only 0.00 GiB is free" in err and "Traceback" not in err
    assert not list((tmp_path / "run").glob("*.vtu"))


def test_run_drops_the_pair_list_when_only_that_fits(tmp_path):
    """The GPU backend's pair list trades memory for speed: a run that fits the device only without it runs
    without it (a note in summary.json says so) instead of being refused, with the same results as a run
    that kept the list; with less memory still, the plain refusal."""
    from backends.cupy import CupyBackend
    from backends.cupy.emulate import EmulatedDevice, compiler
    from backends.memory import estimate_device_bytes
    from sph.config import load_case
    from sph.seeding import seed_particles

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    case = load_case(write_case(tmp_path / "tiny.toml"))
    grid = Grid.for_domain(case.domain.min, case.domain.max, case.fluid.support_radius)
    count = seed_particles(case).count

    class Device(EmulatedDevice):
        def __init__(self, free):
            super().__init__()
            self.free = free

        def free_bytes(self):
            return self.free

    from backends.cupy.backend import CELL_INDEX_BYTES
    from sph.model import Parameters

    probe = CupyBackend("float64", device=EmulatedDevice())
    cells = probe._cell_table_size(count, grid)
    # run_case's check: the backend's own layout for the case's formulation (backends/memory.py)
    layout = {"per_particle": probe.planned_bytes_per_particle(Parameters.from_case(case)),
              "cell_bytes": CELL_INDEX_BYTES}
    without = estimate_device_bytes(count, grid, "float64", cells, **layout)
    assert estimate_device_bytes(count, grid, "float64", cells, probe._extra_bytes_per_particle(), **layout) > without
    summaries = []
    for name, free in (("roomy", 2**40), ("tight", without)):
        backend = CupyBackend("float64", device=Device(free))
        summaries.append(run_case(case, backend, tmp_path / name, steps=3, progress=False))
        assert (backend.pair_list == 0) == (name == "tight")
    assert summaries[0]["notes"] == [] and summaries[0]["backend_options"]["pair_list"] > 0
    assert summaries[0]["pair_list"]["overflowed_fraction"] == 0.0  # ~27 neighbours fit 36 entries
    assert "pair list" in summaries[1]["notes"][0] and summaries[1]["backend_options"]["pair_list"] == 0
    assert summaries[1]["pair_list"] is None
    assert_same_runs(tmp_path / "roomy", tmp_path / "tight")
    # A list too short for anyone: every particle walks, and the summary says so.
    small = run_case(case, CupyBackend("float64", device=Device(2**40), pair_list=4), tmp_path / "small",
                     steps=3, progress=False)
    assert small["pair_list"] == {"entries": 4, "overflowed_fraction": 1.0}
    assert_same_runs(tmp_path / "roomy", tmp_path / "small")
    with pytest.raises(DeviceMemoryError):
        run_case(case, CupyBackend("float64", device=Device(without - 1)), tmp_path / "refused", steps=3,
                 progress=False)


@pytest.mark.gpu
def test_two_gpu_runs_of_the_shipped_terrain_case_are_identical(tmp_path, cases_dir):
    """The GPU backend sums in a fixed order without atomics in the physics: the same case run twice gives the
    same frames bit for bit (the paper's scene, through its splash, where the kept cell table switches)."""
    from sph.config import load_case

    case = load_case(cases_dir / "sphere_on_terrain.toml", overrides={"output.interval": 0.01})
    runs = []
    for name in ("first", "second"):
        summary = run_case(case, gpu_backend("float32"), tmp_path / name, t_end=0.3, progress=False)
        assert summary["status"] == "completed"
        runs.append(tmp_path / name)
    assert_same_runs(*runs)


def test_resume_of_a_terrain_case_finds_its_images_and_matches(tmp_path, monkeypatch):
    """The run folder's case copy names its height map relative to the original case's folder."""
    from PIL import Image

    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    (tmp_path / "cases" / "maps").mkdir(parents=True)
    ramp = np.linspace(0.0, 0.3 * 65535, 16)[None, :] * np.ones((16, 1))
    Image.fromarray(ramp.astype(np.uint16)).save(tmp_path / "cases" / "maps" / "ramp.png")
    case_file = write_case(tmp_path / "cases" / "ramp.toml", {
        "body": [{"shape": "box", "min": [0.02, 0.02, 0.0], "max": [0.07, 0.07, 0.05]}],  # partly in the ramp
        "terrain": {"height_map": "maps/ramp.png", "extent": [0.1, 0.1], "height_range": [0.0, 0.05]}})
    from sph.config import load_case

    case = load_case(case_file)
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    run_case(case, NumpyBackend(), straight, steps=30, progress=False)
    no_terrain = tmp_path / "no_terrain"  # the terrain takes part: without it the run differs
    flat = load_case(write_case(tmp_path / "cases" / "flat.toml", {
        "body": [{"shape": "box", "min": [0.02, 0.02, 0.0], "max": [0.07, 0.07, 0.05]}]}))
    run_case(flat, NumpyBackend(), no_terrain, steps=30, progress=False)
    with pytest.raises(AssertionError):
        assert_same_runs(straight, no_terrain)
    backend = StopAtStep(NumpyBackend(), 13, None)
    with pytest.raises(RunInterrupted):
        run_case(case, backend, stopped, steps=30, progress=False, stop=backend.stop)
    resumed_case, checkpoint = load_resume(stopped)
    assert resumed_case.terrain.height_map == (tmp_path / "cases" / "maps" / "ramp.png").resolve()
    run_case(resumed_case, NumpyBackend(), stopped, progress=False, resume=checkpoint)
    assert (stopped / "terrain.vts").is_file()
    assert_same_runs(straight, stopped)


def test_a_disk_that_fills_up_mid_run_gives_one_message_and_a_consistent_folder(tmp_path, monkeypatch, capsys):
    """Frame 4 cannot be written (ENOSPC): the run stops with one message; the index lists frames 0-3 only,
    and no checkpoint lists a frame that is missing."""
    import errno

    import sph.io.writer as run_module

    real_write_frame = run_module.write_frame

    def failing_write_frame(path, state, fields):
        if path.name == "particles_00004.vtu":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_write_frame(path, state, fields)

    monkeypatch.setattr(run_module, "write_frame", failing_write_frame)
    run = tmp_path / "run"
    code = cli.main(["run", str(write_case(tmp_path / "tiny.toml")), "--backend", "numpy", "--out", str(run),
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith(f"sph run: error: cannot write particles_00004.vtu in {run}: No space left on device")
    assert [name for name, _ in read_series(run)] == [f"particles_{i:05d}.vtu" for i in range(4)]
    checkpoint = read_checkpoint(run / "checkpoint.npz")  # the one after frame 3 (checkpoint_every = 3)
    assert checkpoint.step == 15 and len(checkpoint.frames) == 4
    assert json.loads((run / "summary.json").read_text())["status"] == "failed"
