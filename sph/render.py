"""Pictures of a run folder: the particles coloured by a field, over the terrain, rendered off screen.

A run folder (written by ``sph run``) holds the particle frames (``particles_00000.vtu``, ... listed with
their simulated times in ``particles.vtu.series`` and ``particles.pvd``), ``terrain.vts`` where the case
has a terrain, and ``case.toml``, from which the domain box and the up axis are read. This module reads
that folder through :class:`sph.io.run_folder.RunFolder` (NumPy only), then draws it with pyvista
(:class:`Scene`): the terrain as a shaded surface, the particles as sphere splats of about one particle
spacing, coloured by speed, density or pressure with a colour bar, the domain box as an outline, and the
simulated time as text. One frame becomes a PNG; the series a GIF, or an MP4 where imageio-ffmpeg is
installed.

Rendering needs a working OpenGL. With no display (a server, CI) VTK's PyPI wheels (9.4 and later) render
through EGL or OSMesa, which come from the system, not from pip. A missing one makes VTK crash the
process rather than raise, so :func:`render_problem` first renders a tiny scene in a child process and,
where that fails, says which Debian packages to install (:data:`HEADLESS_PACKAGES`).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SphError
from .io.atomic import atomic_path
from .io.run_folder import Frame, RunFolder

#: Debian packages that give VTK an OpenGL without a display: EGL (libegl1, which brings Mesa's EGL
#: vendor library libegl-mesa0) and Mesa's DRI drivers with the llvmpipe software rasteriser that EGL
#: loads (libgl1-mesa-dri). ``libosmesa6`` (OSMesa) is VTK's fallback when EGL cannot start.
HEADLESS_PACKAGES = ("libegl1", "libgl1-mesa-dri")
OSMESA_PACKAGES = ("libosmesa6",)
#: For a desktop with an X display, and for VTK wheels older than 9.4, which link these directly.
X11_PACKAGES = ("libgl1", "libglx-mesa0", "libx11-6", "libxrender1")

#: The Debian package of each shared library VTK loads, to turn "libXrender.so.1: cannot open shared
#: object file" into the package that provides it.
LIBRARY_PACKAGES = {
    "libGL.so": "libgl1",
    "libGLX.so": "libglx0",
    "libOpenGL.so": "libopengl0",
    "libEGL.so": "libegl1",
    "libOSMesa.so": "libosmesa6",
    "libGLU.so": "libglu1-mesa",
    "libX11.so": "libx11-6",
    "libXrender.so": "libxrender1",
    "libXext.so": "libxext6",
    "libXcursor.so": "libxcursor1",
    "libXt.so": "libxt6",
    "libXfixes.so": "libxfixes3",
    "libgbm.so": "libgbm1",
}

INSTALL_RENDER_EXTRA = ("rendering needs the optional packages pyvista and imageio: "
                        "pip install 'sph-gpu[render]' (in a checkout: pip install -e '.[render]')")


class RenderUnavailable(SphError):
    """pyvista, or an OpenGL that VTK can use off screen, is missing."""


@dataclass(frozen=True)
class ColorField:
    """A field the particles can be coloured by: its point-data name, the colour bar's title, a colour map."""

    name: str
    title: str
    cmap: str


COLOR_FIELDS = {
    "speed": ColorField("speed", "speed (m/s)", "viridis"),
    "density": ColorField("density", "density (kg/m³)", "coolwarm"),
    "pressure": ColorField("pressure", "pressure (Pa)", "coolwarm"),
}

FORMATS = (".png", ".gif", ".mp4")

