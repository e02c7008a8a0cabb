// Smoothing kernels W(r), F(r) = (dW/dr)/r and the viscosity kernel L(r), in 3-D: the CUDA twins of
// sph/kernels.py, with the same names and the same formulas, evaluated in the same order so that the GPU
// agrees with the reference to rounding. R is the support radius (m), r a distance (m), T float or double.
//
//   cubic spline (eq. 3), h = R/2, q = r/h, sigma = 1/pi:
//     W = sigma/h^3 {1 - 1.5 q^2 + 0.75 q^3 (q<1); 0.25 (2-q)^3 (q<2); 0}
//     F = sigma/h^5 {-3 + 2.25 q (q<1); -0.75 (2-q)^2 / max(q,1) (q<2); 0}
//   truncated Gaussian (eq. 4), h = R/3: W = C/h^3 exp(-q^2) (q<3), F = -2/h^2 W
//   Mueller 2003: poly6 W = 315/(64 pi R^9) (R^2-r^2)^3, spiky F = -3 (15/pi) (R-r)^2 / (R^6 r),
//                 viscosity L = 45/(pi R^6) (R-r)
//   quintic Wendland C2 (Wendland 1995), h = R/2, q = r/h, sigma = 21/(16 pi):
//     W = sigma/h^3 (1 - q/2)^4 (2q + 1) (q<2),  F = -5 sigma/h^5 (1 - q/2)^3 (q<2); 0 beyond
//   Morris viscosity kernel for the cubic spline, the Gaussian and the Wendland kernel: L = -2 F.
#pragma once

#include "device_math.cuh"

// 1/pi: CUBIC_SIGMA[3] of sph/kernels.py.
#define SPH_CUBIC_SIGMA_3D 0.3183098861837907
// 1 / (pi^1.5 erf(3) - 2 pi 3 exp(-9)): _gaussian_norm(3) of sph/kernels.py (a test checks the digits).
#define SPH_GAUSSIAN_NORM_3D 0.17966614821808718
#define SPH_GAUSSIAN_CUTOFF 3.0
// 315 / (64 pi) and 15 / pi: POLY6_NORM[3] and SPIKY_NORM[3].
#define SPH_POLY6_NORM_3D 1.5666814710608448
#define SPH_SPIKY_NORM_3D 4.7746482927568605
#define SPH_PI 3.141592653589793
// 21 / (16 pi): WENDLAND_SIGMA[3] of sph/kernels.py.
#define SPH_WENDLAND_SIGMA_3D 0.4177817256162253

// Kernel identifiers, the template argument K of the SPH kernels (backends/cupy/loader.py KERNEL_IDS).
#define SPH_CUBIC_SPLINE 0
#define SPH_GAUSSIAN 1
#define SPH_MULLER 2
#define SPH_WENDLAND 3

template <typename T>
SPH_INLINE T cubic_spline_w(T r, T R) {
    const T h = T(0.5) * R;
    const T q = sph_scale(r, h);
    T value;
    if (q < T(1)) {
        value = T(1) - T(1.5) * q * q + T(0.75) * q * q * q;
    } else if (q < T(2)) {
        const T d = T(2) - q;
        value = T(0.25) * (d * d * d);
    } else {
        value = T(0);
    }
    return T(SPH_CUBIC_SIGMA_3D) / (h * h * h) * value;
}

template <typename T>
SPH_INLINE T cubic_spline_grad_factor(T r, T R) {
    const T h = T(0.5) * R;
    const T q = sph_scale(r, h);
    T value;
    if (q < T(1)) {
        value = T(-3) + T(2.25) * q;
    } else if (q < T(2)) {
        const T d = T(2) - q;
        value = sph_div(T(-0.75) * (d * d), sph_max(q, T(1)));
    } else {
        value = T(0);
    }
    return T(SPH_CUBIC_SIGMA_3D) / (h * h * h * h * h) * value;
}

template <typename T>
SPH_INLINE T wendland_w(T r, T R) {
    const T h = T(0.5) * R;
    const T q = sph_scale(r, h);
    const T d = sph_max(T(1) - T(0.5) * q, T(0));
    const T d2 = d * d;
    const T value = d2 * d2 * (T(2) * q + T(1));
    return T(SPH_WENDLAND_SIGMA_3D) / (h * h * h) * value;
}

