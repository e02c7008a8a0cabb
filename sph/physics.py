"""The physical terms of the step, one small function each, written once against the array API.

Every function takes its arrays' namespace from the arrays themselves (``array_api_compat.array_namespace``),
so the same code runs on NumPy arrays (the reference backend ``numpy``), on CuPy arrays (``reference-gpu``) and
on any other namespace that implements the standard. The reference backend (backends/numpy_ref.py) calls
them in the stages; ``sph compare``'s rounding-error bounds (sph/compare.py) call them again on the
reference's pairs, so an equation is written here once. The CUDA kernels (backends/cupy/kernels/) are the
same equations in C++ and are verified against these functions by ``sph compare``.

Notation (docs/method.md): for a neighbour pair (i, j), r = |x_i - x_j| (m), W the smoothing kernel, F(r) =
(dW/dr)/r its gradient factor (grad_i W_ij = (x_i - x_j) F), L the viscosity kernel (sph/kernels.py), m the
particle mass (kg), R the support radius (m). "Per pair" arrays are (P,); "per particle" arrays are (N,)
or (N, 3). Boundary particles b (Akinci et al. 2012) carry Psi_b = rho0 V_b (kg).

The sums over neighbours are scatter-adds (``scatter_sum``): the one operation the standard lacks.
"""

from __future__ import annotations

import math

import array_api_compat

PRESSURE_FORCES = ("monaghan", "muller")


def namespace(*arrays):
    """The array-API namespace of ``arrays`` (array_api_compat's wrapper of NumPy or CuPy, or a namespace that
    is standard itself)."""
    return array_api_compat.array_namespace(*arrays)


def scatter_sum(index, weights, count: int):
    """(count,) totals: out[k] = sum of weights[p] over the p with index[p] == k, in float64.

    ``index`` (P,) integer, ``weights`` (P,). The standard has no scatter-add, so this calls the array's own
    library (NumPy or CuPy, both have ``bincount`` with weights; ``use_compat=False`` gives that library).
    bincount accumulates in float64 whatever the weights' dtype, so a float32 run sums its neighbours in
    float64 and rounds once when the result is stored.
    """
    native = array_api_compat.array_namespace(index, weights, use_compat=False)
    return native.bincount(index, weights=weights, minlength=count)


# --- density, eq. (2), and the equation of state, eq. (5) ----------------------------------------------------


def fluid_density(kernel, pair_i, pair_j, pair_r, count: int, mass: float, support_radius):
    """rho_i = m (W(0) + sum_j W(r_ij)) (2): the kernel sum over each particle's fluid neighbours, itself
    included. ``pair_i``, ``pair_j``, ``pair_r`` (P,) list each unordered pair {i, j}, i != j, once; each adds
    W to both of its particles. Returns (count,) kg/m^3 (float64 from the scatter-add)."""
    xp = namespace(pair_r)
    w = kernel.w(pair_r, support_radius)
    self_term = kernel.w(xp.zeros(1, dtype=pair_r.dtype, device=array_api_compat.device(pair_r)),
                         support_radius)[0]
    sums = scatter_sum(pair_i, w, count) + scatter_sum(pair_j, w, count)
    return mass * (self_term + sums)


def boundary_density(kernel, wall_i, wall_r, wall_psi, count: int, support_radius):
    """sum_b Psi_b W(r_ib): the boundary particles' share of rho_i (Akinci et al. 2012, eq. 5).
    ``wall_i`` (Q,) fluid particle of each fluid-boundary pair, ``wall_r`` (Q,) distance, ``wall_psi`` (Q,) the
    pair's Psi_b. Returns (count,) kg/m^3."""
    return scatter_sum(wall_i, wall_psi * kernel.w(wall_r, support_radius), count)


EQUATIONS_OF_STATE = ("linear", "tait")


def whole_power(x, exponent: int):
    """x^n for a whole n >= 1 by repeated squaring, in the order of sph.cu's tait_power: the CUDA kernels
    multiply in the same sequence, so both backends round alike."""
    result, base = None, x
    while True:
        if exponent & 1:
            result = base if result is None else result * base
        exponent >>= 1
        if not exponent:
            return result
        base = base * base


