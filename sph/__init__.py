"""SPH fluid simulation on the GPU with a NumPy reference backend.

After Shapovalova & Forsyuk, "Modelling fluid behaviour with SPH on graphics adapters" (2012).

The Python API (docs/python-api.md) is importable from here: ``sph.load_case``, ``sph.Simulation``,
``sph.simulate``, ``sph.compare_backends``, ``sph.backend``. They are loaded on first use, so that
``import sph.model`` (which the backends do) does not pull in the backends themselves.
"""

__version__ = "0.1.0"

_API = ("load_case", "Simulation", "simulate", "compare_backends", "backend")
__all__ = list(_API)


def __getattr__(name):
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'sph' has no attribute '{name}'")
