"""The GPU backend: every stage of the reference (backends/numpy_ref.py) as CUDA kernels, resident on the GPU.

What one step does on the device (kernels in ``kernels/*.cu``; no host transfer, no allocation):

1. ``build_grid``: with ``fluid_grid`` (the default) the particles' bounding box and a grid of cells R/2 over
   it, fitted on the device (``bounding_box``, ``fit_grid``), else the domain's grid of cells R; then the cell
   hash of each particle and a counting sort (``neighbours.cu``): count per cell, exclusive scan, scatter, in
   one int32 table of C + 1 entries that ends as ``start`` (first sorted slot of each cell, ``start[C] = N``),
   and a deterministic rank inside each cell. Position, velocity and id
   are then gathered into cell order (``reorder=True``, the default), so that the neighbours of consecutive
   threads are consecutive in memory. The gather writes into a second set of buffers, which then become the
   state's arrays: the state's rows are in cell order after every step, and ``id`` says which particle each
   row is. Density, pressure and acceleration are not gathered: the stages after ``build_grid`` overwrite
   them before anything reads them, so between ``build_grid`` and ``density_pressure``/``forces`` their rows
   are stale (tests that feed a stage chosen inputs set them after ``build_grid``).
2. ``density_pressure``, ``forces``: one thread per particle gathers, in a fixed order and summing in
   registers (``sph.cu``, ``cells.cuh``), over the rows of cells within R and in each the run of cells its
   sphere reaches (fluid grid), or over the 27 cells as nine runs of three (domain grid).
3. ``integrate``, ``collide``: element-wise; the terrain maps are plain device arrays, sampled bilinearly by
   exactly the arithmetic of ``sph.terrain.sample`` (a texture's 9-bit filtering weights would not match).

``repeat`` captures the step as a CUDA graph and replays it: about 10 kernels per step cost one graph launch
instead of about 10 Python launches. The reorder swaps the state's buffers with the spare ones (and with
fused_forces the last stage swaps position and velocity back, but not id), so the pointers a step uses
alternate between two sets; the graph then holds the steps until the state's arrays are back where they
started (one or two; with ``rebuild_every`` the schedule's whole period, since a step that keeps the cell
table swaps once), and a remainder is run directly.

Options (keyword arguments, for measuring one optimisation at a time, docs/performance.md):
``reorder`` (gather particle data by cell each step), ``graphs`` (CUDA graph replay in ``repeat``),
``fast_math`` (reciprocal multiplies and fast float32 division in the pair terms; float64 always divides
exactly), ``flat_runs`` (one loop over the nine row runs instead of nested loops), ``prune_rows`` (skip
corner rows of cells beyond R), ``direct_loop`` (a neighbour loop specialised for reordered data), ``block``
(threads per block of the per-particle kernels), ``packed`` (off by default: position and density one (N, 4)
array, velocity and pressure another; the state's arrays are column views of them; +5 % at 1e6-4e6 for
8 bytes per particle), ``x_window`` (off by default: particles sorted by x inside each cell and each row
run cut to |dx| < R). The whole GPU test suite ran with the defaults up to round 6's rebuild_every=2;
keep_table_below ran in the CPU emulation only (docs/performance.md says which);
``compact`` (two-phase neighbour loop through shared memory). Round 3: ``fluid_grid`` (on: the fluid's own
grid over its bounding box, cells of R / ``subdivision`` (2), a table of ``table_cells`` (4) cells per particle,
and the pruned loop; off: the domain's grid of cells R and the 27-cell loop, to which flat_runs, prune_rows,
direct_loop, x_window and compact belong), ``run_list`` (off: the fluid grid's runs noted in shared memory and
walked flat), ``fast_sqrt`` (on, with fast_math: float32 pair distances from rsqrtf). Round 4: ``pair_list``
(36: entries of the list of neighbours that the density pass notes and the forces pass runs over; 0: none),
``pair_short`` (on: the list as 16-bit steps between slots; with reorder=False or x_window the int32 list),
``fast_rows`` (on: the fluid loop's row half-widths from rsqrtf), ``forces_blocks`` (5: launch bounds asking
for that many blocks per SM in forces). Round 5, measured in docs/performance.md: ``fused_forces`` (on:
forces, integrate, terrain and walls in one kernel, the solver's forces_and_move stage; with reorder only,
since the moved particles go to the reorder's second buffers), ``density_blocks`` (6: launch bounds on
density_pressure; 0: none), ``pair_vector`` (off: the 16-bit list written and read as 16-byte groups of 8
steps, +0.7 % for 8 bytes per particle), ``fused_collide`` (off: terrain and walls in one kernel) and
``fused_move`` (off: integrate, terrain and walls in one kernel, the move_particles stage), both outdone by
fused_forces, and ``prefetch_rows`` (off, slower: the pruned loop loads the next row's run before walking the
current one), ``ftz_approx`` (off: the approximate reciprocal square roots of fast_sqrt and fast_rows and
fast_math's division in their flush-to-zero forms, without the compiler's handling of denormal operands
around them; no gain measured), ``box_in_move`` (off: forces_move also takes the moved particles' box per
block, and the next step's bounding_box reduces those boxes instead of the positions; -0.4 %). Round 6:
``rebuild_every`` (2: the fluid's cell table built every second step; the step between walks the kept table
over the cells within R + D, D the largest displacement since the build, which forces_move measures: the
same neighbours. 1: every step. Needs fused_forces and the fluid grid, else 1) and ``keep_table_below``
(0.07: the table kept only while the fastest particle moves less than 0.07 R per step, as sph run checks
at every frame, adapt_table_schedule; in a splash the kept step's wider walk costs more than the build).
device_math.cuh says what each compile-time one changes; docs/performance.md measures them.

Boundary particles (``allocate(..., boundary=BoundaryParticles)``) are sorted by cell (and x) once on the
host and uploaded with their own static cell table; the SPH kernels add their density and pressure-force
terms (sph.cu).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sph.errors import BackendUnavailable
from sph.model import Grid, Parameters
from sph.model import ParticleState

from . import loader
from .launch import KernelSet


@dataclass
class Workspace:
    """Device scratch of the neighbour search for ``count`` particles on ``grid``.

    slots:       (N,) int32, rows scattered into their cells' segments (unordered inside a segment)
    order:       (N,) int32, sorted slot -> row (stable by row inside a cell); only without reorder
                 ((1,) otherwise: with reorder, slot = row)
    cell_start:  (C+1,) int32, first sorted slot of each cell, cell_start[C] = N (counts, then their scan,
                 during build_grid)
    tile_sums:   (tiles,) int32, scan scratch
    spare_*:     the second set of position (N, 3), velocity (N, 3) and id (N,) buffers of the reorder
                 ((N, 4) with packed: position + density, velocity + pressure)
    indirect:    0 when particle data are in cell order (slot = row), 1 when rows are reached through order
    boundary_position: (B, 3) fixed boundary particles sorted by cell (sph/boundary.py), m; (B, 4) with
                       packed, Psi in the fourth column
    boundary_psi:      (B,) their Psi_b = rho0 V_b in the same order, kg
    boundary_start:    (C+1,) int32, first slot of each cell in that order; boundary_start[C] = B
    boundary_count:    B (0 without boundary particles: the three arrays are then one-element placeholders
                       that the kernels never read)
    grid_box:    (7,) the fluid's grid as the kernels read it (cells.cuh load_grid): origin (m), cell size
                 (m), nx, ny, nz; with fluid_grid rewritten on the device every step by fit_grid, else the
                 domain's grid, written once
    bounds:      (6,) int32, the particles' box as float keys (neighbours.cu bounding_box), fluid_grid only
    table_used:  (1,) int32, the entries of cell_start this step's grid uses (nx ny nz + 1): written by fit_grid
                 every step with fluid_grid, else once by the host; clear_table and the scan stop there
    box_partials: (6 x blocks,) the box of the particles that forces_move moved, per block of its launch
                 (lower x y z, upper x y z), with ``box_in_move``; (6,) placeholder otherwise
    box_tag:     (2,) int32, the address of the position array box_partials describe, 0 for none (cells.cuh
                 box_tag_is): forces_move sets it, the host clears it when positions change otherwise
    capacity:    cells the table holds (cell_start has capacity + 1 entries): the domain grid's cell count,
                 or with fluid_grid max(table_cells x N, 4096)
    fit_cell:    smallest cell of the fluid's grid, R / subdivision (m)
    domain_box:  (lower, upper) of the domain (m), which the fluid's grid is clipped to
    pairs:       (words x N,) int32 with ``pair_list`` > 0: the neighbours density_pressure found (cells.cuh
                 PairWriter), word q of particle row i at q N + i; words = pair_list, or with ``pair_short``
                 pair_list / 2 rounded up (two 16-bit steps per word). (1,) placeholder otherwise
    pair_count:  (N,) int32, each row's number of neighbours, or 2^31 - 1 when they did not fit the list
    drift:       (SPH_DRIFT_INTS,) int32, the largest displacement of each step since the fluid's table was
                 built, as float bits, and the overrun flag (cells.cuh table_drift; ``rebuild_every``)
    table_age:   steps taken since the table was built (forces_move calls), or None when the host does not
                 know (positions written by other stages or code): the next build_grid then builds it
    table_state: id of the state whose rows the table lists
    (Whether the list belongs to the state's current rows and positions, so that forces may use it, the
    backend keeps: ``CupyBackend.pair_list_current``.)
    """

    count: int
    grid: Grid
    slots: Any
    order: Any
    cell_start: Any
    tile_sums: Any
    spare_position: Any = None
    spare_velocity: Any = None
    spare_id: Any = None
    indirect: int = 0
    boundary_position: Any = None
    boundary_psi: Any = None
    boundary_start: Any = None
    boundary_count: int = 0
    grid_box: Any = None
    bounds: Any = None
    table_used: Any = None
    box_partials: Any = None
    box_tag: Any = None
    box_blocks: int = 0
    capacity: int = 0
    fit_cell: float = 0.0
    domain_box: tuple = ()
    pairs: Any = None
    pair_count: Any = None
    drift: Any = None
    table_age: int | None = None
    table_state: int | None = None

    @property
    def boundary_args(self) -> tuple:
        """The BOUNDARY arguments of the SPH kernels (loader.BOUNDARY)."""
        return (self.boundary_position, self.boundary_psi, self.boundary_start, int(self.boundary_count > 0))

    @property
    def cells(self) -> int:
        return self.grid.cell_count


@dataclass
class _GraphEntry:
    """A captured graph of ``steps`` steps, valid while the states it touched hold the same buffers."""

    graph: Any
    steps: int
    owner: Any                      # weakref to the object whose method is the step, or None
    states: list = field(default_factory=list)  # [(weakref to ParticleState, pointer signature)]
    phase: tuple = ()               # ((workspace key, CupyBackend._workspace_phase), ...) at the first step

    def valid(self, signature) -> bool:
        for reference, pointers in self.states:
            state = reference()
            if state is None or signature(state) != pointers:
                return False
        return True


class _CaptureRecord:
    """The states the stages touch during a capture, with their buffers when first touched, and the
    workspaces they touch (whose table schedule the graph bakes in)."""

    def __init__(self, signature):
        self.signature = signature
        self.states: dict[int, tuple[Any, tuple]] = {}
        self.workspaces: dict[int, Any] = {}  # id -> weakref

    def note(self, state: ParticleState) -> None:
        if id(state) not in self.states:
            self.states[id(state)] = (weakref.ref(state), self.signature(state))

    def periodic(self) -> bool:
        """True when every touched state holds again the buffers it held when first touched."""
        return all(ref() is not None and self.signature(ref()) == pointers for ref, pointers in self.states.values())


# cells.cuh SPH_DRIFT_GROUPS and SPH_DRIFT_INTS: steps a table may serve after its own, and the drift array.
DRIFT_GROUPS = 4
DRIFT_INTS = DRIFT_GROUPS * 32 * 32 + 1

# int32 indexing: 3 N components of a (N, 3) array and C + 1 table entries must stay below 2^31.
MAX_PARTICLES = (2**31 - 1) // 3
MAX_PARTICLES_PACKED = (2**31 - 1) // 4   # 4 N components with packed=True
MAX_CELLS = 2**31 - 2
PAIR_OVERFLOW = 2**31 - 1   # cells.cuh SPH_PAIR_OVERFLOW: a count whose neighbours did not fit the pair list


class TooLargeForTheGpuBackend(BackendUnavailable):
    """More particles or grid cells than the GPU backend's int32 indices reach."""


