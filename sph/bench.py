"""SPH iterations per second against particle count: the paper's metric, measured the paper's way.

For each requested count N the shipped case (``cases/sphere_on_terrain.toml``, else ``sphere_in_box``) is
scaled to about N particles at the *same* spacing and support radius, so the neighbour count stays the
paper's: the sphere's radius grows as N^(1/3), and the domain, the sphere's place and the terrain's extent
and heights grow by the same factor about the domain's lower corner. Then:

1. warm-up steps (kernel compilation, CUDA-graph capture) are run and not timed, and the state after them
   is saved on the device;
2. a window of at most 100 steps (fewer where a step is slow: about a third of ``seconds``) is timed as the
   solver runs it (``Solver.advance``: graph replay on the GPU), between CUDA events on the backend's stream
   (on the CPU: a clock read after ``synchronize``), again and again from the saved state, until ``seconds``
   of stepping are timed (at least three windows; the first, untimed, warms the clocks); the median window
   gives steps/s. Every window is the start of the drop, before the sphere lands (it falls for 160 steps or
   more at every scale), so each count is measured at the lattice's rest density, with the paper's ~26
   neighbours, and repeated windows measure the same work. ``start_step`` (``--start-step``) moves the
   windows later into the run, to the splash for instance (faster particles, denser fluid);
3. the time per stage is taken separately, stage by stage with an event (or clock) between stages: on the
   GPU these are direct launches, which carry the Python launch cost that graph replay avoids, so they say
   where the time goes at large N and overstate the stages at small N;
4. mean neighbours per particle (itself not counted) from the neighbour search at the start of the run;
   bytes per particle: the arrays the backend holds for the run (state, workspace, terrain maps) over N.

From the measured curve, the largest count that still runs at 30 and at 60 iterations per second is
interpolated (log-log, between the two measured counts around it) and labelled as such.

A case at its own steps (``sph bench --case CASE --steps N | --t-end T``, :func:`time_case`): the case as it
is, unscaled, timed over its own first N steps or up to simulated time T, as ``sph run`` steps it, to set
beside a published run of the same case; particles are counted as fluid + boundary particles, as published
figures count them. :func:`time_solver` says how.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from .boundary import terrain_and_boundary
from .config import Case, load_case
from .errors import SphError
from .model import Grid, Parameters
from .run import RunPlan, next_multiple
from .seeding import seed_particles
from .solver import Solver, max_step_over_radius

CASES = Path(__file__).resolve().parent.parent / "cases"
DEFAULT_COUNTS = (1e4, 1e5, 1e6, 4e6, 1.6e7)
# The solver's stages (Solver._stages), timed one by one; the GPU backend times each kernel in them too.
STAGES = ("build_grid", "density_pressure", "forces_and_move")
STAGE_LABELS = {"build_grid": "grid", "density_pressure": "density", "forces_and_move": "forces+mv"}
REAL_TIME_RATES = (30.0, 60.0)

# Iteration rates cited by the paper (Shapovalova & Forsyuk 2012): (particles, iterations/s, label).
PAPER_BASELINES = (
    (3_000, 5.0, "cited: 3 000 at 5 it/s"),
    (49_000, 17.0, "cited: 49 000 at 17 it/s"),
    (60_000, 57.0, "cited: 60 000 at 57 it/s"),
    (10_000, 30.0, "the paper: ~10^4 at 30+ it/s"),
)


def default_case_path() -> Path:
    """The shipped sphere-on-terrain case, or the sphere in a box where it is missing."""
    terrain = CASES / "sphere_on_terrain.toml"
    return terrain if terrain.is_file() else CASES / "sphere_in_box.toml"


def parse_counts(text: str) -> list[int]:
    """'1e4,1e5,4e6' -> [10000, 100000, 4000000]."""
    counts = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            value = float(item)
        except ValueError:
            raise SphError(f"--particles: '{item}' is not a number (expected e.g. 1e4,1e5,1e6)") from None
        if not math.isfinite(value) or value < 1:
            raise SphError(f"--particles: {item} is not a positive count")
        counts.append(int(round(value)))
    if not counts:
        raise SphError("--particles: no count given")
    return counts


def scaled_case(case: Case, particles: int) -> Case:
    """``case`` with its first sphere scaled to hold about ``particles`` particles at the same spacing.

    The sphere's radius becomes s (3 N / 4 pi)^(1/3) (a simple cubic lattice of spacing s holds one particle
    per s^3); every length of the scene (domain, the sphere's centre, the terrain's origin, extent and height
    range) is scaled by the same factor about the domain's lower corner, so the scene keeps its shape.
    Other bodies are dropped. The fluid, the time step and the support radius are unchanged.
    """
    spheres = [b for b in case.bodies if getattr(b, "radius", None) is not None]
    if not spheres:
        raise SphError(f"case '{case.case.name}' has no sphere to scale")
    sphere = spheres[0]
    radius = case.spacing * (3.0 * particles / (4.0 * math.pi)) ** (1.0 / 3.0)
    factor = radius / sphere.radius
    lower = np.asarray(case.domain.min, dtype=np.float64)

    def scale_point(point, axes=(0, 1, 2)):
        return tuple(float(lower[a] + (p - lower[a]) * factor) for p, a in zip(point, axes))

    upper = scale_point(case.domain.max)
    body = dataclasses.replace(sphere, radius=radius, center=scale_point(sphere.center))
    changes: dict[str, Any] = {
        "bodies": (body,),
        "domain": dataclasses.replace(case.domain, max=upper),
        "case": dataclasses.replace(case.case, name=f"{case.case.name}_x{factor:.3g}"),
    }
    if case.terrain is not None:
        t = case.terrain
        up = "xyz".index(t.up)
        horizontal = tuple(a for a in range(3) if a != up)
        changes["terrain"] = dataclasses.replace(
            t, origin=scale_point(t.origin, horizontal), extent=tuple(e * factor for e in t.extent),
            height_range=scale_point(t.height_range, (up, up)))
    return dataclasses.replace(case, **changes)


def _array_bytes(value, seen: set[int]) -> int:
    """Bytes of the arrays held by ``value`` (an array, a dataclass, or a container of them); a dataclass's
    fields marked ``metadata={"host": True}`` hold host arrays and are not counted."""
    if value is None or id(value) in seen:
        return 0
    seen.add(id(value))
    if hasattr(value, "nbytes") and hasattr(value, "dtype") and hasattr(value, "shape"):
        return int(value.nbytes)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(_array_bytes(getattr(value, f.name), seen) for f in dataclasses.fields(value)
                   if not f.metadata.get("host"))
    if isinstance(value, (list, tuple)):
        return sum(_array_bytes(v, seen) for v in value)
    if isinstance(value, dict):
        return sum(_array_bytes(v, seen) for v in value.values())
    return 0


def held_bytes(solver: Solver) -> int:
    """Bytes of the state, the workspace and the terrain maps that the backend holds for ``solver``."""
    seen: set[int] = set()
    return (_array_bytes(solver.state, seen) + _array_bytes(solver.workspace, seen)
            + _array_bytes(solver.terrain, seen))


def mean_neighbours(solver: Solver) -> float:
    """Neighbours per particle within the support radius (itself not counted), at the current positions."""
    backend = solver.backend
    backend.build_grid(solver.state, solver.grid, solver.workspace)
    return float(backend.mean_neighbours(solver.state, solver.grid, solver.workspace))


def lattice_sphere(center, radius: float, spacing: float) -> np.ndarray:
    """The points of ``sph.seeding``'s sphere (lattice offsets k s from the centre within ``radius``), built
    column by column: memory for the points only, which matters at 10^8 particles. (n, 3) float64."""
    n = int(math.floor(radius / spacing))
    offsets = spacing * np.arange(-n, n + 1)
    a, b = np.meshgrid(offsets, offsets, indexing="ij")
    a, b = a.ravel(), b.ravel()
    left = radius * radius * (1 + 1e-12) - a * a - b * b
    keep = left >= 0
    a, b, left = a[keep], b[keep], left[keep]
    top = np.minimum(np.floor(np.sqrt(left) / spacing).astype(np.int64), n)
    top += ((top + 1) * spacing) ** 2 <= left
    top -= (top * spacing) ** 2 > left
    counts = 2 * top + 1
    column = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(int(counts.sum())) - first[column] - top[column]
    points = np.empty((len(k), 3))
    points[:, 0] = a[column] + center[0]
    points[:, 1] = b[column] + center[1]
    points[:, 2] = spacing * k + center[2]
    return points


def initial_state(case: Case):
    """The seeded state of a one-sphere case (the bench's scaled cases), without sph.seeding's full cube."""
    from .model import ParticleState

    body = case.bodies[0]
    position = lattice_sphere(body.center, body.radius, case.spacing)
    velocity = np.broadcast_to(np.asarray(body.velocity, dtype=np.float64), position.shape)
    return ParticleState.at_rest(position, np.ascontiguousarray(velocity), case.fluid.rest_density)


def _snapshot(solver: Solver) -> dict:
    """Copies of the state's arrays by name, and of the dynamic boundary's density (``boundary_density``, kept
    by the backend beside the boundary particles) where the case has one."""
    saved = {name: array.copy() for name, array in solver.state.arrays().items()}
    if solver.params.dynamic_boundary and solver.boundary is not None:
        saved["boundary_density"] = solver.backend.boundary_density(solver.workspace)
    return saved


def _restore(solver: Solver, snapshot: dict, step: int, sim_time: float) -> None:
    """Put the saved values back into the state's own buffers (a captured graph keeps pointing at them), and
    the step and time, on the backend's clock too where it keeps one (adaptive or Verlet steps)."""
    for name, saved in snapshot.items():
        if name == "boundary_density":
            solver.backend.set_boundary_density(solver.workspace, saved)
        else:
            getattr(solver.state, name)[...] = saved
    solver.backend.state_written(solver.state)  # what the backend derived from the old values is stale
    solver.state.step, solver.state.time = step, sim_time
    if solver.clocked:
        solver.backend.start_clock(solver.workspace, sim_time, step)


def stage_times(solver: Solver, steps: int) -> tuple[dict[str, float], dict[str, float], int]:
    """Milliseconds per step of each stage of the step (``STAGES``) and, where the backend says when it
    launches a kernel (``Backend.observe_launches``: the GPU backend), of each kernel, over ``steps`` steps
    taken stage by stage with a timing mark between stages: direct launches, not graph replay. The steps
    are rounded up to whole ``step_period``s, so that kept cell tables come in their proportion and the
    state ends in the buffers it started in. They move the state on without counting ``state.step``.
    Returns (stage ms, kernel ms, the steps taken)."""
    backend, s, w, p = solver.backend, solver.state, solver.workspace, solver.params
    period = max(1, int(backend.step_period))
    steps = max(1, int(steps))
    steps += -steps % period
    calls = {
        "build_grid": lambda: backend.build_grid(s, solver.grid, w),
        "density_pressure": lambda: backend.density_pressure(s, p, w),
        "forces_and_move": lambda: backend.forces_and_move(s, p, w, solver.terrain),
    }
    stage_totals = dict.fromkeys(STAGES, 0.0)
    # A mark after each kernel, so a kernel's time runs from the mark before it (the previous kernel's, or
    # its stage's start) to its own.
    kernel_totals: dict[str, float] = {}
    timeline: list[tuple[str | None, object]] = []
    backend.observe_launches(lambda kernel: timeline.append((kernel, backend.timing_mark())))
    try:
        for _ in range(steps):
            marks = [backend.timing_mark()]
            timeline.clear()
            timeline.append((None, marks[0]))
            for name in STAGES:
                calls[name]()
                marks.append(backend.timing_mark())
                timeline.append((None, marks[-1]))
            for k, name in enumerate(STAGES):
                stage_totals[name] += backend.seconds_between(marks[k], marks[k + 1])
            for (_, before), (kernel, after) in zip(timeline, timeline[1:]):
                if kernel is not None:
                    kernel_totals[kernel] = kernel_totals.get(kernel, 0.0) + backend.seconds_between(before, after)
    finally:
        backend.observe_launches(None)
    backend.synchronize()
    return ({name: total / steps * 1e3 for name, total in stage_totals.items()},
            {name: total / steps * 1e3 for name, total in kernel_totals.items()}, steps)


def measure(case: Case, backend, particles: int, seconds: float = 1.0, warmup: int = 4,
            stage_seconds: float = 0.3, window: int = 100, start_step: int = 0) -> dict:
    """One record of the benchmark for ``case`` scaled to about ``particles`` particles on ``backend``, its
    windows timed from step ``start_step`` of the drop (0: its start)."""
    scaled = scaled_case(case, particles)
    host = initial_state(scaled)
    terrain, boundary = terrain_and_boundary(scaled)
    # (after fit_memory gives up the pair list, the backend runs the counts after this one without it too)
    notes = fit_case(backend, scaled, host.count, boundary)
    solver = Solver(scaled, backend, state=host, terrain=terrain, boundary=boundary)
    del host
    n = solver.state.count
    # The drop up to the windows as a run would start it (whatever an earlier count chose).
    solver.start_interval()
    solver.advance(int(start_step))  # untimed: the state the windows start from

    neighbours = mean_neighbours(solver)
    solver.advance(warmup)
    backend.synchronize()
    snapshot, step0, time0 = _snapshot(solver), solver.state.step, solver.state.time
    # How far the fastest particle moves in one step, in support radii: what a splash costs a search that keeps
    # its cell table for some steps. The windows start at a resume point, as a run's frames do, where the
    # backend fits its search to the flow; the first window, untimed, starts what it chose.
    max_step = max_step_over_radius(solver.state, solver.params)
    solver.start_interval()

    start = backend.timing_mark()
    solver.advance(2)
    trial = backend.seconds_between(start, backend.timing_mark()) / 2
    window = int(min(window, max(4, seconds / 3 / max(trial, 1e-9))))
    # Whole graphs: a step's buffers (and a kept table's schedule) come back after step_period steps.
    period = max(1, int(backend.step_period))
    window += -window % period
    times: list[float] = []
    for repetition in range(10_000):
        _restore(solver, snapshot, step0, time0)
        start = backend.timing_mark()
        solver.advance(window)
        elapsed = backend.seconds_between(start, backend.timing_mark())
        if repetition > 0:  # the first window warms the clocks
            times.append(elapsed)
        if len(times) >= 3 and sum(times) >= seconds:
            break
    median = float(np.median(times))

    _restore(solver, snapshot, step0, time0)
    stage_ms, kernel_ms, stage_steps = stage_times(
        solver, int(min(window, max(2, stage_seconds / max(trial, 1e-9)))))
    report = backend.report(solver.state, solver.workspace) or {}

    record = {
        "particles": n,
        "steps_per_second": window / median,
        "ns_per_particle_step": median / window / n * 1e9,
        "mean_neighbours": neighbours,
        "bytes_per_particle": held_bytes(solver) / n,
        "device": backend.device_name(),
        "backend": backend.name,
        "dtype": str(backend.dtype),
        "options": backend.options(),
        "requested_particles": int(particles),
        "start_step": int(start_step),
        "max_step_over_radius": max_step,
        "search_settings": backend.search_settings(solver.workspace),
        "case": scaled.case.name,
        "support_radius": scaled.fluid.support_radius,
        "spacing": scaled.spacing,
        "cells": solver.grid.cell_count,
        "table_cell_size": report.get("neighbour_grid", {}).get("cell_size", solver.grid.cell_size),
        "table_cell_size_x": report.get("neighbour_grid", {}).get("cell_size_x", solver.grid.cell_size),
        "window_steps": window,
        "windows_timed": len(times),
        "ms_per_step": median / window * 1e3,
        "ms_per_step_min_max": [min(times) / window * 1e3, max(times) / window * 1e3],
        "stage_ms": stage_ms,
        "kernel_ms": kernel_ms,
        "stage_steps": stage_steps,
        "timing": f"{backend.timing} around Solver.advance",
        "notes": notes,
    }
    del solver, snapshot
    backend.release_memory()  # the count's memory back before the next
    return record


def real_time_counts(records: list[dict], rates=REAL_TIME_RATES) -> dict[str, dict]:
    """For each rate, the largest particle count at that iteration rate, by log-log interpolation of the
    measured curve between the two counts around it; 'at least' when even the largest count measured runs
    faster, 'below the smallest' when the smallest runs slower."""
    points = sorted((r["particles"], r["steps_per_second"]) for r in records)
    result = {}
    for rate in rates:
        key = f"{rate:g}"
        if not points:
            result[key] = {"particles": None, "how": "no measurement"}
            continue
        if points[-1][1] >= rate:
            result[key] = {"particles": points[-1][0], "how": "at least: even the largest count measured runs faster"}
            continue
        if points[0][1] < rate:
            result[key] = {"particles": None, "how": f"below the smallest count measured ({points[0][0]:,} particles run slower)"}
            continue
        for (n0, r0), (n1, r1) in zip(points, points[1:]):
            if r0 >= rate > r1:
                t = (math.log(r0) - math.log(rate)) / (math.log(r0) - math.log(r1))
                count = math.exp(math.log(n0) + t * (math.log(n1) - math.log(n0)))
                result[key] = {"particles": int(count), "how": f"interpolated between {n0} and {n1}"}
                break
        else:  # the curve is not monotone: take the last measured count still at the rate
            faster = [n for n, r in points if r >= rate]
            result[key] = {"particles": max(faster), "how": "largest measured count at that rate"}
    return result


def _settings_text(settings: dict | None) -> str:
    """The backend's search settings of a record in a table cell ("table_schedule=2"; "-" for none)."""
    return ",".join(f"{key}={value}" for key, value in sorted((settings or {}).items())) or "-"


def format_table(records: list[dict], real_time: dict | None = None) -> str:
    if not records:
        return "no measurement"
    first = records[0]
    lines = [f"{first['backend']} ({first['dtype']}) on {first['device']}; support radius "
             f"{first['support_radius']:.7g} m, spacing {first['spacing'] * 1e3:.3f} mm; options {first['options']}",
             f"{'particles':>11} {'steps/s':>10} {'ns/p-step':>10} {'neighb.':>8} {'B/part.':>8} {'|v|dt/R':>8} {'search':>16}   "
             + " ".join(f"{STAGE_LABELS[name]:>9}" for name in STAGES) + "  (stage ms, direct launches)"]
    for r in records:
        lines.append(f"{r['particles']:>11,} {r['steps_per_second']:>10.1f} {r['ns_per_particle_step']:>10.3f} "
                     f"{r['mean_neighbours']:>8.1f} {r['bytes_per_particle']:>8.1f} "
                     f"{r.get('max_step_over_radius', float('nan')):>8.4f} {_settings_text(r.get('search_settings')):>16}   "
                     + " ".join(f"{r['stage_ms'][name]:>9.3f}" for name in STAGES))
    for r in records:
        lines.extend(f"note at {r['particles']:,}: {note}" for note in r.get("notes") or ())
    for r in records:
        if r.get("kernel_ms"):
            lines.append(f"kernel ms at {r['particles']:,} (direct launches): "
                         + ", ".join(f"{name} {ms:.3f}" for name, ms in r["kernel_ms"].items()))
    if real_time:
        for rate, entry in real_time.items():
            count = entry["particles"]
            lines.append(f"real time at {rate} it/s: " + (f"{count:,} particles ({entry['how']})" if count
                                                          else entry["how"]))
    return "\n".join(lines)



def format_case_timing(result: dict) -> str:
    """The figures of a case timed at its own steps (:func:`time_case`): what was run, the totals, then the
    bench's table (:func:`format_table`) with particles counted as fluid + boundary particles."""
    r = result["records"][0]
    asked = f"--steps {result['steps']}" if result["steps"] is not None else f"--t-end {result['t_end']:g} s"
    overrides = ", ".join(f"{key}={value!r}" for key, value in result["overrides"].items())
    lines = [f"{Path(result['case_file']).name} at its own steps ({asked}"
             + (f"; set {overrides}" if overrides else "") + ")",
             (f"{r['steps']:,} steps to t = {r['simulated_time']:.6g} s in {r['seconds']:.4g} s: "
              f"{r['ms_per_step']:.4g} ms per step, {r['steps_per_second']:.1f} steps/s "
              f"(wall {r['wall_seconds']:.4g} s with the frames' host work)"),
             (f"particles: {r['fluid_particles']:,} fluid + {r['boundary_particles']:,} boundary = "
              f"{r['particles']:,}; {r['held_bytes'] / 2**20:.1f} MiB held, {r['bytes_per_particle']:.1f} "
              "bytes per particle"),
             format_table([r])]
    if result.get("setup_seconds"):
        lines.insert(3, "host set-up: " + ", ".join(f"{name.replace('_', ' ')} {seconds:.3g} s"
                                                    for name, seconds in result["setup_seconds"].items()))
    return "\n".join(lines)

def plot(records: list[dict], path: Path, title: str = "") -> None:
    """Iterations/s against particles on log axes, with the paper's cited baselines marked."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SphError("--plot needs matplotlib: pip install -e \".[render]\" (or pip install matplotlib)") from None
    figure, axes = plt.subplots(figsize=(7, 4.5))
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["backend"], r["dtype"], r["device"], str(r.get("options"))), []).append(r)
    for (backend, dtype, device, options), group in groups.items():
        group = sorted(group, key=lambda r: r["particles"])
        axes.loglog([r["particles"] for r in group], [r["steps_per_second"] for r in group], "o-",
                    label=f"this code: {backend} {dtype}, {device}")
    for count, rate, label in PAPER_BASELINES:
        axes.loglog([count], [rate], "s", markersize=7, label=label)
    for rate in REAL_TIME_RATES:
        axes.axhline(rate, color="grey", linewidth=0.8, linestyle=":")
    axes.set_xlabel("particles")
    axes.set_ylabel("SPH iterations per second")
    axes.set_title(title or "SPH iterations per second against particle count")
    axes.grid(True, which="both", linewidth=0.3)
    axes.legend(fontsize=7, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=130)
    plt.close(figure)


def run_bench(backend, counts, case_path: Path | None = None, seconds: float = 1.0, progress=None,
              start_step: int = 0, overrides: dict | None = None) -> dict:
    """Measure every count; the result holds the records, the real-time counts and what was measured
    (``overrides``: case keys set before scaling, recorded in the result)."""
    case_path = Path(case_path) if case_path is not None else default_case_path()
    case = load_case(case_path, overrides=overrides)
    records = []
    for count in counts:
        record = measure(case, backend, count, seconds=seconds, start_step=start_step)
        records.append(record)
        if progress is not None:
            progress(record)
    return {"case_file": str(case_path), "overrides": dict(overrides or {}), "records": records,
            "real_time": real_time_counts(records)}


# --- A case at its own steps (``sph bench --case CASE --steps N | --t-end T``) --------------------------------

def _steps_towards(target_time: float, sim_time: float, dt_estimate: float, halve: bool) -> int:
    """Steps to take next on the way from ``sim_time`` to ``target_time`` (s): those of ``dt_estimate`` (s)
    that reach it (exact for a fixed step), or half of them (``halve``, for a step that varies: the steps
    asked for past a stop time are skipped but their forces are still computed, so a piece should not ask
    for many more than it takes); at least 1."""
    steps = math.ceil((target_time - sim_time) / dt_estimate - 1e-6)  # a step landing on the target is its last
    return max(1, (steps + 1) // 2 if halve else steps)


def check_span(steps: int | None, t_end: float | None) -> None:
    """Refuse a span to time other than a positive step count or a positive, finite end time (one of them)."""
    if (steps is None) == (t_end is None):
        raise SphError("give the steps to time (--steps) or the simulated end time (--t-end), one of them")
    if steps is not None and steps <= 0:
        raise SphError(f"--steps must be a positive number of steps, got {steps}")
    if t_end is not None and not (math.isfinite(t_end) and t_end > 0):
        raise SphError(f"--t-end must be a finite number of seconds > 0, got {t_end}")


def time_solver(solver: Solver, steps: int | None = None, t_end: float | None = None, progress=None) -> dict:
    """Time the case of ``solver`` (a Solver just built, at its seeded state) over its own first ``steps``
    steps, or up to the first step at or past ``t_end`` seconds of simulated time, as ``sph run`` steps it
    without writing frames. Returns the figures (one record, the fields of :func:`measure`'s where they
    mean the same); the solver is left at the state the timed run reached.

    1. The seeded state is saved; the mean neighbours are counted on it; a few untimed steps compile the
       kernels and capture the step's graphs; then the saved state (and the clock of an adaptive or Verlet
       step) is put back: step 0, t = 0.
    2. As ``sph run`` steps: the fields are computed for frame 0 (``refresh_fields``), and at each frame
       (every ``output.interval``) the backend may fit its search to the flow (``start_interval``); with
       ``time.dt = "auto"`` the steps land on each frame's time and on ``t_end`` (``Solver.stop_at``). The
       steps are taken in pieces of ``Solver.advance``, each between two timing marks of the backend (CUDA
       events on the GPU, a clock after ``synchronize`` on the CPU); the time and the step count are read
       from the solver after each piece, since the time step may vary (the pieces then halve as a frame's
       time nears).
    3. ``seconds`` is the sum of the pieces (the steps themselves); ``wall_seconds`` also holds what happens
       between them on the host (the frames' ``start_interval``). Per particle-step, particles are fluid +
       boundary particles, as published figures count them; bytes per particle too (:func:`held_bytes`).
    4. Stage and kernel times (:func:`stage_times`) over a few steps from the state reached, which is then
       put back.

    ``progress(steps_done, sim_time, seconds)`` (optional) is called after each piece.
    """
    check_span(steps, t_end)
    backend, state, case = solver.backend, solver.state, solver.case
    adaptive = solver.params.adaptive
    interval = case.output.interval
    steps_per_frame = None if adaptive else RunPlan.for_case(case, steps=1).steps_per_frame
    fluid = state.count
    boundary = solver.boundary.count if solver.boundary is not None else 0
    particles = fluid + boundary

    seeded, step0, time0 = _snapshot(solver), state.step, state.time
    neighbours = mean_neighbours(solver)
    # Warm-up: compilation and graph capture, whole step periods so that the state ends in the buffers it
    # started in (a captured graph points at them).
    solver.refresh_fields()
    solver.start_interval()
    period = max(1, int(backend.step_period))
    warmup = max(4, 2 * period)
    warmup += -warmup % period
    solver.advance(warmup)
    backend.synchronize()
    _restore(solver, seeded, step0, time0)
    del seeded

    def done() -> bool:
        if steps is not None:
            return state.step - step0 >= steps
        return state.time >= t_end * (1 - 1e-12)  # a step landing on t_end by rounding is the last

    # The frames of a run: every steps_per_frame steps with a fixed step; with the adaptive step, times the
    # steps land on (each frame's, and t_end).
    frame_end, stop_time = 0, math.inf if t_end is None else t_end

    def frame_reached() -> bool:
        return state.time >= stop_time if adaptive else state.step >= frame_end

    seconds, pieces = 0.0, 0
    dt_estimate = solver.params.dt  # s; the fixed step, or the adaptive one's estimate at rest
    wall_start = time.perf_counter()
    solver.refresh_fields()
    while not done():
        if adaptive:
            frame_time = next_multiple(state.time, interval)
            stop_time = frame_time if t_end is None else min(frame_time, t_end)
            solver.stop_at(stop_time)
        else:
            frame_end = (state.step // steps_per_frame + 1) * steps_per_frame
        solver.start_interval()
        while not frame_reached() and not done():
            piece = math.inf if adaptive else frame_end - state.step
            if stop_time < math.inf:
                piece = min(piece, _steps_towards(stop_time, state.time, dt_estimate, halve=adaptive))
            if steps is not None:
                piece = min(piece, steps + step0 - state.step)
            time_before, step_before = state.time, state.step
            start = backend.timing_mark()
            solver.advance(int(piece))
            seconds += backend.seconds_between(start, backend.timing_mark())
            pieces += 1
            if state.step > step_before and state.time > time_before:  # the last piece's mean step
                dt_estimate = (state.time - time_before) / (state.step - step_before)
            if progress is not None:
                progress(state.step - step0, state.time, seconds)
    wall_seconds = time.perf_counter() - wall_start
    taken = state.step - step0
    max_step = max_step_over_radius(state, solver.params)
    search = backend.search_settings(solver.workspace)
    report = backend.report(state, solver.workspace) or {}
    held = held_bytes(solver)

    # Stages and kernels from the state reached, about 0.3 s of them (2 to 100 steps), then that state back;
    # no stop time, which would skip the adaptive steps' integration.
    reached, step_reached, time_reached = _snapshot(solver), state.step, state.time
    if adaptive:
        solver.stop_at(math.inf)
    stage_ms, kernel_ms, stage_steps = stage_times(solver, int(min(100, max(2, 0.3 * taken / max(seconds, 1e-9)))))
    _restore(solver, reached, step_reached, time_reached)
    del reached

    return {
        "steps": taken,
        "simulated_time": float(state.time),
        "seconds": seconds,
        "wall_seconds": wall_seconds,
        "ms_per_step": seconds / taken * 1e3,
        "steps_per_second": taken / seconds if seconds > 0 else math.inf,
        "ns_per_particle_step": seconds / taken / particles * 1e9,
        "particles": particles,
        "fluid_particles": fluid,
        "boundary_particles": boundary,
        "bytes_per_particle": held / particles,
        "held_bytes": held,
        "mean_neighbours": neighbours,
        "device": backend.device_name(),
        "backend": backend.name,
        "dtype": str(backend.dtype),
        "options": backend.options(),
        "case": case.case.name,
        "dt": case.time.dt,  # s, or "auto"
        "mean_dt": (state.time - time0) / taken,  # s
        "support_radius": case.fluid.support_radius,
        "spacing": case.spacing,
        "cells": solver.grid.cell_count,
        "max_step_over_radius": max_step,
        "search_settings": search,
        "backend_report": report,
        "warmup_steps": warmup,
        "pieces": pieces,
        "steps_per_frame": steps_per_frame,
        "stage_ms": stage_ms,
        "kernel_ms": kernel_ms,
        "stage_steps": stage_steps,
        "timing": f"{backend.timing} around Solver.advance, per piece",
    }


def fit_case(backend, case: Case, count: int, boundary=None) -> list[str]:
    """As sph run checks a case: ``count`` particles of ``case`` and its ``boundary`` particles
    (sph.boundary.build_boundary; None: none) against the backend's memory
    (``Backend.fit_memory``), refused where they do not fit, an optional buffer given up where that makes them
    fit; returns the notes. The bench keeps a copy of the state on the device beside the run (:func:`_snapshot`,
    48 B per particle in float32, more with Verlet's arrays), which the check counts: a count that would
    just fit ``sph run`` is refused here rather than running out of memory at its first window."""
    grid = Grid.for_domain(case.domain.min, case.domain.max, case.fluid.support_radius)
    params = Parameters.from_case(case)
    return backend.fit_memory(count, grid, boundary.count if boundary is not None else 0, params,
                              held_beside=params.state_bytes_per_particle(backend.dtype))


def time_case(backend, case_path: Path, steps: int | None = None, t_end: float | None = None,
              overrides: dict | None = None, progress=None, setup_progress=None) -> dict:
    """The case file at ``case_path`` (with ``overrides``, as ``sph run --set`` sets them) timed at its own
    steps on ``backend`` (:func:`time_solver`). The result records what was run: the case file, the
    overrides, the steps or end time asked for, the record (device, dtype, backend options, figures), and
    the host set-up's wall time by phase (``setup_seconds``: the boundary particles, the seeding, the memory
    check, the solver's upload and allocation), each also handed to ``setup_progress(phase, seconds)`` as it
    ends: at 10^8 particles and more the set-up takes minutes (docs/performance.md)."""
    check_span(steps, t_end)
    case_path = Path(case_path)
    case = load_case(case_path, overrides=overrides)
    setup: dict[str, float] = {}

    def phase(name, started):
        setup[name] = time.perf_counter() - started
        if setup_progress is not None:
            setup_progress(name, setup[name])
        return time.perf_counter()

    started = time.perf_counter()
    terrain, boundary = terrain_and_boundary(case)
    started = phase("boundary", started)
    host = seed_particles(case, boundary)
    started = phase("seeding", started)
    notes = fit_case(backend, case, host.count, boundary)
    started = phase("memory_check", started)
    solver = Solver(case, backend, state=host, terrain=terrain, boundary=boundary)
    del host
    phase("solver", started)
    record = time_solver(solver, steps=steps, t_end=t_end, progress=progress)
    record["notes"] = notes
    return {"case_file": str(case_path), "overrides": dict(overrides or {}), "steps": steps, "t_end": t_end,
            "setup_seconds": setup, "records": [record]}
