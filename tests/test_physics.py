"""Density of a rest lattice, conservation of momentum, and sanity of single stages."""


import numpy as np
import pytest

from backends import get_backend
from sph.config import case_from_dict
from sph.solver import Solver

TABLE2 = {"rest_density": 1000.0, "particle_mass": 0.0008, "stiffness": 16.0, "viscosity": 1.0,
          "support_radius": 0.0161527}


def make_case(fluid=None, bodies=None, domain=None, time=None):
    document = {
        "fluid": {**TABLE2, "gravity": [0.0, 0.0, -9.81], **(fluid or {})},
        "body": bodies or [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.1, 0.1, 0.1]}],
        "domain": domain or {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
        "time": time or {"dt": 0.0005, "end": 0.01},
        "output": {"interval": 0.005},
    }
    return case_from_dict(document)


def test_rest_lattice_interior_density_is_rest_density(backend_name):
    """Table 2's m and R: the lattice spacing is 9.283 mm and R = 1.74 spacings; the cubic spline sums to
    rho0 within 1 % in the interior (0.6 % by hand: 1 + 6 W(s) + 12 W(s sqrt 2) over W-normalisation)."""
    case = make_case(bodies=[{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.12, 0.12, 0.12]}])
    solver = Solver(case, get_backend(backend_name, "float64"))
    solver.refresh_fields()
    state = solver.host_state()
    x = state.position
    interior = np.all((x > 0.12 * 0 + 0.03) & (x < 0.09), axis=1)
    assert interior.sum() > 100
    rho = state.density[interior]
    assert np.all(np.abs(rho / 1000.0 - 1.0) < 0.01)
    assert np.ptp(rho) < 1e-9 * 1000  # a perfect lattice: every interior particle sees the same neighbours


