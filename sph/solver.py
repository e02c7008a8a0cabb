"""The SPH step, written once; a backend supplies each stage.

One step (Shapovalova & Forsyuk 2012, sections 2-3; docs/method.md gives every equation):

1. ``build_grid``: hash each particle to its cell (cell size = support radius), sort by cell, build the
   table of cells (first particle, count): the paper's broad phase.
2. ``density_pressure``: rho_i = sum_j m W(r_ij) (2), P_i = k (rho_i - rho0) (5), optionally clamped at 0.
3. ``forces``: a_i = -sum_j m (P_i/rho_i^2 + P_j/rho_j^2) grad W_ij   (or Mueller's (P_i+P_j)/(2 rho_i rho_j))
                  + mu / rho_i sum_j m (v_j - v_i) / rho_j L(r_ij)  (6)  + g.
4. ``integrate``: semi-implicit Euler, v += dt a, then x += dt v (7)-(8).
5. ``collide``: terrain (if any), then the walls of the domain box.

The solver calls 1, 2 and then ``forces_and_move`` for 3-5 (one pass over the particles on the GPU backend;
``forces``, ``integrate`` and ``collide`` one after another on the reference).

With ``domain.boundary = "particles"`` the walls and the terrain are also lined with fixed boundary
particles (sph/boundary.py, Akinci et al. 2012): stages 2 and 3 add their terms
rho_i += sum_b Psi_b W_ib and a_i += -sum_b Psi_b (P_i/rho_i^2) grad W_ib.

The solver never looks at a backend's name; the backend is a value passed in (see backends/protocol.py).
"""

from __future__ import annotations

import numpy as np

from .boundary import build_boundary
from .config import Case
from .kernels import get_kernel
from .model import Grid, Parameters, ParticleState
from .seeding import seed_particles


class Solver:
    """Holds a case's state on a backend and advances it step by step.

    ``state`` (optional) is a host :class:`ParticleState` to start from (a checkpoint); by default the case's
    bodies are seeded. With ``domain.boundary = "particles"`` the fixed boundary particles
    (:func:`sph.boundary.build_boundary`) are built here, once, and handed to ``backend.allocate``.
    """

    def __init__(self, case: Case, backend, state: ParticleState | None = None, terrain=None):
        self.case = case
        self.backend = backend
        self.params = Parameters.from_case(case)
        self.kernel = get_kernel(self.params.kernel)
        self.grid = Grid.for_domain(case.domain.min, case.domain.max, case.fluid.support_radius)
        host = state if state is not None else seed_particles(case)
        if terrain is None and case.terrain is not None:
            from .terrain import load_terrain

            terrain = load_terrain(case.terrain)
        self.host_terrain = terrain
        if state is None and terrain is not None:
            _check_bodies_above_terrain(case, host, terrain)
        self.boundary = build_boundary(case, terrain)
        self.state = backend.upload(host)
        self.workspace = backend.allocate(self.state.count, self.grid, self.params, boundary=self.boundary)
        self.terrain = backend.upload_terrain(terrain) if terrain is not None else None

    # The step, stage by stage. Kept free of host work so a backend may capture it as a CUDA graph.
    def _stages(self) -> None:
        b, s, w, p = self.backend, self.state, self.workspace, self.params
        b.build_grid(s, self.grid, w)
        b.density_pressure(s, p, w)
        b.forces_and_move(s, p, w, self.terrain)  # forces, integrate, then collide

    def advance(self, steps: int) -> None:
        """Take ``steps`` steps. Time is kept as step * dt, so it does not accumulate rounding."""
        if steps <= 0:
            return
        self.backend.repeat(self._stages, steps)
        self.state.step += steps
        self.state.time = self.state.step * self.params.dt

    def step(self) -> None:
        self.advance(1)

    def refresh_fields(self) -> None:
        """Recompute density, pressure and acceleration for the current positions (e.g. for frame 0)."""
        b, s, w, p = self.backend, self.state, self.workspace, self.params
        b.build_grid(s, self.grid, w)
        b.density_pressure(s, p, w)
        b.forces(s, p, w)

    def start_interval(self) -> None:
        """A resume point (each frame of a run): the backend may fit its neighbour search to the flow now, and
        its next step starts as a resumed run's would (``backends.protocol.Backend.start_interval``)."""
        self.backend.start_interval(self.state, self.params, self.workspace)

    def resumable_now(self) -> bool:
        """True when a stop now would resume bit for bit (``Backend.resumable_now``)."""
        return self.backend.resumable_now(self.state, self.workspace)

    def host_state(self) -> ParticleState:
        """A host copy of the state (rows in the backend's current order)."""
        return self.backend.download(self.state)

    def diagnostics(self) -> dict:
        """Totals and extremes of the current state, computed on the device; one small transfer."""
        return diagnostics(self.state, self.params, self.backend)


def max_step_over_radius(state: ParticleState, params: Parameters) -> float:
    """|v|_max dt / R: how far the fastest particle moves in one step, in support radii (a host or a device
    state; 0 without particles)."""
    v = state.velocity
    if v.shape[0] == 0:
        return 0.0
    return float(((v * v).sum(axis=1)).max()) ** 0.5 * params.dt / params.support_radius


def _check_bodies_above_terrain(case: Case, host: ParticleState, terrain) -> None:
    """Refuse a case whose seeded bodies start under the terrain's surface (they would be snapped onto it
    all at one height, at many times the rest density)."""
    from .errors import CaseError
    from .seeding import body_positions
    from .terrain import below_surface

    for index, body in enumerate(case.bodies):
        points = body_positions(body, case.spacing)
        under = int(np.count_nonzero(below_surface(np, points, terrain)))
        if under:
            raise CaseError(f"'body[{index}]' starts under the terrain: {under} of its {len(points)} particles "
                            "are below the surface; raise the body or lower the terrain")


def diagnostics(state: ParticleState, params: Parameters, backend) -> dict:
    """Total mass (kg), kinetic energy (J), momentum (kg m/s), density extremes (kg/m^3), and the number of
    particles with a non-finite value or outside the domain box (by more than 1e-6 of its size).

    Written against the array API: the same code reduces NumPy or CuPy arrays, then one transfer brings back
    nine numbers.
    """
    xp = backend.xp
    x, v, rho = state.position, state.velocity, state.density
    m = params.particle_mass
    lower = xp.asarray(params.domain_min, dtype=x.dtype)
    upper = xp.asarray(params.domain_max, dtype=x.dtype)
    slack = 1e-6 * (upper - lower)
    finite = xp.all(xp.isfinite(x), axis=1) & xp.all(xp.isfinite(v), axis=1) & xp.isfinite(rho)
    outside = xp.any((x < lower - slack) | (x > upper + slack), axis=1) & finite
    speed2 = xp.sum(v * v, axis=1)
    values = xp.stack([
        xp.sum(speed2) * (0.5 * m),
        *(xp.sum(v[:, a]) * m for a in range(3)),
        xp.min(rho), xp.max(rho),
        xp.sqrt(xp.max(speed2)),
        xp.sum(~finite).astype(x.dtype),
        xp.sum(outside).astype(x.dtype),
    ])
    kinetic, px, py, pz, rho_min, rho_max, vmax, bad, out = (float(v) for v in backend.to_numpy(values))
    return {
        "particles": state.count,
        "total_mass": state.count * m,
        "kinetic_energy": kinetic,
        "momentum": [px, py, pz],
        "min_density": rho_min,
        "max_density": rho_max,
        "max_speed": vmax,
        "non_finite": int(bad),
        "out_of_domain": int(out),
    }
