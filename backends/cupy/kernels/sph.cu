// The physics of one SPH step (sph/solver.py, docs/method.md), one thread per particle, as the reference
// backend (backends/numpy_ref.py) computes it:
//
//   density_pressure  rho_i = m sum_j W(r_ij), j over the cells within R with r_ij < R, i included (2)
//                     P_i = k (rho_i - rho0), or max(0, k (rho_i - rho0)) when clamp            (5)
//                     SPH_EOS_TAIT: P_i = B ((rho_i/rho0)^gamma - 1) (Tait; tait_pressure below)
//                     (SPH_PAIR_CAPACITY: and the list of the j found, which forces then reuses)
//                     SPH_DENSITY_CONTINUITY: rho_i is evolved (forces_move, advance_particles), only P_i
//                     from it
//   forces            a_i = sum_j [ -m Pi_ij F(r_ij) (x_i - x_j)
//                                   + mu m / (rho_i rho_j) L(r_ij) (v_j - v_i) ] + g          (6)
//                     Pi_ij = (P_i + P_j) / (2 rho_i rho_j)  (Mueller et al. 2003, monaghan = 0)
//                     Pi_ij = P_i / rho_i^2 + P_j / rho_j^2   (Monaghan 1992, monaghan = 1)
//                     SPH_ARTIFICIAL_VISCOSITY: instead of the mu term, -m Pi^visc_ij F(r_ij) (x_i - x_j),
//                     Pi^visc_ij = -alpha c0 h v_ij.x_ij / ((r^2 + 0.01 h^2) rho_bar_ij) when v_ij.x_ij < 0
//   boundary          with fixed boundary particles b (Akinci et al. 2012, sph/boundary.py; boundary = 1):
//                     rho_i += sum_b Psi_b W(r_ib),  a_i += -(P_i / rho_i^2) sum_b Psi_b F(r_ib) (x_i - x_b),
//                     b over the boundary's own static cell table (bstart), walked as the fluid's
//   integrate         v += dt a; x += dt v                                                      (7)-(8)
//   collide_terrain   sph/terrain.py collide_with_terrain, rule 1-2 of its docstring
//   collide_box       clamp into the domain box, reverse and scale the outward normal velocity
//   forces_move       forces, integrate and both collisions in one pass: the step's last stage
//                     (SPH_DENSITY_CONTINUITY: and rho += dt d rho/dt, d rho_i/dt = sum_j m v_ij . grad_i W_ij
//                     + the Molteni-Colagrossi diffusion D_ij less its hydrostatic part (Fourtakas et al.
//                     2019) + sum_b Psi_b v_i . grad_i W_ib)
//   The clocked step (adaptive dt, Verlet, dynamic boundaries; sph.model.Clock): forces, then
//   choose_step      dt from the forces pass's maxima (SPH_ADAPTIVE_STEP; sph/physics.py time_step,
//                    step_toward) or the fixed one, into the device clock, with no host round trip
//   boundary_update  the dynamic boundary's rho_b += dt sum_j m v_j . (x_j - x_b) F (+ the density diffusion's
//                    D_bj with SPH_BOUNDARY_DIFFUSION), kept >= rho0 (SPH_DYNAMIC_BOUNDARY; boundary_pressure
//                    gives P_b = EOS(rho_b) before the forces)
//   advance_particles semi-implicit Euler or Verlet of x, v (and an evolved rho) by the clock's dt, then the
//                    terrain and the walls, in place
//
// Each sum runs over the neighbours in the fixed order of cells.cuh, in registers: no atomics, so a run is
// repeatable bit for bit. T is float or double, K the smoothing kernel (smoothing.cuh).
#include "cells.cuh"
#include "smoothing.cuh"

// Threads per block of every launch (backends/cupy/launch.py THREADS_PER_BLOCK). With SPH_LAUNCH_BOUNDS
// (float32) forces_move asks for registers that let 5 blocks share an SM, density_pressure for 6, and the
// clocked step's forces for 4 (64 registers: its weakly compressible pair body spills at 48): the figures
// measured fastest (docs/performance.md). In float64 the same bounds would spill hundreds of bytes per
// thread, so there the compiler chooses.
#define SPH_BLOCK 256
#if SPH_LAUNCH_BOUNDS && defined(__CUDACC__)
#define SPH_DENSITY_BOUNDS __launch_bounds__(SPH_BLOCK, 6)
#define SPH_FORCES_BOUNDS __launch_bounds__(SPH_BLOCK, 5)
#define SPH_CLOCKED_FORCES_BOUNDS __launch_bounds__(SPH_BLOCK, 4)
#else
#define SPH_DENSITY_BOUNDS
#define SPH_FORCES_BOUNDS
#define SPH_CLOCKED_FORCES_BOUNDS
#endif

