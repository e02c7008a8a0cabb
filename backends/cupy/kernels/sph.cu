// The physics of one SPH step (sph/solver.py, docs/method.md), one thread per particle, as the reference
// backend (backends/numpy_ref.py) computes it:
//
//   density_pressure  rho_i = m sum_j W(r_ij), j over the cells within R with r_ij < R, i included (2)
//                     P_i = k (rho_i - rho0), or max(0, k (rho_i - rho0)) when clamp            (5)
//                     (SPH_PAIR_CAPACITY: and the list of the j found, which forces then reuses)
//   forces            a_i = sum_j [ -m Pi_ij F(r_ij) (x_i - x_j)
//                                   + mu m / (rho_i rho_j) L(r_ij) (v_j - v_i) ] + g          (6)
//                     Pi_ij = (P_i + P_j) / (2 rho_i rho_j)  (Mueller et al. 2003, monaghan = 0)
//                     Pi_ij = P_i / rho_i^2 + P_j / rho_j^2   (Monaghan 1992, monaghan = 1)
//   boundary          with fixed boundary particles b (Akinci et al. 2012, sph/boundary.py; boundary = 1):
//                     rho_i += sum_b Psi_b W(r_ib),  a_i += -(P_i / rho_i^2) sum_b Psi_b F(r_ib) (x_i - x_b),
//                     b over the boundary's own static cell table (bstart), the 27 cells of R
//   integrate         v += dt a; x += dt v                                                      (7)-(8)
//   collide_terrain   sph/terrain.py collide_with_terrain, rule 1-2 of its docstring
//   collide_box       clamp into the domain box, reverse and scale the outward normal velocity
//   forces_move       forces, integrate and both collisions in one pass: the step's last stage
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

template <typename T, int K>
__global__ void SPH_DENSITY_BOUNDS density_pressure(
        const T* SPH_RESTRICT pos, const int* SPH_RESTRICT start, int n, const T* SPH_RESTRICT grid_box,
        GRID_PARAMS(T), T support_radius, T radius2, T mass, T stiffness,
        T rest_density, int clamp, const T* SPH_RESTRICT bpos, const T* SPH_RESTRICT bpsi,
        const int* SPH_RESTRICT bstart, int boundary, T* SPH_RESTRICT density, T* SPH_RESTRICT pressure,
        int* SPH_RESTRICT pairs, int* SPH_RESTRICT pair_count, int* SPH_RESTRICT drift, int drift_groups) {
    const long long i = SPH_THREAD_INDEX;
    // The table was built drift_groups steps ago (0: this step): the walk reaches that much farther.
    const T margin = table_drift<1, T>(drift, drift_groups, support_radius);
    if (i >= n) return;
    const GridSpec<T> grid = load_grid(grid_box);  // the fluid's table
    const GridSpec<T> domain_grid = GRID_SPEC;     // the boundary's static table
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
    T rho = mass * sum;
    if (boundary) {
        // The boundary's particles are sorted by cell once, with their own table over the domain's grid.
        T boundary_sum = T(0);
        auto add_boundary = [&](int b, T, T, T, T r2) {
            boundary_sum += bpsi[b] * kernel_w<K>(sph_sqrt(r2), support_radius);
        };
        for_each_neighbour(bpos, bstart, domain_grid, xi, yi, zi, radius2, add_boundary);
        rho += boundary_sum;
    }
    density[i] = rho;
    const T p = stiffness * (rho - rest_density);
    pressure[i] = clamp && p < T(0) ? T(0) : p;
}

// The inputs of the force sum, as forces and forces_move take them: the fluid's positions, velocities,
// densities and pressures (rows in cell order), its cell table and grid, the
// boundary particles', and this step's pair list (use_pairs: the host knows that density_pressure ran on
// these rows and positions and no stage has moved them since), and the drift of the table's positions since it
// was built (drift_groups steps ago; cells.cuh table_drift), which walks without the list need.
#define FORCE_PARAMS(T) const T* SPH_RESTRICT pos, const T* SPH_RESTRICT vel, const T* SPH_RESTRICT density, \
    const T* SPH_RESTRICT pressure, const int* SPH_RESTRICT start, int n, const T* SPH_RESTRICT grid_box, \
    GRID_PARAMS(T), T support_radius, T radius2, T mass, T viscosity_mass, \
    T gravity_x, T gravity_y, T gravity_z, int monaghan, const T* SPH_RESTRICT bpos, const T* SPH_RESTRICT bpsi, \
    const int* SPH_RESTRICT bstart, int boundary, const int* SPH_RESTRICT pairs, const int* SPH_RESTRICT pair_count, \
    int use_pairs, int* SPH_RESTRICT drift, int drift_groups