#: Each particle is a screen-facing disc shaded as a sphere lit from the upper left of the view:
#: ``offsetVCVSOutput.xy`` runs over the unit disc, the sphere's normal there is (x, y, sqrt(1 - x² - y²)).
#: A floor of 0.45 keeps the rims from turning black, so that a dense fluid reads as one body.
SPHERE_SPLAT = """//VTK::Color::Impl
float r2 = dot(offsetVCVSOutput.xy, offsetVCVSOutput.xy);
if (r2 > 1.0) { discard; }
vec3 sphereNormal = vec3(offsetVCVSOutput.xy, sqrt(1.0 - r2));
float light = 0.45 + 0.55 * max(dot(sphereNormal, normalize(vec3(-0.4, 0.5, 0.77))), 0.0);
ambientColor *= light;
diffuseColor *= light;
"""
#: The terrain's colours from its lowest to its highest point.
TERRAIN_COLORS = ("#9c8462", "#c9b48f", "#ece1c6")
#: Splat radius as a fraction of the particle spacing: a little over one half, so neighbours overlap.
SPLAT_RADIUS = 0.6


# --------------------------------------------------------------------------------------------------------
# What a picture takes from the run folder (no pyvista needed)


@dataclass(frozen=True)
class CaseLayout:
    """What a picture takes from the run's copy of its case; a picture can do without each of them.

    domain:  ((3,), (3,)) the domain box's min and max corners in m, or None
    up:      index of the up axis (opposite to gravity; 2 = z where the case says nothing)
    name:    the case's name, for the picture's caption
    """

    domain: tuple[np.ndarray, np.ndarray] | None = None
    up: int = 2
    name: str = ""

    @classmethod
    def of(cls, run: RunFolder) -> "CaseLayout":
        """Read from the case copy as a plain TOML table, so that a case copy sph.config would reject (a
        terrain image that moved since the run) still gets its picture."""
        document = run.case_document() or {}
        name = str(document.get("case", {}).get("name", ""))
        domain, up = None, 2
        try:
            low, high = (np.asarray(document["domain"][key], float) for key in ("min", "max"))
            if low.shape == high.shape == (3,):
                domain = (low, high)
        except (KeyError, TypeError, ValueError):
            pass
        try:
            gravity = np.asarray(document["fluid"]["gravity"], float)
            if gravity.shape == (3,) and np.any(gravity):
                up = int(np.argmax(np.abs(gravity)))
        except (KeyError, TypeError, ValueError):
            pass
        return cls(domain, up, name)


def pick_frame(run: RunFolder, frame: int | None = None, time: float | None = None) -> int:
    """Index of the frame asked for: ``frame`` (negative counts from the end), else the one nearest the
    simulated time ``time`` in s, else the last."""
    count = len(run.frames)
    if frame is not None:
        if not -count <= frame < count:
            raise SphError(f"--frame {frame} is out of range: {run.directory} has {count} frames "
                           f"(0..{count - 1}, or -1 for the last)")
        return frame % count
    if time is not None:
        return int(np.argmin(np.abs(run.times - time)))
    return count - 1


def color_values(frame: Frame, color: str) -> np.ndarray:
    """The (N,) field to colour by; speed is |velocity| where the frame has no ``speed`` array."""
    values = frame.field(color)
    if values is not None:
        return values.reshape(len(frame.position))
    if color == "speed" and frame.velocity is not None:
        return np.linalg.norm(frame.velocity, axis=1)
    have = ", ".join(sorted(frame.point_data)) or "none"
    raise SphError(f"the frames have no '{color}' field to colour by (they have: {have}); "
                   "add it to the case's [output] fields or pick another --color")


