"""Validation: post-processing checked on synthetic frames with known answers, then small versions of the
dam break and the hydrostatic tank run on the NumPy backend and held to bounds that a broken solver misses.

docs/validation.md has the full-resolution numbers; these are the CI-sized versions (seconds each).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from backends import get_backend
from sph.cli import main as cli_main
from sph.config import load_case
from sph.io.series import SeriesIndex
from sph.io.vtk import write_frame
from sph.run import run_case
from sph.state import ParticleState
from sph.validate import (
    DamBreakGeometry, TankGeometry, boundary_lattice, free_surface, open_run, surge_front, validate_dam_break,
    validate_hydrostatic, with_variants,
)

REPO = Path(__file__).resolve().parent.parent
A = 0.05715  # m, the dam-break column width


def lattice(lower, upper, s):
    axes = [np.arange(lower[k] + 0.5 * s, upper[k], s) for k in range(3)]
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


def write_run(folder: Path, case_file: Path, frames):
    """A run folder as 'sph run' writes it: case.toml, frames and the series index.
    ``frames`` yields (time, position, velocity, density, pressure)."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(case_file, folder / "case.toml")
    index = SeriesIndex(folder, "particles")
    for k, (time, x, v, rho, p) in enumerate(frames):
        state = ParticleState.at_rest(x, v, 1000.0)
        state.density[:] = rho
        state.pressure[:] = p
        state.time = time
        name = f"particles_{k:05d}.vtu"
        write_frame(folder / name, state, ("velocity", "density", "pressure", "id"))
        index.add(name, time)
    return folder


# ---------------------------------------------------------------------------------------------------------
# Post-processing on synthetic frames.


def test_surge_front_quantile_ignores_a_few_strays():
    """A slab 0..0.2 m long on the floor plus three particles thrown 10 cm ahead along the floor: the 0.99
    quantile stays on the slab's leading row, the maximum follows the strays."""
    s = 0.004
    slab = lattice((0.0, 0.0, 0.0), (0.2, 0.02, 0.008), s)          # 2 rows high, 5 deep
    strays = np.array([[0.30, 0.01, 0.002], [0.31, 0.01, 0.002], [0.29, 0.01, 0.001]])
    airborne = np.array([[0.5, 0.01, 0.05]])                           # above the band: never counted
    x = np.concatenate([slab, strays, airborne])
    front, x_max, n = surge_front(x, floor=0.0, band=2 * s, quantile=0.99)
    assert n == len(slab) + 3
    assert 0.2 - 2 * s < front <= 0.2
    assert x_max == pytest.approx(0.31)
    # With the maximum as the "front", the strays would have moved it 11 cm.
    assert surge_front(x, 0.0, 2 * s, 1.0)[0] == pytest.approx(0.31)
    assert math.isnan(surge_front(x[-1:], 0.0, 2 * s, 0.99)[0])


def test_ritter_front_in_dimensionless_form():
    """Ritter's dry-bed front x = a + 2 sqrt(g H0) t: Z = 1 + 2T for H0 = 2a; 1 + sqrt(2) T for H0 = a."""
    T = np.array([0.0, 0.5, 1.0, 3.0])
    tall = DamBreakGeometry(width=A, height=2 * A, back_wall=0.0, floor=0.0, gravity=9.81, spacing=A / 20)
    np.testing.assert_allclose(tall.ritter_front(T), 1.0 + 2.0 * T, rtol=1e-12)
    square = dataclasses.replace(tall, height=A)
    np.testing.assert_allclose(square.ritter_front(T), 1.0 + math.sqrt(2.0) * T, rtol=1e-12)
    # The time unit: T = t sqrt(2g/a).
    assert tall.time_unit == pytest.approx(math.sqrt(A / (2 * 9.81)))


