"""Boundary particles (sph/boundary.py) and their terms in the reference backend.

Each test checks against something built independently: a brute-force lattice, a direct kernel sum, an
all-pairs distance matrix, or the same fluid without boundary particles.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backends import get_backend
from sph.boundary import (
    BoundaryParticles, box_boundary_points, build_boundary, layer_count, make_boundary, terrain_boundary_points,
)
from sph.config import case_from_dict
from sph.kernels import get_kernel
from sph.solver import Solver

S = 0.005    # m, particle spacing
R = 0.01     # m, support radius (2 s)
RHO0 = 1000.0


def tank_case(lower=(0.0, 0.0, 0.0), upper=(0.04, 0.03, 0.05), body_upper=None, boundary="particles",
              gravity=(0.0, 0.0, 0.0), support_radius=R, **fluid):
    body_upper = upper if body_upper is None else body_upper
    document = {"fluid": {"spacing": S, "stiffness": 100.0, "viscosity": 0.0, "support_radius": support_radius,
                          "gravity": list(gravity), "pressure_force": "monaghan", "negative_pressure": "clamp",
                          **fluid},
                "body": [{"shape": "box", "min": list(lower), "max": list(body_upper)}],
                "domain": {"min": list(lower), "max": list(upper), "boundary": boundary, "restitution": 0.0},
                "time": {"dt": 1e-4, "end": 0.01}, "output": {"interval": 0.01}}
    return case_from_dict(document)


def lattice(lower, upper, s):
    axes = [np.arange(lower[k] + 0.5 * s, upper[k] - 1e-12, s) for k in range(3)]
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


# --------------------------------------------------------------------------------------------------------
# Generation.


@pytest.mark.parametrize("ratio, layers", [(2.0, 2), (1.74, 2), (2.5, 3), (1.0, 1)])
def test_layer_count_is_ceil_R_over_s(ratio, layers):
    assert layer_count(S, ratio * S) == layers


def test_box_shell_is_the_lattice_around_the_box_without_duplicates():
    """For a box whose sides are whole spacings, the merged shell is exactly the fluid lattice continued L
    spacings beyond every wall, minus the inside: every edge and corner covered, each point once."""
    case = tank_case()
    boundary = build_boundary(case)
    L = layer_count(S, R)
    lo, hi = np.array(case.domain.min), np.array(case.domain.max)
    expected = lattice(lo - L * S, hi + L * S, S)
    expected = expected[np.any((expected < lo) | (expected > hi), axis=1)]   # brute force: outside the box
    got = boundary.position
    assert len(got) == len(expected)
    key = lambda p: {tuple(v) for v in np.round(p / (0.5 * S)).astype(int)}   # noqa: E731
    assert key(got) == key(expected)
    # no duplicates: distinct points are at least one spacing apart
    from scipy.spatial import cKDTree

    d, _ = cKDTree(got).query(got, k=2)
    assert d[:, 1].min() == pytest.approx(S, rel=1e-9)
    # the layers lie at (k + 1/2) s outside the walls, k = 0..L-1
    outside = np.max(np.maximum(lo - got, got - hi), axis=1)
    np.testing.assert_allclose(np.unique(np.round(outside / S, 9)), [0.5, 1.5])
    # corners: each of the 8 corner blocks holds L^3 points
    corner = np.all(got < lo, axis=1)
    assert corner.sum() == L ** 3


def test_unmerged_faces_would_duplicate_edges_and_corners():
    """The raw faces repeat the points of edges (2 faces) and corners (3 faces); merging removes exactly
    those repeats."""
    raw = box_boundary_points((0.0, 0.0, 0.0), (0.04, 0.03, 0.05), S, 2)
    merged = build_boundary(tank_case()).position
    assert len(np.unique(np.round(raw / (0.5 * S)), axis=0)) == len(merged) < len(raw)


def test_a_box_of_uneven_size_is_still_covered():
    """A box 4.4 spacings wide: no point of the shell region within R of the box lacks a boundary particle
    within one spacing, and no two boundary particles are closer than s/2."""
    from scipy.spatial import cKDTree

    case = tank_case(upper=(0.022, 0.03, 0.05))
    points = build_boundary(case).position
    lo, hi = np.array(case.domain.min), np.array(case.domain.max)
    probe = np.random.default_rng(1).uniform(lo - R, hi + R, size=(20000, 3))
    probe = probe[np.any((probe < lo) | (probe > hi), axis=1)]
    tree = cKDTree(points)
    assert tree.query(probe)[0].max() < S
    assert tree.query(points, k=2)[0][:, 1].min() >= 0.5 * S


# --------------------------------------------------------------------------------------------------------
# Volumes.


def direct_volume(point, others, kernel, radius):
    r = np.linalg.norm(others - point, axis=1)
    return 1.0 / kernel.w(r, radius).sum()


def test_flat_wall_volumes():
    """Akinci's V_b = 1 / sum_k W(x_b - x_k) (self included), checked against a direct sum, then capped at s^3.
    A wall three layers thick (R = 2 s): the middle layer has a whole lattice neighbourhood, so its raw volume
    is s^3 within 0.1 % (the lattice sum of the cubic spline at R = 2 s is 0.99997 / s^3); the two outer
    layers each lack one neighbouring layer and come out at s^3 / 0.85 (1.176, within 1 %), which the cap
    brings back to s^3, the space each sample stands for."""
    kernel = get_kernel("cubic_spline")
    wall = lattice((-0.05, -0.05, -3 * S), (0.05, 0.05, 0.0), S)     # 20 x 20 x 3
    boundary = make_boundary(wall, S, R, "cubic_spline", RHO0)
    centre = np.all(np.abs(boundary.position[:, :2]) < 0.02, axis=1)
    for k, expected in ((0, 1 / 0.85), (1, 1.0), (2, 1 / 0.85)):
        layer = centre & np.isclose(boundary.position[:, 2], -(k + 0.5) * S)
        b = np.flatnonzero(layer)[0]
        raw = direct_volume(boundary.position[b], boundary.position, kernel, R) / S ** 3
        assert raw == pytest.approx(expected, rel=0.01 if k != 1 else 0.001)
        psi = boundary.psi[layer] / (RHO0 * S ** 3)
        assert psi == pytest.approx(min(raw, 1.0), rel=1e-12)


def test_denser_corner_points_get_smaller_volumes():
    """Where points crowd (an edge of a box of uneven size), V_b shrinks below s^3 so that the boundary's own
    density sum V_b sum_k W_bk is 1 there; elsewhere the volume is the cap s^3."""
    case = tank_case(upper=(0.022, 0.03, 0.05))
    b = build_boundary(case)
    kernel = get_kernel("cubic_spline")
    cap = RHO0 * S ** 3
    crowded = np.flatnonzero(b.psi < cap * (1 - 1e-12))
    assert len(crowded) > 50
    for index in np.random.default_rng(2).choice(crowded, 50, replace=False):
        r = np.linalg.norm(b.position - b.position[index], axis=1)
        assert b.psi[index] / RHO0 * kernel.w(r, R).sum() == pytest.approx(1.0, rel=1e-12)
    assert b.psi.min() < 0.95 * cap and b.psi.max() == pytest.approx(cap, rel=1e-12)


# --------------------------------------------------------------------------------------------------------
# The reference backend's terms.


def test_fluid_boundary_pairs_match_brute_force():
    """Every (fluid, boundary) pair within R, found through the boundary's cell table (9 row-runs per fluid
    particle), against all-pairs distances; fluid particles anywhere in the box, on walls and in corners."""
    case = tank_case(upper=(0.032, 0.027, 0.041))
    solver = Solver(case, get_backend("numpy"))
    rng = np.random.default_rng(3)
    x = rng.uniform(case.domain.min, case.domain.max, size=(solver.state.count, 3))
    x[:8] = np.array([[a, b, c] for a in (0.0, 0.032) for b in (0.0, 0.027) for c in (0.0, 0.041)])   # corners
    solver.state.position[:] = x
    w = solver.workspace
    solver.backend.build_grid(solver.state, solver.grid, w)
    got = {(int(i), int(b)) for i, b in zip(w.wall_i, w.wall_b)}
    d = np.linalg.norm(x[:, None, :] - w.boundary_position[None, :, :], axis=2)
    expected = {(int(i), int(b)) for i, b in zip(*np.nonzero(d < R))}
    assert got == expected and len(got) > 1000
    np.testing.assert_allclose(w.wall_r, d[w.wall_i, w.wall_b], rtol=1e-12)
    np.testing.assert_allclose(w.wall_dx, x[w.wall_i] - w.boundary_position[w.wall_b], atol=1e-15)


def test_density_next_to_the_walls_is_completed():
    """A rest lattice filling the box: without boundary particles a particle in the first layer sums
    0.850 rho0 (a corner 0.607 rho0); with them every particle is within 5 % of rho0, and one beside a flat
    wall sums what the interior does (0.99997 rho0), as the shell's volumes are s^3 (test_flat_wall_volumes)."""
    results = {}
    for mode in ("reflect", "particles"):
        solver = Solver(tank_case(boundary=mode), get_backend("numpy"))
        solver.refresh_fields()
        results[mode] = solver.host_state()
    plain, lined = results["reflect"], results["particles"]
    x = plain.position
    floor_only = (np.abs(x[:, 2] - 0.5 * S) < 1e-9) & np.all((x[:, :2] > 1.5 * S) & (x[:, :2] < [0.04 - 1.5 * S,
                                                                                                   0.03 - 1.5 * S]), axis=1)
    assert floor_only.any()
    assert plain.density[floor_only] == pytest.approx(850.0, abs=1.0)
    assert lined.density[floor_only] == pytest.approx(999.97, abs=0.05)
    assert plain.density.min() < 0.61 * RHO0
    assert np.all(np.abs(lined.density / RHO0 - 1.0) < 0.05)
    bulk = np.all((x > R) & (x < np.array([0.04, 0.03, 0.05]) - R), axis=1)
    np.testing.assert_allclose(lined.density[bulk], plain.density[bulk], rtol=1e-12)   # no reach beyond R