def spacing_of(position: np.ndarray) -> float:
    """Median distance from a particle to its nearest neighbour, m: the size to draw a particle at."""
    if len(position) < 2:
        return 0.01
    from scipy.spatial import cKDTree

    sample = position[:: max(1, len(position) // 2000)]
    distances, _ = cKDTree(position).query(sample, k=2)
    spacing = float(np.median(distances[:, 1]))
    return spacing if spacing > 0 else 0.01


def color_limits(values: list[np.ndarray], color: str) -> tuple[float, float]:
    """One colour range for every frame, so that colours mean the same across a series.

    Speed starts at 0; density and pressure span their extremes, widened by :func:`round_limits` so that
    the colour bar's labels are round numbers. A constant field gets a small range around its value.
    """
    low = min(float(np.min(v)) for v in values)
    high = max(float(np.max(v)) for v in values)
    if color == "speed":
        low = 0.0
    if not high > low:
        pad = max(abs(high) * 0.01, 1e-6)
        low, high = low - pad, high + pad
    return round_limits(low, high)[:2]


MAX_INTERVALS = 6


def round_limits(low: float, high: float, max_intervals: int = MAX_INTERVALS) -> tuple[float, float, int]:
    """(a, b, n): the range [a, b] containing [low, high] whose ends are multiples of a round step
    (1, 2, 2.5 or 5 times a power of ten), the smallest such step that needs n <= max_intervals steps."""
    raw = (high - low) / max_intervals
    power = 10.0 ** np.floor(np.log10(raw))
    for mantissa in (1.0, 2.0, 2.5, 5.0, 10.0, 20.0):
        step = mantissa * power
        a, b = np.floor(low / step + 1e-9) * step, np.ceil(high / step - 1e-9) * step
        intervals = round((b - a) / step)
        if intervals <= max_intervals:
            return float(a), float(b), intervals
    raise AssertionError("not reached: a step of 20 x 10^k always fits")


def label_intervals(low: float, high: float) -> int:
    """How many intervals the colour bar's labels cut [low, high] into: round steps where the ends are
    round (as :func:`round_limits` makes them), else 4."""
    a, b, intervals = round_limits(low, high)
    return intervals if np.isclose(a, low) and np.isclose(b, high) else 4


# --------------------------------------------------------------------------------------------------------
# Can we render here?

_PROBE = r"""
import sys
try:
    import pyvista
    plotter = pyvista.Plotter(off_screen=True, window_size=(48, 48))
    plotter.add_mesh(pyvista.Sphere(), color="red")
    image = plotter.screenshot()
    window = plotter.ren_win.GetClassName()
    plotter.close()
except (ImportError, OSError) as error:
    print("render-probe-error:", error)
    sys.exit(1)
print("render-probe-ok" if image.std() > 0 else "render-probe-blank", window)
"""

_probe_result: dict[tuple, str | None] = {}


def rendering_environment(environ=None) -> dict[str, str]:
    """The environment for VTK: with no display, ask for EGL first rather than an X server.

    VTK (9.4+) otherwise tries X, warns "bad X server connection", then falls back to EGL and OSMesa;
    asking for EGL skips the noise and keeps the OSMesa fallback. A user's own choice is kept.
    """
    environ = dict(os.environ if environ is None else environ)
    if not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
        environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    return environ


def render_problem(probe: str = _PROBE) -> str | None:
    """Why rendering cannot work here, or None. Renders a tiny scene in a child process, once per process.

    A child, because VTK without a usable OpenGL library kills its process (a segmentation fault after
    the warning "libOSMesa not found") instead of raising something Python can catch.
    """
    if importlib.util.find_spec("pyvista") is None:
        return INSTALL_RENDER_EXTRA
    key = (probe,)
    if key not in _probe_result:
        _probe_result[key] = _run_probe(probe)
    return _probe_result[key]


def _run_probe(probe: str) -> str | None:
    try:
        result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300,
                                env=rendering_environment())
    except subprocess.TimeoutExpired:
        return "a test render with VTK did not finish in 300 s: " + _opengl_advice()
    if result.returncode == 0 and "render-probe-ok" in result.stdout:
        return None
    error = re.search(r"render-probe-error: (.*)", result.stdout)
    if error:
        return opengl_message(error.group(1))
    if "render-probe-blank" in result.stdout:
        return "VTK rendered a blank test image: its OpenGL does not draw. " + _opengl_advice()
    how = (f"died with signal {-result.returncode}" if result.returncode < 0
           else f"failed with exit code {result.returncode}")
    detail = _last_vtk_warning(result.stderr)
    return f"a test render with VTK {how}" + (f" ({detail})" if detail else "") + ": " + _opengl_advice()


def _last_vtk_warning(stderr: str) -> str:
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line) for line in stderr.splitlines()]
    messages = [line.split("| ", 1)[1].strip() for line in lines if ("WARN|" in line or "ERR|" in line)]
    tracebacks = [line.strip() for line in lines if line.strip() and not line.startswith(" ")]
    return (messages or tracebacks or [""])[-1][:300]


