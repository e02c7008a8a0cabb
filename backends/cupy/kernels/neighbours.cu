// The broad phase of one step, as the paper builds it: hash each particle to its cell, sort by cell, table
// of cells. The sort is a counting sort over the dense grid of C cells, in one int32 array `table` of C + 1
// entries, and made deterministic:
//
//   0. fill_int:        table = 0
//   1. hash_count:      table[hash(x_i) + 1] += 1 (atomic): table[c + 1] = particles in cell c
//   2. exclusive scan:  in place (scan.cu), so table[c + 1] = first slot of cell c, table[0] = 0
//   3. scatter:         each particle takes slot table[hash + 1]++ (atomic); afterwards table[c + 1] is the
//                       end of cell c, which is the first slot of cell c + 1: table is now the start table,
//                       start[c] = table[c], start[C] = N
//   4. reorder_by_cell: the slot order inside a cell is whatever the atomics gave; each particle's final
//                       slot is start[c] + (number of particles of its cell with a smaller row), the stable
//                       sort by (cell, previous row), the same on every run (with SPH_X_WINDOW: by
//                       (cell, x, previous row)). It then gathers position,
//                       velocity and id into that order (or writes only `order`, slot -> row).
//
// No sum over neighbours uses atomics: those are gathers in a fixed order (cells.cuh). Hashes are computed
// again where needed rather than stored (4 bytes per particle less).
#include "cells.cuh"

__global__ void fill_int(int* SPH_RESTRICT values, int n, int value) {
    const long long k = SPH_THREAD_INDEX;
    if (k < n) values[k] = value;
}

template <typename T>
__global__ void hash_count(const T* SPH_RESTRICT pos, int n, GRID_PARAMS(T), int* SPH_RESTRICT table) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const GridSpec<T> grid = GRID_SPEC;
    atomicAdd(table + cell_hash(pos[SPH_STRIDE * i], pos[SPH_STRIDE * i + 1], pos[SPH_STRIDE * i + 2], grid) + 1, 1);
}

template <typename T>
__global__ void scatter_to_cells(const T* SPH_RESTRICT pos, int n, GRID_PARAMS(T), int* SPH_RESTRICT table,
                                 int* SPH_RESTRICT slots) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const GridSpec<T> grid = GRID_SPEC;
    const int c = cell_hash(pos[SPH_STRIDE * i], pos[SPH_STRIDE * i + 1], pos[SPH_STRIDE * i + 2], grid);
    slots[atomicAdd(table + c + 1, 1)] = static_cast<int>(i);
}

// gather = 1: pos/vel/id -> pos_out/vel_out/id_out in sorted order (order untouched);
// gather = 0: order[slot] = row only.
template <typename T>
__global__ void reorder_by_cell(const int* SPH_RESTRICT slots, const int* SPH_RESTRICT start, int n,
                                GRID_PARAMS(T), int gather, const T* SPH_RESTRICT pos,
                                const T* SPH_RESTRICT vel, const int* SPH_RESTRICT id, T* SPH_RESTRICT pos_out,
                                T* SPH_RESTRICT vel_out, int* SPH_RESTRICT id_out, int* SPH_RESTRICT order) {
    const long long s = SPH_THREAD_INDEX;
    if (s >= n) return;
    const GridSpec<T> grid = GRID_SPEC;
    const int i = slots[s];
    const T x = pos[SPH_STRIDE * i], y = pos[SPH_STRIDE * i + 1], z = pos[SPH_STRIDE * i + 2];
    const int c = cell_hash(x, y, z, grid);
    const int begin = start[c];
    const int end = start[c + 1];
    int rank = 0;
#if SPH_X_WINDOW
    // Sorted by (x, previous row) inside the cell: the order the x-window loop of cells.cuh relies on.
    // A NaN x sorts as 3e38 (ties broken by row), so the ranks stay a permutation whatever the data.
    const T key = x == x ? x : T(3.0e38);
    for (int k = begin; k < end; ++k) {
        const int other = slots[k];
        const T x_other = pos[SPH_STRIDE * other];
        const T key_other = x_other == x_other ? x_other : T(3.0e38);
        rank += key_other < key || (key_other == key && other < i);
    }
#else
    for (int k = begin; k < end; ++k) rank += slots[k] < i;
#endif
    const int d = begin + rank;
    if (gather) {
#if SPH_PACKED
        // Whole rows, one vector load and store each: density and pressure move with their particle (stale
        // until density_pressure rewrites them).
        T a, b, e, f;
        sph_load4(pos + 4 * i, a, b, e, f);
        sph_store4(pos_out + 4 * d, a, b, e, f);
        sph_load4(vel + 4 * i, a, b, e, f);
        sph_store4(vel_out + 4 * d, a, b, e, f);
#else
        pos_out[3 * d] = x;
        pos_out[3 * d + 1] = y;
        pos_out[3 * d + 2] = z;
        vel_out[3 * d] = vel[3 * i];
        vel_out[3 * d + 1] = vel[3 * i + 1];
        vel_out[3 * d + 2] = vel[3 * i + 2];
#endif
        id_out[d] = id[i];
    } else {
        order[d] = i;
    }
}
// Neighbours of each particle (itself included) within `radius2`: their count, and up to `capacity` of
// their row indices in visiting order (for the tests against brute force and for `sph bench`).
template <typename T>
__global__ void neighbour_list(const T* SPH_RESTRICT pos, const int* SPH_RESTRICT order, int indirect,
                               const int* SPH_RESTRICT start, int n, GRID_PARAMS(T), T radius2, int capacity,
                               int* SPH_RESTRICT counts, int* SPH_RESTRICT rows) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const GridSpec<T> grid = GRID_SPEC;
    int found = 0;
    auto add = [&](int j, T, T, T, T, T) {
        if (found < capacity) rows[i * capacity + found] = j;
        ++found;
    };
    SPH_FOR_EACH_NEIGHBOUR(pos, order, indirect, start, grid, pos[SPH_STRIDE * i], pos[SPH_STRIDE * i + 1], pos[SPH_STRIDE * i + 2], radius2,
                           add);
    counts[i] = found;
}
