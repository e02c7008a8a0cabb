// Small portable layer under the kernels: inline qualifiers and the math functions for float and double.
//
// Under NVRTC/nvcc (__CUDACC__) these map to CUDA's device functions. Without it the same sources compile
// as plain C++ for backends/cupy/emulate.py, which runs the kernels thread by thread on the CPU so that their
// logic is tested where there is no GPU; there the CUDA built-ins come from emulate.py's prelude.
#pragma once

// Compile-time choices (backends/cupy/backend.py passes them as #defines; docs/performance.md measures them):
// SPH_FAST_MATH  1: multiply by reciprocals of the support radius instead of dividing, and use the GPU's
//                fast float32 division (__fdividef, 2 ulp) in the pair terms; 0: IEEE division everywhere,
//                the reference's operation order. Doubles always divide exactly.
// SPH_FLAT_RUNS  1: walk the nine row runs of the 27 cells as one loop (cells.cuh); 0: nested loops.
// SPH_PRUNE_ROWS 1: skip a row of cells whose slab is farther than R from the particle in y and z (the
//                same neighbours, in the same order); 0: visit all nine rows.
// SPH_DIRECT_LOOP 1: compile the neighbour loop twice, for reordered data (slot = row) and through `order`,
//                so the common loop reads consecutive rows with no per-candidate branch; 0: one loop that
//                tests the flag per candidate.
// SPH_PACKED     1: position and density share one (N, 4) array (x, y, z, rho), velocity and pressure another
//                (vx, vy, vz, P), and the boundary's positions carry Psi in w: a neighbour candidate is one
//                16-byte load instead of three, a neighbour's velocity, density and pressure one more instead
//                of five; 0: (N, 3) arrays and separate density and pressure.
#ifndef SPH_PACKED
#define SPH_PACKED 0
#endif
// Floats per row of the position and velocity arrays.
#if SPH_PACKED
#define SPH_STRIDE 4
#else
#define SPH_STRIDE 3
#endif
// Index of particle i's density (in the position array) or pressure (in the velocity array) when packed,
// else of the separate (N,) arrays.
#define SPH_FIELD(i) (SPH_PACKED ? SPH_STRIDE * (i) + 3 : (i))

