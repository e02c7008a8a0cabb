"""``sph run CASE --ranks N`` and ``sph run CASE --gpus N``: a decomposed run driven by the run loop of
sph/run.py, whose files only rank 0 writes.

- ``--ranks N``: N simulated ranks in this process on the NumPy reference (float64) through
  :class:`LocalTransport`: the decomposed run as CI tests it, without GPUs.
- ``--gpus N``: one process per GPU over NCCL (:class:`sph.parallel.nccl.NcclTransport`). Started from a
  shell, this process is rank 0 on GPU 0 and starts ranks 1..N-1 with ``multiprocessing``'s spawn method,
  handing each the NCCL unique id and the case as arguments. Under ``mpirun``/``srun`` every process is
  started by the launcher: the rank and size come from the environment (:func:`rank_from_environment`), each
  process uses the GPU of its rank on the host, and rank 0 hands out the unique id through a file in the
  output folder (:func:`share_unique_id`).

How the ranks keep in step. Rank 0 runs the run loop (:func:`sph.run.run_stepping`) with a
:class:`DecomposedStepping`; every collective it takes (steps, the refresh of frame 0, a gather for a frame,
a checkpoint or the probes, the totals of a health check, the counts of the summary, the end) it first orders
with one all-reduce of three integers (order, argument, signal), which the other ranks, in :func:`follow`,
answer with the signal they were sent (SIGTERM; they ignore SIGINT, which rank 0 handles for the run). A
signal on any rank thus reaches rank 0 at its next order, and every rank stops after the same step, the one
after which rank 0 writes its final frame and checkpoint. With :class:`LocalTransport` every rank is in this
process and no order is sent.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from enum import IntEnum
from pathlib import Path

import numpy as np

from sph.config import Case
from sph.errors import BackendUnavailable, SphError
from sph.io.atomic import atomic_path
from sph.model import ParticleState
from sph.run import RunStart, StopRequest, raise_if_unhealthy, run_stepping, start_of_run
from sph.solver import diagnostics as state_diagnostics

from .solver import DecomposedSolver, check_supported
from .transport import LocalTransport, Transport

UNIQUE_ID_NAME = ".nccl-unique-id"   # the unique id's file in the output folder, under mpirun/srun
UNIQUE_ID_WAIT_S = 300.0             # how long the other ranks wait for it
FOLLOWERS_EXIT_S = 20.0              # how long rank 0 waits for the ranks it started to exit after the run

# (rank, size) variables of the launchers MPI users know: Open MPI, MPICH/Intel MPI (PMI), Slurm.
RANK_VARIABLES = (("OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE"), ("PMI_RANK", "PMI_SIZE"),
                  ("SLURM_PROCID", "SLURM_NTASKS"))


def rank_count(value, option: str) -> int:
    """``value`` of ``--ranks``/``--gpus`` as a whole number >= 1, else one SphError."""
    try:
        number = int(value)
        whole = str(value).strip().lstrip("+").isdigit() if isinstance(value, str) else number == value
    except (TypeError, ValueError):
        number, whole = 0, False
    if not whole or number < 1:
        raise SphError(f"{option} {value}: expected a whole number of ranks, 1 or more")
    return number


# --------------------------------------------------------------------------------------------------------
# The orders rank 0 gives.


class Order(IntEnum):
    ADVANCE = 1    # argument: the steps
    REFRESH = 2    # density, pressure and acceleration of the current positions (frame 0)
    GATHER = 3     # the whole state to rank 0
    TOTALS = 4     # diagnostics and health counts, all-reduced
    COUNTS = 5     # the particles of each rank, for the summary
    FINISH = 6


def _exchange_order(transport: Transport, order: int, argument: int, signal_number: int) -> tuple[int, int, int]:
    """One all-reduce (max) of (order, argument, signal): rank 0 gives the first two, the others 0; each gives
    the signal it was sent (0: none). Every rank gets rank 0's order and the highest signal."""
    values = np.asarray([order, argument, signal_number], dtype=np.int64)
    reduced = transport.allreduce([values for _ in transport.ranks], "max")[0]
    return int(reduced[0]), int(reduced[1]), int(reduced[2])


