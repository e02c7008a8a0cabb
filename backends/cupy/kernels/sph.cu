// The physics of one SPH step (sph/solver.py, docs/method.md), one thread per particle, as the reference
// backend (backends/numpy_ref.py) computes it:
//
//   density_pressure  rho_i = m sum_j W(r_ij), j over the cells within R with r_ij < R, i included (2)
//                     P_i = k (rho_i - rho0), or max(0, k (rho_i - rho0)) when clamp            (5)
//                     SPH_EOS_TAIT: P_i = B ((rho_i/rho0)^gamma - 1) (Tait; tait_pressure below)
//                     (SPH_PAIR_CAPACITY: and the list of the j found, which forces then reuses)
//                     SPH_DENSITY_CONTINUITY: rho_i is evolved (forces_move), only P_i from it
//   forces            a_i = sum_j [ -m Pi_ij F(r_ij) (x_i - x_j)
//                                   + mu m / (rho_i rho_j) L(r_ij) (v_j - v_i) ] + g          (6)
//                     Pi_ij = (P_i + P_j) / (2 rho_i rho_j)  (Mueller et al. 2003, monaghan = 0)
//                     Pi_ij = P_i / rho_i^2 + P_j / rho_j^2   (Monaghan 1992, monaghan = 1)
//                     SPH_ARTIFICIAL_VISCOSITY: instead of the mu term, -m Pi^visc_ij F(r_ij) (x_i - x_j),
//                     Pi^visc_ij = -alpha c0 h v_ij.x_ij / ((r^2 + 0.01 h^2) rho_bar_ij) when v_ij.x_ij < 0
//   boundary          with fixed boundary particles b (Akinci et al. 2012, sph/boundary.py; boundary = 1):
//                     rho_i += sum_b Psi_b W(r_ib),  a_i += -(P_i / rho_i^2) sum_b Psi_b F(r_ib) (x_i - x_b),
//                     b over the boundary's own static cell table (bstart), the 27 cells of R
//   integrate         v += dt a; x += dt v                                                      (7)-(8)
//   collide_terrain   sph/terrain.py collide_with_terrain, rule 1-2 of its docstring
//   collide_box       clamp into the domain box, reverse and scale the outward normal velocity
//   forces_move       forces, integrate and both collisions in one pass: the step's last stage
//                     (SPH_DENSITY_CONTINUITY: and rho += dt d rho/dt, d rho_i/dt = sum_j m v_ij . grad_i W_ij
//                     + the Molteni-Colagrossi diffusion D_ij + sum_b Psi_b v_i . grad_i W_ib)
//
// Each sum runs over the neighbours in the fixed order of cells.cuh, in registers: no atomics, so a run is
// repeatable bit for bit. T is float or double, K the smoothing kernel (smoothing.cuh).
#include "cells.cuh"
#include "smoothing.cuh"

// Threads per block of every launch (backends/cupy/launch.py THREADS_PER_BLOCK). With SPH_LAUNCH_BOUNDS
// (float32) the force kernels ask for registers that let 5 blocks share an SM, density_pressure for 6: the
// figures measured fastest (docs/performance.md). In float64 the same bounds would spill hundreds of bytes per
// thread, so there the compiler chooses.
#define SPH_BLOCK 256
#if SPH_LAUNCH_BOUNDS && defined(__CUDACC__)
#define SPH_DENSITY_BOUNDS __launch_bounds__(SPH_BLOCK, 6)
#define SPH_FORCES_BOUNDS __launch_bounds__(SPH_BLOCK, 5)
#else
#define SPH_DENSITY_BOUNDS
#define SPH_FORCES_BOUNDS
#endif

