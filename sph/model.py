"""The simulation's data, shared by the solver and every backend: the particle state, the scalars of a step
(:class:`Parameters`) and the uniform grid of the neighbour search (:class:`Grid`).

A leaf module: it imports nothing of ``sph`` or ``backends`` beyond the errors, so that ``sph`` (the solver, the
run) and ``backends`` (which implement the stages) both import it and neither imports the other to know it.

Arrays of a state belong to one array namespace (NumPy on the host and in the reference backend, CuPy on the
GPU); N is the particle count. Backends may reorder particles (e.g. by neighbour cell); ``id`` travels with
them so that outputs and tests can undo any reordering (:meth:`ParticleState.sorted_by_id`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .config import Case


@dataclass
class ParticleState:
    """SPH particles.

    position:      (N, 3) m
    velocity:      (N, 3) m/s
    density:       (N,)   kg/m^3, rho_i of eq. (2) from the last density stage
    pressure:      (N,)   Pa, P_i = k (rho_i - rho0), eq. (5)
    acceleration:  (N, 3) m/s^2, from the last force stage (pressure + viscosity + gravity)
    id:            (N,)   int32, the particle's index at seeding, persistent under reordering
    time:          s, simulated time of this state
    step:          number of steps taken to reach it

    Optional arrays, present only where the formulation carries them from step to step (None otherwise):
    previous_velocity: (N, 3) m/s, v^(n-1) of the Verlet integrator (time.integrator = "verlet")
    previous_density:  (N,) kg/m^3, rho^(n-1) of the Verlet integrator with an evolved density
    boundary_density:  (B,) kg/m^3, the dynamic boundary particles' evolved density (domain.boundary =
                       "dynamic"), in the order of sph.boundary.build_boundary; not a per-fluid-particle array,
                       so a reordering of the fluid leaves it alone

    row_order:     (N,) int32 or None, on a host copy whose rows were put in id order on the device (the GPU
                   backend's downloads for frames): the ids in the backend's own row order at that step.
                   A checkpoint keeps it, and a resumed run takes up its rows in that order, so that it sums
                   its pairs in the uninterrupted run's order (bit for bit). None: the rows are in the
                   backend's order as they stand. Not one of ``arrays()``: the rows' order is not the
                   particles' data, and a host reordering (``sorted_by_id``) leaves it true.
    """

    position: Any
    velocity: Any
    density: Any
    pressure: Any
    acceleration: Any
    id: Any
    time: float = 0.0
    step: int = 0
    previous_velocity: Any = None
    previous_density: Any = None
    boundary_density: Any = None
    row_order: Any = None

    ARRAYS = ("position", "velocity", "density", "pressure", "acceleration", "id")
    OPTIONAL_ARRAYS = ("previous_velocity", "previous_density", "boundary_density")
    PER_PARTICLE = ARRAYS + ("previous_velocity", "previous_density")  # rows follow the fluid particles

    @classmethod
    def at_rest(cls, position: np.ndarray, velocity: np.ndarray, rest_density: float) -> "ParticleState":
        """A host state with density rho0, zero pressure and acceleration, ids 0..N-1."""
        n = len(position)
        return cls(
            position=np.asarray(position, dtype=np.float64),
            velocity=np.asarray(velocity, dtype=np.float64),
            density=np.full(n, rest_density, dtype=np.float64),
            pressure=np.zeros(n, dtype=np.float64),
            acceleration=np.zeros((n, 3), dtype=np.float64),
            id=np.arange(n, dtype=np.int32),
        )

    @property
    def count(self) -> int:
        return int(self.position.shape[0])

    def arrays(self) -> dict[str, Any]:
        """The arrays by name: the six of every state, then the optional ones it has."""
        present = [name for name in self.OPTIONAL_ARRAYS if getattr(self, name) is not None]
        return {name: getattr(self, name) for name in (*self.ARRAYS, *present)}

    def replace(self, **changes) -> "ParticleState":
        return dataclasses.replace(self, **changes)

    def map_arrays(self, function) -> "ParticleState":
        """A new state with ``function`` applied to every array (e.g. a transfer or a dtype cast)."""
        return self.replace(**{name: function(value) for name, value in self.arrays().items()})

    def sorted_by_id(self) -> "ParticleState":
        """A host copy with rows in seeding order (undoes a backend's reordering)."""
        order = np.argsort(np.asarray(self.id), kind="stable")
        return self.replace(**{name: np.asarray(value)[order] if name in self.PER_PARTICLE else np.array(value)
                               for name, value in self.arrays().items()})


@dataclass(frozen=True)
class Parameters:
    """The scalars of one simulation, in SI units, as every stage reads them."""

    particle_mass: float        # m, kg
    rest_density: float         # rho0, kg/m^3
    stiffness: float            # m^2/s^2, dP/drho at rho0 = c^2: k of the linear EOS, c0^2 of the Tait EOS
    viscosity: float            # mu, Pa s
    support_radius: float       # R, m
    kernel: str                 # name in sph.kernels.KERNEL_TABLE
    gravity: tuple[float, float, float]  # m/s^2
    dt: float                   # s
    domain_min: tuple[float, float, float]  # m
    domain_max: tuple[float, float, float]  # m
    wall_restitution: float     # fraction of normal speed kept at the walls
    pressure_force: str = "monaghan"        # "monaghan" or "muller" (sph/physics.py pressure_term)
    clamp_negative_pressure: bool = True    # P = max(0, P(rho)) when True
    eos: str = "linear"         # "linear" or "tait" (sph/physics.py equation_of_state)
    gamma: float = 7.0          # the Tait EOS's exponent
    viscosity_model: str = "laminar"  # "laminar" (mu, eq. 6) or "artificial" (Monaghan's alpha; sph/physics.py)
    alpha: float = 0.0          # alpha of the artificial viscosity (unread by "laminar")
    density: str = "summation"  # "summation" (2) or "continuity" (evolved; sph/physics.py continuity_rate)
    delta: float = 0.0          # delta of the density diffusion (unread by "summation")
    diffusion: str = "fourtakas"  # its form: "fourtakas" (less the hydrostatic part) or "molteni"
    dynamic_boundary: bool = False  # domain.boundary = "dynamic": boundary particles with evolved density (DBC)
    boundary_diffusion: bool = False  # domain.boundary_diffusion: the diffusion relaxes rho_b too (DBC only)
    integrator: str = "euler"   # "euler" (semi-implicit, (7)-(8)) or "verlet" (sph/physics.py verlet_update)
    verlet_every: int = 40      # "verlet": steps k with k % verlet_every == 0 are Euler steps
    adaptive: bool = False      # time.dt = "auto": dt chosen every step (sph/physics.py time_step); then
    #                             ``dt`` above is the step at rest (sph.config.rest_time_step), a scale only
    cfl: float = 0.2            # C of the adaptive step
    dt_min: float = 0.0         # s, the adaptive step's floor: a smaller one stops the run

    @classmethod
    def from_case(cls, case: Case) -> "Parameters":
        from .config import rest_time_step, sound_speed

        f = case.fluid
        t = case.time
        dt = rest_time_step(case)
        return cls(
            particle_mass=case.particle_mass, rest_density=f.rest_density,
            stiffness=f.stiffness if f.eos == "linear" else sound_speed(case) ** 2,
            viscosity=f.viscosity, support_radius=f.support_radius, kernel=f.kernel, gravity=f.gravity,
            dt=dt, domain_min=case.domain.min, domain_max=case.domain.max,
            wall_restitution=case.domain.restitution, pressure_force=f.pressure_force,
            clamp_negative_pressure=f.negative_pressure == "clamp", eos=f.eos, gamma=f.gamma,
            viscosity_model=f.viscosity_model, alpha=f.alpha if f.alpha is not None else 0.0,
            density=f.density, delta=f.delta if f.delta is not None else 0.0,
            diffusion=f.diffusion if f.diffusion is not None else "fourtakas",
            dynamic_boundary=case.domain.boundary == "dynamic", boundary_diffusion=case.domain.boundary_diffusion,
            integrator=t.integrator,
            verlet_every=t.verlet_every or 40, adaptive=t.adaptive, cfl=t.cfl or 0.2,
            dt_min=(t.dt_min if t.dt_min is not None else 0.01 * dt) if t.adaptive else 0.0,
        )

    @property
    def smoothing_length(self) -> float:
        """h = R / the kernel's support ratio (m)."""
        from .kernels import get_kernel

        return self.support_radius / get_kernel(self.kernel).support_ratio

    @property
    def clocked(self) -> bool:
        """True when the steps need the backend's clock (sph.model.Clock): an adaptive dt, the Verlet
        integrator, or dynamic boundaries (whose density each step integrates after the forces)."""
        return self.adaptive or self.integrator == "verlet" or self.dynamic_boundary

    @property
    def evolves_density(self) -> bool:
        """True when rho is integrated in time (the continuity density), not summed each step."""
        return self.density == "continuity"

    @property
    def previous_arrays(self) -> tuple[str, ...]:
        """The state's arrays that the Verlet integrator carries between steps: the previous velocity, and the
        previous density where the density evolves; none for semi-implicit Euler."""
        if self.integrator != "verlet":
            return ()
        return ("previous_velocity",) + (("previous_density",) if self.evolves_density else ())

    def state_bytes_per_particle(self, dtype) -> int:
        """Bytes per particle of a state of this formulation with floats of ``dtype`` (ids int32): the eleven
        floats and the id of every state (:class:`ParticleState`), and :attr:`previous_arrays`."""
        floats = 11 + sum(3 if name == "previous_velocity" else 1 for name in self.previous_arrays)
        return floats * np.dtype(dtype).itemsize + 4


@dataclass
class Clock:
    """Where a run is in time when the step count alone does not say it: with ``time.dt = "auto"`` (each step's
    dt is chosen on the device) or the Verlet integrator (whose Euler steps fall on step counts the device
    must know). A backend keeps it beside the state, updates it every step without the host, and hands back
    a copy on request (``Backend.clock``).

    time:       s, simulated time after the last step
    step:       steps taken (steps skipped at ``stop_time`` not counted)
    dt:         s, the last step taken
    stop_time:  s, the time the adaptive steps land on exactly (a frame's or the run's end); steps asked for
                once there are skipped. inf: none
    too_small:  s, the adaptive step that fell below ``Parameters.dt_min`` (0: none); from then on steps are
                skipped, so the state stays where the step failed
    """

    time: float = 0.0
    step: int = 0
    dt: float = 0.0
    stop_time: float = math.inf
    too_small: float = 0.0


@dataclass(frozen=True)
class Grid:
    """The uniform grid of the neighbour search over the domain box.

    Cell (ix, iy, iz) covers origin + cell_size * [ix, ix+1) x ...; its hash is the linear index
    ix + nx (iy + ny iz), x varying fastest, so the three cells ix-1..ix+1 of one row are consecutive.
    """

    origin: tuple[float, float, float]  # m
    cell_size: float                    # m, equal to the support radius
    dims: tuple[int, int, int]          # cells along x, y, z

    @classmethod
    def for_domain(cls, lower, upper, cell_size: float) -> "Grid":
        dims = tuple(max(1, math.ceil((upper[a] - lower[a]) / cell_size)) for a in range(3))
        return cls(tuple(float(v) for v in lower), float(cell_size), dims)

    @property
    def cell_count(self) -> int:
        return self.dims[0] * self.dims[1] * self.dims[2]

    def subdivided(self, parts: int) -> "Grid":
        """The same box in cells of cell_size / ``parts``: cell (ix, iy, iz) here covers cells parts * ix ..
        parts * ix + parts - 1 along x of the subdivided grid, and so on."""
        return Grid(self.origin, self.cell_size / parts, tuple(d * parts for d in self.dims))
