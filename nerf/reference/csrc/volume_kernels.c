/* Native kernels of the reference renderer's volume walks (float64, one ray per iteration).
 *
 * The Python side is nerf/reference/native.py; each function here computes exactly what a
 * PyTorch routine of the renderer computes (tests/test_reference_native.py holds them to it):
 *
 *   nerf_march         MajorantGrid.march: the 3D DDA through a piecewise-constant rate grid,
 *                      stopping where the optical depth reaches tau (free-flight sampling);
 *   nerf_grid_primary  integrators.exact_primary for one trilinear grid medium: the exact
 *                      transmittance through the grid and int t T sigma_t dt, cell by cell
 *                      (or the transmittance alone, for rays whose depth is not wanted).
 *
 * PyTorch's version of each advances every unfinished ray by one cell per loop iteration, a
 * few dozen small tensor operations per cell; here a ray walks its cells in a loop of scalar
 * arithmetic. Rays are split over the OpenMP threads PyTorch uses (one thread in the dataset
 * workers). Compiled without -ffast-math: infinities and NaNs mean what IEEE says.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include "splitmix.h"

#define NERF_VOLUME_ABI 4

int64_t nerf_volume_abi(void) { return NERF_VOLUME_ABI; }

static inline double safe_direction(double d) { return fabs(d) < 1e-300 ? 1e-300 : d; }

/* Slab test, as majorant.ray_box (t_in > t_out: a miss; t_in not clamped at 0). */
static inline void ray_box(const double *o, const double *d, const double *lo, const double *hi,
                           double *t_in, double *t_out)
{
    double a = -INFINITY, b = INFINITY;
    for (int k = 0; k < 3; ++k) {
        double inv = 1.0 / safe_direction(d[k]);
        double t0 = (lo[k] - o[k]) * inv, t1 = (hi[k] - o[k]) * inv;
        a = fmax(a, fmin(t0, t1));
        b = fmin(b, fmax(t0, t1));
    }
    *t_in = a;
    *t_out = b;
}

/* The majorant grid of a scene: piecewise-constant rates over a box, cells per axis r0, r1, r2
 * (native.py's _Rates mirrors it); eps and max_steps as MajorantGrid.march. */
typedef struct {
    const double *rate;
    int64_t r0, r1, r2;
    const double *bbox_min, *bbox_max, *cell_size;
    double eps;
    int64_t max_steps;
} Rates;

/* A ray's reciprocal direction and its interval in a grid's box (ray_box's values), computed
 * once per ray for all its marches. */
typedef struct {
    double inv_d[3];
    double t_in, t_out;
} RayBox;

static inline RayBox ray_in_box(const Rates *g, const double *o, const double *d)
{
    RayBox r;
    for (int k = 0; k < 3; ++k)
        r.inv_d[k] = 1.0 / safe_direction(d[k]);
    ray_box(o, d, g->bbox_min, g->bbox_max, &r.t_in, &r.t_out);
    return r;
}

/* March one ray from t_start to t_end until the optical depth of the rates reaches target, as
 * MajorantGrid.march: its first cell is the one at t + eps, and every exit is at least eps past
 * the entry. Then it steps cell by cell along the axis whose face comes first (the cell index
 * advanced, the face's distance recomputed from it), where the PyTorch march finds each cell
 * again from the position: the same cells and distances within an ulp, except where a ray
 * passes within eps of an edge (the PyTorch march then jumps the corner cell, this one crosses
 * it over a length of eps). Returns 1 on a hit (t_hit, cell set), 0 when the interval ends
 * first, -1 when the walk did not finish within max_steps cells. *depth gets the optical depth
 * walked. */
static inline int march_one(const Rates *g, const RayBox *box, const double *o, const double *d,
                            double t_start, double t_end, double target, double *t_hit,
                            int64_t *cell_hit, double *depth)
{
    double t = t_start > box->t_in ? t_start : box->t_in;
    const double end = t_end < box->t_out ? t_end : box->t_out;
    *depth = 0.0;
    if (!(t < end))
        return 0;
    const int64_t res[3] = {g->r0, g->r1, g->r2};
    const int64_t stride[3] = {g->r1 * g->r2, g->r2, 1};
    int64_t ijk[3];
    int move[3];
    double t_face[3]; /* where the ray leaves the current cell through each axis's faces */
    for (int k = 0; k < 3; ++k) {
        double rel = (o[k] + (t + g->eps) * d[k] - g->bbox_min[k]) / g->cell_size[k];
        int64_t c = (int64_t)floor(rel);
        ijk[k] = c < 0 ? 0 : (c > res[k] - 1 ? res[k] - 1 : c);
        move[k] = fabs(d[k]) < 1e-300 ? 0 : (d[k] > 0 ? 1 : -1);
        double boundary = (double)(ijk[k] + (d[k] > 0)) * g->cell_size[k] + g->bbox_min[k];
        t_face[k] = move[k] ? (boundary - o[k]) * box->inv_d[k] : INFINITY;
    }
    int64_t flat = (ijk[0] * g->r1 + ijk[1]) * g->r2 + ijk[2];
    double accumulated = 0.0;
    for (int64_t step = 0; step < g->max_steps; ++step) {
        const int axis = t_face[0] <= t_face[1] && t_face[0] <= t_face[2]
                             ? 0
                             : (t_face[1] <= t_face[2] ? 1 : 2);
        double t_exit = t_face[axis] > t + g->eps ? t_face[axis] : t + g->eps;
        t_exit = t_exit < end ? t_exit : end;
        const double m = g->rate[flat];
        const double segment = m * (t_exit - t);
        if (accumulated + segment >= target) {
            double t_reach = t + (target - accumulated) / m;
            if (t_reach <= end) {
                *t_hit = t_reach;
                *cell_hit = flat;
                *depth = target;
                return 1;
            }
        }
        accumulated += segment;
        if (t_exit >= end) {
            *depth = accumulated;
            return 0;
        }
        t = t_exit;
        const int64_t next = ijk[axis] + move[axis];
        if (next >= 0 && next < res[axis]) { /* else: the box's face, within an ulp of end */
            ijk[axis] = next;
            flat += move[axis] * stride[axis];
        }
        double boundary = (double)(ijk[axis] + (d[axis] > 0)) * g->cell_size[axis];
        t_face[axis] = (boundary + g->bbox_min[axis] - o[axis]) * box->inv_d[axis];
    }
    return -1;
}