class _Clock:
    """The run loop's view of a decomposed state: its step, time (s) and particle count (all ranks)."""

    def __init__(self, solver: DecomposedSolver, count: int):
        self._solver, self.count = solver, count

    @property
    def step(self) -> int:
        return self._solver.step_count

    @property
    def time(self) -> float:
        return self._solver.time


class DecomposedStepping:
    """The stepping the run loop (sph/run.py) drives on rank 0 for a :class:`DecomposedSolver` (the methods of
    ``sph.run.DeviceStepping``). ``stop`` is the run's stop request, which a signal reported by another rank
    sets too."""

    def __init__(self, solver: DecomposedSolver, stop: StopRequest, notes: list[str] | None = None):
        if 0 not in solver.transport.ranks:
            raise ValueError("the run loop runs on the process that drives rank 0")
        self.solver, self.stop, self.notes = solver, stop, list(notes or ())
        self.params = solver.params
        self._ordering = len(solver.transport.ranks) < solver.transport.size   # other processes follow
        self._finished = False
        self.state = _Clock(solver, int(self._order_counts().sum()))

    def _order(self, order: Order, argument: int = 0) -> None:
        if not self._ordering:
            return
        _, _, signal_number = _exchange_order(self.solver.transport, order, argument, 0)
        if signal_number:
            self.stop.request(signal_number)

    def _order_counts(self) -> np.ndarray:
        self._order(Order.COUNTS)
        return rank_counts(self.solver)

    # --- what the run loop asks ---------------------------------------------------------------------------

    def summary_fields(self) -> dict:
        backend = self.solver.backends[0]
        return {"backend": backend.name, "dtype": str(backend.dtype), "device": backend.device_name(),
                "particles": self.state.count, "ranks": self.solver.transport.size,
                "backend_options": backend.options(), "notes": self.notes}

    def checkpoint_fields(self) -> dict:
        # The whole state in id order, resumable on any number of ranks; no neighbour-search choice is kept.
        backend = self.solver.backends[0]
        return {"backend": backend.name, "dtype": str(backend.dtype), "search_settings": {}}

    def advance(self, steps: int) -> None:
        self._order(Order.ADVANCE, steps)
        self.solver.advance(steps)
        for backend in self.solver.backends:
            backend.synchronize()

    def stop_at(self, stop_time: float) -> None:
        """Nothing to set: a decomposed run has a fixed dt (check_supported)."""

    def steps_to(self, stop_time: float) -> int:
        return max(0, round(stop_time / self.params.dt) - self.state.step)

    def refresh_fields(self) -> None:
        self._order(Order.REFRESH)
        self.solver.refresh_fields()

    def start_interval(self, resume, plan) -> None:
        """Nothing to choose: the ranks' backends search their neighbours afresh every step."""

    def resumable_now(self) -> bool:
        return True

    def host_state(self) -> ParticleState:
        self._order(Order.GATHER)
        return self.solver.gather_state()

    def submit_frame(self, writer, number: int) -> ParticleState:
        host = self.host_state()
        writer.submit(host, number)
        return host

    def probe_state(self) -> ParticleState:
        return self.host_state()   # the probes sum in id order on the host: it reads as a plain CPU run's

    probe_sums = None  # the probes sum on the host, from probe_state (sph/probes.py ProbeRecorder.record)

    def check_health(self, kept: str, since_step: int | None) -> None:
        totals = self._totals()
        raise_if_unhealthy(totals, totals["too_fast"], totals["drifted"], self._speed_limit(),
                           self.params.support_radius, self.state.step, self.state.time, self.state.count,
                           kept, since_step)

    def diagnostics(self) -> dict:
        totals = self._totals()
        return {key: value for key, value in totals.items() if key not in ("too_fast", "drifted")}

    def report(self) -> dict:
        counts = self._order_counts()
        slabs = self.solver.slabs
        return {"slab_axis": "xyz"[slabs.axis], "slab_faces": list(slabs.faces),
                "particles_per_rank": [int(n) for n in counts], "particles_migrated": self.solver.migrated,
                "rebalances": self.solver.rebalances}

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            self._order(Order.FINISH)

    def _speed_limit(self) -> float:
        return self.params.support_radius / self.params.dt

    def _totals(self) -> dict:
        self._order(Order.TOTALS)
        return rank_totals(self.solver, self._speed_limit())


