// The broad phase of one step, as the paper builds it: hash each particle to its cell, sort by cell, table
// of cells. The sort is a counting sort over the dense grid of C cells, in one int32 array `table` of C + 1
// entries, and made deterministic:
//
//  -2. bounding_box:    the box of the particles' positions, as ordered int keys (atomics)
//  -1. fit_grid:        the fluid's grid over that box: cells of R / 2 (along x SPH_X_SUBDIVISION times
//                       finer), larger when that many would not fit the table; written to `grid_box` in
//                       device memory, which every later kernel of the step reads
//   0. clear_table:     table = 0 over the entries in use (nx ny nz + 1; fit_grid writes the number)
//   1. hash_count:      table[hash(x_i) + 1] += 1 (atomic): table[c + 1] = particles in cell c
//   2. exclusive scan:  in place (scan.cu), so table[c + 1] = first slot of cell c, table[0] = 0
//   3. scatter:         each particle takes slot table[hash + 1]++ (atomic); afterwards table[c + 1] is the
//                       end of cell c, which is the first slot of cell c + 1: table is now the start table,
//                       start[c] = table[c], start[C] = N
//   4. reorder_by_cell: the slot order inside a cell is whatever the atomics gave; each particle's final
//                       slot is start[c] + (number of particles of its cell with a smaller row), the stable
//                       sort by (cell, previous row), the same on every run. It then gathers position,
//                       velocity and id into that order, so that slot k is row k afterwards.
//
// No sum over neighbours uses atomics: those are gathers in a fixed order (cells.cuh). Hashes are computed
// again where needed rather than stored (4 bytes per particle less).
#include "cells.cuh"

// Ordered int keys of floats: for any two non-NaN floats, a < b exactly when float_key(a) < float_key(b), so
// atomicMin and atomicMax on the keys take minima and maxima of floats (in any order: the result is the
// same on every run).
SPH_INLINE int float_key(float value) {
    const int bits = sph_float_as_int(value);
    return bits >= 0 ? bits : bits ^ 0x7fffffff;
}
SPH_INLINE float key_float(int key) { return sph_int_as_float(key >= 0 ? key : key ^ 0x7fffffff); }

// bounds[0..2] = min over particles of x, y, z, bounds[3..5] = max, as float keys (rounded to float: the box
// need not be exact, cell_coordinate clamps whatever lies outside the grid into its edge cells). NaN
// coordinates are skipped. Grid-stride loop over any number of threads, in blocks of at most 1024; the
// block's box first (cells.cuh reduce_box_over_block), then one atomic per block and bound: atomics on six
// addresses from every warp would queue. fit_grid resets `bounds` after use.
template <typename T>
__global__ void bounding_box(const T* SPH_RESTRICT pos, int n, int* SPH_RESTRICT bounds) {
    float lower[3] = {SPH_FLOAT_MAX, SPH_FLOAT_MAX, SPH_FLOAT_MAX};
    float upper[3] = {-SPH_FLOAT_MAX, -SPH_FLOAT_MAX, -SPH_FLOAT_MAX};
    const long long stride = static_cast<long long>(gridDim.x) * blockDim.x;
    for (long long i = SPH_THREAD_INDEX; i < n; i += stride) {
#pragma unroll
        for (int a = 0; a < 3; ++a) widen_box(lower, upper, a, static_cast<float>(pos[3 * i + a]));
    }
#ifdef __CUDACC__
    if (!reduce_box_over_block(lower, upper)) return;
#endif
    for (int a = 0; a < 3; ++a) {
        atomicMin(bounds + a, float_key(lower[a]));
        atomicMax(bounds + 3 + a, float_key(upper[a]));
    }
}

// Sets `bounds` to the empty box (min +FLT_MAX, max -FLT_MAX), as bounding_box expects it.
SPH_INLINE void reset_bounds(int* bounds) {
    for (int a = 0; a < 3; ++a) {
        bounds[a] = float_key(SPH_FLOAT_MAX);
        bounds[3 + a] = float_key(-SPH_FLOAT_MAX);
    }
}

