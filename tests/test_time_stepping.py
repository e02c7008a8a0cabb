"""The engineering time stepping and boundaries on the reference backend, each against a reference of its own.

- ``time.dt = "auto"`` (sph/physics.py time_step): the step on a state whose bound is known by hand (a lone
  particle in free fall), and on a small dam break the bound C min(sqrt(h / max|a|), h / (max c_i + max|mu_ij|))
  recomputed by brute force (scipy's cKDTree for the pairs); frames on exact times (``Solver.stop_at``); the
  floor ``time.dt_min``.
- ``time.integrator = "verlet"``: exact for a constant acceleration, where semi-implicit Euler is off by its
  known O(dt) term; the Euler steps on k % verlet_every == 0 and the Verlet steps between, by hand.
- ``domain.boundary = "dynamic"`` (DBC, Crespo et al. 2007): d rho_b/dt and the force on a fluid particle by
  brute force with sph.kernels, rho_b >= rho0, a water column held by the floor.
- A stop and resume with all three equals the uninterrupted run bit for bit; bad combinations of the keys get
  one message each.

The cases are tiny (one particle, or about a hundred next to a few hundred boundary particles), spacing s =
0.01 m, h = 0.013 m (R = 2h), Tait with c0 = 20 m/s, float64.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from backends.numpy_ref import NumpyBackend
from sph.config import case_from_dict, rest_time_step
from sph.errors import CaseError, SimulationDiverged
from sph.kernels import get_kernel
from sph.model import ParticleState
from sph.seeding import seed_particles
from sph.solver import Solver

SPACING = 0.01          # m
SMOOTHING = 0.013       # h, m; R = 2h for the Wendland kernel
SUPPORT = 2 * SMOOTHING
SOUND = 20.0            # c0, m/s
REST = 1000.0           # rho0, kg/m^3
GAMMA = 7.0
ALPHA = 0.02
ETA2 = 0.01 * SMOOTHING**2   # eta^2 of mu_ij, as the artificial viscosity's
G = (0.0, 0.0, -9.81)


def document(body_min, body_max, domain_max, boundary="reflect", layers=None, time=None, fluid=None,
             velocity=(0.0, 0.0, 0.0)) -> dict:
    """A WCSPH case as a parsed TOML document: Wendland, Tait, continuity density with diffusion, Monaghan's
    artificial viscosity, one box of fluid in the domain [0, domain_max]. ``fluid`` keys set to None are removed."""
    domain = {"min": [0.0, 0.0, 0.0], "max": list(domain_max), "boundary": boundary, "restitution": 0.0}
    if layers is not None:
        domain["layers"] = layers
    fluid = {"rest_density": REST, "spacing": SPACING, "kernel": "wendland", "smoothing_length": SMOOTHING,
             "eos": "tait", "sound_speed": SOUND, "viscosity_model": "artificial", "alpha": ALPHA,
             "density": "continuity", "gravity": list(G), **(fluid or {})}
    return {
        "case": {"name": "time_stepping"},
        "fluid": {key: value for key, value in fluid.items() if value is not None},   # None: key removed
        "body": [{"shape": "box", "min": list(body_min), "max": list(body_max), "velocity": list(velocity)}],
        "domain": domain,
        "time": {"dt": "auto", "end": 0.1, **(time or {})},
        "output": {"interval": 0.01},
    }


def lone(velocity=(0.0, 0.0, 0.0), time=None, fluid=None) -> dict:
    """One particle at (0.505, 0.505, 0.505) in a 1 m box: no neighbour within R, no wall in reach."""
    return document((0.5, 0.5, 0.5), (0.5 + SPACING,) * 3, (1.0, 1.0, 1.0), time=time, fluid=fluid,
                    velocity=velocity)


def dam_break(boundary="dynamic", layers=3, time=None, fluid=None) -> dict:
    """A 4 x 3 x 8 column (96 particles) at the back wall of a 0.12 x 0.03 x 0.10 m tank."""
    return document((0.0, 0.0, 0.0), (0.04, 0.03, 0.08), (0.12, 0.03, 0.10), boundary=boundary, layers=layers,
                    time=time, fluid=fluid)


def solver_with(doc: dict, velocity_scale: float, seed: int = 3) -> Solver:
    """A NumPy-reference solver of ``doc``, its seeded particles given a random velocity field, N(0, scale^2)
    per component (m/s), fluid and dynamic boundary at rho0 (a stirred column has no hydrostatic start)."""
    case = case_from_dict(doc)
    seeded = seed_particles(case)
    velocity = np.random.default_rng(seed).normal(scale=velocity_scale, size=seeded.velocity.shape)
    stirred = seeded.replace(velocity=velocity, density=np.full(seeded.count, REST),
                             pressure=np.zeros(seeded.count), boundary_density=None)
    return Solver(case, NumpyBackend("float64"), state=stirred)


def run_stages(solver: Solver) -> None:
    """Neighbour search, density and pressure, forces (and rates) for the current state: the step's first
    half, which ``Solver.advance`` repeats identically from the same positions, velocities and densities."""
    b, s, w, p = solver.backend, solver.state, solver.workspace, solver.params
    b.build_grid(s, solver.grid, w)
    b.density_pressure(s, p, w)
    b.forces(s, p, w)


def tait_pressure(density):
    """P = B ((rho/rho0)^gamma - 1), B = c0^2 rho0 / gamma, clamped at 0 (the cases' default)."""
    return np.maximum(SOUND**2 * REST / GAMMA * ((np.asarray(density) / REST) ** GAMMA - 1.0), 0.0)


# ----------------------------------------------------------------------------------------------------------
# 1-4. The adaptive step.


@pytest.mark.parametrize("gravity, cfl, binding", [
    ((0.0, 0.0, -9.81), 0.2, "sound"),           # h / c0 = 6.5e-4 s < sqrt(h / g) = 0.036 s
    ((-3.0e4, 0.0, -4.0e4), 0.35, "force"),      # |g| = 5e4 m/s^2: sqrt(h / |g|) = 5.1e-4 s < h / c0
])
def test_adaptive_step_of_a_lone_falling_particle_is_its_bound(gravity, cfl, binding):
    """Alone (no pairs), at rho0 and accelerated by g only: dt = C min(sqrt(h/|g|), h/c0) exactly, every step."""
    case = case_from_dict(lone(velocity=(0.3, -0.2, 0.5), time={"cfl": cfl}, fluid={"gravity": list(gravity)}))
    g = math.hypot(*gravity)
    expected = cfl * min(math.sqrt(SMOOTHING / g), SMOOTHING / SOUND)
    assert (math.sqrt(SMOOTHING / g) < SMOOTHING / SOUND) == (binding == "force")
    assert rest_time_step(case) == expected
    solver = Solver(case, NumpyBackend("float64"))
    assert solver.state.count == 1 and solver.params.dt == expected
    for step in range(1, 6):
        solver.advance(1)
        assert solver.last_dt == expected
        assert solver.state.step == step
        assert solver.state.density[0] == REST
    assert solver.state.time == pytest.approx(5 * expected, rel=1e-15)


def brute_force_bound(solver: Solver, cfl: float, sound_speed: float) -> dict:
    """The adaptive step's bound from the state after the forces, every term recomputed here: the fluid pairs
    and fluid-boundary pairs within R (cKDTree), |mu| = |h v_ij . x_ij / (r^2 + eta^2)| (v_b = 0), max |a_i|,
    max c_i = c0 (rho_i/rho0)^((gamma-1)/2)."""
    state = solver.host_state()
    x, v, rho, a = state.position, state.velocity, state.density, state.acceleration
    tree = cKDTree(x)
    pairs = tree.query_pairs(SUPPORT, output_type="ndarray")
    dx, dv = x[pairs[:, 0]] - x[pairs[:, 1]], v[pairs[:, 0]] - v[pairs[:, 1]]
    mu = np.abs(SMOOTHING * np.sum(dv * dx, axis=1) / (np.sum(dx * dx, axis=1) + ETA2))
    walls = solver.boundary.position
    near = tree.sparse_distance_matrix(cKDTree(walls), SUPPORT, output_type="ndarray")
    dxb = x[near["i"]] - walls[near["j"]]
    mu_b = np.abs(SMOOTHING * np.sum(v[near["i"]] * dxb, axis=1) / (np.sum(dxb * dxb, axis=1) + ETA2))
    approach = max(mu.max(), mu_b.max())
    a_max = np.sqrt(np.sum(a * a, axis=1)).max()
    c_max = (sound_speed * (rho / REST) ** ((GAMMA - 1) / 2)).max()
    force, sound = math.sqrt(SMOOTHING / a_max), SMOOTHING / (c_max + approach)
    return {"bound": cfl * min(force, sound), "binding": "force" if force < sound else "sound",
            "without_approach": cfl * min(force, SMOOTHING / c_max), "wall_pairs": len(near)}


@pytest.mark.parametrize("sound_speed, gravity, binding", [
    (20.0, -9.81, "sound"),    # the CFL and viscous term binds
    (2.0, -5000.0, "force"),   # a slow sound and a strong gravity: the force term binds at first
])
def test_adaptive_step_never_exceeds_its_cfl_bound_on_a_dam_break(sound_speed, gravity, binding):
    """A dam break with DBC walls and a random velocity field (so that mu_ij and the boundary pairs matter):
    each step's dt equals the brute-force bound to rounding, and never exceeds it."""
    doc = dam_break(fluid={"sound_speed": sound_speed, "gravity": [0.0, 0.0, gravity]})
    solver = solver_with(doc, velocity_scale=0.5)
    cfl = solver.params.cfl
    seen, approach_mattered = set(), False
    for _ in range(8):
        run_stages(solver)
        expected = brute_force_bound(solver, cfl, sound_speed)
        assert expected["wall_pairs"] > 0
        solver.advance(1)
        assert solver.last_dt <= expected["bound"] * (1 + 1e-12)
        assert solver.last_dt == pytest.approx(expected["bound"], rel=1e-12)
        seen.add(expected["binding"])
        approach_mattered |= expected["without_approach"] > 1.01 * expected["bound"]
    assert binding in seen
    assert approach_mattered, "the test should exercise the max |mu_ij| term"


def test_frames_land_on_exact_times_and_count_only_the_steps_taken():
    """stop_at(t), then more steps than needed: time == t exactly, the extra steps skipped and not counted,
    every step at most the chosen one, a short remainder split in two halves rather than left as a sliver;
    the next stop goes on from there."""
    case = case_from_dict(lone(velocity=(0.3, -0.2, 0.5)))
    dt = rest_time_step(case)   # 1.3e-4 s, the step of a lone particle at rho0
    solver = Solver(case, NumpyBackend("float64"))
    solver.stop_at(0.001)
    solver.advance(50)
    # 6 full steps reach 7.8e-4 s; 2.2e-4 s remain, less than 2 dt: two halves of 1.1e-4 s.
    assert solver.state.time == 0.001
    assert solver.state.step == 8
    assert solver.last_dt == pytest.approx(0.5 * (0.001 - 6 * dt), rel=1e-9)
    before = solver.host_state()
    solver.advance(5)   # already there: nothing happens
    assert (solver.state.step, solver.state.time) == (8, 0.001)
    np.testing.assert_array_equal(solver.host_state().position, before.position)

    solver.stop_at(0.0025)
    steps = []
    while solver.state.time < 0.0025:
        solver.advance(1)
        steps.append(solver.last_dt)
        assert len(steps) < 100
    assert solver.state.time == 0.0025
    assert solver.state.step == 8 + len(steps)
    assert all(0 < step <= dt for step in steps)
    assert sum(steps) == pytest.approx(0.0015, rel=1e-12)
    assert min(steps) >= 0.5 * dt * (1 - 1e-12)   # no sliver shorter than half a step


def test_a_step_below_dt_min_stops_the_run_with_a_diagnosis_and_leaves_the_state():
    case = case_from_dict(lone(velocity=(0.3, -0.2, 0.5), time={"dt_min": 1.0}))   # far above 1.3e-4 s
    solver = Solver(case, NumpyBackend("float64"))
    start = solver.host_state()
    with pytest.raises(SimulationDiverged, match=r"time\.dt_min"):
        solver.advance(3)
    after = solver.host_state()
    assert (solver.state.step, solver.state.time) == (0, 0.0)
    np.testing.assert_array_equal(after.position, start.position)
    np.testing.assert_array_equal(after.velocity, start.velocity)

    # Mid-run: five good steps, then a floor above the step; the state stays at step 5.
    solver = Solver(case_from_dict(lone(velocity=(0.3, -0.2, 0.5))), NumpyBackend("float64"))
    solver.advance(5)
    at_five = solver.host_state()
    solver.params = dataclasses.replace(solver.params, dt_min=2 * rest_time_step(solver.case))
    for _ in range(2):   # and it stays stopped
        with pytest.raises(SimulationDiverged, match=r"\(step 5\), below time\.dt_min"):
            solver.advance(10)
        assert (solver.state.step, solver.state.time) == (5, at_five.time)
        np.testing.assert_array_equal(solver.host_state().position, at_five.position)
        np.testing.assert_array_equal(solver.host_state().velocity, at_five.velocity)


# ----------------------------------------------------------------------------------------------------------
# 5-6. The Verlet integrator.


@pytest.mark.parametrize("dt", [1.0e-4, "auto"])
def test_verlet_is_exact_for_a_constant_acceleration_and_euler_is_off_by_its_known_term(dt):
    """A lone particle thrown upwards: Verlet gives x = x0 + v0 t + g t^2/2, v = v0 + g t to rounding (its
    position update is the Taylor series, its velocity update exact for constant a); semi-implicit Euler,
    x_n = x0 + v0 t + g dt^2 n(n+1)/2, is off by dt g t / 2 in x."""
    v0 = np.array([0.3, -0.2, 0.5])
    g = np.array(G)
    finals = {}
    for integrator in ("verlet", "euler"):
        time = {"dt": dt, "integrator": integrator, **({"verlet_every": 7} if integrator == "verlet" else {})}
        solver = Solver(case_from_dict(lone(velocity=tuple(v0), time=time)), NumpyBackend("float64"))
        x0 = solver.host_state().position[0].copy()
        solver.advance(100)
        state = solver.host_state()
        t = solver.state.time
        step = rest_time_step(solver.case)
        assert solver.state.step == 100 and t == pytest.approx(100 * step, rel=1e-13)
        exact_x, exact_v = x0 + v0 * t + 0.5 * g * t * t, v0 + g * t
        finals[integrator] = state
        np.testing.assert_allclose(state.velocity[0], exact_v, rtol=1e-12, atol=1e-14)
        if integrator == "verlet":
            np.testing.assert_allclose(state.position[0], exact_x, rtol=1e-12)
            np.testing.assert_allclose(state.previous_velocity[0], v0 + g * (t - step), rtol=1e-12, atol=1e-14)
        else:
            error = state.position[0] - exact_x
            np.testing.assert_allclose(error, 0.5 * step * g * t, rtol=1e-6, atol=1e-14)
            assert abs(error[2]) > 1e5 * 1e-12 * abs(exact_x[2])   # far outside Verlet's tolerance


def test_verlet_takes_its_euler_steps_on_multiples_of_verlet_every():
    """A 3 x 3 x 3 block with a random velocity field (pressure and viscous forces vary from particle to
    particle): step k with k % 3 == 0 is v^(n+1) = v^n + dt a^n, the others v^(n+1) = v^(n-1) + 2 dt a^n (rho
    likewise with d rho/dt), every one x^(n+1) = x^n + dt v^n + dt^2 a^n / 2 and keeps v^n as the previous."""
    dt = 1.0e-4
    doc = document((0.45, 0.45, 0.45), (0.48, 0.48, 0.48), (1.0, 1.0, 1.0),
                   time={"dt": dt, "integrator": "verlet", "verlet_every": 3})
    solver = solver_with(doc, velocity_scale=0.5)
    assert solver.state.count == 27
    kinds = []
    for k in range(8):
        before = solver.host_state()
        solver.advance(1)
        after = solver.host_state()
        a, rate = after.acceleration, np.array(solver.workspace.density_rate)   # a^n, d rho^n/dt of this step
        np.testing.assert_array_equal(after.id, before.id)
        euler = k % 3 == 0
        kinds.append(euler)
        if euler:
            velocity, density = before.velocity + dt * a, before.density + dt * rate
            other = before.previous_velocity + 2 * dt * a
        else:
            velocity, density = before.previous_velocity + 2 * dt * a, before.previous_density + 2 * dt * rate
            other = before.velocity + dt * a
        scale = np.abs(before.velocity).max()
        np.testing.assert_allclose(after.velocity, velocity, rtol=1e-13, atol=1e-13 * scale, err_msg=f"step {k}")
        assert np.abs(other - velocity).max() > 1e4 * 1e-13 * scale, "the two updates must differ"
        np.testing.assert_allclose(after.density, density, rtol=1e-13, err_msg=f"step {k}")
        np.testing.assert_allclose(after.position, before.position + dt * before.velocity + 0.5 * dt * dt * a,
                                   rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(after.previous_velocity, before.velocity)
        np.testing.assert_array_equal(after.previous_density, before.density)
    assert kinds == [True, False, False, True, False, False, True, False]


# ----------------------------------------------------------------------------------------------------------
# 7. Dynamic boundary particles.


def wall_pairs(fluid_x, walls):
    """Every (fluid i, boundary b) pair closer than R, by cKDTree: i, b, r, x_i - x_b."""
    near = cKDTree(fluid_x).sparse_distance_matrix(cKDTree(walls), SUPPORT, output_type="ndarray")
    i, b = near["i"], near["j"]
    dx = fluid_x[i] - walls[b]
    return i, b, np.sqrt(np.sum(dx * dx, axis=1)), dx


def test_dynamic_boundary_density_rate_is_the_brute_force_sum_and_rho_b_stays_at_or_above_rho0():
    """d rho_b/dt = sum_i m F(r_ib) v_i . (x_i - x_b) over the fluid neighbours of each boundary particle, for
    a random velocity field next to the walls; the step gives rho_b = max(rho0, rho0 + dt d rho_b/dt) from
    rho0, and rho_b never falls below rho0 over the steps after."""
    solver = solver_with(dam_break(), velocity_scale=0.5)
    run_stages(solver)
    state = solver.host_state()
    walls = solver.boundary.position
    i, b, r, dx = wall_pairs(state.position, walls)
    m = solver.params.particle_mass
    assert m == pytest.approx(REST * SPACING**3, rel=1e-12)
    np.testing.assert_array_equal(solver.boundary.psi, np.full(len(walls), m))   # DBC: Psi_b = m
    term = m * get_kernel("wendland").grad_factor(r, SUPPORT) * np.sum(state.velocity[i] * dx, axis=1)
    expected = np.bincount(b, weights=term, minlength=len(walls))
    rate = np.array(solver.workspace.boundary_rate)
    np.testing.assert_allclose(rate, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    assert (expected > 0).any() and (expected < 0).any()   # fluid arriving and leaving: the clamp is tested

    solver.advance(1)
    rho_b = solver.host_state().boundary_density
    np.testing.assert_allclose(rho_b, np.maximum(REST, REST + solver.last_dt * expected), rtol=1e-15)
    assert (rho_b > REST).any()
    for _ in range(20):
        solver.advance(1)
        assert solver.host_state().boundary_density.min() >= REST


def test_boundary_diffusion_adds_the_brute_force_diffusion_term_to_the_dynamic_boundary_rate():
    """With ``domain.boundary_diffusion``: d rho_b/dt = sum_i m F v_i . x_ib - 2 delta h c0 m (rho_i - rho_b -
    rho^H_ib) r^2 F / ((r^2 + eta^2) rho_i), rho^H_ib = (rho0 / c0^2) g . (x_i - x_b), by brute force for uneven
    fluid and boundary densities; on a state whose densities follow the hydrostatic profile and at rest, the rate
    is zero (the wall keeps the density of resting water), while Molteni's term without rho^H would not be.
    The fluid's own density rate and acceleration are unchanged by the option."""
    doc = dam_break()
    doc["domain"]["boundary_diffusion"] = True
    case = case_from_dict(doc)
    seeded = seed_particles(case)
    rng = np.random.default_rng(5)
    velocity = rng.normal(scale=0.5, size=seeded.velocity.shape)
    fluid_rho = REST * (1.0 + 0.01 * rng.random(seeded.count))
    solver = Solver(case, NumpyBackend("float64"), state=seeded.replace(
        velocity=velocity, density=fluid_rho, pressure=tait_pressure(fluid_rho), boundary_density=None))
    walls = solver.boundary.position
    wall_rho = REST * (1.0 + 0.02 * rng.random(len(walls)))
    solver.backend.set_boundary_density(solver.workspace, wall_rho)
    run_stages(solver)
    state = solver.host_state()
    rho, rho_b = state.density, solver.backend.boundary_density(solver.workspace)
    np.testing.assert_array_equal(rho_b, wall_rho)
    i, b, r, dx = wall_pairs(state.position, walls)
    m, delta = solver.params.particle_mass, solver.params.delta
    assert delta == 0.1
    grad = get_kernel("wendland").grad_factor(r, SUPPORT)
    continuity = m * grad * np.sum(state.velocity[i] * dx, axis=1)

    def diffusion(rho_i, rho_w):
        hydrostatic = REST / SOUND**2 * (dx @ np.array(G))
        return (-2.0 * delta * SMOOTHING * SOUND * m * (rho_i - rho_w - hydrostatic) * r * r * grad
                / ((r * r + ETA2) * rho_i))

    expected = np.bincount(b, weights=continuity + diffusion(rho[i], rho_b[b]), minlength=len(walls))
    diffusion_only = np.bincount(b, weights=diffusion(rho[i], rho_b[b]), minlength=len(walls))
    assert np.abs(diffusion_only).max() > 0.1 * np.abs(expected).max()   # the term is not negligible here
    rate = np.array(solver.workspace.boundary_rate)
    np.testing.assert_allclose(rate, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())

    # One-way: the fluid's own rate and forces are those of the same state without the option.
    doc["domain"]["boundary_diffusion"] = False
    without = Solver(case_from_dict(doc), NumpyBackend("float64"), state=seeded.replace(
        velocity=velocity, density=fluid_rho, pressure=tait_pressure(fluid_rho), boundary_density=None))
    without.backend.set_boundary_density(without.workspace, wall_rho)
    run_stages(without)
    np.testing.assert_array_equal(without.workspace.density_rate, solver.workspace.density_rate)
    np.testing.assert_array_equal(without.state.acceleration, solver.state.acceleration)
    np.testing.assert_allclose(without.workspace.boundary_rate,
                               np.bincount(b, weights=continuity, minlength=len(walls)), rtol=1e-12,
                               atol=1e-12 * np.abs(expected).max())

    # At rest on the hydrostatic profile rho(z) = rho0 (1 - g_z (z - z0) / c0^2) the diffusion vanishes.
    profile = lambda z: REST * (1.0 + 9.81 * (0.08 - z) / SOUND**2)   # noqa: E731
    at_rest = seeded.replace(velocity=np.zeros_like(velocity), density=profile(seeded.position[:, 2]),
                             pressure=tait_pressure(profile(seeded.position[:, 2])), boundary_density=None)
    solver = Solver(case, NumpyBackend("float64"), state=at_rest)
    solver.backend.set_boundary_density(solver.workspace, profile(walls[:, 2]))
    run_stages(solver)
    rate = np.array(solver.workspace.boundary_rate)
    molteni = np.bincount(b, weights=-2.0 * delta * SMOOTHING * SOUND * m * (
        profile(state.position[i, 2]) - profile(walls[b, 2])) * r * r * grad / ((r * r + ETA2) * profile(
        state.position[i, 2])), minlength=len(walls))
    assert np.abs(rate).max() < 1e-9 * np.abs(molteni).max()


def brute_force_acceleration(x, v, rho, walls, rho_b, viscosity_model, mu_laminar=0.0):
    """a_i = g + sum_j [-m (P_i/rho_i^2 + P_j/rho_j^2) F x_ij + viscous] + sum_b [-m (P_i/rho_i^2 + P_b/rho_b^2)
    F x_ib + viscous], the viscous term Monaghan's -m Pi_ij F x_ij (Pi_ij = -alpha c0 mu_ij / rho_bar, approaching
    pairs only) or the laminar mu m L (v_j - v_i) / (rho_i rho_j); v_b = 0, the boundary particles of mass m."""
    kernel = get_kernel("wendland")
    m = REST * SPACING**3
    p, p_b = tait_pressure(rho), tait_pressure(rho_b)
    a = np.tile(np.array(G), (len(x), 1))
    sources = [(x, v, rho, p)] + ([(walls, np.zeros_like(walls), rho_b, p_b)] if len(walls) else [])
    for other_x, other_v, other_rho, other_p in sources:
        for n in range(len(x)):
            dx = x[n] - other_x
            r = np.sqrt(np.sum(dx * dx, axis=1))
            near = (r < SUPPORT) & (r > 0)
            dx, r, vj, rj, pj = dx[near], r[near], other_v[near], other_rho[near], other_p[near]
            grad = kernel.grad_factor(r, SUPPORT)
            coefficient = -m * (p[n] / rho[n]**2 + pj / rj**2) * grad
            dv = vj - v[n]
            if viscosity_model == "artificial":
                approach = -np.sum(dv * dx, axis=1)             # v_ij . x_ij
                mu = SMOOTHING * approach / (r * r + ETA2)
                pi = np.where(approach < 0, -ALPHA * SOUND * mu / (0.5 * (rho[n] + rj)), 0.0)
                coefficient = coefficient - m * pi * grad
                a[n] += np.sum(coefficient[:, None] * dx, axis=0)
            else:
                laminar = mu_laminar * m / (rho[n] * rj) * kernel.laplacian(r, SUPPORT)
                a[n] += np.sum(coefficient[:, None] * dx + laminar[:, None] * dv, axis=0)
    return a


@pytest.mark.parametrize("viscosity_model", ["artificial", "laminar"])
@pytest.mark.parametrize("toward_the_floor", [True, False])
def test_force_from_a_dynamic_wall_at_rest_is_the_brute_force_sum(viscosity_model, toward_the_floor):
    """One fluid particle 1.2 s above the floor (rho_i = 1003, so P_i > 0) over boundary particles of uneven
    densities rho_b in [rho0, rho0 + 10]: a_i - g is the brute-force sum over the walls' particles within R."""
    fluid = {} if viscosity_model == "artificial" else {"viscosity_model": "laminar", "alpha": None,
                                                        "viscosity": 1.0e-3}
    doc = document((0.045, 0.045, 0.007), (0.055, 0.055, 0.017), (0.1, 0.1, 0.1), boundary="dynamic", layers=3,
                   fluid=fluid, velocity=(0.2, -0.1, -0.4 if toward_the_floor else 0.4))
    case = case_from_dict(doc)
    seeded = seed_particles(case)
    assert seeded.count == 1
    count = len(Solver(case, NumpyBackend("float64")).boundary.position)
    rho_b = REST + 10.0 * np.random.default_rng(5).random(count)
    solver = Solver(case, NumpyBackend("float64"),
                    state=seeded.replace(density=np.array([1003.0]), boundary_density=rho_b))
    np.testing.assert_array_equal(solver.host_state().boundary_density, rho_b)
    run_stages(solver)
    state = solver.host_state()
    walls = solver.boundary.position
    assert len(wall_pairs(state.position, walls)[0]) >= 9   # the floor's layers under it
    expected = brute_force_acceleration(state.position, state.velocity, state.density, walls, rho_b,
                                        viscosity_model, 1.0e-3)
    gravity = np.array(G)
    np.testing.assert_allclose(state.acceleration - gravity, expected - gravity, rtol=1e-12,
                               atol=1e-12 * np.abs(expected - gravity).max())
    assert np.abs(expected - gravity).max() > 1.0   # the wall pushes (m/s^2)


def test_a_water_column_at_rest_on_a_dynamic_floor_does_not_leak():
    """A 4 x 4 x 6 column filling a 4 x 4 cm tank, Verlet with dt = "auto": 200 steps later (t ~ 0.026 s)
    the floor's boundary particles carry it, the gap to their first layer (at z = -s/2) closes by less than
    half a spacing, and no particle reaches the domain's clamp at z = 0, which would hide a leak."""
    doc = document((0.0, 0.0, 0.0), (0.04, 0.04, 0.06), (0.04, 0.04, 0.1), boundary="dynamic", layers=3,
                   time={"integrator": "verlet"})
    solver = Solver(case_from_dict(doc), NumpyBackend("float64"))
    assert solver.state.count == 96
    for _ in range(4):
        solver.advance(50)
        state = solver.host_state()
        assert np.isfinite(state.position).all()
        assert state.position[:, 2].min() > 0.25 * SPACING
    floor = solver.boundary.position[:, 2] < 0
    assert state.boundary_density[floor].max() > REST   # the floor carries the column's weight
    assert np.abs(state.velocity).max() < 0.1 * math.sqrt(9.81 * 0.06)


# ----------------------------------------------------------------------------------------------------------
# 8. Stop and resume.


ALL_ARRAYS = ParticleState.ARRAYS + ParticleState.OPTIONAL_ARRAYS


def test_solver_resumed_from_a_host_state_equals_the_uninterrupted_run_bit_for_bit():
    """Verlet (an Euler step every 7, the next one after the stop) + DBC + dt = "auto": 13 steps, the host
    state, a new solver from it, 17 more equal 30 straight steps, every array (previous velocity and density,
    the boundary's density) and the clock."""
    doc = dam_break(time={"integrator": "verlet", "verlet_every": 7})
    straight = solver_with(doc, velocity_scale=0.3)
    straight.advance(30)
    first = solver_with(doc, velocity_scale=0.3)
    first.advance(13)
    saved = first.host_state()
    assert all(getattr(saved, name) is not None for name in ALL_ARRAYS)
    resumed = Solver(first.case, NumpyBackend("float64"), state=saved)
    resumed.advance(17)
    a, b = straight.host_state(), resumed.host_state()
    assert (a.step, a.time) == (b.step, b.time) == (30, straight.state.time)
    assert straight.last_dt == resumed.last_dt
    for name in ALL_ARRAYS:
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    assert (a.boundary_density > REST).any()


def reliability_helpers():
    from tests import test_reliability

    return test_reliability


def run_stopped_and_resumed(tmp_path, monkeypatch, doc: dict, stop_step: int):
    """run_case straight, and stopped after ``stop_step`` steps then resumed (tests/test_reliability.py's
    StopAtStep, one step per piece); returns the two run folders. Both checkpoints, the stop's and the final
    one, hold every array the formulation carries."""
    from sph.config import load_case
    from sph.errors import RunInterrupted
    from sph.run import Pacer, load_resume, run_case

    helpers = reliability_helpers()
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    path = tmp_path / "case.toml"
    path.write_text(helpers.case_text(doc))
    case = load_case(path)
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    run_case(case, NumpyBackend("float64"), straight, progress=False)
    backend = helpers.StopAtStep(NumpyBackend("float64"), stop_step, None)
    with pytest.raises(RunInterrupted):
        run_case(case, backend, stopped, progress=False, stop=backend.stop)
    resumed_case, checkpoint = load_resume(stopped)
    assert checkpoint.step == stop_step
    assert all(getattr(checkpoint.state, name) is not None for name in CARRIED)
    run_case(resumed_case, NumpyBackend("float64"), stopped, progress=False, resume=checkpoint)
    with np.load(straight / "checkpoint.npz") as data:   # the final one
        assert CARRIED <= set(data.files), sorted(CARRIED - set(data.files))
    return helpers, straight, stopped


def run_document(time: dict) -> dict:
    doc = dam_break(time={"end": 0.004, "integrator": "verlet", "verlet_every": 7, **time})
    doc["output"] = {"interval": 0.001, "checkpoint_every": 2}
    return doc


CARRIED = {"previous_velocity", "previous_density", "boundary_density"}


def test_run_stopped_and_resumed_with_verlet_and_dynamic_boundaries_equals_the_straight_run(tmp_path,
                                                                                          monkeypatch):
    """sph.run.run_case with a fixed dt (40 steps, frames every 10): stopped at step 13 and resumed, the frames
    and the final checkpoint equal the straight run's bit for bit; the stop's checkpoint holds Verlet's
    previous arrays and the boundary's density."""
    helpers, straight, stopped = run_stopped_and_resumed(tmp_path, monkeypatch, run_document({"dt": 1.0e-4}), 13)
    helpers.assert_same_runs(straight, stopped)


def test_run_extended_from_its_final_checkpoint_keeps_the_dynamic_boundary_density(tmp_path):
    """A run of 20 steps extended to the case's 40 from its final checkpoint is the 40-step run, bit for bit,
    the checkpoint holding every carried array (as a crash's resume from the last regular frame needs too)."""
    from sph.config import load_case
    from sph.run import load_resume, run_case

    helpers = reliability_helpers()
    path = tmp_path / "case.toml"
    path.write_text(helpers.case_text(run_document({"dt": 1.0e-4})))
    case = load_case(path)
    run_case(case, NumpyBackend("float64"), tmp_path / "straight", progress=False)
    run_case(case, NumpyBackend("float64"), tmp_path / "extended", steps=20, progress=False)
    with np.load(tmp_path / "extended" / "checkpoint.npz") as data:
        assert CARRIED <= set(data.files), sorted(CARRIED - set(data.files))
    resumed_case, resumed_from = load_resume(tmp_path / "extended")
    assert (resumed_from.state.boundary_density > REST).any()
    run_case(resumed_case, NumpyBackend("float64"), tmp_path / "extended", steps=40, progress=False,
             resume=resumed_from)
    helpers.assert_same_runs(tmp_path / "straight", tmp_path / "extended")


def test_run_stopped_and_resumed_with_the_adaptive_step_equals_the_straight_run(tmp_path, monkeypatch):
    """The same with dt = "auto": frames on their exact times, the resumed run equal bit for bit."""
    helpers, straight, stopped = run_stopped_and_resumed(tmp_path, monkeypatch, run_document({"dt": "auto"}), 13)
    helpers.assert_same_runs(straight, stopped)
    times = [time for _, time in helpers.read_series(straight)]
    assert times == [0.0, 0.001, 0.002, 0.003, 0.004]


# ----------------------------------------------------------------------------------------------------------
# 9. The keys.


@pytest.mark.parametrize("change, message", [
    ({"fluid": {"density": "summation", "delta": None}},
     r"'domain\.boundary' = 'dynamic'.*fluid\.density = 'continuity'"),
    ({"time": {"dt": 1.0e-4, "cfl": 0.3}}, r"'time\.cfl' is a key of the adaptive step.*time\.dt = \"auto\""),
    ({"time": {"dt": 1.0e-4, "dt_min": 1.0e-7}}, r"'time\.dt_min' is a key of the adaptive step"),
    ({"time": {"verlet_every": 10}}, r"'time\.verlet_every' is a key of the Verlet integrator"),
    ({"time": {"integrator": "euler", "verlet_every": 10}}, r"'time\.verlet_every'.*time\.integrator = \"verlet\""),
    ({"time": {"dt": "fast"}}, r"'time\.dt' must be a finite number > 0 or \"auto\", got 'fast'"),
    ({"time": {"integrator": "leapfrog"}}, r"'time\.integrator' must be one of 'euler', 'verlet'"),
    ({"domain": {"boundary": "reflect"}},
     r"'domain\.layers' counts boundary particle layers.*'particles' or 'dynamic'"),
    ({"domain": {"layers": 0}}, r"'domain\.layers' must be an integer > 0"),
    ({"time": {"cfl": 0.0}}, r"'time\.cfl' must be a finite number > 0"),
    ({"time": {"dt_min": -1.0}}, r"'time\.dt_min' must be a finite number > 0"),
    ({"domain": {"boundary": "particles", "boundary_diffusion": True}},
     r"'domain\.boundary_diffusion'.*needs domain\.boundary = 'dynamic'.*\(domain\.boundary is 'particles'\)"),
    ({"domain": {"boundary_diffusion": True}, "fluid": {"delta": 0.0}},
     r"'domain\.boundary_diffusion'.*fluid\.delta > 0 \(fluid\.delta is 0\.0\)"),
    ({"domain": {"boundary_diffusion": "yes"}}, r"'domain\.boundary_diffusion'"),
])
def test_bad_combinations_of_the_keys_get_one_message(change, message):
    doc = dam_break(layers=2)
    for section, values in change.items():
        for key, value in values.items():
            if value is None:
                doc[section].pop(key, None)
            else:
                doc[section][key] = value
    with pytest.raises(CaseError, match=message):
        case_from_dict(doc)


def test_layers_and_defaults_of_the_keys():
    """domain.layers sets the boundary's thickness (default ceil(R/s) = 3); absent keys take their defaults;
    Verlet without dt = "auto" and DBC with a fixed dt are valid."""
    two = Solver(case_from_dict(dam_break(layers=2)), NumpyBackend("float64")).boundary.position
    three = Solver(case_from_dict(dam_break(layers=None)), NumpyBackend("float64")).boundary.position
    assert two[:, 2].min() == pytest.approx(-1.5 * SPACING) and three[:, 2].min() == pytest.approx(-2.5 * SPACING)
    assert len(three) > len(two)
    case = case_from_dict(dam_break(time={"integrator": "verlet"}))
    assert (case.time.cfl, case.time.verlet_every) == (0.2, 40)
    params = Solver(case, NumpyBackend("float64")).params
    assert params.dt_min == pytest.approx(0.01 * rest_time_step(case), rel=1e-15)
    fixed = case_from_dict(dam_break(time={"dt": 1.0e-4, "integrator": "verlet"}))
    assert not fixed.time.adaptive and rest_time_step(fixed) == 1.0e-4


def test_an_adaptive_run_extended_past_its_end_goes_on_with_the_multiples_of_the_interval(tmp_path):
    """A run with the adaptive step ended at t = 0.0025 (between two multiples of the 0.001 s interval, so its
    last frame is there) and extended to 0.0045 writes its next frames at 0.003 and 0.004, the multiples an
    uninterrupted run writes, then the new end; every frame on its exact time."""
    from sph.io.checkpoint import checkpoint_path, read_checkpoint
    from sph.io.series import SeriesIndex
    from sph.run import load_resume, run_case
    from tests.test_formulation import clocked_drop

    document = clocked_drop("reflect", {"dt": "auto", "end": 0.0025})
    document["body"] = document["body"][:1]
    document["output"]["interval"] = 0.001
    case = case_from_dict(document)
    out = tmp_path / "run"
    run_case(case, NumpyBackend(), out, progress=False)
    case, checkpoint = load_resume(out)
    run_case(case, NumpyBackend(), out, t_end=0.0045, progress=False, resume=checkpoint)
    times = [time for _, time in SeriesIndex.read(out, "particles").frames]
    assert times == [0.0, 0.001, 0.002, 0.0025, 0.003, 0.004, 0.0045]
    assert read_checkpoint(checkpoint_path(out)).time == 0.0045
