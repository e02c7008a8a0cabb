"""A whole run: seed, step, write frames and the series index, check health, write the summary.

Frames are copied off the device at output time only, then written by a background thread while the
device goes on stepping, so writing a frame holds the GPU up no longer than the copy takes.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from .config import Case
from .errors import SimulationDiverged, SphError
from .io.atomic import write_json_atomic
from .io.series import SeriesIndex
from .io.vtk import write_frame
from .solver import Solver

FRAME_STEM = "particles"


@dataclass
class RunPlan:
    """How many steps, and how often a frame is written."""

    total_steps: int
    steps_per_frame: int

    @classmethod
    def for_case(cls, case: Case, steps: int | None = None, t_end: float | None = None) -> "RunPlan":
        dt = case.time.dt
        if steps is None:
            steps = max(1, round((t_end if t_end is not None else case.time.end) / dt))
        if steps <= 0:
            raise SphError(f"the number of steps must be positive, got {steps}")
        return cls(total_steps=int(steps), steps_per_frame=max(1, round(case.output.interval / dt)))


def prepare_output_folder(out_dir: Path) -> Path:
    """Create ``out_dir`` and check that it can be written, with one clear message if not."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise SphError(f"cannot write to the output folder {out_dir}: {error.strerror or error}") from None
    return out_dir


@dataclass
class FrameWriter:
    """Writes frames on a background thread, in order, and keeps the series index up to date."""

    directory: Path
    fields: tuple[str, ...]
    index: SeriesIndex = field(init=False)

    def __post_init__(self):
        self.index = SeriesIndex(self.directory, FRAME_STEM)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-writer")
        self._pending = []

    def submit(self, host_state, frame_number: int) -> None:
        name = f"{FRAME_STEM}_{frame_number:05d}.vtu"

        def work():
            write_frame(self.directory / name, host_state.sorted_by_id(), self.fields)
            self.index.add(name, host_state.time)

        self._pending.append(self._pool.submit(work))
        self._collect(block=False)

    def _collect(self, block: bool) -> None:
        still = []
        for future in self._pending:
            if block or future.done():
                future.result()  # re-raises a failed write here, on the main thread
            else:
                still.append(future)
        self._pending = still

    def close(self) -> None:
        try:
            self._collect(block=True)
        finally:
            self._pool.shutdown(wait=True)


def run_case(case: Case, backend, out_dir: Path, steps: int | None = None, t_end: float | None = None,
             progress: bool = True) -> dict:
    """Run ``case`` on ``backend``, writing into ``out_dir``; returns the summary (also summary.json)."""
    out_dir = prepare_output_folder(out_dir)
    plan = RunPlan.for_case(case, steps, t_end)
    if case.source is not None:
        shutil.copyfile(case.source, out_dir / "case.toml")
    solver = Solver(case, backend)
    if solver.host_terrain is not None:
        from .terrain import write_terrain_vts

        write_terrain_vts(solver.host_terrain, out_dir / "terrain.vts")

    writer = FrameWriter(out_dir, case.output.fields)
    summary = {
        "case": case.case.name,
        "case_file": str(case.source) if case.source else None,
        "backend": backend.name,
        "dtype": str(backend.dtype),
        "device": backend.device_name(),
        "particles": solver.state.count,
        "dt": case.time.dt,
        "status": "running",
    }
    bar = _progress_bar(plan.total_steps, progress)
    stepping_seconds = 0.0
    wall_start = time.perf_counter()
    frame_number = 0
    try:
        solver.refresh_fields()
        writer.submit(solver.host_state(), frame_number)
        done = 0
        while done < plan.total_steps:
            chunk = min(plan.steps_per_frame, plan.total_steps - done)
            started = time.perf_counter()
            solver.advance(chunk)
            backend.synchronize()
            stepping_seconds += time.perf_counter() - started
            done += chunk
            diagnostics = solver.diagnostics()
            _check_health(diagnostics, solver)
            frame_number += 1
            writer.submit(solver.host_state(), frame_number)
            if bar is not None:
                bar.update(chunk)
                bar.set_postfix_str(f"t={solver.state.time:.4f} s, {done / max(stepping_seconds, 1e-12):.1f} it/s")
        summary["status"] = "completed"
    except SimulationDiverged as error:
        summary["status"] = "diverged"
        summary["error"] = str(error)
        raise
    finally:
        if bar is not None:
            bar.close()
        try:
            writer.close()
        finally:
            steps_done = solver.state.step
            summary.update({
                "steps": steps_done,
                "simulated_time": solver.state.time,
                "frames": len(writer.index.frames),
                "wall_time_s": time.perf_counter() - wall_start,
                "stepping_time_s": stepping_seconds,
                "iterations_per_second": steps_done / stepping_seconds if stepping_seconds > 0 else None,
            })
            if summary["status"] == "running":
                summary["status"] = "failed"
            try:
                summary["diagnostics"] = solver.diagnostics()
            except Exception:  # a broken device must not hide the original error
                summary["diagnostics"] = None
            write_json_atomic(out_dir / "summary.json", summary)
    return summary


def _check_health(diagnostics: dict, solver: Solver) -> None:
    """Stop with a diagnosis when values became non-finite or particles left the domain box."""
    bad, out = diagnostics["non_finite"], diagnostics["out_of_domain"]
    if bad or out:
        what = []
        if bad:
            what.append(f"{bad} particle(s) with non-finite position, velocity or density")
        if out:
            what.append(f"{out} particle(s) outside the domain box")
        raise SimulationDiverged(
            f"the simulation blew up by step {solver.state.step} (t = {solver.state.time:.6g} s): "
            + " and ".join(what)
            + f"; the last good frame is kept. Max speed {diagnostics['max_speed']:.3g} m/s: "
            "a smaller time step or a larger stiffness usually helps")


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="step", dynamic_ncols=True, mininterval=0.5)


def summary_text(summary: dict) -> str:
    d = summary.get("diagnostics") or {}
    rate = summary.get("iterations_per_second")
    lines = [
        f"{summary['case']}: {summary['particles']} particles, {summary['steps']} steps, "
        f"t = {summary['simulated_time']:.4g} s on {summary['device']} ({summary['backend']}, {summary['dtype']})",
        f"  {rate:.1f} iterations/s; wall time {summary['wall_time_s']:.2f} s; {summary['frames']} frames"
        if rate else f"  wall time {summary['wall_time_s']:.2f} s",
    ]
    if d:
        lines.append(f"  density {d['min_density']:.1f}..{d['max_density']:.1f} kg/m^3, kinetic energy "
                     f"{d['kinetic_energy']:.4g} J, out of domain {d['out_of_domain']}")
    return "\n".join(lines)


def dump(summary: dict) -> str:
    return json.dumps(summary, indent=2)


def default_out_dir(case: Case) -> Path:
    return Path(os.environ.get("SPH_RUNS", "runs")) / case.case.name