def _opengl_advice() -> str:
    return ("VTK found no OpenGL it can use without a display. On Debian or Ubuntu install Mesa's "
            f"headless OpenGL: apt-get install {' '.join(HEADLESS_PACKAGES)} "
            f"(or {' '.join(OSMESA_PACKAGES)} for OSMesa); "
            f"with an X display, or a VTK older than 9.4: {' '.join(X11_PACKAGES)}")


def opengl_message(error: str) -> str:
    """One message for an ImportError/OSError from VTK, naming the Debian package of a missing library."""
    match = re.search(r"(lib[A-Za-z0-9_+-]+\.so)(\.[0-9.]+)?", error)
    if match and "cannot open shared object" in error:
        package = LIBRARY_PACKAGES.get(match.group(1))
        if package:
            return (f"VTK cannot load {match.group(0)}, a system OpenGL/X library: "
                    f"on Debian or Ubuntu, apt-get install {package} (headless rendering wants "
                    f"{' '.join(HEADLESS_PACKAGES)})")
    return f"VTK cannot start ({error}): {_opengl_advice()}"


def _import_pyvista():
    problem = render_problem()
    if problem is not None:
        raise RenderUnavailable(problem)
    os.environ.update({k: v for k, v in rendering_environment().items() if k == "VTK_DEFAULT_OPENGL_WINDOW"})
    try:
        import pyvista
    except (ImportError, OSError) as error:
        raise RenderUnavailable(opengl_message(str(error))) from None
    pyvista.OFF_SCREEN = True
    return pyvista


# --------------------------------------------------------------------------------------------------------
# The scene


@dataclass
class View:
    """How the picture looks: window size in pixels, colour field and range, camera angles in degrees."""

    size: tuple[int, int] = (1200, 800)
    color: str = "speed"
    clim: tuple[float, float] | None = None
    azimuth: float = -60.0    # around the up axis, from the first horizontal axis
    elevation: float = 28.0   # above the horizontal plane
    zoom: float = 1.0