/* Returns the number of rays that did not finish within max_steps cells (0 on success). */
int64_t nerf_march(int64_t n, const double *origins, const double *directions,
                   const double *t_start, const double *t_end, const double *tau,
                   const Rates *rates, double *t_hit, uint8_t *hit, int64_t *cell_hit,
                   double *depth)
{
    int64_t failed = 0;
#pragma omp parallel for schedule(dynamic, 256) reduction(+ : failed) if (n > 2048)
    for (int64_t i = 0; i < n; ++i) {
        t_hit[i] = INFINITY;
        cell_hit[i] = 0;
        const double *o = origins + 3 * i, *d = directions + 3 * i;
        const RayBox box = ray_in_box(rates, o, d);
        int found = march_one(rates, &box, o, d, t_start[i], t_end[i], tau[i], &t_hit[i],
                              &cell_hit[i], &depth[i]);
        hit[i] = found == 1;
        failed += found < 0;
    }
    return failed;
}

/* ---- exact primary integrals through a trilinear grid ------------------------------------ */

#define THIRD (1.0 / 3.0)
#define BLOCK 4 /* cells per axis of the blocks whose emptiness lets a ray skip them at once */

/* 4-point Gauss-Legendre on [0, 1]. */
static const double GL4_X[4] = {0.0694318442029737, 0.3300094782075719, 0.6699905217924281,
                                0.9305681557970263};
static const double GL4_W[4] = {0.1739274225687269, 0.3260725774312731, 0.3260725774312731,
                                0.1739274225687269};

/* int_0^s of the cubic f[0] + f[1] s + f[2] s^2 + f[3] s^3 (s: the distance from a piece's
 * start) from the quartic's coefficients q = (f0, f1 / 2, f2 / 3, f3 / 4), computed once per
 * cell. */
static inline double quartic(const double *q, double s)
{
    return s * (q[0] + s * (q[1] + s * (q[2] + s * q[3])));
}

/* The cubic sigma_t(s) = f[0] + f[1] s + f[2] s^2 + f[3] s^3 of each channel along a piece of a
 * ray in one cell: u = the piece's start in the cell's local coordinates, v = their rates per
 * unit distance, corner (a, b, c) at nodes + base + offsets[4a + 2b + c] + channel. The
 * trilinear interpolation's lerps, z then y then x, each on polynomials of s. */
static inline void cell_cubic(const double *u, const double *v, const double *nodes,
                              int64_t base, const int64_t *offsets, int64_t channels,
                              double f[3][4])
{
    for (int64_t ch = 0; ch < channels; ++ch) {
        const double *c = nodes + base + ch;
        double g[2][3];
        for (int a = 0; a < 2; ++a) {
            double e[2][2]; /* along z: e[b] = e[b][0] + e[b][1] s */
            for (int b = 0; b < 2; ++b) {
                const double c0 = c[offsets[4 * a + 2 * b]], c1 = c[offsets[4 * a + 2 * b + 1]];
                const double dz = c1 - c0;
                e[b][0] = c0 + u[2] * dz;
                e[b][1] = v[2] * dz;
            }
            const double p0 = e[1][0] - e[0][0], p1 = e[1][1] - e[0][1]; /* along y */
            g[a][0] = e[0][0] + p0 * u[1];
            g[a][1] = e[0][1] + (p0 * v[1] + p1 * u[1]);
            g[a][2] = p1 * v[1];
        }
        const double h0 = g[1][0] - g[0][0], h1 = g[1][1] - g[0][1], h2 = g[1][2] - g[0][2];
        f[ch][0] = g[0][0] + h0 * u[0]; /* along x */
        f[ch][1] = g[0][1] + (h1 * u[0] + h0 * v[0]);
        f[ch][2] = g[0][2] + (h2 * u[0] + h1 * v[0]);
        f[ch][3] = h2 * v[0];
    }
}

/* int_0^L exp(-tau(s)) ds of one channel in one cell, tau(s) = quartic(q, s) >= 0 the optical
 * depth from the piece's start, on `parts` sub-pieces of 4-point Gauss-Legendre. exp(-tau) at a
 * node is exp(-tau(mid)) exp(tau(mid) - tau(s)), the second factor by its Taylor series where
 * |tau(mid) - tau(s)| <= 1/8 (always, on sub-pieces of optical depth <= 1/4). */
