"""The GPU backend: CuPy RawKernels from ``kernels/*.cu``, the state resident on the GPU (docs/gpu.md).

``CupyBackend(dtype)`` implements backends/protocol.py; ``backends.get_backend("cupy")`` is the way in.
"""

from .backend import CupyBackend, Workspace

__all__ = ["CupyBackend", "Workspace"]
