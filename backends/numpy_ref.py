"""The reference backend: every stage in plain NumPy, obviously correct first, fast second.

It defines what each stage computes; the GPU backend is verified against it (``sph compare``). Pairs of
neighbours are found as the paper does (cell hash, sort, table of cells, the 27 surrounding cells), then
every sum over neighbours is a ``bincount`` over the explicit list of (i, j) pairs.

The three cells ix-1..ix+1 of one row of the grid are consecutive hashes, so their particles are one
contiguous run of the sorted table: each particle looks up 9 runs instead of 27 cells.

Boundary particles (``domain.boundary = "particles"``, sph/boundary.py) have their own cell table over the
same grid, built once in ``allocate``; each step, every fluid particle searches all 9 of its row-runs in it
(fluid-boundary pairs are not symmetric, so the half scheme of the fluid pairs does not apply).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sph.kernels import get_kernel
from sph.model import Grid, Parameters
from sph.model import ParticleState

# Bound on candidate pairs examined at once, so memory stays modest at 10^6 particles.
CANDIDATES_PER_CHUNK = 4_000_000


@dataclass
class CellTable:
    """The broad phase of one step.

    order:       (N,) int64, particle indices sorted by cell hash (stable)
    sorted_hash: (N,) int64, the hashes in that order
    cells:       (C,) int64, the occupied cells' hashes, increasing
    first:       (C+1,) int64, first entry of each occupied cell in the sorted table; first[C] = N
    count:       (C,) int64, particles in each occupied cell
    """

    order: np.ndarray
    sorted_hash: np.ndarray
    cells: np.ndarray
    first: np.ndarray
    count: np.ndarray


@dataclass
class Workspace:
    """Per-step data shared by the stages: the cell table and the neighbour pairs it yields."""

    table: CellTable | None = None
    pair_i: np.ndarray | None = None   # (P,) int64, one particle of each unordered neighbour pair
    pair_j: np.ndarray | None = None   # (P,) int64, the other (i != j; the self term is added apart)
    pair_r: np.ndarray | None = None   # (P,) distances |x_i - x_j| in m
    pair_dx: np.ndarray | None = None  # (P, 3) x_i - x_j in m
    # Boundary particles (domain.boundary = "particles"); None without them. Built once in allocate.
    boundary_position: np.ndarray | None = None  # (B, 3) m (boundary_table.order sorts them by cell)
    boundary_psi: np.ndarray | None = None       # (B,) kg, Psi_b = rho0 V_b
    boundary_table: CellTable | None = None      # static: the boundary never moves
    # Fluid-boundary pairs of this step (every fluid particle i and boundary particle b with r_ib < R).
    wall_i: np.ndarray | None = None    # (Q,) int64 fluid particle
    wall_b: np.ndarray | None = None    # (Q,) int64 boundary particle
    wall_r: np.ndarray | None = None    # (Q,) |x_i - x_b| in m
    wall_dx: np.ndarray | None = None   # (Q, 3) x_i - x_b in m


def cell_coordinates(position: np.ndarray, grid: Grid) -> np.ndarray:
    """(N, 3) int64 cell of each particle, clamped into the grid (a particle on the far wall is in the last cell)."""
    origin = np.asarray(grid.origin, dtype=position.dtype)
    cells = np.floor((position - origin) / position.dtype.type(grid.cell_size)).astype(np.int64)
    return np.clip(cells, 0, np.asarray(grid.dims) - 1)


def cell_hash(cells: np.ndarray, grid: Grid) -> np.ndarray:
    """Linear cell index ix + nx (iy + ny iz): the paper's hash."""
    nx, ny, _ = grid.dims
    return cells[..., 0] + nx * (cells[..., 1] + ny * cells[..., 2])


def build_cell_table(position: np.ndarray, grid: Grid) -> CellTable:
    """Hash, stable sort by hash, and the table of occupied cells (hash, first, count)."""
    hashes = cell_hash(cell_coordinates(position, grid), grid)
    order = np.argsort(hashes, kind="stable")
    sorted_hash = hashes[order]
    cells, first, count = np.unique(sorted_hash, return_index=True, return_counts=True)
    first = np.append(first, len(order)).astype(np.int64)
    return CellTable(order, sorted_hash, cells, first, count)


# Rows of cells searched from a particle's cell, as (dy, dz): its own row, then the four rows whose every
# cell hashes higher. Each unordered pair of neighbours is then met exactly once (Newton's third law does
# the other half); in the own row only partners later in the sorted table count.
HALF_ROWS = np.array([(0, 0), (1, 0), (-1, 1), (0, 1), (1, 1)])


