// The uniform grids of the neighbour search: the domain's (sph.solver.Grid, cell size = support radius) or
// the fluid's (fitted to the particles' box every step, cells of R/2 by default: neighbours.cu fit_grid).
// Cell (ix, iy, iz) has hash ix + nx (iy + ny iz), x fastest, so consecutive cells of one row are
// consecutive hashes. With particles sorted by hash and the dense table start[c] = first sorted slot of
// cell c (start[C] = N), the particles of cells x_lo..x_hi of a row are the one run start[row + x_lo] ..
// start[row + x_hi + 1]: nine runs cover the 27 cells of R around a particle; on the fluid's grid, the rows
// within R and each row's run cut to the cells within R (for_each_neighbour_pruned).
#pragma once

#include "device_math.cuh"

template <typename T>
struct GridSpec {
    T origin_x, origin_y, origin_z;  // m
    T cell_size;                     // m
    int nx, ny, nz;                  // cells along each axis
};

// Kernels take a grid fixed for the whole run (the domain's, which the boundary particles' static table
// uses) as seven scalars (CuPy passes scalars and arrays, not structs) and rebuild it.
#define GRID_PARAMS(T) T grid_origin_x, T grid_origin_y, T grid_origin_z, T grid_cell_size, int grid_nx, \
    int grid_ny, int grid_nz
#define GRID_SPEC {grid_origin_x, grid_origin_y, grid_origin_z, grid_cell_size, grid_nx, grid_ny, grid_nz}

// The fluid's grid is read from device memory, where fit_grid (neighbours.cu) writes it every step (or the
// host once, for the domain's grid): 7 values of the state's float type, origin x, y, z (m), cell size (m),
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

template <typename T>
SPH_INLINE int cell_hash(T x, T y, T z, const GridSpec<T>& g) {
    const int ix = cell_coordinate(x, g.origin_x, g.cell_size, g.nx);
    const int iy = cell_coordinate(y, g.origin_y, g.cell_size, g.ny);
    const int iz = cell_coordinate(z, g.origin_z, g.cell_size, g.nz);
    return ix + g.nx * (iy + g.ny * iz);
}

// Calls body(j, dx, dy, dz, r2, w) for every particle j with r2 = |x_i - x_j|^2 < radius2 (i itself
// included), in a fixed order: rows dz = -1, 0, 1 (outer), dy = -1, 0, 1, then the run of sorted slots in
// increasing order. `pos` is (N, SPH_STRIDE); w is its fourth column when packed (the density, or a boundary
// particle's Psi), else 0. Slot k of the sorted table is particle order[k] when indirect, else k itself
// (particle data already reordered by cell). MODE 1: direct, 2: indirect, 0: the `indirect` argument says.
// Row j of a position array: x, y, z and (packed) the fourth column w.
template <typename T>
SPH_INLINE void load_candidate(const T* SPH_RESTRICT pos, int j, T& x, T& y, T& z, T& w) {
#if SPH_PACKED
    sph_load4(pos + 4 * j, x, y, z, w);
#else
    x = pos[3 * j];
    y = pos[3 * j + 1];
    z = pos[3 * j + 2];
    w = T(0);
#endif
}

// The separation x_i - x_j of particle i from row j, its squared length (returned) and row j's fourth column
// w: one expression for every loop that hands pairs to a body, so that the pair list's loop sees the walk's
// numbers bit for bit.
template <typename T>
SPH_INLINE T separation(const T* SPH_RESTRICT pos, int j, T xi, T yi, T zi, T& dx, T& dy, T& dz, T& wj) {
    T xj, yj, zj;
    load_candidate(pos, j, xj, yj, zj, wj);
    dx = xi - xj;
    dy = yi - yj;
    dz = zi - zj;
    return dx * dx + dy * dy + dz * dz;
}

