// The uniform grids of the neighbour search: the fluid's (fitted to the particles' box every step, cells of
// R/2, along x SPH_X_SUBDIVISION times finer: neighbours.cu fit_grid) and the boundary's (the domain's box, sph.model.Grid, in cells of R/2 or R), over
// which the boundary particles' static table lies. Cell (ix, iy, iz) has hash ix + nx (iy + ny iz), x fastest,
// so consecutive cells of one row are consecutive hashes. With particles sorted by hash and the dense table
// start[c] = first sorted slot of cell c (start[C] = N), the particles of cells x_lo..x_hi of a row are the
// one run start[row + x_lo] .. start[row + x_hi + 1]. On either grid the loop visits the rows within R and in
// each row the run of cells within R (for_each_neighbour_pruned). Particle data are in cell order
// (neighbours.cu reorder_by_cell), so sorted slot k is row k.
#pragma once

#include "device_math.cuh"

template <typename T>
struct GridSpec {
    T origin_x, origin_y, origin_z;  // m
    T cell_size;                     // m
    int nx, ny, nz;                  // cells along each axis
};

// The fluid's grid is read from device memory, where fit_grid (neighbours.cu) writes it every step: 7 values
// of the state's float type, origin x, y, z (m), cell size (m),
// nx, ny, nz (whole numbers, at most 2^24 each, so exact in float32).
template <typename T>
SPH_INLINE GridSpec<T> load_grid(const T* SPH_RESTRICT box) {
    return {box[0], box[1], box[2], box[3], static_cast<int>(box[4]), static_cast<int>(box[5]),
            static_cast<int>(box[6])};
}

// Cell index along one axis, as backends.numpy_ref.cell_coordinates computes it: floor((x - o) / cell)
// in the state's float type, clamped into the grid (a particle on the far wall is in the last cell).
template <typename T>
SPH_INLINE int cell_coordinate(T x, T origin, T cell_size, int cells) {
    const T f = sph_floor((x - origin) / cell_size);
    // Compare in floating point first: a huge or NaN coordinate must not overflow the int conversion.
    if (!(f >= T(0))) return 0;
    if (f >= T(cells - 1)) return cells - 1;
    return static_cast<int>(f);
}

// The fluid's grid may have finer cells along x than along y and z: cell_size / SPH_X_SUBDIVISION
// (CupyBackend's x_subdivision, compile-time so that the default program is the one of cubic cells). A row's
// run of cells then ends closer to the sphere of R: fewer candidates for more cells in the table. The
// boundary's static table keeps cubic cells (X = 1 below). grid_box's nx counts the fine cells.
#ifndef SPH_X_SUBDIVISION
#define SPH_X_SUBDIVISION 1
#endif

// The cells' size along x (m) on a grid of X cells along x per cell_size (1: cubic cells).
template <int X, typename T>
SPH_INLINE T x_cell_size(const GridSpec<T>& g) {
    return X == 1 ? g.cell_size : g.cell_size / T(X);
}

// Cell hash on a grid of X cells along x per cell_size.
template <int X = 1, typename T>
SPH_INLINE int cell_hash(T x, T y, T z, const GridSpec<T>& g) {
    const int ix = cell_coordinate(x, g.origin_x, x_cell_size<X>(g), g.nx);
    const int iy = cell_coordinate(y, g.origin_y, g.cell_size, g.ny);
    const int iz = cell_coordinate(z, g.origin_z, g.cell_size, g.nz);
    return ix + g.nx * (iy + g.ny * iz);
}

// The separation x_i - x_j of particle i from row j and its squared length (returned): one expression for
// every loop that hands pairs to a body, so that the pair list's loop sees the walk's numbers bit for bit.
template <typename T>
SPH_INLINE T separation(const T* SPH_RESTRICT pos, int j, T xi, T yi, T zi, T& dx, T& dy, T& dz) {
    const T xj = pos[3 * j], yj = pos[3 * j + 1], zj = pos[3 * j + 2];
    dx = xi - xj;
    dy = yi - yj;
    dz = zi - zj;
    return dx * dx + dy * dy + dz * dz;
}