def _row_runs(cells: np.ndarray, grid: Grid, table: CellTable, row_offsets: np.ndarray):
    """The runs of the sorted table that hold cells ix-1..ix+1 of the rows (iy + dy, iz + dz) around each cell.

    ``cells`` (N, 3) are cell coordinates, ``row_offsets`` (R, 2) the (dy, dz) of the rows. Returns begin, end
    (N, R): the first and one-past-last sorted entry of each run, and valid (N, R): the row lies in the grid.
    """
    nx, ny, nz = grid.dims
    row_y = cells[:, None, 1] + row_offsets[None, :, 0]
    row_z = cells[:, None, 2] + row_offsets[None, :, 1]
    valid = (row_y >= 0) & (row_y < ny) & (row_z >= 0) & (row_z < nz)
    x_lo = np.maximum(cells[:, 0] - 1, 0)[:, None]
    x_hi = np.minimum(cells[:, 0] + 1, nx - 1)[:, None]
    row_base = nx * (row_y + ny * row_z)
    begin = table.first[np.searchsorted(table.cells, row_base + x_lo, side="left")]
    end = table.first[np.searchsorted(table.cells, row_base + x_hi, side="right")]
    return begin, end, valid


def _candidate_chunks(begin: np.ndarray, counts: np.ndarray):
    """Yield (s_i, s_j): every candidate pair of a query i and a table entry s_j in the runs
    [begin, begin + counts) of i's rows, in chunks of about CANDIDATES_PER_CHUNK, so memory stays bounded.
    ``begin`` and ``counts`` are (N, R)."""
    n, rows = counts.shape
    per_particle = counts.sum(axis=1)
    counts, begin = counts.ravel(), begin.ravel()
    start = 0
    while start < n:
        budget = np.cumsum(per_particle[start:])
        stop = start + max(1, int(np.searchsorted(budget, CANDIDATES_PER_CHUNK, side="right")))
        c = counts[rows * start:rows * stop]
        s_i = np.repeat(np.repeat(np.arange(start, stop), rows), c)
        s_j = np.repeat(begin[rows * start:rows * stop] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))
        yield s_i, s_j
        start = stop


def _close_pairs(chunks, query_x, table_x, radius: float, query_index, table_index):
    """Keep the candidate pairs closer than ``radius``; returns (i, j, r, dx) with i = query_index[s_i],
    j = table_index[s_j], dx = x_i - x_j. ``query_x`` and ``table_x`` are lists of three coordinate arrays."""
    radius2 = radius * radius
    pieces = []
    for s_i, s_j in chunks:
        d = [query_x[axis][s_i] - table_x[axis][s_j] for axis in range(3)]
        r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        keep = np.flatnonzero(r2 < radius2)
        pieces.append((query_index[s_i[keep]], table_index[s_j[keep]], np.sqrt(r2[keep]),
                       np.stack([component[keep] for component in d], axis=1)))
    if not pieces:
        dtype = query_x[0].dtype
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, dtype), np.empty((0, 3), dtype)
    i, j, r, dx = (np.concatenate(parts) for parts in zip(*pieces))
    return i, j, r, dx


def half_neighbour_pairs(position: np.ndarray, grid: Grid, table: CellTable, radius: float):
    """Each unordered pair {i, j}, i != j, with |x_i - x_j| < radius, once, through the 27 surrounding cells.

    Returns (i, j, r, dx): i, j (P,) int64 particle indices, r (P,) distances in m, dx (P, 3) = x_i - x_j.
    ``radius`` must not exceed the cell size. The three cells ix-1..ix+1 of a row are consecutive hashes,
    so each row is one run [begin, end) of the sorted table.
    """
    n = len(position)
    order = table.order
    cells = cell_coordinates(position, grid)[order]                  # (N, 3), sorted order
    begin, end, valid = _row_runs(cells, grid, table, HALF_ROWS)
    begin[:, 0] = np.maximum(begin[:, 0], np.arange(1, n + 1))      # own row: later partners only
    counts = np.where(valid, np.maximum(end - begin, 0), 0)
    sorted_x = [np.ascontiguousarray(position[order, axis]) for axis in range(3)]
    return _close_pairs(_candidate_chunks(begin, counts), sorted_x, sorted_x, radius, order, order)


# All nine rows (dy, dz) around a cell: the search of another particle set (the boundary), where no pair
# is met twice.
ALL_ROWS = np.array([(dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1)])


