"""The particle state: a struct of arrays, one row per particle, on the host or on a device.

Arrays belong to one array namespace (NumPy on the host and in the reference backend, CuPy on the GPU);
N is the particle count. Backends may reorder particles (e.g. by neighbour cell); ``id`` travels with them
so that outputs and tests can undo any reordering (:meth:`ParticleState.sorted_by_id`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np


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
    """

    position: Any
    velocity: Any
    density: Any
    pressure: Any
    acceleration: Any
    id: Any
    time: float = 0.0
    step: int = 0

    ARRAYS = ("position", "velocity", "density", "pressure", "acceleration", "id")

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
        return {name: getattr(self, name) for name in self.ARRAYS}

    def replace(self, **changes) -> "ParticleState":
        return dataclasses.replace(self, **changes)

    def map_arrays(self, function) -> "ParticleState":
        """A new state with ``function`` applied to every array (e.g. a transfer or a dtype cast)."""
        return self.replace(**{name: function(value) for name, value in self.arrays().items()})

    def sorted_by_id(self) -> "ParticleState":
        """A host copy with rows in seeding order (undoes a backend's reordering)."""
        order = np.argsort(np.asarray(self.id), kind="stable")
        return self.map_arrays(lambda a: np.asarray(a)[order])