class Scene:
    """One pyvista plotter holding the fixed parts (terrain, box, camera); frames swap the particles in."""

    def __init__(self, pyvista, run: RunFolder, view: View, spacing: float, clim: tuple[float, float]):
        self.pv = pyvista
        self.layout = CaseLayout.of(run)
        self.view = view
        self.field = COLOR_FIELDS[view.color]
        self.spacing = spacing
        self.clim = clim
        self.intervals = label_intervals(*clim)
        plotter = pyvista.Plotter(off_screen=True, window_size=list(view.size))
        plotter.set_background("white", top="#b9cde0")
        self.plotter = plotter
        self.bounds = None
        terrain = run.terrain_path
        if terrain is not None:
            self._add_terrain(terrain)
        if self.layout.domain is not None:
            low, high = self.layout.domain
            box = pyvista.Box(bounds=(low[0], high[0], low[1], high[1], low[2], high[2]))
            plotter.add_mesh(box.outline(), color="#7a8799", line_width=1)
            if terrain is None:
                self._add_floor(low, high)
                self._extend_bounds(np.array([low, high]))

    def _add_terrain(self, path: Path) -> None:
        try:
            terrain = self.pv.read(str(path))
        except Exception as error:  # VTK's readers raise several types on a damaged file
            raise SphError(f"cannot read the terrain {path}: {error}") from None
        # Smooth shading wants a surface (pyvista's own conversion of a structured grid draws nothing).
        try:
            surface = terrain.extract_surface(algorithm="dataset_surface")
        except TypeError:  # pyvista before the `algorithm` keyword
            surface = terrain.extract_surface()
        # Sand, darker in the valleys: the relief reads even where the light falls flat on it.
        height = np.asarray(surface.points)[:, self.layout.up]
        surface["terrain height"] = height
        from matplotlib.colors import LinearSegmentedColormap

        sand = LinearSegmentedColormap.from_list("sand", TERRAIN_COLORS)
        self.plotter.add_mesh(surface, scalars="terrain height", cmap=sand, smooth_shading=True, specular=0.1,
                              ambient=0.15, show_scalar_bar=False)
        self._extend_bounds(np.asarray(terrain.points))

    def _add_floor(self, low: np.ndarray, high: np.ndarray) -> None:
        """Without a terrain, the domain's floor as a pale plane, so that the fluid has something to land on."""
        up = self.layout.up
        centre = (low + high) / 2
        centre[up] = low[up]
        normal = np.zeros(3)
        normal[up] = 1.0
        sizes = [high[a] - low[a] for a in range(3) if a != up]
        floor = self.pv.Plane(center=centre, direction=normal, i_size=sizes[0], j_size=sizes[1])
        self.plotter.add_mesh(floor, color="#d2d4d8", ambient=0.2)

    def _extend_bounds(self, points: np.ndarray) -> None:
        low, high = points.min(axis=0), points.max(axis=0)
        if self.bounds is None:
            self.bounds = (low, high)
        else:
            self.bounds = (np.minimum(self.bounds[0], low), np.maximum(self.bounds[1], high))

    def place_camera(self, particles: Frame) -> None:
        """Look at the terrain (or the box) and the particles from above one side, the up axis upright."""
        self._extend_bounds(particles.position)
        low, high = self.bounds
        up = np.zeros(3)
        up[self.layout.up] = 1.0
        horizontal = [a for a in range(3) if a != self.layout.up]
        azimuth, elevation = np.radians(self.view.azimuth), np.radians(self.view.elevation)
        direction = np.zeros(3)  # from the focal point towards the camera
        direction[horizontal[0]] = np.cos(elevation) * np.cos(azimuth)
        direction[horizontal[1]] = np.cos(elevation) * np.sin(azimuth)
        direction[self.layout.up] = np.sin(elevation)
        focus = (low + high) / 2
        camera = self.plotter.camera
        camera.focal_point = focus
        camera.position = focus + direction * float(np.linalg.norm(high - low))
        camera.up = up
        self.plotter.reset_camera(bounds=(low[0], high[0], low[1], high[1], low[2], high[2]))
        camera.zoom(self.view.zoom)

    def _towards_camera(self, position: np.ndarray) -> np.ndarray:
        """Each particle moved one splat radius towards the camera, onto the front of its sphere.

        A splat is a flat disc through the particle's centre facing the camera; one resting on the terrain
        would be cut in half by it. Drawn at the sphere's front point it is cut only where the sphere
        itself would be.
        """
        eye = np.asarray(self.plotter.camera.position, dtype=np.float64)
        towards = eye - position
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        return position + SPLAT_RADIUS * self.spacing * towards

    def show(self, particles: Frame, time: float) -> np.ndarray:
        """Draw one frame; returns the image as (height, width, 3) uint8."""
        pv = self.pv
        cloud = pv.PolyData(self._towards_camera(particles.position))
        cloud[self.field.name] = color_values(particles, self.view.color)
        font = self.view.size[1] / 800  # text scales with the picture's height
        actor = self.plotter.add_mesh(
            cloud, name="particles", scalars=self.field.name, cmap=self.field.cmap, clim=self.clim,
            style="points_gaussian", render_points_as_spheres=True, emissive=False,
            # The title's trailing newline lifts it off the top label.
            scalar_bar_args={"title": self.field.title + "\n", "vertical": True, "position_x": 0.86,
                             "position_y": 0.2, "height": 0.6, "width": 0.05, "color": "black",
                             "title_font_size": max(8, round(18 * font)), "label_font_size": max(7, round(15 * font)),
                             "fmt": "%.4g", "n_labels": self.intervals + 1})
        actor.mapper.SetSplatShaderCode(SPHERE_SPLAT)
        actor.mapper.scale_factor = SPLAT_RADIUS * self.spacing
        caption = f"t = {time:.3f} s" if np.isfinite(time) else ""
        self.plotter.add_text(caption, position="upper_left", font_size=max(6, round(14 * font)), color="black", name="time")
        if self.layout.name:
            self.plotter.add_text(self.layout.name, position="lower_left", font_size=max(5, round(9 * font)), color="#44505e", name="case")
        self.plotter.render()
        return np.asarray(self.plotter.screenshot(return_img=True))[..., :3].copy()

    def close(self) -> None:
        self.plotter.close()