// Candidate in sorted slot k (row order[k] when indirect): body(j, dx, dy, dz, r2, w) if r2 < radius2.
template <int MODE, typename T, typename Body>
SPH_INLINE void visit_candidate(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT order, int indirect, int k, T xi,
                                T yi, T zi, T radius2, Body& body) {
    const int j = MODE == 1 ? k : (MODE == 2 ? order[k] : (indirect ? order[k] : k));
    T dx, dy, dz, wj;
    const T r2 = separation(pos, j, xi, yi, zi, dx, dy, dz, wj);
    if (r2 < radius2) body(j, dx, dy, dz, r2, wj);
}

// The pair list (SPH_PAIR_CAPACITY > 0): density_pressure notes each particle's neighbours as its walk finds
// them, and forces runs over the note instead of walking the cells again. Two encodings:
//  - SPH_PAIR_SHORT 0: one int32 row index per neighbour, SPH_PAIR_CAPACITY of them; word q of particle i
//    at q N + i, so the lanes of a warp, at the same q, touch consecutive words;
//  - SPH_PAIR_SHORT 1: 16-bit steps between consecutive neighbours' slots, SPH_PAIR_CAPACITY entries. The
//    walk visits slots in increasing order (z rows outer, then y rows, each run ascending; rows are
//    consecutive in hash order), so each step is positive: one entry below 2^15 (steps inside a row and to
//    the next row), else two (bit 15 set, then the low 16 bits: the jumps to the next z layer of cells, and
//    the first neighbour, whose step is counted from slot 0). Half the bytes of the int32 list. Needs slot
//    = row (reordered data; the backend keeps the int32 list otherwise). The entries go in groups of
//    SPH_PAIR_GROUP 32-bit words, two entries per word, low half first: group g of particle i is the
//    SPH_PAIR_GROUP words at (g N + i) SPH_PAIR_GROUP. The writer holds a group's entries in registers
//    until it is full, so every store is a whole group: one word (SPH_PAIR_GROUP 1), or one 16-byte vector
//    store of 8 entries (4).
// A particle whose neighbours do not fit is marked (count SPH_PAIR_OVERFLOW) and walks in forces.
#define SPH_PAIR_OVERFLOW 0x7fffffff
#ifndef SPH_PAIR_SHORT
#define SPH_PAIR_SHORT 0
#endif
#ifndef SPH_PAIR_GROUP
#define SPH_PAIR_GROUP 1
#endif
#define SPH_PAIR_GROUP_ENTRIES (2 * SPH_PAIR_GROUP)

struct PairWriter {
#if SPH_PAIR_SHORT
    unsigned int* group;    // the group the next entry goes into
#if SPH_PAIR_GROUP == 4
    unsigned long long low, high;  // its entries so far: 0-3 in low, 4-7 in high, 16 bits each
#else
    unsigned int low;       // its low half, when `used` is odd
#endif
    int used;               // entries written
    int previous;           // slot of the last neighbour written (0 before the first)
    bool fits;
#else
    int* word;
#endif
    long long stride;  // words from one group (or word) of a particle to its next
    int found;         // neighbours found (all of them)
};

SPH_INLINE PairWriter pair_writer(int* pairs, long long n, long long i) {
    PairWriter w;
#if SPH_PAIR_SHORT
    w.group = reinterpret_cast<unsigned int*>(pairs) + i * SPH_PAIR_GROUP;
#if SPH_PAIR_GROUP == 4
    w.low = 0ull;
    w.high = 0ull;
#else
    w.low = 0u;
#endif
    w.used = 0;
    w.previous = 0;
    w.fits = true;
    w.stride = n * SPH_PAIR_GROUP;
#else
    w.word = pairs + i;
    w.stride = n;
#endif
    w.found = 0;
    return w;
}

#if SPH_PAIR_SHORT && SPH_PAIR_GROUP == 4
// Stores the held group (entries not yet given are 0) and starts the next.
SPH_INLINE void store_group(PairWriter& w) {
    sph_store_words4(w.group, static_cast<unsigned int>(w.low), static_cast<unsigned int>(w.low >> 32),
                     static_cast<unsigned int>(w.high), static_cast<unsigned int>(w.high >> 32));
    w.group += w.stride;
    w.low = 0ull;
    w.high = 0ull;
}

