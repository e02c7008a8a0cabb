"""Terrain: maps, normal-map check, bilinear sampling, the collision rule, terrain.vts, the shipped case.

References are independent of sph/terrain.py: analytic surfaces and their exact normals, gravity integrated
by hand for a lone particle, the generator script's own analytic function, and VTK's reader.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from backends import get_backend
from sph.config import TerrainConfig, case_from_dict, load_case
from sph.errors import CaseError
from sph.solver import Solver
from sph.terrain import (
    below_surface, collide_with_terrain, height_normals, load_terrain, read_terrain_vts, sample,
    terrain_from_heights, write_terrain_vts,
)

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "cases" / "sphere_on_terrain.toml"


def grid(nx=41, ny=31, extent=(0.8, 0.6), origin=(0.1, -0.2)):
    """Pixel-centre coordinates u (ny, nx), v (ny, nx) and the spacing."""
    spacing = (extent[0] / (nx - 1), extent[1] / (ny - 1))
    u = origin[0] + spacing[0] * np.arange(nx)
    v = origin[1] + spacing[1] * np.arange(ny)
    uu, vv = np.meshgrid(u, v, indexing="xy")
    return uu, vv, spacing, origin, extent


def unit(vectors):
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def save_height_png(path, codes):
    """Write uint16 (16-bit) or uint8 codes, given bottom row first, as a picture (top row first)."""
    Image.fromarray(np.ascontiguousarray(codes[::-1])).save(path)


def save_normal_png(path, local_normals, convention="opengl"):
    """Encode (ny, nx, 3) unit normals in (a, b, up) components, bottom row first, as an RGB picture."""
    n = local_normals * np.array([1.0, 1.0 if convention == "opengl" else -1.0, 1.0])
    codes = np.clip(np.round((n + 1.0) * 127.5), 0, 255).astype(np.uint8)
    Image.fromarray(np.ascontiguousarray(codes[::-1]), mode="RGB").save(path)


def bumpy(uu, vv):
    """A surface with slopes along both axes, exact gradient."""
    h = 0.05 + 0.03 * np.sin(2 * np.pi * uu / 0.8) * np.cos(2 * np.pi * vv / 0.6) + 0.02 * vv
    dh_du = 0.03 * (2 * np.pi / 0.8) * np.cos(2 * np.pi * uu / 0.8) * np.cos(2 * np.pi * vv / 0.6)
    dh_dv = -0.03 * (2 * np.pi / 0.6) * np.sin(2 * np.pi * uu / 0.8) * np.sin(2 * np.pi * vv / 0.6) + 0.02
    return h, unit(np.stack([-dh_du, -dh_dv, np.ones_like(h)], axis=-1))


def write_maps(tmp_path, convention="opengl", lo=0.0, hi=0.1):
    """A 16-bit height map of ``bumpy`` and its exact normal map; returns a TerrainConfig for them."""
    uu, vv, spacing, origin, extent = grid()
    h, n = bumpy(uu, vv)
    codes = np.round((h - lo) / (hi - lo) * 65535).astype(np.uint16)
    save_height_png(tmp_path / "h.png", codes)
    save_normal_png(tmp_path / "n.png", n, convention)
    return TerrainConfig(height_map=tmp_path / "h.png", normal_map=tmp_path / "n.png", origin=origin,
                         extent=extent, height_range=(lo, hi), normal_convention=convention)


# --------------------------------------------------------------------------------------------------------
# Sampling on analytic surfaces.


def test_tilted_plane_is_sampled_exactly():
    """Bilinear interpolation reproduces a plane; central differences give its exact normal."""
    uu, vv, spacing, origin, extent = grid()
    p, q = 0.3, -0.2
    terrain = terrain_from_heights(0.1 + p * uu + q * vv, origin, spacing)
    rng = np.random.default_rng(1)
    u = rng.uniform(origin[0], origin[0] + extent[0], 500)
    v = rng.uniform(origin[1], origin[1] + extent[1], 500)
    h, n = sample(np, terrain, u, v)
    np.testing.assert_allclose(h, 0.1 + p * u + q * v, rtol=0, atol=1e-13)
    np.testing.assert_allclose(n, np.broadcast_to(unit(np.array([-p, -q, 1.0])), n.shape), rtol=0, atol=1e-13)


def test_sampling_outside_the_extent_clamps_to_the_edge():
    uu, vv, spacing, origin, extent = grid()
    terrain = terrain_from_heights(0.1 + 0.3 * uu + 0.2 * vv, origin, spacing)
    u = np.array([origin[0] - 1.0, origin[0] + extent[0] + 1.0, 0.5])
    v = np.array([0.0, 0.1, origin[1] + extent[1] + 3.0])
    h, _ = sample(np, terrain, u, v)
    u_edge = np.clip(u, origin[0], origin[0] + extent[0])
    v_edge = np.clip(v, origin[1], origin[1] + extent[1])
    np.testing.assert_allclose(h, 0.1 + 0.3 * u_edge + 0.2 * v_edge, atol=1e-13)


def test_sine_ridge_within_the_bilinear_error_bound():
    """h = A sin(k u): bilinear height error <= dx^2/8 max|h''| = dx^2 A k^2 / 8; with exact pixel normals
    the normal's angle error <= dx^2/8 max|theta''| (theta the tilt angle) plus a third-order term."""
    uu, vv, spacing, origin, extent = grid(nx=81)
    A, k = 0.02, 2 * np.pi / 0.25
    exact_normals = lambda u: unit(np.stack([-A * k * np.cos(k * u), np.zeros_like(u), np.ones_like(u)], -1))
    terrain = terrain_from_heights(A * np.sin(k * uu), origin, spacing, normals=exact_normals(uu))
    u = np.linspace(origin[0], origin[0] + extent[0], 4001)
    v = np.full_like(u, 0.05)
    h, n = sample(np, terrain, u, v)
    dx = spacing[0]
    height_error = np.abs(h - A * np.sin(k * u)).max()
    assert height_error <= dx**2 * A * k**2 / 8 * (1 + 1e-6)
    assert height_error > 0.5 * dx**2 * A * k**2 / 8  # the bound is tight: the test can see a wrong sampler
    fine = np.linspace(0, 2 * np.pi / k, 20001)
    theta = np.arctan(A * k * np.cos(k * fine))
    theta2 = np.abs(np.gradient(np.gradient(theta, fine), fine)).max()
    angle = np.degrees(np.arccos(np.clip(np.sum(n * exact_normals(u), axis=1), -1, 1))).max()
    assert angle <= np.degrees(dx**2 / 8 * theta2) * 1.05


