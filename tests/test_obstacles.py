"""Fixed obstacles (sph/obstacles.py): boxes and triangle meshes sampled into boundary particles.

Each test checks against something built independently: the analytic depth of a point in a box or in an
octahedron |x| + |y| + |z| <= r, a brute-force lattice, the STL files written here with meshio, or the
fluid's positions after a run.
"""

from __future__ import annotations

import math

import meshio
import numpy as np
import pytest

from backends import get_backend
from sph.boundary import build_boundary
from sph.config import case_from_dict
from sph.errors import CaseError
from sph.obstacles import all_obstacle_points, carve_fluid, obstacle_boundary_points
from sph.seeding import body_positions, seed_particles
from sph.solver import Solver

S = 0.01  # m, particle spacing

UNIT_CUBE_CORNERS = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
# The 12 triangles of the unit cube, two per face, written out by hand (corner index = 4x + 2y + z).
UNIT_CUBE_TRIANGLES = np.array([
    [0, 1, 3], [0, 3, 2],   # x = 0
    [4, 6, 7], [4, 7, 5],   # x = 1
    [0, 4, 5], [0, 5, 1],   # y = 0
    [2, 3, 7], [2, 7, 6],   # y = 1
    [0, 2, 6], [0, 6, 4],   # z = 0
    [1, 5, 7], [1, 7, 3],   # z = 1
])


def write_mesh(path, points, triangles, file_format=None):
    meshio.write(path, meshio.Mesh(np.asarray(points, dtype=float), [("triangle", np.asarray(triangles))]),
                 file_format=file_format)
    return path


def case_document(obstacles, bodies=None, boundary="particles", domain_max=(0.3, 0.3, 0.3), end=0.01):
    return {
        "fluid": {"spacing": S, "stiffness": 400.0, "viscosity": 0.0, "support_radius": 2 * S,
                  "gravity": [0.0, 0.0, -9.81], "pressure_force": "monaghan", "negative_pressure": "clamp"},
        "body": bodies or [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.05, 0.05, 0.05]}],
        "domain": {"min": [0.0, 0.0, 0.0], "max": list(domain_max), "boundary": boundary, "restitution": 0.0},
        "time": {"dt": 1.2e-4, "end": end}, "output": {"interval": 0.01},
        "obstacle": obstacles,
    }


def make_case(obstacles, base=".", **keys):
    return case_from_dict(case_document(obstacles, **keys), base=base)


def lattice_near(lower, upper):
    """Brute force: every point domain.min + (n + 1/2) s (domain.min = 0) within one spacing of the box."""
    axes = [np.arange(0.5 * S, 0.3, S) for _ in range(3)]
    points = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    return points[np.all((points >= np.asarray(lower) - S) & (points <= np.asarray(upper) + S), axis=1)]


def sorted_rows(points):
    points = np.round(np.asarray(points), 12)
    return points[np.lexsort(points.T[::-1])]


# A cube of side 0.1 m whose faces sit at assorted offsets from the lattice (none on a lattice plane).
CUBE_MIN = (0.1033, 0.0971, 0.1212)
CUBE_SIDE = 0.1


# --------------------------------------------------------------------------------------------------------
# Sampling.