SPH_INLINE void push_entry(PairWriter& w, unsigned int entry) {
    const int k = w.used & 7;
    if (k < 4) w.low |= static_cast<unsigned long long>(entry) << (16 * k);
    else w.high |= static_cast<unsigned long long>(entry) << (16 * (k - 4));
    w.used += 1;
    if (k == 7) store_group(w);
}
#elif SPH_PAIR_SHORT
SPH_INLINE void store_group(PairWriter& w) {
    *w.group = w.low;
    w.group += w.stride;
}

SPH_INLINE void push_entry(PairWriter& w, unsigned int entry) {
    if (w.used & 1) {
        *w.group = w.low | (entry << 16);
        w.group += w.stride;
    } else {
        w.low = entry;
    }
    w.used += 1;
}
#endif

SPH_INLINE void write_pair(PairWriter& w, int j) {
#if SPH_PAIR_SHORT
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
#else
    if (w.found < SPH_PAIR_CAPACITY) {
        *w.word = j;
        w.word += w.stride;
    }
#endif
    w.found += 1;
}

// Stores what is held back and returns the count forces reads: the neighbours, or SPH_PAIR_OVERFLOW when
// they did not all fit.
SPH_INLINE int finish_pairs(PairWriter& w) {
#if SPH_PAIR_SHORT
    if (w.used % SPH_PAIR_GROUP_ENTRIES != 0) store_group(w);
    return w.fits ? w.found : SPH_PAIR_OVERFLOW;
#else
    return w.found <= SPH_PAIR_CAPACITY ? w.found : SPH_PAIR_OVERFLOW;
#endif
}

// body(j, dx, dy, dz, r2, w) for the `listed` neighbours of particle i that density_pressure noted, in its
// order, with r2 from visit_candidate's `separation`: the forces pass sees the walk's pairs in the walk's
// order with the walk's numbers.
template <typename T, typename Body>
SPH_INLINE void for_each_listed_neighbour(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT pairs, int listed,
                                          long long n, long long i, T xi, T yi, T zi, Body body) {
#if SPH_PAIR_SHORT
    const unsigned int* group = reinterpret_cast<const unsigned int*>(pairs) + i * SPH_PAIR_GROUP;
    const long long stride = n * SPH_PAIR_GROUP;
    int taken = 0;
#if SPH_PAIR_GROUP == 4
    unsigned long long low = 0ull, high = 0ull;  // the group being read
    auto next_entry = [&]() -> int {
        const int k = taken & 7;
        if (k == 0) {
            unsigned int a, b, c, d;
            sph_load_words4(group, a, b, c, d);
            low = a | (static_cast<unsigned long long>(b) << 32);
            high = c | (static_cast<unsigned long long>(d) << 32);
            group += stride;
        }
        ++taken;
        const unsigned long long bits = k < 4 ? low >> (16 * k) : high >> (16 * (k - 4));
        return static_cast<int>(bits & 0xffffull);
    };
#else
    unsigned int held = 0u;  // the word whose high half is the next entry, when `taken` is odd
    auto next_entry = [&]() -> int {
        unsigned int entry;
        if (taken & 1) {
            entry = held >> 16;
        } else {
            held = *group;
            group += stride;
            entry = held & 0xffffu;
        }
        ++taken;
        return static_cast<int>(entry);
    };
#endif
    int j = 0;
#else
    const int* word = pairs + i;
#endif
    for (int q = 0; q < listed; ++q) {
#if SPH_PAIR_SHORT
        int step = next_entry();
        if (step & 0x8000) step = ((step & 0x7fff) << 16) | next_entry();
        j += step;
#else
        const int j = *word;
        word += n;
#endif
        T dx, dy, dz, wj;
        const T r2 = separation(pos, j, xi, yi, zi, dx, dy, dz, wj);
        body(j, dx, dy, dz, r2, wj);
    }
}