def test_dam_break_validation_recovers_a_known_front(tmp_path):
    """Frames of a slab whose leading edge moves at a known speed u from x = a: the command reports
    dZ/dT = u sqrt(a/2g)/a and Z(T) on the line, and writes the table and the summary."""
    case_file = REPO / "cases" / "dam_break.toml"
    case = load_case(case_file)
    s = case.spacing
    unit = math.sqrt(A / (2 * 9.81))
    u = 1.3  # m/s
    frames = []
    for t in np.linspace(0.0, 0.15, 16):
        edge = A + u * t
        along = np.linspace(0.5 * s, edge - 0.5 * s, round(edge / s))   # leading particle s/2 behind the edge
        x = np.stack([g.ravel() for g in np.meshgrid(along, [0.005, 0.015], [0.5 * s, 1.5 * s, 2.5 * s],
                                                     indexing="ij")], axis=1)
        frames.append((t, x, np.zeros_like(x), np.full(len(x), 1000.0), np.zeros(len(x))))
    run_dir = write_run(tmp_path / "run", case_file, frames)
    assert cli_main(["validate", "dam-break", str(run_dir), "--no-plot", "--quantile", "1.0"]) == 0
    summary = json.loads((run_dir / "validation" / "dam_break_summary.json").read_text())
    assert summary["front_speed_dZ_dT_for_T_ge_1"] == pytest.approx(u * unit / A, rel=0.02)
    T2 = 2.0
    assert summary["Z_at_T"]["2"] == pytest.approx(1.0 + u * T2 * unit / A, abs=0.01)
    assert summary["Z_at_T"]["0.5"] == pytest.approx(1.0 + u * 0.5 * unit / A, abs=0.01)
    assert summary["below_ritter_bound"] is True
    table = (run_dir / "validation" / "dam_break_front.csv").read_text().splitlines()
    assert table[0].split(",")[:4] == ["t_s", "T", "x_front_m", "Z"] and len(table) == 17


def exact_column(case, scale=1.0, jitter=0.0, seed=0):
    """A tank lattice holding the exact hydrostatic pressure (times ``scale``) and the EOS density."""
    g = TankGeometry.from_case(case)
    x = lattice(g.lower, (g.upper[0], g.upper[1], g.water_height), g.spacing)
    rng = np.random.default_rng(seed)
    p_noise = rng.normal(scale=jitter, size=len(x))
    surface = g.water_height
    depth = surface - x[:, 2]
    return x, g.density_exact(depth), scale * g.pressure_exact(depth) + p_noise


@pytest.mark.parametrize("scale", [1.0, 0.8])
def test_hydrostatic_validation_measures_the_pressure_slope(tmp_path, scale):
    """On a lattice carrying P = scale * k rho0 (exp(g d/k) - 1) and the EOS density, the reported slope is
    scale * rho0 g (within the 0.5 % by which the exact profile bends), the density error is zero, the
    surface is the top row + s/2 and does not drift, and the decaying kinetic energy is reported."""
    case_file = REPO / "cases" / "hydrostatic.toml"
    case = load_case(case_file)
    x, rho, p = exact_column(case, scale=scale, jitter=2.0)
    frames = []
    for k, t in enumerate(np.linspace(0.0, 1.0, 9)):
        v = np.zeros_like(x)
        v[:, 2] = 0.01 * math.exp(-5.0 * t)            # a decaying settling motion
        frames.append((t, x, v, rho, p))
    run = open_run(write_run(tmp_path / "run", case_file, frames))
    s = validate_hydrostatic(run).summary
    assert s["pressure_slope_over_rho0_g"] == pytest.approx(scale, rel=0.01)
    if scale == 1.0:
        assert abs(s["pressure_error_mean_over_rho0gH"]) < 0.005
        assert s["pressure_error_max_bin_over_rho0gH"] < 0.01
    else:
        assert s["pressure_error_max_bin_over_rho0gH"] > 0.1   # a 20 % slope error cannot hide
    assert abs(s["density_error_mean_over_rho0"]) < 1e-6
    assert s["surface_settled_mean_m"] == pytest.approx(case.bodies[0].max[2], abs=1e-9)
    assert s["surface_settled_range_m"] < 1e-9
    assert s["kinetic_energy_final_over_peak"] == pytest.approx(math.exp(-10.0), rel=1e-3)
    assert s["floor_layer_density_over_exact"] == pytest.approx(1.0, abs=1e-6)
    assert s["nn_min_over_spacing"] == pytest.approx(1.0, abs=1e-6)


def test_free_surface_ignores_strays():
    s = 0.005
    x = lattice((0.0, 0.0, 0.0), (0.05, 0.05, 0.1), s)
    assert free_surface(x, layers=20, spacing=s) == pytest.approx(0.1)
    splashed = np.concatenate([x, [[0.02, 0.02, 0.115]]])
    assert free_surface(splashed, layers=20, spacing=s) == pytest.approx(0.1, abs=s / 50)