static inline double cell_transmittance_integral(const double *q, double length, int64_t parts)
{
    const double h = length / (double)parts;
    double sum = 0.0;
    for (int64_t p = 0; p < parts; ++p)
        for (int g = 0; g < 4; ++g) {
            double s = h * ((double)p + GL4_X[g]);
            double tau_s = quartic(q, s);
            sum += GL4_W[g] * exp(-(tau_s > 0 ? tau_s : 0));
        }
    return h * sum;
}

/*
 * For each ray: T_c(t1) and int_{t0}^{t1} t T sigma_t dt (channel mean) through one grid of
 * nodes (nx, ny, nz, channels) over [bbox_min, bbox_max], sigma_t trilinear between the nodes and
 * 0 outside. The ray is cut at the node planes (a 3D DDA over the cells, branch-free: the next
 * crossing of each axis advances by spacing / |d|); in a cell sigma_t is a cubic of the
 * distance, whose coefficients come from the cell's 8 corners, so the optical depth is a quartic
 * integrated in closed form (T exact). The depth is t0 - t1 T(t1) + int T dt (by parts), with
 * int T by 4-point Gauss-Legendre on sub-pieces of optical depth at most 1/4 whose quartic term
 * is at most 1e-3 (within 1e-8 of an independent quadrature, dense or sparse grids: below the
 * float32 resolution of the depth EXRs). with_depth = 0 skips that integral: T alone, as
 * exp(-sum of the cells' optical depths). A ray stops once every channel's T is below 1e-18.
 * occupied: one bit per cell (x-major, little-endian bit order), set where any corner of the
 * cell is non-zero; an empty cell costs the DDA step alone. blocks: one bit per block of
 * BLOCK^3 cells (the same order), set where any of its cells is; a ray crosses an empty block
 * in one step (the crossings of each axis inside it counted from t_delta). channels is 1 (gray: one channel for
 * all three) or 3. Returns 0 where the walk did not finish.
 */
/* Whether the block of BLOCK^3 cells holding `cell` has a non-empty cell (its bit in blocks). */
static inline int block_occupied(const uint8_t *blocks, const int64_t *block_count,
                                 const int64_t *cell)
{
    const int64_t block =
        ((cell[0] / BLOCK) * block_count[1] + cell[1] / BLOCK) * block_count[2] + cell[2] / BLOCK;
    return (blocks[block >> 3] >> (block & 7)) & 1;
}

