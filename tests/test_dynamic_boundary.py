"""Water at rest against dynamic boundary particles (DBC): the hydrostatic start (sph/seeding.py) and a tank's
corners.

A dynamic boundary particle gains pressure only from fluid that moves towards it. Started at rho0 (P_b = 0), the
boundary of a tank is pressed into by the water it holds until it is dense enough, and in the tank's corners,
where each boundary particle has a fraction of a flat wall's fluid neighbours, the water reaches the wall planes
first (the WCSPH tank at s = 5 mm stopped at 0.54 s so; docs/validation.md). The checks:

- the hydrostatic start against a hand computation: the boundary's P_b the hydrostatic pressure at its own
  depth (a linear profile is extrapolated exactly), rho0 above the water and beside a falling body;
- a small tank (20 x 20 x 40 mm of water at s = 5 mm, h = 2 dp, so that every particle is a wall or corner
  particle) stays at rest for 200 steps on the NumPy reference and on the CUDA kernels (the CPU emulation, and
  the GPU where there is one), the two equal to rounding, while the same tank started at rho0 creeps into its
  corners.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from backends.numpy_ref import NumpyBackend
from sph import physics
from sph.config import case_from_dict
from sph.model import Parameters
from sph.seeding import column_order, near_cells, seed_particles
from sph.solver import Solver

SPACING = 0.005       # m
WIDTH = 0.02          # m, the tank's side
DEPTH = 0.04          # m of water
REST = 1000.0


def corner_tank(cases_dir, integrator: str = "euler") -> dict:
    """The shipped WCSPH tank (cases/hydrostatic_wcsph.toml: Wendland h = 2 dp, Tait, continuity with diffusion,
    DBC in 4 layers, laminar mu = 10 Pa s, the adaptive step) shrunk to 4 x 4 x 8 particles, with its sound speed
    c0 = 9.9 m/s and semi-implicit Euler steps."""
    with open(cases_dir / "hydrostatic_wcsph.toml", "rb") as handle:
        document = tomllib.load(handle)
    fluid = document["fluid"]
    fluid["spacing"] = SPACING
    del fluid["sound_speed_coefficient"]
    fluid["sound_speed"] = 9.9
    document["body"][0]["max"] = [WIDTH, WIDTH, DEPTH]
    document["domain"]["max"] = [WIDTH, WIDTH, DEPTH + 0.03]   # the ceiling's layers out of reach of the water
    document["time"]["integrator"] = integrator
    return document


def test_hydrostatic_start_by_hand(cases_dir):
    """The fluid keeps rho0 on its lattice; the floor's and the side walls' boundary particles start at the
    density of the hydrostatic pressure rho0 |g| d at their own depth below the surface s/2 above the top layer
    (Adami's extrapolation of a linear profile is exact), rho0 above the water and out of its reach; a body that
    falls (velocity set, or water beside the walls with nothing under it) leaves the boundary at rho0."""
    case = case_from_dict(corner_tank(cases_dir))
    params = Parameters.from_case(case)
    state = seed_particles(case)
    assert state.count == 128
    assert np.all(state.density == REST) and np.all(state.pressure == 0.0)
    g = 9.81
    walls = Solver(case, NumpyBackend("float64")).boundary.position
    assert len(state.boundary_density) == len(walls)
    expected = physics.density_at_pressure(np.maximum(REST * g * (DEPTH - walls[:, 2]), 0.0), REST,
                                           params.stiffness, "tait", params.gamma)
    in_reach = np.linalg.norm(walls[:, None, :] - state.position[None, :, :], axis=2).min(axis=1) < \
        case.fluid.support_radius
    below = walls[:, 2] < DEPTH - 2 * SPACING          # out of reach of the free surface's kernel cut
    # Adami's weights are the fluid's kernel weights; the extrapolation of the (slightly nonlinear in rho)
    # profile is exact to the density's curvature: 1e-5 relative here.
    np.testing.assert_allclose(state.boundary_density[in_reach & below], expected[in_reach & below], rtol=2e-5)
    assert np.all(state.boundary_density[~in_reach] == REST)
    assert np.all(state.boundary_density[walls[:, 2] > DEPTH + SPACING] == REST)
    assert state.boundary_density.max() > 1000.5   # the floor's deepest layer carries about 600 Pa

    falling = corner_tank(cases_dir)
    falling["body"][0]["velocity"] = [0.0, 0.0, -1.0]
    assert np.all(seed_particles(case_from_dict(falling)).boundary_density == REST)
    lifted = corner_tank(cases_dir)
    lifted["body"][0]["min"] = [0.0, 0.0, 0.03]          # 10 mm of water 30 mm above the floor
    lifted["body"][0]["max"] = [WIDTH, WIDTH, 0.04]
    lifted["domain"]["max"] = [WIDTH, WIDTH, 0.1]
    assert np.all(seed_particles(case_from_dict(lifted)).boundary_density == REST)


def test_near_cells_keeps_every_point_within_reach_of_the_others():
    """The first cut of hydrostatic_start against brute force: every point within ``width`` of one of the
    others is kept, none farther than the 27 cells' reach (2 sqrt(3) width), in chunks as in one piece."""
    rng = np.random.default_rng(5)
    points = rng.uniform(-0.3, 0.7, (4000, 3))
    others = rng.uniform(0.0, 0.4, (300, 3))
    width = 0.05
    distance = np.linalg.norm(points[:, None, :] - others[None, :, :], axis=2).min(axis=1)
    near = near_cells(points, others, width)
    assert near[distance < width].all() and (distance < width).sum() > 100
    assert not near[distance > 2 * np.sqrt(3) * width].any() and (~near).sum() > 1000
    np.testing.assert_array_equal(near_cells(points, others, width, chunk=333), near)
    assert not near_cells(points, others[:0], width).any()


def run_tank(case, backend, start, steps: int = 200):
    solver = Solver(case, backend, state=start)
    solver.advance(steps)
    return solver, solver.host_state().sorted_by_id()


def wall_distance(position) -> np.ndarray:
    """(N,) the distance of each particle to the nearest of the tank's side walls and floor (m)."""
    upper = np.array([WIDTH, WIDTH, np.inf])
    return np.minimum(position, upper - position).min(axis=1)


def test_column_order_is_lexsorts_permutation():
    """resting_depths' sort by lattice site, then height, then index: exactly np.lexsort((height, site)) for
    heights on a lattice (the fast path: one integer sort) and for arbitrary heights with ties (where the
    fast path's check sends it to the lexsort)."""
    rng = np.random.default_rng(0)
    fast = 0
    for trial in range(200):
        n = int(rng.integers(1, 400))
        site = rng.integers(0, int(rng.integers(1, 30)), n)
        height = (rng.integers(0, 20, n) * SPACING + 0.003) if trial % 2 else rng.random(n) * 0.2
        height[rng.random(n) < 0.2] = height[0]
        expected = np.lexsort((height, site))
        np.testing.assert_array_equal(column_order(site, height, SPACING), expected)
        layer = np.floor((height - height.min()) * (4.0 / SPACING)).astype(np.int64)
        fast += np.array_equal(np.argsort(site * (layer.max() + 1) + layer, kind="stable"), expected)
    assert fast >= 100   # every lattice trial takes the fast path


def test_a_small_tank_stays_at_rest_in_its_corners_on_both_backends(cases_dir, make_backend):
    """200 adaptive steps (0.04 s): on the reference every particle stays within 0.05 mm of its seeded distance
    to the walls (2.5 mm beside them; 0.029 mm measured, the column's own compression) and below 3 mm/s
    (1.2 mm/s), and the CUDA kernels follow the reference to rounding; the same tank with its boundary started
    at rho0 creeps into the corners by more than 0.2 mm (0.40 mm measured) and moves at over 5 mm/s (5.5)."""
    case = case_from_dict(corner_tank(cases_dir))
    start = seed_particles(case)
    seeded = wall_distance(start.position)
    assert seeded.min() == pytest.approx(0.5 * SPACING, abs=1e-12)
    reference, at_rest = run_tank(case, NumpyBackend("float64"), start)
    assert np.isfinite(at_rest.position).all()
    assert (wall_distance(at_rest.position) - seeded).min() > -5e-5
    assert np.abs(at_rest.velocity).max() < 3e-3
    test, kernels = run_tank(case, make_backend("float64"), start)
    assert test.state.step == reference.state.step and test.state.time == pytest.approx(reference.state.time,
                                                                                       rel=1e-12)
    np.testing.assert_allclose(kernels.position, at_rest.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(kernels.density, at_rest.density, rtol=1e-11)

    unprepared = start.replace(boundary_density=None)   # the boundary at rho0
    _, crept = run_tank(case, NumpyBackend("float64"), unprepared)
    assert (wall_distance(crept.position) - seeded).min() < -2e-4
    assert np.abs(crept.velocity).max() > 5e-3


def test_boundary_diffusion_gives_back_a_walls_excess_density_on_both_backends(cases_dir, make_backend):
    """The small tank at rest from its hydrostatic start, its wall x = 0 then 2 % denser than that start (as an
    impact leaves it). Over the wall's particles with water within R, continuity alone takes the first layer
    (x = -dp/2) down to 0.450 of its excess in 200 steps (0.04 s), the second to 0.681, the water it pushes
    away moving past them; with ``domain.boundary_diffusion`` (the first layer's particles across the tank's
    width start at -120 excess per second) to 0.376 and 0.563, while the water, pressed against the far wall
    in this closed tank, gets denser itself and so slows the relaxation. The CUDA kernels follow the
    reference's boundary densities to rounding."""
    document = corner_tank(cases_dir)
    document["domain"]["boundary_diffusion"] = True
    case = case_from_dict(document)
    start = seed_particles(case)
    walls = Solver(case, NumpyBackend("float64"), state=start).boundary.position
    struck = (walls[:, 0] < 0) & (walls[:, 2] < DEPTH)
    excess = 0.02 * REST
    pressed = start.replace(boundary_density=start.boundary_density + np.where(struck, excess, 0.0))
    # The wall's first two layers, of the particles with water in reach (R = 4 dp; a third of the layer lies
    # beyond the tank's width and keeps its excess either way).
    wet = cKDTree(start.position).query(walls, distance_upper_bound=case.fluid.support_radius)[0] < np.inf
    layers = [struck & wet & (np.abs(walls[:, 0] + (k + 0.5) * SPACING) < 1e-9) for k in (0, 1)]

    def after_200_steps(case, backend):
        solver, _ = run_tank(case, backend, pressed)
        rho_b = solver.backend.boundary_density(solver.workspace)
        return rho_b, [(rho_b - start.boundary_density)[layer].mean() / excess for layer in layers]

    reference, diffused = after_200_steps(case, NumpyBackend("float64"))
    _, kept = after_200_steps(case_from_dict(corner_tank(cases_dir)), NumpyBackend("float64"))
    assert diffused[0] < kept[0] - 0.04 and diffused[1] < kept[1] - 0.06
    assert diffused[0] > 0.2    # the excess is relaxed, not overshot below the water's density
    kernels, _ = after_200_steps(case, make_backend("float64"))
    np.testing.assert_allclose(kernels, reference, rtol=1e-11)
