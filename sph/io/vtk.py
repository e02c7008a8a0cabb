"""One output frame as a VTK unstructured grid (.vtu) of vertex cells, through meshio.

ParaView 5.11 draws nothing for points without cells, and meshio cannot read such a file back, so each
particle is also a one-point ``vertex`` cell.
"""

from __future__ import annotations

from pathlib import Path

import meshio
import meshio.vtu
import numpy as np

from ..model import ParticleState
from .atomic import atomic_path


def frame_point_data(state: ParticleState, fields) -> dict[str, np.ndarray]:
    """Point arrays for a frame: vectors (N, 3) float32, scalars (N,) float32, ``id`` int32."""
    available = {
        "velocity": lambda: state.velocity,
        "density": lambda: state.density,
        "pressure": lambda: state.pressure,
        "acceleration": lambda: state.acceleration,
        "speed": lambda: np.linalg.norm(np.asarray(state.velocity), axis=1),
        "id": lambda: state.id,
    }
    data = {}
    for name in fields:
        value = np.asarray(available[name]())
        data[name] = value.astype(np.int32 if name == "id" else np.float32)
    return data


def write_frame(path: str | Path, state: ParticleState, fields) -> None:
    """Write ``state`` (a host state) to ``path`` (.vtu, zlib-compressed binary), atomically."""
    points = np.asarray(state.position, dtype=np.float64)
    cells = [("vertex", np.arange(len(points), dtype=np.int64).reshape(-1, 1))]
    mesh = meshio.Mesh(points, cells, point_data=frame_point_data(state, fields))
    with atomic_path(path) as temporary:
        meshio.write(temporary, mesh, file_format="vtu", binary=True, compression="zlib")


def read_frame(path: str | Path) -> meshio.Mesh:
    """Read a frame written by :func:`write_frame`. A damaged file raises an exception (meshio's own
    ``meshio.read`` prints the error and calls sys.exit instead, so its VTU reader is called directly)."""
    return meshio.vtu.read(str(path))