static inline int grid_primary_one(const double *o, const double *d, double start, double stop,
                                   const double *nodes, const int64_t *shape, int64_t channels,
                                   const double *bbox_min, const double *spacing,
                                   const double *inv_spacing, const uint8_t *occupied,
                                   const uint8_t *blocks, int64_t max_steps, int with_depth,
                                   double *trans, double *integral)
{
    double tau_sum[3] = {0.0, 0.0, 0.0}; /* with_depth = 0: the optical depth so far */
    const int64_t ny = shape[1], nz = shape[2];
    const int64_t sx = ny * nz * channels, sy = nz * channels, sz = channels;
    const int64_t offsets[8] = {0, sz, sy, sy + sz, sx, sx + sz, sx + sy, sx + sy + sz};
    const int64_t cell_stride[3] = {(ny - 1) * (nz - 1), nz - 1, 1};
    int64_t cell[3], left[3], flat_step[3], node_step[3], cell_step[3];
    double rate[3], t_plane[3], t_delta[3];
    for (int k = 0; k < 3; ++k) {
        double rel = (o[k] + start * d[k] - bbox_min[k]) / spacing[k];
        int64_t c = (int64_t)floor(rel);
        /* Moving down from a node plane: the cell below it. */
        if (d[k] < 0 && rel == floor(rel))
            c -= 1;
        cell[k] = c < 0 ? 0 : (c > shape[k] - 2 ? shape[k] - 2 : c);
        const int move = fabs(d[k]) < 1e-300 ? 0 : (d[k] > 0 ? 1 : -1);
        rate[k] = d[k] / spacing[k];
        const double plane = bbox_min[k] + (double)(cell[k] + (move > 0)) * spacing[k];
        t_plane[k] = move ? (plane - o[k]) / d[k] : INFINITY;
        t_delta[k] = move ? spacing[k] / fabs(d[k]) : 0.0;
        left[k] = move > 0 ? shape[k] - 2 - cell[k] : (move < 0 ? cell[k] : INT64_MAX);
        cell_step[k] = move;
        flat_step[k] = move * cell_stride[k];
        node_step[k] = move * (k == 0 ? sx : (k == 1 ? sy : sz));
    }
    int64_t base = ((cell[0] * ny + cell[1]) * nz + cell[2]) * channels;
    int64_t flat = (cell[0] * (ny - 1) + cell[1]) * (nz - 1) + cell[2];
    const int64_t cells[3] = {shape[0] - 1, ny - 1, nz - 1};
    const int64_t block_count[3] = {(cells[0] + BLOCK - 1) / BLOCK, (cells[1] + BLOCK - 1) / BLOCK,
                                    (cells[2] + BLOCK - 1) / BLOCK};
    double tx = t_plane[0], ty = t_plane[1], tz = t_plane[2];
    double t = start;
    int finished = 0;
    for (int64_t step = 0; step < max_steps; ++step) {
        /* A cell whose 8 corners are all 0 (most cells of a cloud's box) is read from the
         * occupancy bits (a few kB, in cache) rather than from its 8 nodes. */
        const int empty = !((occupied[flat >> 3] >> (flat & 7)) & 1);
        if (empty && !block_occupied(blocks, block_count, cell)) {
            /* An empty block of BLOCK^3 cells: one step to where the ray leaves it. */
            double planes[3] = {tx, ty, tz}, t_leave[3];
            int64_t within[3]; /* crossings inside the block along each axis */
            for (int k = 0; k < 3; ++k) {
                const int64_t lo = cell[k] / BLOCK * BLOCK;
                const int64_t hi = lo + BLOCK - 1 < cells[k] - 1 ? lo + BLOCK - 1 : cells[k] - 1;
                within[k] = cell_step[k] > 0 ? hi - cell[k] : (cell_step[k] < 0 ? cell[k] - lo : 0);
                t_leave[k] = planes[k] + (double)within[k] * t_delta[k];
            }
            const int a = t_leave[0] <= t_leave[1] && t_leave[0] <= t_leave[2]
                              ? 0
                              : (t_leave[1] <= t_leave[2] ? 1 : 2);
            double t_next = t_leave[a];
            const int last = !(t_next < stop);
            t_next = last ? stop : (t_next < t ? t : t_next);
            if (with_depth)
                for (int64_t ch = 0; ch < channels; ++ch)
                    integral[ch] += trans[ch] * (t_next - t);
            t = t_next;
            if (last || left[a] <= within[a]) { /* it ends, or leaves the grid, in the block */
                finished = 1;
                break;
            }
            for (int k = 0; k < 3; ++k) {
                int64_t m = 0; /* the crossings along k before t */
                if (k == a)
                    m = within[k] + 1;
                else if (cell_step[k] && planes[k] < t) {
                    m = (int64_t)floor((t - planes[k]) / t_delta[k]) + 1;
                    m = m > within[k] ? within[k] : m;
                }
                cell[k] += m * cell_step[k];
                left[k] -= m;
                planes[k] += (double)m * t_delta[k];
            }
            tx = planes[0], ty = planes[1], tz = planes[2];
            base = ((cell[0] * ny + cell[1]) * nz + cell[2]) * channels;
            flat = (cell[0] * (ny - 1) + cell[1]) * (nz - 1) + cell[2];
            continue;
        }
        const int ax = tx <= ty && tx <= tz, ay = !ax && ty <= tz, az = !ax && !ay;
        double t_next = ax ? tx : (ay ? ty : tz);
        const int last = !(t_next < stop);
        t_next = last ? stop : t_next;
        t_next = t_next < t ? t : t_next;
        const double length = t_next - t;
        if (length > 0 && empty && with_depth) {
            for (int64_t ch = 0; ch < channels; ++ch)
                integral[ch] += trans[ch] * length; /* no medium in this cell */
        } else if (length > 0 && !empty) {
            /* Local coordinates at the piece's start and their rates along the ray. */
            double u[3];
            for (int k = 0; k < 3; ++k) {
                double rel = (o[k] + t * d[k] - bbox_min[k]) * inv_spacing[k];
                rel -= (double)cell[k];
                u[k] = rel < 0 ? 0 : (rel > 1 ? 1 : rel);
            }
            double f[3][4];
            cell_cubic(u, rate, nodes, base, offsets, channels, f);
            if (!with_depth) { /* the cubic's integral alone (reciprocals: no division) */
                const double l = length;
                for (int64_t ch = 0; ch < channels; ++ch) {
                    const double tau =
                        l * (f[ch][0] +
                             l * (f[ch][1] * 0.5 + l * (f[ch][2] * THIRD + l * f[ch][3] * 0.25)));
                    tau_sum[ch] += tau > 0 ? tau : 0; /* rounding of a vanishing density */
                }
            } else {
                double q[3][4], tau_piece[3], tau_max = 0.0;
                for (int64_t ch = 0; ch < channels; ++ch) {
                    q[ch][0] = f[ch][0];
                    q[ch][1] = f[ch][1] / 2.0;
                    q[ch][2] = f[ch][2] / 3.0;
                    q[ch][3] = f[ch][3] / 4.0;
                    tau_piece[ch] = quartic(q[ch], length);
                    if (tau_piece[ch] < 0)
                        tau_piece[ch] = 0; /* rounding of a vanishing density */
                    tau_max = tau_piece[ch] > tau_max ? tau_piece[ch] : tau_max;
                }
                /* Sub-pieces of optical depth <= 1/4, and short enough that the quartic's own
                 * term stays below 0.001 on each: 4 points integrate tau exactly but not the
                 * s^8 term of tau^2 / 2 (a cell's optical depth can be small while its quartic
                 * and cubic terms cancel). */
                int64_t parts = (int64_t)ceil(4.0 * tau_max);
                const double l2 = length * length;
                for (int64_t ch = 0; ch < channels; ++ch) {
                    const double quartic_term = fabs(q[ch][3]) * l2 * l2;
                    if (quartic_term > 0.001) {
                        int64_t by_shape = (int64_t)ceil(sqrt(sqrt(quartic_term / 0.001)));
                        parts = by_shape > parts ? by_shape : parts;
                    }
                }
                parts = parts < 1 ? 1 : (parts > 4096 ? 4096 : parts);
                for (int64_t ch = 0; ch < channels; ++ch) {
                    integral[ch] += trans[ch] * cell_transmittance_integral(q[ch], length, parts);
                    trans[ch] *= exp(-tau_piece[ch]);
                }
            }
        }
        t = t_next;
        int dark = 1; /* every channel's T below 1e-18 */
        for (int64_t ch = 0; ch < channels; ++ch)
            dark &= with_depth ? trans[ch] < 1e-18 : tau_sum[ch] > 41.44653167389282;
        const int64_t remaining = ax ? left[0] : (ay ? left[1] : left[2]);
        if (last || dark || remaining == 0) { /* remaining == 0: it leaves the grid */
            finished = 1;
            break;
        }
        left[0] -= ax, left[1] -= ay, left[2] -= az;
        tx += ax ? t_delta[0] : 0.0;
        ty += ay ? t_delta[1] : 0.0;
        tz += az ? t_delta[2] : 0.0;
        cell[0] += ax ? cell_step[0] : 0;
        cell[1] += ay ? cell_step[1] : 0;
        cell[2] += az ? cell_step[2] : 0;
        flat += ax ? flat_step[0] : (ay ? flat_step[1] : flat_step[2]);
        base += ax ? node_step[0] : (ay ? node_step[1] : node_step[2]);
    }
    if (!with_depth)
        for (int64_t ch = 0; ch < channels; ++ch)
            trans[ch] = exp(-tau_sum[ch]);
    return finished;
}