def cross_pairs(position: np.ndarray, grid: Grid, other: np.ndarray, table: CellTable, radius: float):
    """Every pair (i, b) of a particle i of ``position`` and a particle b of ``other`` with |x_i - x_b| < radius.

    ``table`` is the cell table of ``other`` (over the same grid); each particle of ``position`` searches the
    nine row-runs (ix-1..ix+1 of rows iy-1..iy+1, iz-1..iz+1) of its cell. Returns (i, b, r, dx): i, b (Q,)
    int64 indices into ``position`` and ``other``, r (Q,) distances in m, dx (Q, 3) = x_i - x_b.
    ``radius`` must not exceed the cell size.
    """
    begin, end, valid = _row_runs(cell_coordinates(position, grid), grid, table, ALL_ROWS)
    counts = np.where(valid, np.maximum(end - begin, 0), 0)
    query_x = [position[:, axis] for axis in range(3)]
    other_x = [np.ascontiguousarray(other[table.order, axis]) for axis in range(3)]
    return _close_pairs(_candidate_chunks(begin, counts), query_x, other_x, radius,
                        np.arange(len(position)), table.order)


def neighbour_pairs(position: np.ndarray, grid: Grid, table: CellTable, radius: float):
    """All ordered pairs (i, j) with |x_i - x_j| < radius, i == j included: the full neighbour lists."""
    i, j, r, dx = half_neighbour_pairs(position, grid, table, radius)
    own = np.arange(len(position))
    return (np.concatenate([i, j, own]), np.concatenate([j, i, own]),
            np.concatenate([r, r, np.zeros(len(own), r.dtype)]),
            np.concatenate([dx, -dx, np.zeros((len(own), 3), dx.dtype)]))