def test_momentum_is_conserved_without_gravity_and_walls(backend_name):
    """Pressure and viscosity forces are antisymmetric pair terms: with no gravity and no wall contact,
    total momentum stays at its initial value to rounding."""
    rng = np.random.default_rng(3)
    case = make_case(fluid={"gravity": [0.0, 0.0, 0.0]},
                     bodies=[{"shape": "sphere", "center": [0.5, 0.5, 0.5], "radius": 0.06}],
                     domain={"min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 1.0]})
    from sph.seeding import seed_particles

    host = seed_particles(case)
    host.position += rng.normal(scale=0.002, size=host.position.shape)  # not a rest state: real forces
    host.velocity[:] = rng.normal(scale=0.05, size=host.velocity.shape)
    backend = get_backend(backend_name, "float64")
    solver = Solver(case, backend, state=host)
    m = case.particle_mass
    before = m * host.velocity.sum(axis=0)
    solver.advance(20)
    after_state = solver.host_state()
    after = m * after_state.velocity.sum(axis=0)
    scale = m * np.abs(after_state.velocity).sum()
    assert np.all(np.abs(after_state.position - 0.5) < 0.4), "a particle reached a wall"
    assert np.max(np.abs(after - before)) < 1e-12 * scale
    moved = np.abs(after_state.velocity - host.velocity).max()
    assert moved > 1e-3, "forces did nothing: the test would pass trivially"


def test_free_fall_is_exact_semi_implicit_euler(backend_name):
    """One isolated particle: a = g, so after n steps v = n g dt and z = z0 + g dt^2 n (n+1) / 2."""
    case = make_case(bodies=[{"shape": "box", "min": [0.1, 0.1, 0.15], "max": [0.1093, 0.1093, 0.1593]}])
    solver = Solver(case, get_backend(backend_name, "float64"))
    assert solver.state.count == 1
    z0 = float(solver.host_state().position[0, 2])
    n, dt, g = 40, 0.0005, -9.81
    solver.advance(n)
    state = solver.host_state()
    assert state.velocity[0, 2] == pytest.approx(n * g * dt, rel=1e-12)
    assert state.position[0, 2] == pytest.approx(z0 + g * dt * dt * n * (n + 1) / 2, rel=1e-12)
    assert state.time == pytest.approx(n * dt)


def test_wall_reflects_with_restitution(backend_name):
    """A particle crossing the floor is put on it and its normal velocity becomes -e v."""
    case = make_case(fluid={"gravity": [0.0, 0.0, 0.0]},
                     bodies=[{"shape": "box", "min": [0.1, 0.1, 0.001], "max": [0.1093, 0.1093, 0.0103],
                              "velocity": [0.3, 0.0, -2.0]}],
                     domain={"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2], "restitution": 0.5})
    solver = Solver(case, get_backend(backend_name, "float64"))
    solver.advance(10)  # 5.6 mm from the floor at 2 m/s: it hits in the third step
    state = solver.host_state()
    assert state.velocity[0, 2] == pytest.approx(1.0)
    assert state.velocity[0, 0] == pytest.approx(0.3)
    assert state.position[0, 2] > 0


# --- the per-term functions of sph/physics.py against values worked out independently -----------------------

from sph import physics  # noqa: E402
from sph.kernels import get_kernel  # noqa: E402

R = TABLE2["support_radius"]


def cubic_spline_by_hand(r, support):
    """Eq. (3) in 3-D as the paper writes it, one distance at a time: sigma = 1/(pi h^3), h = R/2."""
    h = support / 2
    q = r / h
    sigma = 1.0 / (np.pi * h ** 3)
    if q < 1:
        return sigma * (1 - 1.5 * q ** 2 + 0.75 * q ** 3)
    return sigma * 0.25 * (2 - q) ** 3 if q < 2 else 0.0


def test_fluid_density_is_the_kernel_sum_over_neighbours():
    """Three particles on a line, 0.4 R apart: the outer two are 0.8 R apart, so every pair is a neighbour."""
    kernel = get_kernel("cubic_spline")
    x = np.array([0.0, 0.4 * R, 0.8 * R])
    pair_i, pair_j = np.array([0, 0, 1]), np.array([1, 2, 2])
    r = np.abs(x[pair_i] - x[pair_j])
    m = 0.0008
    rho = physics.fluid_density(kernel, pair_i, pair_j, r, 3, m, R)
    w = lambda d: cubic_spline_by_hand(d, R)  # noqa: E731
    expected = [m * (w(0) + w(0.4 * R) + w(0.8 * R)), m * (w(0) + 2 * w(0.4 * R)), m * (w(0) + w(0.4 * R) + w(0.8 * R))]
    np.testing.assert_allclose(rho, expected, rtol=1e-13)


def test_boundary_density_adds_psi_times_kernel():
    kernel = get_kernel("cubic_spline")
    wall_i, wall_r, psi = np.array([1, 1, 0]), np.array([0.3 * R, 0.9 * R, 1.2 * R]), np.array([0.5, 0.25, 2.0])
    got = physics.boundary_density(kernel, wall_i, wall_r, psi, 3, R)
    w = lambda d: cubic_spline_by_hand(d, R)  # noqa: E731
    np.testing.assert_allclose(got, [0.0, 0.5 * w(0.3 * R) + 0.25 * w(0.9 * R), 0.0], rtol=1e-13, atol=0)


def test_equation_of_state():
    rho = np.array([990.0, 1000.0, 1012.5])
    np.testing.assert_allclose(physics.equation_of_state(rho, 1000.0, 16.0, False), [-160.0, 0.0, 200.0])
    np.testing.assert_allclose(physics.equation_of_state(rho, 1000.0, 16.0, True), [0.0, 0.0, 200.0])


def test_pressure_terms_of_both_forms():
    p_i, rho_i, p_j, rho_j = np.array([200.0]), np.array([1010.0]), np.array([40.0]), np.array([990.0])
    monaghan = physics.pressure_term("monaghan", p_i, rho_i, p_j, rho_j)
    muller = physics.pressure_term("muller", p_i, rho_i, p_j, rho_j)
    assert monaghan[0] == pytest.approx(200.0 / 1010.0 ** 2 + 40.0 / 990.0 ** 2, rel=1e-15)
    assert muller[0] == pytest.approx(240.0 / (2 * 1010.0 * 990.0), rel=1e-15)
    # Symmetric in i and j: the pair term is then antisymmetric through x_i - x_j.
    assert physics.pressure_term("monaghan", p_j, rho_j, p_i, rho_i)[0] == monaghan[0]
    coefficient = physics.pressure_coefficient("muller", 0.0008, p_i, rho_i, p_j, rho_j, np.array([-3.0e9]))
    assert coefficient[0] == pytest.approx(0.0008 * muller[0] * 3.0e9, rel=1e-15)
    with pytest.raises(ValueError, match="pressure_force"):
        physics.pressure_term("tait", p_i, rho_i, p_j, rho_j)


def test_two_particles_push_apart_and_drag_each_other():
    """Particles 0 and 1 at 0.5 R on x, both above rest pressure, approaching along y: the pressure pushes
    them apart along x, the viscosity brakes their relative motion along y; a_0 + a_1 = 2 g."""
    kernel = get_kernel("cubic_spline")
    m, mu, g = 0.0008, 1.0, (0.0, 0.0, -9.81)
    rho, p = np.array([1010.0, 1020.0]), np.array([160.0, 320.0])
    v = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
    i, j = np.array([0]), np.array([1])
    dx = np.array([[-0.5 * R, 0.0, 0.0]])  # x_0 - x_1
    r = np.array([0.5 * R])
    pressure = physics.pressure_coefficient("monaghan", m, p[i], rho[i], p[j], rho[j], kernel.grad_factor(r, R))
    viscous = physics.viscosity_coefficient(mu, m, rho[i], rho[j], kernel.laplacian(r, R))
    a = np.stack(physics.pair_forces(pressure, viscous, i, j, dx, v[j] - v[i], 2, g), axis=1)
    # By hand: F = (dW/dr)/r of eq. (3) at q = r/h = 1, negative inside the support; L = -2 F (Morris).
    h = R / 2
    q = 0.5 * R / h
    F = (-3.0 + 2.25 * q) / (np.pi * h ** 5)
    pi_ij = 160.0 / 1010.0 ** 2 + 320.0 / 1020.0 ** 2
    a0_x = -m * pi_ij * F * (-0.5 * R)
    a0_y = mu * m / (1010.0 * 1020.0) * (-2.0 * F) * (-0.2)
    np.testing.assert_allclose(a[0], [a0_x, a0_y, -9.81], rtol=1e-13)
    np.testing.assert_allclose(a[1], [-a0_x, -a0_y, -9.81], rtol=1e-13)
    assert a0_x < 0 and a0_y < 0  # 0 is left of 1: pushed left; it moves up (+y) relative to 1: braked


def test_boundary_pressure_pushes_the_fluid_away():
    kernel = get_kernel("cubic_spline")
    wall_i, psi = np.array([0, 0]), np.array([0.001, 0.002])
    wall_dx = np.array([[0.0, 0.0, 0.3 * R], [0.2 * R, 0.0, 0.4 * R]])  # x_i - x_b: the wall is below
    r = np.linalg.norm(wall_dx, axis=1)
    p, rho = np.array([100.0]), np.array([1005.0])
    coeff = physics.boundary_pressure_coefficient(psi, p[wall_i], rho[wall_i], kernel.grad_factor(r, R))
    a = np.stack(physics.boundary_forces(coeff, wall_i, wall_dx, 1), axis=1)[0]
    h = R / 2
    expected = np.zeros(3)
    for b in range(2):
        q = r[b] / h
        F = (-3.0 + 2.25 * q) / (np.pi * h ** 5) if q < 1 else -0.75 * (2 - q) ** 2 / q / (np.pi * h ** 5)
        expected += -psi[b] * 100.0 / 1005.0 ** 2 * F * wall_dx[b]
    np.testing.assert_allclose(a, expected, rtol=1e-13)
    assert a[2] > 0


def test_integrate_and_box_walls():
    x = np.array([[0.1, 0.1, 0.001], [0.19, 0.1, 0.1]])
    v = np.array([[0.0, 0.0, -3.0], [2.0, 0.0, 0.0]])
    a = np.array([[0.0, 0.0, -10.0], [0.0, 0.0, 0.0]])
    physics.integrate(x, v, a, 0.001)
    np.testing.assert_allclose(v, [[0.0, 0.0, -3.01], [2.0, 0.0, 0.0]])
    np.testing.assert_allclose(x, [[0.1, 0.1, 0.001 - 0.00301], [0.192, 0.1, 0.1]])
    physics.collide_with_box(x, v, (0.0, 0.0, 0.0), (0.191, 0.2, 0.2), 0.5)
    np.testing.assert_allclose(x, [[0.1, 0.1, 0.0], [0.191, 0.1, 0.1]])
    np.testing.assert_allclose(v, [[0.0, 0.0, 1.505], [-1.0, 0.0, 0.0]])


def test_terms_run_on_a_namespace_that_holds_to_the_standard():
    """Every elementwise term on array_api_strict arrays equals its NumPy value (the sums over pairs need a
    scatter-add, which the standard lacks: sph.physics.scatter_sum)."""
    strict = pytest.importorskip("array_api_strict")
    rng = np.random.default_rng(7)
    r = rng.uniform(0, 1.1 * R, 50)
    rho = rng.uniform(950, 1050, 50)
    p = physics.equation_of_state(rho, 1000.0, 16.0, True)
    to_strict = lambda a: strict.asarray(a)  # noqa: E731
    for name in ("cubic_spline", "gaussian", "muller"):
        grad = get_kernel(name).grad_factor(r, R)
        for form in physics.PRESSURE_FORCES:
            np.testing.assert_array_equal(
                np.asarray(physics.pressure_coefficient(form, 0.0008, *map(to_strict, (p, rho, p[::-1], rho[::-1],
                                                                                      grad)))),
                physics.pressure_coefficient(form, 0.0008, p, rho, p[::-1], rho[::-1], grad))
    np.testing.assert_array_equal(np.asarray(physics.equation_of_state(to_strict(rho), 1000.0, 16.0, True)), p)
    x, v = rng.uniform(-0.1, 0.3, (20, 3)), rng.normal(size=(20, 3))
    sx, sv = to_strict(x), to_strict(v)
    physics.collide_with_box(x, v, (0.0, 0.0, 0.0), (0.2, 0.2, 0.2), 0.4)
    physics.collide_with_box(sx, sv, (0.0, 0.0, 0.0), (0.2, 0.2, 0.2), 0.4)
    np.testing.assert_array_equal(np.asarray(sx), x)
    np.testing.assert_array_equal(np.asarray(sv), v)


# --- the whole reference step on every shipped case against a brute force --------------------------------


def brute_force_first_step(solver, host):
    """Density, pressure and acceleration of the first step from the initial state, every pair found by a
    k-d tree and every term written out here with NumPy's add.at: independent of the reference's search
    and of sph/physics.py. Returns rho, P, a (N, 3) and sum_j |t_ij| per particle (the scale of a)."""
    from scipy.spatial import cKDTree

    params, x, v = solver.params, host.position, host.velocity
    kernel, n, m, support = get_kernel(params.kernel), host.count, params.particle_mass, params.support_radius
    pairs = cKDTree(x).query_pairs(np.nextafter(support, 0), output_type="ndarray")
    i, j = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    dx = x[i] - x[j]
    r = np.linalg.norm(dx, axis=1)
    rho = m * kernel.w(np.zeros(n), support)
    np.add.at(rho, i, m * kernel.w(r, support))
    boundary = solver.boundary
    if boundary is not None and boundary.count:
        fluid, wall = cKDTree(x), cKDTree(boundary.position)
        rows = fluid.query_ball_tree(wall, np.nextafter(support, 0))
        wi = np.repeat(np.arange(n), [len(row) for row in rows])
        wb = np.concatenate([np.asarray(row, dtype=np.int64) for row in rows])
        wdx = x[wi] - boundary.position[wb]
        wr = np.linalg.norm(wdx, axis=1)
        np.add.at(rho, wi, boundary.psi[wb] * kernel.w(wr, support))
    p = params.stiffness * (rho - params.rest_density)
    if params.clamp_negative_pressure:
        p = np.maximum(p, 0.0)
    if params.pressure_force == "muller":
        pi_ij = (p[i] + p[j]) / (2 * rho[i] * rho[j])
    else:
        pi_ij = p[i] / rho[i] ** 2 + p[j] / rho[j] ** 2
    t = (-m * pi_ij * kernel.grad_factor(r, support))[:, None] * dx + (
        params.viscosity * m / (rho[i] * rho[j]) * kernel.laplacian(r, support))[:, None] * (v[j] - v[i])
    a = np.tile(np.asarray(params.gravity, dtype=np.float64), (n, 1))
    np.add.at(a, i, t)
    scale = np.zeros(n)
    np.add.at(scale, i, np.linalg.norm(t, axis=1))
    if boundary is not None and boundary.count:
        tb = (-boundary.psi[wb] * p[wi] / rho[wi] ** 2 * kernel.grad_factor(wr, support))[:, None] * wdx
        np.add.at(a, wi, tb)
        np.add.at(scale, wi, np.linalg.norm(tb, axis=1))
    return rho, p, a, scale


@pytest.mark.parametrize("case_file", ["dam_break.toml", "hydrostatic.toml", "sphere_in_box.toml",
                                       "sphere_on_terrain.toml"])
def test_reference_first_step_equals_brute_force_on_shipped_cases(cases_dir, case_file):
    from sph.config import load_case
    from sph.seeding import seed_particles

    case = load_case(cases_dir / case_file)
    host = seed_particles(case)
    rng = np.random.default_rng(11)
    host.velocity += rng.normal(scale=0.05, size=host.velocity.shape)  # the viscosity term at work
    solver = Solver(case, get_backend("numpy", "float64"), state=host)
    solver.advance(1)
    state = solver.host_state()
    rho, p, a, scale = brute_force_first_step(solver, host)
    np.testing.assert_allclose(state.density, rho, rtol=1e-13)
    np.testing.assert_allclose(state.pressure, p, rtol=0, atol=1e-13 * np.max(np.abs(rho)) * solver.params.stiffness)
    assert np.all(np.abs(state.acceleration - a) <= 1e-12 * (scale[:, None] + 9.81))
    # Then semi-implicit Euler from the initial state, before any wall or terrain contact.
    v1 = host.velocity + solver.params.dt * state.acceleration
    moved = np.all(state.velocity == v1, axis=1)
    assert moved.mean() > 0.9
    np.testing.assert_array_equal(state.position[moved], (host.position + solver.params.dt * v1)[moved])
