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
