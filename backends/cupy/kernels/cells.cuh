// The uniform grid of the neighbour search (sph.solver.Grid): cell size = support radius, cell
// (ix, iy, iz) has hash ix + nx (iy + ny iz), x fastest, so the cells ix-1..ix+1 of one row are consecutive
// hashes. With particles sorted by hash and the dense table start[c] = first sorted slot of cell c
// (start[C] = N), the particles of those three cells are the one run start[row + x_lo] .. start[row + x_hi + 1]:
// nine runs cover the 27 cells around a particle.
#pragma once

#include "device_math.cuh"

template <typename T>
struct GridSpec {
    T origin_x, origin_y, origin_z;  // m
    T cell_size;                     // m
    int nx, ny, nz;                  // cells along each axis
};

// Kernels take the grid as seven scalars (CuPy passes scalars and arrays, not structs) and rebuild it.
#define GRID_PARAMS(T) T grid_origin_x, T grid_origin_y, T grid_origin_z, T grid_cell_size, int grid_nx, \
    int grid_ny, int grid_nz
#define GRID_SPEC {grid_origin_x, grid_origin_y, grid_origin_z, grid_cell_size, grid_nx, grid_ny, grid_nz}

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
        const int j = MODE == 1 ? k : (MODE == 2 ? order[k] : (indirect ? order[k] : k));
        T xj, yj, zj, wj;
        load_candidate(pos, j, xj, yj, zj, wj);
        const T dx = xi - xj;
        const T dy = yi - yj;
        const T dz = zi - zj;
        const T r2 = dx * dx + dy * dy + dz * dz;
        if (r2 < radius2) body(j, dx, dy, dz, r2, wj);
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