/* grid_primary_one for each of n rays over its interval [t0, t1] within the grid's box;
 * depth_num NULL: the transmittance alone. Returns the rays that did not finish. */
int64_t nerf_grid_primary(int64_t n, const double *origins, const double *directions,
                          const double *t0, const double *t1, const double *nodes,
                          const int64_t *node_shape, int64_t channels, const double *bbox_min,
                          const double *bbox_max, const uint8_t *occupied, const uint8_t *blocks,
                          double *transmittance, double *depth_num)
{
    const int64_t nx = node_shape[0], ny = node_shape[1], nz = node_shape[2];
    const int64_t shape[3] = {nx, ny, nz};
    double spacing[3];
    double inv_spacing[3];
    for (int k = 0; k < 3; ++k) {
        spacing[k] = (bbox_max[k] - bbox_min[k]) / (double)(shape[k] - 1);
        inv_spacing[k] = 1.0 / spacing[k];
    }
    const int64_t max_steps = 4 * (nx + ny + nz) + 16;
    const int with_depth = depth_num != NULL;
    int64_t failed = 0;
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : failed) if (n > 256)
    for (int64_t i = 0; i < n; ++i) {
        const double *o = origins + 3 * i, *d = directions + 3 * i;
        double trans[3] = {1.0, 1.0, 1.0}, integral[3] = {0.0, 0.0, 0.0};
        double t_in, t_out;
        ray_box(o, d, bbox_min, bbox_max, &t_in, &t_out);
        const double start = fmax(t0[i], t_in), stop = fmin(t1[i], t_out);
        const int inside = t1[i] > t0[i] && start < stop;
        int finished = 1;
        if (inside) {
            /* Constant channel counts and modes, so that each walk is compiled for its own. */
            if (channels == 1 && with_depth)
                finished = grid_primary_one(o, d, start, stop, nodes, shape, 1, bbox_min,
                                            spacing, inv_spacing, occupied, blocks, max_steps, 1, trans,
                                            integral);
            else if (channels == 1)
                finished = grid_primary_one(o, d, start, stop, nodes, shape, 1, bbox_min,
                                            spacing, inv_spacing, occupied, blocks, max_steps, 0, trans,
                                            integral);
            else
                finished = grid_primary_one(o, d, start, stop, nodes, shape, 3, bbox_min,
                                            spacing, inv_spacing, occupied, blocks, max_steps,
                                            with_depth, trans, integral);
            if (channels == 1)
                trans[1] = trans[2] = trans[0], integral[1] = integral[2] = integral[0];
        }
        double mean = 0.0;
        for (int c = 0; c < 3; ++c) {
            transmittance[3 * i + c] = trans[c];
            if (inside)
                mean += start - stop * trans[c] + integral[c];
        }
        if (with_depth)
            depth_num[i] = mean / 3.0;
        failed += !finished;
    }
    return failed;
}

/* ---- media, random numbers, free flights and ratio tracking ------------------------------ */

/* One medium of the scene, as nerf/reference/native.py packs it.
 * kind 0: homogeneous box, 1: homogeneous ellipsoid inscribed in the box, 2: trilinear grid.
 * Homogeneous: values = sigma_a[3], sigma_s[3], emission[3].
 * Grid: values = extinction scale per channel[3] (density_scale x sigma_t_rgb_scale), albedo[3]
 * and emission[3] where constant; shape = nodes per axis[3], density channels (1 or 3), offset
 * of the albedo channels (-1: constant), of the emission channels (-1: constant), channels;
 * data = (nx, ny, nz, channels) node values. */
typedef struct {
    int64_t kind;
    double lo[3], hi[3];
    double values[9];
    int64_t shape[7];
    const double *data;
} Medium;

