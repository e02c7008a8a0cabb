"""Pressure probes and water-height gauges: what a laboratory's sensors would read, sampled from the particles.

A case lists them as ``[[probe]]`` and ``[[gauge]]`` tables (sph/config.py: PressureProbe, HeightGauge) and says
when to read them in ``[probes] every`` (steps; by default at every output frame). ``sph run`` writes one row per
reading into the run folder's ``probes.csv`` (:class:`ProbeRecorder`), ``RunFolder.probes`` reads it back and
``sph validate probes RUN_DIR`` plots it. docs/probes.md describes the method and the file.

Both instruments are kernel sums over the fluid particles j within the support radius R of a point x, with the
case's smoothing kernel W and the particle volumes V_j = m / rho_j:

- pressure probe, the Shepard-normalised interpolation (Shepard 1968; the gauges of DualSPHysics and GPUSPH)

      P(x) = sum_j P_j W(|x - x_j|) V_j / sum_j W(|x - x_j|) V_j,

  which reproduces a constant field exactly and a linear one up to the asymmetry of the neighbourhood;
  no fluid particle within R gives NaN (an empty cell in the CSV), not 0;
- height gauge: the fluid fraction phi(x) = sum_j V_j W(|x - x_j|), about 1 inside the fluid, 1/2 on a flat free
  surface and 0 in the air, sampled along a vertical line at spacing dp/2; the surface is the highest sample with
  phi >= 1/2 (the mass-fraction criterion of DualSPHysics' height gauges), moved to where phi crosses 1/2 by
  linear interpolation to the sample above it. NaN where no sample reaches 1/2.

The sums of :func:`group_sums` are written against the array API, like sph/physics.py, so they run on the
state's own arrays (NumPy or CuPy) with no copy of the particles to the host. Each instrument first picks the
particles in its box grown by R (one pass over N), then sums over those in order of particle id in float64, so
that a reading does not depend on how a backend orders its rows. ``sph run`` asks the backend for the sums
(``Backend.point_sums``, whose default is :func:`group_sums`): the GPU backend sums at every point at once on
the device, walking its cell table (the particles in the table's order, the distances and W in the state's
float type, accumulated in double), and the recorder does not wait for them (:meth:`ProbeRecorder.record`),
since a run that reads its instruments every few steps would otherwise make the GPU wait at each reading. Either
way a resumed run writes the same digits as an uninterrupted one (it resumes the rows' order too).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import array_api_compat
import numpy as np

from .config import Case, HeightGauge, PressureProbe
from .errors import CaseError
from .io.run_folder import PROBES_NAME
from .kernels import get_kernel
from .model import Parameters, ParticleState

AXES = "xyz"
SURFACE_FRACTION = 0.5  # phi on a flat free surface: half of the kernel's support lies in the fluid
MAX_PAIRS = 1 << 20     # point-particle pairs held at once (their offsets: 24 MiB of float64)
PENDING_READINGS = 256  # readings whose sums may wait on the device before they come to the host together


# --------------------------------------------------------------------------------------------------------
# The case's probes, checked.


def vertical_axis(gravity) -> tuple[int, float]:
    """(axis, up): the axis gravity points along and the sign of "up" on it (-1 when gravity points to +axis).
    Raises ValueError unless gravity lies along exactly one axis."""
    along = [axis for axis in range(3) if gravity[axis] != 0.0]
    if len(along) != 1:
        raise ValueError("gravity must point along one axis of the domain")
    return along[0], -math.copysign(1.0, gravity[along[0]])


def horizontal_axes(vertical: int) -> tuple[int, int]:
    return tuple(axis for axis in range(3) if axis != vertical)  # type: ignore[return-value]


def gauge_range(case: Case, gauge: HeightGauge) -> tuple[float, float]:
    """(low, high) m searched on the vertical axis: the gauge's range, else the domain box's extent."""
    axis, _ = vertical_axis(case.fluid.gravity)
    if gauge.range is not None:
        return gauge.range
    return case.domain.min[axis], case.domain.max[axis]


def check_probes(case: Case) -> None:
    """One CaseError for the first probe or gauge that cannot be read: a name that is empty, repeated or would
    break the CSV header, a point outside the domain box, a gauge without a vertical (gravity along one axis),
    off the box or with an empty range."""
    lo, hi = case.domain.min, case.domain.max
    seen: dict[str, str] = {}
    for kind, entries in (("probe", case.pressure_probes), ("gauge", case.height_gauges)):
        for i, entry in enumerate(entries):
            where = f"{kind}[{i}]"
            name = entry.name
            if not name.strip() or any(c in name for c in ',"[]\n\r') or name != name.strip():
                raise CaseError(f"'{where}.name' = {name!r} cannot head a CSV column: give a non-empty name "
                                "without commas, quotes, brackets or surrounding spaces")
            if name in seen:
                raise CaseError(f"{kind} {name!r}: '{where}.name' repeats the name of '{seen[name]}'; every probe "
                                "and gauge needs its own name (they are columns of probes.csv)")
            seen[name] = where
            if kind == "probe":
                if any(not lo[a] <= entry.position[a] <= hi[a] for a in range(3)):
                    raise CaseError(f"probe {name!r}: '{where}.position' = {list(entry.position)} is outside the "
                                    f"domain box {list(lo)} .. {list(hi)}")
                continue
            try:
                axis, _ = vertical_axis(case.fluid.gravity)
            except ValueError:
                raise CaseError(f"gauge {name!r}: a height gauge measures along gravity, so 'fluid.gravity' "
                                f"must point along one axis, got {list(case.fluid.gravity)}") from None
            for k, a in enumerate(horizontal_axes(axis)):
                if not lo[a] <= entry.position[k] <= hi[a]:
                    raise CaseError(f"gauge {name!r}: '{where}.position[{k}]' ({AXES[a]} = {entry.position[k]}) "
                                    f"is outside the domain box, {lo[a]} .. {hi[a]} on {AXES[a]}")
            if entry.range is not None:
                low, high = entry.range
                if not low < high:
                    raise CaseError(f"gauge {name!r}: '{where}.range' must be [low, high] with low < high, "
                                    f"got {list(entry.range)}")
                if low < lo[axis] or high > hi[axis]:
                    raise CaseError(f"gauge {name!r}: '{where}.range' = {list(entry.range)} leaves the domain "
                                    f"box, {lo[axis]} .. {hi[axis]} on {AXES[axis]}")


# --------------------------------------------------------------------------------------------------------
# Kernel sums at points.


def _to_host(array) -> np.ndarray:
    return np.asarray(array.get() if hasattr(array, "get") else array)


def kernel_sums(points: np.ndarray, box_lo, box_hi, state: ParticleState, kernel, support_radius: float,
                mass: float, max_pairs: int = MAX_PAIRS) -> tuple[np.ndarray, np.ndarray]:
    """(phi, phi_p) at each of ``points`` (T, 3) m on the host: phi = sum_j V_j W(|x - x_j|) (dimensionless)
    and phi_p = sum_j V_j P_j W(|x - x_j|) (Pa), V_j = m / rho_j, over the fluid particles of ``state`` (any
    array namespace). Only particles inside the box [box_lo, box_hi] (m, grown by the support radius R here)
    can contribute, so the box must hold every point. They are summed in id order, ``max_pairs``
    point-particle distances at a time."""
    xp = array_api_compat.array_namespace(state.position)
    device = array_api_compat.device(state.position)
    lo = xp.asarray([v - support_radius for v in box_lo], dtype=state.position.dtype, device=device)
    hi = xp.asarray([v + support_radius for v in box_hi], dtype=state.position.dtype, device=device)
    near = xp.nonzero(xp.all((state.position >= lo) & (state.position <= hi), axis=1))[0]
    near = xp.take(near, xp.argsort(xp.take(state.id, near), stable=True))
    x = xp.astype(xp.take(state.position, near, axis=0), xp.float64)
    volume = mass / xp.astype(xp.take(state.density, near), xp.float64)
    pressure = xp.astype(xp.take(state.pressure, near), xp.float64)
    targets = xp.asarray(np.asarray(points, dtype=np.float64), device=device)
    phi, phi_p = [], []
    rows = max(1, max_pairs // max(1, int(x.shape[0])))
    for start in range(0, int(targets.shape[0]), rows):
        d = targets[start:start + rows, None, :] - x[None, :, :]
        w = kernel.w(xp.sqrt(xp.sum(d * d, axis=2)), support_radius) * volume[None, :]
        phi.append(_to_host(xp.sum(w, axis=1)))
        phi_p.append(_to_host(xp.sum(w * pressure[None, :], axis=1)))
    return np.concatenate(phi), np.concatenate(phi_p)


def group_sums(groups, state: ParticleState, kernel, support_radius: float, mass: float,
               max_pairs: int = MAX_PAIRS) -> np.ndarray:
    """(2, T) float64 on the host: phi (row 0) and phi_p (row 1) of :func:`kernel_sums` at every point of
    ``groups`` ((S, 3) arrays, T points in all), each group's particles picked from its own box and summed in
    id order."""
    found = [kernel_sums(points, points.min(axis=0), points.max(axis=0), state, kernel, support_radius, mass,
                         max_pairs) for points in groups]
    return np.stack([np.concatenate([phi for phi, _ in found]), np.concatenate([p for _, p in found])])


@dataclass(frozen=True)
class Column:
    name: str
    unit: str

    @property
    def header(self) -> str:
        return f"{self.name} [{self.unit}]"


class ProbeSet:
    """The instruments of a case, read from a state: :meth:`read` gives one value per :attr:`columns`."""

    def __init__(self, case: Case, params: Parameters | None = None):
        params = params if params is not None else Parameters.from_case(case)
        self.kernel = get_kernel(params.kernel)
        self.support_radius = params.support_radius
        self.mass = params.particle_mass
        self.probes: tuple[PressureProbe, ...] = case.pressure_probes
        self.gauges: list[tuple[HeightGauge, int, np.ndarray]] = []  # gauge, vertical axis, (S, 3) samples
        if case.height_gauges:
            axis, up = vertical_axis(case.fluid.gravity)
            step = 0.5 * case.spacing
            for gauge in case.height_gauges:
                low, high = gauge_range(case, gauge)
                count = int(math.floor((high - low) / step + 1e-9)) + 1
                heights = low + step * np.arange(count) if up > 0 else high - step * np.arange(count)
                samples = np.empty((count, 3))
                samples[:, axis] = heights  # bottom first
                for k, a in enumerate(horizontal_axes(axis)):
                    samples[:, a] = gauge.position[k]
                self.gauges.append((gauge, axis, samples))
        self.columns = ([Column(p.name, "Pa") for p in self.probes]
                        + [Column(g.name, "m") for g, _, _ in self.gauges])
        self._groups = tuple([np.asarray([p.position], dtype=np.float64) for p in self.probes]
                             + [samples for _, _, samples in self.gauges])

    def __len__(self) -> int:
        return len(self.columns)

    @property
    def groups(self) -> tuple[np.ndarray, ...]:
        """The points the instruments sum at, one (S, 3) array per column in column order: a probe's point,
        a gauge's samples (bottom first)."""
        return self._groups

    def sums(self, state: ParticleState, max_pairs: int = MAX_PAIRS) -> np.ndarray:
        """(2, T) float64 on the host: phi and phi_p at every point of :attr:`groups` (:func:`group_sums`)."""
        return group_sums(self.groups, state, self.kernel, self.support_radius, self.mass, max_pairs)

    def values(self, sums) -> list[float]:
        """One reading of every probe (Pa) and gauge (m), in column order, from the kernel sums at
        :attr:`groups` ((2, T) on the host, as :meth:`sums` or ``Backend.point_sums`` give them)."""
        phi_all, phi_p_all = np.asarray(sums[0], dtype=np.float64), np.asarray(sums[1], dtype=np.float64)
        values, first = [], 0
        for k, points in enumerate(self.groups):
            phi, phi_p = phi_all[first:first + len(points)], phi_p_all[first:first + len(points)]
            first += len(points)
            if k < len(self.probes):
                # P at the probe, Pa; NaN without fluid within the support radius.
                values.append(float(phi_p[0] / phi[0]) if phi[0] > 0 else math.nan)
            else:
                _, axis, _ = self.gauges[k - len(self.probes)]
                values.append(surface_height(phi, points, axis))
        return values

    def read(self, state: ParticleState, max_pairs: int = MAX_PAIRS) -> list[float]:
        """One reading of every probe (Pa) and gauge (m), in column order."""
        return self.values(self.sums(state, max_pairs))