__global__ void clear_bounds(int* SPH_RESTRICT bounds) {
    if (SPH_THREAD_INDEX == 0) reset_bounds(bounds);
}

// One thread: the fluid's grid over the particles' box (clipped to the domain box [lower, upper]) with cells
// of `cell_size` (R / 2; along x SPH_X_SUBDIVISION times finer), enlarged by steps of at least 1 % until
// nx ny nz <= capacity cells and each axis has at most 2^24 (the table has capacity + 1 entries). Writes grid_box (load_grid's layout) and
// table_used[0] = nx ny nz + 1, the table's entries that this step's grid uses (clear_table and the scan
// touch only those), and resets `bounds` for the next step. No particle with a finite position: one cell at
// the domain's corner.
template <typename T>
__global__ void fit_grid(int* SPH_RESTRICT bounds, T lower_x, T lower_y, T lower_z, T upper_x, T upper_y, T upper_z,
                         T cell_size, int capacity, T* SPH_RESTRICT grid_box,
                         int* SPH_RESTRICT table_used) {
    if (SPH_THREAD_INDEX != 0) return;
    const double domain_lower[3] = {double(lower_x), double(lower_y), double(lower_z)};
    const double domain_upper[3] = {double(upper_x), double(upper_y), double(upper_z)};
    double lower[3], extent[3];
    for (int a = 0; a < 3; ++a) {
        double lo = key_float(bounds[a]), hi = key_float(bounds[3 + a]);
        if (!(lo <= hi)) lo = hi = domain_lower[a];           // no finite coordinate
        lo = lo < domain_lower[a] ? domain_lower[a] : (lo > domain_upper[a] ? domain_upper[a] : lo);
        hi = hi > domain_upper[a] ? domain_upper[a] : (hi < lo ? lo : hi);
        lower[a] = lo;
        extent[a] = hi - lo;
    }
    reset_bounds(bounds);
    double cell = double(cell_size);
    double dims[3], cells = 1.0;
    for (int attempt = 0; attempt < 200; ++attempt) {
        cells = 1.0;
        bool fits = true;
        for (int a = 0; a < 3; ++a) {
            dims[a] = sph_floor(extent[a] / (a == 0 ? cell / SPH_X_SUBDIVISION : cell)) + 1.0;
            fits = fits && dims[a] <= 16777216.0;
            cells *= dims[a];
        }
        if (fits && cells <= double(capacity)) break;
        // Enough for the table, and for the longest axis to come within 2^24 cells.
        double grow = sph_cbrt(cells / double(capacity));
        for (int a = 0; a < 3; ++a) grow = sph_max(grow, dims[a] / 16777216.0);
        cell *= grow > 1.01 ? grow : 1.01;
    }
    for (int a = 0; a < 3; ++a) grid_box[a] = T(lower[a]);
    grid_box[3] = T(cell);
    for (int a = 0; a < 3; ++a) grid_box[4 + a] = T(dims[a]);
    table_used[0] = static_cast<int>(cells < double(capacity) ? cells : double(capacity)) + 1;
}

// table[k] = 0 for the entries this step's grid uses, k < table_used[0] (at most n): the counts that
// hash_count adds to. The entries past them keep whatever they held; nothing reads them. Each thread clears
// four entries with one 16-byte store (threads: n / 4 rounded up; the table is 256-byte aligned): one
// store per thread, waiting on the load of table_used, made the kernel latency-bound (docs/performance.md).
// It also zeroes the drift's groups (cells.cuh table_drift): a new table, built where the particles are now.
__global__ void clear_table(int* SPH_RESTRICT table, int n, const int* SPH_RESTRICT table_used,
                            int* SPH_RESTRICT drift) {
    const long long thread = SPH_THREAD_INDEX;
    if (thread < SPH_DRIFT_GROUPS * SPH_DRIFT_SLOTS) drift[thread * SPH_DRIFT_STRIDE] = 0;
    const long long first = 4 * thread;
    const int used = table_used[0] < n ? table_used[0] : n;
    if (first >= used) return;
#ifdef __CUDACC__
    if (first + 4 <= used) {
        *reinterpret_cast<int4*>(table + first) = make_int4(0, 0, 0, 0);
        return;
    }
#endif
    for (long long k = first; k < used && k < first + 4; ++k) table[k] = 0;
}