typedef struct {
    double sigma_a[3], sigma_s[3], source[3];
} Coefficients;

static inline int inside_box(const Medium *m, const double *x)
{
    for (int k = 0; k < 3; ++k)
        if (!(x[k] >= m->lo[k] && x[k] <= m->hi[k]))
            return 0;
    return 1;
}

/* Trilinear interpolation of all channels of a grid at x (inside its box). */
static inline void grid_values(const Medium *m, const double *x, double *out)
{
    const int64_t channels = m->shape[6];
    int64_t cell[3];
    double f[3];
    for (int k = 0; k < 3; ++k) {
        const int64_t nodes = m->shape[k];
        double rel = (x[k] - m->lo[k]) / (m->hi[k] - m->lo[k]) * (double)(nodes - 1);
        int64_t c = (int64_t)floor(rel);
        c = c < 0 ? 0 : (c > nodes - 2 ? nodes - 2 : c);
        cell[k] = c;
        f[k] = rel - (double)c;
    }
    const int64_t sz = channels, sy = m->shape[2] * sz, sx = m->shape[1] * sy;
    const double *base = m->data + cell[0] * sx + cell[1] * sy + cell[2] * sz;
    for (int64_t ch = 0; ch < channels; ++ch) {
        double c00 = base[ch] * (1 - f[2]) + base[sz + ch] * f[2];
        double c01 = base[sy + ch] * (1 - f[2]) + base[sy + sz + ch] * f[2];
        double c10 = base[sx + ch] * (1 - f[2]) + base[sx + sz + ch] * f[2];
        double c11 = base[sx + sy + ch] * (1 - f[2]) + base[sx + sy + sz + ch] * f[2];
        double c0 = c00 * (1 - f[1]) + c01 * f[1], c1 = c10 * (1 - f[1]) + c11 * f[1];
        out[ch] = c0 * (1 - f[0]) + c1 * f[0];
    }
}

/* One medium's sigma_a, sigma_s and emission at x; 0 outside it. */
static inline void medium_at(const Medium *m, const double *x, double *sa, double *ss, double *le)
{
    for (int c = 0; c < 3; ++c)
        sa[c] = ss[c] = le[c] = 0.0;
    if (!inside_box(m, x))
        return;
    if (m->kind == 1) {
        double r2 = 0.0;
        for (int k = 0; k < 3; ++k) {
            double centre = 0.5 * (m->lo[k] + m->hi[k]), radius = 0.5 * (m->hi[k] - m->lo[k]);
            double u = (x[k] - centre) / radius;
            r2 += u * u;
        }
        if (!(r2 <= 1.0))
            return;
    }
    if (m->kind != 2) {
        for (int c = 0; c < 3; ++c) {
            sa[c] = m->values[c];
            ss[c] = m->values[3 + c];
            le[c] = m->values[6 + c];
        }
        return;
    }
    double v[16];
    grid_values(m, x, v);
    const int64_t density = m->shape[3], albedo = m->shape[4], emission = m->shape[5];
    for (int c = 0; c < 3; ++c) {
        double sigma_t = (density == 1 ? v[0] : v[c]) * m->values[c];
        double a = albedo >= 0 ? v[albedo + c] : m->values[3 + c];
        ss[c] = a * sigma_t;
        sa[c] = sigma_t - ss[c];
        le[c] = emission >= 0 ? v[emission + c] : m->values[6 + c];
    }
}

/* The scene's summed coefficients at x and its phase mixture weights (as medium_coefficients). */
static inline void scene_at(const Medium *media, int64_t count, const double *x, Coefficients *co,
                            double *phase_weights)
{
    double total = 0.0;
    for (int c = 0; c < 3; ++c)
        co->sigma_a[c] = co->sigma_s[c] = co->source[c] = 0.0;
    for (int64_t k = 0; k < count; ++k) {
        double sa[3], ss[3], le[3];
        medium_at(&media[k], x, sa, ss, le);
        for (int c = 0; c < 3; ++c) {
            co->sigma_a[c] += sa[c];
            co->sigma_s[c] += ss[c];
            co->source[c] += sa[c] * le[c];
        }
        phase_weights[k] = (ss[0] + ss[1] + ss[2]) / 3.0;
        total += phase_weights[k];
    }
    total = total > 1e-300 ? total : 1e-300;
    for (int64_t k = 0; k < count; ++k)
        phase_weights[k] /= total;
}

/* The absorb / scatter / null choice at a tentative collision of delta or decomposition
 * tracking: a real collision with probability real (sigma_t[h] / mu, or the residual's
 * acceptance); absorb_by_weight as the module says. Returns 0 (null), 1 (scatter), 2 (absorb). */
static inline int hero_event(double real, double sa, double ss, double xi, int absorb_by_weight,
                             double *w)
{
    const double st = fmax(sa + ss, 1e-300);
    real = real < 0 ? 0 : (real > 1 ? 1 : real);
    if (absorb_by_weight) {
        if (!(xi < real))
            return 0;
        if (!(ss > 0))
            return 2;
        double albedo = ss / st;
        albedo = albedo < 0 ? 0 : (albedo > 1 ? 1 : albedo);
        for (int c = 0; c < 3; ++c)
            w[c] *= albedo;
        return 1;
    }
    if (xi < real * (sa / st))
        return 2;
    return xi < real ? 1 : 0;
}