#define FORCE_ARGS pos, vel, density, pressure, start, n, grid_box, grid_origin_x, grid_origin_y, \
    grid_origin_z, grid_cell_size, grid_nx, grid_ny, grid_nz, support_radius, radius2, mass, viscosity_mass, \
    gravity_x, gravity_y, gravity_z, monaghan, bpos, bpsi, bstart, boundary, pairs, pair_count, use_pairs, drift, \
    drift_groups

// a = the acceleration (6) of particle row i, gravity included.
template <typename T, int K>
SPH_INLINE void particle_acceleration(FORCE_PARAMS(T), long long i, T a[3]) {
    const GridSpec<T> grid = load_grid(grid_box);  // the fluid's table
    const GridSpec<T> domain_grid = GRID_SPEC;     // the boundary's static table
    const T vxi = vel[3 * i], vyi = vel[3 * i + 1], vzi = vel[3 * i + 2];
    const T rho_i = density[i];
    const T p_i = pressure[i];
    const T xi = pos[3 * i], yi = pos[3 * i + 1], zi = pos[3 * i + 2];
    const T minus_mass = -mass;
#if SPH_FAST_MATH
    const T inverse_rho_i = sph_div(T(1), rho_i);
    const T p_over_rho2_i = p_i * inverse_rho_i * inverse_rho_i;  // Monaghan's P_i / rho_i^2
#else
    const T p_over_rho2_i = p_i / (rho_i * rho_i);
#endif
    T ax = T(0), ay = T(0), az = T(0);
    // The branch on `monaghan` is the same for every thread of the launch: no divergence.
    auto add = [&](int j, T dx, T dy, T dz, T r2) {
                           const T r = sph_distance(r2);
                           const T rho_j = density[j];
                           const T p_j = pressure[j];
                           const T vxj = vel[3 * j], vyj = vel[3 * j + 1], vzj = vel[3 * j + 2];
                           const T grad_factor = kernel_grad_factor<K>(r, support_radius);
                           const T laplacian = kernel_laplacian_given<K>(r, support_radius, grad_factor);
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
                           ax += pressure_coeff * dx + viscous_coeff * (vxj - vxi);
                           ay += pressure_coeff * dy + viscous_coeff * (vyj - vyi);
                           az += pressure_coeff * dz + viscous_coeff * (vzj - vzi);
                       };
#if SPH_PAIR_CAPACITY > 0
    // The list of this step's density pass (use_pairs), unless it overflowed: then the walk, as without a
    // list.
    const int listed = use_pairs ? pair_count[i] : SPH_PAIR_OVERFLOW;
    if (listed != SPH_PAIR_OVERFLOW) {
        for_each_listed_neighbour(pos, pairs, listed, n, i, xi, yi, zi, add);
    } else {
        // The walk, over a table built drift_groups steps ago: the margin of how far its particles moved.
        const T margin = table_drift<0, T>(drift, drift_groups, support_radius);
        for_each_neighbour_pruned(pos, start, grid, xi, yi, zi, radius2, margin, add);
    }
#else
    const T margin = table_drift<0, T>(drift, drift_groups, support_radius);
    for_each_neighbour_pruned(pos, start, grid, xi, yi, zi, radius2, margin, add);
#endif
    if (boundary) {
        // Akinci's boundary pressure force at the fluid particle's own P_i / rho_i^2; no viscosity.
        T bx = T(0), by = T(0), bz = T(0);
        auto add_boundary = [&](int b, T dx, T dy, T dz, T r2) {
            const T weight = bpsi[b] * kernel_grad_factor<K>(sph_sqrt(r2), support_radius);
            bx += weight * dx;
            by += weight * dy;
            bz += weight * dz;
        };
        for_each_neighbour(bpos, bstart, domain_grid, xi, yi, zi, radius2, add_boundary);
        ax -= p_over_rho2_i * bx;
        ay -= p_over_rho2_i * by;
        az -= p_over_rho2_i * bz;
    }
    a[0] = ax + gravity_x;
    a[1] = ay + gravity_y;
    a[2] = az + gravity_z;
}

template <typename T, int K>
__global__ void SPH_FORCES_BOUNDS forces(FORCE_PARAMS(T), T* SPH_RESTRICT acceleration) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    T a[3];
    particle_acceleration<T, K>(FORCE_ARGS, i, a);
#pragma unroll
    for (int c = 0; c < 3; ++c) acceleration[3 * i + c] = a[c];
}

// Semi-implicit Euler: the new velocity moves the particle.
template <typename T>
__global__ void integrate(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, const T* SPH_RESTRICT acceleration, int n,
                          T dt) {
    // One thread per component (3 n threads).
    const long long k = SPH_THREAD_INDEX;
    if (k >= 3LL * n) return;
    const T v = vel[k] + dt * acceleration[k];
    vel[k] = v;
    pos[k] = pos[k] + dt * v;
}