def check_index_range(count: int, cells: int, limit: int = MAX_PARTICLES) -> None:
    """Raise TooLargeForTheGpuBackend with one message if ``count`` particles (more than ``limit``) or
    ``cells`` cells exceed the int32 indexing of the kernels."""
    if count > limit or cells > MAX_CELLS:
        def spaced(value: int) -> str:
            return f"{value:,}".replace(",", " ")

        raise TooLargeForTheGpuBackend(
            f"the GPU backend indexes with int32: at most {spaced(limit)} particles and "
            f"{spaced(MAX_CELLS)} grid cells, and this run has {spaced(count)} particles on {spaced(cells)} "
            "cells (a coarser spacing or a smaller domain would fit)")


def _pressure_form(params: Parameters) -> int:
    """The ``monaghan`` flag of the forces kernel: 1 for Monaghan's P_i/rho_i^2 + P_j/rho_j^2, 0 for
    Mueller's (P_i + P_j)/(2 rho_i rho_j)."""
    forms = {"muller": 0, "monaghan": 1}
    if params.pressure_force not in forms:
        raise ValueError(f"unknown pressure_force {params.pressure_force!r}")
    return forms[params.pressure_force]


def option_names() -> tuple[str, ...]:
    """CupyBackend's keyword options (all but ``device``), in the order of its signature."""
    import inspect

    return tuple(name for name, parameter in inspect.signature(CupyBackend.__init__).parameters.items()
                 if parameter.kind is inspect.Parameter.KEYWORD_ONLY and name != "device")


