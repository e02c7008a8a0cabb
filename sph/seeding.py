"""Initial particles: fluid bodies filled with a simple cubic lattice of the case's spacing.

A simple cubic lattice of spacing s gives each particle the volume s^3, so a particle mass
m = rho0 s^3 puts the bodies at rest density. With the paper's Table 2 (m = 0.0008 kg, rho0 = 1000 kg/m^3)
s = 9.283 mm.
"""

from __future__ import annotations

import numpy as np

from .config import BoxBody, Case, SphereBody
from .model import ParticleState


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


def seed_particles(case: Case) -> ParticleState:
    """The initial state of ``case`` on the host (float64), particles numbered body by body.

    Where bodies overlap, a later body's particles closer than half a spacing to an earlier one's are dropped,
    so that overlapping bodies do not start at twice the density.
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
    if case.obstacles:  # the bodies are filled, then the solids carved out of them (sph/obstacles.py)
        from .obstacles import carve_fluid

        keep = carve_fluid(case, position)
        position, velocity = position[keep], velocity[keep]
    return ParticleState.at_rest(np.ascontiguousarray(position), np.ascontiguousarray(velocity),
                                 case.fluid.rest_density)