def tait_power(ratio, gamma: float):
    """(rho/rho0)^gamma: by repeated multiplication when gamma is whole, else the library's pow."""
    if float(gamma).is_integer() and gamma >= 1:
        return whole_power(ratio, int(gamma))
    return namespace(ratio).pow(ratio, gamma)


def equation_of_state(density, rest_density: float, stiffness: float, clamp_negative: bool,
                      eos: str = "linear", gamma: float = 7.0):
    """P(rho) in Pa; with ``clamp_negative``, max(P, 0) (no suction at a free surface). ``stiffness`` is the
    slope dP/drho at rho0, c^2 (m^2/s^2).
    ``"linear"``: P = k (rho - rho0), the paper's (5);
    ``"tait"``:   P = B ((rho/rho0)^gamma - 1), B = c0^2 rho0 / gamma (Monaghan 1994; Batchelor 1967)."""
    xp = namespace(density)
    if eos == "linear":
        pressure = stiffness * (density - rest_density)
    elif eos == "tait":
        tait_b = stiffness * rest_density / gamma
        pressure = tait_b * (tait_power(density / rest_density, gamma) - 1.0)
    else:
        raise ValueError(f"unknown eos '{eos}'; expected one of: " + ", ".join(EQUATIONS_OF_STATE))
    return xp.maximum(pressure, 0.0) if clamp_negative else pressure


def eos_slope(density, rest_density: float, stiffness: float, eos: str = "linear", gamma: float = 7.0):
    """dP/drho (m^2/s^2) of :func:`equation_of_state` at ``density``: k for the linear EOS, c0^2
    (rho/rho0)^(gamma-1) for Tait's (the clamp only lowers it, to 0)."""
    xp = namespace(density)
    if eos == "linear":
        return xp.full_like(density, stiffness)
    return stiffness * xp.pow(density / rest_density, gamma - 1.0)


def density_at_pressure(pressure, rest_density: float, stiffness: float, eos: str = "linear", gamma: float = 7.0):
    """The density (kg/m^3) at which :func:`equation_of_state` gives ``pressure`` (Pa), its inverse:
    rho0 + P / k for the linear EOS, rho0 (1 + P / B)^(1/gamma) for Tait's (B = c0^2 rho0 / gamma). Used to start
    a resting fluid and its dynamic boundary at their hydrostatic pressure (sph/seeding.py)."""
    xp = namespace(pressure)
    if eos == "linear":
        return rest_density + pressure / stiffness
    tait_b = stiffness * rest_density / gamma
    return rest_density * xp.pow(1.0 + pressure / tait_b, 1.0 / gamma)


DENSITY_DIFFUSION_ETA2 = 0.01   # eta^2 / h^2 of the diffusion term's psi_ij: keeps it finite as r_ij -> 0


def continuity_rate(mass: float, pair_i, pair_j, pair_dx, dv, grad_factor, count: int):
    """d rho_i/dt = sum_j m v_ij . grad_i W_ij (continuity equation, Monaghan 1992), (count,) kg/(m^3 s).

    v_ij = v_i - v_j, grad_i W_ij = x_ij F(r_ij). ``dv`` = v_j - v_i (P, 3), as :func:`pair_forces` takes it,
    so the pair's term is -m dv . x_ij F; it is symmetric in i and j (v_ji . x_ji = v_ij . x_ij), so each
    unordered pair adds it to both of its particles."""
    term = -mass * grad_factor * (dv[:, 0] * pair_dx[:, 0] + dv[:, 1] * pair_dx[:, 1] + dv[:, 2] * pair_dx[:, 2])
    return scatter_sum(pair_i, term, count) + scatter_sum(pair_j, term, count)