def test_box_and_stl_cube_of_the_same_size_give_the_same_layers(tmp_path):
    write_mesh(tmp_path / "cube.stl", UNIT_CUBE_CORNERS, UNIT_CUBE_TRIANGLES)
    box = make_case([{"shape": "box", "min": list(CUBE_MIN), "max": [c + CUBE_SIDE for c in CUBE_MIN]}])
    mesh = make_case([{"shape": "mesh", "file": "cube.stl", "scale": CUBE_SIDE, "translate": list(CUBE_MIN)}],
                     base=tmp_path)
    from_box, from_mesh = all_obstacle_points(box), all_obstacle_points(mesh)
    assert len(from_box) > 0 and len(from_box) == len(from_mesh)
    np.testing.assert_allclose(sorted_rows(from_box), sorted_rows(from_mesh), rtol=0, atol=1e-12)
    # and the same once merged with the walls' boundary and given volumes
    b, m = build_boundary(box), build_boundary(mesh)
    assert b.count == m.count
    np.testing.assert_allclose(sorted_rows(b.position), sorted_rows(m.position), rtol=0, atol=1e-12)


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_box_layers_are_the_lattice_points_within_layers_spacings_inside(layers):
    lower = np.array(CUBE_MIN)
    upper = lower + CUBE_SIDE
    case = make_case([{"shape": "box", "min": list(lower), "max": list(upper), "layers": layers}])
    points = obstacle_boundary_points(case, case.obstacles[0])
    candidates = lattice_near(lower, upper)
    inside = np.all((candidates >= lower) & (candidates <= upper), axis=1)
    depth = np.minimum(candidates - lower, upper - candidates).min(axis=1)
    expected = candidates[inside & (depth < layers * S)]
    np.testing.assert_allclose(sorted_rows(points), sorted_rows(expected), rtol=0, atol=1e-12)
    # a line through the middle of a face crosses exactly `layers` of them
    column = points[(np.abs(points[:, 0] - 0.1550) < 1e-9) & (np.abs(points[:, 1] - 0.1450) < 1e-9)]
    assert len(column) == 2 * layers


@pytest.mark.parametrize("layers", [1, 3])
def test_mesh_layers_of_an_octahedron_lie_within_layers_spacings_inside_and_none_outside(tmp_path, layers):
    """An octahedron |x - c|_1 <= r (8 triangles, faces oblique to the lattice): the depth of an interior
    point is (r - |x - c|_1) / sqrt(3), the distance to the nearest face plane."""
    r, centre = 0.08, np.array([0.1512, 0.1487, 0.1433])
    corners = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]]) + centre
    # one face per octant, ordered so that its normal points out of the octahedron
    triangles = []
    for i in (0, 1):
        for j in (2, 3):
            for k in (4, 5):
                a, b, c = corners[[i, j, k]] - centre
                triangles.append([i, j, k] if np.dot(np.cross(b - a, c - a), a + b + c) > 0 else [i, k, j])
    write_mesh(tmp_path / "octahedron.stl", corners, triangles)
    case = make_case([{"shape": "mesh", "file": "octahedron.stl", "layers": layers}], base=tmp_path)
    points = obstacle_boundary_points(case, case.obstacles[0])
    candidates = lattice_near(centre - r, centre + r)
    depth = (r - np.abs(candidates - centre).sum(axis=1)) / math.sqrt(3)
    expected = candidates[(depth >= 0) & (depth < layers * S)]
    assert len(points) > 0
    np.testing.assert_allclose(sorted_rows(points), sorted_rows(expected), rtol=0, atol=1e-12)
    kept_depth = (r - np.abs(points - centre).sum(axis=1)) / math.sqrt(3)
    assert kept_depth.min() >= -1e-12 and kept_depth.max() < layers * S


def test_obstacle_particles_get_the_walls_volumes():
    """Obstacle particles join the walls' boundary particles: Psi_b = rho0 min(s^3, 1 / sum_k W_bk), the sum
    over all boundary particles (walls and obstacle), here by a direct sum."""
    from sph.kernels import get_kernel

    case = make_case([{"shape": "box", "min": list(CUBE_MIN), "max": [c + CUBE_SIDE for c in CUBE_MIN]}])
    boundary = build_boundary(case)
    assert boundary.count == build_boundary(make_case([])).count + len(all_obstacle_points(case))
    lower, upper = np.array(CUBE_MIN), np.array(CUBE_MIN) + CUBE_SIDE
    in_obstacle = np.flatnonzero(np.all((boundary.position >= lower) & (boundary.position <= upper), axis=1))
    assert len(in_obstacle) == len(all_obstacle_points(case))
    kernel = get_kernel(case.fluid.kernel)
    for b in in_obstacle[::7]:
        r = np.linalg.norm(boundary.position - boundary.position[b], axis=1)
        volume = min(S**3, 1.0 / kernel.w(r[r < 2 * S], 2 * S).sum())
        assert boundary.psi[b] == pytest.approx(1000.0 * volume, rel=1e-12)