// The step's scalars, one block passed by value to every SPH kernel (it lives in the kernel's parameter space,
// as separate scalar arguments would). backends/cupy/loader.py reads this definition to build the matching
// NumPy structured type (the host fills each field by name, backend.py _step_params) and asserts its layout
// in the compiled program; a new scalar is one field here, its value there and its use.
template <typename T>
struct StepParams {
    int n;                      // fluid particles
    GridSpec<T> domain_grid;    // the domain's grid, over which the boundary's static table is built
    T support_radius, radius2;  // R (m), R^2 (m^2): the neighbour search's reach
    T mass;                     // m (kg)
    T stiffness, rest_density;  // k (Pa m^3 / kg), rho0 (kg / m^3) of P = k (rho - rho0)
    T tait_b, gamma;            // B (Pa), gamma of the Tait EOS (SPH_EOS_TAIT; unread otherwise)
    T viscosity_mass;           // mu m
    T alpha;                    // alpha of the artificial viscosity (SPH_ARTIFICIAL_VISCOSITY; unread otherwise)
    T sound_speed;              // c0 (m / s), sqrt(k): the artificial viscosity's c_ij
    T smoothing_length;         // h = R / the kernel's support ratio (m): the artificial viscosity's
    T diffusion;                // 2 delta h c0 m (kg m^2 / s) of the density diffusion (SPH_DENSITY_CONTINUITY)
    T gravity[3];               // g (m / s^2)
    T dt;                       // s
    int clamp;                  // 1: P = max(0, k (rho - rho0))
    int monaghan;               // the pressure form: 1 Monaghan's, 0 Mueller's
    int boundary;               // 1: boundary particles exist (else their arrays are placeholders)
    int use_pairs;              // 1: this step's density pass listed the pairs of these rows and positions
    int drift_groups;           // the fluid's table was built that many steps ago (cells.cuh table_drift)
    int note_group;             // forces_move: the drift group this step's displacement goes to, -1 none
    int terrain;                // forces_move: 1 to meet the terrain
    // The terrain's height map (ny, nx) and normal map: their size, origin and pixel spacing along the two
    // horizontal axes (axis_a, axis_b; axis_up vertical), -e and 1 - f.
    int terrain_nx, terrain_ny;
    T origin_a, origin_b, spacing_a, spacing_b;
    int axis_a, axis_b, axis_up;
    T terrain_minus_e, terrain_keep;
    T lower[3], upper[3];       // the domain box (m)
    T minus_e_walls;            // -e of its walls
};

// The viscosity is a compile-time choice too: SPH_ARTIFICIAL_VISCOSITY 1 replaces the laminar term (6) by
// Monaghan's artificial viscosity (sph/physics.py artificial_viscosity_term), so the default program is the
// laminar one, unchanged.
#ifndef SPH_ARTIFICIAL_VISCOSITY
#define SPH_ARTIFICIAL_VISCOSITY 0
#endif

// The equation of state is a compile-time choice (backend.py compile_defines), so the paper's linear EOS
// pays nothing for Tait's: SPH_EOS_TAIT 1 selects Tait's, and SPH_TAIT_WHOLE_GAMMA n >= 1 a whole gamma = n,
// raised by repeated squaring (sph/physics.py whole_power multiplies in the same order); 0 the library's pow
// for any other gamma (step.gamma).
#ifndef SPH_EOS_TAIT
#define SPH_EOS_TAIT 0
#endif

// The density too: SPH_DENSITY_CONTINUITY 1 evolves rho by the continuity equation with the Molteni-Colagrossi
// diffusion (sph/physics.py continuity_rate, density_diffusion_term): density_pressure keeps the state's rho
// and computes P from it, forces_move adds d rho_i/dt = sum_j [-m F (v_j - v_i).x_ij + D_ij]
// + sum_b Psi_b F v_i.x_ib and writes rho + dt d rho/dt to density_out. 0 (default): the summation (2).
#ifndef SPH_DENSITY_CONTINUITY
#define SPH_DENSITY_CONTINUITY 0
#endif
#ifndef SPH_TAIT_WHOLE_GAMMA
#define SPH_TAIT_WHOLE_GAMMA 0
#endif

SPH_INLINE float sph_pow(float x, float y) {
#ifdef __CUDACC__
    return powf(x, y);
#else
    return std::pow(x, y);
#endif
}
SPH_INLINE double sph_pow(double x, double y) {
#ifdef __CUDACC__
    return pow(x, y);
#else
    return std::pow(x, y);
#endif
}

// x^N by repeated squaring, N >= 1 known at compile time (the loop unrolls).
template <int N, typename T>
SPH_INLINE T whole_power(T x) {
    T result = T(0), base = x;
    bool first = true;
#pragma unroll
    for (int e = N; e > 0; e >>= 1) {
        if (e & 1) {
            result = first ? base : result * base;
            first = false;
        }
        if (e > 1) base = base * base;
    }
    return result;
}