template <typename T>
SPH_INLINE T wendland_grad_factor(T r, T R) {
    const T h = T(0.5) * R;
    const T q = sph_scale(r, h);
    const T d = sph_max(T(1) - T(0.5) * q, T(0));
    const T value = T(-5) * (d * d * d);
    return T(SPH_WENDLAND_SIGMA_3D) / (h * h * h * h * h) * value;
}

template <typename T>
SPH_INLINE T gaussian_w(T r, T R) {
    const T h = R / T(SPH_GAUSSIAN_CUTOFF);
    const T q = sph_scale(r, h);
    return q < T(SPH_GAUSSIAN_CUTOFF) ? T(SPH_GAUSSIAN_NORM_3D) / (h * h * h) * sph_exp(-q * q) : T(0);
}

template <typename T>
SPH_INLINE T gaussian_grad_factor(T r, T R) {
    const T h = R / T(SPH_GAUSSIAN_CUTOFF);
    return T(-2) / (h * h) * gaussian_w(r, R);
}

template <typename T>
SPH_INLINE T poly6_w(T r, T R) {
    const T d = sph_max(R * R - r * r, T(0));
    const T R3 = R * R * R;
    return T(SPH_POLY6_NORM_3D) / (R3 * R3 * R3) * d * d * d;
}

template <typename T>
SPH_INLINE T spiky_w(T r, T R) {
    const T d = sph_max(R - r, T(0));
    const T R3 = R * R * R;
    return T(SPH_SPIKY_NORM_3D) / (R3 * R3) * d * d * d;
}

template <typename T>
SPH_INLINE T spiky_grad_factor(T r, T R) {
    if (!(r > T(0))) return T(0);  // x_i - x_j is 0 too: no force from a particle on itself
    const T d = sph_max(R - r, T(0));
    const T R3 = R * R * R;
    return sph_div(T(-3) * T(SPH_SPIKY_NORM_3D) / (R3 * R3) * d * d, r);
}

template <typename T>
SPH_INLINE T viscosity_laplacian(T r, T R) {
    const T R3 = R * R * R;
    return T(45.0 / SPH_PI) / (R3 * R3) * sph_max(R - r, T(0));
}

// Morris et al. (1997): L = -2 F, positive, for kernels whose own Laplacian changes sign.
template <typename T>
SPH_INLINE T morris_laplacian(T grad_factor) {
    return T(-2) * grad_factor;
}

// The kernel triple of sph.kernels.KERNEL_TABLE, chosen at compile time by K.
template <int K, typename T>
SPH_INLINE T kernel_w(T r, T R) {
    if (K == SPH_CUBIC_SPLINE) return cubic_spline_w(r, R);
    if (K == SPH_GAUSSIAN) return gaussian_w(r, R);
    if (K == SPH_WENDLAND) return wendland_w(r, R);
    return poly6_w(r, R);
}

template <int K, typename T>
SPH_INLINE T kernel_grad_factor(T r, T R) {
    if (K == SPH_CUBIC_SPLINE) return cubic_spline_grad_factor(r, R);
    if (K == SPH_GAUSSIAN) return gaussian_grad_factor(r, R);
    if (K == SPH_WENDLAND) return wendland_grad_factor(r, R);
    return spiky_grad_factor(r, R);
}

template <int K, typename T>
SPH_INLINE T kernel_laplacian(T r, T R) {
    if (K == SPH_CUBIC_SPLINE) return morris_laplacian(cubic_spline_grad_factor(r, R));
    if (K == SPH_GAUSSIAN) return morris_laplacian(gaussian_grad_factor(r, R));
    if (K == SPH_WENDLAND) return morris_laplacian(wendland_grad_factor(r, R));
    return viscosity_laplacian(r, R);
}

// The viscosity kernel when F = kernel_grad_factor<K>(r, R) is at hand: -2 F for the Morris kernels (the
// same number kernel_laplacian computes, without evaluating F twice), Mueller's own otherwise.
template <int K, typename T>
SPH_INLINE T kernel_laplacian_given(T r, T R, T grad_factor) {
    if (K == SPH_MULLER) return viscosity_laplacian(r, R);
    return morris_laplacian(grad_factor);
}