def test_derived_normals_match_the_exact_gradient():
    """Central differences of A sin(k u) err by A k^3 dx^2 / 6 in slope at most; the angle error is below it."""
    uu, vv, spacing, origin, extent = grid(nx=81)
    A, k = 0.02, 2 * np.pi / 0.25
    derived = height_normals(A * np.sin(k * uu), spacing)
    exact = unit(np.stack([-A * k * np.cos(k * uu), np.zeros_like(uu), np.ones_like(uu)], -1))
    angle = np.arccos(np.clip(np.sum(derived * exact, axis=-1), -1, 1))[:, 1:-1]
    assert angle.max() <= A * k**3 * spacing[0] ** 2 / 6


# --------------------------------------------------------------------------------------------------------
# Loading maps.


def test_normal_map_of_the_height_map_passes_the_check(tmp_path):
    terrain = load_terrain(write_maps(tmp_path))
    assert terrain.normal_check is not None and terrain.normal_check.mean_error_deg < 0.5
    uu, vv, *_ = grid()
    _, exact = bumpy(uu, vv)
    angle = np.degrees(np.arccos(np.clip(np.sum(terrain.normals * exact, axis=-1), -1, 1)))
    assert angle.max() < 0.6  # 8-bit channels: about 0.5/127 rad per channel


def test_directx_map_read_as_opengl_names_the_right_convention(tmp_path):
    cfg = write_maps(tmp_path, convention="directx")
    assert load_terrain(dataclasses.replace(cfg, normal_convention="directx")).normal_check.mean_error_deg < 0.5
    with pytest.raises(CaseError) as caught:
        load_terrain(dataclasses.replace(cfg, normal_convention="opengl"))
    message = str(caught.value)
    assert "n.png" in message and "mean" in message
    assert "normal_convention = 'directx'" in message