def test_boundary_lattice_completes_the_density_at_the_walls():
    """With the boundary-particle variant, a rest lattice in a closed box has the bulk's density in every
    layer, walls and corners included (without it the first layer has 0.85 rho0)."""
    from sph.config import case_from_dict
    from sph.solver import Solver

    document = {"fluid": {"spacing": 0.005, "stiffness": 100.0, "viscosity": 0.0, "support_radius": 0.01},
                "body": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.04, 0.03, 0.05]}],
                "domain": {"min": [0.0, 0.0, 0.0], "max": [0.04, 0.03, 0.05]},
                "time": {"dt": 1e-4, "end": 0.01}, "output": {"interval": 0.01}}
    case = case_from_dict(document)
    plain = Solver(case, get_backend("numpy"))
    plain.refresh_fields()
    assert plain.host_state().density.min() < 0.7 * 1000.0          # a corner: three walls missing
    solver = Solver(case, with_variants(get_backend("numpy"), ["boundary-particles"], case))
    solver.refresh_fields()
    rho = solver.host_state().density
    np.testing.assert_allclose(rho, 999.97, atol=0.01)
    # The shell is one support radius thick and lies outside the box.
    b = boundary_lattice(case.domain.min, case.domain.max, 0.005, 0.01)
    outside = np.any((b < 0) | (b > np.array(case.domain.max)), axis=1)
    assert outside.all() and len(b) > 0


def test_full_gradient_variant_doubles_the_pressure_force_only():
    """On a rest lattice with P linear in z the solver's force is 0.51 grad P / rho, half the SPH gradient;
    the full-gradient variant gives 1.02 (the lattice's discretisation error) and leaves P as it was."""
    from sph.config import case_from_dict
    from sph.solver import Solver

    document = {"fluid": {"spacing": 0.005, "stiffness": 100.0, "viscosity": 0.0, "support_radius": 0.01,
                          "gravity": [0.0, 0.0, 0.0]},
                "body": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.08, 0.08, 0.08]}],
                "domain": {"min": [0.0, 0.0, 0.0], "max": [0.08, 0.08, 0.08]},
                "time": {"dt": 1e-4, "end": 0.01}, "output": {"interval": 0.01}}
    case = case_from_dict(document)
    ratios = []
    for variants in ([], ["full-gradient"]):
        backend = with_variants(get_backend("numpy"), variants, case)
        solver = Solver(case, backend)
        st, w, p = solver.state, solver.workspace, solver.params
        backend.build_grid(st, solver.grid, w)
        backend.density_pressure(st, p, w)
        G = 9810.0
        st.pressure[:] = G * (0.08 - st.position[:, 2])
        before = st.pressure.copy()
        backend.forces(st, p, w)
        np.testing.assert_array_equal(st.pressure, before)
        bulk = np.all((st.position > 0.025) & (st.position < 0.055), axis=1)
        ratios.append(float(np.mean(st.acceleration[bulk, 2] * st.density[bulk] / G)))
    assert ratios[0] == pytest.approx(0.51, abs=0.005)
    assert ratios[1] == pytest.approx(2 * ratios[0], rel=1e-12)


def test_plots_are_written_and_a_missing_matplotlib_is_one_clear_error(tmp_path, monkeypatch, capsys):
    case_file = REPO / "cases" / "hydrostatic.toml"
    x, rho, p = exact_column(load_case(case_file))
    frames = [(t, x, np.zeros_like(x), rho, p) for t in (0.0, 0.5, 1.0)]
    run_dir = write_run(tmp_path / "run", case_file, frames)
    monkeypatch.setitem(__import__("sys").modules, "matplotlib", None)   # as if not installed
    assert cli_main(["validate", "hydrostatic", str(run_dir)]) != 0
    assert "matplotlib" in capsys.readouterr().err
    assert (run_dir / "validation" / "hydrostatic_profile.csv").is_file()   # the tables came first
    monkeypatch.undo()
    pytest.importorskip("matplotlib")
    assert cli_main(["validate", "hydrostatic", str(run_dir)]) == 0
    assert (run_dir / "validation" / "hydrostatic.png").stat().st_size > 10_000
    assert (run_dir / "validation" / "hydrostatic_walls.png").is_file()


