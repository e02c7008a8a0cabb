"""Load a run folder into ParaView: the particle series coloured by speed, over the terrain.

Run with ParaView's Python (5.10 or later), from the repository root or anywhere:

    pvpython tools/paraview_load.py RUN_DIR                       # a window to look around in
    pvpython tools/paraview_load.py RUN_DIR --screenshot out.png --time 0.16
    pvbatch  tools/paraview_load.py RUN_DIR --screenshot out.png  # no window at all

or in the ParaView application: View > Python Shell > Run Script, after setting the environment variable
SPH_RUN_DIR to the run folder (the GUI passes no arguments to a script).

What it builds, as one would by hand (docs/paraview.md says the same in clicks):
  particles.pvd  -> Calculator "speed" = mag(velocity) -> Point Gaussian, shader "Sphere", radius half the
                    particle spacing (from case.toml: (m / rho0)^(1/3)), coloured by speed with a colour bar
  terrain.vts    -> Surface, a sand colour (where the case has a terrain)
  the simulated time as text in the upper left.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # ParaView bundles Pythons older than 3.11
    tomllib = None

from paraview import simple as pv  # noqa: E402  (ParaView's module: this script needs pvpython)

# The run folder's file names, as sph/io/run_folder.py defines them. ParaView's Python has neither meshio
# nor the project's other dependencies, so this script names them itself rather than importing the package.
PVD_INDEX = "particles.pvd"
CASE_COPY = "case.toml"
TERRAIN_NAME = "terrain.vts"

SAND = [0.79, 0.71, 0.56]
INK = [0.1, 0.1, 0.1]
DEFAULT_SPACING = 0.00928  # m: (0.0008 kg / 1000 kg/m^3)^(1/3), the shipped cases' particle spacing


def particle_spacing(run: Path) -> float:
    """(m / rho0)^(1/3) from the run's copy of its case, in m; the shipped cases' value where unreadable."""
    case = run / CASE_COPY
    if tomllib is None or not case.is_file():
        return DEFAULT_SPACING
    try:
        fluid = tomllib.loads(case.read_text(encoding="utf-8"))["fluid"]
        return (float(fluid["particle_mass"]) / float(fluid["rest_density"])) ** (1.0 / 3.0)
    except (KeyError, ValueError, TypeError, tomllib.TOMLDecodeError):
        return DEFAULT_SPACING


def load(run: Path, view=None):
    """Open ``run`` in ``view`` (the active render view by default); returns (particles display, view)."""
    pvd = run / PVD_INDEX
    if not pvd.is_file():
        raise SystemExit(f"{pvd} not found: give the folder that `sph run` wrote")
    view = view or pv.GetActiveViewOrCreate("RenderView")

    particles = pv.PVDReader(registrationName="particles", FileName=str(pvd))
    # Frames carry velocity; speed is computed here so that any run can be coloured by it.
    speed = pv.Calculator(registrationName="speed", Input=particles)
    speed.ResultArrayName = "speed"
    speed.Function = "mag(velocity)"

    display = pv.Show(speed, view)
    display.SetRepresentationType("Point Gaussian")
    display.ShaderPreset = "Sphere"
    display.GaussianRadius = 0.5 * particle_spacing(run)
    pv.ColorBy(display, ("POINTS", "speed"))
    lut = pv.GetColorTransferFunction("speed")
    lut.ApplyPreset("Viridis (matplotlib)", True)
    try:
        display.RescaleTransferFunctionToDataRangeOverTime()  # one range for all frames
    except AttributeError:  # older ParaView: the range of the frame shown
        display.RescaleTransferFunctionToDataRange(False, True)
    display.SetScalarBarVisibility(view, True)
    bar = pv.GetScalarBar(lut, view)
    bar.Title = "speed (m/s)"
    bar.ComponentTitle = ""
    bar.RangeLabelFormat = "%.3g"
    bar.ScalarBarLength = 0.5
    bar.WindowLocation = "Upper Right Corner"
    bar.TitleColor = bar.LabelColor = INK

    terrain_file = run / TERRAIN_NAME
    if terrain_file.is_file():
        terrain = pv.XMLStructuredGridReader(registrationName="terrain", FileName=[str(terrain_file)])
        surface = pv.Show(terrain, view)
        surface.SetRepresentationType("Surface")
        pv.ColorBy(surface, None)
        surface.AmbientColor = SAND
        surface.DiffuseColor = SAND

    clock = pv.AnnotateTimeFilter(registrationName="time", Input=particles)
    clock.Format = "t = {time:.3f} s"
    label = pv.Show(clock, view)
    label.WindowLocation = "Upper Left Corner"
    label.Color = INK
    label.FontSize = 20

    # A pale sky instead of ParaView's blue-grey, so that the sand and the colour map read as in `sph render`.
    if hasattr(view, "UseColorPaletteForBackground"):
        view.UseColorPaletteForBackground = 0
    view.Background = [1.0, 1.0, 1.0]
    if hasattr(view, "Background2"):
        view.Background2 = [0.73, 0.80, 0.88]
        view.BackgroundColorMode = "Gradient"

    pv.GetAnimationScene().UpdateAnimationUsingDataTimeSteps()
    pv.Render(view)  # ParaView resets the camera at a view's first render: have it before placing ours
    look_from_above_one_side(view, terrain if terrain_file.is_file() else particles)
    return display, view


def look_from_above_one_side(view, source, azimuth_deg=-60.0, elevation_deg=28.0) -> None:
    """Point the camera at ``source``'s bounds from the given angles (z up), as `sph render` does."""
    x0, x1, y0, y1, z0, z1 = source.GetDataInformation().GetBounds()
    centre = [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2]
    size = max(x1 - x0, y1 - y0, z1 - z0, 1e-6)
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = [math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]
    view.CameraFocalPoint = centre
    view.CameraPosition = [c + 2 * size * d for c, d in zip(centre, direction)]
    view.CameraViewUp = [0.0, 0.0, 1.0]
    view.ResetCamera(False)
    pv.GetActiveCamera().Dolly(1.4)  # the bounding sphere leaves wide margins


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="load a run folder into ParaView, coloured by speed")
    parser.add_argument("run_dir", nargs="?", default=os.environ.get("SPH_RUN_DIR", "runs/sphere_on_terrain"),
                        help="the run folder (default: $SPH_RUN_DIR, else runs/sphere_on_terrain)")
    parser.add_argument("--time", type=float, default=None, help="simulated time to show, in s")
    parser.add_argument("--screenshot", type=Path, default=None, help="save a PNG and exit")
    parser.add_argument("--size", type=int, nargs=2, default=(1200, 800), metavar=("W", "H"))
    args = parser.parse_args(argv)

    _, view = load(Path(args.run_dir).resolve())
    view.ViewSize = list(args.size)  # text and colour bar are laid out for this size
    scene = pv.GetAnimationScene()
    if args.time is not None:
        scene.AnimationTime = args.time
    else:
        scene.GoToLast()
    pv.Render(view)
    if args.screenshot is not None:
        pv.SaveScreenshot(str(args.screenshot), view, ImageResolution=list(args.size))
        print(f"wrote {args.screenshot}")
    elif _from_a_terminal():
        pv.Interact(view)  # pvpython: a window to look around in, until it is closed
    return 0


def _from_a_terminal() -> bool:
    """True under pvpython in a terminal; False in the ParaView application's Python shell."""
    isatty = getattr(sys.stdin, "isatty", None)
    try:
        return bool(isatty and isatty())
    except (ValueError, OSError):
        return False


if __name__ == "__main__":
    code = main([a for a in sys.argv[1:] if a])
    if _from_a_terminal():
        sys.exit(code)