// P = B ((rho/rho0)^gamma - 1), before the clamp.
template <typename T>
SPH_INLINE T tait_pressure(T rho, const StepParams<T>& step) {
    const T ratio = rho / step.rest_density;
#if SPH_TAIT_WHOLE_GAMMA > 0
    const T power = whole_power<SPH_TAIT_WHOLE_GAMMA>(ratio);
#else
    const T power = sph_pow(ratio, step.gamma);
#endif
    return step.tait_b * (power - T(1));
}

template <typename T, int K>
__global__ void SPH_DENSITY_BOUNDS density_pressure(
        const T* SPH_RESTRICT pos, const int* SPH_RESTRICT start, const T* SPH_RESTRICT grid_box,
        const T* SPH_RESTRICT bpos, const T* SPH_RESTRICT bpsi, const int* SPH_RESTRICT bstart,
        T* SPH_RESTRICT density, T* SPH_RESTRICT pressure, int* SPH_RESTRICT pairs, int* SPH_RESTRICT pair_count,
        int* SPH_RESTRICT drift, StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    const int n = step.n;
    const T support_radius = step.support_radius, radius2 = step.radius2;
    // The table was built drift_groups steps ago (0: this step): the walk reaches that much farther.
    const T margin = table_drift<1, T>(drift, step.drift_groups, support_radius);
    if (i >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);  // the fluid's table
    const GridSpec<T> domain_grid = step.domain_grid;  // the boundary's static table
    T sum = T(0);
    const T xi = pos[3 * i], yi = pos[3 * i + 1], zi = pos[3 * i + 2];
#if SPH_PAIR_CAPACITY > 0
    // The neighbours as they are found, noted for the forces pass (cells.cuh PairWriter).
    PairWriter noted = pair_writer(pairs, n, i);
    auto add = [&](int j, T, T, T, T r2) {
        sum += kernel_w<K>(sph_distance(r2), support_radius);
        write_pair(noted, j);
    };
#else
    auto add = [&](int, T, T, T, T r2) { sum += kernel_w<K>(sph_distance(r2), support_radius); };
#endif
    for_each_neighbour_pruned(pos, start, grid, xi, yi, zi, radius2, margin, add);
#if SPH_PAIR_CAPACITY > 0
    pair_count[i] = finish_pairs(noted);
#endif
#if SPH_DENSITY_CONTINUITY
    (void)sum;  // the walk only notes the pairs for the forces pass: rho is the evolved one
    (void)domain_grid;
    (void)bpos;
    (void)bpsi;
    (void)bstart;
    const T rho = density[i];
#else
    T rho = step.mass * sum;
    if (step.boundary) {
        // The boundary's particles are sorted by cell once, with their own table over the domain's grid.
        T boundary_sum = T(0);
        auto add_boundary = [&](int b, T, T, T, T r2) {
            boundary_sum += bpsi[b] * kernel_w<K>(sph_sqrt(r2), support_radius);
        };
        for_each_neighbour(bpos, bstart, domain_grid, xi, yi, zi, radius2, add_boundary);
        rho += boundary_sum;
    }
    density[i] = rho;
#endif
#if SPH_EOS_TAIT
    const T p = tait_pressure(rho, step);
#else
    const T p = step.stiffness * (rho - step.rest_density);
#endif
    pressure[i] = step.clamp && p < T(0) ? T(0) : p;
}

// The arrays of the force sum, as forces and forces_move take them: the fluid's positions, velocities,
// densities and pressures (rows in cell order), its cell table and grid, the boundary particles', and this
// step's pair list (step.use_pairs: the host knows that density_pressure ran on these rows and positions and
// no stage has moved them since), and the drift of the table's positions since it was built
// (step.drift_groups steps ago; cells.cuh table_drift), which walks without the list need.
#define FORCE_PARAMS(T) const T* SPH_RESTRICT pos, const T* SPH_RESTRICT vel, const T* SPH_RESTRICT density, \
    const T* SPH_RESTRICT pressure, const int* SPH_RESTRICT start, const T* SPH_RESTRICT grid_box, \
    const T* SPH_RESTRICT bpos, const T* SPH_RESTRICT bpsi, const int* SPH_RESTRICT bstart, \
    const int* SPH_RESTRICT pairs, const int* SPH_RESTRICT pair_count, int* SPH_RESTRICT drift