def follow(solver: DecomposedSolver, stop: StopRequest) -> None:
    """A rank other than 0: take rank 0's orders (:class:`Order`) until it finishes, answering each with the
    signal this process was sent, if any."""
    with stop:
        while True:
            order, argument, _ = _exchange_order(solver.transport, 0, 0, stop.signal_number or 0)
            if order == Order.ADVANCE:
                solver.advance(argument)
            elif order == Order.REFRESH:
                solver.refresh_fields()
            elif order == Order.GATHER:
                solver.gather_state()
            elif order == Order.TOTALS:
                rank_totals(solver, solver.params.support_radius / solver.params.dt)
            elif order == Order.COUNTS:
                rank_counts(solver)
            elif order == Order.FINISH:
                return
            else:
                raise RuntimeError(f"rank {solver.transport.ranks[0]} got an unknown order {order}")


class FollowerStop(StopRequest):
    """A follower's stop request: SIGTERM only (SIGINT is ignored; rank 0 takes it for the whole run)."""

    SIGNALS = (signal.SIGTERM,)


# --------------------------------------------------------------------------------------------------------
# What DecomposedSolver is asked for beyond its step, over its public attributes.


def rank_counts(solver: DecomposedSolver) -> np.ndarray:
    """(N,) int64, the particles each rank owns, on every rank (each puts its count at its place; a sum)."""
    transport = solver.transport
    places = []
    for rank, count in zip(transport.ranks, solver.counts()):
        place = np.zeros(transport.size, dtype=np.int64)
        place[rank] = count
        places.append(place)
    return np.asarray(transport.allreduce(places, "sum")[0])


def rank_totals(solver: DecomposedSolver, speed_limit: float) -> dict:
    """The diagnostics of ``sph.solver.diagnostics`` over all ranks (sums summed, extremes of the extremes),
    with the health check's counts: ``too_fast``, the particles faster than ``speed_limit`` (m/s, R / dt), and
    ``drifted``, whether any rank's backend reports a search overrun. Two all-reduces (sums, maxima)."""
    transport, params = solver.transport, solver.params
    sums, maxima = [], []
    for backend, state, workspace in zip(solver.backends, solver.owned, solver.workspaces):
        local = np.zeros(8)          # kinetic, px, py, pz, non-finite, outside, too fast, overrun
        extremes = np.full(3, -np.inf)   # -min density, max density, max speed
        if state.count:
            with np.errstate(over="ignore", invalid="ignore"):
                d = state_diagnostics(state, params, backend)
                xp, v = backend.xp, state.velocity
                speed2 = xp.sum(v * v, axis=1)
                too_fast = backend.to_numpy(xp.sum(~(speed2 <= speed_limit ** 2) & xp.all(xp.isfinite(v), axis=1)))
            local[:7] = [d["kinetic_energy"], *d["momentum"], d["non_finite"], d["out_of_domain"], float(too_fast)]
            extremes[:] = [-d["min_density"], d["max_density"], d["max_speed"]]
        local[7] = float(bool(backend.search_overrun(workspace)))
        sums.append(local)
        maxima.append(extremes)
    total = transport.allreduce(sums, "sum")[0]
    extreme = transport.allreduce(maxima, "max")[0]
    count = int(rank_counts(solver).sum())
    return {
        "particles": count,
        "total_mass": count * params.particle_mass,
        "kinetic_energy": float(total[0]),
        "momentum": [float(total[1]), float(total[2]), float(total[3])],
        "min_density": float(-extreme[0]),
        "max_density": float(extreme[1]),
        "max_speed": float(extreme[2]),
        "non_finite": int(total[4]),
        "out_of_domain": int(total[5]),
        "too_fast": int(total[6]),
        "drifted": bool(total[7]),
    }


# --------------------------------------------------------------------------------------------------------
# The runs.


def run_on_ranks(case: Case, ranks: int, out_dir: Path, steps: int | None = None, t_end: float | None = None,
                 progress: bool = True, resume=None, stop: StopRequest | None = None, **solver_options) -> dict:
    """``sph run --ranks N``: the case on ``ranks`` simulated ranks in this process (NumPy reference, float64,
    :class:`LocalTransport`), written as a plain run is; returns the summary. ``solver_options`` go to
    DecomposedSolver (rebalance_every, imbalance_threshold)."""
    from backends.numpy_ref import NumpyBackend

    ranks = rank_count(ranks, "--ranks")
    start = _checked_start(case, out_dir, steps, t_end, resume)
    stop = stop if stop is not None else StopRequest()

    def make_stepping() -> DecomposedStepping:
        solver = DecomposedSolver(case, transport=LocalTransport(ranks), make_backend=lambda: NumpyBackend("float64"),
                                  state=start.host, terrain=start.terrain, **solver_options)
        return DecomposedStepping(solver, stop)

    return run_stepping(case, make_stepping, out_dir, start, progress=progress, resume=resume, stop=stop)


