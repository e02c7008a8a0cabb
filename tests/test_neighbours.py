"""The paper's neighbour search (hash, sort, table of cells, 27 cells) against an O(N^2) brute force."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from backends.numpy_ref import build_cell_table, neighbour_pairs
from sph.model import Grid


def brute_force_pairs(position, radius):
    distance = cdist(position, position)
    i, j = np.nonzero(distance < radius)
    return set(zip(i.tolist(), j.tolist()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairs_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    lower, upper, radius = np.zeros(3), np.array([0.2, 0.13, 0.1]), 0.02
    n = 1500
    position = rng.uniform(lower, upper, size=(n, 3))
    # Clusters and particles exactly on cell faces and on the far walls stress the boundaries.
    position[:100] = position[0] + rng.normal(scale=0.002, size=(100, 3))
    position[100:150, 0] = 0.06  # on a cell face
    position[150:200] = upper    # on the far corner (clamped into the last cell)
    position = np.clip(position, lower, upper)
    grid = Grid.for_domain(lower, upper, radius)
    table = build_cell_table(position, grid)
    i, j, r, dx = neighbour_pairs(position, grid, table, radius)
    found = list(zip(i.tolist(), j.tolist()))
    assert len(found) == len(set(found)), "a pair was found twice"
    assert set(found) == brute_force_pairs(position, radius)
    np.testing.assert_allclose(dx, position[i] - position[j])
    np.testing.assert_allclose(r, np.linalg.norm(dx, axis=1))


def test_cell_table_is_consistent():
    rng = np.random.default_rng(5)
    position = rng.uniform(0, 1, size=(2000, 3))
    grid = Grid.for_domain((0, 0, 0), (1, 1, 1), 0.1)
    table = build_cell_table(position, grid)
    assert grid.dims == (10, 10, 10)
    assert table.count.sum() == len(position)
    assert np.all(np.diff(table.sorted_hash) >= 0)
    for cell, first, count in zip(table.cells, table.first[:-1], table.count):
        members = table.order[first:first + count]
        expected = np.floor(position[members] / 0.1).astype(int)
        hashes = expected[:, 0] + 10 * (expected[:, 1] + 10 * expected[:, 2])
        assert np.all(hashes == cell)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_boundary_pairs_equal_brute_force(dtype):
    """cross_pairs: every (fluid, boundary) pair within the radius once, boundary points outside the domain
    clamped into the edge cells as the boundary layers are."""
    from backends.numpy_ref import cross_pairs

    rng = np.random.default_rng(4)
    lower, upper, radius = np.zeros(3), np.array([0.2, 0.13, 0.1]), 0.02
    fluid = rng.uniform(lower, upper, size=(800, 3)).astype(dtype)
    wall = rng.uniform(lower - 0.015, upper + 0.015, size=(600, 3)).astype(dtype)
    grid = Grid.for_domain(lower, upper, radius)
    i, b, r, dx = cross_pairs(fluid, grid, wall, build_cell_table(wall, grid), radius)
    found = list(zip(i.tolist(), b.tolist()))
    assert len(found) == len(set(found))
    d2 = ((fluid[:, None, :] - wall[None, :, :]) ** 2).sum(axis=2)  # in dtype, as the search computes it
    expected = set(zip(*(k.tolist() for k in np.nonzero(d2 < dtype(radius) * dtype(radius)))))
    assert set(found) == expected
    assert r.dtype == dtype and dx.dtype == dtype
    np.testing.assert_array_equal(dx, fluid[i] - wall[b])


def test_empty_and_single_particle_sets():
    grid = Grid.for_domain((0, 0, 0), (1, 1, 1), 0.1)
    empty = build_cell_table(np.zeros((0, 3)), grid)
    assert empty.cells.shape == (0,) and empty.first.tolist() == [0]
    one = np.array([[0.5, 0.5, 0.5]])
    table = build_cell_table(one, grid)
    assert table.cells.tolist() == [5 + 10 * (5 + 10 * 5)] and table.count.tolist() == [1]
    i, j, r, dx = neighbour_pairs(one, grid, table, 0.1)
    assert i.tolist() == [0] and j.tolist() == [0] and r.tolist() == [0.0]


def test_mean_neighbours_from_the_pair_list_equals_the_k_d_tree_count():
    """The reference counts neighbours from its own pairs; the base class's default counts with a k-d tree."""
    from backends.numpy_ref import NumpyBackend, Workspace
    from backends.protocol import Backend
    from sph.model import ParticleState

    rng = np.random.default_rng(9)
    grid = Grid.for_domain((0, 0, 0), (0.3, 0.3, 0.3), 0.03)
    n = 3000
    state = ParticleState(position=rng.uniform(0, 0.3, size=(n, 3)), velocity=np.zeros((n, 3)),
                          acceleration=np.zeros((n, 3)), density=np.zeros(n), pressure=np.zeros(n),
                          id=np.arange(n, dtype=np.int32))
    backend, workspace = NumpyBackend(), Workspace()
    before_build = backend.mean_neighbours(state, grid, workspace)
    backend.build_grid(state, grid, workspace)
    counted = backend.mean_neighbours(state, grid, workspace)
    assert counted == before_build == pytest.approx(Backend.mean_neighbours(backend, state, grid, workspace),
                                                    rel=1e-15)
    assert counted > 5
