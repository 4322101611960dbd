/* Native kernels of the reference renderer's volume walks (float64, one ray per iteration).
 *
 * The Python side is nerf/reference/native.py; each function here computes exactly what a
 * PyTorch routine of the renderer computes (tests/test_reference_native.py holds them to it):
 *
 *   nerf_march         MajorantGrid.march: the 3D DDA through a piecewise-constant rate grid,
 *                      stopping where the optical depth reaches tau (free-flight sampling);
 *   nerf_grid_primary  integrators.exact_primary for one trilinear grid medium: the exact
 *                      transmittance through the grid and int t T sigma_t dt, cell by cell.
 *
 * PyTorch's version of each advances every unfinished ray by one cell per loop iteration, a
 * few dozen small tensor operations per cell; here a ray walks its cells in a loop of scalar
 * arithmetic. Rays are split over the OpenMP threads PyTorch uses (one thread in the dataset
 * workers). Compiled without -ffast-math: infinities and NaNs mean what IEEE says.
 */
#include <math.h>
#include <stdint.h>

#include "splitmix.h"

#define NERF_VOLUME_ABI 2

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

/* March one ray from t_start to t_end until the optical depth of the rates reaches target, as
 * MajorantGrid.march. Returns 1 on a hit (t_hit, cell set), 0 when the interval ends first, -1
 * when the walk did not finish within max_steps cells. *depth gets the optical depth walked. */
static inline int march_one(const Rates *g, const double *o, const double *d, double t_start,
                            double t_end, double target, double *t_hit, int64_t *cell_hit,
                            double *depth)
{
    double t_in, t_out;
    ray_box(o, d, g->bbox_min, g->bbox_max, &t_in, &t_out);
    double t = fmax(t_start, t_in), end = fmin(t_end, t_out);
    *depth = 0.0;
    if (!(t < end))
        return 0;
    const int64_t res[3] = {g->r0, g->r1, g->r2};
    double accumulated = 0.0;
    for (int64_t step = 0; step < g->max_steps; ++step) {
        int64_t ijk[3];
        double t_exit = INFINITY;
        for (int k = 0; k < 3; ++k) {
            double rel = (o[k] + (t + g->eps) * d[k] - g->bbox_min[k]) / g->cell_size[k];
            int64_t c = (int64_t)floor(rel);
            c = c < 0 ? 0 : (c > res[k] - 1 ? res[k] - 1 : c);
            ijk[k] = c;
            if (fabs(d[k]) < 1e-300)
                continue; /* never crosses the faces of an axis it does not move along */
            double boundary = (double)(c + (d[k] > 0)) * g->cell_size[k] + g->bbox_min[k];
            t_exit = fmin(t_exit, (boundary - o[k]) / safe_direction(d[k]));
        }
        t_exit = fmin(fmax(t_exit, t + g->eps), end);
        const int64_t flat = (ijk[0] * g->r1 + ijk[1]) * g->r2 + ijk[2];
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
        int found = march_one(rates, origins + 3 * i, directions + 3 * i, t_start[i], t_end[i],
                              tau[i], &t_hit[i], &cell_hit[i], &depth[i]);
        hit[i] = found == 1;
        failed += found < 0;
    }
    return failed;
}

/* ---- exact primary integrals through a trilinear grid ------------------------------------ */

/* 4-point Gauss-Legendre on [0, 1]. */
static const double GL4_X[4] = {0.0694318442029737, 0.3300094782075719, 0.6699905217924281,
                                0.9305681557970263};
static const double GL4_W[4] = {0.1739274225687269, 0.3260725774312731, 0.3260725774312731,
                                0.1739274225687269};

/* (a0 + a1 s)(b0 + b1 s...) helpers: multiply a polynomial of degree `deg` by a linear one. */
static inline void times_linear(const double *p, int deg, double c0, double c1, double *out)
{
    out[0] = p[0] * c0;
    for (int k = 1; k <= deg; ++k)
        out[k] = p[k] * c0 + p[k - 1] * c1;
    out[deg + 1] = p[deg] * c1;
}

/* int_0^s of the cubic with coefficients f[0..3] (in the distance s from a piece's start). */
static inline double cubic_integral(const double *f, double s)
{
    return s * (f[0] + s * (f[1] / 2.0 + s * (f[2] / 3.0 + s * f[3] / 4.0)));
}

/* The same integral from the quartic's coefficients q = (f0, f1 / 2, f2 / 3, f3 / 4), computed
 * once per cell (bit for bit cubic_integral's value). */
static inline double quartic(const double *q, double s)
{
    return s * (q[0] + s * (q[1] + s * (q[2] + s * q[3])));
}