def _checked_start(case: Case, out_dir: Path, steps, t_end, resume) -> RunStart:
    from sph.model import Parameters

    check_supported(Parameters.from_case(case))
    return start_of_run(case, out_dir, steps, t_end, resume)


def gpu_count() -> int:
    """The GPUs CuPy sees (0 without CuPy or a working driver)."""
    try:
        import cupy

        return int(cupy.cuda.runtime.getDeviceCount())
    except Exception:   # no CuPy, no driver, no device: all mean no GPU here
        return 0


def rank_from_environment() -> tuple[int, int] | None:
    """(rank, size) set by mpirun (Open MPI), an MPICH/Intel MPI launcher (PMI) or srun (Slurm), else None."""
    for rank_name, size_name in RANK_VARIABLES:
        if rank_name in os.environ and size_name in os.environ:
            try:
                return int(os.environ[rank_name]), int(os.environ[size_name])
            except ValueError:
                raise SphError(f"{rank_name}={os.environ[rank_name]!r}, {size_name}={os.environ[size_name]!r}: "
                               "not whole numbers") from None
    return None


def local_rank() -> int | None:
    """The process's rank among those on this host, where the launcher says it."""
    for name in ("OMPI_COMM_WORLD_LOCAL_RANK", "MPI_LOCALRANKID", "SLURM_LOCALID"):
        if name in os.environ:
            return int(os.environ[name])
    return None


def run_on_gpus(case: Case, gpus: int | None, out_dir: Path, dtype: str | None = None, steps: int | None = None,
                t_end: float | None = None, progress: bool = True, resume=None,
                stop: StopRequest | None = None) -> dict | None:
    """``sph run --gpus N``: one process per GPU over NCCL. Returns rank 0's summary (None on another rank
    under mpirun/srun). ``gpus`` may be None under mpirun/srun (the launcher's size)."""
    launched = rank_from_environment()
    if gpus is not None:
        gpus = rank_count(gpus, "--gpus")
    if launched is not None:
        rank, size = launched
        if gpus is not None and gpus != size:
            raise SphError(f"--gpus {gpus}, but the launcher started {size} processes: give --gpus {size} or "
                           "leave it out")
        gpus = size
    elif gpus is None:
        raise SphError("give the number of GPUs (--gpus N), or start sph under mpirun/srun")
    else:
        rank = 0
    device = local_rank() if launched is not None and local_rank() is not None else rank
    _check_gpus(gpus, device)
    from sph.model import Parameters

    check_supported(Parameters.from_case(case))
    from .nccl import NcclTransport, new_unique_id

    import cupy

    cupy.cuda.Device(device).use()   # before anything is allocated on the GPU
    dtype = dtype or "float32"
    if rank != 0:
        unique_id = share_unique_id(out_dir, None)
        _follow_on_gpu(case, gpus, rank, unique_id, dtype)
        return None
    start = start_of_run(case, out_dir, steps, t_end, resume)
    unique_id = new_unique_id()
    children = []
    if launched is None:
        context = multiprocessing.get_context("spawn")
        children = [context.Process(target=_spawned_rank, args=(case, gpus, r, unique_id, dtype),
                                    name=f"sph rank {r}") for r in range(1, gpus)]
        for child in children:
            child.start()
    else:
        share_unique_id(out_dir, unique_id)
    stop = stop if stop is not None else StopRequest()
    try:
        transport = NcclTransport(gpus, 0, unique_id)

        def make_stepping() -> DecomposedStepping:
            solver = DecomposedSolver(case, transport=transport, make_backend=_gpu_backend(dtype),
                                      state=start.host, terrain=start.terrain)
            return DecomposedStepping(solver, stop)

        return run_stepping(case, make_stepping, out_dir, start, progress=progress, resume=resume, stop=stop)
    finally:
        if launched is not None:
            _remove_unique_id(out_dir)
        _reap(children)


