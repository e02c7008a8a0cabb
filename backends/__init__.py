"""Backends: the only place a backend name is looked up.

``get_backend("numpy")`` is the reference; ``"cupy"`` the GPU backend (CUDA kernels); ``"reference-gpu"`` the
reference's own code on CuPy arrays on the GPU (a third implementation for ``sph compare``); ``"auto"`` the
CUDA backend where a GPU and CuPy work, NumPy otherwise (and it says so).
"""

from __future__ import annotations

import sys

from sph.errors import BackendUnavailable

NAMES = ("auto", "numpy", "cupy", "reference-gpu")
DTYPES = ("float32", "float64")


def cupy_problem() -> str | None:
    """Why the CuPy backend cannot run here, or None when it can."""
    try:
        import cupy
    except ImportError:
        return ("CuPy is not installed; install the GPU extra, e.g. pip install -e \".[cuda13]\" "
                "(or \".[cuda12]\" for a CUDA 12 driver)")
    except Exception as error:  # a broken CuPy install raises all sorts
        return f"CuPy failed to import: {error}"
    try:
        if cupy.cuda.runtime.getDeviceCount() < 1:
            return "no CUDA GPU is visible"
        cupy.cuda.Device(0).compute_capability
        cupy.zeros(1).sum().item()
    except Exception as error:
        return f"no usable CUDA GPU: {error}"
    return None


def get_backend(name: str = "numpy", dtype: str | None = None, announce=None):
    """The backend called ``name``; ``dtype`` is 'float32' or 'float64' (default: float64 on the reference,
    NumPy or reference-gpu, float32 on CuPy). ``announce`` receives a line when 'auto' falls back to NumPy."""
    if name not in NAMES:
        raise BackendUnavailable(f"unknown backend '{name}'; expected one of: " + ", ".join(NAMES))
    if dtype is not None and dtype not in DTYPES:
        raise BackendUnavailable(f"unknown dtype '{dtype}'; expected float32 or float64")
    if name == "auto":
        problem = cupy_problem()
        if problem is None:
            name = "cupy"
        else:
            (announce or (lambda text: print(text, file=sys.stderr)))(
                f"running on the NumPy backend: {problem}")
            name = "numpy"
    if name == "numpy":
        from .numpy_ref import NumpyBackend

        return NumpyBackend(dtype or "float64")
    problem = cupy_problem()
    if problem is not None:
        raise BackendUnavailable(f"the {name} backend cannot run: {problem}")
    if name == "reference-gpu":
        from .numpy_ref import ReferenceGpuBackend

        return ReferenceGpuBackend(dtype or "float64")
    from .cupy import CupyBackend

    return CupyBackend(dtype or "float32")
