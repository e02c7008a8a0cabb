"""``sph render``: pictures of a run folder that show something, and clear errors where they cannot.

The pictures are checked against what was put in the scene: particles whose colours span the colour map
(its two ends appear in the colour bar and on the particles), a terrain of a known colour, a frame that
differs from the next one. Tests that draw skip, with the reason, where pyvista or an OpenGL that VTK can
use off screen is missing; the error tests need neither.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from sph import render
from sph.cli import main as sph_main
from sph.io.run_folder import CASE_COPY, FRAME_STEM, TERRAIN_NAME, RunFolder, frame_name
from sph.io.series import SeriesIndex
from sph.io.vtk import write_frame
from sph.model import ParticleState

SIZE = (360, 240)
BACKGROUND_TOP = np.array([0xB9, 0xCD, 0xE0])
VIRIDIS_LOW = np.array([68, 1, 84])       # the colour map's two ends
VIRIDIS_HIGH = np.array([253, 231, 37])

CASE_TOML = """
[case]
name = "synthetic"
[fluid]
gravity = [0.0, 0.0, -9.81]
[domain]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]
"""


@pytest.fixture(scope="module")
def can_draw():
    problem = render.render_problem()
    if problem is not None:
        pytest.skip(f"cannot render here: {problem}")


def sphere_state(centre, radius, spacing, time) -> ParticleState:
    """A lattice ball of particles whose speed grows linearly along x, 0 to 2 m/s (both ends in view)."""
    axis = np.arange(-radius, radius + 1e-12, spacing)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    position = grid[np.linalg.norm(grid, axis=1) <= radius] + np.asarray(centre)
    speed = 2.0 * (position[:, 0] - position[:, 0].min()) / np.ptp(position[:, 0])
    velocity = np.zeros_like(position)
    velocity[:, 2] = -speed
    state = ParticleState.at_rest(position, velocity, 1000.0)
    state.density = 1000.0 + 50.0 * speed
    state.time = time
    return state


def write_run(folder, frames=3, terrain=True, fields=("velocity", "density", "id")):
    """A run folder as `sph run` writes it: frames with their index, case.toml and (optionally) terrain.vts."""
    folder.mkdir(parents=True, exist_ok=True)
    index = SeriesIndex(folder, FRAME_STEM)
    for k in range(frames):
        state = sphere_state((0.15, 0.15, 0.16 - 0.03 * k), 0.05, 0.009, time=0.02 * k)
        name = frame_name(k)
        write_frame(folder / name, state, fields)
        index.add(name, state.time)
    (folder / CASE_COPY).write_text(CASE_TOML)
    if terrain:
        from sph.terrain import Terrain, write_terrain_vts

        n = 33
        x = np.linspace(0.0, 0.3, n)
        heights = 0.02 + 0.015 * np.sin(2 * np.pi * x / 0.3)[None, :] * np.cos(2 * np.pi * x / 0.3)[:, None]
        gy, gx = np.gradient(heights, x, x)
        normals = np.stack([-gx, -gy, np.ones_like(heights)], axis=-1)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        write_terrain_vts(Terrain(heights=heights, normals=normals, origin=np.zeros(2),
                                  spacing=np.full(2, x[1] - x[0])), folder / TERRAIN_NAME)
    return folder


def read_png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def sandy(image: np.ndarray) -> np.ndarray:
    """Mask of the terrain's sand colour under any lighting (yellow particles have far less blue)."""
    red, green, blue = image[..., 0], image[..., 1], image[..., 2]
    return (red > green + 5) & (green > blue + 10) & (blue > 0.6 * green) & (red > 60)


def near(image: np.ndarray, colour: np.ndarray, tolerance: float = 40.0) -> np.ndarray:
    """Mask of the pixels within ``tolerance`` (RGB distance) of ``colour``."""
    return np.linalg.norm(image - colour, axis=-1) < tolerance


# ---- pictures ---------------------------------------------------------------------------------------------


