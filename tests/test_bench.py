"""sph bench: the scaled case, the records and their fields, the real-time interpolation, the plot."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backends.numpy_ref import NumpyBackend
from sph.bench import format_table, measure, parse_counts, real_time_counts, scaled_case
from sph.cli import main
from sph.config import load_case
from sph.errors import SphError
from sph.seeding import seed_particles

FIELDS = ("particles", "steps_per_second", "ns_per_particle_step", "mean_neighbours", "bytes_per_particle",
          "device")


@pytest.mark.parametrize("name", ["sphere_on_terrain.toml", "sphere_in_box.toml"])
@pytest.mark.parametrize("count", [2_000, 30_000])
def test_scaled_case_keeps_spacing_and_support_radius(cases_dir, name, count):
    case = load_case(cases_dir / name)
    scaled = scaled_case(case, count)
    assert scaled.spacing == case.spacing
    assert scaled.fluid.support_radius == case.fluid.support_radius
    n = seed_particles(scaled).count
    assert abs(n - count) < 0.05 * count  # a lattice sphere of radius s (3N/4pi)^(1/3) holds ~N points
    body = scaled.bodies[0]
    factor = body.radius / case.bodies[0].radius
    lower, upper = np.array(scaled.domain.min), np.array(scaled.domain.max)
    np.testing.assert_allclose(upper - lower, factor * (np.array(case.domain.max) - np.array(case.domain.min)))
    assert np.all(np.array(body.center) - body.radius >= lower) and np.all(np.array(body.center) + body.radius <= upper)
    if case.terrain is not None:
        np.testing.assert_allclose(scaled.terrain.extent, factor * np.array(case.terrain.extent))
        np.testing.assert_allclose(np.diff(scaled.terrain.height_range), factor * np.diff(case.terrain.height_range))


def test_measure_on_numpy_has_the_issue_fields(cases_dir):
    record = measure(load_case(cases_dir / "sphere_in_box.toml"), NumpyBackend("float32"), 400, seconds=0.05,
                     stage_seconds=0.02)
    for field in FIELDS:
        assert field in record
    assert record["steps_per_second"] > 0 and record["window_steps"] >= 4 and record["windows_timed"] >= 3
    assert record["ns_per_particle_step"] == pytest.approx(1e9 / record["steps_per_second"] / record["particles"])
    assert 10 < record["mean_neighbours"] < 30  # a lattice at Table 2's R: 26 inside, fewer at the surface
    assert record["bytes_per_particle"] > 48  # at least the state in float32
    assert set(record["stage_ms"]) == {"build_grid", "density_pressure", "forces_and_move"}


def test_measure_times_the_gpu_backends_kernels_one_by_one(cases_dir):
    """On the GPU backend (here its CPU emulation) the record also times each kernel of the directly launched
    stages: every kernel of the step appears, and their times add up to the stages'."""
    from backends.cupy.emulate import compiler, emulated_backend

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    backend = emulated_backend("float32")
    record = measure(load_case(cases_dir / "sphere_on_terrain.toml"), backend, 2_000, seconds=0.05,
                     stage_seconds=0.05)
    kernels = record["kernel_ms"]
    moving = {"forces_move"}  # forces, integrate and collisions in one kernel
    assert {"bounding_box", "fit_grid", "clear_table", "hash_count", "scan_tiles", "scatter_to_cells",
            "reorder_by_cell", "density_pressure"} | moving == set(kernels) - {"scan_tile_sums", "scan_tile_offsets"}
    assert all(ms >= 0 for ms in kernels.values())
    assert sum(kernels.values()) == pytest.approx(sum(record["stage_ms"].values()), rel=0.05)
    assert kernels["density_pressure"] <= record["stage_ms"]["density_pressure"] * (1 + 1e-9)
    assert backend._launch_observer is None  # the bench stops observing
    assert "kernel ms at" in format_table([record])


def test_measure_fits_the_gpu_backends_table_schedule_to_the_flow(cases_dir):
    """The windows run with the cell-table schedule that the flow at their start chooses, as sph run's frames
    do (Backend.start_interval), and the record says which: kept for rebuild_every steps below
    keep_table_below R per step, built every step above."""
    from backends.cupy.emulate import compiler, emulated_backend

    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    case = load_case(cases_dir / "sphere_on_terrain.toml")
    schedules = {}
    for below in (1e-6, 1.0):
        backend = emulated_backend("float32", keep_table_below=below)
        record = measure(case, backend, 2_000, seconds=0.02, stage_seconds=0.01)
        assert 1e-6 < record["max_step_over_radius"] < 1.0
        schedules[below] = record["search_settings"]["table_schedule"]
        assert record["window_steps"] % backend.step_period == 0
    assert schedules == {1e-6: 1, 1.0: 2}
    # The drop up to the windows runs on the backend's own schedule, whatever an earlier record chose: two
    # records of one backend see the same state.
    backend = emulated_backend("float32", keep_table_below=1e-6)
    first, second = (measure(case, backend, 2_000, seconds=0.02, stage_seconds=0.01, start_step=30)
                     for _ in range(2))
    assert first["max_step_over_radius"] == second["max_step_over_radius"]