// SPH_X_WINDOW   1: particles sorted by x inside each cell, and each row run cut to |dx| < R (cells.cuh);
//                0: sorted by previous row inside a cell, every candidate of the run visited.
#ifndef SPH_X_WINDOW
#define SPH_X_WINDOW 0
#endif
// SPH_COMPACT    1: the neighbour loop notes the rows of the neighbours in shared memory and runs the pair
//                terms over them afterwards (cells.cuh), SPH_COMPACT_CAPACITY at a time; SPH_BLOCK is the
//                launch's threads per block. 0: the pair terms run inside the candidate loop.
#ifndef SPH_COMPACT
#define SPH_COMPACT 0
#endif
#ifndef SPH_COMPACT_CAPACITY
#define SPH_COMPACT_CAPACITY 32
#endif
#ifndef SPH_BLOCK
#define SPH_BLOCK 256
#endif
#ifndef SPH_PRUNE_ROWS
#define SPH_PRUNE_ROWS 0
#endif
#ifndef SPH_DIRECT_LOOP
#define SPH_DIRECT_LOOP 0
#endif
#ifndef SPH_FAST_MATH
#define SPH_FAST_MATH 0
#endif
#ifndef SPH_FLAT_RUNS
#define SPH_FLAT_RUNS 0
#endif
// SPH_FLUID_GRID 1: the fluid's own grid, fitted to the particles' bounding box every step with cells of
//                R / subdivision (neighbours.cu fit_grid), and the neighbour loop that visits only the cells
//                within R (cells.cuh for_each_neighbour_pruned); 0: the domain's grid of cells R, 27 cells.
#ifndef SPH_FLUID_GRID
#define SPH_FLUID_GRID 0
#endif
// SPH_RUN_LIST   1: the fluid grid's loop notes each row's run of candidates in shared memory first, up to
//                SPH_RUN_CAPACITY at a time, and walks them as one flat loop (cells.cuh walk_runs); 0: nested
//                loops, each row's run walked as it is found.
// SPH_FAST_SQRT  1: pair distances in float32 from the approximate reciprocal square root (sph_distance);
//                0: IEEE sqrtf.
#ifndef SPH_FAST_SQRT
#define SPH_FAST_SQRT 0
#endif
// SPH_FTZ_APPROX 1: the approximate reciprocal square roots of SPH_FAST_SQRT and SPH_FAST_ROWS and the fast
//                division of SPH_FAST_MATH in their flush-to-zero PTX forms (rsqrt.approx.ftz.f32,
//                div.approx.ftz.f32), without the compiler's handling of denormal operands around them (the
//                same bits for normal operands and results); 0: rsqrtf and __fdividef.
#ifndef SPH_FTZ_APPROX
#define SPH_FTZ_APPROX 0
#endif
// SPH_BOX_IN_MOVE 1: forces_move also writes the moved particles' box, block by block, for the next step's
//                bounding_box (sph.cu); 0: that code is not compiled.
#ifndef SPH_BOX_IN_MOVE
#define SPH_BOX_IN_MOVE 0
#endif
// SPH_PREFETCH_ROWS 1: the fluid grid's pruned loop loads the next row's first and last slot from the start
//                table before it walks the current row's candidates, so that those two loads wait behind the
//                walk instead of in front of it (the same rows and candidates, in the same order); 0: each
//                row's loads, then its walk.
#ifndef SPH_PREFETCH_ROWS
#define SPH_PREFETCH_ROWS 0
#endif
// SPH_FAST_ROWS  1: the fluid grid's row half-widths from the approximate reciprocal square root (float32,
//                CUDA); its error, ~1e-6 cell, is far inside the loop's margin. 0: IEEE sqrt.
#ifndef SPH_FAST_ROWS
#define SPH_FAST_ROWS 0
#endif
// SPH_FORCES_MIN_BLOCKS  n > 0: __launch_bounds__(SPH_BLOCK, n) on the forces kernel; 0: none.
// SPH_DENSITY_MIN_BLOCKS n > 0: the same on density_pressure; 0: none.
#ifndef SPH_FORCES_MIN_BLOCKS
#define SPH_FORCES_MIN_BLOCKS 0
#endif
#ifndef SPH_DENSITY_MIN_BLOCKS
#define SPH_DENSITY_MIN_BLOCKS 0
#endif
// SPH_PAIR_CAPACITY  c > 0: density_pressure notes each particle's neighbours in a list of c entries and
//                their number; forces then runs over that list instead of walking the cells again, for
//                every particle whose neighbours fit (the others walk). SPH_PAIR_SHORT 0: an int32 row per
//                neighbour, 4 (c + 1) bytes per particle; 1: 16-bit steps between neighbours' slots, about
//                one entry per neighbour, 2 c + 4 bytes (cells.cuh PairWriter). 0: no list, both passes walk.
// SPH_PAIR_GROUP  with SPH_PAIR_SHORT: 32-bit words stored at once, 1 (each word as it fills) or 4 (one
//                16-byte vector store per 8 entries; the list rounds up to whole groups).
#ifndef SPH_PAIR_CAPACITY
#define SPH_PAIR_CAPACITY 0
#endif
#ifndef SPH_RUN_LIST
#define SPH_RUN_LIST 0
#endif
#ifndef SPH_RUN_CAPACITY
#define SPH_RUN_CAPACITY 16
#endif