def test_validate_reports_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert cli_main(["validate", "dam-break", str(tmp_path)]) != 0
    assert "no frame series" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------
# Small versions of the shipped cases, run on the NumPy backend.
#
# The shipped solver has no boundary particles, a pressure force that is half the SPH gradient and no
# pressure clamp (docs/validation.md measures each). Where it misses a physical bound, the test says so
# with a strict xfail: it turns into a failure, to be removed, once the solver is fixed. The same bounds are
# checked on the proposed variants (sph/validate.py), which meet them.

PROPOSED = ["boundary-particles", "full-gradient", "pressure-clamp"]


def small_case_file(folder: Path, shipped: str, values: dict[str, str]) -> Path:
    """The shipped case file with some `key = value` lines changed (each key must occur exactly once)."""
    import re

    text = (REPO / "cases" / shipped).read_text()
    for key, value in values.items():
        pattern = re.compile(rf"^{re.escape(key)} = .*$", re.MULTILINE)
        assert len(pattern.findall(text)) == 1, f"{shipped}: expected one '{key} = ...' line"
        text = pattern.sub(f"{key} = {value}", text)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / shipped
    path.write_text(text)
    return path


def run_small(folder: Path, case_file: Path, variants=()) -> Path:
    case = load_case(case_file)
    backend = with_variants(get_backend("numpy", "float64"), variants, case)
    out = folder / ("run_" + ("_".join(variants) or "shipped"))
    run_case(case, backend, out, progress=False)
    return out


# a/8: 8 x 4 x 16 = 512 particles; Courant limit 0.25 (a/8) / 20 m/s = 8.9e-5 s; T = 2.2 at t = 0.119 s.
DAM_SMALL = {"spacing": "0.00714375", "support_radius": "0.0142875", "dt": "8.5e-5", "end": "0.119",
             "interval": "0.0054"}


@pytest.fixture(scope="module")
def dam_small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dam")
    case_file = small_case_file(folder, "dam_break.toml", DAM_SMALL)
    return {name: validate_dam_break(open_run(run_small(folder, case_file, variants))).summary
            for name, variants in (("shipped", ()), ("proposed", PROPOSED))}


def test_small_dam_break_front_is_below_ritter_and_moving(dam_small):
    """The shipped solver at a/8: the front stays below Ritter's shallow-water front Z = 1 + 2T (a solver that
    creates energy crosses it) and has passed Z = 2 by T = 2 (3.83 measured; too weak a pressure force, 0.1 x,
    gives 1.9; mu = 5 Pa s gives 1.75)."""
    s = dam_small["shipped"]
    assert s["max_Z_minus_ritter"] <= 0.05
    assert 2.0 <= s["Z_at_T"]["2"] <= 5.0


@pytest.mark.xfail(strict=True, reason="no pressure clamp: the tension of the free-surface layers (P = -0.15 k "
                   "rho0) releases several times the column's potential energy (docs/validation.md)")
def test_small_dam_break_kinetic_energy_stays_below_the_released_potential_energy(dam_small):
    assert dam_small["shipped"]["energy_excess_max_over_column_PE"] <= 0.15


def test_small_dam_break_with_the_proposed_changes(dam_small):
    """Boundary particles (Akinci's force), the full pressure gradient and the clamp: the kinetic energy never
    exceeds the potential energy released (within 5 % of the column's potential energy; 0 measured), the
    front stays below Ritter, and Z(T = 2) = 2.47 as measured at this resolution (2.55 at a/20)."""
    s = dam_small["proposed"]
    assert s["energy_excess_max_over_column_PE"] <= 0.05
    assert s["max_Z_minus_ritter"] <= 0.05
    assert 2.2 <= s["Z_at_T"]["2"] <= 2.9


# 30 x 30 mm tank, 80 mm of water at s = 5 mm: 6 x 6 x 16 = 576 particles, settled over 0.3 s.



