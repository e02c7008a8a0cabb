"""Write docs/case-format.md from the case schema in sph/config.py, so the two never disagree.

    python tools/case_docs.py            # rewrite docs/case-format.md
    python tools/case_docs.py --check    # exit 1 if it is out of date (the tests run this)
"""

from __future__ import annotations

import sys
from pathlib import Path

from sph import config

HEADER = """# Case file format

A case is a TOML file. Every key is listed below with its unit (SI throughout), default and allowed values;
a key without a default is required. Unknown keys, wrong types and out-of-range values are rejected with a
message naming the key (`fluid.viscosity`), and the nearest known key is suggested for a misspelling.
Relative paths (the terrain maps) resolve against the folder of the case file. Nothing in a case file is
executed.

This page is generated from `sph/config.py` by `python tools/case_docs.py`; a test fails when it is stale.

Across keys:
- exactly one of `fluid.particle_mass` and `fluid.spacing` is given; m = rho0 * spacing^3 links them;
- exactly one of `fluid.support_radius` (R), `fluid.smoothing_length` (h) and `fluid.smoothing_ratio` (h / dp)
  is given; R = 2 h for `wendland`, `cubic_spline` and `muller`, 3 h for `gaussian`;
- the linear EOS (`fluid.eos = "linear"`, the paper's) needs `fluid.stiffness`; the Tait EOS needs one of
  `fluid.sound_speed` and `fluid.sound_speed_coefficient` (c0 = coefficient x sqrt(|g| H), H the highest
  water above the domain floor) and takes no stiffness;
- every body lies inside the domain box and holds at least one particle at that spacing;
- a fixed `time.dt`: `output.interval` >= `time.dt`; the run writes a frame every round(interval / dt) steps
  and ends after round(end / dt) steps (or `--steps`), so an interval or end that is not a whole number of
  steps is rounded to the nearest one (the frame times in the `.pvd` are the exact step times);
- `time.dt = "auto"`: the step is chosen every step (docs/method.md) and shortened where needed so that the
  frames land on multiples of `output.interval` and the run on `time.end` exactly; `time.cfl` and
  `time.dt_min` belong to this mode only, `time.verlet_every` to `time.integrator = "verlet"` only;
- `domain.boundary = "dynamic"` needs `fluid.density = "continuity"`; `domain.layers` needs boundary particles;
  `domain.boundary_diffusion = true` needs `domain.boundary = "dynamic"` and `fluid.delta` > 0;
- with a terrain, no body may start under its surface;
- a fixed `time.dt` must not exceed the stability limits below unless `time.ignore_stability_limits = true`:
  with h_s = support_radius / r (r = 2 for `wendland`, `cubic_spline` and `muller`, 3 for `gaussian`),
  c = sqrt(stiffness) (the Tait EOS: c0), nu = viscosity / rest_density:
  Courant dt <= 0.25 h_s / c; viscous dt <= 0.125 h_s^2 / nu; body force dt <= 0.25 sqrt(h_s / |g|).
  The message names the limit that is exceeded and its value.

A minimal case (`cases/sphere_in_box.toml` is the same with comments):

```toml
[case]
name = "sphere_in_box"

[fluid]
particle_mass = 0.0008       # kg
stiffness = 16.0             # m^2/s^2
viscosity = 1.0              # Pa s
support_radius = 0.0161527   # m

[[body]]
shape = "sphere"
center = [0.15, 0.15, 0.14]
radius = 0.09

[domain]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]

[time]
dt = 0.0005
end = 1.0

[output]
interval = 0.02
```
"""

SECTIONS = [
    ("[case]", config.CaseInfo, "Name and description, used in outputs."),
    ("[fluid]", config.FluidConfig, "The fluid and its discretisation (docs/method.md explains each symbol)."),
    ("[[body]] with shape = \"sphere\"", config.SphereBody,
     "Initial fluid bodies, as many as wanted; each is filled with a simple cubic lattice of the case's "
     "spacing. Where bodies overlap, a later body's particles within half a spacing of an earlier one's are "
     "dropped."),
    ("[[body]] with shape = \"box\"", config.BoxBody, ""),
    ("[domain]", config.DomainConfig, "The simulation box, also the extent of the neighbour grid."),
    ("[time]", config.TimeConfig, ""),
    ("[output]", config.OutputConfig, ""),
    ("[terrain] (optional)", config.TerrainConfig, "See docs/terrain.md."),
    ("[[probe]] (optional)", config.PressureProbe, "Pressure probes, as many as wanted (docs/probes.md)."),
    ("[[gauge]] (optional)", config.HeightGauge, "Water-height gauges on vertical lines (docs/probes.md)."),
    ("[probes] (optional)", config.ProbesConfig, "When the probes and gauges are read (docs/probes.md)."),
    ("[[obstacle]] (optional)", config.Obstacle, "Fixed solids, boxes or closed triangle meshes, sampled into "
     "boundary particles; needs domain.boundary = \"particles\" (docs/obstacles.md)."),
]


def render() -> str:
    parts = [HEADER]
    for title, schema, text in SECTIONS:
        parts.append(f"\n## {title}\n")
        if text:
            parts.append(f"{text}\n")
        parts.append("\n| key | type | default | unit | allowed | meaning |\n| --- | --- | --- | --- | --- | --- |\n")
        for name, type_text, default, unit, doc, allowed in config.schema_fields(schema):
            parts.append(f"| `{name}` | {type_text} | `{default}` | {unit} | {allowed} | {doc} |\n")
    return "".join(parts)


def main() -> int:
    target = Path(__file__).resolve().parent.parent / "docs" / "case-format.md"
    text = render()
    if "--check" in sys.argv:
        if not target.exists() or target.read_text() != text:
            print(f"{target} is out of date: run python tools/case_docs.py", file=sys.stderr)
            return 1
        return 0
    target.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
