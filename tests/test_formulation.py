"""The weakly compressible formulation's pieces: the quintic Wendland kernel (its normalisation and gradient
are in tests/test_kernels.py; here its CUDA twin and the smoothing-length keys) and the Tait equation of state
(by hand, B and c0 from the case, the bad keys, and the emulated kernels against the reference through
sph compare's bounds)."""

from __future__ import annotations

import ctypes
import math
import subprocess
import tomllib

import numpy as np
import pytest

from backends.cupy import loader
from backends.cupy.emulate import PRELUDE, compiler
from sph import kernels
from sph.config import case_from_dict
from sph.errors import CaseError

R = 0.0161527

BASE = """
[case]
name = "formulation"
[fluid]
spacing = 0.01
stiffness = 16.0
viscosity = 0.0
support_radius = 0.02
[[body]]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [0.1, 0.1, 0.05]
[domain]
min = [0.0, 0.0, -0.05]
max = [0.1, 0.1, 0.25]
[time]
dt = 0.0002
end = 0.01
[output]
interval = 0.005
"""


def document(**fluid) -> dict:
    """The BASE case as a parsed document with keys of [fluid] set (None: removed)."""
    parsed = tomllib.loads(BASE)
    for key, value in fluid.items():
        if value is None:
            parsed["fluid"].pop(key, None)
        else:
            parsed["fluid"][key] = value
    return parsed


# --------------------------------------------------------------------------------------------------------
# The Wendland kernel's CUDA twin, compiled as the emulation compiles the kernels (g++), against sph/kernels.py.

TWIN = r"""
extern "C" void twin_{T}(const {T}* r, int n, {T} R, {T}* w, {T}* f, {T}* l) {{
    for (int k = 0; k < n; ++k) {{
        w[k] = kernel_w<SPH_WENDLAND>(r[k], R);
        f[k] = kernel_grad_factor<SPH_WENDLAND>(r[k], R);
        l[k] = kernel_laplacian<SPH_WENDLAND>(r[k], R);
    }}
}}
"""


@pytest.fixture(scope="module")
def smoothing_library(tmp_path_factory):
    if compiler() is None:
        pytest.skip("no C++ compiler to emulate the kernels")
    folder = tmp_path_factory.mktemp("smoothing")
    source, library = folder / "twin.cpp", folder / "twin.so"
    source.write_text(PRELUDE + loader.program_text(("smoothing.cuh",)) + TWIN.format(T="float")
                      + TWIN.format(T="double"))
    subprocess.run([compiler(), "-std=c++17", "-O1", "-shared", "-fPIC", "-o", str(library), str(source)],
                   check=True, capture_output=True, text=True)
    return ctypes.CDLL(str(library))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_wendland_cuda_twin_equals_the_python_kernel(smoothing_library, dtype):
    """W, F and L of smoothing.cuh equal sph/kernels.py's to a few units of rounding, inside the support, at
    its edge and beyond (a wrong constant or power fails by orders of magnitude)."""
    dtype = np.dtype(dtype)
    ctype = {np.float32: ctypes.c_float, np.float64: ctypes.c_double}[dtype.type]
    function = getattr(smoothing_library, f"twin_{loader.CTYPES[dtype]}")
    pointer = np.ctypeslib.ndpointer(dtype=dtype, flags="C_CONTIGUOUS")
    function.argtypes = [pointer, ctypes.c_int, ctype, pointer, pointer, pointer]
    r = (np.linspace(0.0, 1.2, 241) * R).astype(dtype)
    w, f, lap = (np.zeros_like(r) for _ in range(3))
    function(r, len(r), R, w, f, lap)
    kernel = kernels.get_kernel("wendland")
    support = dtype.type(R)
    tolerance = 8 * np.finfo(dtype).eps
    for device, python in ((w, kernel.w(r, support)), (f, kernel.grad_factor(r, support)),
                           (lap, kernel.laplacian(r, support))):
        assert python.dtype == dtype
        scale = np.max(np.abs(python))
        np.testing.assert_allclose(device, python, rtol=tolerance, atol=tolerance * scale)
    assert np.all(w[r >= R] == 0) and w[0] > 0


def test_wendland_constant_matches_sph_kernels():
    text = loader.read_source("smoothing.cuh")
    import re

    constant = float(re.search(r"#define SPH_WENDLAND_SIGMA_3D ([0-9.e+-]+)", text).group(1))
    assert constant == pytest.approx(kernels.WENDLAND_SIGMA[3], rel=1e-15)
    assert loader.KERNEL_IDS["wendland"] == int(re.search(r"#define SPH_WENDLAND (\d+)", text).group(1))


# --------------------------------------------------------------------------------------------------------
# The smoothing length: R from h or h / dp, one of three keys.


def test_support_radius_from_smoothing_length_and_ratio():
    """R = 2 h for the Wendland kernel and the cubic spline, 3 h for the Gaussian; h / dp times the spacing."""
    wendland = case_from_dict(document(support_radius=None, kernel="wendland", smoothing_length=0.013))
    assert wendland.fluid.support_radius == pytest.approx(0.026, rel=1e-15)
    gaussian = case_from_dict(document(support_radius=None, kernel="gaussian", smoothing_length=0.007))
    assert gaussian.fluid.support_radius == pytest.approx(0.021, rel=1e-15)
    ratio = case_from_dict(document(support_radius=None, kernel="wendland", smoothing_ratio=1.3))
    assert ratio.fluid.support_radius == pytest.approx(2 * 1.3 * 0.01, rel=1e-15)
    # From the mass: dp = (m / rho0)^(1/3).
    by_mass = case_from_dict(document(spacing=None, particle_mass=0.008, support_radius=None, smoothing_ratio=2.0))
    assert by_mass.fluid.support_radius == pytest.approx(2 * 2.0 * 0.02, rel=1e-12)
    assert case_from_dict(document()).fluid.support_radius == 0.02


@pytest.mark.parametrize("keys", [
    {"support_radius": None},
    {"smoothing_length": 0.01},
    {"smoothing_ratio": 2.0},
    {"support_radius": None, "smoothing_length": 0.01, "smoothing_ratio": 2.0},
], ids=["none", "radius-and-length", "radius-and-ratio", "length-and-ratio"])
def test_support_keys_both_or_none_get_one_message(keys):
    with pytest.raises(CaseError) as error:
        case_from_dict(document(**keys))
    message = str(error.value)
    assert message.startswith("give exactly one of 'fluid.support_radius', 'fluid.smoothing_length', "
                              "'fluid.smoothing_ratio'")
    given = [key for key in ("support_radius", "smoothing_length", "smoothing_ratio")
             if keys.get(key, 0.02 if key == "support_radius" else None) is not None]
    for key in given:
        assert f"'fluid.{key}'" in message.split("(the case gives")[-1]