def hydrostatic_density_difference(pair_dx, gravity, rest_density, stiffness):
    """rho^H_ji = (rho0 / c0^2) g . x_ji (kg/m^3) per pair, x_ji = x_j - x_i = -``pair_dx``: the density
    difference between j and i of a fluid at rest under gravity ``gravity`` (3,) m/s^2, to first order in
    rho0 g . x_ji / B (Fourtakas et al. 2019 take (1 + rho0 g . x_ji / B)^(1/gamma) - 1 exactly; at the
    |rho0 g . x_ji / B| < 0.02 of a support radius in these cases the two differ by under 1 %). Linear in x_ji, so
    rho^H_ij = -rho^H_ji, which keeps the diffusion's pair antisymmetric; c0^2 = ``stiffness`` is the EOS's slope
    at rho0 (k for the linear EOS, for which the form is exact). Pass ``rest_density`` and ``stiffness`` in the
    arrays' float type to round as the CUDA kernels do. ``pair_dx`` (P, 3) m."""
    g_dot_x = gravity[0] * pair_dx[:, 0] + gravity[1] * pair_dx[:, 1] + gravity[2] * pair_dx[:, 2]
    return (rest_density / stiffness) * -g_dot_x


def density_diffusion_term(delta: float, smoothing_length: float, sound_speed: float, mass: float, rho_i, rho_j,
                           pair_r, grad_factor, hydrostatic=0.0):
    """D_ij (kg/(m^3 s)) of the density diffusion, the pair's share in d rho_i/dt: Molteni and Colagrossi's
    (2009) with the hydrostatic part taken out as Fourtakas et al. (2019) do,

        D_i = delta h c0 sum_j psi_ij . grad_i W_ij m / rho_j,
        psi_ij = 2 (rho_j - rho_i - rho^H_ji) x_ji / (r_ij^2 + eta^2),

    x_ji = x_j - x_i, eta^2 = 0.01 h^2, rho^H_ji = ``hydrostatic`` (:func:`hydrostatic_density_difference`; 0:
    Molteni and Colagrossi's own), so per pair D_ij = -2 delta h c0 m (rho_j - rho_i - rho^H_ji) r^2 F /
    ((r^2 + eta^2) rho_j). The vector is x_ji, not x_ij: F < 0, so D_ij has the sign of rho_j - rho_i -
    rho^H_ji and i gains density from a neighbour denser than the hydrostatic profile puts it and gives it to
    a lighter one, as a diffusion does (D_i ~ delta h c0 laplacian(rho) for a smooth field; Molteni and
    Colagrossi 2009 eq. 9, Antuono et al. 2010). Without rho^H a fluid at rest diffuses its own hydrostatic
    gradient wherever the kernel is cut (the floor, the walls, the free surface): the floor's layers lose
    density and the surface's gain it, and the column drifts up off the floor (docs/validation.md).
    ``pair_r``, ``grad_factor`` and ``hydrostatic`` (P,), ``rho_i``, ``rho_j`` the pair's densities."""
    eta2 = DENSITY_DIFFUSION_ETA2 * smoothing_length * smoothing_length
    r2 = pair_r * pair_r
    return (-2.0 * delta * smoothing_length * sound_speed * mass) * (rho_j - rho_i - hydrostatic) * r2 * grad_factor / (
        (r2 + eta2) * rho_j)


def density_diffusion(delta: float, smoothing_length: float, sound_speed: float, mass: float, density, pair_i,
                      pair_j, pair_r, grad_factor, count: int, hydrostatic=0.0):
    """The diffusion term of :func:`density_diffusion_term` for every particle, (count,) kg/(m^3 s): each
    unordered pair adds D_ij to i and D_ji to j, ``hydrostatic`` the pairs' rho^H_ji (P,) (and rho^H_ij =
    -rho^H_ji), or 0. Since rho_i D_ij = -rho_j D_ji, sum_i (m / rho_i) D_i = 0: the diffusion keeps the
    volume-weighted total sum_i V_i d rho_i/dt, the rate of the fluid's mass sum_i m_i = sum_i V_i rho_i at
    fixed volumes, zero (docs/method.md)."""
    xp = namespace(density)
    rho_i, rho_j = xp.take(density, pair_i), xp.take(density, pair_j)
    d_ij = density_diffusion_term(delta, smoothing_length, sound_speed, mass, rho_i, rho_j, pair_r, grad_factor,
                                  hydrostatic)
    d_ji = density_diffusion_term(delta, smoothing_length, sound_speed, mass, rho_j, rho_i, pair_r, grad_factor,
                                  -hydrostatic)
    return scatter_sum(pair_i, d_ij, count) + scatter_sum(pair_j, d_ji, count)