template <typename T>
__global__ void hash_count(const T* SPH_RESTRICT pos, int n, const T* SPH_RESTRICT grid_box, int* SPH_RESTRICT table) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);
    atomicAdd(table + cell_hash<SPH_X_SUBDIVISION>(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2], grid) + 1, 1);
}

template <typename T>
__global__ void scatter_to_cells(const T* SPH_RESTRICT pos, int n, const T* SPH_RESTRICT grid_box,
                                 int* SPH_RESTRICT table, int* SPH_RESTRICT slots) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);
    const int c = cell_hash<SPH_X_SUBDIVISION>(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2], grid);
    slots[atomicAdd(table + c + 1, 1)] = static_cast<int>(i);
}

// Each particle's final slot d = start[c] + (particles of its cell with a smaller row): pos/vel/id gathered
// into pos_out/vel_out/id_out in that order. With note_moves, row i's entry of `id` is overwritten by its
// new row d once read (each row is read by one thread only): the map the carried arrays follow (sph.cu
// carry_moved), in place of the ids the reorder no longer needs.
template <typename T>
__global__ void reorder_by_cell(const int* SPH_RESTRICT slots, const int* SPH_RESTRICT start, int n,
                                const T* SPH_RESTRICT grid_box, const T* SPH_RESTRICT pos,
                                const T* SPH_RESTRICT vel, int* SPH_RESTRICT id, T* SPH_RESTRICT pos_out,
                                T* SPH_RESTRICT vel_out, int* SPH_RESTRICT id_out, int note_moves) {
    const long long s = SPH_THREAD_INDEX;
    if (s >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);
    const int i = slots[s];
    const T x = pos[3 * i], y = pos[3 * i + 1], z = pos[3 * i + 2];
    const int c = cell_hash<SPH_X_SUBDIVISION>(x, y, z, grid);
    const int begin = start[c];
    const int end = start[c + 1];
    int rank = 0;
    for (int k = begin; k < end; ++k) rank += slots[k] < i;
    const int d = begin + rank;
    pos_out[3 * d] = x;
    pos_out[3 * d + 1] = y;
    pos_out[3 * d + 2] = z;
    vel_out[3 * d] = vel[3 * i];
    vel_out[3 * d + 1] = vel[3 * i + 1];
    vel_out[3 * d + 2] = vel[3 * i + 2];
    id_out[d] = id[i];
    if (note_moves) id[i] = d;
}

// Neighbours of each particle (itself included) within `radius2`: their count, and up to `capacity` of
// their row indices in visiting order (for the tests against brute force and for `sph bench`), from a table
// built drift_groups steps ago (cells.cuh table_drift; cap: the largest margin, the support radius).
template <typename T>
__global__ void neighbour_list(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT start, int n,
                               const T* SPH_RESTRICT grid_box, T radius2, int capacity, int* SPH_RESTRICT counts,
                               int* SPH_RESTRICT rows, int* SPH_RESTRICT drift, int drift_groups, T cap) {
    const long long i = SPH_THREAD_INDEX;
    const T margin = table_drift<1, T>(drift, drift_groups, cap);
    if (i >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);
    int found = 0;
    auto add = [&](int j, T, T, T, T) {
        if (found < capacity) rows[i * capacity + found] = j;
        ++found;
    };
    const T xi = pos[3 * i], yi = pos[3 * i + 1], zi = pos[3 * i + 2];
    for_each_neighbour_pruned<Visit::each, SPH_X_SUBDIVISION>(pos, start, grid, xi, yi, zi, radius2, margin,
                                                              add);
    counts[i] = found;
}
