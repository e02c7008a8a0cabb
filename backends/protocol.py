"""What a backend provides to :class:`sph.solver.Solver`.

A backend is a value passed to the solver, never a global. It owns the device arrays and implements each
stage of the step as an operation that updates the state in place. The solver calls the stages in order and
never branches on which backend it holds; the reference (``backends.numpy_ref``) defines what each stage
must compute, and the CuPy backend must agree with it to rounding.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import numpy as np

from sph.model import Grid, Parameters
from sph.model import ParticleState


class Backend(Protocol):
    name: str        # "numpy" or "cupy"
    xp: Any          # the array namespace of the state's arrays
    dtype: Any       # floating type of the state (float32 or float64)

    def device_name(self) -> str:
        """A human description of where the arrays live ("NVIDIA H100 80GB HBM3", "CPU (NumPy)")."""

    def upload(self, host: ParticleState) -> ParticleState:
        """The host state converted to this backend's arrays and dtype (ids stay int32)."""

    def download(self, state: ParticleState) -> ParticleState:
        """A host (NumPy) copy of the state."""

    def to_numpy(self, array) -> np.ndarray:
        """One array copied to the host."""

    def synchronize(self) -> None:
        """Wait for all queued device work."""

    def allocate(self, count: int, grid: Grid, params: Parameters, boundary=None) -> Any:
        """Workspace for ``count`` particles: the hash table, the cell table, scratch.

        ``boundary`` (optional keyword; the solver passes it only for ``domain.boundary = "particles"``) is a
        host :class:`sph.boundary.BoundaryParticles` (position (B, 3) float64 m, psi (B,) float64 kg). The
        backend keeps it in its workspace with its own static cell table over the same ``grid`` (built once;
        the boundary never moves), and then ``density_pressure`` adds sum_b Psi_b W(r_ib) to rho_i and
        ``forces`` adds -sum_b Psi_b (P_i / rho_i^2) F(r_ib) (x_i - x_b) to a_i (no boundary viscosity).
        A backend without the keyword gets a clear SphError from the solver for such a case.
        """

    def upload_terrain(self, terrain) -> Any:
        """The terrain's maps in this backend's memory (textures on the GPU)."""

    def repeat(self, stages: Callable[[], None], steps: int) -> None:
        """Run ``stages`` (one step) ``steps`` times; the GPU replays a captured CUDA graph."""

    def build_grid(self, state: ParticleState, grid: Grid, workspace) -> None:
        """Cell hash per particle, sort by hash, table of cells (first, count)."""

    def density_pressure(self, state: ParticleState, params: Parameters, workspace) -> None:
        """state.density by summation (2) over the 27 cells (plus the boundary's sum_b Psi_b W_ib),
        state.pressure by the EOS (5), clamped at 0 if ``params.clamp_negative_pressure``."""

    def forces(self, state: ParticleState, params: Parameters, workspace) -> None:
        """state.acceleration: symmetric pressure force (``params.pressure_force``), viscosity (6), gravity,
        and the boundary particles' pressure force."""

    def integrate(self, state: ParticleState, params: Parameters) -> None:
        """Semi-implicit Euler: v += dt a; x += dt v."""

    def collide(self, state: ParticleState, params: Parameters, terrain) -> None:
        """Terrain collisions (if any), then the domain-box walls."""

    def move_particles(self, state: ParticleState, params: Parameters, terrain) -> None:
        """``integrate`` then ``collide`` (a backend may do the two in one pass over the particles, with the
        same results)."""

    def forces_and_move(self, state: ParticleState, params: Parameters, workspace, terrain) -> None:
        """``forces`` then ``move_particles``: the step's last stage, which the solver calls (a backend may do
        it in one pass over the particles, with the same results; the state's arrays may then be other
        buffers afterwards, as after ``build_grid``)."""