def test_boundary_force_is_akinci_pressure_term():
    """The acceleration that boundary particles add, against a direct sum of -Psi_b P_i/rho_i^2 F(r) (x_i - x_b)
    for one particle next to a corner; zero where P = 0."""
    case = tank_case(body_upper=(0.02, 0.015, 0.02))
    on = Solver(case, get_backend("numpy"))
    on.state.position *= 0.97                                        # compressed towards the corner: P > 0
    on.refresh_fields()
    st, w = on.state, on.workspace
    kernel = get_kernel("cubic_spline")
    # the fluid's own terms, from the same density and pressure, without the boundary
    wall = (w.wall_i, w.wall_b)
    i = int(np.argmin(np.linalg.norm(st.position, axis=1)))          # the particle in the corner
    assert st.pressure[i] > 0
    dx = st.position[i] - w.boundary_position
    r = np.linalg.norm(dx, axis=1)
    near = r < R
    expected = -(w.boundary_psi[near] * st.pressure[i] / st.density[i] ** 2
                 * kernel.grad_factor(r[near], R))[:, None] * dx[near]
    acceleration = st.acceleration.copy()
    w.boundary_table = None                                           # the same stage without the boundary
    on.backend.forces(st, on.params, w)
    np.testing.assert_allclose(acceleration[i] - st.acceleration[i], expected.sum(axis=0), rtol=1e-9)
    assert np.all(expected.sum(axis=0) > 0)        # pushed away from all three walls
    assert len(wall[0]) > 0


