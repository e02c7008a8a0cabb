"""Case files: a TOML document loaded into a typed, immutable :class:`Case`.

The schema is the set of frozen dataclasses below. Each field carries its unit, its allowed range and a
one-line description in ``metadata``; the loader walks the dataclasses, so an unknown key, a wrong type or an
out-of-range value is reported with its dotted key path (``fluid.viscosity``) and what was expected, and
``docs/case-format.md`` documents the same fields. Nothing in a case file is executed: it is parsed by
:mod:`tomllib` and checked field by field.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from .errors import CaseError

Vector3 = tuple[float, float, float]
Vector2 = tuple[float, float]

KERNELS = ("cubic_spline", "gaussian", "muller", "wendland")
PRESSURE_FORCES = ("monaghan", "muller")
VISCOSITY_MODELS = ("laminar", "artificial")
ARTIFICIAL_VISCOSITY_ALPHA = 0.01   # fluid.alpha when absent
NEGATIVE_PRESSURE = ("clamp", "keep")
EQUATIONS_OF_STATE = ("linear", "tait")
BOUNDARIES = ("particles", "dynamic", "reflect")
INTEGRATORS = ("euler", "verlet")
DEFAULT_CFL = 0.2           # time.cfl when absent (the SPHERIC 2 runs' value)
DEFAULT_VERLET_EVERY = 40   # time.verlet_every when absent
OUTPUT_FIELDS = ("velocity", "density", "pressure", "id", "acceleration", "speed")


# --------------------------------------------------------------------------------------------------------
# Range checks: each returns None when the value is fine, else the text of what was expected.


def positive(value: float) -> str | None:
    return None if value > 0 and math.isfinite(value) else "a finite number > 0"


def non_negative(value: float) -> str | None:
    return None if value >= 0 and math.isfinite(value) else "a finite number >= 0"


def unit_interval(value: float) -> str | None:
    return None if 0.0 <= value <= 1.0 else "a number in [0, 1]"


def finite_vector(value: tuple) -> str | None:
    return None if all(math.isfinite(v) for v in value) else "finite numbers"


def positive_int(value: int) -> str | None:
    return None if value > 0 else "an integer > 0"


def one_of(*choices: str) -> Callable[[str], str | None]:
    def check(value: str) -> str | None:
        return None if value in choices else "one of " + ", ".join(repr(c) for c in choices)

    check.choices = choices  # type: ignore[attr-defined]
    return check


def spec(default: Any = dataclasses.MISSING, *, unit: str = "", doc: str = "", check=None):
    """A schema field: its default (none means required), SI unit, description and range check."""
    meta = {"unit": unit, "doc": doc, "check": check}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------------------------
# The schema.


@dataclass(frozen=True, kw_only=True)
class FluidConfig:
    """Material and discretisation of the fluid (one fluid, equal particle masses)."""

    rest_density: float = spec(1000.0, unit="kg/m^3", doc="rest density rho0 of the EOS (5)", check=positive)
    particle_mass: float | None = spec(
        None, unit="kg", doc="mass m of every particle; give this or `spacing`", check=positive
    )
    spacing: float | None = spec(
        None, unit="m", doc="lattice spacing of the initial bodies; m = rho0 * spacing^3 if mass is not given",
        check=positive,
    )
    stiffness: float | None = spec(
        None, unit="m^2/s^2", check=positive,
        doc="k in P = k (rho - rho0); speed of sound c = sqrt(k). Required by eos = 'linear', refused by 'tait'",
    )
    eos: str = spec(
        "linear", check=one_of(*EQUATIONS_OF_STATE),
        doc="'linear': the paper's P = k (rho - rho0) (5); 'tait': P = B ((rho/rho0)^gamma - 1), "
            "B = c0^2 rho0 / gamma (Monaghan 1994), with c0 from `sound_speed` or `sound_speed_coefficient`",
    )
    gamma: float = spec(7.0, doc="exponent gamma of the Tait EOS", check=positive)
    sound_speed: float | None = spec(None, unit="m/s", doc="c0 of the Tait EOS", check=positive)
    sound_speed_coefficient: float | None = spec(
        None, check=positive,
        doc="c0 of the Tait EOS as this times sqrt(|g| H), H the height of the highest water above the "
            "domain's floor (docs/method.md)",
    )
    viscosity: float | None = spec(
        None, unit="Pa s", check=non_negative,
        doc="dynamic viscosity mu of the laminar viscosity force (6). Required by viscosity_model = 'laminar'; "
            "with 'artificial' 0 or absent (then 0)",
    )
    viscosity_model: str = spec(
        "laminar", check=one_of(*VISCOSITY_MODELS),
        doc="'laminar': the paper's mu m/(rho_i rho_j) L(r) (v_j - v_i) (6); 'artificial': Monaghan's (1992) "
            "-m Pi_ij grad W, Pi_ij = -alpha c0 mu_ij / rho_bar_ij on approaching pairs (docs/method.md)",
    )
    alpha: float | None = spec(
        None, check=non_negative,
        doc="alpha of the artificial viscosity, 0.01 if absent; a key of viscosity_model = 'artificial' only "
            "(SPHERIC 2 is run with 0.02)",
    )
    kernel: str = spec("cubic_spline", doc="smoothing kernel", check=one_of(*KERNELS))
    support_radius: float | None = spec(
        None, unit="m", check=positive,
        doc="radius R beyond which the kernel is zero; also the neighbour-grid cell size. Give this, "
            "`smoothing_length` or `smoothing_ratio`; after loading it holds R in every case",
    )
    smoothing_length: float | None = spec(
        None, unit="m", check=positive,
        doc="smoothing length h; R = 2 h for 'cubic_spline', 'wendland' and 'muller', 3 h for 'gaussian'",
    )
    smoothing_ratio: float | None = spec(
        None, check=positive, doc="smoothing length as a multiple of the particle spacing, h / dp (h = 2 dp: 2.0)",
    )
    gravity: Vector3 = spec((0.0, 0.0, -9.81), unit="m/s^2", doc="body acceleration", check=finite_vector)
    pressure_force: str = spec(
        "monaghan", check=one_of(*PRESSURE_FORCES),
        doc="'monaghan': -m (P_i/rho_i^2 + P_j/rho_j^2) grad W, the full pressure gradient; 'muller': "
            "-m (P_i + P_j)/(2 rho_i rho_j) grad W, the paper's reading, half the gradient (docs/method.md)",
    )
    negative_pressure: str = spec(
        "clamp", check=one_of(*NEGATIVE_PRESSURE),
        doc="'clamp': P = max(0, k (rho - rho0)); 'keep': the paper's EOS (5), whose tension at free "
            "surfaces and walls can tear the fluid apart (docs/validation.md)",
    )
    density: str = spec(
        "summation", check=one_of("summation", "continuity"),
        doc="'summation': rho_i = m sum_j W_ij (2) every step; 'continuity': rho_i evolved by d rho_i/dt = "
            "sum_j m v_ij . grad W_ij with the density diffusion of `delta` (Molteni and Colagrossi 2009; "
            "docs/method.md), starting from rho0",
    )
    delta: float | None = spec(
        None, check=non_negative,
        doc="delta of the density diffusion term, 0.1 if absent (0: none); a key of density = 'continuity' only",
    )
    diffusion: str | None = spec(
        None, check=one_of("fourtakas", "molteni"),
        doc="the density diffusion's form, 'fourtakas' if absent: Molteni and Colagrossi's (2009) term less its "
            "hydrostatic part (Fourtakas et al. 2019), which keeps a resting column's density gradient; "
            "'molteni': their term as it is (docs/method.md); a key of density = 'continuity' only",
    )

    SUPPORT_KEYS = ("support_radius", "smoothing_length", "smoothing_ratio")

    def __post_init__(self):
        """Resolve the kernel's reach: with `smoothing_length` or `smoothing_ratio` given, `support_radius`
        becomes R = support_ratio h (sph.kernels.Kernel.support_ratio) and the smoothing key is cleared, so a
        loaded FluidConfig carries R alone (the case text keeps what was written)."""
        from .kernels import get_kernel

        self._check_equation_of_state()
        self._check_viscosity()
        self._check_density()
        given = [key for key in self.SUPPORT_KEYS if getattr(self, key) is not None]
        if len(given) != 1:
            keys = ", ".join(f"'fluid.{key}'" for key in self.SUPPORT_KEYS)
            found = " (the case gives " + " and ".join(f"'fluid.{key}'" for key in given) + ")" if given else ""
            raise CaseError(f"give exactly one of {keys}: the kernel's support radius R (m), the smoothing "
                            f"length h (m) or h / dp{found}")
        if self.support_radius is not None:
            return
        if self.smoothing_ratio is not None:
            if (self.particle_mass is None) == (self.spacing is None):
                raise CaseError("give exactly one of 'fluid.particle_mass' and 'fluid.spacing'")
            spacing = (self.spacing if self.spacing is not None
                       else (self.particle_mass / self.rest_density) ** (1.0 / 3.0))
            h = self.smoothing_ratio * spacing
        else:
            h = self.smoothing_length
        object.__setattr__(self, "support_radius", get_kernel(self.kernel).support_ratio * h)
        object.__setattr__(self, "smoothing_length", None)
        object.__setattr__(self, "smoothing_ratio", None)

    def _check_density(self) -> None:
        """'continuity' takes delta (0.1 if absent) and the diffusion's form ('fourtakas' if absent); 'summation'
        has no diffusion term, so both are refused."""
        if self.density == "summation":
            for key in ("delta", "diffusion"):
                if getattr(self, key) is not None:
                    raise CaseError(f"'fluid.{key}' is a key of the continuity density: set fluid.density = "
                                    "'continuity', or remove it")
            return
        if self.delta is None:
            object.__setattr__(self, "delta", 0.1)  # Molteni and Colagrossi's (and DualSPHysics's) value
        if self.diffusion is None:
            object.__setattr__(self, "diffusion", "fourtakas")

    def _check_viscosity(self) -> None:
        """'laminar' needs mu; 'artificial' replaces it, so mu is 0 or absent (then 0) and alpha is its
        strength. A loaded FluidConfig carries mu as a number in either case."""
        if self.viscosity_model == "laminar":
            if self.viscosity is None:
                raise CaseError("missing key 'fluid.viscosity': dynamic viscosity mu [Pa s] of the laminar "
                                "viscosity force (6) (or set fluid.viscosity_model = 'artificial' with fluid.alpha)")
            if self.alpha is not None:
                raise CaseError("'fluid.alpha' is a key of the artificial viscosity: set fluid.viscosity_model = "
                                "'artificial' (and drop 'fluid.viscosity'), or remove it")
            return
        if self.viscosity:
            raise CaseError(f"'fluid.viscosity' = {self.viscosity} is the laminar viscosity's mu; the artificial "
                            "viscosity (fluid.viscosity_model = 'artificial') takes 'fluid.alpha' instead: remove "
                            "'fluid.viscosity' or set it to 0")
        object.__setattr__(self, "viscosity", 0.0)
        if self.alpha is None:
            object.__setattr__(self, "alpha", ARTIFICIAL_VISCOSITY_ALPHA)

    def _check_equation_of_state(self) -> None:
        """The keys each EOS takes: 'linear' k alone; 'tait' exactly one of c0 and its coefficient, no k."""
        speeds = [key for key in ("sound_speed", "sound_speed_coefficient") if getattr(self, key) is not None]
        if self.eos == "linear":
            if self.stiffness is None:
                raise CaseError("missing key 'fluid.stiffness': k in P = k (rho - rho0) [m^2/s^2], needed by "
                                "the linear EOS (or set fluid.eos = 'tait' with fluid.sound_speed)")
            if speeds:
                raise CaseError(f"'fluid.{speeds[0]}' is a key of the Tait EOS: set fluid.eos = 'tait' (and drop "
                                "'fluid.stiffness'), or remove it")
            return
        if self.stiffness is not None:
            raise CaseError("'fluid.stiffness' is a key of the linear EOS; the Tait EOS (fluid.eos = 'tait') "
                            "takes 'fluid.sound_speed' or 'fluid.sound_speed_coefficient' instead")
        if len(speeds) != 1:
            raise CaseError("the Tait EOS needs exactly one of 'fluid.sound_speed' (c0, m/s) and "
                            "'fluid.sound_speed_coefficient' (c0 / sqrt(g H))"
                            + (", the case gives both" if speeds else ""))


@dataclass(frozen=True, kw_only=True)
class SphereBody:
    """A ball of fluid: lattice points within `radius` of `center`."""

    shape: str = spec(doc="'sphere'", check=one_of("sphere"))
    center: Vector3 = spec(unit="m", doc="centre of the sphere", check=finite_vector)
    radius: float = spec(unit="m", doc="radius of the sphere", check=positive)
    velocity: Vector3 = spec((0.0, 0.0, 0.0), unit="m/s", doc="initial velocity", check=finite_vector)


@dataclass(frozen=True, kw_only=True)
class BoxBody:
    """An axis-aligned block of fluid filled with a lattice from `min` to `max`."""

    shape: str = spec(doc="'box'", check=one_of("box"))
    min: Vector3 = spec(unit="m", doc="lower corner", check=finite_vector)
    max: Vector3 = spec(unit="m", doc="upper corner", check=finite_vector)
    velocity: Vector3 = spec((0.0, 0.0, 0.0), unit="m/s", doc="initial velocity", check=finite_vector)


BODY_SHAPES: dict[str, type] = {"sphere": SphereBody, "box": BoxBody}


@dataclass(frozen=True, kw_only=True)
class DomainConfig:
    """The box that holds the simulation; its walls clamp particles and reflect their normal velocity, and
    may be lined with boundary particles (``boundary``)."""

    min: Vector3 = spec(unit="m", doc="lower corner of the domain box", check=finite_vector)
    max: Vector3 = spec(unit="m", doc="upper corner of the domain box", check=finite_vector)
    restitution: float = spec(
        0.3, doc="fraction of the normal velocity kept (reversed) on hitting a wall", check=unit_interval
    )
    boundary: str = spec(
        "reflect", check=one_of(*BOUNDARIES),
        doc="'particles': fixed boundary particles (Akinci et al. 2012) outside the six walls and under the "
            "terrain complete the density and push the fluid off the walls (sph/boundary.py); 'dynamic': the "
            "same fixed particles as dynamic boundaries (Crespo et al. 2007, DBC): each has the fluid's mass, a "
            "density evolved by the continuity equation (kept >= rho0) and the EOS's pressure, and meets the "
            "fluid as a fluid neighbour does (needs fluid.density = 'continuity'); 'reflect': the walls only "
            "clamp and reflect. The clamp/reflect and the terrain collision run in every mode",
    )
    layers: int | None = spec(
        None, check=positive_int,
        doc="layers of boundary particles behind the walls and under the terrain (boundary = 'particles' or "
            "'dynamic'); default ceil(R / spacing), enough to fill a wall particle's whole support",
    )
    boundary_diffusion: bool = spec(
        False,
        doc="boundary = 'dynamic' and fluid.delta > 0 only: the density diffusion of fluid.delta also relaxes "
            "each boundary particle's density towards its fluid neighbours', less the hydrostatic difference between them "
            "(docs/method.md), so that a wall does not keep the density an impact gave it; false: rho_b follows "
            "the continuity equation alone (Crespo et al. 2007, as DualSPHysics runs DBC)",
    )


@dataclass(frozen=True, kw_only=True)
class TimeConfig:
    """Time stepping: semi-implicit Euler (7)-(8) or Verlet, with a fixed step or one chosen every step."""

    dt: float | str = spec(
        unit="s", check=lambda v: None if v == "auto" else positive(v) if not isinstance(v, str) else
        "a finite number > 0 or \"auto\"",
        doc="time step, or 'auto': chosen every step on the device from the CFL, force and viscous conditions "
            "(Monaghan and Kos 1999; docs/method.md), landing exactly on every frame's time",
    )
    end: float = spec(unit="s", doc="simulated time at which the run ends", check=positive)
    integrator: str = spec(
        "euler", check=one_of(*INTEGRATORS),
        doc="'euler': the paper's semi-implicit Euler, v += dt a, x += dt v (7)-(8); 'verlet': Verlet's "
            "v^(n+1) = v^(n-1) + 2 dt a^n, x^(n+1) = x^n + dt v^n + dt^2 a^n / 2 (rho likewise), with an Euler "
            "step every `verlet_every` steps to bind the two interleaved solutions (docs/method.md)",
    )
    verlet_every: int | None = spec(
        None, check=positive_int,
        doc="integrator = 'verlet': one step in this many is an Euler step (the first too); 40 if absent",
    )
    cfl: float | None = spec(
        None, check=positive, doc="dt = 'auto': the Courant number C of dt = C min(dt_f, dt_cv); 0.2 if absent",
    )
    dt_min: float | None = spec(
        None, unit="s", check=positive,
        doc="dt = 'auto': the run stops with a diagnosis when the chosen step falls below this; default 1/100 "
            "of the step at rest (C h / c0)",
    )
    ignore_stability_limits: bool = spec(
        False, doc="run even when a fixed dt exceeds the Courant, viscous or body-force limit"
    )

    @property
    def adaptive(self) -> bool:
        """True for ``dt = "auto"``."""
        return self.dt == "auto"

    def __post_init__(self):
        """Each key belongs to one choice: cfl and dt_min to dt = 'auto', verlet_every to the Verlet
        integrator; a key of the other choice is refused, an absent one takes its default."""
        if self.adaptive:
            if self.cfl is None:
                object.__setattr__(self, "cfl", DEFAULT_CFL)
        else:
            for key in ("cfl", "dt_min"):
                if getattr(self, key) is not None:
                    raise CaseError(f"'time.{key}' is a key of the adaptive step: set time.dt = \"auto\", or "
                                    "remove it")
        if self.integrator == "verlet":
            if self.verlet_every is None:
                object.__setattr__(self, "verlet_every", DEFAULT_VERLET_EVERY)
        elif self.verlet_every is not None:
            raise CaseError("'time.verlet_every' is a key of the Verlet integrator: set time.integrator = "
                            "\"verlet\", or remove it")


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    """What is written, and how often."""

    interval: float = spec(unit="s", doc="simulated time between output frames", check=positive)
    fields: tuple[str, ...] = spec(
        ("velocity", "density", "pressure", "id"), doc="point data written into each frame",
        check=lambda v: None if set(v) <= set(OUTPUT_FIELDS) else "a subset of " + ", ".join(OUTPUT_FIELDS),
    )
    checkpoint_every: int = spec(
        10, doc="write a checkpoint every this many output frames (and always at the end)", check=positive_int
    )


@dataclass(frozen=True, kw_only=True)
class TerrainConfig:
    """A landscape from a height map (and optionally a normal map) that particles collide with."""

    height_map: Path = spec(doc="16- or 8-bit grayscale PNG, or .npy of heights (rows along the second axis)")
    normal_map: Path | None = spec(None, doc="RGB PNG of normals; derived from the height map when absent")
    origin: Vector2 = spec((0.0, 0.0), unit="m", doc="world position of the map's first pixel centre",
                           check=finite_vector)
    extent: Vector2 = spec(unit="m", doc="horizontal size covered by the map (first to last pixel centre)",
                           check=lambda v: None if all(x > 0 and math.isfinite(x) for x in v) else "two numbers > 0")
    height_range: Vector2 = spec(unit="m", doc="heights that the lowest and highest pixel values map to",
                                 check=finite_vector)
    up: str = spec("z", doc="the world axis along which heights are measured", check=one_of("x", "y", "z"))
    normal_convention: str = spec("opengl", doc="green channel of the normal map: +y (opengl) or -y (directx)",
                                  check=one_of("opengl", "directx"))
    normal_tolerance_deg: float = spec(
        10.0, unit="deg", doc="mean angle between normal map and height-map gradients beyond which loading fails",
        check=positive,
    )
    restitution: float = spec(0.2, doc="fraction of the normal velocity kept (reversed) on impact",
                              check=unit_interval)
    friction: float = spec(0.1, doc="fraction of the tangential velocity removed on impact", check=unit_interval)


@dataclass(frozen=True, kw_only=True)
class PressureProbe:
    """A pressure probe: the Shepard-normalised kernel interpolation of the fluid's pressure at a fixed point
    (sph/probes.py, docs/probes.md), one column of the run folder's probes.csv."""

    name: str = spec(doc="column name in probes.csv (unique among probes and gauges)")
    position: Vector3 = spec(unit="m", doc="the point where the pressure is interpolated", check=finite_vector)


