"""Smoothing kernels W(r), their gradients and the viscosity Laplacian, written once for any array namespace.

Every function takes distances ``r`` (an array, m), the support radius ``R`` (m, the distance beyond which
the kernel is zero, also the neighbour-grid cell size) and the dimension ``dim`` (1, 2 or 3), and works
on the arrays of any array-API namespace (NumPy, CuPy, ...: ``xp`` is taken from ``r`` with
``array_api_compat``). The CUDA twins in ``backends/cupy/kernels/smoothing.cuh`` carry the same names.

Three quantities per kernel:
- ``w``: W(r) in 1/m^dim, integrating to 1 over its support;
- ``grad_factor``: F(r) = (dW/dr) / r in 1/m^(dim+2), so that grad_i W_ij = (x_i - x_j) F(r_ij), and F is
  finite at r = 0 where a formula in dW/dr alone would divide by zero;
- ``laplacian``: the kernel used in the viscosity force (6) in place of the Laplacian of W.

Support radius versus smoothing length (see docs/method.md): the paper's cubic spline (3) and the quintic
Wendland kernel are written in q = r / h_s with support 2 h_s. Cases give the support radius R, or the
smoothing length h_s from which R = support_ratio h_s (Kernel.support_ratio); the cubic spline and the
Wendland kernel use h_s = R / 2, the truncated Gaussian h_s = R / 3, and Mueller's kernels are written in R
directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import array_api_compat


def _xp(r):
    """The array-API namespace of ``r`` (NumPy, CuPy, or any namespace that follows the standard)."""
    return array_api_compat.array_namespace(r)


# --- the paper's cubic spline, eq. (3) -------------------------------------------------------------------

CUBIC_SIGMA = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}


def cubic_spline_w(r, R, dim=3):
    """W = sigma/h^dim {1 - 1.5 q^2 + 0.75 q^3 (q<1); 0.25 (2-q)^3 (1<=q<2); 0}, q = r/h, h = R/2 (eq. 3)."""
    xp = _xp(r)
    h = 0.5 * R
    q = r / h
    inner = 1.0 - 1.5 * q * q + 0.75 * q * q * q
    outer = 0.25 * (2.0 - q) ** 3
    value = xp.where(q < 1.0, inner, xp.where(q < 2.0, outer, 0.0))
    return CUBIC_SIGMA[dim] / h**dim * value


def cubic_spline_grad_factor(r, R, dim=3):
    """(dW/dr)/r of eq. (3): sigma/h^(dim+2) {-3 + 2.25 q (q<1); -0.75 (2-q)^2 / q (1<=q<2); 0}."""
    xp = _xp(r)
    h = 0.5 * R
    q = r / h
    inner = -3.0 + 2.25 * q
    outer = -0.75 * (2.0 - q) ** 2 / xp.maximum(q, 1.0)
    value = xp.where(q < 1.0, inner, xp.where(q < 2.0, outer, 0.0))
    return CUBIC_SIGMA[dim] / h ** (dim + 2) * value


# --- quintic Wendland (C2), Wendland (1995), as used in weakly compressible SPH ----------------------------

# sigma_dim of W = sigma_dim / h^dim (1 - q/2)^4 (2 q + 1): 3/4, 7/(4 pi), 21/(16 pi) make it integrate to 1.
WENDLAND_SIGMA = {1: 3.0 / 4.0, 2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}


def wendland_w(r, R, dim=3):
    """W = sigma/h^dim (1 - q/2)^4 (2 q + 1) for q = r/h < 2, h = R/2 (Wendland 1995, the C2 function of
    polynomial degree 5 that is positive definite in up to 3 dimensions); 0 beyond."""
    xp = _xp(r)
    h = 0.5 * R
    q = r / h
    d = xp.maximum(1.0 - 0.5 * q, 0.0)
    d2 = d * d
    value = d2 * d2 * (2.0 * q + 1.0)
    return WENDLAND_SIGMA[dim] / h**dim * value


def wendland_grad_factor(r, R, dim=3):
    """(dW/dr)/r = -5 sigma/h^(dim+2) (1 - q/2)^3 of the Wendland kernel: dW/dq = -5 q sigma/h^dim
    (1 - q/2)^3, so F is finite (and largest) at r = 0."""
    xp = _xp(r)
    h = 0.5 * R
    q = r / h
    d = xp.maximum(1.0 - 0.5 * q, 0.0)
    value = -5.0 * (d * d * d)
    return WENDLAND_SIGMA[dim] / h ** (dim + 2) * value


# --- Gaussian, eq. (4), truncated at 3 h and renormalised --------------------------------------------------

GAUSSIAN_CUTOFF = 3.0  # in smoothing lengths: R = 3 h


def _gaussian_norm(dim):
    """1 / integral of exp(-q^2) over the ball q < 3 in `dim` dimensions (so the truncated kernel sums to 1)."""
    a = GAUSSIAN_CUTOFF
    integral = {
        1: math.sqrt(math.pi) * math.erf(a),
        2: math.pi * (1.0 - math.exp(-a * a)),
        3: math.pi**1.5 * math.erf(a) - 2.0 * math.pi * a * math.exp(-a * a),
    }[dim]
    return 1.0 / integral


def gaussian_w(r, R, dim=3):
    """W = C_dim / h^dim exp(-q^2) for q = r/h < 3, h = R/3; C_dim normalises the truncated kernel to 1.

    Without truncation C_3 = pi^(-3/2); truncation at 3 h drops 0.04 % of the mass in 3-D, which C_dim puts
    back. W jumps by exp(-9) = 1.2e-4 of its peak at the cut-off.
    """
    xp = _xp(r)
    h = R / GAUSSIAN_CUTOFF
    q = r / h
    return xp.where(q < GAUSSIAN_CUTOFF, _gaussian_norm(dim) / h**dim * xp.exp(-q * q), 0.0)


def gaussian_grad_factor(r, R, dim=3):
    """(dW/dr)/r = -2/h^2 W for the truncated Gaussian."""
    h = R / GAUSSIAN_CUTOFF
    return -2.0 / (h * h) * gaussian_w(r, R, dim)


# --- Mueller et al. (2003): poly6 for density, spiky for pressure, viscosity kernel ------------------------

POLY6_NORM = {1: 35.0 / 32.0, 2: 4.0 / math.pi, 3: 315.0 / (64.0 * math.pi)}
SPIKY_NORM = {1: 2.0, 2: 10.0 / math.pi, 3: 15.0 / math.pi}


def poly6_w(r, R, dim=3):
    """W = C / R^(dim + 6) (R^2 - r^2)^3 for r < R (Mueller 2003, eq. 20)."""
    xp = _xp(r)
    d = xp.maximum(R * R - r * r, 0.0)
    return POLY6_NORM[dim] / R ** (dim + 6) * d * d * d


def spiky_w(r, R, dim=3):
    """W = C / R^(dim+3) (R - r)^3 for r < R (Mueller 2003, eq. 21); used for its gradient."""
    xp = _xp(r)
    d = xp.maximum(R - r, 0.0)
    return SPIKY_NORM[dim] / R ** (dim + 3) * d * d * d


def spiky_grad_factor(r, R, dim=3):
    """(dW/dr)/r of the spiky kernel, -3 C (R - r)^2 / (R^(dim+3) r); 0 at r = 0 where x_i - x_j is 0 too."""
    xp = _xp(r)
    d = xp.maximum(R - r, 0.0)
    safe_r = xp.where(r > 0, r, 1.0)
    return xp.where(r > 0, -3.0 * SPIKY_NORM[dim] / R ** (dim + 3) * d * d / safe_r, 0.0)


def viscosity_laplacian(r, R, dim=3):
    """Laplacian of Mueller's viscosity kernel (eq. 22), 45/(pi R^6) (R - r) in 3-D; positive everywhere."""
    if dim != 3:
        raise ValueError("Mueller's viscosity kernel is defined in 3-D only")
    xp = _xp(r)
    return 45.0 / (math.pi * R**6) * xp.maximum(R - r, 0.0)