#if SPH_COMPACT
// The neighbours found by one thread, buffered before the pair terms run: [SPH_COMPACT_CAPACITY][SPH_BLOCK]
// ints of shared memory, entry q of thread t at q * SPH_BLOCK + t (so a warp's 32 threads always hit 32
// different banks, whatever their own q). One array for the whole program (a plain function's static).
SPH_INLINE int* compact_buffer() {
    __shared__ int buffer[SPH_COMPACT_CAPACITY * SPH_BLOCK];
    return buffer;
}
#endif

template <int MODE, typename T, typename Body>
SPH_INLINE void for_each_neighbour(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT order, int indirect,
                                   const int* SPH_RESTRICT start, const GridSpec<T>& g, T xi, T yi, T zi,
                                   T radius2, Body body) {
    const int ix = cell_coordinate(xi, g.origin_x, g.cell_size, g.nx);
    const int iy = cell_coordinate(yi, g.origin_y, g.cell_size, g.ny);
    const int iz = cell_coordinate(zi, g.origin_z, g.cell_size, g.nz);
    const int x_lo = ix > 0 ? ix - 1 : 0;
    const int x_hi = ix < g.nx - 1 ? ix + 1 : g.nx - 1;
#if SPH_FLAT_RUNS
    // One loop over the candidates of all nine runs: a warp's threads step together through their own
    // candidate lists, instead of waiting at every row for the thread with the longest run of that row.
    int row = -1;  // (oz + 1) * 3 + (oy + 1), the nested order below
    int k = 0, end = 0;
    for (;;) {
        while (k >= end) {
            if (++row >= 9) return;
            const int z = iz + row / 3 - 1;
            const int y = iy + row % 3 - 1;
            if (z < 0 || z >= g.nz || y < 0 || y >= g.ny) continue;
            const int base = g.nx * (y + g.ny * z);
            k = start[base + x_lo];
            end = start[base + x_hi + 1];
        }
        visit_candidate<MODE>(pos, order, indirect, k, xi, yi, zi, radius2, body);
        ++k;
    }
#else
#if SPH_PRUNE_ROWS
    // Distances from the particle to the faces of its cell below and above, in y and z: a row of cells
    // one step off in both y and z is farther than these in both, and holds no neighbour when
    // gap_y^2 + gap_z^2 >= R^2. The margin keeps rounding in the faces' positions from pruning a row that
    // holds a particle just inside R.
    const T below_y = yi - (g.origin_y + T(iy) * g.cell_size), above_y = g.origin_y + T(iy + 1) * g.cell_size - yi;
    const T below_z = zi - (g.origin_z + T(iz) * g.cell_size), above_z = g.origin_z + T(iz + 1) * g.cell_size - zi;
    const T prune2 = radius2 * T(1.0001);
#endif
#if SPH_COMPACT
    // Two phases: the candidate loop only notes each neighbour's row; the pair terms (body) then run over
    // the ~26 noted rows, where the threads of a warp are nearly all busy, instead of inside the candidate
    // loop, where a warp steps through body whenever any of its 32 threads has a neighbour (about 1 in 5
    // candidates is one, so body ran for nearly every candidate with few threads active). Same neighbours,
    // same order; position and r2 are recomputed by the same expressions.
    int* const buffer = compact_buffer();
    const int lane = static_cast<int>(threadIdx.x);
    int buffered = 0;
    auto flush = [&]() {
        for (int q = 0; q < buffered; ++q) {
            const int j = buffer[q * SPH_BLOCK + lane];
            T xj, yj, zj, wj;
            load_candidate(pos, j, xj, yj, zj, wj);
            const T dx = xi - xj;
            const T dy = yi - yj;
            const T dz = zi - zj;
            const T dx2 = dx * dx;
            const T r2 = dx2 + dy * dy + dz * dz;
            body(j, dx, dy, dz, r2, wj);
        }
        buffered = 0;
    };
    auto accept = [&](int j, T, T, T, T, T) {
        buffer[buffered * SPH_BLOCK + lane] = j;
        if (++buffered == SPH_COMPACT_CAPACITY) flush();
    };
#else
    auto& accept = body;
#endif
    for (int oz = -1; oz <= 1; ++oz) {
        const int z = iz + oz;
        if (z < 0 || z >= g.nz) continue;
        for (int oy = -1; oy <= 1; ++oy) {
            const int y = iy + oy;
            if (y < 0 || y >= g.ny) continue;
#if SPH_PRUNE_ROWS
            if (oy != 0 && oz != 0) {
                const T gap_y = sph_max(oy < 0 ? below_y : above_y, T(0));
                const T gap_z = sph_max(oz < 0 ? below_z : above_z, T(0));
                if (gap_y * gap_y + gap_z * gap_z >= prune2) continue;
            }
#endif
            const int row = g.nx * (y + g.ny * z);
#if SPH_X_WINDOW
            // Inside each cell the particles are sorted by x (reorder_by_cell), and the cells of the run
            // follow each other along x, so the whole run is sorted by x. Cell ix-1 is walked backwards from
            // its end and cells ix..ix+1 forwards, each stopping at the first candidate with
            // fl(dx)^2 >= radius2 on the far side: every later one is farther in x, and r2 >= fl(dx)^2 in
            // floating point too, so exactly the same neighbours are found, about 2/3 of the candidates.
            const int middle = start[row + ix];
            if (x_lo < ix) {
                const int first = start[row + x_lo];
                for (int k = middle - 1; k >= first; --k) {
                    const int j = MODE == 1 ? k : (MODE == 2 ? order[k] : (indirect ? order[k] : k));
                    T xj, yj, zj, wj;
                    load_candidate(pos, j, xj, yj, zj, wj);
                    const T dx = xi - xj;
                    const T dy = yi - yj;
                    const T dz = zi - zj;
                    const T dx2 = dx * dx;
                    if (dx > T(0) && dx2 >= radius2) break;
                    const T r2 = dx2 + dy * dy + dz * dz;
                    if (r2 < radius2) accept(j, dx, dy, dz, r2, wj);
                }
            }
            const int begin = middle;
#else
            const int begin = start[row + x_lo];
#endif
            const int end = start[row + x_hi + 1];
            for (int k = begin; k < end; ++k) {
                const int j = MODE == 1 ? k : (MODE == 2 ? order[k] : (indirect ? order[k] : k));
                T xj, yj, zj, wj;
                load_candidate(pos, j, xj, yj, zj, wj);
                const T dx = xi - xj;
                const T dy = yi - yj;
                const T dz = zi - zj;
#if SPH_X_WINDOW
                const T dx2 = dx * dx;
                if (dx < T(0) && dx2 >= radius2) break;
                const T r2 = dx2 + dy * dy + dz * dz;
#else
                const T dx2 = dx * dx;
                const T r2 = dx2 + dy * dy + dz * dz;
#endif
                if (r2 < radius2) accept(j, dx, dy, dz, r2, wj);
            }
        }
    }
#if SPH_COMPACT
    flush();
#endif
#endif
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

// The neighbour loop over the fluid's grid (SPH_FLUID_GRID), whose cells may be smaller than R (R / 2 by
// default, fit_grid): every row of cells (y, z) within reach, and in each row only the run of cells that
// the sphere of radius R about the particle reaches. In cell units, with f = (x - origin) / cell per axis:
// a row at gaps g_y, g_z from the particle holds a neighbour only if g_y^2 + g_z^2 < rho^2, rho = R / cell,
// and then only in the cells of floor(f_x - w) .. floor(f_x + w), w = sqrt(rho^2 - g_y^2 - g_z^2): the
// cells whose box lies within R. With cells of R / 2 the candidates examined are about 2 times the
// neighbours (5 times with cells of R and 27 cells; tools/count_candidates.py). rho carries a margin above
// the rounding of f, so no pair with fl(r^2) < R^2 is pruned (the distance test decides, as everywhere):
// each f is off by at most a few ulps of the largest cell coordinate, n eps for a grid of n cells along an
// axis, and an error d in the gaps and in f_x is covered by a margin m on rho with m >= 2 d (expand
// rho^2 - g_y^2 - g_z^2 >= dx^2 with every term off by d). The margin is 1e-5 relative, plus 1e-3 cell, plus
// 8 n eps: 0.03 cells on a float32 grid of 34 000 cells, where a fixed 1e-3 lost pairs at r = 0.9998 R. Fixed order: z rows (outer), y rows, then the run's sorted slots.
#if SPH_RUN_LIST
// The runs of one thread, noted before their candidates are walked: begin and end slots, entry q of thread t
// at q * SPH_BLOCK + t (a warp's 32 threads hit 32 banks), SPH_RUN_CAPACITY runs at a time.
SPH_INLINE int* run_buffer() {
    __shared__ int buffer[2 * SPH_RUN_CAPACITY * SPH_BLOCK];
    return buffer;
}
#endif

// Walks `count` noted runs (run_buffer) as one flat loop over their candidates, in order: a warp steps
// through its threads' candidate lists together, waiting only for the thread with the most candidates, not
// at every run for the one with the longest run (the runs of cells of R / 2 hold ~3 candidates each, and
// 32 threads' runs differ).
template <int MODE, typename T, typename Body>
SPH_INLINE void walk_runs(const int* SPH_RESTRICT runs, int count, const T* SPH_RESTRICT pos,
                          const int* SPH_RESTRICT order, int indirect, T xi, T yi, T zi, T radius2, Body& body) {
    const int lane = static_cast<int>(threadIdx.x);
    int noted = 0, k = 0, end = 0;
    for (;;) {
        if (k >= end) {  // the next run (every noted run holds a candidate)
            if (noted >= count) return;
            k = runs[noted * SPH_BLOCK + lane];
            end = runs[(SPH_RUN_CAPACITY + noted) * SPH_BLOCK + lane];
            ++noted;
        }
        visit_candidate<MODE>(pos, order, indirect, k, xi, yi, zi, radius2, body);
        ++k;
    }
}

template <int MODE, typename T, typename Body>
SPH_INLINE void for_each_neighbour_pruned(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT order, int indirect,
                                          const int* SPH_RESTRICT start, const GridSpec<T>& g, T xi, T yi, T zi,
                                          T radius2, T margin, Body body) {
    const T fx = (xi - g.origin_x) / g.cell_size;
    const T fy = (yi - g.origin_y) / g.cell_size;
    const T fz = (zi - g.origin_z) / g.cell_size;
    const int longest = g.nx > g.ny ? (g.nx > g.nz ? g.nx : g.nz) : (g.ny > g.nz ? g.ny : g.nz);
    // The cells within R, or within R + margin of a table built `margin` ago (table_drift below): the test
    // r^2 < radius2 stays the same, only the cells visited widen.
    const T reach = (sph_sqrt(radius2) + margin) / g.cell_size * T(1.00001) + T(0.001) +
                    T(8) * sph_epsilon<T>() * T(longest);
    const T reach2 = reach * reach;
    const int z_lo = clamped_cell(fz - reach, g.nz), z_hi = clamped_cell(fz + reach, g.nz);
    const int y_lo = clamped_cell(fy - reach, g.ny), y_hi = clamped_cell(fy + reach, g.ny);
#if SPH_RUN_LIST
    // Two phases: the runs of the rows within reach are noted first (their start-table loads independent of
    // any candidate), then walked as one loop (walk_runs). The buffer is emptied when, before a slab of
    // rows, some thread of the warp might not have room for the slab: all threads of the warp then walk
    // together. Same candidates, same order as the nested loop below.
    int* const runs = run_buffer();
    const int lane = static_cast<int>(threadIdx.x);
    const int slab = y_hi - y_lo + 1;
    int count = 0;
#endif
#if SPH_PREFETCH_ROWS && !SPH_RUN_LIST
    // The rows within reach, one at a time: next_row moves (z, y) to the next row whose cells come within
    // reach and loads its run [begin, end); the run after is loaded before the current one is walked.
    int z = z_lo, y = y_lo;
    auto next_row = [&](int& begin, int& end) -> bool {
        for (; z <= z_hi; ++z, y = y_lo) {
            const T gap_z = cell_gap(fz, z, g.nz);
            const T left_z = reach2 - gap_z * gap_z;
            for (; y <= y_hi; ++y) {
                const T gap_y = cell_gap(fy, y, g.ny);
                const T half_width2 = left_z - gap_y * gap_y;
                if (!(half_width2 > T(0))) continue;
                const T half_width = sph_positive_sqrt(half_width2);
                const int row = g.nx * (y + g.ny * z);
                begin = start[row + clamped_cell(fx - half_width, g.nx)];
                end = start[row + clamped_cell(fx + half_width, g.nx) + 1];
                ++y;
                return true;
            }
        }
        return false;
    };
    int begin = 0, end = 0;
    bool more = next_row(begin, end);
    while (more) {
        int next_begin = 0, next_end = 0;
        more = next_row(next_begin, next_end);
        for (int k = begin; k < end; ++k) visit_candidate<MODE>(pos, order, indirect, k, xi, yi, zi, radius2, body);
        begin = next_begin;
        end = next_end;
    }
#else
    for (int z = z_lo; z <= z_hi; ++z) {
        const T gap_z = cell_gap(fz, z, g.nz);
        const T left_z = reach2 - gap_z * gap_z;
#if SPH_RUN_LIST
        if (sph_any(count + slab > SPH_RUN_CAPACITY)) {
            walk_runs<MODE>(runs, count, pos, order, indirect, xi, yi, zi, radius2, body);
            count = 0;
        }
#endif
        for (int y = y_lo; y <= y_hi; ++y) {
            const T gap_y = cell_gap(fy, y, g.ny);
            const T half_width2 = left_z - gap_y * gap_y;
            if (!(half_width2 > T(0))) continue;
            const T half_width = sph_positive_sqrt(half_width2);
            const int row = g.nx * (y + g.ny * z);
            const int begin = start[row + clamped_cell(fx - half_width, g.nx)];
            const int end = start[row + clamped_cell(fx + half_width, g.nx) + 1];
#if SPH_RUN_LIST
            if (begin < end) {
                if (count == SPH_RUN_CAPACITY) {  // a slab longer than the buffer (a radius beyond 2 cells)
                    walk_runs<MODE>(runs, count, pos, order, indirect, xi, yi, zi, radius2, body);
                    count = 0;
                }
                runs[count * SPH_BLOCK + lane] = begin;
                runs[(SPH_RUN_CAPACITY + count) * SPH_BLOCK + lane] = end;
                ++count;
            }
#else
            for (int k = begin; k < end; ++k) visit_candidate<MODE>(pos, order, indirect, k, xi, yi, zi, radius2, body);
#endif
        }
    }
#if SPH_RUN_LIST
    walk_runs<MODE>(runs, count, pos, order, indirect, xi, yi, zi, radius2, body);
#endif
#endif  // SPH_PREFETCH_ROWS
}

// The loop as the kernels call it: specialised for direct and indirect rows (SPH_DIRECT_LOOP), or one loop.
#if SPH_DIRECT_LOOP
#define SPH_FOR_EACH_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, body)               \
    do {                                                                                              \
        if (indirect) for_each_neighbour<2>(pos, order, indirect, start, grid, x, y, z, radius2, body); \
        else for_each_neighbour<1>(pos, order, indirect, start, grid, x, y, z, radius2, body);          \
    } while (0)
#else
#define SPH_FOR_EACH_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, body) \
    for_each_neighbour<0>(pos, order, indirect, start, grid, x, y, z, radius2, body)
#endif

// The loop over the fluid's own table: the pruned loop on the fluid's grid (SPH_FLUID_GRID), or the nine row
// runs of the 27 cells of R above. `margin` (m) widens the cells visited on the fluid grid: the distance the
// particles may have moved since the table was built (rebuild_every, table_drift below); the domain grid's
// loop has no such reach and takes 0.
#if SPH_FLUID_GRID && SPH_DIRECT_LOOP
// Specialised for reordered data (slot = row: no per-candidate select) and for rows reached through order.
#define SPH_FOR_EACH_FLUID_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, margin, body)             \
    do {                                                                                                          \
        if (indirect) for_each_neighbour_pruned<2>(pos, order, indirect, start, grid, x, y, z, radius2, margin, body); \
        else for_each_neighbour_pruned<1>(pos, order, indirect, start, grid, x, y, z, radius2, margin, body);          \
    } while (0)
#elif SPH_FLUID_GRID
#define SPH_FOR_EACH_FLUID_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, margin, body) \
    for_each_neighbour_pruned<0>(pos, order, indirect, start, grid, x, y, z, radius2, margin, body)
#else
#define SPH_FOR_EACH_FLUID_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, margin, body) \
    SPH_FOR_EACH_NEIGHBOUR(pos, order, indirect, start, grid, x, y, z, radius2, body)
#endif

// ---- How far the particles have moved since the fluid's cell table was built (the rebuild_every option).
// The table may serve up to SPH_DRIFT_GROUPS steps after the one that built it: a particle j listed at x0_j
// and now at x_j is within R of particle i only if |x_i - x0_j| < R + |x_j - x0_j|, so a walk over the cells
// within R + D, D >= every particle's displacement since the build, finds every neighbour. forces_move notes
// the largest displacement of each step after a build (group g for the g-th step), as float bits (>= 0, so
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

// Compiled in only when the host keeps tables (SPH_KEEP_TABLE, rebuild_every > 1): otherwise the walks'
// margin is 0 and nothing is noted, and the kernels are the ones of a table built every step.
#ifndef SPH_KEEP_TABLE
#define SPH_KEEP_TABLE 0
#endif

// Notes `moved` (m, >= 0; a NaN counts as 0: such a particle is nobody's neighbour) in group `group` of
// `drift`: the warp's largest with one atomic. Every thread of the warp must call it (no early return before).
SPH_INLINE void note_drift(int* SPH_RESTRICT drift, int group, float moved) {
#if !SPH_KEEP_TABLE
    (void)drift;
    (void)group;
    (void)moved;
    return;
#endif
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

// ---- The particles' box, which the fluid grid is laid over: neighbours.cu bounding_box takes it from the
// positions, or (box_in_move) sph.cu forces_move from the particles it has just moved, block by block.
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

// The tag of the moved particles' box (box_in_move): the two halves of the address of the position array
// whose box forces_move left in its per-block boxes, or 0 for none. The host clears it whenever positions
// change some other way (CupyBackend.positions_changed).
SPH_INLINE bool box_tag_is(const int* SPH_RESTRICT tag, const void* array) {
    const unsigned long long address = reinterpret_cast<unsigned long long>(array);
    return address != 0ull && tag[0] == static_cast<int>(address & 0xffffffffull) &&
           tag[1] == static_cast<int>(address >> 32);
}
SPH_INLINE void set_box_tag(int* SPH_RESTRICT tag, const void* array) {
    const unsigned long long address = reinterpret_cast<unsigned long long>(array);
    tag[0] = static_cast<int>(address & 0xffffffffull);
    tag[1] = static_cast<int>(address >> 32);
}