def test_a_resting_layer_stays_above_the_floor():
    """Water 3 layers deep in a 20 x 20 mm tank under gravity, 0.06 s: with boundary particles the lowest
    particles float on the wall's pressure, above s/4 (0.42 s measured); with the reflect walls only the
    lowest layer falls the s/2 onto the clamp at z = 0. The boundary is external: the fluid's momentum is
    not conserved and need not be."""
    lowest = {}
    for mode in ("reflect", "particles"):
        case = tank_case(upper=(0.02, 0.02, 0.04), body_upper=(0.02, 0.02, 0.015), boundary=mode,
                         gravity=(0.0, 0.0, -9.81), viscosity=10.0)
        case = dataclasses.replace(case, time=dataclasses.replace(case.time, dt=1.25e-4))
        solver = Solver(case, get_backend("numpy"))
        solver.advance(480)
        state = solver.host_state()
        assert np.all(np.isfinite(state.position))
        lowest[mode] = float(state.position[:, 2].min())
    assert lowest["particles"] > 0.25 * S
    assert lowest["reflect"] < 0.05 * S


def test_terrain_layers_lie_under_the_surface():
    """A sloping terrain h = 0.01 + 0.2 u: boundary layers at h(u, v) - (k + 1/2) s, k = 0..L-1, on a
    horizontal lattice of spacing s over the terrain's extent."""
    from sph.terrain import terrain_from_heights

    u = np.linspace(0.0, 0.04, 9)
    heights = np.tile(0.01 + 0.2 * u, (7, 1))                       # (ny = 7, nx = 9)
    terrain = terrain_from_heights(heights, origin=(0.0, 0.0), spacing=(0.005, 0.005))
    points = terrain_boundary_points(terrain, S, 2)
    assert len(points) == 2 * 9 * 7
    depth = (0.01 + 0.2 * points[:, 0]) - points[:, 2]
    np.testing.assert_allclose(np.unique(np.round(depth / S, 9)), [0.5, 1.5])
    case = tank_case(upper=(0.04, 0.03, 0.05))
    both = build_boundary(case, terrain)
    assert both.count > build_boundary(case).count