def morris_laplacian(grad_factor: Callable):
    """Viscosity kernel L = -2 F(r) = -2 (dW/dr)/r (Morris et al. 1997; Brookshaw 1985).

    The literal Laplacian of the cubic spline or the Gaussian changes sign inside the support, so a viscosity
    built on it can feed energy into the flow; -2 (dW/dr)/r is positive, has the same second moment and
    gives the same continuum operator.
    """

    def laplacian(r, R, dim=3):
        return -2.0 * grad_factor(r, R, dim)

    laplacian.__name__ = f"morris_laplacian_{grad_factor.__name__}"
    return laplacian


@dataclass(frozen=True)
class Kernel:
    """The three kernel functions a simulation uses, and how the support radius relates to h_s.

    ``support_ratio`` is R / h_s, used in the stability limits (which are written in h_s).
    """

    name: str
    w: Callable
    grad_factor: Callable
    laplacian: Callable
    support_ratio: float


KERNEL_TABLE = {
    "cubic_spline": Kernel("cubic_spline", cubic_spline_w, cubic_spline_grad_factor,
                           morris_laplacian(cubic_spline_grad_factor), 2.0),
    "gaussian": Kernel("gaussian", gaussian_w, gaussian_grad_factor, morris_laplacian(gaussian_grad_factor),
                       GAUSSIAN_CUTOFF),
    "wendland": Kernel("wendland", wendland_w, wendland_grad_factor, morris_laplacian(wendland_grad_factor), 2.0),
    # Mueller's kernels are written in R; R/2 is the comparable smoothing length for the time-step limits.
    "muller": Kernel("muller", poly6_w, spiky_grad_factor, viscosity_laplacian, 2.0),
}


def get_kernel(name: str) -> Kernel:
    """The kernel called ``name`` (one of ``cubic_spline``, ``gaussian``, ``muller``, ``wendland``)."""
    return KERNEL_TABLE[name]