class NumpyBackend:
    """Reference implementation of every stage (see backends/protocol.py for the contract)."""

    name = "numpy"
    xp = np

    def __init__(self, dtype: str = "float64"):
        self.dtype = np.dtype(dtype)

    def device_name(self) -> str:
        return "CPU (NumPy reference)"

    def upload(self, host: ParticleState) -> ParticleState:
        def convert(name, array):
            return np.array(array, dtype=np.int32 if name == "id" else self.dtype, copy=True)

        return host.replace(**{name: convert(name, a) for name, a in host.arrays().items()})

    def download(self, state: ParticleState) -> ParticleState:
        return state.map_arrays(lambda a: np.array(a, copy=True))

    def to_numpy(self, array) -> np.ndarray:
        return np.asarray(array)

    def synchronize(self) -> None:
        pass

    def allocate(self, count: int, grid: Grid, params: Parameters, boundary=None) -> Workspace:
        """An empty workspace; with ``boundary`` (a :class:`sph.boundary.BoundaryParticles`), its particles in
        this backend's dtype and their cell table over ``grid``, built once (the boundary never moves).
        Boundary particles outside the domain are clamped into the edge cells by the hash, as fluid
        particles are, so the 27-cell search still finds every pair within R."""
        workspace = Workspace()
        if boundary is not None and boundary.count:
            position = np.array(boundary.position, dtype=self.dtype)
            table = build_cell_table(position, grid)
            workspace.boundary_position = position
            workspace.boundary_psi = np.array(boundary.psi, dtype=self.dtype)
            workspace.boundary_table = table
        return workspace

    def upload_terrain(self, terrain):
        return terrain.astype(self.dtype) if hasattr(terrain, "astype") else terrain

    def repeat(self, stages, steps: int) -> None:
        for _ in range(steps):
            stages()

    # --- stages ------------------------------------------------------------------------------------------

    def build_grid(self, state: ParticleState, grid: Grid, workspace: Workspace) -> None:
        workspace.table = build_cell_table(state.position, grid)
        workspace.pair_i, workspace.pair_j, workspace.pair_r, workspace.pair_dx = half_neighbour_pairs(
            state.position, grid, workspace.table, grid.cell_size)
        if workspace.boundary_table is not None:
            workspace.wall_i, workspace.wall_b, workspace.wall_r, workspace.wall_dx = cross_pairs(
                state.position, grid, workspace.boundary_position, workspace.boundary_table, grid.cell_size)

    def density_pressure(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        """rho_i = m sum_j W(r_ij) over all neighbours, self included (2), + sum_b Psi_b W(r_ib) over the
        boundary particles (if any); P_i = k (rho_i - rho0) (5), clamped at 0 with ``negative_pressure = "clamp"``.

        Each unordered pair adds W to both of its particles; the self term is m W(0)."""
        kernel = get_kernel(params.kernel)
        R = self.dtype.type(params.support_radius)
        w = kernel.w(workspace.pair_r, R)
        n = state.count
        self_term = kernel.w(np.zeros(1, self.dtype), R)[0]
        sums = np.bincount(workspace.pair_i, weights=w, minlength=n) + np.bincount(workspace.pair_j, weights=w,
                                                                                    minlength=n)
        state.density[:] = params.particle_mass * (self_term + sums)
        if workspace.boundary_table is not None:
            state.density += np.bincount(workspace.wall_i, minlength=n,
                                         weights=workspace.boundary_psi[workspace.wall_b] * kernel.w(workspace.wall_r, R))
        state.pressure[:] = params.stiffness * (state.density - params.rest_density)
        if params.clamp_negative_pressure:
            np.maximum(state.pressure, 0.0, out=state.pressure)

    def forces(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        """a_i = sum_j [ -m Pi_ij F(r_ij) (x_i - x_j) + mu m / (rho_i rho_j) L(r_ij) (v_j - v_i) ] + g,

        with Pi_ij = P_i/rho_i^2 + P_j/rho_j^2 (Monaghan 1992, ``pressure_force = "monaghan"``) or
        Pi_ij = (P_i + P_j)/(2 rho_i rho_j) (Mueller et al. 2003, the paper's reading, ``"muller"``).
        On a uniform lattice sum_j V_j grad W_ij = 0, so Mueller's form is half of grad P / rho: it holds a
        column at rest only at twice the hydrostatic pressure (docs/method.md). F = (dW/dr)/r and L the viscosity kernel (sph/kernels.py). For equal masses the pair term T_ij is
        antisymmetric, T_ji = -T_ij: each unordered pair adds T to i and subtracts it from j, so total
        momentum is conserved to rounding.

        Boundary particles (if any) add a_i += -sum_b Psi_b (P_i / rho_i^2) F(r_ib) (x_i - x_b), whatever the
        ``pressure_force`` (Akinci et al. 2012, eq. 10 / m_i; sph/boundary.py); no viscosity (free slip).
        The boundary is external, so this force does not conserve the fluid's momentum.
        """
        kernel = get_kernel(params.kernel)
        i, j, r, dx = workspace.pair_i, workspace.pair_j, workspace.pair_r, workspace.pair_dx
        R = self.dtype.type(params.support_radius)
        rho, p, v = state.density, state.pressure, state.velocity
        m = params.particle_mass
        rho_ij = rho[i] * rho[j]
        if params.pressure_force == "muller":
            pressure_term = (p[i] + p[j]) / (2.0 * rho_ij)
        else:
            pressure_term = p[i] / (rho[i] * rho[i]) + p[j] / (rho[j] * rho[j])
        pressure_coeff = -m * pressure_term * kernel.grad_factor(r, R)
        viscous_coeff = (params.viscosity * m) / rho_ij * kernel.laplacian(r, R)
        dv = v[j] - v[i]
        n = state.count
        for axis in range(3):
            contribution = pressure_coeff * dx[:, axis] + viscous_coeff * dv[:, axis]
            state.acceleration[:, axis] = (np.bincount(i, weights=contribution, minlength=n)
                                           - np.bincount(j, weights=contribution, minlength=n) + params.gravity[axis])
        if workspace.boundary_table is not None:
            wi = workspace.wall_i
            wall_coeff = (-workspace.boundary_psi[workspace.wall_b] * p[wi] / (rho[wi] * rho[wi])
                          * kernel.grad_factor(workspace.wall_r, R))
            for axis in range(3):
                state.acceleration[:, axis] += np.bincount(wi, weights=wall_coeff * workspace.wall_dx[:, axis],
                                                           minlength=n)

    def integrate(self, state: ParticleState, params: Parameters) -> None:
        """Semi-implicit Euler (7)-(8): the new velocity moves the particle."""
        dt = self.dtype.type(params.dt)
        state.velocity += dt * state.acceleration
        state.position += dt * state.velocity

    def collide(self, state: ParticleState, params: Parameters, terrain) -> None:
        if terrain is not None:
            from sph.terrain import collide_with_terrain

            collide_with_terrain(np, state.position, state.velocity, terrain)
        collide_with_box(np, state.position, state.velocity, params)

    def move_particles(self, state: ParticleState, params: Parameters, terrain) -> None:
        self.integrate(state, params)
        self.collide(state, params, terrain)

    def forces_and_move(self, state: ParticleState, params: Parameters, workspace, terrain) -> None:
        self.forces(state, params, workspace)
        self.move_particles(state, params, terrain)


def collide_with_box(xp, position, velocity, params: Parameters) -> None:
    """Clamp particles into the domain box; a particle that crossed a wall moving outwards has its normal
    velocity reversed and scaled by the wall restitution e (v_n <- -e v_n). In place."""
    e = params.wall_restitution
    for axis in range(3):
        x, v = position[:, axis], velocity[:, axis]
        low = x < params.domain_min[axis]
        high = x > params.domain_max[axis]
        v[:] = xp.where((low & (v < 0)) | (high & (v > 0)), -e * v, v)
        x[:] = xp.clip(x, params.domain_min[axis], params.domain_max[axis])