#ifdef __CUDACC__
#define SPH_INLINE __device__ __forceinline__
#define SPH_RESTRICT __restrict__
SPH_INLINE float sph_sqrt(float x) { return sqrtf(x); }
SPH_INLINE double sph_sqrt(double x) { return sqrt(x); }
SPH_INLINE float sph_floor(float x) { return floorf(x); }
SPH_INLINE double sph_floor(double x) { return floor(x); }
SPH_INLINE float sph_exp(float x) { return expf(x); }
SPH_INLINE double sph_exp(double x) { return exp(x); }
SPH_INLINE double sph_cbrt(double x) { return cbrt(x); }
SPH_INLINE int sph_float_as_int(float x) { return __float_as_int(x); }
SPH_INLINE float sph_int_as_float(int x) { return __int_as_float(x); }
#else
#define SPH_INLINE static inline
#define SPH_RESTRICT __restrict
SPH_INLINE float sph_sqrt(float x) { return std::sqrt(x); }
SPH_INLINE double sph_sqrt(double x) { return std::sqrt(x); }
SPH_INLINE float sph_floor(float x) { return std::floor(x); }
SPH_INLINE double sph_floor(double x) { return std::floor(x); }
SPH_INLINE float sph_exp(float x) { return std::exp(x); }
SPH_INLINE double sph_exp(double x) { return std::exp(x); }
SPH_INLINE double sph_cbrt(double x) { return std::cbrt(x); }
SPH_INLINE int sph_float_as_int(float x) { int i; std::memcpy(&i, &x, sizeof i); return i; }
SPH_INLINE float sph_int_as_float(int i) { float x; std::memcpy(&x, &i, sizeof x); return x; }
#endif

// Four consecutive values p[0..3] of a 16-byte aligned row: one vector load or store on the GPU (two for
// double).
#ifdef __CUDACC__
SPH_INLINE void sph_load4(const float* p, float& x, float& y, float& z, float& w) {
    const float4 v = *reinterpret_cast<const float4*>(p);
    x = v.x; y = v.y; z = v.z; w = v.w;
}
SPH_INLINE void sph_load4(const double* p, double& x, double& y, double& z, double& w) {
    const double2 a = reinterpret_cast<const double2*>(p)[0];
    const double2 b = reinterpret_cast<const double2*>(p)[1];
    x = a.x; y = a.y; z = b.x; w = b.y;
}
SPH_INLINE void sph_store4(float* p, float x, float y, float z, float w) {
    float4 v;
    v.x = x; v.y = y; v.z = z; v.w = w;
    *reinterpret_cast<float4*>(p) = v;
}
SPH_INLINE void sph_store4(double* p, double x, double y, double z, double w) {
    double2 a, b;
    a.x = x; a.y = y; b.x = z; b.y = w;
    reinterpret_cast<double2*>(p)[0] = a;
    reinterpret_cast<double2*>(p)[1] = b;
}
// Four consecutive 32-bit words of a 16-byte aligned group: one vector load or store.
SPH_INLINE void sph_load_words4(const unsigned int* p, unsigned int& a, unsigned int& b, unsigned int& c,
                                unsigned int& d) {
    const uint4 v = *reinterpret_cast<const uint4*>(p);
    a = v.x; b = v.y; c = v.z; d = v.w;
}
SPH_INLINE void sph_store_words4(unsigned int* p, unsigned int a, unsigned int b, unsigned int c, unsigned int d) {
    uint4 v;
    v.x = a; v.y = b; v.z = c; v.w = d;
    *reinterpret_cast<uint4*>(p) = v;
}
#else
template <typename T>
SPH_INLINE void sph_load4(const T* p, T& x, T& y, T& z, T& w) { x = p[0]; y = p[1]; z = p[2]; w = p[3]; }
SPH_INLINE void sph_load_words4(const unsigned int* p, unsigned int& a, unsigned int& b, unsigned int& c,
                                unsigned int& d) { a = p[0]; b = p[1]; c = p[2]; d = p[3]; }
SPH_INLINE void sph_store_words4(unsigned int* p, unsigned int a, unsigned int b, unsigned int c, unsigned int d) {
    p[0] = a; p[1] = b; p[2] = c; p[3] = d;
}
template <typename T>
SPH_INLINE void sph_store4(T* p, T x, T y, T z, T w) { p[0] = x; p[1] = y; p[2] = z; p[3] = w; }
#endif

