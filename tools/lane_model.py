"""How many lanes of a warp a fluid walk keeps busy, modelled on the host for a case's seeded state.

The GPU backend runs one thread per fluid particle, 32 consecutive particles (in cell order) per warp, and
the lanes of a warp walk their own rows of cells in lockstep by loop index. A pair body is executed by the
warp whenever any of its lanes needs it, so the body's cost is set by the busiest lane. This tool lays the
fluid's grid (cells of R/2 over the particles' box, as fit_grid does), lists each particle's rows and runs
as cells.cuh for_each_neighbour_pruned visits them, finds its fluid neighbours by distance, and counts,
per warp, the body and test iterations of the walk's forms:

- the body inside the distance test (cells.cuh Visit::each): a body at every slot index of a row where any
  lane's candidate is a neighbour (its tests counted as the masked form's);
- 32 candidates tested into a bit mask per row, then the bodies over it (Visit::masked): per chunk, as many
  bodies as the lane with the most neighbours there;
- a queue of Q neighbours per lane filled across rows, then drained (not built): per round, as many tests as
  the lane that needs the most to find Q, and min(Q, left) bodies;
- the ideal: each warp as many bodies as its lane with the most neighbours in all.

    python tools/lane_model.py cases/dam_break_obstacle.toml [--set KEY=VALUE ...] [--queues 8,16,32]
                               [--x-subdivision N]   (cells of R / 2 / N along x, as the backend's option)

It counts iterations, not time: a body of the weakly compressible formulation is about 120 instructions, a
test about 16 (tools/kernel_registers.py --sass), and docs/performance.md compares the counts with the
GPU's. Boundary particles and the kept table's drift margin are left out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from count_candidates import clamped, gap  # noqa: E402  (the pruned walk's cell arithmetic, cells.cuh)
from sph.commands.run import parse_overrides  # noqa: E402
from sph.config import load_case  # noqa: E402
from sph.seeding import seed_particles  # noqa: E402

WARP = 32


def sorted_fluid(position: np.ndarray, support_radius: float, x_subdivision: int = 1):
    """Positions in cell order of a grid of cells R/2 over their box (R / 2 / x_subdivision along x), the
    table start (C + 1,), the grid's origin, cell sizes (3,) and dims: the layout the GPU's fluid table has
    (inside a cell by x, a fixed order)."""
    cell = support_radius / 2 / np.array([x_subdivision, 1.0, 1.0])
    lower = position.min(axis=0)
    dims = np.maximum(1, np.ceil((position.max(axis=0) - lower) / cell).astype(np.int64) + 1)
    coords = np.clip(np.floor((position - lower) / cell).astype(np.int64), 0, dims - 1)
    hashes = coords[:, 0] + dims[0] * (coords[:, 1] + dims[1] * coords[:, 2])
    order = np.lexsort((position[:, 0], hashes))
    start = np.concatenate([[0], np.cumsum(np.bincount(hashes, minlength=int(np.prod(dims))))])
    return position[order], start, lower, cell, dims


def rows_of(position, start, lower, cell, dims, support_radius):
    """Each particle's rows as the pruned walk visits them: a list over the row index (z outer, then y, at
    most 6 x 6 for cells of R/2, whose reach is a little over 2 cells) of (begin, end) slot arrays (n,), empty
    runs where the row is not walked. ``cell`` (3,): the cells along x may be finer (a row's half-width, in
    cells along y and z, spans cell[1] / cell[0] times as many along x)."""
    f = (position - lower) / cell
    x_cells = cell[1] / cell[0]
    reach = support_radius / cell[1] * 1.00001 + 0.001
    z_lo, z_hi = clamped(f[:, 2] - reach, dims[2]), clamped(f[:, 2] + reach, dims[2])
    y_lo, y_hi = clamped(f[:, 1] - reach, dims[1]), clamped(f[:, 1] + reach, dims[1])
    span = int(np.ceil(2 * reach)) + 1
    rows = []
    for kz in range(span):
        z = z_lo + kz
        for ky in range(span):
            y = y_lo + ky
            half2 = reach ** 2 - gap(f[:, 2], z, dims[2]) ** 2 - gap(f[:, 1], y, dims[1]) ** 2
            walked = (z <= z_hi) & (y <= y_hi) & (half2 > 0)
            half = np.sqrt(np.maximum(half2, 0.0))
            row = dims[0] * (np.minimum(y, dims[1] - 1) + dims[1] * np.minimum(z, dims[2] - 1))
            begin = np.where(walked, start[row + clamped(f[:, 0] - x_cells * half, dims[0])], 0)
            end = np.where(walked, start[row + clamped(f[:, 0] + x_cells * half, dims[0]) + 1], 0)
            rows.append((begin, end))
    return rows


def model(position: np.ndarray, support_radius: float, queues=(8, 16, 32), x_subdivision: int = 1) -> dict:
    """The iteration counts per warp of each walk form (module docstring), and the mean candidates and
    neighbours per particle."""
    position, start, lower, cell, dims = sorted_fluid(np.asarray(position, dtype=np.float64), support_radius,
                                                      x_subdivision)
    n = len(position) // WARP * WARP
    radius2 = support_radius ** 2
    rows = rows_of(position, start, lower, cell, dims, support_radius)
    longest = max(int((end - begin).max()) for begin, end in rows)
    chunks = (longest + WARP - 1) // WARP
    each_bodies = masked_bodies = masked_tests = 0
    stream_particle, stream_place = [], []
    offset = np.zeros(len(position), np.int64)
    candidates = np.zeros(len(position), np.int64)
    for begin, end in rows:
        length = end - begin
        hits = np.zeros((longest, len(position)), bool)
        for t in range(longest):
            lanes = np.nonzero(t < length)[0]
            if len(lanes) == 0:
                break
            d = position[begin[lanes] + t] - position[lanes]
            neighbour = (d * d).sum(axis=1) < radius2
            hits[t, lanes] = neighbour
            stream_particle.append(lanes[neighbour])
            stream_place.append(offset[lanes[neighbour]] + t)
        by_warp = hits[:, :n].reshape(longest, n // WARP, WARP)
        each_bodies += by_warp.any(axis=2).sum()
        tested = np.arange(longest)[:, None] < length[None, :n]
        for c in range(chunks):
            part = slice(c * WARP, (c + 1) * WARP)
            masked_bodies += by_warp[part].sum(axis=0).max(axis=1).sum()
            masked_tests += tested[part].reshape(-1, n // WARP, WARP).sum(axis=0).max(axis=1).sum()
        offset += length
        candidates += length
    particle = np.concatenate(stream_particle)
    place = np.concatenate(stream_place)
    order = np.lexsort((place, particle))
    particle, place = particle[order], place[order]
    first = np.searchsorted(particle, np.arange(len(position) + 1))
    neighbours = np.diff(first)
    warps = n // WARP
    result = {"particles": int(len(position)), "candidates": float(candidates.mean()),
              "neighbours": float(neighbours.mean()),
              "each": {"bodies": each_bodies / warps, "tests": masked_tests / warps},
              "masked": {"bodies": masked_bodies / warps, "tests": masked_tests / warps},
              "ideal": {"bodies": float(neighbours[:n].reshape(warps, WARP).max(axis=1).mean())}}
    for q in queues:
        tests = bodies = 0
        for w in range(warps):
            cuts, found = [], []
            for lane in range(w * WARP, (w + 1) * WARP):
                places = place[first[lane]:first[lane + 1]]
                ends = list(places[q - 1::q] + 1)
                if not ends or ends[-1] < candidates[lane]:
                    ends.append(candidates[lane])
                cuts.append(ends)
                found.append(len(places))
            before = np.zeros(WARP)
            for r in range(max(len(c) for c in cuts)):
                now = np.array([c[min(r, len(c) - 1)] for c in cuts])
                tests += (now - before).max()
                before = now
                bodies += max(min(q, max(0, k - r * q)) for k in found)
        result[f"queue {q}"] = {"bodies": bodies / warps, "tests": tests / warps}
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--queues", default="8,16,32", help="queue lengths Q to model, comma-separated")
    parser.add_argument("--x-subdivision", type=int, default=1,
                        help="cells along x per cell of R/2 (1 to 4; the backend chooses 4 for many neighbours)")
    args = parser.parse_args(argv)
    case = load_case(args.case, overrides=parse_overrides(args.overrides))
    state = seed_particles(case)
    queues = tuple(int(q) for q in args.queues.split(",") if q)
    result = model(np.asarray(state.position), case.fluid.support_radius, queues, args.x_subdivision)
    print(f"{result['particles']:,} fluid particles: {result['candidates']:.1f} candidates, "
          f"{result['neighbours']:.1f} fluid neighbours each; per warp of {WARP}:")
    for name, figures in result.items():
        if not isinstance(figures, dict):
            continue
        tests = f", {figures['tests']:.1f} tests" if "tests" in figures else ""
        busy = result["neighbours"] / figures["bodies"]
        print(f"  {name:>10}: {figures['bodies']:.1f} bodies ({busy:.1%} of the lanes busy in them){tests}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