def surface_height(phi: np.ndarray, samples: np.ndarray, axis: int) -> float:
    """The free surface on a gauge's line from the fluid fraction ``phi`` (S,) at its ``samples`` (S, 3),
    bottom first: its coordinate on the vertical ``axis``, m; NaN where no sample has a fluid fraction of 1/2."""
    wet = np.nonzero(phi >= SURFACE_FRACTION)[0]
    if wet.size == 0:
        return math.nan
    k = int(wet[-1])
    if k + 1 == len(samples):
        return float(samples[k, axis])
    # phi[k] >= 1/2 > phi[k + 1]: where the straight line between them crosses 1/2.
    fraction = (phi[k] - SURFACE_FRACTION) / (phi[k] - phi[k + 1])
    return float(samples[k, axis] + fraction * (samples[k + 1, axis] - samples[k, axis]))


# --------------------------------------------------------------------------------------------------------
# probes.csv


def _cell(value: float) -> str:
    """A value with every digit (repr), NaN as an empty cell."""
    return "" if math.isnan(value) else repr(float(value))


def header_line(columns) -> str:
    return ",".join(["time [s]", "step"] + [c.header for c in columns]) + "\n"


def _append(path: Path, text: str) -> None:
    """Append ``text`` in one write and flush it to disk: a killed run leaves whole rows (at worst one cut row
    at the end, which the reader skips)."""
    with open(path, "a", encoding="utf-8", newline="") as stream:
        stream.write(text)
        stream.flush()
        os.fsync(stream.fileno())