// How a walk visits the candidates of a run of sorted slots (= rows) begin .. end - 1: body(j, dx, dy, dz,
// r2) for each j with r2 < radius2, in increasing slot order, either way.
//   Visit::each    the body inside the distance test: for light bodies (the density sum, the dynamic
//                  boundary's rate, Akinci's boundary terms), where the masked form's extra work costs more
//                  than it saves (the paper's case at 4e6: density_pressure 0.755 -> 0.866 ms masked, H100).
//   Visit::masked  the distances of up to 32 slots tested first, into a bit mask, then the body over its set
//                  bits: for the force sums that walk (the clocked step's forces, forces_move without the pair
//                  list, the dynamic boundary's forces; the weakly compressible pair body is about 100
//                  instructions). A warp's lanes walk different runs, so a body inside the test runs at every
//                  slot where any lane has a neighbour, with only those lanes active; over the mask the lanes
//                  run their own neighbours' bodies together, as many per chunk as its lane with the most
//                  neighbours there has (SPHERIC 2 at dp = 0.01, 240 neighbours of 620 candidates: forces
//                  1.869 -> 1.652 ms; the paper's case with pair_list=0 at 1e4: +7.8 % steps/s; H100).
//                  The body's separation is the test's expression again, so it sees the same numbers.
enum class Visit { each, masked };

template <Visit V, typename T, typename Body>
SPH_INLINE void visit_run(const T* SPH_RESTRICT pos, int begin, int end, T xi, T yi, T zi, T radius2, Body& body) {
    if (V == Visit::each) {
        for (int j = begin; j < end; ++j) {
            T dx, dy, dz;
            const T r2 = separation(pos, j, xi, yi, zi, dx, dy, dz);
            if (r2 < radius2) body(j, dx, dy, dz, r2);
        }
        return;
    }
    for (int base = begin; base < end; base += 32) {
        const int count = end - base < 32 ? end - base : 32;
        unsigned int within = 0u;
        for (int k = 0; k < count; ++k) {
            T dx, dy, dz;
            if (separation(pos, base + k, xi, yi, zi, dx, dy, dz) < radius2) within |= 1u << k;
        }
        while (within != 0u) {
            const int j = base + sph_lowest_bit(within);
            within &= within - 1u;
            T dx, dy, dz;
            const T r2 = separation(pos, j, xi, yi, zi, dx, dy, dz);
            body(j, dx, dy, dz, r2);
        }
    }
}

// The pair list (SPH_PAIR_CAPACITY > 0): density_pressure notes each particle's neighbours as its walk finds
// them, and forces runs over the note instead of walking the cells again. The note is 16-bit steps between
// consecutive neighbours' slots, SPH_PAIR_CAPACITY entries: the walk visits slots in increasing order (z rows
// outer, then y rows, each run ascending; rows are consecutive in hash order), so each step is positive: one
// entry below 2^15 (steps inside a row and to the next row), else two (bit 15 set, then the low 16 bits: the
// jumps to the next z layer of cells, and the first neighbour, whose step is counted from slot 0). Two
// entries per 32-bit word, low half first; word q of particle i at q N + i, so the lanes of a warp, at the
// same q, touch consecutive words. The writer holds a word's low half in a register until the high half comes.
// A particle whose neighbours do not fit is marked (count SPH_PAIR_OVERFLOW) and walks in forces.
#define SPH_PAIR_OVERFLOW 0x7fffffff

struct PairWriter {
    unsigned int* word;     // the word the next entry goes into
    unsigned int low;       // its low half, when `used` is odd
    int used;               // entries written
    int previous;           // slot of the last neighbour written (0 before the first)
    bool fits;
    long long stride;       // words from one word of a particle to its next
    int found;              // neighbours found (all of them)
};

SPH_INLINE PairWriter pair_writer(int* pairs, long long n, long long i) {
    PairWriter w;
    w.word = reinterpret_cast<unsigned int*>(pairs) + i;
    w.low = 0u;
    w.used = 0;
    w.previous = 0;
    w.fits = true;
    w.stride = n;
    w.found = 0;
    return w;
}

SPH_INLINE void push_entry(PairWriter& w, unsigned int entry) {
    if (w.used & 1) {
        *w.word = w.low | (entry << 16);
        w.word += w.stride;
    } else {
        w.low = entry;
    }
    w.used += 1;
}

SPH_INLINE void write_pair(PairWriter& w, int j) {
    const int step = j - w.previous;
    if (step >= 0 && step < 0x8000 && w.used < SPH_PAIR_CAPACITY) {
        push_entry(w, static_cast<unsigned int>(step));
    } else if (step >= 0x8000 && w.used + 1 < SPH_PAIR_CAPACITY) {
        push_entry(w, 0x8000u | static_cast<unsigned int>(step >> 16));
        push_entry(w, static_cast<unsigned int>(step & 0xffff));
    } else {
        w.fits = false;
    }
    w.previous = j;
    w.found += 1;
}