#define FORCE_ARGS pos, vel, density, pressure, start, grid_box, bpos, bpsi, bstart, pairs, pair_count, drift

// a = the acceleration (6) of particle row i, gravity included.
template <typename T, int K>
SPH_INLINE void particle_acceleration(FORCE_PARAMS(T), const StepParams<T>& step, long long i, T a[3],
                                      T* density_rate) {
    const GridSpec<T> grid = load_grid(grid_box);  // the fluid's table
    const GridSpec<T> domain_grid = step.domain_grid;  // the boundary's static table
    const int monaghan = step.monaghan;
    const T support_radius = step.support_radius, radius2 = step.radius2, viscosity_mass = step.viscosity_mass;
    const T vxi = vel[3 * i], vyi = vel[3 * i + 1], vzi = vel[3 * i + 2];
    const T rho_i = density[i];
    const T p_i = pressure[i];
    const T xi = pos[3 * i], yi = pos[3 * i + 1], zi = pos[3 * i + 2];
    const T minus_mass = -step.mass;
#if SPH_FAST_MATH
    const T inverse_rho_i = sph_div(T(1), rho_i);
    const T p_over_rho2_i = p_i * inverse_rho_i * inverse_rho_i;  // Monaghan's P_i / rho_i^2
#else
    const T p_over_rho2_i = p_i / (rho_i * rho_i);
#endif
#if SPH_ARTIFICIAL_VISCOSITY
    const T alpha_sound_speed = step.alpha * step.sound_speed, smoothing_length = step.smoothing_length;
    const T eta2 = T(0.01) * smoothing_length * smoothing_length;  // physics.ARTIFICIAL_VISCOSITY_ETA2 h^2
#endif
    T ax = T(0), ay = T(0), az = T(0);
#if SPH_DENSITY_CONTINUITY
    T rate = T(0);  // d rho_i / dt
    const T diffusion = step.diffusion;
    const T diffusion_eta2 = T(0.01) * step.smoothing_length * step.smoothing_length;  // DENSITY_DIFFUSION_ETA2
#endif
    // The branch on `monaghan` is the same for every thread of the launch: no divergence.
    auto add = [&](int j, T dx, T dy, T dz, T r2) {
                           const T r = sph_distance(r2);
                           const T rho_j = density[j];
                           const T p_j = pressure[j];
                           const T vxj = vel[3 * j], vyj = vel[3 * j + 1], vzj = vel[3 * j + 2];
                           const T grad_factor = kernel_grad_factor<K>(r, support_radius);
                           const T laplacian = kernel_laplacian_given<K>(r, support_radius, grad_factor);
#if SPH_DENSITY_CONTINUITY
                           // m v_ij . grad_i W_ij, then D_ij (physics.density_diffusion_term)
                           rate += minus_mass * grad_factor * ((vxj - vxi) * dx + (vyj - vyi) * dy + (vzj - vzi) * dz);
                           rate += -diffusion * (rho_j - rho_i) * r2 * grad_factor / ((r2 + diffusion_eta2) * rho_j);
#endif
#if SPH_FAST_MATH
                           // One approximate division per pair: 1 / rho_j, or 1 / (rho_i rho_j).
                           T pressure_term, inverse_rho_ij;
                           if (monaghan) {
                               const T inverse_rho_j = sph_div(T(1), rho_j);
                               inverse_rho_ij = inverse_rho_i * inverse_rho_j;
                               pressure_term = p_over_rho2_i + p_j * inverse_rho_j * inverse_rho_j;
                           } else {
                               inverse_rho_ij = sph_div(T(1), rho_i * rho_j);
                               pressure_term = (p_i + p_j) * (T(0.5) * inverse_rho_ij);
                           }
                           const T pressure_coeff = minus_mass * pressure_term * grad_factor;
                           const T viscous_coeff = viscosity_mass * inverse_rho_ij * laplacian;
#else
                           // The reference's operation order (backends/numpy_ref.py forces).
                           const T rho_ij = rho_i * rho_j;
                           const T pressure_term = monaghan ? p_over_rho2_i + p_j / (rho_j * rho_j)
                                                            : (p_i + p_j) / (T(2) * rho_ij);
                           const T pressure_coeff = minus_mass * pressure_term * grad_factor;
                           const T viscous_coeff = viscosity_mass / rho_ij * laplacian;
#endif
#if SPH_ARTIFICIAL_VISCOSITY
                           // Monaghan's viscosity on approaching pairs, along x_i - x_j with the pressure,
                           // in the reference's operation order (sph/physics.py artificial_viscosity_term).
                           (void)viscous_coeff;
                           const T approach = -((vxj - vxi) * dx + (vyj - vyi) * dy + (vzj - vzi) * dz);
                           T viscous_pi = T(0);
                           if (approach < T(0)) {
                               const T mu = smoothing_length * approach / (r2 + eta2);
                               viscous_pi = -alpha_sound_speed * mu / (T(0.5) * (rho_i + rho_j));
                           }
                           const T coeff = pressure_coeff + minus_mass * viscous_pi * grad_factor;
                           ax += coeff * dx;
                           ay += coeff * dy;
                           az += coeff * dz;
#else
                           ax += pressure_coeff * dx + viscous_coeff * (vxj - vxi);
                           ay += pressure_coeff * dy + viscous_coeff * (vyj - vyi);
                           az += pressure_coeff * dz + viscous_coeff * (vzj - vzi);
#endif
                       };
#if SPH_PAIR_CAPACITY > 0
    // The list of this step's density pass (use_pairs), unless it overflowed: then the walk, as without a
    // list.
    const int listed = step.use_pairs ? pair_count[i] : SPH_PAIR_OVERFLOW;
    if (listed != SPH_PAIR_OVERFLOW) {
        for_each_listed_neighbour(pos, pairs, listed, step.n, i, xi, yi, zi, add);
    } else {
        // The walk, over a table built drift_groups steps ago: the margin of how far its particles moved.
        const T margin = table_drift<0, T>(drift, step.drift_groups, support_radius);
        for_each_neighbour_pruned(pos, start, grid, xi, yi, zi, radius2, margin, add);
    }
#else
    const T margin = table_drift<0, T>(drift, step.drift_groups, support_radius);
    for_each_neighbour_pruned(pos, start, grid, xi, yi, zi, radius2, margin, add);
#endif
    if (step.boundary) {
        // Akinci's boundary pressure force at the fluid particle's own P_i / rho_i^2; no viscosity.
        T bx = T(0), by = T(0), bz = T(0);
        auto add_boundary = [&](int b, T dx, T dy, T dz, T r2) {
            const T weight = bpsi[b] * kernel_grad_factor<K>(sph_sqrt(r2), support_radius);
            bx += weight * dx;
            by += weight * dy;
            bz += weight * dz;
#if SPH_DENSITY_CONTINUITY
            rate += weight * (vxi * dx + vyi * dy + vzi * dz);  // physics.boundary_continuity_rate
#endif
        };
        for_each_neighbour(bpos, bstart, domain_grid, xi, yi, zi, radius2, add_boundary);
        ax -= p_over_rho2_i * bx;
        ay -= p_over_rho2_i * by;
        az -= p_over_rho2_i * bz;
    }
    a[0] = ax + step.gravity[0];
    a[1] = ay + step.gravity[1];
    a[2] = az + step.gravity[2];
#if SPH_DENSITY_CONTINUITY
    *density_rate = rate;
#else
    (void)density_rate;
#endif
}