/*
 * For each ray: T_c(t1) and int_{t0}^{t1} t T sigma_t dt (channel mean) through one grid of
 * nodes (nx, ny, nz, channels) over [bbox_min, bbox_max], sigma_t trilinear between the nodes and
 * 0 outside. The ray is cut at the node planes (a 3D DDA over the cells); in a cell sigma_t is a
 * cubic of the distance, whose coefficients come from the cell's 8 corners, so the optical depth
 * is a quartic integrated in closed form (T exact). The depth is t0 - t1 T(t1) + int T dt (by
 * parts), with int T by 4-point Gauss-Legendre on sub-pieces of optical depth at most 1/4 whose
 * quartic term is at most 1e-3 (within 1e-8 of an independent quadrature, dense or sparse
 * grids: below the float32 resolution of the depth EXRs). A ray stops once every channel's T is below 1e-18. occupied: one
 * bit per cell (x-major, little-endian bit order), set where any corner of the cell is non-zero.
 * channels is 1 (gray: one channel for all three) or 3. Returns the rays that did not finish.
 */
int64_t nerf_grid_primary(int64_t n, const double *origins, const double *directions,
                          const double *t0, const double *t1, const double *nodes,
                          const int64_t *node_shape, int64_t channels, const double *bbox_min,
                          const double *bbox_max, const uint8_t *occupied, double *transmittance,
                          double *depth_num)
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
    int64_t failed = 0;
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : failed) if (n > 256)
    for (int64_t i = 0; i < n; ++i) {
        const double *o = origins + 3 * i, *d = directions + 3 * i;
        double trans[3] = {1.0, 1.0, 1.0}, integral[3] = {0.0, 0.0, 0.0};
        double t_in, t_out;
        ray_box(o, d, bbox_min, bbox_max, &t_in, &t_out);
        const double start = fmax(t0[i], t_in), stop = fmin(t1[i], t_out);
        int finished = 1;
        if (t1[i] > t0[i] && start < stop) {
            finished = 0;
            int64_t cell[3];
            int move[3];
            double rate[3]; /* local coordinates per unit distance along the ray */
            double inv_d[3];
            for (int k = 0; k < 3; ++k) {
                double rel = (o[k] + start * d[k] - bbox_min[k]) / spacing[k];
                int64_t c = (int64_t)floor(rel);
                /* Moving down from a node plane: the cell below it. */
                if (d[k] < 0 && rel == floor(rel))
                    c -= 1;
                cell[k] = c < 0 ? 0 : (c > shape[k] - 2 ? shape[k] - 2 : c);
                move[k] = fabs(d[k]) < 1e-300 ? 0 : (d[k] > 0 ? 1 : -1);
                rate[k] = d[k] / spacing[k];
                inv_d[k] = move[k] ? 1.0 / d[k] : 0.0;
            }
            double t = start;
            for (int64_t step = 0; step < max_steps; ++step) {
                /* The next node plane along each axis the ray moves along. */
                double t_next = stop;
                int axis = -1;
                for (int k = 0; k < 3; ++k) {
                    if (!move[k])
                        continue;
                    double plane = bbox_min[k] + (double)(cell[k] + (move[k] > 0)) * spacing[k];
                    double tk = (plane - o[k]) * inv_d[k];
                    if (tk < t_next) {
                        t_next = tk;
                        axis = k;
                    }
                }
                if (t_next < t)
                    t_next = t;
                const double length = t_next - t;
                const int64_t base = ((cell[0] * ny + cell[1]) * nz + cell[2]) * channels;
                const int64_t sx = ny * nz * channels, sy = nz * channels, sz = channels;
                const int64_t offsets[8] = {0,       sz,      sy,           sy + sz,
                                            sx,      sx + sz, sx + sy,      sx + sy + sz};
                /* A cell whose 8 corners are all 0 (most cells of a cloud's box) is read from
                 * the occupancy bits (a few kB, in cache) rather than from its 8 nodes. */
                const int64_t flat = (cell[0] * (ny - 1) + cell[1]) * (nz - 1) + cell[2];
                int empty = !((occupied[flat >> 3] >> (flat & 7)) & 1);
                if (length > 0 && empty) {
                    for (int64_t ch = 0; ch < channels; ++ch)
                        integral[ch] += trans[ch] * length; /* no medium in this cell */
                } else if (length > 0) {
                    /* Local coordinates at the piece's start and their rates along the ray. */
                    double u[3], v[3];
                    for (int k = 0; k < 3; ++k) {
                        double rel = (o[k] + t * d[k] - bbox_min[k]) * inv_spacing[k];
                        rel -= (double)cell[k];
                        u[k] = rel < 0 ? 0 : (rel > 1 ? 1 : rel);
                        v[k] = rate[k];
                    }
                    /* The 8 corner weights as cubics of s: yz products, then x. */
                    double yz[4][3], corner[8][4];
                    for (int b = 0; b < 2; ++b)
                        for (int c = 0; c < 2; ++c) {
                            double y0 = b ? u[1] : 1 - u[1], y1 = b ? v[1] : -v[1];
                            double z0 = c ? u[2] : 1 - u[2], z1 = c ? v[2] : -v[2];
                            double *q = yz[2 * b + c];
                            q[0] = y0 * z0;
                            q[1] = y0 * z1 + y1 * z0;
                            q[2] = y1 * z1;
                        }
                    for (int a = 0; a < 2; ++a)
                        for (int bc = 0; bc < 4; ++bc) {
                            double x0 = a ? u[0] : 1 - u[0], x1 = a ? v[0] : -v[0];
                            times_linear(yz[bc], 2, x0, x1, corner[4 * a + bc]);
                        }
                    double f[3][4], q[3][4];
                    double tau_piece[3], tau_max = 0.0;
                    for (int64_t ch = 0; ch < channels; ++ch) {
                        for (int k = 0; k < 4; ++k)
                            f[ch][k] = 0.0;
                        for (int q = 0; q < 8; ++q) {
                            double value = nodes[base + offsets[q] + ch];
                            for (int k = 0; k < 4; ++k)
                                f[ch][k] += value * corner[q][k];
                        }
                        q[ch][0] = f[ch][0];
                        q[ch][1] = f[ch][1] / 2.0;
                        q[ch][2] = f[ch][2] / 3.0;
                        q[ch][3] = f[ch][3] / 4.0;
                        tau_piece[ch] = quartic(q[ch], length);
                        if (tau_piece[ch] < 0)
                            tau_piece[ch] = 0; /* rounding of a vanishing density */
                        tau_max = fmax(tau_max, tau_piece[ch]);
                    }
                    /* int_0^L exp(-tau(s)) ds on sub-pieces of optical depth <= 1/4, and short
                     * enough that the quartic's own term stays below 0.001 on each: 4 points
                     * integrate tau exactly but not the s^8 term of tau^2 / 2 (a cell's
                     * optical depth can be small while its quartic and cubic terms cancel). */
                    int64_t parts = (int64_t)ceil(4.0 * tau_max);
                    const double l2 = length * length;
                    for (int64_t ch = 0; ch < channels; ++ch) {
                        const double quartic_term = fabs(q[ch][3]) * l2 * l2;
                        if (quartic_term > 0.001) {
                            int64_t shape = (int64_t)ceil(sqrt(sqrt(quartic_term / 0.001)));
                            parts = shape > parts ? shape : parts;
                        }
                    }
                    parts = parts < 1 ? 1 : (parts > 4096 ? 4096 : parts);
                    const double h = length / (double)parts;
                    for (int64_t ch = 0; ch < channels; ++ch) {
                        double sum = 0.0;
                        for (int64_t p = 0; p < parts; ++p)
                            for (int g = 0; g < 4; ++g) {
                                double s = h * ((double)p + GL4_X[g]);
                                double tau_s = quartic(q[ch], s);
                                sum += GL4_W[g] * exp(-(tau_s > 0 ? tau_s : 0));
                            }
                        integral[ch] += trans[ch] * h * sum;
                        trans[ch] *= exp(-tau_piece[ch]);
                    }
                }
                t = t_next;
                double brightest = trans[0];
                for (int64_t ch = 1; ch < channels; ++ch)
                    brightest = fmax(brightest, trans[ch]);
                if (axis < 0 || t >= stop || brightest < 1e-18) {
                    finished = 1;
                    break;
                }
                cell[axis] += move[axis];
                if (cell[axis] < 0 || cell[axis] > shape[axis] - 2) {
                    finished = 1;
                    break;
                }
            }
            if (channels == 1)
                trans[1] = trans[2] = trans[0], integral[1] = integral[2] = integral[0];
        }
        double mean = 0.0;
        for (int c = 0; c < 3; ++c) {
            transmittance[3 * i + c] = trans[c];
            if (start < stop && t1[i] > t0[i])
                mean += start - stop * trans[c] + integral[c];
        }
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
            int found = march_one(control, o, d, 0.0, t_max[i], -log1p(-u), &t_control,
                                  &cell_control, &depth);
            if (found < 0)
                failed += 1;
            if (found != 1)
                t_control = INFINITY;
            t_limit = fmin(t_max[i], t_control);
        }
        double mixture[64]; /* Python passes at most 64 media */
        for (;;) {
            double u = uniform(&state), t_hit, depth;
            int64_t cell;
            int found = march_one(rates, o, d, t, t_limit, -log1p(-u), &t_hit, &cell, &depth);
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
        while (tr[0] > 0 || tr[1] > 0 || tr[2] > 0) {
            double u = uniform(&state), t_hit, depth;
            int64_t cell;
            int found = march_one(rates, o, d, t, t_max[i], -log1p(-u), &t_hit, &cell, &depth);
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