def test_png_shows_particles_terrain_and_colour_bar(tmp_path, can_draw):
    run = write_run(tmp_path / "run")
    out = tmp_path / "frame.png"
    assert sph_main(["render", str(run), "--out", str(out), "--frame", "1", "--size", "x".join(map(str, SIZE))]) == 0
    image = read_png(out)
    assert image.shape == (SIZE[1], SIZE[0], 3)
    assert image.std() > 20, "the picture is (nearly) uniform"

    background = near(image, BACKGROUND_TOP, 25) | near(image, np.array([255, 255, 255]), 25)
    assert 0.1 < 1 - background.mean() < 0.9, "too little or too much is drawn over the background"

    # The colour bar sits at the right (x from 0.86 of the width): both ends of the colour map appear there.
    bar = image[:, int(0.85 * SIZE[0]):]
    assert near(bar, VIRIDIS_LOW).sum() > 20 and near(bar, VIRIDIS_HIGH).sum() > 20, "no colour bar"

    # Particles, whose speeds span 0..2 m/s, show both ends of the map too (darkened by the shading),
    # left of the bar: violet (blue above green, red above green) and yellow (red, green above blue).
    scene = image[:, : int(0.8 * SIZE[0])]
    red, green, blue = scene[..., 0], scene[..., 1], scene[..., 2]
    violet = (blue > green + 30) & (red > green + 15)
    yellow = (red > blue + 80) & (green > blue + 80) & (green > 120)
    assert violet.sum() > 20 and yellow.sum() > 20, (violet.sum(), yellow.sum())

    # The terrain is drawn in an unsaturated sand colour, lit: red > green > blue > 0.6 green.
    assert sandy(scene).mean() > 0.05, "the terrain is not visible"


def test_frames_differ_and_gif_has_one_image_per_frame(tmp_path, can_draw):
    import imageio.v3 as iio

    run = write_run(tmp_path / "run", frames=3, terrain=False)
    first, last = tmp_path / "a.png", tmp_path / "b.png"
    size = "x".join(map(str, SIZE))
    assert sph_main(["render", str(run), "--out", str(first), "--frame", "0", "--size", size]) == 0
    assert sph_main(["render", str(run), "--out", str(last), "--time", "0.04", "--size", size]) == 0
    assert sandy(read_png(first)).mean() < 0.01  # no terrain in this run: the sand check can fail
    changed = np.abs(read_png(first) - read_png(last)).max(axis=-1) > 30
    assert changed.mean() > 0.01, "the particles did not move between frames 0 and 2"

    gif = tmp_path / "series.gif"
    assert sph_main(["render", str(run), "--out", str(gif), "--size", size, "--fps", "10"]) == 0
    frames = iio.imread(gif, index=None)
    assert frames.shape[0] == 3
    assert frames.reshape(3, -1).std(axis=1).min() > 10


def test_mp4_where_imageio_ffmpeg_is_installed(tmp_path, can_draw):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the optional imageio-ffmpeg")
    import imageio.v3 as iio

    run = write_run(tmp_path / "run", frames=3, terrain=False)
    movie = tmp_path / "series.mp4"
    assert sph_main(["render", str(run), "--out", str(movie), "--size", "x".join(map(str, SIZE))]) == 0
    frames = iio.imread(movie, index=None)
    assert frames.shape[:3] == (3, SIZE[1], SIZE[0]) and frames.std() > 10