@dataclass(frozen=True, kw_only=True)
class HeightGauge:
    """A water-height gauge: the free surface along a vertical line, the highest point where the fluid's
    kernel-sum volume fraction is at least 1/2 (sph/probes.py, docs/probes.md). Vertical is the axis that
    gravity points along; the gauge reads the surface's coordinate on that axis."""

    name: str = spec(doc="column name in probes.csv (unique among probes and gauges)")
    position: Vector2 = spec(
        unit="m", check=finite_vector,
        doc="where the vertical line stands: its coordinates on the two horizontal axes, in axis order "
            "(x, y when gravity is along z)",
    )
    range: Vector2 | None = spec(
        None, unit="m", check=finite_vector,
        doc="lowest and highest coordinate searched on the vertical axis; none: the domain box's extent",
    )


@dataclass(frozen=True, kw_only=True)
class ProbesConfig:
    """When the probes and gauges are read."""

    every: int | None = spec(
        None, doc="read them every this many steps; none: at every output frame", check=positive_int
    )


@dataclass(frozen=True, kw_only=True)
class Obstacle:
    """A fixed solid in the domain, sampled into boundary particles at the case's spacing (sph/obstacles.py,
    docs/obstacles.md): an axis-aligned box (`min`, `max`) or a closed triangle mesh (`file`, `scale`,
    `translate`). Needs ``domain.boundary = "particles"``."""

    name: str = spec("", doc="label used in messages (optional)")
    shape: str = spec(doc="'box' or 'mesh'", check=one_of("box", "mesh"))
    min: Vector3 | None = spec(None, unit="m", doc="box: lower corner", check=finite_vector)
    max: Vector3 | None = spec(None, unit="m", doc="box: upper corner", check=finite_vector)
    file: Path | None = spec(
        None, doc="mesh: a closed triangle mesh, STL, OBJ or PLY (read with meshio), relative to the case file")
    scale: float = spec(1.0, doc="mesh: factor applied to the file's coordinates (before `translate`)",
                        check=positive)
    translate: Vector3 = spec((0.0, 0.0, 0.0), unit="m", doc="mesh: offset added after scaling",
                              check=finite_vector)
    layers: int = spec(3, doc="layers of boundary particles inside the solid, below its surface",
                       check=positive_int)