/* Spectral tracking's choice (Kutz et al. 2017, Sec. 5): history-aware max probabilities over
 * the channels of |throughput x weight|, per-channel weights. Returns as hero_event. */
static inline int spectral_event(const Coefficients *co, double mu, const double *throughput,
                                 double xi, int absorb_by_weight, double *w)
{
    double ca = 0.0, cs = 0.0, cn = 0.0, sn[3];
    for (int c = 0; c < 3; ++c) {
        const double history = fabs(throughput[c] * w[c]);
        sn[c] = fmax(mu - (co->sigma_a[c] + co->sigma_s[c]), 0.0);
        ca = fmax(ca, co->sigma_a[c] * history);
        cs = fmax(cs, co->sigma_s[c] * history);
        cn = fmax(cn, sn[c] * history);
    }
    const double total = fmax(ca + cs + cn, 1e-300);
    double pa = ca / total, ps = cs / total;
    const double pn = cn / total;
    int absorb, scatter;
    if (absorb_by_weight) {
        const int real = xi < pa + ps;
        absorb = real && cs <= 0;
        scatter = real && !absorb;
        ps = pa + ps;
    } else {
        absorb = xi < pa;
        scatter = !absorb && xi < pa + ps;
    }
    if (absorb)
        return 2;
    for (int c = 0; c < 3; ++c)
        w[c] *= scatter ? co->sigma_s[c] / fmax(mu * ps, 1e-300) : sn[c] / fmax(mu * pn, 1e-300);
    return scatter ? 1 : 0;
}

/*
 * tracking.sample_flight against the majorant grid, mode 0 (delta), 1 (spectral) or 2
 * (decomposition): tentative collisions at exponential optical depths of the march rates (the
 * majorant; the residual mu - sigma_c for decomposition, whose control collision is first drawn
 * against control, the minorant); at each one the emission sigma_a L_e / mu is added (times the
 * weight so far), then the absorb / scatter / null choice (hero_event, spectral_event; hero
 * channel h, channel 0 where hero is NULL; throughput is the path's, for spectral tracking).
 * majorant and minorant are the cells' mu and sigma_c. Outputs: t (inf when the ray passes
 * t_max), event (0 passed, 1 scattered, 2 absorbed), weight (n, 3), emitted (n, 3),
 * phase_weights (n, count) at scattering points. Returns the unfinished rays.
 */
int64_t nerf_flights(int64_t n, const double *origins, const double *directions,
                     const double *t_max, const int64_t *hero, const double *throughput,
                     int64_t mode, int64_t absorb_by_weight, uint64_t seed, const Rates *rates,
                     const Rates *control, const double *majorant, const double *minorant,
                     const Medium *media, int64_t count, double *t_out, int64_t *event,
                     double *weight, double *emitted, double *phase_weights)
{
    int64_t failed = 0;
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : failed) if (n > 512)
    for (int64_t i = 0; i < n; ++i) {
        const double *o = origins + 3 * i, *d = directions + 3 * i;
        const int h = hero ? (int)hero[i] : 0;
        double *w = weight + 3 * i, *e = emitted + 3 * i, *pw = phase_weights + count * i;
        uint64_t state = stream(seed, i);
        for (int c = 0; c < 3; ++c)
            w[c] = 1.0, e[c] = 0.0;
        for (int64_t k = 0; k < count; ++k)
            pw[k] = 0.0;
        t_out[i] = INFINITY;
        event[i] = 0;
        double t = 0.0, t_limit = t_max[i], t_control = INFINITY;
        int64_t cell_control = 0;
        if (mode == 2) { /* the control component's collision, analytically (no lookups) */
            double depth, u = uniform(&state);
            const RayBox control_box = ray_in_box(control, o, d);
            int found = march_one(control, &control_box, o, d, 0.0, t_max[i], -log1p(-u),
                                  &t_control, &cell_control, &depth);
            if (found < 0)
                failed += 1;
            if (found != 1)
                t_control = INFINITY;
            t_limit = fmin(t_max[i], t_control);
        }
        double mixture[64]; /* Python passes at most 64 media */
        const RayBox box = ray_in_box(rates, o, d);
        for (;;) {
            double u = uniform(&state), t_hit, depth;
            int64_t cell;
            int found = march_one(rates, &box, o, d, t, t_limit, -log1p(-u), &t_hit, &cell,
                                  &depth);
            if (found < 0) {
                failed += 1;
                break;
            }
            int at_control = 0;
            if (!found) {
                /* Decomposition: the residual found nothing before the control collision. */
                if (!(mode == 2 && isfinite(t_control) && t_control < t_max[i]))
                    break;
                at_control = 1;
                t_hit = t_control;
                cell = cell_control;
            }
            double x[3] = {o[0] + t_hit * d[0], o[1] + t_hit * d[1], o[2] + t_hit * d[2]};
            Coefficients co;
            scene_at(media, count, x, &co, mixture);
            const double mu = majorant[cell];
            for (int c = 0; c < 3; ++c)
                e[c] += w[c] * co.source[c] / mu;
            const double xi = uniform(&state);
            const double sa = co.sigma_a[h], ss = co.sigma_s[h];
            int outcome;
            if (mode == 1)
                outcome = spectral_event(&co, mu, throughput + 3 * i, xi, absorb_by_weight, w);
            else if (mode == 0)
                outcome = hero_event((sa + ss) / mu, sa, ss, xi, absorb_by_weight, w);
            else if (at_control)
                outcome = hero_event(1.0, sa, ss, xi, absorb_by_weight, w);
            else
                outcome = hero_event((sa + ss - minorant[cell]) / (mu - minorant[cell]), sa, ss,
                                     xi, absorb_by_weight, w);
            if (outcome) {
                t_out[i] = t_hit;
                event[i] = outcome;
                for (int64_t k = 0; k < count; ++k)
                    pw[k] = mixture[k];
                break;
            }
            if (at_control) /* cannot happen: a control collision is real */
                break;
            t = t_hit;
        }
    }
    return failed;
}

