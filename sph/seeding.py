"""Initial particles: fluid bodies filled with a simple cubic lattice of the case's spacing.

A simple cubic lattice of spacing s gives each particle the volume s^3, so a particle mass
m = rho0 s^3 puts the bodies at rest density. With the paper's Table 2 (m = 0.0008 kg, rho0 = 1000 kg/m^3)
s = 9.283 mm.

With dynamic boundary particles (``domain.boundary = "dynamic"``, whose density is state, as the fluid's is with
the continuity density it requires) the boundary starts at the hydrostatic pressure of the water at rest that
it holds (:func:`hydrostatic_start`): a dynamic boundary particle gains pressure only from fluid that moves
towards it, so a boundary started at rho0 (P_b = 0) is pressed into by the water it holds until it is dense
enough, and in a corner of the tank, where each boundary particle has a fraction of the fluid neighbours a
flat wall's has, the water reaches the wall planes first (docs/validation.md).
"""

from __future__ import annotations

import numpy as np

from .config import BoxBody, Case, SphereBody
from .model import Parameters, ParticleState


def _box_lattice(lower, upper, spacing):
    """Points s/2 inside each face of the box [lower, upper], spacing s apart; shape (n, 3)."""
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    counts = np.floor((upper - lower) / spacing + 1e-9).astype(int)
    if np.any(counts <= 0):
        return np.zeros((0, 3))
    used = counts * spacing
    start = lower + 0.5 * (upper - lower - used) + 0.5 * spacing  # centred in the box
    axes = [start[a] + spacing * np.arange(counts[a]) for a in range(3)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def _sphere_lattice(center, radius, spacing):
    """Lattice points centred on ``center`` that lie within ``radius``; shape (n, 3)."""
    n = int(np.floor(radius / spacing))
    offsets = spacing * np.arange(-n, n + 1)
    grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.einsum("ij,ij->i", grid, grid) <= radius * radius * (1 + 1e-12)
    return grid[inside] + np.asarray(center, dtype=np.float64)


def body_positions(body: SphereBody | BoxBody, spacing: float) -> np.ndarray:
    """Particle positions (n, 3) in m filling one body."""
    if isinstance(body, SphereBody):
        return _sphere_lattice(body.center, body.radius, spacing)
    return _box_lattice(body.min, body.max, spacing)


def body_particle_count(body: SphereBody | BoxBody, spacing: float) -> int:
    return len(body_positions(body, spacing))


def seed_particles(case: Case, boundary=None) -> ParticleState:
    """The initial state of ``case`` on the host (float64), particles numbered body by body.

    Where bodies overlap, a later body's particles closer than half a spacing to an earlier one's are dropped,
    so that overlapping bodies do not start at twice the density. ``boundary``: the case's boundary particles
    (sph.boundary.build_boundary) where the caller has built them already; with dynamic boundaries they are
    built here otherwise.
    """
    spacing = case.spacing
    positions, velocities = [], []
    for body in case.bodies:
        points = body_positions(body, spacing)
        if positions:
            from scipy.spatial import cKDTree

            existing = np.concatenate(positions)
            distance, _ = cKDTree(existing).query(points, k=1)
            points = points[distance > 0.5 * spacing]
        positions.append(points)
        velocities.append(np.broadcast_to(np.asarray(body.velocity, dtype=np.float64), points.shape))
    position = np.concatenate(positions)
    velocity = np.concatenate(velocities)
    del positions, points   # the bodies' own copies: 24 bytes per particle that the state does not need
    if case.obstacles:  # the bodies are filled, then the solids carved out of them (sph/obstacles.py)
        from .obstacles import carve_fluid

        keep = carve_fluid(case, position)
        position, velocity = position[keep], velocity[keep]
    state = ParticleState.at_rest(np.ascontiguousarray(position), np.ascontiguousarray(velocity),
                                  case.fluid.rest_density)
    if case.domain.boundary == "dynamic":
        if boundary is None:
            from .boundary import build_boundary

            terrain = None
            if case.terrain is not None:
                from .terrain import load_terrain

                terrain = load_terrain(case.terrain)
            boundary = build_boundary(case, terrain)
        state = hydrostatic_start(state, Parameters.from_case(case), case.spacing, boundary.position)
    return state


# A gap of more than this many spacings between two particles of one vertical column splits it into two
# columns of water.
RESTING_GAP = 1.5
# A column rests on the boundary when a boundary particle lies within this many spacings of the lattice site
# one spacing under its lowest particle (the first layer of a floor lies there exactly, a terrain's within
# s / sqrt(2) across; a side wall's first layer is s away, so water beside a wall with nothing under it falls).
SUPPORT_REACH = 0.9
# Boundary particles whose fluid neighbours are gathered at once by hydrostatic_start.
BOUNDARY_CHUNK = 50_000


def resting_depths(position, velocity, spacing: float, up, boundary_position):
    """(N,) the depth (m) of each fluid particle below the free surface of the water it is part of, where that
    water rests on the boundary; NaN elsewhere (moving, or falling free). ``up`` (3,) the unit vector against
    gravity.

    The particles at rest (zero velocity) are grouped into vertical columns, one per lattice site of the plane
    normal to ``up`` (spacing s), and each column into runs with gaps of at most RESTING_GAP s. A run rests on
    the boundary when a boundary particle lies within SUPPORT_REACH s of the site one spacing under its lowest
    particle; its free surface lies s/2 above its highest particle (the lattice cell's top face), so the depth
    of a particle is the run's top minus its height plus s/2."""
    from scipy.spatial import cKDTree

    up = np.asarray(up, dtype=np.float64)
    depth = np.full(len(position), np.nan)
    # Column by column throughout: NumPy's reductions and comparisons along axis 1 of an (N, 3) array are
    # several times slower than on its columns.
    still = (velocity[:, 0] == 0.0) & (velocity[:, 1] == 0.0) & (velocity[:, 2] == 0.0)
    resting = np.flatnonzero(still)
    if len(resting) == 0 or len(boundary_position) == 0:
        return depth
    across = np.linalg.svd(up[None, :])[2][1:]            # two unit vectors normal to up
    x = position if len(resting) == len(position) else position[resting]
    height = along(x, up)
    site_a, site_b = (np.floor(along(x, axis) / spacing + 0.5).astype(np.int64) for axis in across)
    site_a -= site_a.min()
    site_b -= site_b.min()
    site = site_a * (int(site_b.max()) + 1) + site_b    # one number per lattice site
    del site_a, site_b
    order = column_order(site, height, spacing)
    site, height = site[order], height[order]
    new_run = np.ones(len(order), dtype=bool)
    new_run[1:] = (site[1:] != site[:-1]) | (height[1:] - height[:-1] > RESTING_GAP * spacing)
    run = np.cumsum(new_run) - 1
    first = np.flatnonzero(new_run)
    top = np.maximum.reduceat(height, first)
    under = x[order[first]] - spacing * up
    # Only the boundary particles within reach of the runs' box can support one: the tree holds those.
    reach = SUPPORT_REACH * spacing
    boundary_position = np.asarray(boundary_position, dtype=np.float64)
    inside = np.ones(len(boundary_position), dtype=bool)
    for a in range(3):
        inside &= (boundary_position[:, a] >= under[:, a].min() - reach) & (
            boundary_position[:, a] <= under[:, a].max() + reach)
    supported = np.zeros(len(first), dtype=bool)
    if inside.any():
        nearest, _ = cKDTree(boundary_position[inside]).query(under, distance_upper_bound=reach)
        supported = np.isfinite(nearest)
    depth_sorted = np.where(supported[run], top[run] - height + 0.5 * spacing, np.nan)
    depth[resting[order]] = depth_sorted
    return depth


def along(x, axis) -> np.ndarray:
    """(N,) x @ axis, the coordinates of the points ``x`` (N, 3) along the unit vector ``axis`` (3,); for a
    coordinate axis (one entry +-1, the others 0: gravity along an axis) the column of x itself, signed, which
    is the product's exact value at a fraction of its cost."""
    axis = np.asarray(axis, dtype=np.float64)
    if np.count_nonzero(axis) == 1 and np.abs(axis).max() == 1.0:
        a = int(np.argmax(np.abs(axis)))
        return x[:, a] * axis[a]
    return x @ axis


def column_order(site, height, spacing: float) -> np.ndarray:
    """The permutation that sorts particles by lattice site, then by height, then by index: what
    ``np.lexsort((height, site))`` returns, found faster. One stable sort (NumPy's radix sort for integers) of
    the integer key site x layers + floor(height / (s/4)) orders each site's particles by height in quarters
    of a spacing; where that leaves every site's heights in order (a lattice's layers lie a spacing apart),
    it is lexsort's permutation exactly (equal heights share a key and keep their index order); otherwise
    the lexsort itself. 0.64 s against 3.2 s for 2.5e7 particles."""
    layer = np.floor((height - height.min()) * (4.0 / spacing)).astype(np.int64)
    layers = int(layer.max()) + 1
    if float(site.max() + 1) * layers < 2.0 ** 62:
        order = np.argsort(site * layers + layer, kind="stable")
        sorted_site, sorted_height = site[order], height[order]
        if np.all((sorted_site[1:] != sorted_site[:-1]) | (sorted_height[1:] >= sorted_height[:-1])):
            return order
    return np.lexsort((height, site))


def near_cells(points, others, width: float, chunk: int = 1 << 22) -> np.ndarray:
    """(P,) True for each of ``points`` (P, 3) whose cell of a grid of cubes ``width`` wide (m) is one of the
    27 around a cell that holds one of ``others`` (Q, 3): every point within ``width`` of one of them, and a few
    up to 2 sqrt(3) ``width`` away. A cheap first cut before a tree's exact search; memory bounded by
    ``chunk`` points at a time."""
    points = np.asarray(points, dtype=np.float64)
    others = np.asarray(others, dtype=np.float64)
    near = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or len(others) == 0:
        return near
    # Column by column: a reduction along axis 0 of an (N, 3) array is several times slower in NumPy.
    lower = np.array([min(points[:, a].min(), others[:, a].min()) for a in range(3)])
    upper = np.array([max(points[:, a].max(), others[:, a].max()) for a in range(3)])
    origin = lower - width
    extent = np.floor((upper - origin) / width).astype(np.int64) + 2
    if np.prod(extent.astype(float)) >= 2.0 ** 62:
        return np.ones(len(points), dtype=bool)     # too many cells to number: no cut

    def keys(xyz):
        cell = np.floor((xyz - origin) / width).astype(np.int64)
        return (cell[:, 0] * extent[1] + cell[:, 1]) * extent[2] + cell[:, 2]

    occupied = np.unique(np.concatenate([keys(others[start:start + chunk])
                                         for start in range(0, len(others), chunk)]))
    steps = np.array([(dx * extent[1] + dy) * extent[2] + dz
                      for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], dtype=np.int64)
    around = np.unique((occupied[:, None] + steps[None, :]).ravel())
    for start in range(0, len(points), chunk):
        key = keys(points[start:start + chunk])
        found = np.minimum(np.searchsorted(around, key), len(around) - 1)
        near[start:start + chunk] = around[found] == key
    return near


def hydrostatic_start(state: ParticleState, params: Parameters, spacing: float, boundary_position):
    """``state`` with the dynamic boundary's density at the hydrostatic pressure of the water at rest that it
    holds; the fluid itself keeps rho0 and the lattice positions.

    The water's pressure at rest: P_f = rho0 |g| d_f at the depth d_f of :func:`resting_depths` (moving or
    free-falling water has none), with its density rho_f by the EOS (:func:`sph.physics.density_at_pressure`).
    Extrapolated to each boundary particle b with the hydrostatic gradient (Adami et al. 2012, eq. 27, for a
    wall at rest),

        P_b = sum_f W_bf (P_f + rho_f g . (x_b - x_f)) / sum_f W_bf      over the resting fluid f within R,

    and rho_b = max(rho0, the density of P_b), the floor the step keeps (sph.physics.dynamic_boundary_density);
    rho0 where no resting fluid is near. Returns the state with ``boundary_density`` (B,) in the order of
    ``boundary_position`` (sph.boundary.build_boundary's).

    Why not the fluid too: with the continuity density the density and the positions are separate state, and
    the pressure force reads a gradient right only where they agree (the particles' number density is their
    density); a column given its hydrostatic density on the uncompressed lattice balances gravity with a
    pressure gradient 2 to 2.5 % too steep (measured in the WCSPH tank), where one started at rho0 sinks by its
    compression (0.5 mm there), which brings both along together, and settles at 0.998 rho0 g
    (docs/validation.md)."""
    from scipy.spatial import cKDTree

    from . import physics
    from .kernels import get_kernel

    rho0 = params.rest_density
    gravity = np.asarray(params.gravity, dtype=np.float64)
    boundary_position = np.asarray(boundary_position, dtype=np.float64)
    boundary_density = np.full(len(boundary_position), rho0)
    g = float(np.linalg.norm(gravity))
    if g == 0.0 or state.count == 0:
        return state.replace(boundary_density=boundary_density)
    R = params.support_radius
    depth = resting_depths(state.position, state.velocity, spacing, -gravity / g, boundary_position)
    # Only the resting fluid next to the boundary contributes: its pressure and density are computed, and the
    # tree holds those particles, alone (a thin shell of a large tank's water).
    fluid = np.flatnonzero(np.isfinite(depth))
    fluid = fluid[near_cells(state.position[fluid], boundary_position, R)]
    if len(fluid):
        kernel = get_kernel(params.kernel)
        position = state.position[fluid]
        fluid_tree = cKDTree(position)
        pressure = rho0 * g * depth[fluid]                            # P_f, Pa
        fluid_density = np.asarray(physics.density_at_pressure(pressure, rho0, params.stiffness, params.eos,
                                                               params.gamma))
        # P_f + rho_f g . (x_b - x_f) = (P_f - rho_f g . x_f) + rho_f (g . x_b): the sum over f splits into
        # sum W (P_f - rho_f g . x_f) and (g . x_b) sum W rho_f, so the pairs gather two numbers per fluid
        # particle instead of its position.
        fluid_offset = pressure - fluid_density * (position @ gravity)
        weight = np.zeros(len(boundary_position))
        weighted_pressure = np.zeros(len(boundary_position))
        # Most of a tank's boundary is far from its water: the pairs are gathered for the boundary particles
        # with a resting fluid particle within R only. The queries run on every core; each chunk's pairs come
        # as a (chunk, K) table of its K nearest fluid particles, K the chunk's largest count within R.
        nearest, _ = fluid_tree.query(boundary_position, distance_upper_bound=R, workers=-1)
        wet = np.flatnonzero(np.isfinite(nearest))
        for start in range(0, len(wet), BOUNDARY_CHUNK):   # bounded memory at 10^6 particles
            rows = wet[start:start + BOUNDARY_CHUNK]
            chunk = boundary_position[rows]
            most = int(fluid_tree.query_ball_point(chunk, R, return_length=True, workers=-1).max())
            distance, index = fluid_tree.query(chunk, k=[*range(1, most + 1)], distance_upper_bound=R,
                                               workers=-1)
            b, column = np.nonzero(np.isfinite(distance))
            f = index[b, column]                            # rows of the tree, the resting fluid near the wall
            w = kernel.w(distance[b, column], R)
            weight[rows] = np.bincount(b, weights=w, minlength=len(chunk))
            weighted_pressure[rows] = (np.bincount(b, weights=w * fluid_offset[f], minlength=len(chunk))
                                       + (chunk @ gravity) * np.bincount(b, weights=w * fluid_density[f],
                                                                         minlength=len(chunk)))
        near = weight > 0
        wall_pressure = np.maximum(weighted_pressure[near] / weight[near], 0.0)
        boundary_density[near] = np.maximum(rho0, physics.density_at_pressure(
            wall_pressure, rho0, params.stiffness, params.eos, params.gamma))
    return state.replace(boundary_density=boundary_density)