def boundary_continuity_rate(wall_psi, wall_i, wall_dx, velocity_i, grad_factor, count: int):
    """sum_b Psi_b v_i . grad_i W_ib: the fixed boundary particles' share of d rho_i/dt (their velocity is 0,
    Psi_b their mass), (count,) kg/(m^3 s). ``velocity_i`` (Q, 3) the fluid particle's velocity per pair."""
    term = wall_psi * grad_factor * (velocity_i[:, 0] * wall_dx[:, 0] + velocity_i[:, 1] * wall_dx[:, 1]
                                     + velocity_i[:, 2] * wall_dx[:, 2])
    return scatter_sum(wall_i, term, count)


def dynamic_boundary_rate(mass: float, wall_i, wall_b, wall_dx, velocity_i, grad_factor, boundary_count: int):
    """d rho_b/dt = sum_i m (v_b - v_i) . grad_b W_bi of the dynamic boundary particles (Crespo et al. 2007),
    (boundary_count,) kg/(m^3 s): the continuity equation of a fixed particle (v_b = 0) over its fluid
    neighbours i, each of mass m. With grad_b W_bi = (x_b - x_i) F = -x_ib F the pair's term is
    m F v_i . x_ib, the same as the fluid particle's share from the boundary
    (:func:`boundary_continuity_rate` with Psi_b = m). ``wall_i``, ``wall_b`` (Q,) fluid and boundary particle
    of each pair, ``wall_dx`` (Q, 3) = x_i - x_b, ``velocity_i`` (Q, 3), ``grad_factor`` (Q,)."""
    term = mass * grad_factor * (velocity_i[:, 0] * wall_dx[:, 0] + velocity_i[:, 1] * wall_dx[:, 1]
                                 + velocity_i[:, 2] * wall_dx[:, 2])
    return scatter_sum(wall_b, term, boundary_count)


def boundary_density_diffusion(delta: float, smoothing_length: float, sound_speed: float, mass: float, wall_b,
                               wall_dx, rho_b, rho_i, wall_r, grad_factor, boundary_count: int, gravity,
                               rest_density, stiffness):
    """The density diffusion's share in d rho_b/dt of the dynamic boundary particles (``domain.boundary_diffusion``),
    (boundary_count,) kg/(m^3 s): each boundary particle b takes :func:`density_diffusion_term` from its fluid
    neighbours i as a fluid particle takes it from its own, with the hydrostatic part always taken out,

        D_b = sum_i -2 delta h c0 m (rho_i - rho_b - rho^H_ib) r^2 F / ((r^2 + eta^2) rho_i),
        rho^H_ib = (rho0 / c0^2) g . (x_i - x_b)   (:func:`hydrostatic_density_difference`),

    so that rho_b relaxes towards the density its fluid neighbours extrapolate to the wall at rest: a wall under
    resting water keeps its hydrostatic density, and a wall that an impact compressed gives the excess back once
    the water has left it (continuity alone changes rho_b only while fluid moves towards or away from it). The
    fluid's own rate takes nothing back: the boundary's density is not fluid mass. ``wall_b`` (Q,) the boundary
    particle of each pair, ``wall_dx`` (Q, 3) = x_i - x_b, ``rho_b``, ``rho_i``, ``wall_r`` and ``grad_factor``
    (Q,) per pair. Pass ``rest_density`` and ``stiffness`` in the arrays' float type to round as the CUDA kernels
    do."""
    hydrostatic = hydrostatic_density_difference(-wall_dx, gravity, rest_density, stiffness)
    term = density_diffusion_term(delta, smoothing_length, sound_speed, mass, rho_b, rho_i, wall_r, grad_factor,
                                  hydrostatic)
    return scatter_sum(wall_b, term, boundary_count)