def test_color_by_density_and_a_real_run(tmp_path, can_draw):
    """A short run of the reference backend renders by density (the colour bar spans its range)."""
    from backends import get_backend
    from sph.config import case_from_dict
    from sph.run import run_case

    case = case_from_dict({
        "case": {"name": "tiny"},
        "fluid": {"rest_density": 1000.0, "particle_mass": 0.0008, "stiffness": 16.0, "viscosity": 1.0,
                  "support_radius": 0.0161527},
        "body": [{"shape": "sphere", "center": [0.1, 0.1, 0.06], "radius": 0.035, "velocity": [0.0, 0.0, 0.0]}],
        "domain": {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
        "time": {"dt": 0.0005, "end": 0.005},
        "output": {"interval": 0.0025},
    })
    run_case(case, get_backend("numpy"), tmp_path / "run", progress=False)
    out = tmp_path / "density.png"
    assert sph_main(["render", str(tmp_path / "run"), "--color", "density", "--out", str(out),
                     "--size", "x".join(map(str, SIZE))]) == 0
    image = read_png(out)
    assert image.std() > 20
    bar = image[:, int(0.85 * SIZE[0]):]
    coolwarm_low, coolwarm_high = np.array([59, 76, 192]), np.array([180, 4, 38])
    assert near(bar, coolwarm_low).sum() > 20 and near(bar, coolwarm_high).sum() > 20


# ---- errors, which need no OpenGL -------------------------------------------------------------------------


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = sph_main(["render", *map(str, argv)])
    return code, capsys.readouterr().err


def test_missing_folder_is_one_message(tmp_path, capsys):
    code, err = run_cli(capsys, tmp_path / "nowhere")
    assert code == 2
    assert err.strip() == f"sph render: error: no run folder at {tmp_path / 'nowhere'}"


def test_folder_without_frames(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, err = run_cli(capsys, tmp_path / "empty")
    assert code == 2 and "holds no frame index" in err and "Traceback" not in err


def test_index_naming_missing_frames(tmp_path, capsys):
    run = write_run(tmp_path / "run", frames=2, terrain=False)
    (run / "particles_00001.vtu").unlink()
    code, err = run_cli(capsys, run)
    assert code == 2 and "particles_00001.vtu" in err


@pytest.mark.parametrize("argv, expected", [
    (["--frame", "5"], "--frame 5 is out of range"),
    (["--frame", "-4"], "--frame -4 is out of range"),
    (["--out", "picture.jpg"], "give --out a .png, .gif or .mp4"),
    (["--out", "series.gif", "--frame", "1"], "--frame and --time pick one frame for a .png"),
    (["--color", "pressure"], "no 'pressure' field"),
    (["--size", "big"], "--size wants WIDTHxHEIGHT"),
    (["--clim", "2", "1"], "--clim wants LOW < HIGH"),
    (["--zoom", "-1"], "--zoom must be a positive number, got -1.0"),
    (["--zoom", "nan"], "--zoom must be a positive number"),
    (["--elevation", "inf"], "--azimuth and --elevation must be finite angles"),
])
def test_bad_arguments(tmp_path, capsys, argv, expected):
    run = write_run(tmp_path / "run", frames=3, terrain=False)
    argv = [str(tmp_path / a) if a.endswith((".jpg", ".gif")) else a for a in argv]
    code, err = run_cli(capsys, run, *argv)
    assert code == 2 and expected in err, err


def test_frame_choice(tmp_path):
    folder = RunFolder(write_run(tmp_path / "run", frames=5, terrain=False))  # frames at t = 0, 0.02, ... 0.08 s
    assert render.pick_frame(folder) == 4
    assert render.pick_frame(folder, frame=-1) == 4 and render.pick_frame(folder, frame=1) == 1
    assert render.pick_frame(folder, time=0.031) == 2 and render.pick_frame(folder, time=9.0) == 4


def test_layout_from_the_case_copy(tmp_path):
    """Domain box, up axis and caption come from case.toml; a case copy that is missing or not TOML leaves
    the defaults (a picture can do without them)."""
    run = write_run(tmp_path / "run", frames=1, terrain=False)
    layout = render.CaseLayout.of(RunFolder(run))
    assert layout.name == "synthetic" and layout.up == 2
    np.testing.assert_array_equal(layout.domain[1], [0.3, 0.3, 0.3])
    (run / CASE_COPY).write_text(CASE_TOML.replace("[0.0, 0.0, -9.81]", "[0.0, -9.81, 0.0]"))
    assert render.CaseLayout.of(RunFolder(run)).up == 1
    (run / CASE_COPY).write_text("not [toml")
    assert render.CaseLayout.of(RunFolder(run)) == render.CaseLayout()


def test_missing_pyvista_says_install_the_render_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvista", None)  # makes find_spec (and import) fail as if absent
    run = write_run(tmp_path / "run", frames=1, terrain=False)
    code, err = run_cli(capsys, run, "--out", tmp_path / "a.png")
    assert code == 2 and "pip install" in err and "[render]" in err


def test_mp4_without_imageio_ffmpeg_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    run = write_run(tmp_path / "run", frames=2, terrain=False)
    code, err = run_cli(capsys, run, "--out", tmp_path / "a.mp4")
    assert code == 2 and "pip install imageio-ffmpeg" in err
    assert not (tmp_path / "a.mp4").exists()


def test_crashing_opengl_names_the_debian_packages(monkeypatch):
    """VTK without a usable OpenGL kills its process: the probe reports the signal and the packages."""
    if render.importlib.util.find_spec("pyvista") is None:
        pytest.skip("pyvista is not installed (the message would be about it instead)")
    problem = render.render_problem(probe="import os; os.abort()")
    assert "signal" in problem
    for package in render.HEADLESS_PACKAGES + render.OSMESA_PACKAGES:
        assert package in problem


def test_missing_library_maps_to_its_package():
    message = render.opengl_message("libXrender.so.1: cannot open shared object file: No such file or directory")
    assert "apt-get install libxrender1" in message
    assert "libegl1" in render.opengl_message("undefined symbol: foo")


@pytest.mark.parametrize("low, high, expected", [
    (0.0, 2.97, (0.0, 3.0, 6)),
    (843.6, 1145.7, (800.0, 1200.0, 4)),
    (-120.0, 3400.0, (-1000.0, 4000.0, 5)),
    (999.0, 1001.0, (999.0, 1001.0, 4)),
])
def test_colour_range_rounds_out_to_round_labels(low, high, expected):
    a, b, n = render.round_limits(low, high)
    assert (a, b, n) == pytest.approx(expected)
    assert a <= low and b >= high and n <= render.MAX_INTERVALS