@dataclass(frozen=True, kw_only=True)
class CaseInfo:
    name: str = spec("case", doc="short name used in outputs")
    description: str = spec("", doc="what the case models")


@dataclass(frozen=True, kw_only=True)
class Case:
    """A whole case file, validated. ``source`` is the file it was read from (None if built in code);
    ``text`` the TOML text of the case as it is run (the file's text, or with overrides or built in code the
    document written out), which a run folder keeps as its case copy."""

    fluid: FluidConfig
    bodies: tuple[SphereBody | BoxBody, ...]
    domain: DomainConfig
    time: TimeConfig
    output: OutputConfig
    case: CaseInfo = CaseInfo()
    terrain: TerrainConfig | None = None
    pressure_probes: tuple[PressureProbe, ...] = ()  # the [[probe]] tables
    height_gauges: tuple[HeightGauge, ...] = ()      # the [[gauge]] tables
    probes: ProbesConfig = ProbesConfig()
    obstacles: tuple[Obstacle, ...] = ()            # the [[obstacle]] tables
    source: Path | None = None
    text: str | None = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def particle_mass(self) -> float:
        """m in kg, from the mass or the spacing given in the case."""
        f = self.fluid
        return f.particle_mass if f.particle_mass is not None else f.rest_density * f.spacing**3

    @property
    def spacing(self) -> float:
        """Initial lattice spacing in m: given, or (m / rho0)^(1/3)."""
        f = self.fluid
        return f.spacing if f.spacing is not None else (f.particle_mass / f.rest_density) ** (1.0 / 3.0)