# --------------------------------------------------------------------------------------------------------
# From a run folder to a file


def render_run(run_dir: str | Path, out: str | Path | None = None, frame: int | None = None,
               time: float | None = None, view: View | None = None, every: int = 1,
               fps: float = 25.0) -> Path:
    """Render ``run_dir`` to ``out`` (.png: one frame; .gif or .mp4: the series, every ``every``-th frame).

    Returns the path written. User errors (no such folder, no frames, a format that cannot be written
    here, missing render libraries) raise :class:`~sph.errors.SphError` before anything is drawn.
    """
    view = view or View()
    if view.color not in COLOR_FIELDS:
        raise SphError(f"--color must be one of {', '.join(COLOR_FIELDS)}, got '{view.color}'")
    run = RunFolder(run_dir)
    out = Path(out) if out is not None else run.directory / "render.png"
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise SphError(f"cannot tell the format of {out}: give --out a .png, .gif or .mp4 file name")
    if not out.parent.is_dir():
        raise SphError(f"the folder of --out does not exist: {out.parent}")
    if suffix == ".png":
        indices = [pick_frame(run, frame, time)]
    else:
        if frame is not None or time is not None:
            raise SphError("--frame and --time pick one frame for a .png; a .gif or .mp4 shows the whole series "
                           "(thin it with --every)")
        if every < 1:
            raise SphError(f"--every must be at least 1, got {every}")
        indices = list(range(0, len(run.frames), every))
        if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
            raise RenderUnavailable("writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg "
                                    "(or write a .gif instead)")
        if importlib.util.find_spec("imageio") is None:
            raise RenderUnavailable(INSTALL_RENDER_EXTRA)

    first = run.read_frame(indices[0])
    clim = view.clim
    if clim is None:
        values = [color_values(first, view.color)]
        values += [color_values(run.read_frame(i), view.color) for i in indices[1:]]
        clim = color_limits(values, view.color)
    else:
        color_values(first, view.color)  # say now if the field is missing

    pyvista = _import_pyvista()
    scene = Scene(pyvista, run, view, spacing_of(first.position), clim)
    try:
        scene.place_camera(first)
        if suffix == ".png":
            _write_png(out, scene.show(first, first.time))
        else:
            frames = (first if k == 0 else run.read_frame(i) for k, i in enumerate(indices))
            images = (scene.show(frame, frame.time) for frame in frames)
            _write_animation(out, images, fps)
    finally:
        scene.close()
    return out


def _write_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as temporary:
        Image.fromarray(image).save(temporary, format="PNG", optimize=True)


def _write_animation(path: Path, images, fps: float) -> None:
    """A GIF (pillow, looping) or an MP4 (ffmpeg through imageio-ffmpeg, H.264), frame by frame."""
    import imageio.v2 as imageio

    suffix = path.suffix.lower()
    # ffmpeg picks the container from the file name, so the temporary file keeps the suffix.
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        if suffix == ".gif":
            writer = imageio.get_writer(temporary, format="GIF", mode="I", duration=1000.0 / fps, loop=0)
        else:
            # H.264 wants even sizes; macro_block_size=2 pads to them instead of resizing to 16s.
            writer = imageio.get_writer(temporary, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                        quality=7, macro_block_size=2, pixelformat="yuv420p")
        with writer:
            for image in images:
                writer.append_data(image)
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()
