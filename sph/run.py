"""A whole run: seed (or resume), step, write frames, checkpoints and the series index, check health,
write the summary.

Frames are copied off the device at output time only, then written by a background thread while the
device goes on stepping, so writing a frame holds the GPU up no longer than the copy takes. The same thread
writes the checkpoints, after the frames before them, so a checkpoint never lists a frame that is not on disk.

What a run guarantees (docs/reliability.md):

- every file it writes (frames, index, summary, checkpoint, terrain.vts, obstacles.vtu) appears complete or
  not at all (write, then rename), so a killed process never leaves a half-written one; the probe table
  (probes.csv, sph/probes.py) grows by whole rows written before each checkpoint, and a resume cuts the rows
  after its step;
- a checkpoint every ``output.checkpoint_every`` frames and at the end; ``sph run --resume RUN_DIR`` continues
  from it and writes the same frames, bit for bit, as a run that was never stopped (same backend and machine);
- SIGINT or SIGTERM stops the run between steps, after a final frame and checkpoint (exit 128 + signal);
- a blow-up (non-finite values, particles out of the domain) stops it with the step, time and particle
  count, keeping the last good frame and a checkpoint of the last good state.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .boundary import terrain_and_boundary
from .config import Case, load_case
from .errors import (
    CheckpointError,
    OutputError,
    RunInterrupted,
    SimulationDiverged,
    SphError,
)
from .io.atomic import atomic_path, write_json_atomic
from .io.checkpoint import (
    Checkpoint,
    case_digest,
    checkpoint_path,
    read_checkpoint,
)
from .io.run_folder import CASE_COPY, OBSTACLES_NAME, SUMMARY_NAME, TERRAIN_NAME
from .io.writer import FrameWriter
from .model import Grid, Parameters, ParticleState
from .probes import ProbeRecorder
from .seeding import seed_particles
from .solver import Solver

MAX_STEPS = 2**53


def next_multiple(time: float, interval: float) -> float:
    """The first k x ``interval`` (k whole) beyond ``time`` (s): the next frame time of the adaptive step, the
    same product for every run, so that frames land on the same times whatever the steps before them."""
    k = math.floor(time / interval)
    while k * interval <= time:
        k += 1
    return k * interval


@dataclass
class RunPlan:
    """When the run ends and when frames are written. With a fixed step, in steps counted from the start of the
    run: it ends at ``total_steps`` and writes a frame every ``steps_per_frame``. With the adaptive step
    (``time.dt = "auto"``), in time: it ends at ``end_time`` and writes frame k at k ``frame_interval``, which
    the steps land on exactly (``Solver.stop_at``); ``total_steps`` > 0 then ends it earlier after that many
    steps (``--steps``), with a last frame there."""

    total_steps: int
    steps_per_frame: int
    end_time: float = 0.0
    frame_interval: float = 0.0

    @property
    def timed(self) -> bool:
        """True for the adaptive step's plan in time."""
        return self.end_time > 0

    def finished(self, state) -> bool:
        if self.timed:
            return state.time >= self.end_time or (self.total_steps > 0 and state.step >= self.total_steps)
        return state.step >= self.total_steps

    def frame_time_after(self, time: float) -> float:
        """The time of the next regular frame of a timed plan after ``time`` (s): the next multiple of the
        interval (:func:`next_multiple`), at most the end. (A run extended past its old end, whose last frame fell
        between two multiples, goes on with the next multiple, as the uninterrupted run does.)"""
        return min(next_multiple(time, self.frame_interval), self.end_time)

    @classmethod
    def for_case(cls, case: Case, steps: int | None = None, t_end: float | None = None) -> "RunPlan":
        if case.time.adaptive:
            end = t_end if t_end is not None else case.time.end
            if not (math.isfinite(end) and end > 0):
                raise SphError(f"the end time must be a finite number of seconds > 0, got {end}")
            if steps is not None and steps <= 0:
                raise SphError(f"the number of steps must be positive, got {steps}")
            return cls(total_steps=int(steps or 0), steps_per_frame=0, end_time=float(end),
                       frame_interval=case.output.interval)
        dt = case.time.dt
        if steps is None:
            end = t_end if t_end is not None else case.time.end
            if not (math.isfinite(end) and end > 0):
                raise SphError(f"the end time must be a finite number of seconds > 0, got {end}")
            steps = max(1, round(end / dt))
        if steps <= 0:
            raise SphError(f"the number of steps must be positive, got {steps}")
        if steps > MAX_STEPS:  # beyond 2^53, step * dt no longer tells consecutive steps apart
            raise SphError(f"{steps:.3g} steps is more than this program counts (at most 2^53 = {MAX_STEPS:.3g})")
        return cls(total_steps=int(steps), steps_per_frame=max(1, round(case.output.interval / dt)))

    @classmethod
    def of_checkpoint(cls, checkpoint: Checkpoint) -> "RunPlan":
        return cls(checkpoint.total_steps, checkpoint.steps_per_frame, checkpoint.end_time,
                   checkpoint.frame_interval)

    def extended(self, case: Case, steps: int | None, t_end: float | None) -> "RunPlan":
        """This (a checkpoint's) plan with a new end from --steps or --t-end (counted from the start)."""
        end = RunPlan.for_case(case, steps, t_end)
        if self.timed:
            return RunPlan(end.total_steps, 0, end.end_time, self.frame_interval)
        return RunPlan(end.total_steps, self.steps_per_frame)

    def describe_end(self) -> str:
        if self.timed:
            return f"t = {self.end_time:.6g} s" + (f" or step {self.total_steps}" if self.total_steps else "")
        return f"step {self.total_steps}"

    def next_frame_step(self, step: int) -> int:
        """The step of the first regular frame after ``step``: a multiple of steps_per_frame, or the end."""
        return min((step // self.steps_per_frame + 1) * self.steps_per_frame, self.total_steps)


def prepare_output_folder(out_dir: Path) -> Path:
    """Create ``out_dir`` and check that it can be written, with one clear message if not."""
    out_dir = Path(out_dir)
    try:
        if out_dir.exists() and not out_dir.is_dir():
            raise OutputError(f"cannot write to the output folder {out_dir}: it is a file, not a folder")
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".write-test.{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise OutputError(f"cannot write to the output folder {out_dir}: {error.strerror or error}") from None
    return out_dir


# --------------------------------------------------------------------------------------------------------
# Stopping on signals.


class StopRequest:
    """Turns SIGINT and SIGTERM into a request that the run loop honours between steps.

    The handler only records the signal: the step in flight finishes, so the state stays consistent and can
    be written out. A second SIGINT while stopping raises KeyboardInterrupt at once (the impatient Ctrl-C);
    the files on disk stay valid because every one of them is written atomically.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal_number: int | None = None
        self._previous = {}

    @property
    def requested(self) -> bool:
        return self.signal_number is not None

    def request(self, signal_number: int = signal.SIGINT) -> None:
        if self.signal_number is None:
            self.signal_number = int(signal_number)

    def _handler(self, signal_number, frame):
        if self.signal_number is not None and signal_number == signal.SIGINT:
            raise KeyboardInterrupt
        self.request(signal_number)

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            for number in self.SIGNALS:
                self._previous[number] = signal.signal(number, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for number, previous in self._previous.items():
            signal.signal(number, previous)
        self._previous.clear()

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signal_number).name if self.signal_number else "a stop request"


class Pacer:
    """Splits a frame's steps into pieces of about ``seconds`` of stepping, so a stop request is honoured
    promptly even when a frame interval takes minutes. Piece sizes change only how often the host looks at
    the stop flag, never the arithmetic of the steps."""

    SECONDS = 0.25  # target wall time of one piece

    def __init__(self, seconds: float | None = None):
        self.seconds = self.SECONDS if seconds is None else seconds
        self.rate: float | None = None  # steps per second, measured

    def piece(self, remaining: int) -> int:
        if self.rate is None:
            return 1
        fit = self.rate * self.seconds
        if fit >= remaining:
            return remaining
        return max(1, 2 ** int(math.log2(max(fit, 1.0))))  # few distinct sizes (a GPU may cache graphs)

    def record(self, steps: int, seconds: float) -> None:
        self.rate = steps / max(seconds, 1e-9)


# --------------------------------------------------------------------------------------------------------
# The run.


@dataclass
class _Progress:
    """Bookkeeping of one invocation: what was last written."""

    frames_counted: int                       # frames a continued run keeps (not an interrupt's extra one)
    last_good: ParticleState | None = None    # host copy of the last state known to be good
    last_good_frames: int = 0                 # frames_counted when last_good was taken
    checkpoint_step: int | None = None        # step of the last checkpoint submitted


@dataclass
class RunStart:
    """Where a run starts, settled before the output folder is touched: the plan, the host state (seeded or a
    checkpoint's), the case's digest and folder (recorded in checkpoints), the terrain and the boundary
    particles (sph.boundary.build_boundary; each None where the case has none)."""

    plan: RunPlan
    host: ParticleState
    digest: str
    case_dir: str
    terrain: object = None
    boundary: object = None


def start_of_run(case: Case, out_dir: Path, steps: int | None = None, t_end: float | None = None,
                 resume: Checkpoint | None = None) -> RunStart:
    """The plan and start state of a fresh run (the case's bodies seeded) or of one continued from ``resume``;
    refuses (SphError) a plan that ends before the checkpoint's step."""
    terrain, boundary = terrain_and_boundary(case)
    if resume is None:
        plan = RunPlan.for_case(case, steps, t_end)
        host = seed_particles(case, boundary)
        digest = case_digest(case_text(case).encode("utf-8"))
        # Relative paths in the case (terrain images) resolve against the original's folder.
        case_dir = str(case.source.parent) if case.source is not None else str(Path.cwd())
    else:
        plan = RunPlan.of_checkpoint(resume)
        if steps is not None or t_end is not None:
            plan = plan.extended(case, steps, t_end)
        if plan.finished(resume.state):
            raise SphError(f"the run in {out_dir} is already at step {resume.step} (t = {resume.time:.6g} s); an "
                           f"end at {plan.describe_end()} (counted from the start of the run) leaves nothing to do")
        host = resume.state
        digest, case_dir = resume.case_sha256, resume.case_dir
    return RunStart(plan, host, digest, case_dir, terrain, boundary)


class DeviceStepping:
    """What the run loop (:func:`run_stepping`) asks of the stepping, for one :class:`Solver` on one device.

    A decomposed run has its own (``sph.parallel.launch.DecomposedStepping``) with the same methods: ``state``
    (its ``step``, ``time`` and ``count``), ``params``, ``advance`` (steps, finished on the device), ``stop_at``
    and ``steps_to`` (the adaptive step's frame times), ``refresh_fields``, ``start_interval``,
    ``resumable_now``, ``submit_frame`` and ``host_state`` (host copies), ``probe_state`` and ``probe_sums``
    (what the instruments read), ``check_health``,
    ``diagnostics``, ``summary_fields``, ``checkpoint_fields``, ``report`` and ``finish``.
    """

    def __init__(self, solver: Solver, notes: list[str] | None = None):
        self.solver = solver
        self.backend = solver.backend
        self.notes = list(notes or ())

    @property
    def state(self) -> ParticleState:
        return self.solver.state

    @property
    def params(self):
        return self.solver.params

    def summary_fields(self) -> dict:
        backend = self.backend
        return {"backend": backend.name, "dtype": str(backend.dtype), "device": backend.device_name(),
                "particles": self.solver.state.count, "backend_options": backend.options(), "notes": self.notes}

    def checkpoint_fields(self) -> dict:
        """The checkpoint's record of where the state was computed and of the neighbour search's choice."""
        return {"backend": self.backend.name, "dtype": str(self.backend.dtype),
                "search_settings": self.backend.search_settings(self.solver.workspace)}

    def advance(self, steps: int) -> None:
        self.solver.advance(steps)
        self.backend.synchronize()

    def stop_at(self, stop_time: float) -> None:
        self.solver.stop_at(stop_time)

    def steps_to(self, stop_time: float) -> int:
        return self.solver.steps_to(stop_time)

    def refresh_fields(self) -> None:
        self.solver.refresh_fields()

    def start_interval(self, resume: Checkpoint | None, plan: RunPlan) -> None:
        _start_interval(self.solver, resume, plan)

    def resumable_now(self) -> bool:
        return self.solver.resumable_now()

    def submit_frame(self, writer: FrameWriter, number: int) -> ParticleState:
        """Frame ``number`` handed to ``writer``; the host state it lands in (see FrameWriter.submit_download)."""
        return self.solver.with_boundary_state(writer.submit_download(self.backend, self.solver.state, number))

    def host_state(self) -> ParticleState:
        return self.solver.host_state()

    def probe_state(self) -> ParticleState:
        """The state the probes read: the device's own arrays."""
        return self.solver.state

    def probe_sums(self, groups):
        """The instruments' kernel sums at ``groups`` on the backend (Backend.point_sums), not waited for."""
        s = self.solver
        return s.backend.point_sums(groups, s.state, s.params, s.workspace)

    def check_health(self, kept: str, since_step: int | None) -> None:
        with np.errstate(over="ignore", invalid="ignore"):  # a blown-up state overflows in its squares
            _check_health(self.solver.diagnostics(), self.solver, kept, since_step)

    def diagnostics(self) -> dict:
        return self.solver.diagnostics()

    def report(self) -> dict:
        # What the backend records of its last steps (the GPU backend: its neighbour grid, the pair list's
        # overflow, how often it built its cell table).
        return self.backend.report(self.solver.state, self.solver.workspace)

    def finish(self) -> None:
        """Nothing to release: the solver's arrays go with it."""


def run_case(case: Case, backend, out_dir: Path, steps: int | None = None, t_end: float | None = None,
             progress: bool = True, resume: Checkpoint | None = None, stop: StopRequest | None = None) -> dict:
    """Run ``case`` on ``backend``, writing into ``out_dir``; returns the summary (also summary.json).

    ``resume`` is a checkpoint to continue from (``out_dir`` is then its run folder): the series index is cut
    back to the checkpoint's frames and continued, and the run ends at the checkpoint's total step count
    unless ``steps``/``t_end`` (counted from the start of the run) say otherwise. ``stop`` is the stop request
    the loop watches (by default one wired to SIGINT and SIGTERM).

    Raises :class:`RunInterrupted` after a stop request and :class:`SimulationDiverged` after a blow-up,
    both once the frames, a checkpoint and summary.json are written.
    """
    # Everything that can be refused is checked before the output folder is touched.
    start = start_of_run(case, out_dir, steps, t_end, resume)
    grid = Grid.for_domain(case.domain.min, case.domain.max, case.fluid.support_radius)
    notes = backend.fit_memory(start.host.count, grid, start.boundary.count if start.boundary is not None else 0,
                               Parameters.from_case(case))

    def make_stepping() -> DeviceStepping:
        return DeviceStepping(Solver(case, backend, state=start.host, terrain=start.terrain,
                                     boundary=start.boundary), notes)

    return run_stepping(case, make_stepping, out_dir, start, progress=progress, resume=resume, stop=stop)


def run_stepping(case: Case, make_stepping, out_dir: Path, start: RunStart, progress: bool = True,
                 resume: Checkpoint | None = None, stop: StopRequest | None = None) -> dict:
    """The run loop, for any stepping (:class:`DeviceStepping`, or a decomposed run's on its rank 0): prepare
    the folder, then ``make_stepping()``, then step, writing frames, probes, checkpoints and the summary
    (run_case's docstring). Every file of the run is written here, on this process alone."""
    plan, digest, case_dir = start.plan, start.digest, start.case_dir
    out_dir = prepare_output_folder(out_dir)
    if resume is None:
        _start_fresh_folder(case, out_dir)
    stepping = make_stepping()
    try:
        return _run_loop(case, stepping, out_dir, plan, digest, case_dir, start.terrain, progress, resume, stop)
    finally:
        stepping.finish()


def _run_loop(case, stepping, out_dir, plan, digest, case_dir, terrain, progress, resume, stop) -> dict:
    if terrain is not None:
        from .terrain import write_terrain_vts

        try:
            write_terrain_vts(terrain, out_dir / TERRAIN_NAME)
        except OSError as error:
            raise OutputError(f"cannot write {out_dir / TERRAIN_NAME}: {error.strerror or error}") from None
    if case.obstacles:
        from .obstacles import write_obstacles_surface

        try:
            write_obstacles_surface(case, out_dir / OBSTACLES_NAME)
        except OSError as error:
            raise OutputError(f"cannot write {out_dir / OBSTACLES_NAME}: {error.strerror or error}") from None

    writer = FrameWriter(out_dir, case.output.fields, frames=list(resume.frames) if resume else [])
    record = _Progress(frames_counted=len(writer.frames))
    probes = ProbeRecorder(case, out_dir, stepping.params)
    try:
        probes.start(resume.step if resume is not None else None)  # a resumed run cuts rows after its step
    except OSError as error:
        raise OutputError(f"cannot write {probes.path}: {error.strerror or error}") from None
    if resume is not None:
        record.last_good, record.last_good_frames = resume.state, len(resume.frames)
        record.checkpoint_step = resume.step
    start_step = stepping.state.step
    summary = {
        "case": case.case.name,
        "case_file": str(case.source) if case.source else None,
        **stepping.summary_fields(),
        "dt": case.time.dt,
        "total_steps": plan.total_steps if not plan.timed else None,
        "end_time": plan.end_time if plan.timed else plan.total_steps * case.time.dt,
        "resumed_from_step": start_step if resume is not None else None,
        "status": "running",
    }
    every = case.output.checkpoint_every

    def checkpoint(host_state: ParticleState, frames_counted: int) -> None:
        probes.flush(writer.later)  # the probe rows before a checkpoint land before it
        writer.checkpoint(Checkpoint(
            state=host_state, frames=tuple(writer.frames[:frames_counted]), total_steps=plan.total_steps,
            steps_per_frame=plan.steps_per_frame, case_sha256=digest, case_dir=case_dir,
            end_time=plan.end_time, frame_interval=plan.frame_interval, **stepping.checkpoint_fields()))
        record.checkpoint_step = host_state.step

    def record_probes(frame: bool = False) -> None:
        if probes.due(stepping.state.step, frame):
            probes.record(stepping.probe_state(), stepping.probe_sums)

    def write_regular_frame() -> None:
        record_probes(frame=True)
        number = record.frames_counted
        # The host state's arrays are for the work queued after the frame on the writer's thread (the
        # checkpoint), its step and time for everyone.
        host_state = stepping.submit_frame(writer, number)
        probes.flush(writer.later)
        record.frames_counted += 1
        record.last_good, record.last_good_frames = host_state, record.frames_counted
        if (number > 0 and number % every == 0) or plan.finished(host_state):
            checkpoint(host_state, record.frames_counted)

    def check_health() -> None:
        kept, since = "the last good frame is kept", None
        if record.last_good is not None:
            since = record.last_good.step
            kept = f"a checkpoint of the state at step {since} (t = {record.last_good.time:.6g} s)"
            if record.last_good_frames:
                name, when = writer.frames[record.last_good_frames - 1]
                kept = f"the last good frame {name} (t = {when:.6g} s) and " + kept
            kept += f" are kept in {out_dir}"
        stepping.check_health(kept, since)

    stop = stop if stop is not None else StopRequest()

    def stopping() -> bool:
        """A stop is requested and may happen now: where a resumed run would take the same next step as this
        one (``Backend.resumable_now``; on the GPU backend at most a few steps after the request)."""
        return stop.requested and stepping.resumable_now()

    bar = _progress_bar(plan, stepping.state, progress)
    pacer = Pacer()
    stepping_seconds = 0.0
    wall_start = time.perf_counter()
    ending_error = False
    try:
        with stop:
            writer.start()
            resumed_from = resume
            if resume is None:
                stepping.refresh_fields()
                write_regular_frame()
            while not plan.finished(stepping.state) and not stopping():
                frame = _next_frame(plan, stepping)
                stepping.start_interval(resumed_from, plan)
                resumed_from = None  # taken up: from here on the backend chooses at every frame
                while not frame.reached() and not plan.finished(stepping.state) and not stopping():
                    piece = 1 if stop.requested else pacer.piece(frame.steps_left())
                    if plan.timed and plan.total_steps:
                        piece = min(piece, plan.total_steps - stepping.state.step)
                    piece = probes.limit(stepping.state.step, piece)
                    started = time.perf_counter()
                    before = (stepping.state.step, stepping.state.time)
                    stepping.advance(piece)
                    seconds = time.perf_counter() - started
                    pacer.record(max(stepping.state.step - before[0], 1), seconds)
                    stepping_seconds += seconds
                    if bar is not None:
                        bar.update(stepping.state.time - before[1] if plan.timed
                                   else stepping.state.step - before[0])
                        done = stepping.state.step - start_step
                        bar.set_postfix_str(f"t={stepping.state.time:.4f} s, "
                                            f"{done / max(stepping_seconds, 1e-12):.1f} it/s")
                    record_probes()
                check_health()
                if frame.reached() or plan.finished(stepping.state):
                    write_regular_frame()
            if stop.requested and not plan.finished(stepping.state):
                _stop_with_final_frame(stepping, writer, record, checkpoint, stop, out_dir)
        summary["status"] = "completed"
    except SimulationDiverged as error:
        summary.update(status="diverged", error=str(error))
        ending_error = True
        _keep_last_good(record, checkpoint)
        raise
    except RunInterrupted as error:
        summary.update(status="interrupted", error=str(error))
        ending_error = True
        raise
    except KeyboardInterrupt:
        message = (f"stopped at once by a second Ctrl-C at step {stepping.state.step}; the frames and the "
                   f"checkpoint written before it are kept in {out_dir}")
        summary.update(status="interrupted", error=message)
        ending_error = True
        raise RunInterrupted(message, signal.SIGINT) from None
    except BaseException as error:
        summary["error"] = f"{type(error).__name__}: {error}"
        ending_error = True
        if not isinstance(error, SphError):
            probes.drop_pending()  # their sums wait on a device that may have failed; all are past last_good
            _keep_last_good(record, checkpoint)  # a device fault must not lose the last good state
        raise
    finally:
        if bar is not None:
            bar.close()
        try:
            writer.close()
        except Exception:
            if not ending_error:  # otherwise the error that ended the run is the one to report
                _write_summary(out_dir, summary, stepping, writer, record, start_step, stepping_seconds,
                               wall_start, status="failed")
                raise
        _write_summary(out_dir, summary, stepping, writer, record, start_step, stepping_seconds, wall_start)
    return summary


def _start_fresh_folder(case: Case, out_dir: Path) -> None:
    """Copy the case into the run folder and drop a checkpoint left by an earlier run there, so that a
    later --resume can never continue another run's state."""
    try:
        stale = checkpoint_path(out_dir)
        if stale.exists():
            stale.unlink()
        copy = out_dir / CASE_COPY
        if case.source is None or case.source.resolve() != copy.resolve():
            with atomic_path(copy) as temporary:
                Path(temporary).write_text(case_text(case), encoding="utf-8")
    except OSError as error:
        raise OutputError(f"cannot prepare the run folder {out_dir}: {error.strerror or error}") from None


def case_text(case: Case) -> str:
    """The TOML text of ``case`` as it is run, which the run folder keeps as its copy (and a resumed run reads
    back): ``case.text`` when it still describes the case (a case changed in code with dataclasses.replace
    keeps the text of the one it came from)."""
    import tomllib

    from .config import case_from_dict

    if case.text is not None:
        base = case.source.parent if case.source is not None else Path.cwd()
        try:
            if case_from_dict(tomllib.loads(case.text), base=base, source=case.source) == case:
                return case.text
        except (SphError, tomllib.TOMLDecodeError):
            pass
    raise SphError("the case was changed in code after it was loaded, so no case file describes it for the run "
                   "folder: give the changes as overrides (sph.config.load_case(path, overrides={...}))")


def _write_summary(out_dir, summary, stepping, writer, record, start_step, stepping_seconds, wall_start,
                   status: str | None = None) -> None:
    steps_done = stepping.state.step - start_step
    wall_seconds = time.perf_counter() - wall_start
    summary.update({
        "steps": stepping.state.step,
        "steps_this_run": steps_done,
        "simulated_time": stepping.state.time,
        "frames": len(writer.index.frames),
        "checkpoint_step": record.checkpoint_step,
        "wall_time_s": wall_seconds,
        "stepping_time_s": stepping_seconds,
        # Output: the main thread's waits for the writer (a full queue, starting the copies off the device,
        # the last frames at the end), and the writer thread's own time, spent beside the stepping.
        "output_wait_s": writer.wait_seconds,
        "output_wait_fraction": writer.wait_seconds / wall_seconds if wall_seconds > 0 else 0.0,
        "output_write_s": writer.write_seconds,
        "iterations_per_second": steps_done / stepping_seconds if stepping_seconds > 0 else None,
    })
    if status is not None:
        summary["status"] = status
    if summary["status"] == "running":
        summary["status"] = "failed"
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            summary["diagnostics"] = stepping.diagnostics()
    except Exception:  # a broken device must not hide the original error
        summary["diagnostics"] = None
    try:
        summary.update(stepping.report())
    except Exception:  # a broken device must not hide the original error
        pass
    try:
        write_json_atomic(out_dir / SUMMARY_NAME, summary)
    except OSError:
        pass  # a disk refusing the summary must not hide the error that ended the run


def _keep_last_good(record: _Progress, checkpoint) -> None:
    """Checkpoint the last good state unless the last checkpoint already is that state."""
    if record.last_good is not None and record.checkpoint_step != record.last_good.step:
        try:
            checkpoint(record.last_good, record.last_good_frames)
        except SphError:
            pass  # the writer already failed; its error is reported at close


def _start_interval(solver: Solver, resume: Checkpoint | None, plan: RunPlan) -> None:
    """The start of a frame interval: a resume point, where the backend may fit its neighbour search to the
    flow (``Solver.start_interval``). A run resumed between two frames (after a stop, or at the end of a run
    it extends) instead takes up the choice its checkpoint records, which the uninterrupted run made at the
    frame before; so both step the same way. (A checkpoint that records none chooses from its state.)"""
    between_frames = False
    if resume is not None:
        if plan.timed:  # at a frame, the state's time is the last kept frame's
            between_frames = not resume.frames or solver.state.time != resume.frames[-1][1]
        else:
            between_frames = solver.state.step % plan.steps_per_frame != 0
    if resume is not None and resume.search_settings and between_frames:
        try:
            solver.backend.restore_search_settings(solver.workspace, resume.search_settings)
        except ValueError as error:
            raise CheckpointError(f"the checkpoint's search settings {resume.search_settings} do not suit the "
                                  f"{solver.backend.name} backend: {error}") from None
    else:
        solver.start_interval()


def _stop_with_final_frame(stepping, writer, record: _Progress, checkpoint, stop: StopRequest, out_dir) -> None:
    """After a stop request: a final frame of the current state (unless it was just written) and a
    checkpoint, then :class:`RunInterrupted`.

    A final frame between two regular frames is an extra frame: the checkpoint does not count it, so a
    resumed run cuts it from the index and overwrites its file with the next regular frame, and the
    resumed series equals the uninterrupted one.
    """
    state = stepping.state
    if record.last_good is None or record.last_good.step != state.step:
        host_state = stepping.host_state()
        writer.submit(host_state, record.frames_counted)  # the extra frame
        checkpoint(host_state, record.frames_counted)
    elif record.checkpoint_step != state.step:
        checkpoint(record.last_good, record.last_good_frames)
    raise RunInterrupted(
        f"stopped by {stop.signal_name} at step {state.step} (t = {state.time:.6g} s); wrote the last frame "
        f"and a checkpoint in {out_dir}; continue with: sph run --resume {out_dir}", stop.signal_number)


def _check_health(diagnostics: dict, solver: Solver, kept: str = "the last good frame is kept",
                  since_step: int | None = None) -> None:
    """Stop with a diagnosis (:func:`raise_if_unhealthy`) when the solver's state is no longer a simulation of
    a fluid: the counts of ``diagnostics`` (``Solver.diagnostics``), the particles faster than R / dt counted
    on the device where the fastest is, and the backend's search overrun (Backend.search_overrun)."""
    params = solver.params
    drifted = solver.backend.search_overrun(solver.workspace)
    limit = params.support_radius / (solver.last_dt or params.dt)  # m/s: the last step's (the adaptive one's)
    too_fast = 0
    vmax = diagnostics["max_speed"]
    if not (math.isfinite(vmax) and vmax <= limit):
        xp, v = solver.backend.xp, solver.state.velocity
        speed2 = xp.sum(v * v, axis=1)
        too_fast = int(solver.backend.to_numpy(xp.sum(~(speed2 <= limit * limit) & xp.all(xp.isfinite(v), axis=1))))
    raise_if_unhealthy(diagnostics, too_fast, bool(drifted), limit, params.support_radius, solver.state.step,
                       solver.state.time, solver.state.count, kept, since_step)


def raise_if_unhealthy(diagnostics: dict, too_fast: int, drifted: bool, limit: float, support_radius: float,
                       step: int, time: float, count: int, kept: str = "the last good frame is kept",
                       since_step: int | None = None) -> None:
    """Raise :class:`SimulationDiverged` with a diagnosis when the state is no longer a simulation of a fluid.

    Four signs, any one enough: a non-finite position, velocity or density (``diagnostics["non_finite"]``); a
    particle outside the domain box (``"out_of_domain"``); ``too_fast`` particles that move farther than the
    support radius R in one step (|v| dt > R, ``limit`` = R / dt in m/s), which the method cannot represent
    (it would skip its own neighbourhood) and which, with the walls clamping positions, is how an explosion
    shows while the numbers are still finite; on a backend that keeps its cell table for some steps, particles
    that moved farther than its search follows (``drifted``). ``count`` particles at ``step``, ``time`` s;
    ``kept`` says what stays on disk; ``since_step`` is the step of the last state known to be good.
    """
    bad, out, vmax = diagnostics["non_finite"], diagnostics["out_of_domain"], diagnostics["max_speed"]
    if not (bad or out or too_fast or drifted):
        return
    what = []
    if bad:
        what.append(f"{bad} of {count} particles with non-finite position, velocity or density")
    if out:
        what.append(f"{out} of {count} particles outside the domain box")
    if too_fast:
        what.append(f"{too_fast} of {count} particles faster than support_radius / dt = {limit:.3g} m/s "
                    f"(max speed {vmax:.3g} m/s)")
    if drifted:
        what.append(f"particles that moved more than the support radius {support_radius:g} m in the "
                    "steps since the cell table was built")
    when = f"between step {since_step} and step {step}" if since_step is not None else f"by step {step}"
    raise SimulationDiverged(
        f"the simulation blew up {when} (t = {time:.6g} s): " + " and ".join(what)
        + f"; {kept}. A smaller time step or a larger stiffness usually helps")


@dataclass
class _FrameTarget:
    """Where the next regular frame is: a step (fixed dt) or a time the adaptive steps land on."""

    stepping: DeviceStepping   # or any stepping with its state, steps_to and stop_at
    step: int | None = None
    time: float | None = None

    def reached(self) -> bool:
        if self.time is not None:
            return self.stepping.state.time >= self.time
        return self.stepping.state.step >= self.step

    def steps_left(self) -> int:
        """Steps to the frame: exact with a fixed dt, an estimate from the last dt with the adaptive one."""
        if self.time is not None:
            return self.stepping.steps_to(self.time)
        return self.step - self.stepping.state.step


def _next_frame(plan: RunPlan, stepping) -> _FrameTarget:
    """The next regular frame after the current state; with the adaptive step the steps are set to land on its
    time."""
    if plan.timed:
        target = plan.frame_time_after(stepping.state.time)
        stepping.stop_at(target)
        return _FrameTarget(stepping, time=target)
    return _FrameTarget(stepping, step=plan.next_frame_step(stepping.state.step))


def _progress_bar(plan: RunPlan, state, enabled: bool):
    """A progress bar in steps, or in simulated seconds for a plan in time."""
    if not enabled:
        return None
    from tqdm import tqdm

    if plan.timed:
        return tqdm(total=plan.end_time, initial=state.time, unit="s", dynamic_ncols=True, mininterval=0.5,
                    bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} s simulated [{elapsed}<{remaining}{postfix}]")
    return tqdm(total=plan.total_steps, initial=state.step, unit="step", dynamic_ncols=True, mininterval=0.5)


# --------------------------------------------------------------------------------------------------------
# Resuming.


def load_resume(run_dir: str | Path) -> tuple[Case, Checkpoint]:
    """The case and checkpoint of a run folder, checked against each other.

    The case is the run folder's copy (``case.toml``); relative paths in it (terrain images) resolve against
    the folder of the original case file, recorded in the checkpoint.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"cannot resume {run_dir}: no such run folder")
    path = checkpoint_path(run_dir)
    if not path.is_file():
        raise CheckpointError(
            f"cannot resume {run_dir}: it holds no checkpoint ({path.name}); a run writes one every "
            "output.checkpoint_every frames, on Ctrl-C/SIGTERM and at the end. Start the case again instead")
    checkpoint = read_checkpoint(path)
    copy = run_dir / CASE_COPY
    if not copy.is_file():
        raise CheckpointError(f"cannot resume {run_dir}: its copy of the case ({CASE_COPY}) is missing")
    if case_digest(copy.read_bytes()) != checkpoint.case_sha256:
        raise CheckpointError(
            f"cannot resume {run_dir}: {CASE_COPY} differs from the case the run was started with "
            "(the checkpoint records its SHA-256); restore it, or start a new run with the changed case")
    base = Path(checkpoint.case_dir) if checkpoint.case_dir else run_dir
    case = load_case(copy, base=base)
    planned = RunPlan.for_case(case)
    if checkpoint.state.count == 0 or checkpoint.steps_per_frame != planned.steps_per_frame or (
            checkpoint.frame_interval != planned.frame_interval):
        raise CheckpointError(f"cannot resume {run_dir}: the checkpoint does not belong to its {CASE_COPY}")
    return case, checkpoint


# --------------------------------------------------------------------------------------------------------
# Text for the terminal.


def summary_text(summary: dict) -> str:
    d = summary.get("diagnostics") or {}
    rate = summary.get("iterations_per_second")
    lines = [
        f"{summary['case']}: {summary['particles']} particles, {summary['steps']} steps, "
        f"t = {summary['simulated_time']:.4g} s on {summary['device']} ({summary['backend']}, {summary['dtype']})",
        f"  {rate:.1f} iterations/s; wall time {summary['wall_time_s']:.2f} s; {summary['frames']} frames"
        if rate else f"  wall time {summary['wall_time_s']:.2f} s",
    ]
    if summary.get("output_wait_s") is not None:
        share = 100 * summary["output_wait_fraction"]
        lines.append(f"  waited {summary['output_wait_s']:.2f} s for output ({share:.1f} % of the wall time); "
                     f"writing took {summary['output_write_s']:.2f} s beside the stepping")
    if summary.get("resumed_from_step") is not None:
        lines.append(f"  resumed from step {summary['resumed_from_step']}")
    lines.extend(f"  note: {note}" for note in summary.get("notes") or ())
    schedules = summary.get("steps_by_table_schedule")
    if schedules and len(schedules) > 1:  # the GPU's cell table kept in slow flows, built every step in fast
        lines.append("  cell table " + ", ".join(f"{how} for {steps} steps" for how, steps in schedules.items()))
    if d:
        lines.append(f"  density {d['min_density']:.1f}..{d['max_density']:.1f} kg/m^3, kinetic energy "
                     f"{d['kinetic_energy']:.4g} J, out of domain {d['out_of_domain']}")
    return "\n".join(lines)


def dump(summary: dict) -> str:
    return json.dumps(summary, indent=2)


def default_out_dir(case: Case) -> Path:
    """runs/<case name> (or $SPH_RUNS/<case name>); the name must be one plain folder name, so that a case
    file cannot direct its output elsewhere (``../..``, ``/etc``)."""
    name = case.case.name
    if name in ("", ".", "..") or any(c in name for c in "/\\\0") or name != name.strip():
        raise SphError(f"'case.name' = {name!r} cannot name an output folder (it must be one plain folder "
                       "name); rename the case or give --out")
    return Path(os.environ.get("SPH_RUNS", "runs")) / name