// The step's scalars, one block passed by value to every SPH kernel (it lives in the kernel's parameter space,
// as separate scalar arguments would). backends/cupy/loader.py reads this definition to build the matching
// NumPy structured type (the host fills each field by name, backend.py _step_params) and asserts its layout
// in the compiled program; a new scalar is one field here, its value there and its use.
template <typename T>
struct StepParams {
    int n;                      // fluid particles
    GridSpec<T> boundary_grid;  // the boundary's static table: the domain's box, cells of R / 2 (or R)
    T support_radius, radius2;  // R (m), R^2 (m^2): the neighbour search's reach
    T mass;                     // m (kg)
    T stiffness, rest_density;  // k (Pa m^3 / kg), rho0 (kg / m^3) of P = k (rho - rho0)
    T tait_b, gamma;            // B (Pa), gamma of the Tait EOS (SPH_EOS_TAIT; unread otherwise)
    T viscosity_mass;           // mu m
    T alpha;                    // alpha of the artificial viscosity (SPH_ARTIFICIAL_VISCOSITY; unread otherwise)
    T sound_speed;              // c0 (m / s), sqrt(k): the artificial viscosity's c_ij
    T smoothing_length;         // h = R / the kernel's support ratio (m): the artificial viscosity's
    T diffusion;                // 2 delta h c0 m (kg m^2 / s) of the density diffusion (SPH_DENSITY_CONTINUITY)
    int fourtakas;              // 1: the diffusion less its hydrostatic part (Fourtakas et al. 2019), 0: Molteni's
    T gravity[3];               // g (m / s^2)
    T dt;                       // s
    int clamp;                  // 1: P = max(0, k (rho - rho0))
    int monaghan;               // the pressure form: 1 Monaghan's, 0 Mueller's
    int boundary;               // 1: boundary particles exist (else their arrays are placeholders)
    int use_pairs;              // 1: this step's density pass listed the pairs of these rows and positions
    int drift_groups;           // the fluid's table was built that many steps ago (cells.cuh table_drift)
    int note_group;             // forces_move, advance_particles: this step's displacement's drift group, -1 none
    int terrain;                // forces_move: 1 to meet the terrain
    // The terrain's height map (ny, nx) and normal map: their size, origin and pixel spacing along the two
    // horizontal axes (axis_a, axis_b; axis_up vertical), -e and 1 - f.
    int terrain_nx, terrain_ny;
    T origin_a, origin_b, spacing_a, spacing_b;
    int axis_a, axis_b, axis_up;
    T terrain_minus_e, terrain_keep;
    T lower[3], upper[3];       // the domain box (m)
    T minus_e_walls;            // -e of its walls
    // The clocked step (choose_step, advance_particles, boundary_update).
    int boundary_count;         // B, the boundary particles
    int verlet;                 // 1: the Verlet integrator, 0: semi-implicit Euler
    int verlet_every;           // Verlet: steps k with k % verlet_every == 0 are Euler steps
    T cfl;                      // C of the adaptive step
    T dt_min;                   // s, the adaptive step's floor
    T kinematic_viscosity;      // nu = mu / rho0 (m^2 / s): the adaptive step's viscous limit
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
// diffusion less its hydrostatic part (sph/physics.py continuity_rate, density_diffusion_term,
// hydrostatic_density_difference): density_pressure keeps the state's rho
// and computes P from it, forces_move adds d rho_i/dt = sum_j [-m F (v_j - v_i).x_ij + D_ij]
// + sum_b Psi_b F v_i.x_ib and writes rho + dt d rho/dt to density_out. 0 (default): the summation (2).
#ifndef SPH_DENSITY_CONTINUITY
#define SPH_DENSITY_CONTINUITY 0
#endif

// SPH_BOUNDARY_DIFFUSION 1 (domain.boundary_diffusion): boundary_update adds the density diffusion's share to
// the dynamic boundary's d rho_b/dt; 0 (default): continuity alone, the published DBC, which so pays nothing.
#ifndef SPH_BOUNDARY_DIFFUSION
#define SPH_BOUNDARY_DIFFUSION 0
#endif
#ifndef SPH_TAIT_WHOLE_GAMMA
#define SPH_TAIT_WHOLE_GAMMA 0
#endif

// Dynamic boundary particles (Crespo et al. 2007; sph/physics.py dynamic_boundary_*): SPH_DYNAMIC_BOUNDARY 1
// makes the boundary particles fixed fluid neighbours, of mass m (bpsi) and their own rho_b, P_b (bdensity,
// bpressure): the full pressure term (P_i/rho_i^2 + P_b/rho_b^2, or the fluid's form) and the viscosity with
// v_b = 0; 0: Akinci's boundary (P_i / rho_i^2 alone, no viscosity).
#ifndef SPH_DYNAMIC_BOUNDARY
#define SPH_DYNAMIC_BOUNDARY 0
#endif

// The adaptive step: SPH_ADAPTIVE_STEP 1 makes the forces pass note max_i |a_i|^2, max_ij |mu_ij| and
// max_i c_i^2 (note_max) for choose_step. 0: the forces pass notes nothing.
#ifndef SPH_ADAPTIVE_STEP
#define SPH_ADAPTIVE_STEP 0
#endif

// ---- The maxima of a forces pass (SPH_ADAPTIVE_STEP), as the bits of non-negative doubles (ordered as unsigned
// 64-bit integers), one atomicMax per warp spread over SPH_MAX_SLOTS words a cache line apart so that warps do
// not queue on one address; choose_step reads every slot and clears them for the next pass. The int32 array
// the host allocates holds 2 SPH_MAXIMA_WORDS ints.
#define SPH_STEP_MAXIMA 3        // 0: |a|^2 (m^2/s^4), 1: |mu_ij| (m/s), 2: c^2 (m^2/s^2)
#define SPH_MAX_SLOTS 32
#define SPH_MAX_STRIDE 16        // 64-bit words: 128 bytes
#define SPH_MAXIMA_WORDS (SPH_STEP_MAXIMA * SPH_MAX_SLOTS * SPH_MAX_STRIDE)

SPH_INLINE void note_max(int* SPH_RESTRICT maxima, int quantity, double value) {
    unsigned long long bits = sph_double_as_bits(value > 0.0 ? value : 0.0);
    const unsigned int warp = (blockIdx.x * blockDim.x + threadIdx.x) >> 5;
    unsigned long long* const slot = reinterpret_cast<unsigned long long*>(maxima) +
                                     (quantity * SPH_MAX_SLOTS + (warp & (SPH_MAX_SLOTS - 1))) * SPH_MAX_STRIDE;
#ifdef __CUDACC__
    for (int offset = 16; offset > 0; offset >>= 1) {
        const unsigned long long other = __shfl_xor_sync(0xffffffffu, bits, offset);
        bits = other > bits ? other : bits;
    }
    if ((threadIdx.x & 31) == 0 && bits > *slot) atomicMax(slot, bits);
#else
    atomicMax(slot, bits);  // the emulation runs the threads one after another: each notes its own
#endif
}

// The device clock (sph.model.Clock), doubles: what choose_step writes and the clocked kernels read.
#define SPH_CLOCK_TIME 0       // s, the time after the step in progress
#define SPH_CLOCK_STEP 1       // steps taken, the step in progress included
#define SPH_CLOCK_DT 2         // s, the step in progress; 0: skipped (at the stop time, or after the floor)
#define SPH_CLOCK_STOP 3       // s, the stop time the adaptive steps land on (a huge value: none)
#define SPH_CLOCK_TOO_SMALL 4  // s, the step that fell below dt_min (0: none)
#define SPH_CLOCK_EULER 5      // 1: the step in progress is a Verlet scheme's Euler step
#define SPH_CLOCK_FIXED_DT 6   // s, the step without SPH_ADAPTIVE_STEP
#define SPH_CLOCK_LAST_DT 7    // s, the last step taken (Clock.dt)
#define SPH_CLOCK_WORDS 8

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
    const GridSpec<T> boundary_grid = step.boundary_grid;  // the boundary's static table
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
#if SPH_DENSITY_CONTINUITY && SPH_PAIR_CAPACITY == 0
    // The evolved density needs no sum and there is no list to note: no walk.
    (void)add;
    (void)start;
    (void)grid;
    (void)margin;
#else
    for_each_neighbour_pruned<Visit::each, SPH_X_SUBDIVISION>(pos, start, grid, xi, yi, zi, radius2, margin, add);
#endif
#if SPH_PAIR_CAPACITY > 0
    pair_count[i] = finish_pairs(noted);
#endif
#if SPH_DENSITY_CONTINUITY
    (void)sum;  // the walk only notes the pairs for the forces pass: rho is the evolved one
    (void)boundary_grid;
    (void)bpos;
    (void)bpsi;
    (void)bstart;
    const T rho = density[i];
#else
    T rho = step.mass * sum;
    if (step.boundary) {
        // The boundary's particles are sorted by cell once, with their own table over the domain's box.
        T boundary_sum = T(0);
        auto add_boundary = [&](int b, T, T, T, T r2) {
            boundary_sum += bpsi[b] * kernel_w<K>(sph_distance(r2), support_radius);
        };
        for_each_neighbour_pruned<Visit::each>(bpos, bstart, boundary_grid, xi, yi, zi, radius2, T(0), add_boundary);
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
    const T* SPH_RESTRICT bdensity, const T* SPH_RESTRICT bpressure, \
    const int* SPH_RESTRICT pairs, const int* SPH_RESTRICT pair_count, int* SPH_RESTRICT drift
#define FORCE_ARGS pos, vel, density, pressure, start, grid_box, bpos, bpsi, bstart, bdensity, bpressure, pairs, \
    pair_count, drift

// The density diffusion's share D_ij of particle i's d rho_i/dt from neighbour j at squared distance r2
// (sph/physics.py density_diffusion_term, in its operation order): -2 delta h c0 m (rho_j - rho_i - rho^H_ji)
// r^2 F / ((r^2 + eta^2) rho_j), with `diffusion` = 2 delta h c0 m, `eta2` = eta^2 and dx = x_i - x_j, of
// which rho^H_ji = hydrostatic_scale (-g . dx) (hydrostatic_density_difference; hydrostatic_scale rho0 / c0^2,
// or 0 for Molteni's term as it is). For a fluid pair (forces) and for a dynamic boundary particle i = b
// (boundary_update).
template <typename T>
SPH_INLINE T diffusion_pair_term(T diffusion, T eta2, T hydrostatic_scale, const T gravity[3], T rho_i, T rho_j,
                                 T dx, T dy, T dz, T r2, T grad_factor) {
    const T hydrostatic = hydrostatic_scale * -(gravity[0] * dx + gravity[1] * dy + gravity[2] * dz);
    return sph_div(-diffusion * (rho_j - rho_i - hydrostatic) * r2 * grad_factor, (r2 + eta2) * rho_j);
}

// a = the acceleration (6) of particle row i, gravity included; *density_rate its d rho_i/dt
// (SPH_DENSITY_CONTINUITY); *approach max_j |h v_ij . x_ij / (r^2 + 0.01 h^2)| over its fluid and boundary
// neighbours (SPH_ADAPTIVE_STEP; sph/physics.py max_approach_rate).
template <typename T, int K>
SPH_INLINE void particle_acceleration(FORCE_PARAMS(T), const StepParams<T>& step, long long i, T a[3],
                                      T* density_rate, T* approach) {
    const GridSpec<T> grid = load_grid(grid_box);  // the fluid's table
    const GridSpec<T> boundary_grid = step.boundary_grid;  // the boundary's static table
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
#if SPH_ADAPTIVE_STEP
    T approach_max = T(0);
    const T approach_h = step.smoothing_length;
    const T approach_eta2 = T(0.01) * approach_h * approach_h;  // physics.ARTIFICIAL_VISCOSITY_ETA2 h^2
#endif
#if SPH_DENSITY_CONTINUITY
    T rate = T(0);  // d rho_i / dt
    const T diffusion = step.diffusion;
    const T diffusion_eta2 = T(0.01) * step.smoothing_length * step.smoothing_length;  // DENSITY_DIFFUSION_ETA2
    // rho0 / c0^2 of the hydrostatic density difference rho^H_ji = (rho0 / c0^2) g . x_ji
    // (sph/physics.py hydrostatic_density_difference), which the diffusion leaves alone (Fourtakas et al. 2019)
    const T hydrostatic_scale = step.fourtakas ? step.rest_density / step.stiffness : T(0);
    const T gravity[3] = {step.gravity[0], step.gravity[1], step.gravity[2]};
#endif
    // The branch on `monaghan` is the same for every thread of the launch: no divergence.
    auto add = [&](int j, T dx, T dy, T dz, T r2) {
                           const T r = sph_distance(r2);
                           const T rho_j = density[j];
                           const T p_j = pressure[j];
                           const T vxj = vel[3 * j], vyj = vel[3 * j + 1], vzj = vel[3 * j + 2];
                           const T grad_factor = kernel_grad_factor<K>(r, support_radius);
                           const T laplacian = kernel_laplacian_given<K>(r, support_radius, grad_factor);
#if SPH_ADAPTIVE_STEP
                           {
                               const T dot = (vxj - vxi) * dx + (vyj - vyi) * dy + (vzj - vzi) * dz;
                               const T mu = sph_div(approach_h * dot, r2 + approach_eta2);
                               const T size = mu < T(0) ? -mu : mu;
                               approach_max = size > approach_max ? size : approach_max;
                           }
#endif
#if SPH_DENSITY_CONTINUITY
                           // m v_ij . grad_i W_ij, then D_ij (physics.density_diffusion_term)
                           rate += minus_mass * grad_factor * ((vxj - vxi) * dx + (vyj - vyi) * dy + (vzj - vzi) * dz);
                           rate += diffusion_pair_term(diffusion, diffusion_eta2, hydrostatic_scale, gravity, rho_i,
                                                       rho_j, dx, dy, dz, r2, grad_factor);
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
                               const T mu = sph_div(smoothing_length * approach, r2 + eta2);
                               viscous_pi = sph_div(-alpha_sound_speed * mu, T(0.5) * (rho_i + rho_j));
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
        for_each_neighbour_pruned<Visit::masked, SPH_X_SUBDIVISION>(pos, start, grid, xi, yi, zi, radius2, margin, add);
    }
#else
    const T margin = table_drift<0, T>(drift, step.drift_groups, support_radius);
    for_each_neighbour_pruned<Visit::masked, SPH_X_SUBDIVISION>(pos, start, grid, xi, yi, zi, radius2, margin, add);
#endif
    if (step.boundary) {
#if SPH_DYNAMIC_BOUNDARY
        // Dynamic boundary particles: fixed fluid neighbours of mass m = bpsi[b], density rho_b and pressure
        // P_b, velocity 0 (sph/physics.py dynamic_boundary_forces, in the reference's operation order).
        auto add_boundary = [&](int b, T dx, T dy, T dz, T r2) {
            const T r = sph_distance(r2);
            const T rho_b = bdensity[b];
            const T p_b = bpressure[b];
            const T grad_factor = kernel_grad_factor<K>(r, support_radius);
            const T rho_ib = rho_i * rho_b;
            const T pressure_term = monaghan ? p_over_rho2_i + sph_div(p_b, rho_b * rho_b)
                                             : sph_div(p_i + p_b, T(2) * rho_ib);
            T coeff = -bpsi[b] * pressure_term * grad_factor;
            const T approach_ib = vxi * dx + vyi * dy + vzi * dz;  // -(v_b - v_i) . x_ib
#if SPH_ARTIFICIAL_VISCOSITY
            if (approach_ib < T(0)) {
                const T mu = sph_div(smoothing_length * approach_ib, r2 + eta2);
                const T viscous_pi = sph_div(-alpha_sound_speed * mu, T(0.5) * (rho_i + rho_b));
                coeff += minus_mass * viscous_pi * grad_factor;
            }
            ax += coeff * dx;
            ay += coeff * dy;
            az += coeff * dz;
#else
            const T viscous_coeff = sph_div(viscosity_mass, rho_ib) * kernel_laplacian_given<K>(r, support_radius, grad_factor);
            ax += coeff * dx - viscous_coeff * vxi;
            ay += coeff * dy - viscous_coeff * vyi;
            az += coeff * dz - viscous_coeff * vzi;
#endif
#if SPH_DENSITY_CONTINUITY
            rate += bpsi[b] * grad_factor * approach_ib;  // physics.boundary_continuity_rate, Psi_b = m
#endif
#if SPH_ADAPTIVE_STEP
            const T mu_ib = sph_div(approach_h * approach_ib, r2 + approach_eta2);
            const T size = mu_ib < T(0) ? -mu_ib : mu_ib;
            approach_max = size > approach_max ? size : approach_max;
#endif
        };
        for_each_neighbour_pruned<Visit::masked>(bpos, bstart, boundary_grid, xi, yi, zi, radius2, T(0),
                                                 add_boundary);
#else
        // Akinci's boundary pressure force at the fluid particle's own P_i / rho_i^2; no viscosity.
        T bx = T(0), by = T(0), bz = T(0);
        auto add_boundary = [&](int b, T dx, T dy, T dz, T r2) {
            const T weight = bpsi[b] * kernel_grad_factor<K>(sph_distance(r2), support_radius);
            bx += weight * dx;
            by += weight * dy;
            bz += weight * dz;
#if SPH_DENSITY_CONTINUITY
            rate += weight * (vxi * dx + vyi * dy + vzi * dz);  // physics.boundary_continuity_rate
#endif
#if SPH_ADAPTIVE_STEP
            const T mu_ib = sph_div(approach_h * (vxi * dx + vyi * dy + vzi * dz), r2 + approach_eta2);
            const T size = mu_ib < T(0) ? -mu_ib : mu_ib;
            approach_max = size > approach_max ? size : approach_max;
#endif
        };
        for_each_neighbour_pruned<Visit::each>(bpos, bstart, boundary_grid, xi, yi, zi, radius2, T(0), add_boundary);
        ax -= p_over_rho2_i * bx;
        ay -= p_over_rho2_i * by;
        az -= p_over_rho2_i * bz;
#endif
    }
    a[0] = ax + step.gravity[0];
    a[1] = ay + step.gravity[1];
    a[2] = az + step.gravity[2];
#if SPH_DENSITY_CONTINUITY
    *density_rate = rate;
#else
    (void)density_rate;
#endif
#if SPH_ADAPTIVE_STEP
    *approach = approach_max;
#else
    (void)approach;
#endif
}

// dP/drho = c_i^2 at rho_i (m^2/s^2): k, or c0^2 (rho_i/rho0)^(gamma-1) for Tait's (sph/physics.py eos_slope).
template <typename T>
SPH_INLINE T sound_speed2(T rho, const StepParams<T>& step) {
#if SPH_EOS_TAIT
    return step.stiffness * sph_pow(rho / step.rest_density, step.gamma - T(1));
#else
    (void)rho;
    return step.stiffness;
#endif
}

// The forces pass alone: a_i into acceleration, d rho_i/dt into density_rate (SPH_DENSITY_CONTINUITY; a
// placeholder otherwise), and with SPH_ADAPTIVE_STEP the pass's maxima for choose_step (every thread of a
// warp takes part in their reduction: none returns early).
template <typename T, int K>
__global__ void SPH_CLOCKED_FORCES_BOUNDS forces(FORCE_PARAMS(T), T* SPH_RESTRICT acceleration,
                                                 T* SPH_RESTRICT density_rate, int* SPH_RESTRICT maxima,
                                                 StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    T a[3] = {T(0), T(0), T(0)}, rate = T(0), approach = T(0), c2 = T(0);
    if (i < step.n) {
        particle_acceleration<T, K>(FORCE_ARGS, step, i, a, &rate, &approach);
#pragma unroll
        for (int c = 0; c < 3; ++c) acceleration[3 * i + c] = a[c];
#if SPH_DENSITY_CONTINUITY
        density_rate[i] = rate;
#endif
#if SPH_ADAPTIVE_STEP
        c2 = sound_speed2(density[i], step);
#endif
    }
#if SPH_ADAPTIVE_STEP
    note_max(maxima, 0, double(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]));
    note_max(maxima, 1, double(approach));
    note_max(maxima, 2, double(c2));
#else
    (void)maxima;
    (void)c2;
#endif
#if !SPH_DENSITY_CONTINUITY
    (void)density_rate;
#endif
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
        T a[3], rate, approach;
        particle_acceleration<T, K>(FORCE_ARGS, step, i, a, &rate, &approach);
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

// Arrays that the step carries (the evolved density, Verlet's previous velocity and density) follow the
// reorder of build_grid (which gathers position, velocity and id) to the rows it noted (neighbours.cu
// reorder_by_cell, note_moves): carry_moved writes row i's `width` values to row moved[i] of a scratch, and
// copy_values brings them back. The rows move only a few places in the sorted order, so both passes are
// close to coalesced (an earlier scatter and gather through the particles' ids touched memory at random).
template <typename T>
__global__ void carry_moved(const T* SPH_RESTRICT rows, const int* SPH_RESTRICT moved, int n, int width,
                            T* SPH_RESTRICT out) {
    const long long i = SPH_THREAD_INDEX;
    if (i >= n) return;
    const long long d = moved[i];
    for (int c = 0; c < width; ++c) out[d * width + c] = rows[i * width + c];
}

template <typename T>
__global__ void copy_values(const T* SPH_RESTRICT from, int count, T* SPH_RESTRICT to) {
    const long long k = SPH_THREAD_INDEX;
    if (k < count) to[k] = from[k];
}

// ---- The clocked step.

// The instruments' kernel sums (sph/probes.py; Backend.point_sums): at each of `count` points x (double,
// (count, 3), m), phi = sum_j V_j W(|x - x_j|) and phi_p = sum_j V_j P_j W(|x - x_j|), V_j = m / rho_j, over
// the fluid particles within R, walking the fluid's cell table as the other walks do (with the drift since
// its build), in the table's order, summed in double: out[k] = phi, out[count + k] = phi_p. One thread a point.
template <typename T, int K>
__global__ void point_sums(const T* SPH_RESTRICT pos, const T* SPH_RESTRICT density, const T* SPH_RESTRICT pressure,
                           const int* SPH_RESTRICT start, const T* SPH_RESTRICT grid_box, int* SPH_RESTRICT drift,
                           const double* SPH_RESTRICT points, int count, double* SPH_RESTRICT out,
                           StepParams<T> step) {
    const long long k = SPH_THREAD_INDEX;
    if (k >= count) return;
    const T support_radius = step.support_radius;
    // Every group since the build (the steps' own walks sum one fewer, the next step building anew), with no
    // cap, so a reading never sets the overrun flag that the steps' walks set (a wider walk is still exact).
    const T margin = table_drift<0, T>(drift, step.drift_groups, T(SPH_FLOAT_MAX));
    const GridSpec<T> grid = load_grid(grid_box);
    const double mass = double(step.mass);
    double phi = 0.0, phi_p = 0.0;
    auto add = [&](int j, T, T, T, T r2) {
        const double weight = double(kernel_w<K>(sph_distance(r2), support_radius)) * mass / double(density[j]);
        phi += weight;
        phi_p += weight * double(pressure[j]);
    };
    for_each_neighbour_pruned<Visit::each, SPH_X_SUBDIVISION>(pos, start, grid, T(points[3 * k]),
                                                              T(points[3 * k + 1]), T(points[3 * k + 2]),
                                                              step.radius2, margin, add);
    out[k] = phi;
    out[count + k] = phi_p;
}

// P_b = EOS(rho_b) of every dynamic boundary particle (density_pressure's EOS; SPH_DYNAMIC_BOUNDARY).
template <typename T>
__global__ void boundary_pressure(const T* SPH_RESTRICT bdensity, T* SPH_RESTRICT bpressure, StepParams<T> step) {
    const long long b = SPH_THREAD_INDEX;
    if (b >= step.boundary_count) return;
    const T rho = bdensity[b];
#if SPH_EOS_TAIT
    const T p = tait_pressure(rho, step);
#else
    const T p = step.stiffness * (rho - step.rest_density);
#endif
    bpressure[b] = step.clamp && p < T(0) ? T(0) : p;
}

// One thread: the step's dt into the clock. SPH_ADAPTIVE_STEP: dt = C min(sqrt(h / max|a|), h / (max c +
// max |mu|)), at most 0.125 h^2 / nu, from the forces pass's maxima (which it then clears); below dt_min the
// clock notes the failure and every later step is skipped; then shortened to land on the stop time
// (sph/physics.py time_step and step_toward, in double). Otherwise the fixed dt. And whether the step is a
// Verlet scheme's Euler step (the step count before it, k % verlet_every == 0).
template <typename T>
__global__ void choose_step(int* SPH_RESTRICT maxima, double* SPH_RESTRICT clock, StepParams<T> step) {
    if (SPH_THREAD_INDEX != 0) return;
    const double time = clock[SPH_CLOCK_TIME];
    double dt, next;
#if SPH_ADAPTIVE_STEP
    double largest[SPH_STEP_MAXIMA];
    unsigned long long* const words = reinterpret_cast<unsigned long long*>(maxima);
    for (int q = 0; q < SPH_STEP_MAXIMA; ++q) {
        unsigned long long bits = 0;
        for (int slot = 0; slot < SPH_MAX_SLOTS; ++slot) {
            unsigned long long* const word = words + (q * SPH_MAX_SLOTS + slot) * SPH_MAX_STRIDE;
            bits = *word > bits ? *word : bits;
            *word = 0;
        }
        largest[q] = sph_bits_as_double(bits);
    }
    if (clock[SPH_CLOCK_TOO_SMALL] != 0.0) {
        clock[SPH_CLOCK_DT] = 0.0;
        return;
    }
    const double h = double(step.smoothing_length);
    const double max_acceleration = sph_sqrt(largest[0]);
    const double dt_cv = h / (sph_sqrt(largest[2]) + largest[1]);
    double chosen = max_acceleration > 0.0 ? sph_min(sph_sqrt(h / max_acceleration), dt_cv) : dt_cv;
    chosen = double(step.cfl) * chosen;
    const double nu = double(step.kinematic_viscosity);
    if (nu > 0.0) chosen = sph_min(chosen, 0.125 * h * h / nu);
    const double stop = clock[SPH_CLOCK_STOP];
    if (chosen < double(step.dt_min) && time < stop) {
        clock[SPH_CLOCK_TOO_SMALL] = chosen;
        clock[SPH_CLOCK_DT] = 0.0;
        return;
    }
    const double remaining = stop - time;
    if (remaining <= 0.0) {
        dt = 0.0, next = time;
    } else if (chosen >= remaining) {
        dt = remaining, next = stop;
    } else if (2.0 * chosen > remaining) {
        dt = 0.5 * remaining, next = time + 0.5 * remaining;
    } else {
        dt = chosen, next = time + chosen;
    }
#else
    (void)maxima;
    dt = clock[SPH_CLOCK_FIXED_DT];
    next = (clock[SPH_CLOCK_STEP] + 1.0) * dt;
#endif
    clock[SPH_CLOCK_DT] = dt;
    if (dt == 0.0) return;
    clock[SPH_CLOCK_LAST_DT] = dt;
    const long long taken = static_cast<long long>(clock[SPH_CLOCK_STEP]);
    clock[SPH_CLOCK_EULER] = step.verlet && taken % step.verlet_every != 0 ? 0.0 : 1.0;
    clock[SPH_CLOCK_TIME] = next;
    clock[SPH_CLOCK_STEP] = double(taken + 1);
}

// The dynamic boundary's density (SPH_DYNAMIC_BOUNDARY): rho_b += dt d rho_b/dt, d rho_b/dt = sum_j m F(r_bj)
// v_j . (x_j - x_b) over the fluid neighbours j (sph/physics.py dynamic_boundary_rate), with SPH_BOUNDARY_DIFFUSION
// also the density diffusion's D_bj less its hydrostatic part (boundary_density_diffusion), kept >= rho0
// (dynamic_boundary_density): forward Euler in both integrators. Before advance_particles moves the fluid.
template <typename T, int K>
__global__ void boundary_update(const T* SPH_RESTRICT pos, const T* SPH_RESTRICT vel, const T* SPH_RESTRICT density,
                                const int* SPH_RESTRICT start,
                                const T* SPH_RESTRICT grid_box, int* SPH_RESTRICT drift, const T* SPH_RESTRICT bpos,
                                T* SPH_RESTRICT bdensity, const double* SPH_RESTRICT clock, StepParams<T> step) {
    const long long b = SPH_THREAD_INDEX;
    if (b >= step.boundary_count) return;
    const double dt = clock[SPH_CLOCK_DT];
    if (dt == 0.0) return;
    const GridSpec<T> grid = load_grid(grid_box);
    const T support_radius = step.support_radius, mass = step.mass;
    const T xb = bpos[3 * b], yb = bpos[3 * b + 1], zb = bpos[3 * b + 2];
    const T margin = table_drift<0, T>(drift, step.drift_groups, support_radius);
    // Most of a tank's boundary lies far from the water: a particle farther than R from the fluid grid's box
    // (which holds every fluid particle) has no fluid neighbour, and its rate is 0. Without this test its walk
    // would run over the grid's edge cells, which reach to infinity outwards (cells.cuh cell_gap).
    const T box_lower[3] = {grid.origin_x, grid.origin_y, grid.origin_z};
    const int box_cells[3] = {grid.nx, grid.ny, grid.nz};
    const T query[3] = {xb, yb, zb};
    T outside2 = T(0);
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        const T cell = a == 0 ? x_cell_size<SPH_X_SUBDIVISION>(grid) : grid.cell_size;
        const T upper = box_lower[a] + cell * T(box_cells[a]);
        const T gap = query[a] < box_lower[a] ? box_lower[a] - query[a] : (query[a] > upper ? query[a] - upper : T(0));
        outside2 += gap * gap;
    }
    const T reach = support_radius + margin;
    if (outside2 >= reach * reach) return;
    T rate = T(0);
    const T rho_b = bdensity[b];
#if SPH_BOUNDARY_DIFFUSION
    const T diffusion = step.diffusion;
    const T diffusion_eta2 = T(0.01) * step.smoothing_length * step.smoothing_length;  // DENSITY_DIFFUSION_ETA2
    const T hydrostatic_scale = step.rest_density / step.stiffness;  // rho0 / c0^2, always (physics.py)
    const T gravity[3] = {step.gravity[0], step.gravity[1], step.gravity[2]};
#else
    (void)density;
#endif
    auto add = [&](int j, T dx, T dy, T dz, T r2) {  // dx = x_b - x_j
        const T grad_factor = kernel_grad_factor<K>(sph_distance(r2), support_radius);
        rate -= mass * grad_factor * (vel[3 * j] * dx + vel[3 * j + 1] * dy + vel[3 * j + 2] * dz);
#if SPH_BOUNDARY_DIFFUSION
        rate += diffusion_pair_term(diffusion, diffusion_eta2, hydrostatic_scale, gravity, rho_b, density[j], dx, dy,
                                    dz, r2, grad_factor);
#endif
    };
    for_each_neighbour_pruned<Visit::each, SPH_X_SUBDIVISION>(pos, start, grid, xb, yb, zb, step.radius2, margin, add);
    const T rho = rho_b + T(dt) * rate;
    bdensity[b] = rho < step.rest_density ? step.rest_density : rho;
}

// The clocked step's move, particle by particle and in place (the forces pass is over): by the clock's dt
// (nothing when it is 0), semi-implicit Euler v += dt a, x += dt v, rho += dt d rho/dt, or Verlet
// (sph/physics.py verlet_position, verlet_update): x += dt v + dt^2 a / 2, v = v_prev + 2 dt a (v + dt a on
// an Euler step), v_prev = the old v, rho likewise; then the terrain (step.terrain) and the walls. With
// step.note_group >= 0 it notes how far the particles moved in that drift group (cells.cuh note_drift), as
// forces_move does, so that the next step's walks may use this step's cell table.
// density_rate, previous_velocity and previous_density are placeholders where the case has none of them.
template <typename T>
__global__ void advance_particles(T* SPH_RESTRICT pos, T* SPH_RESTRICT vel, const T* SPH_RESTRICT acceleration,
                                  T* SPH_RESTRICT density, const T* SPH_RESTRICT density_rate,
                                  T* SPH_RESTRICT previous_velocity, T* SPH_RESTRICT previous_density,
                                  const T* SPH_RESTRICT heights, const T* SPH_RESTRICT normals,
                                  int* SPH_RESTRICT drift, const double* SPH_RESTRICT clock, StepParams<T> step) {
    const long long i = SPH_THREAD_INDEX;
    const int note_group = step.note_group;
    const double step_dt = clock[SPH_CLOCK_DT];
    float moved = 0.0f;  // m, |x_new - x_old| of this thread's particle when note_group >= 0
    // Every thread of a warp takes part in the drift's reduction: none returns early.
    if (i < step.n && step_dt != 0.0) {
        const T dt = T(step_dt);
        const T old_x = pos[3 * i], old_y = pos[3 * i + 1], old_z = pos[3 * i + 2];
        if (step.verlet) {
            const bool euler = clock[SPH_CLOCK_EULER] != 0.0;
            const T half_dt2 = T(0.5) * dt * dt;
            const T two_dt = T(2) * dt;
#pragma unroll
            for (int c = 0; c < 3; ++c) {
                const T v = vel[3 * i + c], a = acceleration[3 * i + c];
                pos[3 * i + c] = pos[3 * i + c] + dt * v + half_dt2 * a;
                vel[3 * i + c] = euler ? v + dt * a : previous_velocity[3 * i + c] + two_dt * a;
                previous_velocity[3 * i + c] = v;
            }
#if SPH_DENSITY_CONTINUITY
            const T rho = density[i];
            density[i] = euler ? rho + dt * density_rate[i] : previous_density[i] + two_dt * density_rate[i];
            previous_density[i] = rho;
#endif
        } else {
#pragma unroll
            for (int c = 0; c < 3; ++c) {
                const T v = vel[3 * i + c] + dt * acceleration[3 * i + c];
                vel[3 * i + c] = v;
                pos[3 * i + c] = pos[3 * i + c] + dt * v;
            }
#if SPH_DENSITY_CONTINUITY
            density[i] = density[i] + dt * density_rate[i];
#endif
        }
        if (step.terrain) terrain_contact(pos, vel, heights, normals, i, step);
        box_walls(pos, vel, i, step);
        if (SPH_KEEP_TABLE && note_group >= 0) {
            const T dx = pos[3 * i] - old_x, dy = pos[3 * i + 1] - old_y, dz = pos[3 * i + 2] - old_z;
            moved = static_cast<float>(sph_sqrt(dx * dx + dy * dy + dz * dz));
        }
    }
#if !SPH_DENSITY_CONTINUITY
    (void)density;
    (void)density_rate;
    (void)previous_density;
#endif
    if (note_group >= 0) note_drift(drift, note_group, moved);  // the same for every thread of the launch
}