@pytest.fixture(scope="module")
def tank_small(tmp_path_factory):
    import re

    folder = tmp_path_factory.mktemp("tank")
    text = (REPO / "cases" / "hydrostatic.toml").read_text()
    text, n_body = re.subn(r"^max = \[0\.05, 0\.05, 0\.1\].*$", "max = [0.03, 0.03, 0.08]", text, flags=re.M)
    text, n_domain = re.subn(r"^max = \[0\.05, 0\.05, 0\.12\].*$", "max = [0.03, 0.03, 0.095]", text, flags=re.M)
    text, n_end = re.subn(r"^end = .*$", "end = 0.3", text, flags=re.M)
    assert (n_body, n_domain, n_end) == (1, 1, 1), "cases/hydrostatic.toml changed: update this test"
    case_file = folder / "hydrostatic.toml"
    case_file.write_text(text)
    results = {}
    for name, variants, margin in (("shipped", (), None), ("proposed", PROPOSED, 0.0)):
        run = open_run(run_small(folder, case_file, variants))
        results[name] = validate_hydrostatic(run, side_margin=margin).summary
    return results


def test_small_tank_kinetic_energy_decays(tank_small):
    s = tank_small["shipped"]
    assert s["kinetic_energy_final_over_peak"] < 0.05


@pytest.mark.xfail(strict=True, reason="box walls without boundary particles: the wall and surface layers "
                   "pack until their deficient density sum reaches rho0; the column sinks by a third")
def test_small_tank_surface_stays_where_the_eos_puts_it(tank_small):
    s = tank_small["shipped"]
    expected = 0.08 - s["surface_sink_expected_m"]
    assert abs(s["surface_settled_mean_m"] - expected) < 0.2 * s["spacing_m"]


@pytest.mark.xfail(strict=True, reason="the pressure force (P_i + P_j)/2 is half the SPH gradient: the floor "
                   "carries about 2 rho0 g d (docs/validation.md)")
def test_small_tank_floor_pressure_is_the_weight_of_the_water(tank_small):
    assert tank_small["shipped"]["floor_layer_pressure_over_exact"] == pytest.approx(1.0, abs=0.1)


def test_small_tank_with_the_proposed_changes(tank_small):
    """Boundary particles (Akinci's force), the full gradient and the clamp: pressure slope within 5 % of
    rho0 g (1.001 measured), density on the EOS profile, the floor layer's density within 1 % (1.003), the
    surface within s/2 of where the EOS compression puts it (s/4 measured) and the kinetic energy decaying."""
    s = tank_small["proposed"]
    assert s["pressure_slope_over_rho0_g"] == pytest.approx(1.0, abs=0.05)
    assert abs(s["pressure_error_mean_over_rho0gH"]) < 0.04
    assert abs(s["density_error_mean_over_rho0"]) < 0.002
    assert s["floor_layer_density_over_exact"] == pytest.approx(1.0, abs=0.01)
    expected = 0.08 - s["surface_sink_expected_m"]
    assert abs(s["surface_settled_mean_m"] - expected) < 0.5 * s["spacing_m"]
    assert s["kinetic_energy_final_over_peak"] < 0.3


@pytest.mark.xfail(strict=True, reason="Akinci's wall force is the energy-conserving one, half the push of a "
                   "mirrored fluid layer: the first layer compresses and carries 1.4-1.8 x the exact pressure "
                   "(the boundary-hydrostatic variant fixes it but does work on a flow; docs/validation.md)")
def test_small_tank_floor_pressure_with_the_proposed_changes(tank_small):
    assert tank_small["proposed"]["floor_layer_pressure_over_exact"] == pytest.approx(1.0, abs=0.1)


def test_element_wise_variants_agree_on_every_backend(backend_name, tmp_path):
    """The clamp and the full gradient wrap any backend (on the GPU they land in its CUDA graphs): 400 steps of
    the small dam break (past the 27 ms in which the column falls the s/2 between its lowest layer and the
    floor) agree with the NumPy reference, and no pressure is negative."""
    from sph.solver import Solver

    case = load_case(small_case_file(tmp_path, "dam_break.toml", DAM_SMALL))
    variants = ["pressure-clamp", "full-gradient"]
    states = []
    for name in ("numpy", backend_name):
        solver = Solver(case, with_variants(get_backend(name, "float64"), variants, case))
        solver.advance(400)
        solver.refresh_fields()
        states.append(solver.host_state().sorted_by_id())
    reference, other = states
    assert reference.pressure.min() >= 0.0 and other.pressure.min() >= 0.0
    assert np.abs(reference.position - other.position).max() < 1e-7   # m; s = 7 mm
    assert reference.velocity[:, 0].max() > 0.05   # the column has started to spread
