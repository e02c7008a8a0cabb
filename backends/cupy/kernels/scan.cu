// Exclusive prefix sum of int32 counts, start[k] = count[0] + ... + count[k-1] for k < min(n, used[0]), in
// three launches with no allocation (so that it can sit inside a captured CUDA graph); `used` is in device
// memory, so a graph launched for the table's whole capacity n scans only the entries that this step's grid
// uses (fit_grid writes the number; blocks past it return at once). `count` and `start` may be the same array
// (each thread reads its entries before it writes them, and the tile sums are taken in an earlier launch):
//   scan_tile_sums  (one block per tile of SCAN_TILE entries)  tile_sums[b] = sum of tile b
//   scan_tile_offsets (one block)                              tile_sums = exclusive scan of tile_sums
//   scan_tiles      (one block per tile)                       start = tile offset + scan within the tile
// Each thread owns SCAN_ITEMS = 4 consecutive entries, read and written as one int4 where all four are in
// range (the arrays come from the allocator 256-byte aligned); a block scans its threads' sums through warp
// shuffles.
#include "device_math.cuh"

#define SCAN_THREADS 512
#define SCAN_ITEMS 4
#define SCAN_TILE (SCAN_THREADS * SCAN_ITEMS)

// Exclusive scan of one value per thread across the block; *total receives the block's sum.
// Must be reached by every thread of the block.
__device__ __forceinline__ int block_exclusive_scan(int value, int* total) {
    __shared__ int warp_sums[SCAN_THREADS / 32];
    __shared__ int block_total;
    const int lane = threadIdx.x & 31;
    const int warp = threadIdx.x >> 5;
    int inclusive = value;
    for (int offset = 1; offset < 32; offset <<= 1) {
        const int other = __shfl_up_sync(0xffffffffu, inclusive, offset);
        if (lane >= offset) inclusive += other;
    }
    __syncthreads();  // earlier readers of warp_sums are done
    if (lane == 31) warp_sums[warp] = inclusive;
    __syncthreads();
    if (warp == 0) {
        const int mine = lane < SCAN_THREADS / 32 ? warp_sums[lane] : 0;
        int running = mine;
        for (int offset = 1; offset < 32; offset <<= 1) {
            const int other = __shfl_up_sync(0xffffffffu, running, offset);
            if (lane >= offset) running += other;
        }
        if (lane < SCAN_THREADS / 32) warp_sums[lane] = running - mine;
        if (lane == 31) block_total = running;
    }
    __syncthreads();
    *total = block_total;
    return inclusive - value + warp_sums[warp];
}

// The SCAN_ITEMS entries of one thread from base, zero past n: one 16-byte load where all are in range.
__device__ __forceinline__ void load_items(const int* values, long long base, int n, int items[SCAN_ITEMS]) {
    if (base + SCAN_ITEMS <= n) {
        const int4 four = *reinterpret_cast<const int4*>(values + base);
        items[0] = four.x;
        items[1] = four.y;
        items[2] = four.z;
        items[3] = four.w;
        return;
    }
    for (int k = 0; k < SCAN_ITEMS; ++k) items[k] = base + k < n ? values[base + k] : 0;
}

__device__ __forceinline__ int used_entries(int n, const int* used) { return used[0] < n ? used[0] : n; }

__global__ void scan_tile_sums(const int* SPH_RESTRICT count, int n, const int* SPH_RESTRICT used,
                               int* SPH_RESTRICT tile_sums) {
    n = used_entries(n, used);
    if (static_cast<long long>(blockIdx.x) * SCAN_TILE >= n) return;  // the whole block: past the grid's cells
    const long long base = static_cast<long long>(blockIdx.x) * SCAN_TILE + threadIdx.x * SCAN_ITEMS;
    int items[SCAN_ITEMS];
    load_items(count, base, n, items);
    int total;
    block_exclusive_scan(items[0] + items[1] + items[2] + items[3], &total);
    if (threadIdx.x == 0) tile_sums[blockIdx.x] = total;
}

__global__ void scan_tile_offsets(int* SPH_RESTRICT tile_sums, int n, const int* SPH_RESTRICT used) {
    const int tiles = (used_entries(n, used) + SCAN_TILE - 1) / SCAN_TILE;
    int carry = 0;
    for (int base = 0; base < tiles; base += SCAN_THREADS) {
        const int k = base + threadIdx.x;
        const int value = k < tiles ? tile_sums[k] : 0;
        int total;
        const int exclusive = block_exclusive_scan(value, &total);
        if (k < tiles) tile_sums[k] = carry + exclusive;
        carry += total;
    }
}

__global__ void scan_tiles(const int* count, int n, const int* SPH_RESTRICT used,
                           const int* SPH_RESTRICT tile_offsets, int* start) {
    n = used_entries(n, used);
    if (static_cast<long long>(blockIdx.x) * SCAN_TILE >= n) return;
    const long long base = static_cast<long long>(blockIdx.x) * SCAN_TILE + threadIdx.x * SCAN_ITEMS;
    int items[SCAN_ITEMS];
    load_items(count, base, n, items);
    int total;
    int running = block_exclusive_scan(items[0] + items[1] + items[2] + items[3], &total) + tile_offsets[blockIdx.x];
    int scanned[SCAN_ITEMS];
    for (int k = 0; k < SCAN_ITEMS; ++k) {
        scanned[k] = running;
        running += items[k];
    }
    if (base + SCAN_ITEMS <= n) {
        *reinterpret_cast<int4*>(start + base) = make_int4(scanned[0], scanned[1], scanned[2], scanned[3]);
        return;
    }
    for (int k = 0; k < SCAN_ITEMS; ++k) {
        if (base + k < n) start[base + k] = scanned[k];
    }
}