/* Ratio tracking of tracking.transmittance: T *= 1 - (sigma_t - sigma_c) / rate per channel at
 * every tentative collision of the rates before t_max, sigma_c = control[cell] (decomposition
 * tracking's residual, the caller multiplying by exp(-int sigma_c)) or 0 where control is NULL
 * (the full majorant); (n, 3) into transmittance, which holds the starting values. */
int64_t nerf_ratio_tracking(int64_t n, const double *origins, const double *directions,
                            const double *t_max, uint64_t seed, const Rates *rates,
                            const double *control, const Medium *media, int64_t count,
                            double *transmittance)
{
    int64_t failed = 0;
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : failed) if (n > 512)
    for (int64_t i = 0; i < n; ++i) {
        const double *o = origins + 3 * i, *d = directions + 3 * i;
        double *tr = transmittance + 3 * i;
        uint64_t state = stream(seed, i);
        double t = 0.0;
        const RayBox box = ray_in_box(rates, o, d);
        while (tr[0] > 0 || tr[1] > 0 || tr[2] > 0) {
            double u = uniform(&state), t_hit, depth;
            int64_t cell;
            int found = march_one(rates, &box, o, d, t, t_max[i], -log1p(-u), &t_hit, &cell,
                                  &depth);
            if (found < 0)
                failed += 1;
            if (found != 1)
                break;
            double x[3] = {o[0] + t_hit * d[0], o[1] + t_hit * d[1], o[2] + t_hit * d[2]};
            const double mu = rates->rate[cell], sigma_c = control ? control[cell] : 0.0;
            double sigma_t[3] = {0.0, 0.0, 0.0};
            for (int64_t k = 0; k < count; ++k) {
                double sa[3], ss[3], le[3];
                medium_at(&media[k], x, sa, ss, le);
                for (int c = 0; c < 3; ++c)
                    sigma_t[c] += sa[c] + ss[c];
            }
            for (int c = 0; c < 3; ++c) {
                double ratio = 1.0 - (sigma_t[c] - sigma_c) / mu;
                tr[c] *= ratio < 0 ? 0 : (ratio > 1 ? 1 : ratio);
            }
            t = t_hit;
        }
    }
    return failed;
}

/* ---- procedural textures ------------------------------------------------------------------ */

/* Perlin's improved gradient set: the 12 edge midpoints of the cube. */
static const double GRADIENTS[12][3] = {
    {1, 1, 0}, {-1, 1, 0}, {1, -1, 0}, {-1, -1, 0}, {1, 0, 1}, {-1, 0, 1},
    {1, 0, -1}, {-1, 0, -1}, {0, 1, 1}, {0, -1, 1}, {0, 1, -1}, {0, -1, -1},
};

static inline double fade(double t) { return t * t * t * (t * (t * 6.0 - 15.0) + 10.0); }

/*
 * nerf.scene.procedural.gradient_noise at n points (n, 3) with the doubled permutation perm
 * (512): the same float64 operations in the same order (the library is built with
 * -ffp-contract=off, so no fused multiply-adds), hence bit for bit the same values.
 */
void nerf_gradient_noise(int64_t n, const double *points, const int64_t *perm, double *out)
{
#pragma omp parallel for schedule(static) if (n > 8192)
    for (int64_t i = 0; i < n; ++i) {
        const double *p = points + 3 * i;
        double frac[3], weight[3];
        int64_t index[3];
        for (int k = 0; k < 3; ++k) {
            double cell = floor(p[k]);
            frac[k] = p[k] - cell;
            index[k] = ((int64_t)cell) & 255;
            weight[k] = fade(frac[k]);
        }
        const int64_t hx[2] = {perm[index[0]], perm[index[0] + 1]};
        int64_t hxy[4];
        for (int dy = 0; dy < 2; ++dy)
            for (int dx = 0; dx < 2; ++dx)
                hxy[dx + 2 * dy] = perm[hx[dx] + index[1] + dy];
        double result = 0.0;
        for (int corner = 0; corner < 8; ++corner) {
            const int dx = corner & 1, dy = (corner >> 1) & 1, dz = (corner >> 2) & 1;
            const double *g = GRADIENTS[perm[hxy[dx + 2 * dy] + index[2] + dz] % 12];
            double dot = g[0] * (frac[0] - dx) + g[1] * (frac[1] - dy) + g[2] * (frac[2] - dz);
            double w = (dx ? weight[0] : 1.0 - weight[0]) * (dy ? weight[1] : 1.0 - weight[1]) *
                       (dz ? weight[2] : 1.0 - weight[2]);
            result = result + w * dot;
        }
        out[i] = result;
    }
}
