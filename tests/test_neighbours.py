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