// The terrain's and the walls' scalars as the collision kernels take them (as GRID_PARAMS in cells.cuh):
// the height map (ny, nx) and the normal map (ny, nx, 3) in world axes, their size, the map's origin and pixel
// spacing along its two horizontal axes (axis_a, axis_b; axis_up vertical), -e and 1 - f of the terrain; the
// domain box and -e of its walls.
#define TERRAIN_PARAMS(T) const T* SPH_RESTRICT heights, const T* SPH_RESTRICT normals, int nx, int ny, \
    T origin_a, T origin_b, T spacing_a, T spacing_b, int axis_a, int axis_b, int axis_up, T minus_e, T keep
#define TERRAIN_ARGS heights, normals, nx, ny, origin_a, origin_b, spacing_a, spacing_b, axis_a, axis_b, axis_up, \
    minus_e, keep
#define WALL_PARAMS(T) T lower_x, T lower_y, T lower_z, T upper_x, T upper_y, T upper_z, T minus_e_walls
#define WALL_ARGS lower_x, lower_y, lower_z, upper_x, upper_y, upper_z, minus_e_walls

// Walls of the domain box, axis by axis, for particle i: a particle past a wall moving outwards has
// v <- -e v; then x is clamped into [lower, upper]. minus_e_walls = -e.
template <typename T>
SPH_INLINE void box_walls(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, long long i, WALL_PARAMS(T)) {
    const T lower[3] = {lower_x, lower_y, lower_z};
    const T upper[3] = {upper_x, upper_y, upper_z};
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
__global__ void collide_box(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, int n, WALL_PARAMS(T)) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    box_walls(pos, vel, i, WALL_ARGS);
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
// in world axes; axis_a, axis_b the horizontal axes (increasing), axis_up the vertical one.
// A NaN coordinate is clamped like any other (NaN compares false); the health check reports it.
template <typename T>
SPH_INLINE void terrain_contact(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, long long p, TERRAIN_PARAMS(T)) {
    T t, s;
    const int i = terrain_cell(pos[3 * p + axis_a], origin_a, spacing_a, nx, &t);
    const int j = terrain_cell(pos[3 * p + axis_b], origin_b, spacing_b, ny, &s);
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
    if (v_n < T(0)) v_n = minus_e * v_n;
#pragma unroll
    for (int c = 0; c < 3; ++c) vel[3 * p + c] = keep * tangential[c] + v_n * normal[c];
}

template <typename T>
__global__ void collide_terrain(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, int n, TERRAIN_PARAMS(T)) {
    const long long p = SPH_THREAD_INDEX;
    if (p >= n) return;
    terrain_contact(pos, vel, p, TERRAIN_ARGS);
}

// forces, integrate, collide_terrain (terrain = 1) and collide_box in one pass, the step's last stage: each
// thread sums its particle's acceleration as forces does (and stores it, for the output), moves the particle
// by semi-implicit Euler with integrate's arithmetic and meets the terrain and the walls as the collide
// kernels do. The neighbours' positions and velocities are still being read by other threads, so the moved
// particle goes to the second set of buffers (pos_out, vel_out), which the host then makes the state's. One
// launch and one pass over the particles instead of four.
// note_group >= 0 (rebuild_every): the step is the note_group-th since the fluid's cell table was built, and a
// later walk may use that table: the largest distance a particle moved goes to that group of `drift`
// (cells.cuh note_drift). -1: no table kept, nothing is noted.
template <typename T, int K>
__global__ void SPH_FORCES_BOUNDS forces_move(FORCE_PARAMS(T), T* SPH_RESTRICT acceleration, T dt, int terrain,
                                              TERRAIN_PARAMS(T), WALL_PARAMS(T), T* SPH_RESTRICT pos_out,
                                              T* SPH_RESTRICT vel_out, int note_group) {
    const long long i = SPH_THREAD_INDEX;
    float moved = 0.0f;  // m, |x_new - x_old| of this thread's particle when note_group >= 0
    // Every thread of a warp takes part in the drift's reduction: none returns early.
    if (i < n) {
        T a[3];
        particle_acceleration<T, K>(FORCE_ARGS, i, a);
#pragma unroll
        for (int c = 0; c < 3; ++c) {
            acceleration[3 * i + c] = a[c];
            const T v = vel[3 * i + c] + dt * a[c];
            vel_out[3 * i + c] = v;
            pos_out[3 * i + c] = pos[3 * i + c] + dt * v;
        }
        if (terrain) {
            terrain_contact(pos_out, vel_out, i, TERRAIN_ARGS);
        }
        box_walls(pos_out, vel_out, i, WALL_ARGS);
        if (SPH_KEEP_TABLE && note_group >= 0) {
            const T dx = pos_out[3 * i] - pos[3 * i];
            const T dy = pos_out[3 * i + 1] - pos[3 * i + 1];
            const T dz = pos_out[3 * i + 2] - pos[3 * i + 2];
            moved = static_cast<float>(sph_sqrt(dx * dx + dy * dy + dz * dz));
        }
    }
    if (note_group >= 0) note_drift(drift, note_group, moved);  // the same for every thread of the launch
}