// Stores the half-filled last word and returns the count forces reads: the neighbours, or SPH_PAIR_OVERFLOW
// when they did not all fit.
SPH_INLINE int finish_pairs(PairWriter& w) {
    if (w.used % 2 != 0) *w.word = w.low;
    return w.fits ? w.found : SPH_PAIR_OVERFLOW;
}

// body(j, dx, dy, dz, r2) for the `listed` neighbours of particle i that density_pressure noted, in its
// order, with r2 from visit_run's `separation`: the forces pass sees the walk's pairs in the walk's
// order with the walk's numbers.
template <typename T, typename Body>
SPH_INLINE void for_each_listed_neighbour(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT pairs, int listed,
                                          long long n, long long i, T xi, T yi, T zi, Body body) {
    const unsigned int* word = reinterpret_cast<const unsigned int*>(pairs) + i;
    int taken = 0;
    unsigned int held = 0u;  // the word whose high half is the next entry, when `taken` is odd
    auto next_entry = [&]() -> int {
        unsigned int entry;
        if (taken & 1) {
            entry = held >> 16;
        } else {
            held = *word;
            word += n;
            entry = held & 0xffffu;
        }
        ++taken;
        return static_cast<int>(entry);
    };
    int j = 0;
    for (int q = 0; q < listed; ++q) {
        int step = next_entry();
        if (step & 0x8000) step = ((step & 0x7fff) << 16) | next_entry();
        j += step;
        T dx, dy, dz;
        const T r2 = separation(pos, j, xi, yi, zi, dx, dy, dz);
        body(j, dx, dy, dz, r2);
    }
}

// Cell coordinate of a fractional cell position f = (x - origin) / cell, clamped into 0..cells-1 as
// cell_coordinate clamps (NaN -> 0).
template <typename T>
SPH_INLINE int clamped_cell(T f, int cells) {
    if (!(f >= T(0))) return 0;
    if (f >= T(cells - 1)) return cells - 1;
    return static_cast<int>(sph_floor(f));
}

// Distance, in cells, from the fractional position f to cell k of an axis of `cells` cells. The first and
// the last cell reach to infinity on their outer side: cell_coordinate clamps the particles beyond the grid
// into them.
template <typename T>
SPH_INLINE T cell_gap(T f, int k, int cells) {
    if (k > 0 && f < T(k)) return T(k) - f;
    if (k < cells - 1 && f > T(k + 1)) return f - T(k + 1);
    return T(0);
}