# --------------------------------------------------------------------------------------------------------
# Fluid bodies overlapping an obstacle are carved.


def test_fluid_inside_or_within_half_a_spacing_of_an_obstacle_is_carved(tmp_path):
    write_mesh(tmp_path / "cube.stl", UNIT_CUBE_CORNERS, UNIT_CUBE_TRIANGLES)
    body = [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.3, 0.3, 0.25]}]
    lower, upper = np.array(CUBE_MIN), np.array(CUBE_MIN) + CUBE_SIDE
    for obstacle in ({"shape": "box", "min": list(lower), "max": list(upper)},
                     {"shape": "mesh", "file": "cube.stl", "scale": CUBE_SIDE, "translate": list(CUBE_MIN)}):
        case = make_case([obstacle], base=tmp_path, bodies=body)
        position = body_positions(case.bodies[0], S)   # the body's lattice, before any carving
        keep = carve_fluid(case, position)
        outside = np.linalg.norm(np.maximum(np.maximum(lower - position, position - upper), 0.0), axis=1)
        np.testing.assert_array_equal(keep, outside >= 0.5 * S)
        assert 0 < np.count_nonzero(~keep) < len(position)
        np.testing.assert_allclose(seed_particles(case).position, position[keep], rtol=0, atol=0)  # seeding carves


# --------------------------------------------------------------------------------------------------------
# A run: water flows past a box and stays out of it.


def test_dam_break_flows_past_a_box_and_stays_out_of_it():
    """A water column collapses against a box on the floor and goes over it. Without the obstacle's
    particles the same flow enters the box's region by a whole spacing; with them, no particle is half a
    spacing inside."""
    lower, upper = np.array([0.12, 0.0, 0.0]), np.array([0.18, 0.02, 0.05])
    case = make_case([{"shape": "box", "min": list(lower), "max": list(upper)}],
                     bodies=[{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.1, 0.02, 0.2]}],
                     domain_max=(0.3, 0.02, 0.22), end=0.3)
    solver = Solver(case, get_backend("numpy"))
    for _ in range(12):
        solver.advance(100)
        position = solver.host_state().position
        outside = np.linalg.norm(np.maximum(np.maximum(lower - position, position - upper), 0.0), axis=1)
        depth = np.minimum(position - lower, upper - position).min(axis=1)
        penetration = np.where(outside > 0, 0.0, depth)
        assert penetration.max() < 0.5 * S, f"a fluid particle {penetration.max():.4f} m inside the box"
    assert np.count_nonzero(position[:, 0] > upper[0]) >= 10   # the water went over the box and past it


# --------------------------------------------------------------------------------------------------------
# Bad input: one CaseError each, naming the obstacle and the key.


def _cube_stl(tmp_path, triangles=UNIT_CUBE_TRIANGLES, name="cube.stl"):
    return write_mesh(tmp_path / name, UNIT_CUBE_CORNERS * CUBE_SIDE + CUBE_MIN, triangles)