SECTIONS = {  # top-level table name -> (Case attribute, schema)
    "case": ("case", CaseInfo),
    "fluid": ("fluid", FluidConfig),
    "domain": ("domain", DomainConfig),
    "time": ("time", TimeConfig),
    "output": ("output", OutputConfig),
    "terrain": ("terrain", TerrainConfig),
    "probes": ("probes", ProbesConfig),
}
LISTS = {  # top-level array of tables -> (Case attribute, schema)
    "probe": ("pressure_probes", PressureProbe),
    "gauge": ("height_gauges", HeightGauge),
    "obstacle": ("obstacles", Obstacle),
}
REQUIRED_SECTIONS = ("fluid", "body", "domain", "time", "output")
MAX_PARTICLES = 2**31 - 1  # particle ids are int32


# --------------------------------------------------------------------------------------------------------
# Loading.


def _suggest(name: str, known: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _unknown_keys(table: dict, known: typing.Iterable[str], where: str) -> None:
    known = list(known)
    for key in table:
        if key not in known:
            path = f"{where}.{key}" if where else key
            raise CaseError(
                f"unknown key '{path}'{_suggest(key, known)}; expected one of: " + ", ".join(known)
            )


def _type_name(annotation) -> str:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(options) > 1:
            return " or ".join(_type_name(option) for option in options)
        return _type_name(options[0])
    return {
        float: "a number", int: "an integer", bool: "true or false", str: "a string", Path: "a file path (string)",
        Vector3: "an array of 3 numbers", Vector2: "an array of 2 numbers", tuple[str, ...]: "an array of strings",
    }.get(annotation, str(annotation))


def _coerce(value: Any, annotation, path: str, base: Path):
    """Check ``value`` against ``annotation``; return it converted (int -> float, list -> tuple, str -> Path)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        if str in options and isinstance(value, str):  # a number or a word ('time.dt': 0.001 or "auto")
            return value
        return _coerce(value, options[0], path, base)

    def fail():
        raise CaseError(f"'{path}' must be {_type_name(annotation)}, got {value!r}")

    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if annotation is str:
        if not isinstance(value, str):
            fail()
        return value
    if annotation is Path:
        if not isinstance(value, str) or not value:
            fail()
        resolved = (base / value).resolve()
        if not resolved.is_file():
            raise CaseError(f"'{path}': file not found: {resolved}")
        return resolved
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, list):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{path}[{i}]", base) for i, v in enumerate(value))
        if len(value) != len(args):
            fail()
        try:
            return tuple(_coerce(v, a, f"{path}[{i}]", base) for i, (v, a) in enumerate(zip(value, args)))
        except CaseError:
            fail()
    raise TypeError(f"unsupported annotation {annotation!r}")  # a schema bug, not a user error


def _build(schema: type, table: Any, where: str, base: Path):
    """Make a ``schema`` dataclass from a TOML table, checking keys, types and ranges."""
    if not isinstance(table, dict):
        raise CaseError(f"'{where}' must be a table (section), got {table!r}")
    hints = typing.get_type_hints(schema)
    fields = [f for f in dataclasses.fields(schema)]
    _unknown_keys(table, [f.name for f in fields], where)
    values = {}
    for f in fields:
        path = f"{where}.{f.name}"
        if f.name not in table:
            if f.default is dataclasses.MISSING:
                raise CaseError(f"missing key '{path}': {f.metadata['doc']}"
                                + (f" [{f.metadata['unit']}]" if f.metadata["unit"] else ""))
            values[f.name] = f.default
            continue
        value = _coerce(table[f.name], hints[f.name], path, base)
        check = f.metadata.get("check")
        if check is not None:
            problem = check(value)
            if problem:
                raise CaseError(f"'{path}' must be {problem}, got {table[f.name]!r}")
        values[f.name] = value
    return schema(**values)


def _build_body(table: Any, where: str, base: Path):
    if not isinstance(table, dict):
        raise CaseError(f"'{where}' must be a table with a 'shape' key")
    shape = table.get("shape")
    if shape not in BODY_SHAPES:
        raise CaseError(f"'{where}.shape' must be one of " + ", ".join(repr(s) for s in BODY_SHAPES)
                        + f", got {shape!r}")
    return _build(BODY_SHAPES[shape], table, where, base)


def case_from_dict(document: dict, base: Path = Path("."), source: Path | None = None,
                   text: str | None = None) -> Case:
    """Validate a parsed TOML document into a :class:`Case`; paths resolve relative to ``base``. ``text`` is the
    document's TOML text (default: the document written out with tomli_w)."""
    _unknown_keys(document, list(SECTIONS) + ["body"] + list(LISTS), "")
    for name in REQUIRED_SECTIONS:
        if name not in document:
            raise CaseError(f"missing section '[{name}]'" if name != "body"
                            else "missing fluid bodies: add at least one '[[body]]' table (shape = 'sphere' or 'box')")
    values: dict[str, Any] = {"source": source}
    for name, (attribute, schema) in SECTIONS.items():
        if name in document:
            values[attribute] = _build(schema, document[name], name, base)
    bodies = document["body"]
    if not isinstance(bodies, list) or not bodies:
        raise CaseError("'body' must be an array of tables: write each fluid body as '[[body]]'")
    values["bodies"] = tuple(_build_body(b, f"body[{i}]", base) for i, b in enumerate(bodies))
    for name, (attribute, schema) in LISTS.items():
        if name in document:
            values[attribute] = _build_list(schema, document[name], name, base)
    values["text"] = text if text is not None else _toml_text(document)
    case = Case(**values)
    _check_consistency(case)
    from .probes import check_probes

    check_probes(case)
    from .obstacles import check_obstacles

    check_obstacles(case)
    return case


def _build_list(schema: type, tables: Any, name: str, base: Path) -> tuple:
    """The entries of an array of tables ('[[probe]]'); an error in one names it by its 'name' key."""
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise CaseError(f"'{name}' must be an array of tables: write each one as '[[{name}]]'")
    entries = []
    for i, table in enumerate(tables):
        try:
            entries.append(_build(schema, table, f"{name}[{i}]", base))
        except CaseError as error:
            label = table.get("name")
            raise CaseError(f"{name} {label!r}: {error}" if isinstance(label, str) else str(error)) from None
    return tuple(entries)


def _toml_text(document: dict) -> str:
    import tomli_w

    try:
        return tomli_w.dumps(document)
    except (TypeError, ValueError) as error:
        raise CaseError(f"the case cannot be written as TOML: {error}") from None


_KEY_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


def apply_overrides(document: dict, overrides: Mapping[str, Any]) -> dict:
    """A copy of a parsed case document with ``overrides`` set: dotted key paths as docs/case-format.md
    names them (``"time.dt"``, ``"fluid.viscosity"``, ``"body[0].radius"``) to values as TOML would give them
    (numbers, text, booleans, lists). A section or body that the document lacks is created; whether the key
    exists and the value fits is checked afterwards, with the rest of the case."""
    document = copy.deepcopy(document)
    for path, value in overrides.items():
        parts = str(path).split(".")
        table = document
        for depth, part in enumerate(parts):
            match = _KEY_PART.match(part)
            if match is None:
                raise CaseError(f"override '{path}': '{part}' is not a key (expected names like "
                                "'time.dt' or 'body[0].radius')")
            name, index = match.group(1), match.group(2)
            last = depth == len(parts) - 1
            if index is not None:
                items = table.get(name)
                if not isinstance(items, list) or not int(index) < len(items):
                    count = len(items) if isinstance(items, list) else 0
                    raise CaseError(f"override '{path}': the case has {count} '{name}' entries, so no "
                                    f"'{name}[{index}]'")
                if last:
                    items[int(index)] = value
                else:
                    table = items[int(index)]
            elif last:
                table[name] = value
            else:
                table = table.setdefault(name, {})
            if not last and not isinstance(table, dict):
                raise CaseError(f"override '{path}': '{'.'.join(parts[:depth + 1])}' is a value, not a table")
    return document


def load_case(path: str | Path, base: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Case:
    """Read and validate a case file. Raises :class:`CaseError` with the key path on any problem.

    Relative paths in it resolve against ``base``, by default the case file's folder (a resumed run reads
    the copy in its run folder against the folder of the original). ``overrides`` sets keys of the file
    (:func:`apply_overrides`) before it is checked.
    """
    path = Path(path)
    if not path.is_file():
        raise CaseError(f"case file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
        document = tomllib.loads(text)
    except UnicodeDecodeError as error:
        raise CaseError(f"{path}: not a text file ({error.reason})") from None
    except tomllib.TOMLDecodeError as error:
        raise CaseError(f"{path}: malformed TOML: {error}") from None
    try:
        if overrides:
            document = apply_overrides(document, overrides)
            text = _toml_text(document)
        return case_from_dict(document, base=Path(base).resolve() if base is not None else path.parent.resolve(),
                              source=path.resolve(), text=text)
    except CaseError as error:
        raise CaseError(f"{path}: {error}") from None


# --------------------------------------------------------------------------------------------------------
# Checks across fields.


def _check_consistency(case: Case) -> None:
    from .kernels import get_kernel
    from .seeding import body_particle_count

    f = case.fluid
    if (f.particle_mass is None) == (f.spacing is None):
        raise CaseError("give exactly one of 'fluid.particle_mass' and 'fluid.spacing'")
    lo, hi = case.domain.min, case.domain.max
    for axis in range(3):
        if not hi[axis] > lo[axis]:
            raise CaseError(f"'domain.max[{axis}]' must be greater than 'domain.min[{axis}]'")
    if any((hi[a] - lo[a]) < f.support_radius for a in range(3)):
        raise CaseError("'domain' must be at least one support radius wide along every axis")
    cells = math.prod(math.ceil((hi[a] - lo[a]) / f.support_radius) for a in range(3))
    if cells > 2**31 - 2:
        raise CaseError(f"'domain' holds {cells:.3g} neighbour cells of size fluid.support_radius; "
                        "at most 2^31 are supported: shrink the domain")
    if not case.time.adaptive and case.output.interval < case.time.dt:
        raise CaseError(f"'output.interval' ({case.output.interval} s) must be at least 'time.dt' ({case.time.dt} s)")
    if case.domain.boundary == "dynamic" and f.density != "continuity":
        raise CaseError("'domain.boundary' = 'dynamic' evolves the boundary particles' density by the continuity "
                        "equation, as the fluid's: set fluid.density = 'continuity'")
    if case.domain.boundary_diffusion and (case.domain.boundary != "dynamic" or not f.delta):
        found = (f"domain.boundary is '{case.domain.boundary}'" if case.domain.boundary != "dynamic"
                 else f"fluid.delta is {f.delta}")
        raise CaseError("'domain.boundary_diffusion' = true relaxes the dynamic boundary's density by the fluid's "
                        f"density diffusion: it needs domain.boundary = 'dynamic' and fluid.delta > 0 ({found})")
    if case.domain.layers is not None and case.domain.boundary == "reflect":
        raise CaseError("'domain.layers' counts boundary particle layers: set domain.boundary = 'particles' or "
                        "'dynamic', or remove it")
    total = 0.0
    for i, body in enumerate(case.bodies):
        where = f"body[{i}]"
        if isinstance(body, BoxBody):
            if any(not body.max[a] > body.min[a] for a in range(3)):
                raise CaseError(f"'{where}.max' must be greater than '{where}.min' on every axis")
            points = (body.min, body.max)
        else:
            points = (tuple(c - body.radius for c in body.center), tuple(c + body.radius for c in body.center))
        if any(points[0][a] < lo[a] or points[1][a] > hi[a] for a in range(3)):
            raise CaseError(f"'{where}' is not inside the domain box {lo} .. {hi}")
        # Bound the count before the lattice is built: particle ids are int32, and a body too fine to seed
        # would otherwise end in an out-of-memory error (or the OOM killer) instead of this message.
        volume = (math.prod(body.max[a] - body.min[a] for a in range(3)) if isinstance(body, BoxBody)
                  else 4.0 / 3.0 * math.pi * body.radius**3)
        total += volume / case.spacing**3
        if total > MAX_PARTICLES:
            raise CaseError(f"the bodies up to '{where}' hold about {total:.3g} particles at spacing "
                            f"{case.spacing:.4g} m; at most {MAX_PARTICLES:,} are supported (int32 ids): use a "
                            "larger fluid.spacing (or fluid.particle_mass) or smaller bodies")
        if body_particle_count(body, case.spacing) == 0:
            raise CaseError(f"'{where}' holds no particle at spacing {case.spacing:.4g} m: make it larger")

    if case.time.adaptive:
        return  # the step is chosen within the limits every step
    limits = stability_limits(case, get_kernel(f.kernel))
    worst = min(limits, key=limits.get)
    if case.time.dt > limits[worst] and not case.time.ignore_stability_limits:
        text = ", ".join(f"{name} {value:.3g} s" for name, value in limits.items())
        raise CaseError(
            f"'time.dt' = {case.time.dt} s exceeds the {worst} stability limit {limits[worst]:.3g} s "
            f"(limits: {text}); lower the time step, or set 'time.ignore_stability_limits = true' to run anyway"
        )


def stability_limits(case: Case, kernel) -> dict[str, float]:
    """Largest stable time steps in s, after Monaghan (1992) and Morris et al. (1997).

    With the smoothing length h_s = support_radius / kernel.support_ratio, sound speed c (:func:`sound_speed`)
    and kinematic viscosity nu = mu / rho0:
    Courant dt <= 0.25 h_s / c;  viscous dt <= 0.125 h_s^2 / nu;  body force dt <= 0.25 sqrt(h_s / |g|).
    """
    f = case.fluid
    h = f.support_radius / kernel.support_ratio
    limits = {"Courant": 0.25 * h / sound_speed(case)}
    nu = f.viscosity / f.rest_density
    if nu > 0:
        limits["viscous"] = 0.125 * h * h / nu
    g = math.sqrt(sum(c * c for c in f.gravity))
    if g > 0:
        limits["body-force"] = 0.25 * math.sqrt(h / g)
    return limits


def rest_time_step(case: Case) -> float:
    """dt in s: the fixed ``time.dt``, or for ``dt = "auto"`` the step the adaptive rule chooses for fluid at
    rest, C min(h / c0, sqrt(h / |g|)) (sph/physics.py time_step with no speed), the scale of the steps to come
    (the default floor ``dt_min`` is 1/100 of it)."""
    if not case.time.adaptive:
        return case.time.dt
    from .kernels import get_kernel

    f = case.fluid
    h = f.support_radius / get_kernel(f.kernel).support_ratio
    steps = [h / sound_speed(case)]
    g = math.sqrt(sum(c * c for c in f.gravity))
    if g > 0:
        steps.append(math.sqrt(h / g))
    return case.time.cfl * min(steps)


def water_column_height(case: Case) -> float:
    """H in m: how far the highest fluid body reaches above the domain's floor, along -g.

    With u = -g / |g| (up), the floor is the domain box's lowest corner along u and each body's top its highest
    point along u (a box's highest corner, a sphere's centre plus its radius); H = max top - floor. This is
    the fluid's largest potential drop, so sqrt(|g| H) bounds the speed it can reach by falling.
    """
    g = case.fluid.gravity
    norm = math.sqrt(sum(c * c for c in g))
    if norm == 0:
        raise CaseError("'fluid.sound_speed_coefficient' scales sqrt(g H), but the case has no gravity: give "
                        "'fluid.sound_speed' instead")
    up = tuple(-c / norm for c in g)

    def height(point):
        return sum(u * x for u, x in zip(up, point))

    lo, hi = case.domain.min, case.domain.max
    floor = sum(u * (lo[a] if u > 0 else hi[a]) for a, u in enumerate(up))
    tops = []
    for body in case.bodies:
        if isinstance(body, BoxBody):
            tops.append(sum(u * (body.max[a] if u > 0 else body.min[a]) for a, u in enumerate(up)))
        else:
            tops.append(height(body.center) + body.radius)
    return max(tops) - floor


def sound_speed(case: Case) -> float:
    """c in m/s, the speed of sound at rho0 (dP/drho = c^2 there): sqrt(k) for the linear EOS; c0 for the Tait
    EOS, given or as sound_speed_coefficient * sqrt(|g| H) (:func:`water_column_height`)."""
    f = case.fluid
    if f.eos == "linear":
        return math.sqrt(f.stiffness)
    if f.sound_speed is not None:
        return f.sound_speed
    g = math.sqrt(sum(c * c for c in f.gravity))
    return f.sound_speed_coefficient * math.sqrt(g * water_column_height(case))


def with_changes(case: Case, **sections) -> Case:
    """A copy of ``case`` with whole sections replaced, e.g. ``with_changes(case, time=TimeConfig(...))``."""
    return dataclasses.replace(case, text=None, **sections)


def schema_fields(schema: type):
    """(name, type text, default, unit, doc, allowed values) for each field of a schema, for the docs."""
    hints = typing.get_type_hints(schema)
    ranges = {positive: "> 0", non_negative: ">= 0", unit_interval: "0 to 1", positive_int: ">= 1"}
    for f in dataclasses.fields(schema):
        if f.default is dataclasses.MISSING:
            default = "required"
        elif f.default is None:
            default = "none"
        elif isinstance(f.default, tuple):
            default = "[" + ", ".join(repr(v).replace("'", '"') for v in f.default) + "]"
        elif isinstance(f.default, bool):
            default = str(f.default).lower()
        else:
            default = repr(f.default).replace("'", '"')
        check = f.metadata.get("check")
        allowed = ranges.get(check, "")
        if hasattr(check, "choices"):
            allowed = ", ".join(f'"{c}"' for c in check.choices)
        yield (f.name, _type_name(hints[f.name]), default, f.metadata.get("unit", ""), f.metadata.get("doc", ""),
               allowed)
