"""Kernels against their integrals (normalisation) and finite differences (gradients)."""

import math

import array_api_compat
import numpy as np
import pytest
from scipy import integrate

from sph import kernels

R = 0.0161527  # the paper's Table 2 value, read as the support radius

DENSITY_KERNELS = {
    "cubic_spline": kernels.cubic_spline_w,
    "gaussian": kernels.gaussian_w,
    "poly6": kernels.poly6_w,
    "spiky": kernels.spiky_w,
    "wendland": kernels.wendland_w,
}
GRADIENTS = {
    "cubic_spline": (kernels.cubic_spline_w, kernels.cubic_spline_grad_factor),
    "gaussian": (kernels.gaussian_w, kernels.gaussian_grad_factor),
    "spiky": (kernels.spiky_w, kernels.spiky_grad_factor),
    "wendland": (kernels.wendland_w, kernels.wendland_grad_factor),
}


def radial_integral(w, dim):
    """Integral of W over R^dim for a radial W: the surface of the unit sphere times int W r^(dim-1) dr."""
    surface = {1: 2.0, 2: 2.0 * math.pi, 3: 4.0 * math.pi}[dim]
    value, _ = integrate.quad(lambda r: float(w(np.array(r), R, dim)) * r ** (dim - 1), 0.0, R,
                              points=[R / 3, R / 2], limit=200, epsabs=1e-13, epsrel=1e-12)
    return surface * value


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("name", list(DENSITY_KERNELS))
def test_kernel_integrates_to_one(name, dim):
    assert radial_integral(DENSITY_KERNELS[name], dim) == pytest.approx(1.0, abs=1e-9)


def test_gaussian_truncation_is_documented_size():
    """Without the renormalisation the truncated Gaussian would miss erf-tail mass of about 4e-4 in 3-D."""
    untruncated_norm = 1.0 / math.pi**1.5
    assert kernels._gaussian_norm(3) / untruncated_norm == pytest.approx(1.0 / (1 - 4.2e-4), rel=2e-5)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("name", list(GRADIENTS))
def test_gradient_matches_finite_difference(name, dim):
    w, grad_factor = GRADIENTS[name]
    r = np.linspace(0.02, 0.98, 97) * R
    step = 1e-7 * R
    numeric = (w(r + step, R, dim) - w(r - step, R, dim)) / (2 * step)
    analytic = grad_factor(r, R, dim) * r
    scale = np.max(np.abs(numeric))
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * scale, rtol=1e-6)


def test_kernels_vanish_outside_support():
    r = np.array([R, 1.0001 * R, 2 * R])
    for w in DENSITY_KERNELS.values():
        assert np.all(w(r, R, 3) == 0.0)
    for _, grad in GRADIENTS.values():
        assert np.all(grad(r, R, 3) == 0.0)


@pytest.mark.parametrize("name", ["cubic_spline", "gaussian", "muller", "wendland"])
def test_viscosity_kernel_is_positive_inside_support(name):
    kernel = kernels.get_kernel(name)
    r = np.linspace(0.0, 0.999, 200) * R
    assert np.all(kernel.laplacian(r, R, 3) > 0)


def test_cubic_spline_matches_paper_formula_at_knots():
    """Eq. (3) at q = 0, 1 and 1.5 with h = R/2 and sigma = 1/pi in 3-D."""
    h = R / 2
    sigma = 1 / (math.pi * h**3)
    values = kernels.cubic_spline_w(np.array([0.0, h, 1.5 * h]), R, 3)
    np.testing.assert_allclose(values, sigma * np.array([1.0, 0.25, 0.25 * 0.125]), rtol=1e-14)


def test_wendland_matches_its_formula_at_knots():
    """W = 21/(16 pi h^3) (1 - q/2)^4 (2q + 1) in 3-D at q = 0, 1 and 1.5, h = R/2 (Wendland 1995)."""
    h = R / 2
    alpha = 21.0 / (16.0 * math.pi * h**3)
    values = kernels.wendland_w(np.array([0.0, h, 1.5 * h]), R, 3)
    np.testing.assert_allclose(values, alpha * np.array([1.0, 0.5**4 * 3.0, 0.25**4 * 4.0]), rtol=1e-14)


def test_morris_laplacian_second_moment_matches_laplacian():
    """For a smooth field f = |x|^2 (Laplacian 6 in 3-D), sum over the kernel of L(r) (f(x)-f(0)) -> 6.

    The continuum version: integral of L(r) r^2 d^3r must equal 2 * dim for a viscosity kernel to reproduce
    the Laplacian (Morris et al. 1997).
    """
    # The Gaussian's cut-off drops the boundary term 8 pi W(R) R^3 of the integration by parts: 0.25 %.
    for name, tolerance in (("cubic_spline", 1e-9), ("gaussian", 3e-3), ("wendland", 1e-9)):
        lap = kernels.get_kernel(name).laplacian
        value, _ = integrate.quad(lambda r: float(lap(np.array(r), R, 3)) * r**2 * r**2, 0, R, limit=200)
        assert 4 * math.pi * value == pytest.approx(6.0, rel=tolerance)


@pytest.mark.parametrize("name", ["cubic_spline", "gaussian", "muller", "wendland"])
def test_kernels_run_on_a_namespace_that_holds_to_the_standard(name):
    """The namespace comes from the array: on array_api_strict arrays each kernel gives its NumPy values."""
    strict = pytest.importorskip("array_api_strict")
    kernel = kernels.get_kernel(name)
    r = np.linspace(0.0, 1.2, 61) * R
    for function in (kernel.w, kernel.grad_factor, kernel.laplacian):
        on_strict = function(strict.asarray(r), R)
        assert array_api_compat.is_array_api_strict_namespace(array_api_compat.array_namespace(on_strict))
        np.testing.assert_array_equal(np.asarray(on_strict), function(r, R))
