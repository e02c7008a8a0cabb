"""What a backend provides to the solver, the run loop and the bench: :class:`Backend`.

A backend is a value passed to :class:`sph.solver.Solver`, never a global. It owns the device arrays and
implements each stage of the step as an operation that updates the state in place. The solver calls the
stages in order and never branches on which backend it holds; the reference (``backends.numpy_ref``) defines
what each stage must compute, and the CUDA backend must agree with it to rounding.

Every method that code outside ``backends/`` calls is declared here. The stages are abstract; the
optional capabilities (device memory, a neighbour search kept between steps, kernel timing) have defaults
that describe a backend without them, so a backend overrides only what it has. Nothing outside
``backends/`` asks a backend with ``getattr``/``hasattr`` what it can do.

Resume points. A run can be stopped and resumed at any frame, and must then continue bit for bit. A backend
that keeps state between steps beyond the particle state (the CUDA backend keeps its cell table for a few
steps in slow flows) makes that its own business through four calls: :meth:`Backend.start_interval` at every
resume point (it may choose how to search from the state, and its next step starts afresh, as a resumed
run's does), :meth:`Backend.resumable_now` (whether a stop here would resume bit for bit),
:meth:`Backend.search_settings` (what it chose, which a checkpoint keeps) and
:meth:`Backend.restore_search_settings` (a resumed run takes the choice up).
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from sph.model import Clock, Grid, Parameters, ParticleState


class Backend:
    """Base class of the backends: the stages (abstract) and the optional capabilities (defaults)."""

    name: str = "backend"   # as backends.get_backend knows it: "numpy", "cupy", "reference-gpu"
    xp: Any = np            # the array namespace of the state's arrays
    dtype: Any = np.dtype(np.float64)  # floating type of the state (float32 or float64)

    # --- arrays and memory ----------------------------------------------------------------------------------

    def device_name(self) -> str:
        """A human description of where the arrays live ("NVIDIA H100 80GB HBM3", "CPU (NumPy)")."""
        raise NotImplementedError

    def upload(self, host: ParticleState) -> ParticleState:
        """The host state converted to this backend's arrays and dtype (ids stay int32)."""
        raise NotImplementedError

    def download(self, state: ParticleState) -> ParticleState:
        """A host (NumPy) copy of the state."""
        return state.map_arrays(self.to_numpy)

    def download_async(self, state: ParticleState) -> tuple[ParticleState, Callable[[], None]]:
        """Start a host copy of ``state`` and return at once: ``(host, wait)``. ``host`` is the host state the
        copy lands in, its time and step set now, its arrays (``download``'s, the rows in any order: the GPU
        backend puts them in id order on the device) filled once ``wait()`` has returned (a failed copy raises there); nothing may read them before. The stages may go on with
        ``state`` meanwhile: the backend keeps the copy that of the state as it was at the call. The run's
        frame writer waits on its own thread, so the stepping does not (sph/io/writer.py). Default: the
        synchronous ``download``, and nothing to wait for."""
        return self.download(state), lambda: None

    def to_numpy(self, array) -> np.ndarray:
        """One array copied to the host."""
        raise NotImplementedError

    def synchronize(self) -> None:
        """Wait for all queued device work."""

    def options(self) -> dict:
        """The backend's options with the values in effect (recorded in summary.json and the bench's JSON)."""
        return {}

    def fit_memory(self, count: int, grid: Grid, boundary_count: int, params: Parameters | None = None,
                   held_beside: int = 0) -> list[str]:
        """Check, before ``allocate``, that ``count`` particles on ``grid`` with ``boundary_count`` fixed
        boundary particles (0: none) of a case of ``params`` (None: any) fit this backend's memory, with
        ``held_beside`` bytes per particle more that the caller keeps on the device beside the run (the bench's
        copy of the state). A backend may give up an optional buffer to fit (the CUDA backend's pair list);
        each such change is returned as a note for the run's summary. Raises
        :class:`sph.errors.DeviceMemoryError` when the run does not fit. Default: nothing to check."""
        return []

    def release_memory(self) -> None:
        """Give cached device memory back (the bench does between particle counts). Default: nothing."""

    def allocate(self, count: int, grid: Grid, params: Parameters, boundary=None) -> Any:
        """Workspace for up to ``count`` particles: the hash table, the cell table, scratch. The stages take a
        state of any count up to the workspace's (``reserve`` grows it): a rank of a decomposed run
        (sph/parallel) steps its owned particles and ghosts, whose count changes from step to step.

        ``boundary`` (for ``domain.boundary = "particles"``) is a host :class:`sph.boundary.BoundaryParticles`
        (position (B, 3) float64 m, psi (B,) float64 kg). The backend keeps it in its workspace with its own
        static cell table over the same ``grid`` (built once; the boundary never moves), and then
        ``density_pressure`` adds sum_b Psi_b W(r_ib) to rho_i and ``forces`` adds
        -sum_b Psi_b (P_i / rho_i^2) F(r_ib) (x_i - x_b) to a_i (no boundary viscosity).
        """
        raise NotImplementedError

    def reserve(self, workspace, count: int) -> None:
        """Make ``workspace`` (of ``allocate``) hold ``count`` particles, growing its per-particle buffers when it
        holds fewer (the CUDA backend: with headroom, so that a creeping count grows them rarely); the boundary
        particles stay. Call it before stepping a state of more particles than the workspace was allocated
        for. Default: nothing (a workspace without per-particle buffers, as the reference's, holds any count)."""

    def upload_terrain(self, terrain) -> Any:
        """The terrain's maps in this backend's memory."""
        raise NotImplementedError

    # --- the stages -------------------------------------------------------------------------------------

    def build_grid(self, state: ParticleState, grid: Grid, workspace) -> None:
        """Cell hash per particle, sort by hash, table of cells (first, count)."""
        raise NotImplementedError

    def density_pressure(self, state: ParticleState, params: Parameters, workspace) -> None:
        """state.density by summation (2) over the cells within R (plus the boundary's sum_b Psi_b W_ib),
        state.pressure by the EOS (5), clamped at 0 if ``params.clamp_negative_pressure``."""
        raise NotImplementedError

    def forces(self, state: ParticleState, params: Parameters, workspace) -> None:
        """state.acceleration: symmetric pressure force (``params.pressure_force``), viscosity (6), gravity,
        and the boundary particles' pressure force."""
        raise NotImplementedError

    def integrate(self, state: ParticleState, params: Parameters) -> None:
        """Semi-implicit Euler: v += dt a; x += dt v."""
        raise NotImplementedError

    def collide(self, state: ParticleState, params: Parameters, terrain) -> None:
        """Terrain collisions (if any), then the domain-box walls."""
        raise NotImplementedError

    def move_particles(self, state: ParticleState, params: Parameters, terrain) -> None:
        """``integrate`` then ``collide``."""
        self.integrate(state, params)
        self.collide(state, params, terrain)

    def forces_and_move(self, state: ParticleState, params: Parameters, workspace, terrain) -> None:
        """``forces`` then ``move_particles``: the step's last stage, which the solver calls (a backend may do
        it in one pass over the particles, with the same results; the state's arrays may then be other
        buffers afterwards, as after ``build_grid``)."""
        self.forces(state, params, workspace)
        self.move_particles(state, params, terrain)

    # --- the clock of adaptive or Verlet stepping (sph.model.Clock; Parameters.adaptive, .integrator) ---------

    def start_clock(self, workspace, time: float, step: int) -> None:
        """Set the workspace's clock to a state's time and step count (at the start, or of a checkpoint)."""
        raise NotImplementedError

    def clock(self, workspace) -> Clock:
        """A host copy of the clock after the work queued so far (one small transfer on the GPU)."""
        raise NotImplementedError

    def stop_clock_at(self, workspace, stop_time: float) -> None:
        """Adaptive steps land on ``stop_time`` exactly; once there, the steps asked for are skipped."""
        raise NotImplementedError

    # --- the dynamic boundary's density (domain.boundary = "dynamic"), kept beside the boundary particles --------

    def set_boundary_density(self, workspace, density: np.ndarray) -> None:
        """Set the dynamic boundary particles' density rho_b (B,) kg/m^3, given in the order of
        sph.boundary.build_boundary (the backend may keep the particles in another order)."""
        raise NotImplementedError

    def boundary_density(self, workspace) -> np.ndarray:
        """A host copy of rho_b (B,) in the order of sph.boundary.build_boundary."""
        raise NotImplementedError

    def repeat(self, stages: Callable[[], None], steps: int) -> None:
        """Run ``stages`` (one step) ``steps`` times (the GPU replays a captured CUDA graph)."""
        for _ in range(steps):
            stages()

    # Steps after which a step's buffers (and any schedule of the search) come back to where they were: runs
    # of a multiple of it replay whole graphs only (the bench times windows of whole periods).
    step_period: int = 1

    # --- the neighbour search between resume points (see the module's docstring) -------------------------

    def start_interval(self, state: ParticleState, params: Parameters, workspace) -> None:
        """A resume point: every frame of a run, the start of each timed window of the bench. The backend may
        fit its neighbour search to the flow now (from the state alone, so that a resumed run makes the same
        choice), and its next step must start as a resumed run's first step would. Default: nothing."""

    def resumable_now(self, state: ParticleState, workspace) -> bool:
        """True when a run stopped now and resumed would take the same next step as this one (the CUDA
        backend: when its next step builds the cell table anew). A stop waits for it. Default: always."""
        return True

    def search_settings(self, workspace) -> dict:
        """What the last ``start_interval`` chose, as a JSON-able dict that a checkpoint keeps. Default: {}."""
        return {}

    def restore_search_settings(self, workspace, settings: dict) -> None:
        """Take up the choice a checkpoint kept (``search_settings`` of the stopped run), for a run resumed
        between two resume points. Settings it does not know, or an empty dict, are ignored."""

    def search_overrun(self, workspace) -> bool:
        """True when, since the last call, the neighbour search may have missed neighbours because particles
        moved farther than it can follow (a blow-up, which the run's health check reports). Default: never."""
        return False

    def state_written(self, state: ParticleState) -> None:
        """The state's arrays were written by code outside the stages (the bench restoring a snapshot, a test
        setting chosen inputs): anything the backend derived from the old values no longer holds."""

    def report(self, state: ParticleState, workspace) -> dict:
        """What the run's summary.json records of the backend's last steps (the CUDA backend: its neighbour
        grid, the pair list's overflow, the steps per cell-table schedule). JSON-able. Default: {}."""
        return {}

    # --- instruments ------------------------------------------------------------------------------------

    def point_sums(self, groups, state: ParticleState, params: Parameters, workspace):
        """(2, T) float64: phi = sum_j V_j W(|x - x_j|) and phi_p = sum_j V_j P_j W(|x - x_j|), V_j = m / rho_j,
        at every point x of ``groups`` (host (S, 3) arrays of m, T points in all) over the fluid particles of
        ``state``: the probes' and gauges' sums (sph/probes.py). A backend may give them in its own array
        namespace without waiting for the device. Default: sph.probes.group_sums (each group's particles
        from its box, in id order)."""
        from sph.kernels import get_kernel
        from sph.probes import group_sums

        return group_sums(groups, state, get_kernel(params.kernel), params.support_radius, params.particle_mass)

    # --- inspection (the bench, tests) --------------------------------------------------------------------

    def mean_neighbours(self, state: ParticleState, grid: Grid, workspace) -> float:
        """Neighbours per particle within the support radius (``grid.cell_size``), itself not counted, at the
        current positions. Default: a k-d tree over a host copy of the positions (scipy)."""
        from scipy.spatial import cKDTree

        position = self.to_numpy(state.position).astype(np.float64)
        if len(position) == 0:
            return 0.0
        pairs = cKDTree(position).count_neighbors(cKDTree(position), np.nextafter(grid.cell_size, 0))
        return (float(pairs) - len(position)) / len(position)

    def observe_launches(self, observer: Callable[[str], None] | None) -> None:
        """Call ``observer(kernel_name)`` right after every kernel launch (None: stop); the bench times kernels
        with it. Default: a backend without kernels never calls it."""

    timing: str = "host clock after synchronize"   # how timing_mark measures, for the bench's JSON

    def timing_mark(self) -> Any:
        """A mark of the time at which the work queued so far is done (a CUDA event on the GPU)."""
        self.synchronize()
        return time.perf_counter()

    def seconds_between(self, start, end) -> float:
        """Seconds between two marks of ``timing_mark`` (waits for ``end``)."""
        return end - start