def test_opengl_map_read_as_directx_names_opengl(tmp_path):
    cfg = write_maps(tmp_path, convention="opengl")
    with pytest.raises(CaseError, match="normal_convention = 'opengl'"):
        load_terrain(dataclasses.replace(cfg, normal_convention="directx"))


def test_mirrored_normal_map_is_detected(tmp_path):
    cfg = write_maps(tmp_path)
    codes = np.asarray(Image.open(cfg.normal_map)).copy()
    codes[..., 0] = 255 - codes[..., 0]
    Image.fromarray(codes, mode="RGB").save(cfg.normal_map)
    with pytest.raises(CaseError, match="red channel inverted"):
        load_terrain(cfg)


def test_sixteen_bits_are_kept_and_pictures_read_bottom_up(tmp_path):
    codes = np.arange(40 * 30, dtype=np.uint16).reshape(30, 40) * 53 + 7  # odd steps: low byte matters
    save_height_png(tmp_path / "h.png", codes)
    assert Image.open(tmp_path / "h.png").mode.startswith("I")
    cfg = TerrainConfig(height_map=tmp_path / "h.png", extent=(1.0, 1.0), height_range=(-0.5, 2.0))
    terrain = load_terrain(cfg)
    np.testing.assert_allclose(terrain.heights, -0.5 + 2.5 * codes / 65535.0, rtol=0, atol=1e-14)
    assert terrain.normal_check is None  # derived


def test_eight_bit_and_npy_height_maps(tmp_path):
    codes = np.tile(np.arange(0, 250, 10, dtype=np.uint8), (5, 1))
    save_height_png(tmp_path / "h8.png", codes)
    t8 = load_terrain(TerrainConfig(height_map=tmp_path / "h8.png", extent=(1.0, 1.0), height_range=(0.0, 1.0)))
    np.testing.assert_allclose(t8.heights, codes / 255.0, atol=1e-15)
    values = np.random.default_rng(0).uniform(size=(6, 7))
    np.save(tmp_path / "h.npy", values)
    tn = load_terrain(TerrainConfig(height_map=tmp_path / "h.npy", extent=(1.0, 1.0), height_range=(1.0, 3.0)))
    np.testing.assert_allclose(tn.heights, 1.0 + 2.0 * values, atol=1e-15)