def dynamic_boundary_density(density, rest_density: float):
    """max(rho_b, rho0): a dynamic boundary particle's density is kept at rest density or above, so that the
    wall never pulls fluid towards it (a boundary particle with rho_b < rho0 would have P_b < 0 with the
    unclamped EOS, an attraction that lets fluid particles stick to or pass into the wall)."""
    return namespace(density).maximum(density, rest_density)


# --- forces, eq. (6) and the symmetric pressure force ------------------------------------------------------


def pressure_term(form: str, p_i, rho_i, p_j, rho_j):
    """Pi_ij (m^5/(kg s^2)) of the symmetric pressure force a_i = -sum_j m Pi_ij grad_i W_ij:
    ``"monaghan"``: P_i/rho_i^2 + P_j/rho_j^2 (Monaghan 1992);
    ``"muller"``:   (P_i + P_j) / (2 rho_i rho_j) (Mueller et al. 2003, the paper's reading). On a uniform
    lattice this is half of grad P / rho (docs/method.md)."""
    if form == "muller":
        return (p_i + p_j) / (2.0 * (rho_i * rho_j))
    if form == "monaghan":
        return p_i / (rho_i * rho_i) + p_j / (rho_j * rho_j)
    raise ValueError(f"unknown pressure_force '{form}'; expected one of: " + ", ".join(PRESSURE_FORCES))


def pressure_coefficient(form: str, mass: float, p_i, rho_i, p_j, rho_j, grad_factor):
    """-m Pi_ij F(r_ij) per pair (1/s^2): the pressure acceleration of i from j is this times (x_i - x_j)."""
    return -mass * pressure_term(form, p_i, rho_i, p_j, rho_j) * grad_factor


def viscosity_coefficient(viscosity: float, mass: float, rho_i, rho_j, laplacian):
    """mu m L(r_ij) / (rho_i rho_j) per pair (1/s): the viscous acceleration of i from j is this times
    (v_j - v_i) (6), the laminar viscosity of Morris et al. (1997); symmetric in i and j."""
    return (viscosity * mass) / (rho_i * rho_j) * laplacian


VISCOSITY_MODELS = ("laminar", "artificial")
ARTIFICIAL_VISCOSITY_ETA2 = 0.01   # eta^2 / h^2 of Monaghan's mu_ij: keeps it finite as r_ij -> 0


def artificial_viscosity_term(alpha: float, sound_speed: float, smoothing_length: float, pair_dx, pair_dv,
                              pair_r, rho_i, rho_j):
    """Pi_ij (m^5/(kg s^2)) of Monaghan's artificial viscosity (Monaghan 1992, the form of DualSPHysics):

        Pi_ij = -alpha c mu_ij / rho_bar_ij  if v_ij . x_ij < 0 (i and j approach), else 0,
        mu_ij = h v_ij . x_ij / (r_ij^2 + eta^2),  eta^2 = 0.01 h^2,  rho_bar_ij = (rho_i + rho_j) / 2,

    with v_ij = v_i - v_j, x_ij = x_i - x_j, c the sound speed c0 at rho0 (docs/method.md says why it is
    constant) and h the smoothing length (m). ``pair_dx`` = x_ij and ``pair_dv`` = v_j - v_i (P, 3), as
    :func:`pair_forces` takes them; ``pair_r`` (P,). Pi_ij >= 0, symmetric in i and j."""
    xp = namespace(pair_dx, pair_dv)
    approach = -(pair_dv[:, 0] * pair_dx[:, 0] + pair_dv[:, 1] * pair_dx[:, 1] + pair_dv[:, 2] * pair_dx[:, 2])
    eta2 = ARTIFICIAL_VISCOSITY_ETA2 * smoothing_length * smoothing_length
    mu = smoothing_length * approach / (pair_r * pair_r + eta2)
    term = -(alpha * sound_speed) * mu / (0.5 * (rho_i + rho_j))
    return xp.where(approach < 0, term, xp.zeros_like(term))