template <typename T, int K>
__global__ void SPH_FORCES_BOUNDS forces(FORCE_PARAMS(T), T* SPH_RESTRICT acceleration,
                                         StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= step.n) return;
    T a[3], rate;
    particle_acceleration<T, K>(FORCE_ARGS, step, i, a, &rate);
#pragma unroll
    for (int c = 0; c < 3; ++c) acceleration[3 * i + c] = a[c];
}

// Semi-implicit Euler: the new velocity moves the particle.
template <typename T>
__global__ void integrate(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, const T* SPH_RESTRICT acceleration,
                          StepParams<T> step) {
    // One thread per component (3 n threads).
    const long long k = SPH_THREAD_INDEX;
    const T dt = step.dt;
    if (k >= 3LL * step.n) return;
    const T v = vel[k] + dt * acceleration[k];
    vel[k] = v;
    pos[k] = pos[k] + dt * v;
}

// Walls of the domain box (step.lower, step.upper), axis by axis, for particle i: a particle past a wall
// moving outwards has v <- -e v; then x is clamped into [lower, upper]. step.minus_e_walls = -e.
template <typename T>
SPH_INLINE void box_walls(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, long long i, const StepParams<T>& step) {
    const T* lower = step.lower;
    const T* upper = step.upper;
    const T minus_e_walls = step.minus_e_walls;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        const T x = pos[3 * i + a];
        const T v = vel[3 * i + a];
        const bool low = x < lower[a];
        const bool high = x > upper[a];
        if ((low && v < T(0)) || (high && v > T(0))) vel[3 * i + a] = minus_e_walls * v;
        if (low) pos[3 * i + a] = lower[a];
        else if (high) pos[3 * i + a] = upper[a];
    }
}