// The distance r = sqrt(r2) of a pair (r2 >= 0): exact, or under SPH_FAST_SQRT (float32 only) the GPU's
// approximate reciprocal square root times r2 (a few ulp; 0 for r2 = 0, the particle itself).
SPH_INLINE double sph_distance(double r2) { return sph_sqrt(r2); }
// sqrt(w2) for w2 > 0: exact, or under SPH_FAST_ROWS (float32, CUDA) w2 times its approximate rsqrt.
SPH_INLINE double sph_positive_sqrt(double w2) { return sph_sqrt(w2); }
// The approximate reciprocal square root: rsqrtf, or under SPH_FTZ_APPROX the flush-to-zero form of the
// same PTX instruction (rsqrt.approx.ftz.f32): without flush-to-zero the compiler wraps the hardware's
// instruction in a scaling of denormal arguments, six more SASS instructions per call, for arguments below
// 1.2e-38 that the callers here never give it (the distance tests r2 against that bound instead of 0). For
// normal arguments both give the same bits.
#if SPH_FTZ_APPROX && defined(__CUDACC__)
SPH_INLINE float sph_rsqrt(float x) {
    float y;
    asm("rsqrt.approx.ftz.f32 %0, %1;" : "=f"(y) : "f"(x));
    return y;
}
#define SPH_SMALLEST_R2 1.17549435e-38f  // FLT_MIN: below it the flushed argument would give infinity
#elif defined(__CUDACC__)
SPH_INLINE float sph_rsqrt(float x) { return rsqrtf(x); }
#define SPH_SMALLEST_R2 0.0f
#endif
#if SPH_FAST_ROWS && defined(__CUDACC__)
// (A denormal w2 would give an infinite half-width under SPH_FTZ_APPROX: the whole row, a superset of the
// candidates, whose neighbours and their order are the same.)
SPH_INLINE float sph_positive_sqrt(float w2) { return w2 * sph_rsqrt(w2); }
#else
SPH_INLINE float sph_positive_sqrt(float w2) { return sph_sqrt(w2); }
#endif
#if SPH_FAST_SQRT && defined(__CUDACC__)
SPH_INLINE float sph_distance(float r2) { return r2 > SPH_SMALLEST_R2 ? r2 * sph_rsqrt(r2) : 0.0f; }
#else
SPH_INLINE float sph_distance(float r2) { return sph_sqrt(r2); }
#endif

// a / b: exact, or the fast float32 division under SPH_FAST_MATH.
SPH_INLINE double sph_div(double a, double b) { return a / b; }
#if SPH_FAST_MATH && SPH_FTZ_APPROX && defined(__CUDACC__)
// __fdividef is div.approx.f32; its flush-to-zero form drops the scaling of denormal operands (three SASS
// instructions per call). The divisors here are densities, max(q, 1) and distances r > 0 (at least 1e-19 m,
// since r^2 >= FLT_MIN), none denormal.
SPH_INLINE float sph_div(float a, float b) {
    float y;
    asm("div.approx.ftz.f32 %0, %1, %2;" : "=f"(y) : "f"(a), "f"(b));
    return y;
}
#elif SPH_FAST_MATH
SPH_INLINE float sph_div(float a, float b) { return __fdividef(a, b); }
#else
SPH_INLINE float sph_div(float a, float b) { return a / b; }
#endif

// r / h, written as r * (1 / h) under SPH_FAST_MATH (1 / h is the same for every pair: the compiler hoists it).
template <typename T>
SPH_INLINE T sph_scale(T r, T h) {
#if SPH_FAST_MATH
    return r * (T(1) / h);
#else
    return r / h;
#endif
}

// The machine epsilon of T (the spacing of T's numbers just above 1).
template <typename T>
SPH_INLINE T sph_epsilon() { return sizeof(T) == sizeof(float) ? T(1.1920928955078125e-7) : T(2.220446049250313e-16); }

template <typename T>
SPH_INLINE T sph_max(T a, T b) { return a > b ? a : b; }
template <typename T>
SPH_INLINE T sph_min(T a, T b) { return a < b ? a : b; }

// True for every thread of the warp (those active here) when `predicate` is true for any of them: a decision
// the warp takes together. Emulated threads run one at a time, each deciding for itself.
#ifdef __CUDACC__
SPH_INLINE bool sph_any(bool predicate) { return __any_sync(__activemask(), predicate); }
#else
SPH_INLINE bool sph_any(bool predicate) { return predicate; }
#endif

// Index of the thread over a 1-D launch.
#define SPH_THREAD_INDEX (static_cast<long long>(blockIdx.x) * blockDim.x + threadIdx.x)