def test_bad_obstacles_get_one_message_each(tmp_path):
    _cube_stl(tmp_path)
    _cube_stl(tmp_path, UNIT_CUBE_TRIANGLES[:-1], "open.stl")
    _cube_stl(tmp_path, np.concatenate([UNIT_CUBE_TRIANGLES[:-1], UNIT_CUBE_TRIANGLES[-1:, ::-1]]), "flipped.stl")
    (tmp_path / "garbage.stl").write_bytes(b"\x00\x01 this is not a mesh \xff" * 3)
    (tmp_path / "quads.obj").write_text("v 0.1 0.1 0.1\nv 0.2 0.1 0.1\nv 0.2 0.2 0.1\nv 0.1 0.2 0.1\nf 1 2 3 4\n")
    box = {"shape": "box", "min": [0.1, 0.1, 0.1], "max": [0.2, 0.2, 0.2]}
    cases = [
        ({"shape": "mesh", "file": "missing.stl", "name": "hull"}, r"obstacle 'hull'.*obstacle\[0\]\.file.*not found"),
        ({"shape": "mesh", "file": "garbage.stl"}, r"obstacle\[0\]\.file: meshio cannot read"),
        ({"shape": "mesh", "file": "quads.obj"}, r"obstacle\[0\]\.file: .* holds no triangles \(quad\)"),
        ({"shape": "mesh", "file": "open.stl"}, r"obstacle\[0\]\.file: .* not a closed surface: 3 edges"),
        ({"shape": "mesh", "file": "flipped.stl"}, r"obstacle\[0\]\.file: .* not consistently oriented"),
        ({"shape": "mesh", "file": "cube.stl", "translate": [0.25, 0.0, 0.0]},
         r"obstacle\[0\] \('file', 'scale', 'translate'\).* not inside the domain box"),
        ({**box, "max": [0.2, 0.35, 0.2], "name": "pier"}, r"obstacle\[0\] \('pier'\) \('min', 'max'\).* not inside"),
        ({**box, "max": [0.2, 0.1, 0.2]}, r"obstacle\[0\]: 'max\[1\]' \(0.1\) must be greater than 'min\[1\]'"),
        ({"shape": "box", "min": [0.1, 0.1, 0.1]}, r"obstacle\[0\]: missing key 'max'"),
        ({"shape": "mesh"}, r"obstacle\[0\]: missing key 'file'"),
        ({**box, "file": "cube.stl"}, r"obstacle\[0\]: 'file', 'scale' and 'translate' belong to shape = 'mesh'"),
        ({"shape": "mesh", "file": "cube.stl", "min": [0.0, 0.0, 0.0]}, r"obstacle\[0\]: 'min' and 'max' belong"),
        ({"shape": "cylinder"}, r"'obstacle\[0\]\.shape' must be one of 'box', 'mesh'"),
        ({**box, "layers": 0}, r"'obstacle\[0\]\.layers' must be an integer > 0"),
    ]
    for obstacle, message in cases:
        with pytest.raises(CaseError, match=message):
            make_case([obstacle], base=tmp_path)
    with pytest.raises(CaseError, match=r"set domain\.boundary = \"particles\""):
        make_case([box], boundary="reflect")
    make_case([box, {"shape": "mesh", "file": "cube.stl"}], base=tmp_path)   # and the good ones load


# --------------------------------------------------------------------------------------------------------
# The surface file of a run.


def test_run_writes_the_obstacles_surface_that_meshio_reads_back(tmp_path):
    from sph.io.run_folder import OBSTACLES_NAME
    from sph.run import run_case

    _cube_stl(tmp_path)
    import tomli_w

    from sph.config import load_case

    box = {"shape": "box", "min": [0.0, 0.2, 0.0], "max": [0.05, 0.25, 0.04]}
    document = case_document([box, {"shape": "mesh", "file": "cube.stl", "name": "cube"}])
    (tmp_path / "case.toml").write_text(tomli_w.dumps(document))   # the mesh path resolves against its folder
    case = load_case(tmp_path / "case.toml")
    folder = tmp_path / "run"
    run_case(case, get_backend("numpy"), folder, steps=2, progress=False)
    surface = meshio.read(folder / OBSTACLES_NAME)
    triangles = surface.get_cells_type("triangle")
    assert len(triangles) == 24
    owner = surface.cell_data["obstacle"][0]
    np.testing.assert_array_equal(np.bincount(owner), [12, 12])
    for index, (lower, upper) in enumerate([(box["min"], box["max"]),
                                            (CUBE_MIN, np.array(CUBE_MIN) + CUBE_SIDE)]):
        corners = surface.points[np.unique(triangles[owner == index])]
        np.testing.assert_allclose(corners.min(axis=0), lower, atol=1e-12)
        np.testing.assert_allclose(corners.max(axis=0), upper, atol=1e-12)
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]