template <typename T>
__global__ void collide_box(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= step.n) return;
    box_walls(pos, vel, i, step);
}

// Lower pixel index and fraction along one map axis, as sph.terrain._cell: f = clip((x - o) / s, 0, n - 1),
// i = min(floor(f), n - 2), t = f - i.
template <typename T>
SPH_INLINE int terrain_cell(T x, T origin, T spacing, int count, T* fraction) {
    T f = (x - origin) / spacing;
    f = f < T(0) ? T(0) : (f > T(count - 1) ? T(count - 1) : f);
    const T i = sph_min(sph_floor(f), T(count - 2));
    *fraction = f - i;
    return static_cast<int>(i);
}

// sph/terrain.py collide_with_terrain, particle by particle: sample the height h and the unit normal n
// bilinearly at the particle's horizontal position; if it is below (x_up < h): x_up = h, v_n = v.n,
// v_t = v - v_n n, v_n = -e v_n if v_n < 0, v = (1 - f) v_t + v_n n. heights (ny, nx), normals (ny, nx, 3)
// in world axes; axis_a, axis_b the horizontal axes (increasing), axis_up the vertical one; the map's other
// scalars are step's terrain_* fields.
// A NaN coordinate is clamped like any other (NaN compares false); the health check reports it.
template <typename T>
SPH_INLINE void terrain_contact(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, const T* SPH_RESTRICT heights,
                                const T* SPH_RESTRICT normals, long long p, const StepParams<T>& step) {
    const int nx = step.terrain_nx, ny = step.terrain_ny;
    const int axis_a = step.axis_a, axis_b = step.axis_b, axis_up = step.axis_up;
    T t, s;
    const int i = terrain_cell(pos[3 * p + axis_a], step.origin_a, step.spacing_a, nx, &t);
    const int j = terrain_cell(pos[3 * p + axis_b], step.origin_b, step.spacing_b, ny, &s);
    const long long k00 = static_cast<long long>(j) * nx + i;
    const long long k10 = k00 + 1, k01 = k00 + nx, k11 = k00 + nx + 1;
    const T w00 = (T(1) - t) * (T(1) - s), w10 = t * (T(1) - s), w01 = (T(1) - t) * s, w11 = t * s;
    const T height = w00 * heights[k00] + w10 * heights[k10] + w01 * heights[k01] + w11 * heights[k11];
    if (!(pos[3 * p + axis_up] < height)) return;
    T normal[3];
#pragma unroll
    for (int c = 0; c < 3; ++c) {
        normal[c] = w00 * normals[3 * k00 + c] + w10 * normals[3 * k10 + c] + w01 * normals[3 * k01 + c] +
                    w11 * normals[3 * k11 + c];
    }
    const T length = sph_sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2]);
#pragma unroll
    for (int c = 0; c < 3; ++c) normal[c] = normal[c] / length;
    pos[3 * p + axis_up] = height;
    const T v[3] = {vel[3 * p], vel[3 * p + 1], vel[3 * p + 2]};
    T v_n = v[0] * normal[0] + v[1] * normal[1] + v[2] * normal[2];
    T tangential[3];