class CupyBackend:
    """Every stage of the reference on the GPU (see backends/protocol.py for the contract).

    ``dtype`` 'float32' (default) or 'float64'. ``device`` is for tests (``emulate.EmulatedDevice`` runs
    the same kernels on the CPU); by default the current CUDA device through CuPy.
    """

    name = "cupy"

    def __init__(self, dtype: str = "float32", *, reorder: bool = True, graphs: bool = True,
                 fast_math: bool = True, flat_runs: bool = False, prune_rows: bool = False,
                 direct_loop: bool = False, block: int = 256, packed: bool = False, x_window: bool = False,
                 compact: bool = False, fluid_grid: bool = True, subdivision: int = 2, table_cells: float = 4.0,
                 run_list: bool = False, fast_sqrt: bool = True, fast_rows: bool = True, forces_blocks: int = 5,
                 pair_list: int = 36, pair_short: bool = True, pair_vector: bool = False, density_blocks: int = 6,
                 fused_collide: bool = False, fused_move: bool = False, fused_forces: bool = True,
                 prefetch_rows: bool = False, ftz_approx: bool = False, box_in_move: bool = False,
                 rebuild_every: int = 2, keep_table_below: float = 0.07, device=None):
        if device is None:
            from .launch import CupyDevice

            device = CupyDevice()
        self.device = device
        self.xp = device.xp
        self.dtype = np.dtype(dtype)
        if self.dtype not in loader.CTYPES:
            raise ValueError(f"unsupported dtype {dtype}")
        self.reorder = bool(reorder)
        self.graphs = bool(graphs)
        self.fast_math = bool(fast_math)
        self.flat_runs = bool(flat_runs)
        self.prune_rows = bool(prune_rows)
        self.direct_loop = bool(direct_loop)
        self.packed = bool(packed)
        self.x_window = bool(x_window)
        self.compact = bool(compact)
        if (self.x_window or self.compact) and self.flat_runs:
            raise ValueError("x_window and compact work on the nested row loops: not with flat_runs")
        self.fluid_grid = bool(fluid_grid)
        loop_options = [name for name in ("flat_runs", "prune_rows", "x_window", "compact")
                        if getattr(self, name)]
        if self.fluid_grid and loop_options:
            raise ValueError(f"{', '.join(loop_options)}: options of the 27-cell loop over the domain's grid, "
                             "not of the fluid grid's pruned loop (pass fluid_grid=False)")
        if int(subdivision) not in (1, 2, 3, 4):
            raise ValueError(f"subdivision must be 1, 2, 3 or 4 cells per support radius, got {subdivision}")
        self.subdivision = int(subdivision)
        if not (float(table_cells) >= 0.5 and math.isfinite(float(table_cells))):
            raise ValueError(f"table_cells must be a number of at least 0.5 cells per particle, got {table_cells}")
        if run_list and not self.fluid_grid:
            raise ValueError("run_list is an option of the fluid grid's loop, not of the domain grid's 27 cells")
        self.table_cells = float(table_cells)
        self.run_list = bool(run_list)
        self.fast_sqrt = bool(fast_sqrt) and self.fast_math  # a fast-math option: off with exact math
        self.fast_rows = bool(fast_rows)
        if not 0 <= int(forces_blocks) <= 32:
            raise ValueError(f"forces_blocks must be 0 (no launch bounds) to 32 blocks per SM, got {forces_blocks}")
        self.forces_blocks = int(forces_blocks)
        if not 0 <= int(density_blocks) <= 32:
            raise ValueError(f"density_blocks must be 0 (no launch bounds) to 32 blocks per SM, got {density_blocks}")
        self.density_blocks = int(density_blocks)
        self.fused_collide = bool(fused_collide)
        self.fused_move = bool(fused_move)
        if prefetch_rows and (not self.fluid_grid or run_list):
            raise ValueError("prefetch_rows is an option of the fluid grid's nested row loop: not with "
                             "fluid_grid=False or run_list")
        self.prefetch_rows = bool(prefetch_rows)
        self.ftz_approx = bool(ftz_approx) and self.fast_math  # a fast-math option, as fast_sqrt
        # forces_move writes the moved particles to the reorder's second buffers: none without reorder.
        self.fused_forces = bool(fused_forces) and self.reorder
        # The moved particles' box comes from forces_move: the fluid grid's box, with the fused last stage.
        self.box_in_move = bool(box_in_move) and self.fluid_grid and self.fused_forces
        # Workspaces whose box_tag or table_age positions_changed must reset, by id (a Workspace compares by
        # value, so it cannot be hashed).
        self._workspaces: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
        # The fluid's cell table built every rebuild_every steps; the steps between walk it with the margin of
        # how far the particles have moved since (cells.cuh table_drift), which forces_move measures.
        if not 1 <= int(rebuild_every) <= DRIFT_GROUPS:
            raise ValueError(f"rebuild_every must be 1 (every step) to {DRIFT_GROUPS} steps, got {rebuild_every}")
        # It needs forces_move, which measures how far the particles move (so fused_forces, so reorder), and
        # the fluid grid's walk, which can reach farther: without them the table is built every step.
        self.rebuild_every = int(rebuild_every) if self.fluid_grid and self.fused_forces else 1
        # The kept table's walk reaches farther the faster the particles move, so keeping it pays only in slow
        # flows: adapt_table_schedule builds every step while the fastest particle moves keep_table_below R
        # or more per step. table_schedule is the steps per build in effect (rebuild_every or 1).
        if not 0.0 <= float(keep_table_below) < math.inf:
            raise ValueError(f"keep_table_below must be a fraction of the support radius, 0 or more, got "
                             f"{keep_table_below}")
        self.keep_table_below = float(keep_table_below)
        self.table_schedule = self.rebuild_every
        if not 0 <= int(pair_list) <= 256:
            raise ValueError(f"pair_list must be 0 (no list) or a capacity of 1 to 256 neighbours, got {pair_list}")
        self.pair_list = int(pair_list)
        # The 16-bit steps need the walk's slots to increase: not so through `order` (reorder=False) nor with
        # x_window (cell ix - 1 walked backwards), where the int32 list serves instead.
        self.pair_short = bool(pair_short) and self.reorder and not self.x_window
        self.pair_vector = bool(pair_vector) and self.pair_short  # 16-byte groups of 8 steps
        if int(block) not in (32, 64, 128, 256, 512, 1024):
            raise ValueError(f"block must be a power of two from 32 to 1024, got {block}")
        self.block = int(block)
        self._kernel_sets: dict[int, KernelSet] = {}
        self._graph_cache: dict[tuple, list[_GraphEntry]] = {}
        self._recording: _CaptureRecord | None = None
        self._terrains: dict[int, tuple[Any, tuple]] = {}
        self._kernel_id = 0
        # (workspace, position buffer) of the last density pass, until a stage moves the rows or positions:
        # then forces may read that pass's pair list.
        self._pairs_owner: tuple | None = None
        self._launch_observer = None

    @property
    def stream(self):
        """The CUDA stream that all of this backend's work runs on (for timing with events)."""
        return getattr(self.device, "stream", None)

    def options(self) -> dict:
        """Every keyword option of the constructor with the value in effect (some follow from others, such
        as pair_short without the reorder)."""
        return {name: getattr(self, name) for name in option_names()}

    # --- protocol: memory ---------------------------------------------------------------------------------

    def device_name(self) -> str:
        return self.device.name()

    def free_device_bytes(self) -> int:
        """Device memory free for new arrays (driver's free memory plus the pool's cached blocks), bytes."""
        return self.device.free_bytes()

    def upload(self, host: ParticleState) -> ParticleState:
        """The host state on the device. With ``packed``, position and density are the columns 0-2 and 3 of one
        (N, 4) array, velocity and pressure of another (views: the state's arrays keep their shapes)."""
        xp = self.xp

        def convert(name, array):
            dtype = np.int32 if name == "id" else self.dtype
            return xp.array(np.ascontiguousarray(array, dtype=dtype), copy=True)

        with self.device.context():
            arrays = {name: convert(name, a) for name, a in host.arrays().items()}
            if self.packed:
                for vector, scalar in (("position", "density"), ("velocity", "pressure")):
                    packed = xp.empty((host.count, 4), dtype=self.dtype)
                    packed[:, :3] = arrays[vector]
                    packed[:, 3] = arrays[scalar]
                    arrays[vector], arrays[scalar] = packed[:, :3], packed[:, 3]
            # New arrays may take the memory of those a box was tagged with, and the new state the id of one
            # whose table a workspace keeps.
            self.positions_changed()
            return host.replace(**arrays)

    def _packed_base(self, view, column: int):
        """The (N, 4) array of which ``view`` is column ``column`` (or columns 0-2)."""
        base = getattr(view, "base", None)
        if (base is None or base.ndim != 2 or base.shape[1] != 4 or base.dtype != self.dtype
                or not base.flags.c_contiguous
                or self.device.pointer(view) != self.device.pointer(base) + column * self.dtype.itemsize):
            raise ValueError("the state's arrays are not in this backend's packed layout (upload the state "
                             "through the backend, and assign into its arrays rather than replacing them)")
        return base

    def _arrays(self, state: ParticleState):
        """(position, velocity, density, pressure) as the kernels take them: the state's arrays, or with
        ``packed`` the two (N, 4) arrays, each standing for its vector and its scalar column."""
        if not self.packed:
            return state.position, state.velocity, state.density, state.pressure
        x4, v4 = self._packed_base(state.position, 0), self._packed_base(state.velocity, 0)
        pointer = self.device.pointer
        if (pointer(self._packed_base(state.density, 3)) != pointer(x4)
                or pointer(self._packed_base(state.pressure, 3)) != pointer(v4)):
            raise ValueError("density and pressure are not the fourth columns of the position and velocity arrays")
        return x4, v4, x4, v4

    def download(self, state: ParticleState) -> ParticleState:
        return state.map_arrays(self.to_numpy)

    def to_numpy(self, array) -> np.ndarray:
        if not array.flags.c_contiguous:  # a column of a packed array
            with self.device.context():
                array = self.xp.ascontiguousarray(array)
        return self.device.to_host(array)

    def synchronize(self) -> None:
        self.device.synchronize()

    def allocate(self, count: int, grid: Grid, params: Parameters, boundary=None) -> Workspace:
        """The workspace for ``count`` particles on ``grid``; with ``boundary`` (a host
        ``sph.boundary.BoundaryParticles``), its particles sorted by cell, with their own static cell table
        over the same grid, uploaded once (the boundary never moves)."""
        xp = self.xp
        cells = grid.cell_count
        limit = MAX_PARTICLES_PACKED if self.packed else MAX_PARTICLES
        has_boundary = boundary is not None and len(boundary.position) > 0
        # The fluid's table: the domain's grid, or with fluid_grid a table of `capacity` cells that fit_grid
        # lays over the particles' box every step (cells of R / subdivision while they fit, larger after).
        # The domain's cell count then matters only for the boundary particles' static table.
        capacity = self._fluid_capacity(count) if self.fluid_grid else cells
        check_index_range(count, cells if has_boundary or not self.fluid_grid else capacity, limit)
        if not self.fluid_grid and max(grid.dims) > 2**24:  # grid_box holds the dims in the float type
            raise TooLargeForTheGpuBackend(
                f"the domain grid has {max(grid.dims)} cells along one axis, more than the 2^24 that its "
                "float32 description holds; the fluid grid (the default) has no such limit")
        tiles = -(-(capacity + 1) // loader.SCAN_TILE)
        self._kernel_id = loader.KERNEL_IDS[params.kernel]
        self._kernels(params).load()  # compile now, not inside a graph capture
        with self.device.context():
            workspace = Workspace(
                count=count, grid=grid,
                slots=xp.zeros(count, dtype=np.int32),
                order=xp.zeros(1 if self.reorder else count, dtype=np.int32),
                cell_start=xp.zeros(capacity + 1, dtype=np.int32),
                tile_sums=xp.zeros(tiles, dtype=np.int32),
                indirect=0 if self.reorder else 1,
                grid_box=xp.array(np.array([*grid.origin, grid.cell_size, *grid.dims], dtype=self.dtype)),
                bounds=xp.zeros(6, dtype=np.int32),
                table_used=xp.array(np.array([capacity + 1], dtype=np.int32)),
                box_partials=xp.zeros(6 * max(1, self._box_blocks(count)), dtype=self.dtype),
                box_tag=xp.zeros(2, dtype=np.int32),
                box_blocks=self._box_blocks(count),
                capacity=capacity,
                fit_cell=params.support_radius / self.subdivision,
                domain_box=(tuple(params.domain_min), tuple(params.domain_max)),
                pairs=xp.zeros(max(1, self._pair_words(count)), dtype=np.int32),
                pair_count=xp.zeros(count if self.pair_list else 1, dtype=np.int32),
                drift=xp.zeros(DRIFT_INTS, dtype=np.int32),
            )
            self._workspaces[id(workspace)] = workspace
            if self.fluid_grid:
                self._kernels()("clear_bounds", 1, workspace.bounds)
            if self.reorder:
                columns = 4 if self.packed else 3
                workspace.spare_position = xp.zeros((count, columns), dtype=self.dtype)
                workspace.spare_velocity = xp.zeros((count, columns), dtype=self.dtype)
                workspace.spare_id = xp.zeros(count, dtype=np.int32)
            position, psi, start = self._boundary_table(boundary, grid)
            if has_boundary:
                check_index_range(len(position), cells, limit)
            workspace.boundary_count = len(position)
            if workspace.boundary_count == 0:  # placeholders the kernels never read (boundary flag 0)
                position, psi, start = np.zeros((1, 3), self.dtype), np.zeros(1, self.dtype), np.zeros(1, np.int32)
            if self.packed:  # rows (x, y, z, Psi)
                position = np.ascontiguousarray(np.concatenate([position, psi[:, None]], axis=1))
            workspace.boundary_position = xp.array(position, copy=True)
            workspace.boundary_psi = xp.array(psi, copy=True)
            workspace.boundary_start = xp.array(start, copy=True)
        return workspace

    def _box_blocks(self, count: int) -> int:
        """Blocks of forces_move for ``count`` particles when it takes the box (box_in_move), else 0."""
        return -(-count // self.block) if self.box_in_move else 0

    def positions_changed(self) -> None:
        """Forget what the host knows of the positions since the last build_grid: the next one builds the cell
        table anew (rebuild_every: the drift of the positions is measured only by forces_move) and reads the
        positions for the box (box_in_move: forget the box that forces_move took). The stages that move
        particles in place call it; so must code that writes into a state's position array between steps
        (sph bench's restore does). Without it a table kept for rebuild_every would miss neighbours, and the
        grid of box_in_move would be laid over the old box (the right neighbours, other rounding)."""
        with self.device.context():
            for workspace in list(self._workspaces.values()):
                workspace.table_age = None
                if self.box_in_move:
                    workspace.box_tag.fill(0)

    def adapt_table_schedule(self, max_step_over_radius: float) -> int:
        """Choose how often the cell table is built from how far the fastest particle moves in a step, in
        support radii (|v|_max dt / R, ``sph.solver.max_step_over_radius``): every rebuild_every steps while
        that is below keep_table_below, else every step. Returns the steps per build now in effect.

        A kept table's walk reaches R + D, D the largest displacement since the build, so its candidates grow
        with the speed (tools/count_candidates.py: +4 % at D = 0.015 R, +23 % at 0.09 R) while the build it
        saves costs the same: measured, the kept table gains in a falling sphere and loses in its splash
        (docs/performance.md). sph run calls this at every frame and sph bench at its windows' start; a
        change of schedule builds the table at the next step, where a new schedule starts."""
        keep = float(max_step_over_radius) < self.keep_table_below
        return self.set_table_schedule(self.rebuild_every if keep else 1)

    def set_table_schedule(self, steps: int) -> int:
        """Build the cell table every ``steps`` steps from the next step on (1 to rebuild_every; more is taken
        as rebuild_every), as adapt_table_schedule chooses; a resumed run takes up the schedule its checkpoint
        records. Returns the steps per build now in effect."""
        schedule = max(1, min(int(steps), self.rebuild_every))
        if schedule != self.table_schedule:
            self.table_schedule = schedule
            self.positions_changed()
        return schedule

    def _fluid_capacity(self, count: int) -> int:
        """Cells of the fluid grid's table for ``count`` particles: table_cells per particle, at least 4096."""
        return min(max(int(self.table_cells * count), 4096), MAX_CELLS)

    def drop_pair_list(self) -> None:
        """Run without the pair list from the next ``allocate`` on (sph run does this when the run fits the
        device's memory only without it): the forces pass then walks the cells, the same pairs in the same
        order (bit for bit the same results in the emulation; on the GPU the two loops are different machine
        code, where a multiply-add may be fused differently)."""
        self.pair_list = 0
        self._pairs_owner = None
        self._kernel_sets.clear()   # compiled with the list: the next allocate compiles without it
        self._graph_cache.clear()

    def _pair_words(self, count: int) -> int:
        """int32 words of the pair list for ``count`` particles."""
        return self._pair_words_each() * count

    def _pair_words_each(self) -> int:
        """int32 words of one particle's pair list: pair_list, or with ``pair_short`` two 16-bit entries per
        word in whole groups (of 1 word, or of 4 with ``pair_vector``)."""
        if not self.pair_short:
            return self.pair_list
        group = 4 if self.pair_vector else 1
        return -(-self.pair_list // (2 * group)) * group

    def extra_bytes_per_particle(self) -> int:
        """Device bytes per particle beyond backends/memory.py's estimate of the state and the sort: the pair
        list and its counts: 4 (pair_list + 1) with ``pair_list``, 4 ceil(pair_list / 2) + 4 with ``pair_short``
        (whole 16-byte groups with ``pair_vector``)."""
        if not self.pair_list:
            return 0
        return 4 * self._pair_words_each() + 4

    def cell_table_size(self, count: int, grid: Grid, boundary: bool = False) -> int:
        """Cells of all the cell tables ``allocate`` will hold for ``count`` particles on the domain's ``grid``
        (with boundary particles or not): what the device memory estimate counts (backends/memory.py)."""
        fluid = self._fluid_capacity(count) if self.fluid_grid else grid.cell_count
        return fluid + (grid.cell_count if boundary else 0)

    def _boundary_table(self, boundary, grid: Grid):
        """The boundary particles in this backend's dtype, stably sorted by the cell hash of cells.cuh
        (computed in that dtype, as the kernels and the reference hash, so a particle on a cell face falls in
        the same cell everywhere), their Psi in that order and the start table (C + 1,) int32. Built on the
        host, once."""
        from backends.numpy_ref import cell_coordinates, cell_hash

        if boundary is None or len(boundary.position) == 0:
            return np.zeros((0, 3), self.dtype), np.zeros(0, self.dtype), np.zeros(0, np.int32)
        position = np.ascontiguousarray(boundary.position, dtype=self.dtype)
        psi = np.ascontiguousarray(boundary.psi, dtype=self.dtype)
        if position.ndim != 2 or position.shape[1] != 3 or psi.shape != (len(position),):
            raise ValueError("boundary particles need position (B, 3) and psi (B,)")
        hashes = cell_hash(cell_coordinates(position, grid), grid)
        # By cell, and inside a cell by x (the order the x_window loop needs; the boundary is sorted once).
        x = np.where(np.isnan(position[:, 0]), np.inf, position[:, 0])
        order = np.lexsort((np.arange(len(position)), x, hashes))
        counts = np.bincount(hashes, minlength=grid.cell_count)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        return np.ascontiguousarray(position[order]), np.ascontiguousarray(psi[order]), start

    def upload_terrain(self, terrain):
        """The terrain with its maps as device arrays of the state's dtype (a ``sph.terrain.Terrain``, so
        array-API code such as ``sph.terrain.below_surface`` works on it); the scalars the collision kernel
        needs are read once here, never in the step."""
        host = terrain.astype(self.dtype)
        xp = self.xp
        with self.device.context():
            device_terrain = host.with_arrays(lambda a: xp.array(np.ascontiguousarray(a), copy=True))
        ny, nx = host.heights.shape
        axis_a, axis_b = host.horizontal_axes
        scalars = (nx, ny, float(host.origin[0]), float(host.origin[1]), float(host.spacing[0]),
                   float(host.spacing[1]), axis_a, axis_b, host.up, -float(host.restitution),
                   float(1.0 - host.friction))
        self._terrains[id(device_terrain)] = (device_terrain, scalars)
        return device_terrain

    # --- protocol: the step ---------------------------------------------------------------------------------

    def compile_defines(self) -> dict:
        """The compile-time choices of this backend's options, as the CUDA sources read them (device_math.cuh
        lists them): what ``KernelSet`` compiles with."""
        return {"SPH_FAST_MATH": self.fast_math, "SPH_FLAT_RUNS": self.flat_runs, "SPH_PACKED": self.packed,
                "SPH_FLUID_GRID": self.fluid_grid, "SPH_RUN_LIST": self.run_list,
                "SPH_FAST_SQRT": self.fast_sqrt, "SPH_FAST_ROWS": self.fast_rows,
                "SPH_PREFETCH_ROWS": self.prefetch_rows, "SPH_FTZ_APPROX": self.ftz_approx,
                "SPH_BOX_IN_MOVE": self.box_in_move, "SPH_KEEP_TABLE": self.rebuild_every > 1,
                # Launch bounds were measured in float32; in float64 they spill hundreds of bytes per thread
                # (density 196, forces 464 at the defaults, NVRTC 12.9), so there the compiler chooses.
                "SPH_FORCES_MIN_BLOCKS": self.forces_blocks if self.dtype == np.float32 else 0,
                "SPH_DENSITY_MIN_BLOCKS": self.density_blocks if self.dtype == np.float32 else 0,
                "SPH_PAIR_CAPACITY": self.pair_list,
                "SPH_PAIR_SHORT": self.pair_short, "SPH_PAIR_GROUP": 4 if self.pair_vector else 1,
                # 2 ints per run and thread, within 48 KiB of static shared memory per block: 16 runs
                # (32 KiB) up to 256 threads per block, 6 at 1024
                "SPH_RUN_CAPACITY": min(16, 6144 // self.block),
                "SPH_X_WINDOW": self.x_window, "SPH_COMPACT": self.compact, "SPH_BLOCK": self.block,
                # 48 KiB of static shared memory at most: 32 rows per thread up to 384 threads
                "SPH_COMPACT_CAPACITY": min(32, 12288 // self.block),
                "SPH_PRUNE_ROWS": self.prune_rows, "SPH_DIRECT_LOOP": self.direct_loop}

    def _kernels(self, params: Parameters | None = None) -> KernelSet:
        """The kernels compiled for the smoothing kernel of ``params`` (or of the last ``allocate``: the stages
        that use no smoothing kernel take whichever set is compiled already)."""
        kernel_id = loader.KERNEL_IDS[params.kernel] if params is not None else self._kernel_id
        kernels = self._kernel_sets.get(kernel_id)
        if kernels is None:
            defines = self.compile_defines()
            kernels = self._kernel_sets[kernel_id] = KernelSet(self.device, self.dtype, kernel_id, defines,
                                                               self.block)
            kernels.observer = self._launch_observer
        return kernels

    def observe_launches(self, observer) -> None:
        """Call ``observer(kernel_name)`` right after every kernel launch (None: stop). sph bench uses it to
        put a timing event after each kernel of directly launched stages; within a graph capture the
        observer would be called at capture time only, so the bench never observes a replay."""
        self._launch_observer = observer
        for kernels in self._kernel_sets.values():
            kernels.observer = observer

    def _signature(self, state: ParticleState) -> tuple:
        return tuple(self.device.pointer(a) for a in state.arrays().values())

    def _note(self, state: ParticleState, workspace: Workspace | None = None) -> None:
        if self._recording is not None:
            self._recording.note(state)
            if workspace is not None:
                self._recording.workspaces.setdefault(id(workspace), weakref.ref(workspace))
        if workspace is not None and workspace.count != state.count:
            raise ValueError(f"workspace for {workspace.count} particles used with {state.count}")

    @staticmethod
    def _grid_args(grid: Grid):
        return (*grid.origin, grid.cell_size, *grid.dims)

    def table_kept(self, state: ParticleState, workspace: Workspace) -> bool:
        """True when build_grid may keep the fluid's cell table (rebuild_every): it lists this state's rows,
        fewer than table_schedule steps ago, and only forces_move, which measures how far, has moved them."""
        return self.table_schedule > 1 and workspace.table_state == id(state) and self._keeps_table(workspace)

    def _keeps_table(self, workspace: Workspace) -> bool:
        """True when the next build_grid on the state of this workspace's table keeps the table."""
        return workspace.table_age is not None and workspace.table_age < self.table_schedule

    def _drift_groups(self, workspace: Workspace) -> int:
        """How many steps ago the table was built, as the walks' table_drift reads it (0: this step)."""
        return workspace.table_age or 0

    def build_grid(self, state: ParticleState, grid: Grid, workspace: Workspace) -> None:
        self._note(state, workspace)
        k = self._kernels()
        n, w = state.count, workspace
        if not self.fluid_grid and grid != w.grid:
            raise ValueError("build_grid() was given another grid than allocate()")
        if self.table_kept(state, w):
            return  # the rows stay where they are; the walks widen by the drift since the build
        w.table_age, w.table_state = 0, id(state)
        g = w.grid_box
        table = w.cell_start
        self._pairs_owner = None  # the rows move: a pair list of the last density pass no longer applies
        x, v, _, _ = self._arrays(state)
        with self.device.context():
            if self.fluid_grid:
                # The particles' box, then the grid over it: both on the device, so a captured graph refits
                # the grid at every replayed step. A grid-stride loop of at most 2^18 threads.
                k("bounding_box", min(n, 1 << 18), x, n, w.bounds, w.box_partials, w.box_blocks, w.box_tag)
                lower, upper = w.domain_box
                k("fit_grid", 1, w.bounds, *lower, *upper, w.fit_cell, w.capacity, g, w.table_used)
            # Launched over the table's capacity (a captured graph keeps its launch sizes); the kernels read
            # from table_used how much of it this step's grid covers.
            k("clear_table", -(-table.shape[0] // 4), table, table.shape[0], w.table_used, w.drift)
            k("hash_count", n, x, n, g, table)
            self._exclusive_scan(k, table, table, w.tile_sums, w.table_used)
            k("scatter_to_cells", n, x, n, g, table, w.slots)
            if self.reorder:
                k("reorder_by_cell", n, w.slots, table, n, g, 1, x, v, state.id,
                  w.spare_position, w.spare_velocity, w.spare_id, w.order)
                self._swap_moved(state, w, x, v)
                state.id, w.spare_id = w.spare_id, state.id
            else:
                k("reorder_by_cell", n, w.slots, table, n, g, 0, x, v, state.id, x, v, state.id, w.order)

    @staticmethod
    def _exclusive_scan(k: KernelSet, count, start, tile_sums, used) -> None:
        """start = exclusive prefix sum of count (length C + 1, may be the same array) over its first used[0]
        entries (``used`` a (1,) device array), three launches sized for all of it."""
        size = int(count.shape[0])
        tiles = int(tile_sums.shape[0])
        threads = loader.SCAN_THREADS
        k("scan_tile_sums", 0, count, size, used, tile_sums, blocks=tiles, block=threads)
        k("scan_tile_offsets", 0, tile_sums, size, used, blocks=1, block=threads)
        k("scan_tiles", 0, count, size, used, tile_sums, start, blocks=tiles, block=threads)

    def density_pressure(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        self._note(state, workspace)
        k = self._kernels(params)
        n, w, R = state.count, workspace, params.support_radius
        x, _, rho, p = self._arrays(state)
        with self.device.context():
            k("density_pressure", n, x, w.order, w.indirect, w.cell_start, n, w.grid_box,
              *self._grid_args(w.grid), R, w.grid.cell_size ** 2, params.particle_mass, params.stiffness,
              params.rest_density, int(params.clamp_negative_pressure), *w.boundary_args, rho, p,
              w.pairs, w.pair_count, w.drift, self._drift_groups(w))
        self._pairs_owner = (id(w), self.device.pointer(x)) if self.pair_list else None

    def _force_inputs(self, state: ParticleState, params: Parameters, w: Workspace) -> tuple:
        """The arguments of forces and forces_move up to the acceleration (loader.FORCE_INPUTS)."""
        R, g = params.support_radius, params.gravity
        x, v, rho, p = self._arrays(state)
        return (x, v, rho, p, w.order, w.indirect, w.cell_start, state.count, w.grid_box, *self._grid_args(w.grid),
                R, w.grid.cell_size ** 2, params.particle_mass, params.viscosity * params.particle_mass,
                g[0], g[1], g[2], _pressure_form(params), *w.boundary_args, w.pairs, w.pair_count,
                int(self.pair_list_current(state, w)), w.drift, self._drift_groups(w))

    def forces(self, state: ParticleState, params: Parameters, workspace: Workspace) -> None:
        self._note(state, workspace)
        k = self._kernels(params)
        with self.device.context():
            k("forces", state.count, *self._force_inputs(state, params, workspace), state.acceleration)

    def forces_and_move(self, state: ParticleState, params: Parameters, workspace: Workspace, terrain) -> None:
        """forces, then move_particles; with ``fused_forces`` one kernel (forces_move) does all of it, particle
        by particle, writing the moved particles to the second set of buffers, which become the state's."""
        if not self.fused_forces:
            self.forces(state, params, workspace)
            self.move_particles(state, params, terrain)
            return
        self._note(state, workspace)
        k = self._kernels(params)
        w = workspace
        x, v, _, _ = self._arrays(state)
        # A walk after this step may use the same table (rebuild_every): this step's drift goes to its group.
        # Noted even on the schedule's last step, whose next build_grid builds anew: a walk called without
        # that build (neighbour_lists, a stage called directly) still needs it.
        # Noted on every schedule of a program that keeps tables (table_schedule 1 too), so that walks over the
        # last table stay right whatever the schedule.
        age = w.table_age if self.rebuild_every > 1 and w.table_state == id(state) else None
        note_group = age if age is not None and age < DRIFT_GROUPS else -1
        with self.device.context():
            k("forces_move", state.count, *self._force_inputs(state, params, w), state.acceleration, params.dt,
              int(terrain is not None), *self._terrain_args_or_placeholders(terrain, state),
              *params.domain_min, *params.domain_max, -params.wall_restitution, w.spare_position, w.spare_velocity,
              int(self.box_in_move), w.box_partials, w.box_tag, note_group)
        self._pairs_owner = None  # the particles moved
        if age is not None:
            w.table_age = age + 1
        self._swap_moved(state, w, x, v)

    def _swap_moved(self, state: ParticleState, w: Workspace, x, v) -> None:
        """The second buffers, which hold the moved particles, become the state's; the old ones the spares."""
        if self.packed:
            x4, v4 = w.spare_position, w.spare_velocity
            state.position, state.density = x4[:, :3], x4[:, 3]
            state.velocity, state.pressure = v4[:, :3], v4[:, 3]
            w.spare_position, w.spare_velocity = x, v
        else:
            state.position, w.spare_position = w.spare_position, state.position
            state.velocity, w.spare_velocity = w.spare_velocity, state.velocity

    def pair_list_current(self, state: ParticleState, workspace: Workspace) -> bool:
        """True when the last density pass ran on this workspace and this state's position buffer and no stage
        has moved rows or positions since (build_grid, integrate, collide): forces may then use its list."""
        return self._pairs_owner == (id(workspace), self.device.pointer(self._arrays(state)[0]))

    def _moving(self, state: ParticleState):
        """What a stage that moves the particles needs: the kernels, N, and the position and velocity arrays.
        The pair list of the last density pass, and a box that forces_move took, no longer apply."""
        self._pairs_owner = None
        self.positions_changed()
        self._note(state)
        x, v, _, _ = self._arrays(state)
        return self._kernels(), state.count, x, v

    def integrate(self, state: ParticleState, params: Parameters) -> None:
        k, n, x, v = self._moving(state)
        with self.device.context():
            k("integrate", n if self.packed else 3 * n, x, v, state.acceleration, n, params.dt)

    def _terrain_args(self, terrain) -> tuple:
        """The terrain arguments of the collision kernels (maps, sizes, origin, spacing, axes, -e, 1 - f)."""
        entry = self._terrains.get(id(terrain))
        if entry is None or entry[0] is not terrain:
            raise ValueError("collide() was given a terrain that upload_terrain() did not return")
        return (terrain.heights, terrain.normals, *entry[1])

    def _terrain_args_or_placeholders(self, terrain, state: ParticleState) -> tuple:
        """The terrain arguments, or without terrain placeholders that the kernels never read (terrain flag 0)."""
        if terrain is not None:
            return self._terrain_args(terrain)
        a = state.acceleration
        return (a, a, 2, 2, 0.0, 0.0, 1.0, 1.0, 0, 1, 2, 0.0, 1.0)

    def move_particles(self, state: ParticleState, params: Parameters, terrain) -> None:
        """integrate, then collide; with ``fused_move`` one kernel does both, particle by particle."""
        if not self.fused_move:
            self.integrate(state, params)
            self.collide(state, params, terrain)
            return
        k, n, x, v = self._moving(state)
        with self.device.context():
            lo, hi = params.domain_min, params.domain_max
            k("integrate_collide", n, x, v, state.acceleration, n, params.dt, int(terrain is not None),
              *self._terrain_args_or_placeholders(terrain, state), *lo, *hi, -params.wall_restitution)

    def collide(self, state: ParticleState, params: Parameters, terrain) -> None:
        k, n, x, v = self._moving(state)
        with self.device.context():
            if terrain is not None:
                terrain_args = self._terrain_args(terrain)
            lo, hi = params.domain_min, params.domain_max
            if terrain is not None and self.fused_collide:
                k("collide_terrain_box", n, x, v, n, *terrain_args, *lo, *hi, -params.wall_restitution)
                return
            if terrain is not None:
                k("collide_terrain", n, x, v, n, *terrain_args)
            k("collide_box", n, x, v, n, *lo, *hi, -params.wall_restitution)

    # --- protocol: many steps -----------------------------------------------------------------------------

    @property
    def step_period(self) -> int:
        """Steps after which the buffers a step uses and the table schedule come back: a captured graph holds
        that many (or fewer) steps, so runs of a multiple of it replay graphs only."""
        return 2 * self.table_schedule

    def _workspace_phase(self, workspace: Workspace | None) -> tuple:
        """Where a workspace is in its table schedule (rebuild_every): a graph bakes in which steps build the
        table and which keep it, so it may replay only from the phase it was captured in, on the schedule it
        was captured on (table_schedule)."""
        if workspace is None:
            return (None,)
        if self.table_schedule == 1:
            return ()
        phase = (workspace.table_age, workspace.table_state) if self._keeps_table(workspace) else (-1, 0)
        return (self.table_schedule, *phase)

    def _phase_now(self, keys) -> tuple:
        """((key, phase), ...) of the workspaces with these keys, as _GraphEntry.phase holds them."""
        return tuple(sorted((key, self._workspace_phase(self._workspaces.get(key))) for key in keys))

    def repeat(self, stages, steps: int) -> None:
        """Run ``stages`` ``steps`` times: by replaying a captured CUDA graph of one or more steps."""
        if steps <= 0:
            return
        if not self.graphs:
            with self.device.context():
                for _ in range(steps):
                    stages()
            return
        done = 0
        if self.table_schedule > 1 and any(w.table_age == 0 for w in self._workspaces.values()):
            # A table built but not yet stepped on (Solver.refresh_fields, sph bench's neighbour count) is a
            # phase the schedule never comes back to: one step directly, and the graphs start from the next.
            with self.device.context():
                stages()
            done = 1
        while done < steps:
            entry = self._find_graph(stages) or self._capture(stages)
            left = steps - done
            if left < entry.steps:
                with self.device.context():
                    stages()
                done += 1
                continue
            replays = left // entry.steps
            for _ in range(replays):
                self.device.launch_graph(entry.graph)
            done += replays * entry.steps

    @staticmethod
    def _graph_key(stages):
        owner = getattr(stages, "__self__", None)
        return (id(owner) if owner is not None else 0, getattr(stages, "__func__", stages)), owner

    def _find_graph(self, stages) -> _GraphEntry | None:
        key, owner = self._graph_key(stages)
        entries = self._graph_cache.get(key, [])
        alive = [e for e in entries if e.owner is None or e.owner() is not None]
        if owner is not None:
            alive = [e for e in alive if e.owner is not None and e.owner() is owner]
        self._graph_cache[key] = alive
        for entry in alive:
            if entry.phase == self._phase_now(key for key, _ in entry.phase) and entry.valid(self._signature):
                return entry
        return None

    def _capture(self, stages) -> _GraphEntry:
        """Capture steps until the state is back in the buffers it started in and the table schedule back in
        its phase: one step, two when one step leaves the state in the other set of buffers, up to
        step_period with rebuild_every (a step that keeps the table swaps the buffers once, one that builds
        it twice)."""
        record = _CaptureRecord(self._signature)
        start = {key: self._workspace_phase(w) for key, w in self._workspaces.items()}
        self._recording = record
        steps = 0
        back = False
        with self.device.context():
            self.device.begin_capture()
            try:
                while steps < self.step_period and not back:
                    stages()
                    steps += 1
                    back = record.periodic() and all(self._workspace_phase(self._workspaces.get(key)) == start.get(key)
                                                     for key in record.workspaces)
            finally:
                self._recording = None
                graph = self.device.end_capture()
        if not back:
            raise RuntimeError(f"the step does not bring the state's buffers back after {steps} steps; "
                               "run with graphs=False")
        key, owner = self._graph_key(stages)
        entry = _GraphEntry(graph=graph, steps=steps, owner=weakref.ref(owner) if owner is not None else None,
                            states=[(ref, pointers) for ref, pointers in record.states.values()],
                            phase=tuple(sorted((key, start.get(key, (None,))) for key in record.workspaces)))
        entries = self._graph_cache.setdefault(key, [])
        entries.append(entry)
        # Every phase of either schedule (adapt_table_schedule) and parity of the buffers a run may start a
        # graph from, with room to spare.
        del entries[:-max(4, 4 * self.rebuild_every + 2)]
        return entry

    # --- inspection (tests, sph bench) ----------------------------------------------------------------------

    def neighbour_lists(self, state: ParticleState, grid: Grid, workspace: Workspace, radius: float | None = None,
                        capacity: int = 64):
        """Neighbours of every row (itself included) within ``radius`` (default: the cell size of ``grid``,
        the support radius), from the cell table of the last ``build_grid``: host arrays counts (N,) and rows
        (N, capacity), -1 padded; rows index the state's current rows. Without fluid_grid ``radius`` may not
        exceed the cell size (the 27 cells hold no farther neighbour)."""
        n = state.count
        radius = grid.cell_size if radius is None else radius
        if not self.fluid_grid and radius > grid.cell_size:
            raise ValueError(f"radius {radius} exceeds the cell size {grid.cell_size} of the 27-cell search")
        xp = self.xp
        k = self._kernels()
        with self.device.context():
            counts = xp.zeros(n, dtype=np.int32)
            rows = xp.full((n, max(capacity, 1)), -1, dtype=np.int32)
            k("neighbour_list", n, self._arrays(state)[0], workspace.order, workspace.indirect, workspace.cell_start, n,
              workspace.grid_box, radius * radius, capacity, counts, rows, workspace.drift,
              self._drift_groups(workspace), grid.cell_size)
            return self.to_numpy(counts), self.to_numpy(rows)

    def search_overrun(self, workspace: Workspace) -> bool:
        """True when, since the last call, a walk over a kept table (rebuild_every) met a drift beyond the
        support radius and walked only that far, so that neighbours may have been missed: particles moved
        more than R since the table was built, which the run's health check reports as a blow-up."""
        if self.rebuild_every == 1:
            return False
        with self.device.context():
            flag = int(self.to_numpy(workspace.drift[-1:])[0])
            if flag:
                workspace.drift[-1:] = 0
        return bool(flag)

    def pair_list_overflow(self, workspace: Workspace) -> float | None:
        """Fraction of the particles whose neighbours did not fit the pair list in the last density pass (the
        forces pass walked the cells for them: slower, same pairs); None without a list. Compressed fluid
        (an impact) raises it; a larger ``pair_list`` lowers it."""
        if not self.pair_list:
            return None
        with self.device.context():
            overflowed = int((workspace.pair_count == PAIR_OVERFLOW).sum())
        return overflowed / max(workspace.count, 1)

    def table_grid(self, workspace: Workspace) -> Grid:
        """The grid of the fluid's cell table as the last ``build_grid`` left it (with fluid_grid, the one
        fit_grid laid over the particles; else the domain's)."""
        box = self.to_numpy(workspace.grid_box).astype(np.float64)
        return Grid(tuple(float(v) for v in box[:3]), float(box[3]), tuple(int(v) for v in box[4:7]))

    def mean_neighbours(self, state: ParticleState, grid: Grid, workspace: Workspace) -> float:
        """Mean number of neighbours per particle within the support radius, itself not counted."""
        counts, _ = self.neighbour_lists(state, grid, workspace, capacity=0)
        return float(np.mean(counts)) - 1.0 if len(counts) else 0.0