def artificial_viscosity_coefficient(alpha: float, sound_speed: float, smoothing_length: float, mass: float,
                                     pair_dx, pair_dv, pair_r, rho_i, rho_j, grad_factor):
    """-m Pi_ij F(r_ij) per pair (1/s^2), Pi_ij of :func:`artificial_viscosity_term`: the viscous acceleration
    of i from j is this times (x_i - x_j), a_i = -sum_j m Pi_ij grad_i W_ij; it repels approaching pairs."""
    return -mass * artificial_viscosity_term(alpha, sound_speed, smoothing_length, pair_dx, pair_dv, pair_r,
                                             rho_i, rho_j) * grad_factor


def pair_forces(pressure_coeff, viscous_coeff, pair_i, pair_j, pair_dx, dv, count: int, gravity):
    """a_i = sum_j T_ij + g (m/s^2), (count, 3) as a list of three (count,) components, with the pair term
    T_ij = pressure_coeff (x_i - x_j) + viscous_coeff (v_j - v_i). For equal masses T_ji = -T_ij, so each
    unordered pair (``pair_i``, ``pair_j``, P of them) adds T to i and subtracts it from j: total momentum is
    conserved to rounding. ``pair_dx`` = x_i - x_j and ``dv`` = v_j - v_i are (P, 3); ``gravity`` (3,) m/s^2."""
    components = []
    for axis in range(3):
        contribution = pressure_coeff * pair_dx[:, axis] + viscous_coeff * dv[:, axis]
        components.append(scatter_sum(pair_i, contribution, count) - scatter_sum(pair_j, contribution, count)
                          + gravity[axis])
    return components


def boundary_pressure_coefficient(wall_psi, p_i, rho_i, grad_factor):
    """-Psi_b (P_i / rho_i^2) F(r_ib) per fluid-boundary pair (1/s^2): the boundary's pressure acceleration
    of i is this times (x_i - x_b) (Akinci et al. 2012, eq. 10 divided by m_i), whatever the fluid's
    ``pressure_force``. No boundary viscosity (free slip). The boundary is external: no reaction."""
    return -wall_psi * p_i / (rho_i * rho_i) * grad_factor


def boundary_forces(wall_coeff, wall_i, wall_dx, count: int):
    """sum_b wall_coeff_ib (x_i - x_b) per fluid particle, as three (count,) components; ``wall_dx`` (Q, 3)."""
    return [scatter_sum(wall_i, wall_coeff * wall_dx[:, axis], count) for axis in range(3)]


def dynamic_boundary_forces(pressure_coeff, viscous_coeff, wall_i, wall_dx, velocity_i, count: int):
    """sum_b [pressure_coeff_ib (x_i - x_b) + viscous_coeff_ib (v_b - v_i)] per fluid particle, v_b = 0, as three
    (count,) components: the dynamic boundary particles met as fluid neighbours are (Crespo et al. 2007), with
    the pair coefficients of :func:`pressure_coefficient` (P_b, rho_b the boundary particle's),
    :func:`artificial_viscosity_coefficient` and :func:`viscosity_coefficient`. The boundary is fixed: no
    reaction on it. ``wall_dx``, ``velocity_i`` (Q, 3)."""
    return [scatter_sum(wall_i, pressure_coeff * wall_dx[:, axis] - viscous_coeff * velocity_i[:, axis], count)
            for axis in range(3)]


# --- time integration, eqs. (7)-(8), and the walls of the domain box ---------------------------------------


def integrate(position, velocity, acceleration, dt) -> None:
    """Semi-implicit Euler, in place: v += dt a, then x += dt v (the new velocity moves the particle).
    (N, 3) arrays in m, m/s, m/s^2; ``dt`` in s (a scalar of the arrays' dtype keeps float32 in float32)."""
    velocity += dt * acceleration
    position += dt * velocity


def collide_with_box(position, velocity, domain_min, domain_max, restitution: float) -> None:
    """Clamp particles into the box [domain_min, domain_max] (m), in place; a particle that crossed a wall
    moving outwards has its normal velocity reversed and scaled by the restitution e: v_n <- -e v_n."""
    xp = namespace(position, velocity)
    for axis in range(3):
        x, v = position[:, axis], velocity[:, axis]
        low = x < domain_min[axis]
        high = x > domain_max[axis]
        v[:] = xp.where((low & (v < 0)) | (high & (v > 0)), -restitution * v, v)
        x[:] = xp.clip(x, domain_min[axis], domain_max[axis])


