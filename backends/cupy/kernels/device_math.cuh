// Small portable layer under the kernels: inline qualifiers and the math functions for float and double.
//
// Under NVRTC/nvcc (__CUDACC__) these map to CUDA's device functions. Without it the same sources compile
// as plain C++ for backends/cupy/emulate.py, which runs the kernels thread by thread on the CPU so that their
// logic is tested where there is no GPU; there the CUDA built-ins come from emulate.py's prelude.
#pragma once

// Compile-time choices (backends/cupy/backend.py CupyBackend.compile_defines passes them as #defines):
// SPH_FAST_MATH      1: multiply by reciprocals of the support radius instead of dividing, the GPU's fast
//                    float32 division (__fdividef, 2 ulp) in the pair terms, and in float32 pair distances
//                    and the fluid loop's row half-widths from the approximate reciprocal square root;
//                    0: IEEE division and square roots everywhere, the reference's operation order.
//                    Doubles always divide and take square roots exactly.
// SPH_PAIR_CAPACITY  c > 0: density_pressure notes each particle's neighbours in a list of c 16-bit entries
//                    and forces runs over it instead of walking the cells again (cells.cuh PairWriter);
//                    0: no list, both passes walk.
// SPH_KEEP_TABLE     1: the fluid's cell table may serve the steps after the one that built it (cells.cuh
//                    table_drift); 0: built every step, and the kernels carry no drift bookkeeping.
// SPH_LAUNCH_BOUNDS  1: launch bounds on density_pressure and the force kernels (sph.cu; float32); 0: none.
// SPH_X_SUBDIVISION  N: the fluid grid's cells along x are R / 2 / N (cells.cuh; CupyBackend x_subdivision);
//                    1 (the default): cubic cells.
// (The formulation's choices, SPH_EOS_TAIT, SPH_ARTIFICIAL_VISCOSITY, SPH_DENSITY_CONTINUITY,
// SPH_DYNAMIC_BOUNDARY and SPH_ADAPTIVE_STEP, are described in sph.cu.)
#ifndef SPH_FAST_MATH
#define SPH_FAST_MATH 0
#endif
#ifndef SPH_PAIR_CAPACITY
#define SPH_PAIR_CAPACITY 0
#endif
#ifndef SPH_KEEP_TABLE
#define SPH_KEEP_TABLE 0
#endif
#ifndef SPH_LAUNCH_BOUNDS
#define SPH_LAUNCH_BOUNDS 0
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
SPH_INLINE unsigned long long sph_double_as_bits(double x) { return static_cast<unsigned long long>(__double_as_longlong(x)); }
SPH_INLINE double sph_bits_as_double(unsigned long long x) { return __longlong_as_double(static_cast<long long>(x)); }
SPH_INLINE int sph_lowest_bit(unsigned int x) { return __ffs(static_cast<int>(x)) - 1; }  // x != 0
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
SPH_INLINE unsigned long long sph_double_as_bits(double x) { unsigned long long i; std::memcpy(&i, &x, sizeof i); return i; }
SPH_INLINE double sph_bits_as_double(unsigned long long i) { double x; std::memcpy(&x, &i, sizeof x); return x; }
SPH_INLINE int sph_lowest_bit(unsigned int x) { return __builtin_ctz(x); }  // x != 0
#endif

// The distance r = sqrt(r2) of a pair (r2 >= 0) and sqrt(w2) of a row's half-width (w2 > 0): exact, or
// under SPH_FAST_MATH in float32 on the GPU r2 times its approximate reciprocal square root (a few ulp; 0 for
// r2 = 0, the particle itself). The half-width's error, ~1e-6 cell, is far inside the fluid loop's margin.
SPH_INLINE double sph_distance(double r2) { return sph_sqrt(r2); }
SPH_INLINE double sph_positive_sqrt(double w2) { return sph_sqrt(w2); }
#if SPH_FAST_MATH && defined(__CUDACC__)
SPH_INLINE float sph_distance(float r2) { return r2 > 0.0f ? r2 * rsqrtf(r2) : 0.0f; }
SPH_INLINE float sph_positive_sqrt(float w2) { return w2 * rsqrtf(w2); }
#else
SPH_INLINE float sph_distance(float r2) { return sph_sqrt(r2); }
SPH_INLINE float sph_positive_sqrt(float w2) { return sph_sqrt(w2); }
#endif

// a / b: exact, or the fast float32 division under SPH_FAST_MATH.
SPH_INLINE double sph_div(double a, double b) { return a / b; }
#if SPH_FAST_MATH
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

// Index of the thread over a 1-D launch.
#define SPH_THREAD_INDEX (static_cast<long long>(blockIdx.x) * blockDim.x + threadIdx.x)

// A field's byte offset in a struct as a constant expression, for the host-layout checks that
// backends/cupy/loader.py layout_checks appends: NVRTC has no <cstddef> and no __builtin_offsetof, but its
// front end's __INTADDR__ folds the classic null-pointer form to a constant.
#if defined(__CUDACC_RTC__)
#define SPH_OFFSETOF(type, field) __INTADDR__(&((type*)0)->field)
#else
#define SPH_OFFSETOF(type, field) __builtin_offsetof(type, field)
#endif
