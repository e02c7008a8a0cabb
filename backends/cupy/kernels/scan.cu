// Exclusive prefix sum of int32 counts, start[k] = count[0] + ... + count[k-1], in three launches with no
// allocation (so that it can sit inside a captured CUDA graph); `count` and `start` may be the same array
// (each thread reads its entries before it writes them, and the tile sums are taken in an earlier launch):
//   scan_tile_sums  (one block per tile of SCAN_TILE entries)  tile_sums[b] = sum of tile b
//   scan_tile_offsets (one block)                              tile_sums = exclusive scan of tile_sums
//   scan_tiles      (one block per tile)                       start = tile offset + scan within the tile
// Each thread owns SCAN_ITEMS consecutive entries; a block scans its threads' sums through warp shuffles.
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

__global__ void scan_tile_sums(const int* SPH_RESTRICT count, int n, int* SPH_RESTRICT tile_sums) {
    const long long base = static_cast<long long>(blockIdx.x) * SCAN_TILE + threadIdx.x * SCAN_ITEMS;
    int sum = 0;
    for (int k = 0; k < SCAN_ITEMS; ++k) {
        if (base + k < n) sum += count[base + k];
    }
    int total;
    block_exclusive_scan(sum, &total);
    if (threadIdx.x == 0) tile_sums[blockIdx.x] = total;
}

__global__ void scan_tile_offsets(int* SPH_RESTRICT tile_sums, int tiles) {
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

__global__ void scan_tiles(const int* count, int n, const int* SPH_RESTRICT tile_offsets, int* start) {
    const long long base = static_cast<long long>(blockIdx.x) * SCAN_TILE + threadIdx.x * SCAN_ITEMS;
    int values[SCAN_ITEMS];
    int sum = 0;
    for (int k = 0; k < SCAN_ITEMS; ++k) {
        values[k] = base + k < n ? count[base + k] : 0;
        sum += values[k];
    }
    int total;
    int running = block_exclusive_scan(sum, &total) + tile_offsets[blockIdx.x];
    for (int k = 0; k < SCAN_ITEMS; ++k) {
        if (base + k < n) start[base + k] = running;
        running += values[k];
    }
}