class ProbeRecorder:
    """Reads a case's probes at their steps and keeps ``probes.csv`` in a run folder.

    Rows wait in memory until :meth:`flush` hands them to the run's background writer (at every frame and before
    every checkpoint), so a checkpoint on disk always has the rows before it on disk too. A resumed run cuts the
    rows after the checkpoint's step (:meth:`start`), as the frame index is cut, and goes on appending.
    """

    def __init__(self, case: Case, directory: Path, params: Parameters | None = None):
        self.set = ProbeSet(case, params)
        self.every = case.probes.every  # None: at every regular frame
        self.path = Path(directory) / PROBES_NAME
        self._rows: list[str] = []
        self._pending: list[tuple[float, int, object]] = []  # (time, step, sums not yet on the host)
        self._last_step: int | None = None  # the step of the last row (a step is read once)

    @property
    def enabled(self) -> bool:
        return len(self.set) > 0

    def start(self, resume_step: int | None) -> None:
        """A fresh run writes the header (dropping an earlier run's file; a case without probes just removes
        it); a resumed one keeps the rows up to ``resume_step``. Both rewrite the file atomically."""
        from .io.atomic import write_text_atomic

        if not self.enabled:
            if resume_step is None and self.path.exists():
                self.path.unlink()
            return
        header = header_line(self.set.columns)
        kept = []
        if resume_step is not None and self.path.is_file():
            lines = self.path.read_text(encoding="utf-8").split("\n")
            if lines[0] + "\n" == header:
                for line in lines[1:-1]:  # complete rows end in a newline; a cut one, as a kill leaves, does not
                    cells = line.split(",")
                    if len(cells) == len(self.set) + 2 and int(cells[1]) <= resume_step:
                        kept.append(line + "\n")
        write_text_atomic(self.path, header + "".join(kept))
        self._last_step = resume_step

    def limit(self, step: int, piece: int) -> int:
        """``piece`` steps from ``step``, cut so as to stop on the next step that is read."""
        if not self.enabled or self.every is None:
            return piece
        return min(piece, (step // self.every + 1) * self.every - step)

    def due(self, step: int, frame: bool) -> bool:
        """Whether ``step`` is read: every ``every`` steps, or at each regular frame (``frame``); once."""
        if not self.enabled or step == self._last_step:
            return False
        return frame if self.every is None else step % self.every == 0

    def maybe_record(self, state: ParticleState, frame: bool = False) -> None:
        """A row for ``state`` if its step is read (:meth:`due`)."""
        if self.due(state.step, frame):
            self.record(state)

    def record(self, state: ParticleState, point_sums=None) -> None:
        """Read every instrument from ``state`` (any array namespace) into a waiting row. With ``point_sums``
        (a callable of :attr:`ProbeSet.groups` giving their (2, T) sums, as ``Backend.point_sums`` does on
        the device) the sums are not waited for: the rows are made from them at the next :meth:`flush`, or
        once PENDING_READINGS of them wait, with one transfer to the host. Without it they are summed here
        (:meth:`ProbeSet.sums`)."""
        self._last_step = int(state.step)
        if point_sums is None:
            self._settle()
            self._rows.append(self._row(float(state.time), int(state.step), self.set.sums(state)))
            return
        self._pending.append((float(state.time), int(state.step), point_sums(self.set.groups)))
        if len(self._pending) >= PENDING_READINGS:
            self._settle()

    def _row(self, time: float, step: int, sums) -> str:
        values = self.set.values(sums)
        return ",".join([repr(time), str(step)] + [_cell(v) for v in values]) + "\n"

    def _settle(self) -> None:
        """The waiting readings' sums brought to the host together and made into rows, in reading order."""
        if not self._pending:
            return
        arrays = [sums for _, _, sums in self._pending]
        xp = array_api_compat.array_namespace(*arrays)
        host = _to_host(xp.stack(arrays))
        for (time, step, _), sums in zip(self._pending, host):
            self._rows.append(self._row(time, step, sums))
        self._pending = []

    def drop_pending(self) -> None:
        """Forget the readings whose sums still wait on the device (after a device fault they may not come
        back; they all follow the last frame, whose checkpoint a resume cuts the rows at)."""
        self._pending = []

    def flush(self, later) -> None:
        """Hand the waiting rows to ``later(what, work)``, the run's background writer."""
        self._settle()
        if not self._rows:
            return
        text, path = "".join(self._rows), self.path
        self._rows = []
        later(path.name, lambda: _append(path, text))


@dataclass(frozen=True)
class ProbeTable:
    """probes.csv read back: time (R,) s, step (R,) int, and per column (name, unit, (R,) values, NaN where
    empty)."""

    time: np.ndarray
    step: np.ndarray
    columns: list[tuple[str, str, np.ndarray]]

    def values(self, name: str) -> np.ndarray:
        for column, _, values in self.columns:
            if column == name:
                return values
        raise KeyError(name)


def read_probes(path: str | Path) -> ProbeTable:
    """Read probes.csv (a cut last row, as a killed run may leave, is skipped). Raises ValueError naming the
    file when it is not such a table."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
        header = lines[0].split(",")
        if header[:2] != ["time [s]", "step"]:
            raise ValueError("its header does not start with 'time [s],step'")
        columns = []
        for text in header[2:]:
            name, sep, unit = text.rpartition(" [")
            if not sep or not unit.endswith("]"):
                raise ValueError(f"column {text!r} is not 'NAME [UNIT]'")
            columns.append((name, unit[:-1]))
        rows = [line.split(",") for line in lines[1:-1]]  # complete rows end in a newline; a cut one does not
        for number, row in enumerate(rows, start=2):
            if len(row) != len(header):
                raise ValueError(f"line {number} has {len(row)} cells, the header {len(header)}")
        time = np.array([float(r[0]) for r in rows], dtype=np.float64)
        step = np.array([int(r[1]) for r in rows], dtype=np.int64)
        data = [np.array([float(r[2 + k]) if r[2 + k] else math.nan for r in rows], dtype=np.float64)
                for k in range(len(columns))]
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror or error}") from None
    except (ValueError, IndexError) as error:
        raise ValueError(f"cannot read the probe table {path}: {error}") from None
    return ProbeTable(time=time, step=step, columns=[(n, u, v) for (n, u), v in zip(columns, data)])