// The neighbour loop over a grid whose cells may be smaller than R (R / 2: the fluid's, fit_grid, and the
// boundary's): every row of cells (y, z) within reach, and in each row only the run of cells that the sphere
// of radius R about the particle reaches. In cell units, with f = (x - origin) / cell per axis:
// a row at gaps g_y, g_z from the particle holds a neighbour only if g_y^2 + g_z^2 < rho^2, rho = R / cell,
// and then only in the cells of floor(f_x - w) .. floor(f_x + w), w = sqrt(rho^2 - g_y^2 - g_z^2): the
// cells whose box lies within R. With cells of R / 2 the candidates examined are about 2 times the
// neighbours (5 times with cells of R and 27 cells; tools/count_candidates.py). rho carries a margin above
// the rounding of f, so no pair with fl(r^2) < R^2 is pruned (the distance test decides, as everywhere):
// each f is off by at most a few ulps of the largest cell coordinate, n eps for a grid of n cells along an
// axis, and an error d in the gaps and in f_x is covered by a margin m on rho with m >= 2 d (expand
// rho^2 - g_y^2 - g_z^2 >= dx^2 with every term off by d). The margin is 1e-5 relative, plus 1e-3 cell, plus
// 8 n eps: 0.03 cells on a float32 grid of 34 000 cells, where a fixed 1e-3 lost pairs at r = 0.9998 R.
// `margin` (m) widens the cells visited, not the distance test: the distance the particles may have moved
// since the table was built (table_drift below). Fixed order: z rows (outer), y rows, then the run's slots.
// On a grid of X cells along x per cell_size (cell_hash), f_x is in those cells and a row's half-width w,
// in cells of cell_size, spans X w of them (the margins scale with it).
template <Visit V, int X = 1, typename T, typename Body>
SPH_INLINE void for_each_neighbour_pruned(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT start,
                                          const GridSpec<T>& g, T xi, T yi, T zi, T radius2, T margin, Body body) {
    const T fx = (xi - g.origin_x) / x_cell_size<X>(g);
    const T fy = (yi - g.origin_y) / g.cell_size;
    const T fz = (zi - g.origin_z) / g.cell_size;
    const int longest = g.nx > g.ny ? (g.nx > g.nz ? g.nx : g.nz) : (g.ny > g.nz ? g.ny : g.nz);
    const T reach = (sph_sqrt(radius2) + margin) / g.cell_size * T(1.00001) + T(0.001) +
                    T(8) * sph_epsilon<T>() * T(longest);
    const T reach2 = reach * reach;
    const int z_lo = clamped_cell(fz - reach, g.nz), z_hi = clamped_cell(fz + reach, g.nz);
    const int y_lo = clamped_cell(fy - reach, g.ny), y_hi = clamped_cell(fy + reach, g.ny);
    const int x_lo = clamped_cell(fx - T(X) * reach, g.nx), x_hi = clamped_cell(fx + T(X) * reach, g.nx);
    for (int z = z_lo; z <= z_hi; ++z) {
        // Every run of this layer lies in the slots from its first row's x_lo to its last row's x_hi: a
        // layer with none there is skipped (the boundary's table, empty away from the walls).
        const int layer = g.nx * g.ny * z;
        if (start[layer + g.nx * y_lo + x_lo] == start[layer + g.nx * y_hi + x_hi + 1]) continue;
        const T gap_z = cell_gap(fz, z, g.nz);
        const T left_z = reach2 - gap_z * gap_z;
        for (int y = y_lo; y <= y_hi; ++y) {
            const T gap_y = cell_gap(fy, y, g.ny);
            const T half_width2 = left_z - gap_y * gap_y;
            if (!(half_width2 > T(0))) continue;
            const T half_width = T(X) * sph_positive_sqrt(half_width2);
            const int row = g.nx * (y + g.ny * z);
            visit_run<V>(pos, start[row + clamped_cell(fx - half_width, g.nx)],
                         start[row + clamped_cell(fx + half_width, g.nx) + 1], xi, yi, zi, radius2, body);
        }
    }
}

// ---- How far the particles have moved since the fluid's cell table was built (CupyBackend's rebuild_every).
// The table may serve up to SPH_DRIFT_GROUPS steps after the one that built it: a particle j listed at x0_j
// and now at x_j is within R of particle i only if |x_i - x0_j| < R + |x_j - x0_j|, so a walk over the cells
// within R + D, D >= every particle's displacement since the build, finds every neighbour. The moving stage
// (forces_move, or the clocked step's advance_particles) notes the largest displacement of each step after a build (group g for the g-th step), as float bits (>= 0, so
// ordered as ints) with an atomicMax per warp, spread over SPH_DRIFT_SLOTS ints a cache line apart so that
// the warps' atomics do not queue on one address; the walks of step g sum the maxima of groups 0 .. g - 1
// (a sum of per-step maxima bounds the displacement over those steps). clear_table zeroes them with the table.
// The last int is a flag: set when the sum exceeded the support radius, where the walk stops widening (a
// particle that moves more than R in a step has left the method anyway; the run's health check says so).
#define SPH_DRIFT_GROUPS 4
#define SPH_DRIFT_SLOTS 32
#define SPH_DRIFT_STRIDE 32  // ints: 128 bytes, one cache line per slot
#define SPH_DRIFT_INTS (SPH_DRIFT_GROUPS * SPH_DRIFT_SLOTS * SPH_DRIFT_STRIDE + 1)
#define SPH_DRIFT_OVERRUN (SPH_DRIFT_INTS - 1)

// All of it is compiled in only when the host keeps tables (SPH_KEEP_TABLE, rebuild_every > 1): otherwise the
// walks' margin is 0 and nothing is noted, and the kernels are the ones of a table built every step.