#pragma unroll
    for (int c = 0; c < 3; ++c) tangential[c] = v[c] - v_n * normal[c];
    if (v_n < T(0)) v_n = step.terrain_minus_e * v_n;
#pragma unroll
    for (int c = 0; c < 3; ++c) vel[3 * p + c] = step.terrain_keep * tangential[c] + v_n * normal[c];
}

template <typename T>
__global__ void collide_terrain(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, const T* SPH_RESTRICT heights,
                                const T* SPH_RESTRICT normals, StepParams<T> step) {
    const long long p = SPH_THREAD_INDEX;
    if (p >= step.n) return;
    terrain_contact(pos, vel, heights, normals, p, step);
}

// forces, integrate, collide_terrain (step.terrain = 1) and collide_box in one pass, the step's last stage: each
// thread sums its particle's acceleration as forces does (and stores it, for the output), moves the particle
// by semi-implicit Euler with integrate's arithmetic and meets the terrain and the walls as the collide
// kernels do. The neighbours' positions and velocities are still being read by other threads, so the moved
// particle goes to the second set of buffers (pos_out, vel_out), which the host then makes the state's. One
// launch and one pass over the particles instead of four.
// step.note_group >= 0 (rebuild_every): the step is the note_group-th since the fluid's cell table was built, and a
// later walk may use that table: the largest distance a particle moved goes to that group of `drift`
// (cells.cuh note_drift). -1: no table kept, nothing is noted.
template <typename T, int K>
__global__ void SPH_FORCES_BOUNDS forces_move(FORCE_PARAMS(T), T* SPH_RESTRICT acceleration,
                                              const T* SPH_RESTRICT heights, const T* SPH_RESTRICT normals,
                                              T* SPH_RESTRICT pos_out, T* SPH_RESTRICT vel_out,
                                              T* SPH_RESTRICT density_out, StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    const T dt = step.dt;
    const int note_group = step.note_group;
    float moved = 0.0f;  // m, |x_new - x_old| of this thread's particle when note_group >= 0
    // Every thread of a warp takes part in the drift's reduction: none returns early.
    if (i < step.n) {
        T a[3], rate;
        particle_acceleration<T, K>(FORCE_ARGS, step, i, a, &rate);
#if SPH_DENSITY_CONTINUITY
        density_out[i] = density[i] + dt * rate;  // the step's semi-implicit Euler for rho
#else
        (void)density_out;
#endif
#pragma unroll
        for (int c = 0; c < 3; ++c) {
            acceleration[3 * i + c] = a[c];
            const T v = vel[3 * i + c] + dt * a[c];
            vel_out[3 * i + c] = v;
            pos_out[3 * i + c] = pos[3 * i + c] + dt * v;
        }
        if (step.terrain) {
            terrain_contact(pos_out, vel_out, heights, normals, i, step);
        }
        box_walls(pos_out, vel_out, i, step);
        if (SPH_KEEP_TABLE && note_group >= 0) {
            const T dx = pos_out[3 * i] - pos[3 * i];
            const T dy = pos_out[3 * i + 1] - pos[3 * i + 1];
            const T dz = pos_out[3 * i + 2] - pos[3 * i + 2];
            moved = static_cast<float>(sph_sqrt(dx * dx + dy * dy + dz * dz));
        }
    }
    if (note_group >= 0) note_drift(drift, note_group, moved);  // the same for every thread of the launch
}

// SPH_DENSITY_CONTINUITY: the evolved density follows the reorder of build_grid (which gathers position, velocity
// and id) through the particles' ids, a permutation of 0..n-1: density_by_id before it, density_from_id after.
template <typename T>
__global__ void density_by_id(const T* SPH_RESTRICT density, const int* SPH_RESTRICT id, int n,
                              T* SPH_RESTRICT by_id) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    by_id[id[i]] = density[i];
}

template <typename T>
__global__ void density_from_id(const T* SPH_RESTRICT by_id, const int* SPH_RESTRICT id, int n,
                                T* SPH_RESTRICT density) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    density[i] = by_id[id[i]];
}