def test_wrong_image_kinds_are_rejected(tmp_path):
    gray = (np.arange(64).reshape(8, 8) * 4).astype(np.uint8)
    cfg = lambda name, **kw: TerrainConfig(height_map=tmp_path / name, extent=(1.0, 1.0),
                                           height_range=(0.0, 1.0), **kw)
    Image.fromarray(gray).convert("P").save(tmp_path / "palette.png")
    Image.fromarray(gray).convert("RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(gray).convert("RGB").save(tmp_path / "rgb.png")
    for name, mode in (("palette.png", "palette"), ("rgba.png", "RGBA"), ("rgb.png", "RGB")):
        with pytest.raises(CaseError, match=mode) as caught:
            load_terrain(cfg(name))
        assert name in str(caught.value) and "terrain.height_map" in str(caught.value)

    Image.fromarray(gray).save(tmp_path / "h.png")
    Image.fromarray(np.zeros((8, 9, 3), np.uint8) + 128, mode="RGB").save(tmp_path / "small.png")
    with pytest.raises(CaseError, match="same size"):
        load_terrain(cfg("h.png", normal_map=tmp_path / "small.png"))
    Image.fromarray(gray).convert("RGBA").save(tmp_path / "n_rgba.png")
    with pytest.raises(CaseError, match="RGBA.*must be an 8-bit RGB"):
        load_terrain(cfg("h.png", normal_map=tmp_path / "n_rgba.png"))

    (tmp_path / "junk.png").write_bytes(b"this is not a picture" * 10)
    with pytest.raises(CaseError, match="junk.png"):
        load_terrain(cfg("junk.png"))
    whole = (tmp_path / "h.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(CaseError, match="cut.png"):
        load_terrain(cfg("cut.png"))
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(CaseError, match="bad.npy"):
        load_terrain(cfg("bad.npy"))


# --------------------------------------------------------------------------------------------------------
# The collision rule.


def test_collision_rule_on_a_plane():
    """Below and moving in: lifted vertically, v_n -> -e v_n, v_t -> (1-f) v_t. Below and moving out: v_n kept.
    Above: untouched."""
    uu, vv, spacing, origin, _ = grid()
    p = 0.4
    terrain = terrain_from_heights(p * uu, origin, spacing, restitution=0.5, friction=0.25)
    n = unit(np.array([-p, 0.0, 1.0]))
    position = np.array([[0.5, 0.1, p * 0.5 - 0.01], [0.5, 0.1, p * 0.5 - 0.01], [0.5, 0.1, p * 0.5 + 0.01]])
    velocity = np.array([[0.3, 0.1, -1.0], [0.0, 0.2, 1.0], [0.3, 0.1, -1.0]])
    before = velocity.copy()
    collide_with_terrain(np, position, velocity, terrain)
    np.testing.assert_allclose(position[:2, 2], p * 0.5, atol=1e-14)
    assert position[2, 2] == p * 0.5 + 0.01 and np.all(velocity[2] == before[2])
    for row, factor in ((0, -0.5), (1, 1.0)):
        vn0, vn1 = before[row] @ n, velocity[row] @ n
        assert vn1 == pytest.approx(factor * vn0, abs=1e-14)
        np.testing.assert_allclose(velocity[row] - vn1 * n, 0.75 * (before[row] - vn0 * n), atol=1e-14)


def lone_particle_case(tmp_path, slope=0.3, restitution=0.5, friction=0.25, drop=0.02):
    """One particle over a tilted plane h = 0.05 + slope (x - 0.5), as a .npy height map."""
    uu, vv, spacing, origin, extent = grid(nx=21, ny=21, extent=(1.0, 1.0), origin=(0.0, 0.0))
    np.save(tmp_path / "plane.npy", 0.05 + slope * (uu - 0.5))
    start = 0.05 + slope * (0.4 - 0.5) + drop
    document = {
        "fluid": {"particle_mass": 0.0008, "stiffness": 16.0, "viscosity": 1.0, "support_radius": 0.0161527},
        "body": [{"shape": "sphere", "center": [0.4, 0.5, start], "radius": 0.001}],
        "terrain": {"height_map": "plane.npy", "extent": [1.0, 1.0], "height_range": [0.0, 1.0],
                    "restitution": restitution, "friction": friction},
        "domain": {"min": [0.0, 0.0, -0.2], "max": [1.0, 1.0, 0.5]},
        "time": {"dt": 0.0005, "end": 0.2},
        "output": {"interval": 0.01},
    }
    return case_from_dict(document, base=tmp_path)


def test_particle_dropped_on_a_slope_bounces_with_the_restitution(tmp_path):
    """The lone particle feels gravity only, so before collide its velocity is v_prev + g dt (by hand)."""
    slope, e, f = 0.3, 0.5, 0.25
    case = lone_particle_case(tmp_path, slope, e, f)
    solver = Solver(case, get_backend("numpy", "float64"))
    assert solver.state.count == 1
    n = unit(np.array([-slope, 0.0, 1.0]))
    g = np.array(case.fluid.gravity)
    for _ in range(400):
        v_prev = solver.state.velocity[0].copy()
        solver.step()
        v_free = v_prev + case.time.dt * g  # what integrate gave, before collide
        if not np.allclose(solver.state.velocity[0], v_free, rtol=0, atol=1e-12):
            break
    else:
        pytest.fail("the particle never touched the slope")
    v_after = solver.state.velocity[0]
    vn_before, vn_after = v_free @ n, v_after @ n
    assert vn_before < -0.5  # it fell about 2 cm
    assert vn_after == pytest.approx(-e * vn_before, rel=1e-12)
    np.testing.assert_allclose(v_after - vn_after * n, (1 - f) * (v_free - vn_before * n), atol=1e-12)
    x = solver.state.position[0]
    assert x[2] == pytest.approx(0.05 + slope * (x[0] - 0.5), abs=1e-12)  # back on the surface


def test_float32_terrain_collides_in_float32():
    uu, vv, spacing, origin, _ = grid()
    terrain = terrain_from_heights(0.2 * uu + 0.1 * vv, origin, spacing).astype(np.float32)
    assert terrain.heights.dtype == np.float32 and terrain.normals.dtype == np.float32
    rng = np.random.default_rng(3)
    position = rng.uniform([0.1, -0.2, -0.1], [0.9, 0.4, 0.3], (1000, 3)).astype(np.float32)
    velocity = rng.normal(size=(1000, 3)).astype(np.float32)
    collide_with_terrain(np, position, velocity, terrain)
    assert position.dtype == np.float32 and velocity.dtype == np.float32
    assert not np.any(below_surface(np, position, terrain))


@pytest.mark.parametrize("up", [0, 1, 2])
def test_any_up_axis(up):
    """The same plane with each world axis as up: heights along ``up``, slopes along the others in order."""
    uu, vv, spacing, origin, _ = grid()
    terrain = terrain_from_heights(0.1 + 0.3 * uu - 0.2 * vv, origin, spacing, up=up, restitution=0.0, friction=0.0)
    a, b = terrain.horizontal_axes
    position = np.zeros((1, 3))
    position[0, a], position[0, b], position[0, up] = 0.5, 0.1, -1.0
    velocity = np.zeros((1, 3))
    velocity[0, up] = -1.0
    collide_with_terrain(np, position, velocity, terrain)
    assert position[0, up] == pytest.approx(0.1 + 0.3 * 0.5 - 0.2 * 0.1, abs=1e-13)
    normal = np.zeros(3)
    normal[a], normal[b], normal[up] = -0.3, 0.2, 1.0
    assert velocity[0] @ unit(normal) == pytest.approx(0.0, abs=1e-13)  # e = 0: normal velocity removed


def test_gpu_collisions_match_the_reference(gpu):
    """The same array code on CuPy arrays (the maps uploaded with ``with_arrays``) agrees with NumPy."""
    import cupy as cp

    uu, vv, spacing, origin, extent = grid()
    h, n = bumpy(uu, vv)
    for dtype, tolerance in ((np.float64, 1e-12), (np.float32, 1e-5)):
        host = terrain_from_heights(h, origin, spacing, normals=n, restitution=0.3, friction=0.1).astype(dtype)
        device = host.with_arrays(cp.asarray)
        rng = np.random.default_rng(5)
        position = rng.uniform([0.0, -0.3, 0.0], [1.0, 0.5, 0.12], (5000, 3)).astype(dtype)
        velocity = rng.normal(size=(5000, 3)).astype(dtype)
        p_gpu, v_gpu = cp.asarray(position), cp.asarray(velocity)
        collide_with_terrain(np, position, velocity, host)
        collide_with_terrain(cp, p_gpu, v_gpu, device)
        np.testing.assert_allclose(cp.asnumpy(p_gpu), position, atol=tolerance)
        np.testing.assert_allclose(cp.asnumpy(v_gpu), velocity, atol=tolerance * 10)


# --------------------------------------------------------------------------------------------------------
# terrain.vts


def test_terrain_vts_reads_back(tmp_path):
    uu, vv, spacing, origin, _ = grid(nx=7, ny=5)
    h, n = bumpy(uu, vv)
    terrain = terrain_from_heights(h, origin, spacing, up=1, normals=n[..., [0, 2, 1]])
    write_terrain_vts(terrain, tmp_path / "terrain.vts")
    back = read_terrain_vts(tmp_path / "terrain.vts")
    assert back["dims"] == (7, 5, 1)
    points = terrain.world_points().reshape(-1, 3)
    np.testing.assert_allclose(back["points"], points, rtol=1e-6)
    np.testing.assert_allclose(points[:, 1], h.reshape(-1))  # up = y holds the heights
    np.testing.assert_allclose(back["height"], h.reshape(-1), rtol=1e-6)
    np.testing.assert_allclose(back["normal"], terrain.normals.reshape(-1, 3), rtol=1e-6)


def test_terrain_vts_reads_in_vtk(tmp_path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    uu, vv, spacing, origin, _ = grid(nx=7, ny=5)
    terrain = terrain_from_heights(bumpy(uu, vv)[0], origin, spacing)
    write_terrain_vts(terrain, tmp_path / "terrain.vts")
    reader = vtk.vtkXMLStructuredGridReader()
    reader.SetFileName(str(tmp_path / "terrain.vts"))
    reader.Update()
    output = reader.GetOutput()
    assert output.GetExtent() == (0, 6, 0, 4, 0, 0) and output.GetNumberOfPoints() == 35
    np.testing.assert_allclose(vtk_to_numpy(output.GetPoints().GetData()), terrain.world_points().reshape(-1, 3),
                               rtol=1e-6)
    normals = vtk_to_numpy(output.GetPointData().GetArray("normal"))
    np.testing.assert_allclose(normals, terrain.normals.reshape(-1, 3), rtol=1e-6)


# --------------------------------------------------------------------------------------------------------
# The shipped case and its maps.


def load_generator():
    spec = importlib.util.spec_from_file_location("make_terrain", REPO / "tools" / "make_terrain.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shipped_maps_are_what_the_generator_makes():
    generator = load_generator()
    height_codes, normal_codes = generator.make_maps()
    case = load_case(SHIPPED)
    t = case.terrain
    assert Path(t.height_map).name == generator.HEIGHT_FILE and Path(t.normal_map).name == generator.NORMAL_FILE
    assert tuple(t.extent) == generator.EXTENT and tuple(t.origin) == generator.ORIGIN
    assert tuple(t.height_range) == generator.HEIGHT_RANGE
    np.testing.assert_array_equal(np.asarray(Image.open(t.height_map)), height_codes)
    np.testing.assert_array_equal(np.asarray(Image.open(t.normal_map)), normal_codes)
    assert sum(Path(p).stat().st_size for p in (t.height_map, t.normal_map)) < 300_000
    terrain = load_terrain(t)  # the loader's reading matches the generator's analytic surface
    x, y = generator.pixel_centres()
    np.testing.assert_allclose(terrain.heights, generator.height(x, y), atol=0.125 / 65535)


def test_shipped_case_starts_above_the_terrain():
    case = load_case(SHIPPED)
    solver = Solver(case, get_backend("numpy", "float64"))
    assert 9000 <= solver.state.count <= 11000
    assert not np.any(below_surface(np, solver.state.position, solver.terrain, tolerance=-0.03))  # >= 3 cm clear
    lo, hi = np.array(case.domain.min), np.array(case.domain.max)
    assert np.all(lo[:2] == case.terrain.origin) and np.all(hi[:2] == np.add(case.terrain.origin,
                                                                             case.terrain.extent))


def test_short_run_of_the_shipped_case_stays_above_the_surface(tmp_path):
    """A small sphere of the shipped case thrown at the ground from just above it: after 150 steps, through
    run_case, every particle of the last frame is on or above the surface and terrain.vts is there."""
    from sph.io.vtk import read_frame
    from sph.run import run_case

    case = load_case(SHIPPED)
    terrain = load_terrain(case.terrain)
    centre = (0.45, 0.62)
    ground = float(sample(np, terrain, np.array([centre[0]]), np.array([centre[1]]))[0][0])
    ball = {"shape": "sphere", "center": [*centre, ground + 0.05], "radius": 0.04, "velocity": [0.0, 0.0, -1.0]}
    small = load_case(SHIPPED, overrides={"body[0]": ball, "time.end": 0.075})
    summary = run_case(small, get_backend("numpy", "float64"), tmp_path, progress=False)
    assert summary["status"] == "completed" and summary["diagnostics"]["non_finite"] == 0
    frame = read_frame(tmp_path / f"particles_{summary['frames'] - 1:05d}.vtu")
    position = np.asarray(frame.points, dtype=np.float64)
    clearance = position[:, 2] - sample(np, terrain, position[:, 0], position[:, 1])[0]
    assert clearance.min() >= 0.0
    assert np.sum(clearance < 0.002) > 20  # it did land
    assert read_terrain_vts(tmp_path / "terrain.vts")["dims"] == (256, 256, 1)


def test_a_body_seeded_under_the_terrain_is_refused(tmp_path):
    """A sphere lowered into the shipped landscape would be snapped onto the surface at many times the rest
    density: the solver refuses it, naming the body."""
    import dataclasses

    from backends import get_backend
    from sph.config import load_case
    from sph.errors import CaseError
    from sph.solver import Solver

    from conftest import CASES

    case = load_case(CASES / "sphere_on_terrain.toml")
    sphere = case.bodies[0]
    lowered = dataclasses.replace(sphere, center=(sphere.center[0], sphere.center[1], 0.13))
    with pytest.raises(CaseError, match=r"'body\[0\]' starts under the terrain: \d+ of its 10251 particles"):
        Solver(dataclasses.replace(case, bodies=(lowered,)), get_backend("numpy"))