def test_reflect_mode_builds_no_boundary():
    assert build_boundary(tank_case(boundary="reflect")) is None
    b = build_boundary(tank_case())
    assert isinstance(b, BoundaryParticles) and b.position.dtype == np.float64 and b.count == len(b.psi)
    assert math.isclose(float(b.psi.mean()) / (RHO0 * S ** 3), 1.1, rel_tol=0.1)


def test_a_flat_terrain_completes_the_density_like_a_wall():
    """A flat terrain 20 mm above the domain's floor with the fluid lattice resting on it: the first layer
    above the terrain sums what the first layer beside a box wall sums (1.026 rho0), against 0.85 rho0 with
    the terrain collision alone."""
    from sph.terrain import terrain_from_heights

    heights = np.full((9, 11), 0.02)
    terrain = terrain_from_heights(heights, origin=(0.0, 0.0), spacing=(0.004, 0.00375))   # 40 x 30 mm
    densities = {}
    for mode in ("reflect", "particles"):
        case = tank_case(lower=(0.0, 0.0, 0.0), upper=(0.04, 0.03, 0.07), body_upper=(0.04, 0.03, 0.07),
                         boundary=mode)
        body = dataclasses.replace(case.bodies[0], min=(0.0, 0.0, 0.02))
        case = dataclasses.replace(case, bodies=(body,))
        solver = Solver(case, get_backend("numpy"), terrain=terrain)
        solver.refresh_fields()
        state = solver.host_state()
        x = state.position
        first = (np.abs(x[:, 2] - (0.02 + 0.5 * S)) < 1e-9) & np.all(
            (x[:, :2] > 1.5 * S) & (x[:, :2] < [0.04 - 1.5 * S, 0.03 - 1.5 * S]), axis=1)
        assert first.any()
        densities[mode] = state.density[first]
    assert densities["reflect"] == pytest.approx(850.0, abs=1.0)
    assert densities["particles"] == pytest.approx(999.97, abs=0.05)
