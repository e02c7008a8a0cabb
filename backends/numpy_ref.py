"""The reference backend: every stage written once against the array API, obviously correct first, fast second.

It defines what each stage computes; the CUDA backend is verified against it (``sph compare``). The
physical terms are the functions of sph/physics.py; this module finds the neighbour pairs and calls them.
The array namespace comes from the arrays (``array_api_compat``), so the same code runs on NumPy arrays
(:class:`NumpyBackend`, backend ``numpy``, the default reference) and on CuPy arrays on the GPU
(:class:`ReferenceGpuBackend`, backend ``reference-gpu``).

Pairs of neighbours are found as the paper does (cell hash, sort, table of cells, the 27 surrounding cells),
then every sum over neighbours is a scatter-add over the explicit list of (i, j) pairs. The three cells
ix-1..ix+1 of one row of the grid are consecutive hashes, so their particles are one contiguous run of the
sorted table: each particle looks up 9 runs instead of 27 cells.

Boundary particles (``domain.boundary = "particles"``, sph/boundary.py) have their own cell table over the
same grid, built once in ``allocate``; each step, every fluid particle searches all 9 of its row-runs in it
(fluid-boundary pairs are not symmetric, so the half scheme of the fluid pairs does not apply).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import array_api_compat
import numpy as np

from sph import physics
from sph.kernels import get_kernel
from sph.model import Clock, Grid, Parameters, ParticleState

from .protocol import Backend

# Bound on candidate pairs examined at once, so memory stays modest at 10^6 particles.
CANDIDATES_PER_CHUNK = 4_000_000


@dataclass
class CellTable:
    """The broad phase of one step (arrays of the positions' namespace).

    order:       (N,) int64, particle indices sorted by cell hash (stable)
    sorted_hash: (N,) int64, the hashes in that order
    cells:       (C,) int64, the occupied cells' hashes, increasing
    first:       (C+1,) int64, first entry of each occupied cell in the sorted table; first[C] = N
    count:       (C,) int64, particles in each occupied cell
    """

    order: Any
    sorted_hash: Any
    cells: Any
    first: Any
    count: Any


@dataclass
class Workspace:
    """Per-step data shared by the stages: the cell table and the neighbour pairs it yields."""

    table: CellTable | None = None
    pair_i: Any = None   # (P,) int64, one particle of each unordered neighbour pair
    pair_j: Any = None   # (P,) int64, the other (i != j; the self term is added apart)
    pair_r: Any = None   # (P,) distances |x_i - x_j| in m
    pair_dx: Any = None  # (P, 3) x_i - x_j in m
    # Boundary particles (domain.boundary = "particles"); None without them. Built once in allocate.
    boundary_position: Any = None             # (B, 3) m (boundary_table.order sorts them by cell)
    boundary_psi: Any = None                  # (B,) kg, Psi_b = rho0 V_b
    boundary_table: CellTable | None = None   # static: the boundary never moves
    # Fluid-boundary pairs of this step (every fluid particle i and boundary particle b with r_ib < R).
    wall_i: Any = None    # (Q,) int64 fluid particle
    wall_b: Any = None    # (Q,) int64 boundary particle
    wall_r: Any = None    # (Q,) |x_i - x_b| in m
    wall_dx: Any = None   # (Q, 3) x_i - x_b in m
    # fluid.density = "continuity": d rho_i/dt of the last forces pass, (N,) kg/(m^3 s); None otherwise.
    density_rate: Any = None
    # domain.boundary = "dynamic": the boundary particles' evolved density (B,) kg/m^3 (ParticleState's
    # boundary_density while the run is on the backend), their pressure from it (B,) Pa, and d rho_b/dt of the
    # last forces pass (B,) kg/(m^3 s); None otherwise.
    boundary_density: Any = None
    boundary_pressure: Any = None
    boundary_rate: Any = None
    # time.dt = "auto": max_ij |h v_ij . x_ij / (r^2 + eta^2)| of the last forces pass (m/s), for the step.
    max_approach: float = 0.0
    # The clock of adaptive or Verlet stepping (None for the paper's fixed-step Euler: time = step dt).
    clock: Clock | None = None


def _device(array):
    return array_api_compat.device(array)


def _gather(values, index):
    """values[index] for a 1-D ``values`` and an ``index`` of any shape (the standard's take is 1-D only)."""
    xp = physics.namespace(values, index)
    return xp.reshape(xp.take(values, xp.reshape(index, (-1,))), index.shape)


def cell_coordinates(position, grid: Grid):
    """(N, 3) int64 cell of each particle, clamped into the grid (a particle on the far wall is in the last
    cell). Computed in the positions' dtype, as the CUDA kernels do, so a particle on a cell face falls in the
    same cell on every backend."""
    xp = physics.namespace(position)
    origin = xp.asarray(grid.origin, dtype=position.dtype, device=_device(position))
    cells = xp.astype(xp.floor((position - origin) / grid.cell_size), xp.int64)
    last = xp.asarray([d - 1 for d in grid.dims], dtype=xp.int64, device=_device(position))
    return xp.minimum(xp.maximum(cells, 0), last)


def cell_hash(cells, grid: Grid):
    """Linear cell index ix + nx (iy + ny iz): the paper's hash."""
    nx, ny, _ = grid.dims
    return cells[..., 0] + nx * (cells[..., 1] + ny * cells[..., 2])


def build_cell_table(position, grid: Grid) -> CellTable:
    """Hash, stable sort by hash, and the table of occupied cells (hash, first, count)."""
    xp = physics.namespace(position)
    hashes = cell_hash(cell_coordinates(position, grid), grid)
    order = xp.argsort(hashes, stable=True)
    sorted_hash = xp.take(hashes, order)
    n = sorted_hash.shape[0]
    # A cell starts where the sorted hash changes (the first entry starts one if there is any).
    starts = xp.concat([xp.ones((min(n, 1),), dtype=xp.bool, device=_device(position)),
                        sorted_hash[1:] != sorted_hash[:-1]])
    first = xp.astype(xp.nonzero(starts)[0], xp.int64)
    cells = xp.take(sorted_hash, first)
    first = xp.concat([first, xp.asarray([n], dtype=xp.int64, device=_device(position))])
    return CellTable(order, sorted_hash, cells, first, first[1:] - first[:-1])


# Rows of cells searched from a particle's cell, as (dy, dz): its own row, then the four rows whose every
# cell hashes higher. Each unordered pair of neighbours is then met exactly once (Newton's third law does
# the other half); in the own row only partners later in the sorted table count.
HALF_ROWS = ((0, 0), (1, 0), (-1, 1), (0, 1), (1, 1))
# All nine rows (dy, dz) around a cell: the search of another particle set (the boundary), where no pair
# is met twice.
ALL_ROWS = tuple((dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1))


def _row_runs(cells, grid: Grid, table: CellTable, row_offsets):
    """The runs of the sorted table that hold cells ix-1..ix+1 of the rows (iy + dy, iz + dz) around each cell.

    ``cells`` (N, 3) are cell coordinates, ``row_offsets`` R pairs (dy, dz). Returns begin, end (N, R): the
    first and one-past-last sorted entry of each run, and valid (N, R): the row lies in the grid.
    """
    xp = physics.namespace(cells)
    nx, ny, nz = grid.dims
    dy = xp.asarray([row[0] for row in row_offsets], dtype=xp.int64, device=_device(cells))
    dz = xp.asarray([row[1] for row in row_offsets], dtype=xp.int64, device=_device(cells))
    row_y = cells[:, 1:2] + dy
    row_z = cells[:, 2:3] + dz
    valid = (row_y >= 0) & (row_y < ny) & (row_z >= 0) & (row_z < nz)
    x_lo = xp.maximum(cells[:, 0:1] - 1, 0)
    x_hi = xp.minimum(cells[:, 0:1] + 1, nx - 1)
    row_base = nx * (row_y + ny * row_z)
    begin = _gather(table.first, xp.searchsorted(table.cells, row_base + x_lo, side="left"))
    end = _gather(table.first, xp.searchsorted(table.cells, row_base + x_hi, side="right"))
    return begin, end, valid


def _candidate_chunks(begin, counts):
    """Yield (s_i, s_j): every candidate pair of a query i and a table entry s_j in the runs
    [begin, begin + counts) of i's rows, in chunks of about CANDIDATES_PER_CHUNK, so memory stays bounded.
    ``begin`` and ``counts`` are (N, R)."""
    xp = physics.namespace(begin, counts)
    n, rows = counts.shape
    per_particle = xp.sum(counts, axis=1)
    counts, begin = xp.reshape(counts, (-1,)), xp.reshape(begin, (-1,))
    limit = xp.asarray([CANDIDATES_PER_CHUNK], dtype=per_particle.dtype, device=_device(counts))
    start = 0
    while start < n:
        budget = xp.cumulative_sum(per_particle[start:])
        stop = start + max(1, int(xp.searchsorted(budget, limit, side="right")[0]))
        c = counts[rows * start:rows * stop]
        run_start = xp.cumulative_sum(c) - c   # each run's first candidate, counted from the chunk's start
        total = int(run_start[-1] + c[-1])
        # The run each candidate lies in: runs repeated by their counts. CuPy's repeat takes no array of
        # counts, so the candidates count the starts of the non-empty runs up to them, with the counting
        # (unweighted bincount) that NumPy and CuPy have and the standard lacks.
        nonempty = xp.nonzero(c > 0)[0]
        native = array_api_compat.array_namespace(c, use_compat=False)
        starts_up_to = xp.cumulative_sum(native.bincount(xp.take(run_start, nonempty), minlength=total))
        run = xp.take(nonempty, starts_up_to - 1)
        candidate = xp.arange(total, dtype=xp.int64, device=_device(counts))
        s_i = start + run // rows
        s_j = xp.take(begin[rows * start:rows * stop] - run_start, run) + candidate
        yield s_i, s_j
        start = stop


def _close_pairs(chunks, query_x, table_x, radius: float, query_index, table_index):
    """Keep the candidate pairs closer than ``radius``; returns (i, j, r, dx) with i = query_index[s_i],
    j = table_index[s_j], dx = x_i - x_j. ``query_x`` and ``table_x`` are lists of three coordinate arrays."""
    xp = physics.namespace(query_x[0], table_x[0])
    radius2 = radius * radius
    pieces = []
    for s_i, s_j in chunks:
        d = [xp.take(query_x[axis], s_i) - xp.take(table_x[axis], s_j) for axis in range(3)]
        r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        keep = xp.nonzero(r2 < radius2)[0]
        pieces.append((xp.take(query_index, xp.take(s_i, keep)), xp.take(table_index, xp.take(s_j, keep)),
                       xp.sqrt(xp.take(r2, keep)), xp.stack([xp.take(component, keep) for component in d], axis=1)))
    if not pieces:
        dtype, device = query_x[0].dtype, _device(query_x[0])
        return (xp.empty((0,), dtype=xp.int64, device=device), xp.empty((0,), dtype=xp.int64, device=device),
                xp.empty((0,), dtype=dtype, device=device), xp.empty((0, 3), dtype=dtype, device=device))
    i, j, r, dx = (xp.concat(parts) for parts in zip(*pieces))
    return i, j, r, dx


def half_neighbour_pairs(position, grid: Grid, table: CellTable, radius: float):
    """Each unordered pair {i, j}, i != j, with |x_i - x_j| < radius, once, through the 27 surrounding cells.

    Returns (i, j, r, dx): i, j (P,) int64 particle indices, r (P,) distances in m, dx (P, 3) = x_i - x_j.
    ``radius`` must not exceed the cell size. The three cells ix-1..ix+1 of a row are consecutive hashes,
    so each row is one run [begin, end) of the sorted table.
    """
    xp = physics.namespace(position)
    n = position.shape[0]
    order = table.order
    cells = xp.take(cell_coordinates(position, grid), order, axis=0)   # (N, 3), sorted order
    begin, end, valid = _row_runs(cells, grid, table, HALF_ROWS)
    later = xp.arange(1, n + 1, dtype=xp.int64, device=_device(position))
    begin[:, 0] = xp.maximum(begin[:, 0], later)                       # own row: later partners only
    counts = xp.where(valid, xp.maximum(end - begin, 0), 0)
    sorted_x = [xp.take(position[:, axis], order) for axis in range(3)]
    return _close_pairs(_candidate_chunks(begin, counts), sorted_x, sorted_x, radius, order, order)


def cross_pairs(position, grid: Grid, other, table: CellTable, radius: float):
    """Every pair (i, b) of a particle i of ``position`` and a particle b of ``other`` with |x_i - x_b| < radius.

    ``table`` is the cell table of ``other`` (over the same grid); each particle of ``position`` searches the
    nine row-runs (ix-1..ix+1 of rows iy-1..iy+1, iz-1..iz+1) of its cell. Returns (i, b, r, dx): i, b (Q,)
    int64 indices into ``position`` and ``other``, r (Q,) distances in m, dx (Q, 3) = x_i - x_b.
    ``radius`` must not exceed the cell size.
    """
    xp = physics.namespace(position, other)
    begin, end, valid = _row_runs(cell_coordinates(position, grid), grid, table, ALL_ROWS)
    counts = xp.where(valid, xp.maximum(end - begin, 0), 0)
    query_x = [position[:, axis] for axis in range(3)]
    other_x = [xp.take(other[:, axis], table.order) for axis in range(3)]
    query_index = xp.arange(position.shape[0], dtype=xp.int64, device=_device(position))
    return _close_pairs(_candidate_chunks(begin, counts), query_x, other_x, radius, query_index, table.order)


def neighbour_pairs(position, grid: Grid, table: CellTable, radius: float):
    """All ordered pairs (i, j) with |x_i - x_j| < radius, i == j included: the full neighbour lists."""
    xp = physics.namespace(position)
    i, j, r, dx = half_neighbour_pairs(position, grid, table, radius)
    own = xp.arange(position.shape[0], dtype=xp.int64, device=_device(position))
    return (xp.concat([i, j, own]), xp.concat([j, i, own]),
            xp.concat([r, r, xp.zeros(own.shape, dtype=r.dtype, device=_device(r))]),
            xp.concat([dx, -dx, xp.zeros((own.shape[0], 3), dtype=dx.dtype, device=_device(dx))]))


class ReferenceBackend(Backend):
    """The reference implementation of every stage (backends/protocol.py), on the arrays of ``native``.

    ``native`` is the array library (NumPy or CuPy) whose arrays the state lives in; the stages see only its
    array-API namespace (``self.xp``), so :class:`NumpyBackend` and :class:`ReferenceGpuBackend` differ only in
    where the arrays live and how they come back to the host.
    """

    def __init__(self, dtype: str, native):
        self.dtype = np.dtype(dtype)
        self.xp = array_api_compat.array_namespace(native.empty(0))

    def upload(self, host: ParticleState) -> ParticleState:
        def convert(name, array):
            return self.xp.asarray(array, dtype=self.xp.int32 if name == "id" else self.dtype, copy=True)

        return host.replace(**{name: convert(name, a) for name, a in host.arrays().items()})

    def download(self, state: ParticleState) -> ParticleState:
        return state.map_arrays(lambda a: np.array(self.to_numpy(a), copy=True))

    def allocate(self, count: int, grid: Grid, params: Parameters, boundary=None) -> Workspace:
        """An empty workspace; with ``boundary`` (a :class:`sph.boundary.BoundaryParticles`), its particles in
        this backend's dtype and their cell table over ``grid``, built once (the boundary never moves).
        Boundary particles outside the domain are clamped into the edge cells by the hash, as fluid
        particles are, so the 27-cell search still finds every pair within R."""
        workspace = Workspace()
        if boundary is not None and boundary.count:
            position = self.xp.asarray(boundary.position, dtype=self.dtype, copy=True)
            workspace.boundary_position = position
            workspace.boundary_psi = self.xp.asarray(boundary.psi, dtype=self.dtype, copy=True)
            workspace.boundary_table = build_cell_table(position, grid)
        return workspace

    def upload_terrain(self, terrain):
        """The terrain's maps as arrays of this backend in its dtype (origin and spacing stay on the host)."""
        return terrain.astype(self.dtype).with_arrays(lambda a: self.xp.asarray(a))

    # --- stages ------------------------------------------------------------------------------------------

    def build_grid(self, state: ParticleState, grid: Grid, workspace: Workspace) -> None:
        workspace.table = build_cell_table(state.position, grid)
        workspace.pair_i, workspace.pair_j, workspace.pair_r, workspace.pair_dx = half_neighbour_pairs(
            state.position, grid, workspace.table, grid.cell_size)
        if workspace.boundary_table is not None:
            workspace.wall_i, workspace.wall_b, workspace.wall_r, workspace.wall_dx = cross_pairs(
                state.position, grid, workspace.boundary_position, workspace.boundary_table, grid.cell_size)

    def density_pressure(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        """rho_i by the kernel sum (2) over the fluid neighbours (physics.fluid_density), plus the boundary
        particles' sum_b Psi_b W(r_ib) (physics.boundary_density) if any; P_i by the EOS (5)
        (physics.equation_of_state), clamped at 0 with ``negative_pressure = "clamp"``. With ``density =
        "continuity"`` rho_i is the evolved one and only P_i is computed; dynamic boundary particles get
        P_b from their evolved rho_b by the same EOS."""
        xp = self.xp
        kernel = get_kernel(params.kernel)
        R = self.dtype.type(params.support_radius)
        n = state.count
        if params.dynamic_boundary and workspace.boundary_table is not None:
            workspace.boundary_pressure = self._pressure(workspace.boundary_density, params)
        if params.density == "continuity":
            # The density is evolved (forces_and_move integrates it): only the EOS of the current rho.
            state.pressure[:] = self._pressure(state.density, params)
            return
        state.density[:] = physics.fluid_density(kernel, workspace.pair_i, workspace.pair_j, workspace.pair_r,
                                                 n, params.particle_mass, R)
        if workspace.boundary_table is not None:
            state.density += physics.boundary_density(kernel, workspace.wall_i, workspace.wall_r,
                                                      xp.take(workspace.boundary_psi, workspace.wall_b), n, R)
        state.pressure[:] = self._pressure(state.density, params)

    @staticmethod
    def _pressure(density, params: Parameters):
        return physics.equation_of_state(density, params.rest_density, params.stiffness,
                                         params.clamp_negative_pressure, params.eos, params.gamma)

    def forces(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        """a_i = sum_j [ -m Pi_ij F(r_ij) (x_i - x_j) + mu m / (rho_i rho_j) L(r_ij) (v_j - v_i) ] + g
        (physics.pressure_coefficient, physics.viscosity_coefficient, physics.pair_forces), with Pi_ij of
        ``params.pressure_force`` (physics.pressure_term); with ``viscosity_model = "artificial"`` the laminar
        term gives way to Monaghan's -m Pi^visc_ij F(r_ij) (x_i - x_j) (physics.artificial_viscosity_coefficient,
        c0 = sqrt(k), h = R / support_ratio), added to the pressure coefficient; plus the boundary particles' pressure force
        -sum_b Psi_b (P_i / rho_i^2) F(r_ib) (x_i - x_b) if any (physics.boundary_pressure_coefficient). With
        ``density = "continuity"``, d rho_i/dt too, into ``workspace.density_rate``: the continuity rate, the
        density diffusion (less its hydrostatic part with ``diffusion = "fourtakas"``: physics.density_diffusion,
        physics.hydrostatic_density_difference) and the boundary's share."""
        xp = self.xp
        kernel = get_kernel(params.kernel)
        i, j, r, dx = workspace.pair_i, workspace.pair_j, workspace.pair_r, workspace.pair_dx
        R = self.dtype.type(params.support_radius)
        rho, p, v = state.density, state.pressure, state.velocity
        m = params.particle_mass
        rho_i, rho_j = xp.take(rho, i), xp.take(rho, j)
        pressure_coeff = physics.pressure_coefficient(params.pressure_force, m, xp.take(p, i), rho_i,
                                                      xp.take(p, j), rho_j, kernel.grad_factor(r, R))
        dv = xp.take(v, j, axis=0) - xp.take(v, i, axis=0)
        if params.viscosity_model == "artificial":
            # Monaghan's viscosity acts along x_i - x_j, as the pressure does: one coefficient of both.
            h = params.smoothing_length
            pressure_coeff = pressure_coeff + physics.artificial_viscosity_coefficient(
                params.alpha, math.sqrt(params.stiffness), h, m, dx, dv, r, rho_i, rho_j, kernel.grad_factor(r, R))
            viscous_coeff = xp.zeros_like(pressure_coeff)
        else:
            viscous_coeff = physics.viscosity_coefficient(params.viscosity, m, rho_i, rho_j,
                                                          kernel.laplacian(r, R))
        n = state.count
        for axis, component in enumerate(physics.pair_forces(pressure_coeff, viscous_coeff, i, j, dx, dv, n,
                                                             params.gravity)):
            state.acceleration[:, axis] = component
        if workspace.boundary_table is not None and params.dynamic_boundary:
            self._dynamic_boundary_forces(state, params, workspace, kernel)
        elif workspace.boundary_table is not None:
            wi = workspace.wall_i
            wall_coeff = physics.boundary_pressure_coefficient(
                xp.take(workspace.boundary_psi, workspace.wall_b), xp.take(p, wi), xp.take(rho, wi),
                kernel.grad_factor(workspace.wall_r, R))
            for axis, component in enumerate(physics.boundary_forces(wall_coeff, wi, workspace.wall_dx, n)):
                state.acceleration[:, axis] += component
        if params.density == "continuity":
            h = params.smoothing_length
            grad = kernel.grad_factor(r, R)
            rate = physics.continuity_rate(m, i, j, dx, dv, grad, n)
            if params.delta:
                # The hydrostatic density difference in the state's float type, as the CUDA kernels round it.
                hydrostatic = physics.hydrostatic_density_difference(
                    dx, params.gravity, self.dtype.type(params.rest_density), self.dtype.type(params.stiffness)
                ) if params.diffusion == "fourtakas" else 0.0
                rate = rate + physics.density_diffusion(params.delta, h, math.sqrt(params.stiffness), m, rho, i, j,
                                                        r, grad, n, hydrostatic)
            if workspace.boundary_table is not None:
                wi = workspace.wall_i
                rate = rate + physics.boundary_continuity_rate(
                    xp.take(workspace.boundary_psi, workspace.wall_b), wi, workspace.wall_dx,
                    xp.take(v, wi, axis=0), kernel.grad_factor(workspace.wall_r, R), n)
            workspace.density_rate = rate
        if params.adaptive:
            h = params.smoothing_length
            approach = physics.max_approach_rate(h, dx, dv, r)
            if workspace.boundary_table is not None:
                velocity_i = xp.take(v, workspace.wall_i, axis=0)  # v_b - v_i = -v_i
                approach = max(approach, physics.max_approach_rate(h, workspace.wall_dx, -velocity_i,
                                                                   workspace.wall_r))
            workspace.max_approach = approach

    def _dynamic_boundary_forces(self, state: ParticleState, params: Parameters, workspace: Workspace,
                                 kernel) -> None:
        """The dynamic boundary particles b met as fixed fluid neighbours (v_b = 0, mass m, their own rho_b and
        P_b; Crespo et al. 2007): the pressure and viscous terms of ``forces`` for each fluid-boundary pair
        (physics.dynamic_boundary_forces), and d rho_b/dt (physics.dynamic_boundary_rate) into
        ``workspace.boundary_rate``, with ``params.boundary_diffusion`` the diffusion's share in it
        (physics.boundary_density_diffusion). The fluid's own diffusion acts between fluid particles only."""
        xp = self.xp
        R = self.dtype.type(params.support_radius)
        m = params.particle_mass
        wi, wb, wr, wdx = workspace.wall_i, workspace.wall_b, workspace.wall_r, workspace.wall_dx
        rho_i, p_i = xp.take(state.density, wi), xp.take(state.pressure, wi)
        rho_b, p_b = xp.take(workspace.boundary_density, wb), xp.take(workspace.boundary_pressure, wb)
        velocity_i = xp.take(state.velocity, wi, axis=0)
        grad = kernel.grad_factor(wr, R)
        pressure_coeff = physics.pressure_coefficient(params.pressure_force, m, p_i, rho_i, p_b, rho_b, grad)
        if params.viscosity_model == "artificial":
            h = params.smoothing_length
            pressure_coeff = pressure_coeff + physics.artificial_viscosity_coefficient(
                params.alpha, math.sqrt(params.stiffness), h, m, wdx, -velocity_i, wr, rho_i, rho_b, grad)
            viscous_coeff = xp.zeros_like(pressure_coeff)
        else:
            viscous_coeff = physics.viscosity_coefficient(params.viscosity, m, rho_i, rho_b, kernel.laplacian(wr, R))
        n = state.count
        for axis, component in enumerate(physics.dynamic_boundary_forces(pressure_coeff, viscous_coeff, wi, wdx,
                                                                         velocity_i, n)):
            state.acceleration[:, axis] += component
        boundary_count = workspace.boundary_density.shape[0]
        workspace.boundary_rate = physics.dynamic_boundary_rate(m, wi, wb, wdx, velocity_i, grad, boundary_count)
        if params.boundary_diffusion:
            workspace.boundary_rate = workspace.boundary_rate + physics.boundary_density_diffusion(
                params.delta, params.smoothing_length, math.sqrt(params.stiffness), m, wb, wdx, rho_b, rho_i, wr,
                grad, boundary_count, params.gravity, self.dtype.type(params.rest_density),
                self.dtype.type(params.stiffness))

    def forces_and_move(self, state: ParticleState, params: Parameters, workspace: Workspace, terrain) -> None:
        """forces, then the time step. The paper's fixed-step Euler: move_particles, then with ``density =
        "continuity"`` also rho^{n+1} = rho^n + dt d rho/dt (physics.continuity_rate, physics.density_diffusion,
        physics.boundary_continuity_rate). With the clock (adaptive dt or Verlet): ``_clocked_step``."""
        self.forces(state, params, workspace)
        if workspace.clock is not None:
            self._clocked_step(state, params, workspace, terrain)
            return
        self.move_particles(state, params, terrain)
        if params.density == "continuity":
            state.density[:] = state.density + self.dtype.type(params.dt) * workspace.density_rate

    def _clocked_step(self, state: ParticleState, params: Parameters, workspace: Workspace, terrain) -> None:
        """The step after the forces with the workspace's clock: dt (fixed, or chosen by physics.time_step and
        shortened by physics.step_toward to land on the clock's stop time; skipped once there or after a step
        below dt_min), then semi-implicit Euler or Verlet (physics.verlet_update, physics.verlet_position;
        Euler on steps k % verlet_every == 0) of x, v and an evolved rho, the dynamic boundary's
        rho_b += dt d rho_b/dt (kept >= rho0; forward Euler in both integrators), the collisions, the clock."""
        clock = workspace.clock
        if clock.too_small:
            return
        if params.adaptive:
            chosen = physics.time_step(params.cfl, params.smoothing_length, self._max_acceleration(state),
                                       self._max_sound_speed(state, params), workspace.max_approach,
                                       params.viscosity / params.rest_density)
            if chosen < params.dt_min and clock.time < clock.stop_time:
                clock.too_small = chosen
                return
            dt, new_time = physics.step_toward(chosen, clock.time, clock.stop_time)
            if dt == 0.0:
                return
        else:
            dt, new_time = params.dt, (clock.step + 1) * params.dt
        step_dt = self.dtype.type(dt)
        if params.integrator == "verlet":
            euler = clock.step % params.verlet_every == 0
            position = physics.verlet_position(state.position, state.velocity, state.acceleration, step_dt)
            velocity, state.previous_velocity[:] = physics.verlet_update(
                state.velocity, state.previous_velocity, state.acceleration, step_dt, euler)
            state.position[:], state.velocity[:] = position, velocity
            if params.density == "continuity":
                density, state.previous_density[:] = physics.verlet_update(
                    state.density, state.previous_density, workspace.density_rate, step_dt, euler)
                state.density[:] = density
        else:
            physics.integrate(state.position, state.velocity, state.acceleration, step_dt)
            if params.density == "continuity":
                state.density[:] = state.density + step_dt * workspace.density_rate
        if params.dynamic_boundary and workspace.boundary_rate is not None:
            workspace.boundary_density[:] = physics.dynamic_boundary_density(
                workspace.boundary_density + step_dt * workspace.boundary_rate, params.rest_density)
        self.collide(state, params, terrain)
        clock.time, clock.step, clock.dt = new_time, clock.step + 1, dt

    def _max_acceleration(self, state: ParticleState) -> float:
        """max_i |a_i| (m/s^2) of the last forces pass, gravity included; 0 without particles."""
        xp = self.xp
        if state.count == 0:
            return 0.0
        return float(xp.sqrt(xp.max(xp.sum(state.acceleration * state.acceleration, axis=1))))

    def _max_sound_speed(self, state: ParticleState, params: Parameters) -> float:
        """max_i c_i = sqrt(dP/drho) at rho_i (m/s) (physics.eos_slope)."""
        xp = self.xp
        if state.count == 0:
            return math.sqrt(params.stiffness)
        slope = physics.eos_slope(state.density, params.rest_density, params.stiffness, params.eos, params.gamma)
        return float(xp.sqrt(xp.max(slope)))

    # --- protocol: the clock ------------------------------------------------------------------------------

    def set_boundary_density(self, workspace: Workspace, density) -> None:
        workspace.boundary_density = self.xp.asarray(density, dtype=self.dtype, copy=True)

    def boundary_density(self, workspace: Workspace) -> np.ndarray:
        return np.array(self.to_numpy(workspace.boundary_density), copy=True)

    def start_clock(self, workspace: Workspace, time: float, step: int) -> None:
        workspace.clock = Clock(time=float(time), step=int(step))

    def clock(self, workspace: Workspace) -> Clock:
        return dataclasses.replace(workspace.clock)

    def stop_clock_at(self, workspace: Workspace, stop_time: float) -> None:
        workspace.clock.stop_time = float(stop_time)

    def integrate(self, state: ParticleState, params: Parameters) -> None:
        """Semi-implicit Euler (7)-(8) (physics.integrate), dt in the state's dtype."""
        physics.integrate(state.position, state.velocity, state.acceleration, self.dtype.type(params.dt))

    def collide(self, state: ParticleState, params: Parameters, terrain) -> None:
        """The terrain's collision rule (sph.terrain.collide_with_terrain) if any, then the box walls
        (physics.collide_with_box)."""
        if terrain is not None:
            from sph.terrain import collide_with_terrain

            collide_with_terrain(self.xp, state.position, state.velocity, terrain)
        physics.collide_with_box(state.position, state.velocity, params.domain_min, params.domain_max,
                                 params.wall_restitution)

    # --- inspection ----------------------------------------------------------------------------------------

    def mean_neighbours(self, state: ParticleState, grid: Grid, workspace: Workspace) -> float:
        """2 P / N from the P unordered pairs within the support radius that the last ``build_grid`` found (the
        bench builds the grid right before asking); searched anew if no build has run yet."""
        if state.count == 0:
            return 0.0
        pairs = workspace.pair_i
        if pairs is None:
            pairs = half_neighbour_pairs(state.position, grid, build_cell_table(state.position, grid),
                                         grid.cell_size)[0]
        return 2.0 * pairs.shape[0] / state.count


class NumpyBackend(ReferenceBackend):
    """The reference on NumPy arrays (backend ``numpy``): the default reference, float64 unless told."""

    name = "numpy"

    def __init__(self, dtype: str = "float64"):
        super().__init__(dtype, np)

    def device_name(self) -> str:
        return "CPU (NumPy reference)"

    def to_numpy(self, array) -> np.ndarray:
        return np.asarray(array)


class ReferenceGpuBackend(ReferenceBackend):
    """The same reference code on CuPy arrays on the GPU (backend ``reference-gpu``), float64 unless told: a
    third implementation to set against the NumPy reference and the CUDA kernels (``sph compare``)."""

    name = "reference-gpu"

    def __init__(self, dtype: str = "float64"):
        import cupy

        super().__init__(dtype, cupy)
        self._cupy = cupy

    def device_name(self) -> str:
        name = self._cupy.cuda.runtime.getDeviceProperties(self._cupy.cuda.Device().id)["name"]
        return f"{name.decode() if isinstance(name, bytes) else name} (reference on CuPy)"

    def to_numpy(self, array) -> np.ndarray:
        return self._cupy.asnumpy(array)

    def synchronize(self) -> None:
        self._cupy.cuda.get_current_stream().synchronize()