def _check_gpus(gpus: int, device: int) -> None:
    try:
        from cupy.cuda import nccl  # noqa: F401
    except ImportError as error:
        raise BackendUnavailable(f"--gpus {gpus} needs CuPy with NCCL, which is not installed here ({error}); "
                                 "run on the CPU with --ranks N, or install cupy (docs/multi-gpu.md)") from None
    found = gpu_count()
    if found < 1 or device >= found:
        raise BackendUnavailable(f"--gpus {gpus}: this process needs GPU {device}, and CuPy sees {found} GPU"
                                 f"{'' if found == 1 else 's'} here; run on the CPU with --ranks N")
    if gpus > found and rank_from_environment() is None:
        raise BackendUnavailable(f"--gpus {gpus}: CuPy sees {found} GPU{'' if found == 1 else 's'} here; give "
                                 f"--gpus {found} or fewer")


def _gpu_backend(dtype: str):
    def make():
        from backends import get_backend

        return get_backend("cupy", dtype)
    return make


def _follow_on_gpu(case: Case, size: int, rank: int, unique_id, dtype: str) -> None:
    from .nccl import NcclTransport

    transport = NcclTransport(size, rank, unique_id)
    solver = DecomposedSolver(case, transport=transport, make_backend=_gpu_backend(dtype))
    follow(solver, FollowerStop())


def _spawned_rank(case: Case, size: int, rank: int, unique_id, dtype: str) -> None:
    """A process started by rank 0 (spawn): its GPU first, then its rank of the run."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # rank 0 takes Ctrl-C for the whole run
    import cupy

    cupy.cuda.Device(rank).use()
    try:
        _follow_on_gpu(case, size, rank, unique_id, dtype)
    except SphError as error:   # rank 0 reports the same error (the same case, checked the same way)
        print(f"sph run (rank {rank}): error: {error}", file=sys.stderr)
        sys.exit(error.exit_code)


def _reap(children) -> None:
    """Wait for the ranks this process started; stop those still running after FOLLOWERS_EXIT_S (a run that
    failed on rank 0 between two orders leaves them waiting in a collective)."""
    deadline = time.monotonic() + FOLLOWERS_EXIT_S
    for child in children:
        child.join(max(0.0, deadline - time.monotonic()))
    for child in children:
        if child.is_alive():
            child.kill()
            child.join()


# --------------------------------------------------------------------------------------------------------
# The unique id under mpirun/srun.


def unique_id_path(out_dir: Path) -> Path:
    """The file of this job's unique id in the output folder: ``.nccl-unique-id.<job>``, the job being Slurm's
    job and step, else the PMIx namespace (Open MPI), else the parent process (the launcher's daemon, the same
    for every rank on one host), so that ranks never read an earlier job's id."""
    if "SLURM_JOB_ID" in os.environ:
        job = f"{os.environ['SLURM_JOB_ID']}.{os.environ.get('SLURM_STEP_ID', '0')}"
    elif "PMIX_NAMESPACE" in os.environ:
        job = os.environ["PMIX_NAMESPACE"]
    else:
        job = str(os.getppid())
    job = "".join(c if c.isalnum() or c in "._-" else "_" for c in job)
    return Path(out_dir) / f"{UNIQUE_ID_NAME}.{job}"


def share_unique_id(out_dir: Path, unique_id):
    """Rank 0 (``unique_id`` given) writes the id to :func:`unique_id_path` (written whole, then renamed); the
    others (None) wait for the file and read it. Returns the id."""
    from .nccl import unique_id_from_text, unique_id_text

    path = unique_id_path(out_dir)
    if unique_id is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as temporary:
            Path(temporary).write_text(unique_id_text(unique_id), encoding="utf-8")
        return unique_id
    deadline = time.monotonic() + UNIQUE_ID_WAIT_S
    while not path.is_file():
        if time.monotonic() > deadline:
            raise SphError(f"rank 0 wrote no NCCL unique id to {path} within {UNIQUE_ID_WAIT_S:.0f} s; do all "
                           "ranks see the same output folder?")
        time.sleep(0.1)
    return unique_id_from_text(path.read_text(encoding="utf-8"))


def _remove_unique_id(out_dir: Path) -> None:
    try:
        unique_id_path(out_dir).unlink()
    except OSError:
        pass