def verlet_update(value, previous, rate, dt, euler: bool):
    """One Verlet step of a quantity with rate of change ``rate`` (Verlet 1967, as weakly compressible SPH codes
    use it, Crespo et al. 2015): value^(n+1) = value^(n-1) + 2 dt rate^n, or on an Euler step value^n + dt rate^n
    (every ``time.verlet_every`` steps, which keeps the two interleaved sequences of the leapfrog from
    drifting apart). Returns (value^(n+1), the new previous value = value^n). Arrays of any shape."""
    if euler:
        return value + dt * rate, value
    return previous + (2.0 * dt) * rate, value


def verlet_position(position, velocity, acceleration, dt):
    """x^(n+1) = x^n + dt v^n + dt^2 a^n / 2, the position update of every Verlet step (Euler steps too)."""
    return position + dt * velocity + (0.5 * dt * dt) * acceleration


def max_approach_rate(smoothing_length: float, pair_dx, pair_dv, pair_r):
    """max over pairs of |h v_ij . x_ij / (r_ij^2 + eta^2)| (1/s ... times m: m/s), eta^2 = 0.01 h^2: the
    viscous part of the adaptive step's dt_cv (Monaghan and Kos 1999), 0 without pairs. ``pair_dx`` = x_ij,
    ``pair_dv`` = v_j - v_i (P, 3) (the sign does not matter)."""
    xp = namespace(pair_dx, pair_dv)
    if pair_r.shape[0] == 0:
        return 0.0
    dot = pair_dv[:, 0] * pair_dx[:, 0] + pair_dv[:, 1] * pair_dx[:, 1] + pair_dv[:, 2] * pair_dx[:, 2]
    eta2 = ARTIFICIAL_VISCOSITY_ETA2 * smoothing_length * smoothing_length
    return float(xp.max(xp.abs(smoothing_length * dot / (pair_r * pair_r + eta2))))


def time_step(cfl: float, smoothing_length: float, max_acceleration: float, max_sound_speed: float,
              max_approach: float, kinematic_viscosity: float) -> float:
    """The adaptive step (s), as weakly compressible SPH chooses it each step (Monaghan and Kos 1999):

        dt = C min(dt_f, dt_cv),  dt_f = sqrt(h / max_i |a_i|),  dt_cv = h / (max_i c_i + max_ij |mu_ij|),

    with C the Courant number ``cfl``, c_i = sqrt(dP/drho) at rho_i, mu_ij = h v_ij . x_ij / (r^2 + eta^2)
    (:func:`max_approach_rate`); with a laminar viscosity nu > 0 also dt <= 0.125 h^2 / nu (Morris et al. 1997).
    ``max_acceleration`` m/s^2 (gravity included), speeds m/s, ``kinematic_viscosity`` m^2/s."""
    dt_cv = smoothing_length / (max_sound_speed + max_approach)
    dt = dt_cv if max_acceleration <= 0 else min(math.sqrt(smoothing_length / max_acceleration), dt_cv)
    dt = cfl * dt
    if kinematic_viscosity > 0:
        dt = min(dt, 0.125 * smoothing_length * smoothing_length / kinematic_viscosity)
    return dt


def step_toward(dt: float, time: float, stop_time: float) -> tuple[float, float]:
    """(the step to take, the time after it): ``dt``, shortened so that the steps land exactly on ``stop_time``
    (a frame's or the run's end): the whole remainder when dt reaches it, half of it when dt would leave a
    sliver shorter than dt behind; (0, time) once there (the step is then skipped)."""
    remaining = stop_time - time
    if remaining <= 0:
        return 0.0, time
    if dt >= remaining:
        return remaining, stop_time
    if 2.0 * dt > remaining:
        return 0.5 * remaining, time + 0.5 * remaining
    return dt, time + dt