@pytest.mark.parametrize("radius", [0.05, 0.0931, 0.2])
def test_lattice_sphere_is_the_seeded_sphere(cases_dir, radius):
    """The bench's column-by-column sphere holds the points of sph.seeding's (to rounding at the boundary)."""
    from sph.bench import lattice_sphere
    from sph.seeding import _sphere_lattice

    centre, spacing = (0.3, 0.2, 0.25), 0.00928
    fast, full = lattice_sphere(centre, radius, spacing), _sphere_lattice(centre, radius, spacing)
    assert abs(len(fast) - len(full)) <= 1e-4 * len(full) + 2
    key = lambda p: set(map(tuple, np.round((p - centre) / spacing).astype(int).tolist()))  # noqa: E731
    assert len(key(fast) ^ key(full)) <= 1e-4 * len(full) + 2
    assert len(key(fast)) == len(fast)  # no point twice


def test_measure_from_a_later_step_times_that_state(cases_dir, monkeypatch, capsys):
    """start_step: the windows start that many steps into the drop (stepped, untimed, before the warm-up), and
    the record says so. A negative step is one clear error."""
    import sph.bench as bench

    case = load_case(cases_dir / "sphere_on_terrain.toml")
    saved_at = []
    snapshot = bench._snapshot
    monkeypatch.setattr(bench, "_snapshot", lambda solver: (saved_at.append(solver.state.step), snapshot(solver))[1])
    later = measure(case, NumpyBackend("float32"), 400, seconds=0.02, stage_seconds=0.01, start_step=6)
    start = measure(case, NumpyBackend("float32"), 400, seconds=0.02, stage_seconds=0.01)
    assert later["start_step"] == 6 and start["start_step"] == 0
    assert saved_at == [6 + 4, 0 + 4]  # the windows' saved state: the start step, then the 4 warm-up steps
    # The fastest particle's step in support radii at the windows' start, against the same drop stepped here.
    from sph.bench import initial_state
    from sph.solver import Solver

    scaled = scaled_case(case, 400)
    for record, steps in ((start, 4), (later, 10)):
        solver = Solver(scaled, NumpyBackend("float32"), state=initial_state(scaled))
        solver.advance(steps)
        speed = np.sqrt((np.asarray(solver.state.velocity, dtype=np.float64) ** 2).sum(axis=1)).max()
        assert record["max_step_over_radius"] == pytest.approx(
            speed * scaled.time.dt / scaled.fluid.support_radius, rel=1e-5)
    assert later["max_step_over_radius"] > start["max_step_over_radius"] > 0
    assert main(["bench", "--backend", "numpy", "--particles", "400", "--start-step", "-1"]) != 0
    assert "--start-step must be 0 or more steps" in capsys.readouterr().err


def test_real_time_interpolation():
    records = [{"particles": n, "steps_per_second": 3e6 / n} for n in (1e3, 1e4, 1e5, 1e6)]  # rate ~ 1/N
    result = real_time_counts(records)
    assert result["30"]["particles"] == pytest.approx(1e5, rel=1e-6)
    assert result["60"]["particles"] == pytest.approx(5e4, rel=1e-6)
    assert "interpolated" in result["30"]["how"]
    fast = real_time_counts([{"particles": 10, "steps_per_second": 1e4}])
    assert fast["30"]["particles"] == 10 and "at least" in fast["30"]["how"]
    slow = real_time_counts([{"particles": 10, "steps_per_second": 1.0}])
    assert slow["30"]["particles"] is None


def test_parse_counts():
    assert parse_counts("1e4, 1.6e7,300") == [10_000, 16_000_000, 300]
    for bad in ("", "1e4,x", "-5", "nan"):
        with pytest.raises(SphError):
            parse_counts(bad)


def test_bench_command_writes_json_and_plot(tmp_path, capsys, cases_dir):
    out, picture = tmp_path / "bench.json", tmp_path / "bench.png"
    arguments = ["bench", "--backend", "numpy", "--particles", "300,900", "--seconds", "0.05",
                 "--case", str(cases_dir / "sphere_in_box.toml"), "--json", str(out)]
    try:
        import matplotlib  # noqa: F401

        arguments += ["--plot", str(picture)]
    except ImportError:
        picture = None
    assert main(arguments) == 0
    result = json.loads(out.read_text())
    assert [r["requested_particles"] for r in result["records"]] == [300, 900]
    for record in result["records"]:
        assert all(field in record for field in FIELDS)
        assert math.isfinite(record["steps_per_second"])
    assert set(result["real_time"]) == {"30", "60"}
    if picture is not None:
        assert picture.stat().st_size > 10_000
    assert "steps/s" in capsys.readouterr().out