// Notes `moved` (m, >= 0; a NaN counts as 0: such a particle is nobody's neighbour) in group `group` of
// `drift`: the warp's largest with one atomic. Every thread of the warp must call it (no early return before).
SPH_INLINE void note_drift(int* SPH_RESTRICT drift, int group, float moved) {
    if (!SPH_KEEP_TABLE) return;
    int bits = sph_float_as_int(moved > 0.0f ? moved : 0.0f);
    const unsigned int warp = (blockIdx.x * blockDim.x + threadIdx.x) >> 5;
    int* const slot = drift + (group * SPH_DRIFT_SLOTS + (warp & (SPH_DRIFT_SLOTS - 1))) * SPH_DRIFT_STRIDE;
#ifdef __CUDACC__
    for (int offset = 16; offset > 0; offset >>= 1) bits = max(bits, __shfl_xor_sync(0xffffffffu, bits, offset));
    // The slot only grows during a launch: a stale read is safe.
    if ((threadIdx.x & 31) == 0 && bits > *slot) atomicMax(slot, bits);
#else
    atomicMax(slot, bits);  // the emulation runs the threads one after another: each notes its own
#endif
}

// D = the sum over groups 0 .. groups - 1 of each group's largest displacement (m), widened by a millionth
// for the rounding of its float terms, at most `cap` (flagging the overrun, see above); 0 when groups is 0.
// WARP 1: the lanes of the warp read one slot each and combine them (every thread of the warp must call it,
// no early return before); 0: the thread reads every slot itself (for a walk that few threads take).
template <int WARP, typename T>
SPH_INLINE T table_drift(int* SPH_RESTRICT drift, int groups, T cap) {
    if (!SPH_KEEP_TABLE || groups <= 0) return T(0);
    float total = 0.0f;
    for (int g = 0; g < groups; ++g) {
        int bits = 0;
#ifdef __CUDACC__
        if (WARP) {
            bits = drift[(g * SPH_DRIFT_SLOTS + (threadIdx.x & 31)) * SPH_DRIFT_STRIDE];
            for (int offset = 16; offset > 0; offset >>= 1) bits = max(bits, __shfl_xor_sync(0xffffffffu, bits, offset));
        } else
#endif
        {
            for (int s = 0; s < SPH_DRIFT_SLOTS; ++s) {
                const int slot = drift[(g * SPH_DRIFT_SLOTS + s) * SPH_DRIFT_STRIDE];
                bits = slot > bits ? slot : bits;
            }
        }
        total += sph_int_as_float(bits);
    }
    const T margin = T(total) * T(1.000001);
    if (margin <= cap) return margin;
    drift[SPH_DRIFT_OVERRUN] = 1;  // every thread that sees it writes the same 1
    return cap;
}

// ---- The particles' box, which the fluid grid is laid over (neighbours.cu bounding_box).
#define SPH_FLOAT_MAX 3.402823466e38f

// Widens [lower, upper] along axis a to take x (a coordinate rounded to float). NaN fails both tests.
SPH_INLINE void widen_box(float lower[3], float upper[3], int a, float x) {
    if (x < lower[a]) lower[a] = x;
    if (x > upper[a]) upper[a] = x;
}

#ifdef __CUDACC__
// The minimum of lower[3] and the maximum of upper[3] over the threads of the block (butterfly shuffles in
// each warp, then the warps' results through shared memory); true for the thread that then holds them,
// thread 0. Every thread of the block must call it.
SPH_INLINE bool reduce_box_over_block(float lower[3], float upper[3]) {
    __shared__ float warp_bounds[6][32];
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, warps = (blockDim.x + 31) >> 5;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        for (int offset = 16; offset > 0; offset >>= 1) {
            lower[a] = fminf(lower[a], __shfl_xor_sync(0xffffffffu, lower[a], offset));
            upper[a] = fmaxf(upper[a], __shfl_xor_sync(0xffffffffu, upper[a], offset));
        }
        if (lane == 0) {
            warp_bounds[a][warp] = lower[a];
            warp_bounds[3 + a][warp] = upper[a];
        }
    }
    __syncthreads();
    if (warp != 0) return false;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        lower[a] = lane < warps ? warp_bounds[a][lane] : SPH_FLOAT_MAX;
        upper[a] = lane < warps ? warp_bounds[3 + a][lane] : -SPH_FLOAT_MAX;
        for (int offset = 16; offset > 0; offset >>= 1) {
            lower[a] = fminf(lower[a], __shfl_xor_sync(0xffffffffu, lower[a], offset));
            upper[a] = fmaxf(upper[a], __shfl_xor_sync(0xffffffffu, upper[a], offset));
        }
    }
    return lane == 0;
}
#endif