def test_bench_on_the_gpu(gpu, cases_dir):
    from backends.cupy import CupyBackend

    backend = CupyBackend("float32")
    record = measure(load_case(cases_dir / "sphere_on_terrain.toml"), backend, 20_000,
                     seconds=0.2, stage_seconds=0.05)
    assert record["timing"].startswith("CUDA events")
    assert 15 < record["mean_neighbours"] < 30
    assert record["bytes_per_particle"] < 200 + backend._extra_bytes_per_particle()


def test_candidate_count_tool_on_a_lattice():
    """tools/count_candidates.py on a cubic lattice of spacing s with R = 1.74 s (the paper's ratio): every
    neighbour is among both loops' candidates (the tool asserts it), and the fluid grid's pruned rows examine
    far fewer candidates than the 27 cells of R, as docs/performance.md says."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "count_candidates.py"
    spec = importlib.util.spec_from_file_location("count_candidates", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    s = 0.01
    axis = np.arange(20) * s + 0.05
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    x += np.random.default_rng(0).normal(scale=0.05 * s, size=x.shape)
    counts = tool.count(x, 1.74 * s, (0.0, 0.0, 0.0), (0.3, 0.3, 0.3))
    inner = np.all((x > 0.05 + 2 * s) & (x < 0.05 + 17 * s), axis=1)
    assert counts["neighbours"][inner].mean() == pytest.approx(4 / 3 * np.pi * 1.74**3, rel=0.1)
    assert counts["fluid_grid"][inner].mean() < 0.5 * counts["in_27_cells"][inner].mean()


def test_drop_profile_tool_prints_the_fastest_step(capsys):
    """tools/drop_profile.py: the fastest particle's step in support radii along the bench's drop, each line
    against the same drop stepped here."""
    import importlib.util
    from pathlib import Path

    from sph.bench import default_case_path, initial_state
    from sph.solver import Solver, max_step_over_radius

    path = Path(__file__).resolve().parent.parent / "tools" / "drop_profile.py"
    spec = importlib.util.spec_from_file_location("drop_profile", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    tool.main(["400", "--end", "10", "--every", "5"])
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    assert [int(row[0]) for row in rows] == [0, 5, 10]
    case = scaled_case(load_case(default_case_path()), 400)
    solver = Solver(case, NumpyBackend("float32"), state=initial_state(case))
    for row in rows:
        solver.advance(int(row[0]) - solver.state.step)
        assert float(row[2]) == pytest.approx(max_step_over_radius(solver.state, solver.params), abs=1e-4)
    assert float(rows[-1][2]) > float(rows[0][2]) == 0.0  # from rest


def test_every_gpu_backend_option_can_be_given_to_the_bench():
    """`sph bench --option NAME=VALUE` takes each of CupyBackend's keyword options (read from its signature,
    so a new option cannot be forgotten), with the value's type, and refuses anything else with one message
    naming the options."""
    import inspect

    from backends.cupy.backend import CupyBackend
    from sph.commands.bench import NUMBERS, SWITCHES, _options

    keywords = {name for name, p in inspect.signature(CupyBackend.__init__).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY and name != "device"}
    assert keywords == set(SWITCHES) | set(NUMBERS)
    assert {"graphs", "fast_math"} <= set(SWITCHES) and {"pair_list", "rebuild_every", "keep_table_below"} <= set(NUMBERS)
    assert _options(["fast_math=1", "pair_list=0", "table_cells=3.5", "graphs=0"]) == {
        "fast_math": True, "pair_list": 0, "table_cells": 3.5, "graphs": False}
    for bad in ("fast_math=2", "no_such_option=1", "pair_list=many", "fused_move=1", "block"):
        with pytest.raises(SphError, match="expected NAME=0 or NAME=1 .* fast_math.* NAME=NUMBER .* pair_list"):
            _options([bad])


def test_run_bench_sets_case_keys_before_scaling(cases_dir):
    """`sph bench --set KEY=VALUE`: the case is changed before it is scaled, and the result records how."""
    from sph.bench import run_bench

    case = cases_dir / "sphere_in_box.toml"
    plain = run_bench(NumpyBackend("float32"), [400], case, seconds=0.02)
    changed = run_bench(NumpyBackend("float32"), [400], case, seconds=0.02,
                        overrides={"fluid.support_radius": 0.02})
    assert plain["overrides"] == {} and changed["overrides"] == {"fluid.support_radius": 0.02}
    assert changed["records"][0]["support_radius"] == pytest.approx(0.02)
    assert plain["records"][0]["support_radius"] == pytest.approx(0.0161527)
    assert changed["records"][0]["mean_neighbours"] > plain["records"][0]["mean_neighbours"]
