/* Native surface vertices of the reference path tracer (float64, one path per iteration).
 *
 * The Python side is nerf/reference/native_surfaces.py. nerf_surface_vertex computes for each
 * surface hit what nerf.reference.vertices.surface_vertex computes in PyTorch from the same
 * seven uniform numbers (tests/test_reference_native_surfaces.py holds them to it):
 *
 *   - the shading frame: the hit point, the geometric normal flipped to the side of wo;
 *   - next-event estimation: one light group chosen uniformly by u[0], a point, directional,
 *     environment or area-light sample from u[1..3], the BSDF times the cosine there and the
 *     power-heuristic MIS weight; what it returns is the unoccluded contribution and the shadow
 *     ray (occlusion and the media's transmittance stay with the caller: Embree and the volume
 *     kernels);
 *   - BSDF sampling from u[4..6]: the Lambertian + GGX blend of nerf.reference.surfaces, its
 *     weight f cos / pdf and pdf, and the continuation ray's origin.
 *
 * In PyTorch a vertex is about two hundred small tensor operations on every live path; here it
 * is one pass of scalar arithmetic. Compiled without -ffast-math and without contractions.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include "splitmix.h"

#define NERF_SURFACE_ABI 2
#define PI 3.14159265358979323846

enum { LIGHT_POINT = 0, LIGHT_DIRECTIONAL = 1, LIGHT_ENVIRONMENT = 2, LIGHT_AREA = 3 };

int64_t nerf_surface_abi(void) { return NERF_SURFACE_ABI; }

/* The light groups of a scene, in Scene.light_groups() order (native_surfaces.py's _Lights
 * mirrors it). Group g has kind[g] and six parameters param[6g..6g+5]: a point light's position
 * and intensity, a directional light's direction towards the light and irradiance, the
 * environment's top and bottom radiance (unused for area lights). The area lights: n_area
 * triangles (9 doubles each), their area cdf, unit normals, emission and total area. */
typedef struct {
    int64_t n_groups;
    const int64_t *kind;
    const double *param;
    int64_t n_area;
    const double *triangles;
    const double *cdf;
    const double *normals;
    const double *emission;
    double total_area;
} Lights;

/* The materials: per surface index the GGX weight s (0: Lambertian) and GGX alpha, and the
 * constant albedos (rows of textured surfaces are read from the per-hit albedo instead). */
typedef struct {
    const double *specular;
    const double *alpha;
    const double *albedo;
    const double *checker; /* per surface: scale (0: none), color_a (3), color_b (3) */
} Materials;

/* The solid checker of nerf.scene.procedural.CheckerTexture: color_a where
 * sum_k floor(scale p_k + 1e-4) is even, else color_b. */
static inline const double *checker_albedo(const double *c, const double *p)
{
    double cells = floor(p[0] * c[0] + 1e-4) + floor(p[1] * c[0] + 1e-4);
    cells = cells + floor(p[2] * c[0] + 1e-4);
    double r = fmod(cells, 2.0);
    r = r < 0.0 ? r + 2.0 : r; /* torch.remainder: the sign of the divisor */
    return r < 0.5 ? c + 1 : c + 4;
}

static inline double dot3(const double *a, const double *b)
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static inline double power_heuristic(double a, double b)
{
    double a2 = a * a, b2 = b * b;
    return a2 + b2 > 0.0 ? a2 / fmax(a2 + b2, 1e-300) : 1.0;
}

/* phase.frame_from_axis: Duff et al. 2017. */
static inline void frame(const double *n, double *s, double *t)
{
    double sign = n[2] >= 0.0 ? 1.0 : -1.0;
    double a = -1.0 / (sign + n[2]);
    double b = n[0] * n[1] * a;
    s[0] = 1.0 + sign * n[0] * n[0] * a;
    s[1] = sign * b;
    s[2] = -sign * n[0];
    t[0] = b;
    t[1] = sign + n[1] * n[1] * a;
    t[2] = -n[1];
}

/* surfaces._specular_probability */
static inline double specular_probability(const double *albedo, double specular)
{
    if (!(specular > 0.0))
        return 0.0;
    double mean = (albedo[0] + albedo[1] + albedo[2]) / 3.0;
    return specular / fmax(specular + (1.0 - specular) * mean, 1e-300);
}

/* surfaces._ggx: D G2 / (4 cos_o cos_i) and the half-vector sampler's pdf of wi. */
static inline void ggx(const double *n, const double *wo, const double *wi, double alpha,
                       double *value, double *pdf)
{
    double a2 = alpha * alpha;
    double h[3] = {wo[0] + wi[0], wo[1] + wi[1], wo[2] + wi[2]};
    double norm = fmax(sqrt(dot3(h, h)), 1e-12);
    h[0] /= norm;
    h[1] /= norm;
    h[2] /= norm;
    double cos_h = fmax(dot3(h, n), 0.0);
    double cos_o = fmax(dot3(wo, n), 1e-9), cos_i = fmax(dot3(wi, n), 1e-9);
    double q = (cos_h * cos_h) * (a2 - 1.0) + 1.0;
    double d = a2 / (PI * (q * q));
    double tan2_o = fmax(1.0 - cos_o * cos_o, 0.0) / (cos_o * cos_o);
    double tan2_i = fmax(1.0 - cos_i * cos_i, 0.0) / (cos_i * cos_i);
    double lam_o = 0.5 * (-1.0 + sqrt(1.0 + a2 * tan2_o));
    double lam_i = 0.5 * (-1.0 + sqrt(1.0 + a2 * tan2_i));
    double g2 = 1.0 / (1.0 + lam_o + lam_i);
    *value = d * g2 / (4.0 * cos_o * cos_i);
    *pdf = d * cos_h / (4.0 * fmax(fabs(dot3(wo, h)), 1e-12));
}

/* surfaces.lobes_eval for one row: f (3) and the pdf of wi. */
static inline double lobes_eval(const double *wo, const double *wi, const double *n,
                                const double *albedo, double specular, double alpha, double *f)
{
    double cos_i = dot3(wi, n);
    int upper = cos_i > 0.0 && dot3(wo, n) > 0.0;
    double p_spec = specular_probability(albedo, specular);
    double pdf = (1.0 - p_spec) * fmax(cos_i, 0.0) / PI;
    for (int c = 0; c < 3; ++c)
        f[c] = albedo[c] / PI;
    if (specular > 0.0) {
        double spec, spec_pdf;
        ggx(n, wo, wi, alpha, &spec, &spec_pdf);
        for (int c = 0; c < 3; ++c)
            f[c] = (1.0 - specular) * f[c] + specular * spec;
        pdf = pdf + p_spec * spec_pdf;
    }
    if (!upper) {
        f[0] = f[1] = f[2] = 0.0;
        pdf = 0.0;
    }
    return pdf;
}

/* surfaces.lobes_sample for one row from u (3): wi, weight f cos / pdf; returns the pdf. */
static inline double lobes_sample(const double *wo, const double *n, const double *u,
                                  const double *albedo, double specular, double alpha,
                                  double *wi, double *weight)
{
    double s[3], t[3];
    frame(n, s, t);
    double p_spec = specular_probability(albedo, specular);
    double phi = 2.0 * PI * u[1], cos_phi = cos(phi), sin_phi = sin(phi);
    if (u[2] < p_spec) {
        double a2 = alpha * alpha;
        double cos2 = (1.0 - u[0]) / (1.0 + (a2 - 1.0) * u[0]);
        double sin_h = sqrt(fmax(1.0 - cos2, 0.0)), cos_h = sqrt(cos2);
        double h[3];
        for (int k = 0; k < 3; ++k)
            h[k] = (sin_h * cos_phi) * s[k] + (sin_h * sin_phi) * t[k] + cos_h * n[k];
        double wo_h = dot3(wo, h);
        for (int k = 0; k < 3; ++k)
            wi[k] = 2.0 * wo_h * h[k] - wo[k];
    } else {
        double r = sqrt(u[0]), z = sqrt(fmax(1.0 - u[0], 0.0));
        for (int k = 0; k < 3; ++k)
            wi[k] = (r * cos_phi) * s[k] + (r * sin_phi) * t[k] + z * n[k];
    }
    double f[3];
    double pdf = lobes_eval(wo, wi, n, albedo, specular, alpha, f);
    double cos_i = fmax(dot3(wi, n), 0.0);
    for (int c = 0; c < 3; ++c)
        weight[c] = pdf > 0.0 ? f[c] * (cos_i / fmax(pdf, 1e-300)) : 0.0;
    return pdf;
}

/* The light sample of group g seen from p with u (3): wi, distance, value = radiance / pdf (the
 * irradiance for delta lights); returns the solid-angle pdf (0 for delta lights). */
static double sample_light(const Lights *lights, int64_t g, const double *p, const double *u,
                           double *wi, double *distance, double *value)
{
    const double *q = lights->param + 6 * g;
    switch (lights->kind[g]) {
    case LIGHT_POINT: {
        double offset[3] = {q[0] - p[0], q[1] - p[1], q[2] - p[2]};
        double dist = fmax(sqrt(dot3(offset, offset)), 1e-12);
        for (int k = 0; k < 3; ++k) {
            wi[k] = offset[k] / dist;
            value[k] = q[3 + k] / (dist * dist);
        }
        *distance = dist;
        return 0.0;
    }
    case LIGHT_DIRECTIONAL:
        for (int k = 0; k < 3; ++k) {
            wi[k] = q[k];
            value[k] = q[3 + k];
        }
        *distance = INFINITY;
        return 0.0;
    case LIGHT_ENVIRONMENT: {
        double z = 1.0 - 2.0 * u[0];
        double r = sqrt(fmax(1.0 - z * z, 0.0)), phi = 2.0 * PI * u[1];
        wi[0] = r * cos(phi);
        wi[1] = r * sin(phi);
        wi[2] = z;
        double pdf = 1.0 / (4.0 * PI);
        double mix = fmin(fmax(0.5 * (z + 1.0), 0.0), 1.0);
        for (int k = 0; k < 3; ++k)
            value[k] = (q[3 + k] + mix * (q[k] - q[3 + k])) / pdf;
        *distance = INFINITY;
        return pdf;
    }
    default: { /* LIGHT_AREA: a uniform point on the emitters, torch.searchsorted(right=True) */
        int64_t lo = 0, hi = lights->n_area;
        while (lo < hi) { /* the number of cdf entries <= u[0] */
            int64_t mid = lo + (hi - lo) / 2;
            if (lights->cdf[mid] <= u[0])
                lo = mid + 1;
            else
                hi = mid;
        }
        int64_t face = lo < lights->n_area - 1 ? lo : lights->n_area - 1;
        double su = sqrt(u[1]), b0 = 1.0 - su, b1 = u[2] * su, b2 = 1.0 - b0 - b1;
        const double *tri = lights->triangles + 9 * face;
        double offset[3];
        for (int k = 0; k < 3; ++k)
            offset[k] = (b0 * tri[k] + b1 * tri[3 + k] + b2 * tri[6 + k]) - p[k];
        double dist = fmax(sqrt(dot3(offset, offset)), 1e-12);
        for (int k = 0; k < 3; ++k)
            wi[k] = offset[k] / dist;
        double cos_l = fabs(dot3(lights->normals + 3 * face, wi));
        double pdf = cos_l > 1e-12 ? dist * dist / (fmax(cos_l, 1e-12) * lights->total_area) : 0.0;
        for (int k = 0; k < 3; ++k)
            value[k] = pdf > 0.0 ? lights->emission[3 * face + k] / fmax(pdf, 1e-300) : 0.0;
        *distance = dist;
        return pdf;
    }
    }
}

/* One surface vertex (the loop body of nerf_surface_vertex): the ray origin o, direction d
 * reaching t on a face of geometric normal ng of material m, albedo rho (NULL: the material's
 * constant), uniforms u (7). Writes the shadow ray (so, sd, *sdist) and its contribution c, the
 * continuation (no, nd, nw) and returns its pdf. */
static double vertex_one(const double *o, const double *d, double t, const double *ng, int64_t m,
                         const double *rho, const double *u, double eps,
                         const Materials *materials, const Lights *lights, double *so, double *sd,
                         double *sdist, double *c, double *no, double *nd, double *nw)
{
    double p[3], wo[3], ns[3];
    for (int k = 0; k < 3; ++k) {
        p[k] = o[k] + t * d[k];
        wo[k] = -d[k];
    }
    double side = dot3(ng, wo) >= 0.0 ? 1.0 : -1.0;
    for (int k = 0; k < 3; ++k)
        ns[k] = ng[k] * side;
    m = m < 0 ? 0 : m;
    if (rho == NULL)
        rho = materials->checker[7 * m] > 0.0 ? checker_albedo(materials->checker + 7 * m, p)
                                               : materials->albedo + 3 * m;
    const double spec = materials->specular[m], alpha = materials->alpha[m];
    c[0] = c[1] = c[2] = 0.0;
    *sdist = 0.0;
    for (int k = 0; k < 3; ++k) {
        so[k] = p[k] + eps * ns[k];
        sd[k] = 0.0;
    }
    if (lights->n_groups > 0) {
        int64_t g = (int64_t)(u[0] * (double)lights->n_groups);
        g = g < lights->n_groups - 1 ? g : lights->n_groups - 1;
        const double p_select = 1.0 / (double)lights->n_groups;
        double value[3], f[3];
        double pdf_light = sample_light(lights, g, p, u + 1, sd, sdist, value);
        double pdf_f = lobes_eval(wo, sd, ns, rho, spec, alpha, f);
        double cos_i = fmax(dot3(sd, ns), 0.0);
        double mis = pdf_light > 0.0 ? power_heuristic(p_select * pdf_light, pdf_f) : 1.0;
        for (int k = 0; k < 3; ++k)
            c[k] = f[k] * cos_i * value[k] / p_select * mis;
    }
    double pdf = lobes_sample(wo, ns, u + 4, rho, spec, alpha, nd, nw);
    for (int k = 0; k < 3; ++k)
        no[k] = p[k] + eps * ns[k];
    return pdf;
}

/* n surface hits: rays (origin, direction) reaching distance t on a face with geometric normal
 * normal, of surface surface[i]; albedo: per-hit reflectance (NULL: the materials' constants);
 * u: 7 uniforms per hit; eps: the offset along the shading normal of both new rays.
 *
 * Outputs per hit: shadow_origin, shadow_direction (3), shadow_distance (inf for lights at
 * infinity) and contribution (3): f cos value / p_select times the MIS weight, to be multiplied
 * by the visibility and the throughput; next_origin, next_direction (3), next_weight (3) and
 * next_pdf of the sampled continuation. */
void nerf_surface_vertex(int64_t n, const double *origin, const double *direction,
                         const double *t_hit, const double *normal, const int64_t *surface,
                         const double *albedo, const double *u, double eps,
                         const Materials *materials, const Lights *lights, double *shadow_origin,
                         double *shadow_direction, double *shadow_distance, double *contribution,
                         double *next_origin, double *next_direction, double *next_weight,
                         double *next_pdf)
{
#pragma omp parallel for schedule(static) if (n > 8192)
    for (int64_t i = 0; i < n; ++i)
        next_pdf[i] = vertex_one(
            origin + 3 * i, direction + 3 * i, t_hit[i], normal + 3 * i, surface[i],
            albedo != NULL ? albedo + 3 * i : NULL, u + 7 * i, eps, materials, lights,
            shadow_origin + 3 * i, shadow_direction + 3 * i, shadow_distance + i,
            contribution + 3 * i, next_origin + 3 * i, next_direction + 3 * i,
            next_weight + 3 * i);
}

/* ---------------------------------------------------------------------------------------------
 * The wavefront of a scene without media (nerf/reference/surface_walk.py): between two Embree
 * calls, everything a bounce does to its paths. Embree's first face per ray comes in; the
 * distance is recomputed in float64 from the face's plane (as MeshIntersector._first_faces).
 * Paths are rows of (origin, direction, throughput, prev_pdf, index); index is the row of the
 * batch's radiance buffer, unique among live paths (no splitting without guiding).
 * ------------------------------------------------------------------------------------------- */

/* The scene's concatenated mesh: per face its first vertex, unit normal, surface index and
 * emitted radiance (emission NULL: no area lights); env_top/env_bottom the environment's
 * radiance (has_env 0: none). */
typedef struct {
    const double *triangles; /* (F, 3, 3) */
    const double *normals;   /* (F, 3) */
    const int64_t *surface;  /* (F,) */
    const double *emission;  /* (F, 3) or NULL */
    int64_t has_env;
    double env_top[3], env_bottom[3];
    double frame_origin[3], frame_scale; /* Embree's frame: float32 (x - origin) * scale */
} Mesh;

/* A ray in Embree's frame, as trimesh's wrapper converts it: float32 of (o - origin) * scale
 * (in double) and of the direction. */
static inline void embree_ray(const Mesh *mesh, const double *o, const double *d, float *o32,
                              float *d32)
{
    for (int k = 0; k < 3; ++k) {
        o32[k] = (float)((o[k] - mesh->frame_origin[k]) * mesh->frame_scale);
        d32[k] = (float)d[k];
    }
}

/* The float64 distance to face f along (o, d); INFINITY where the ray grazes its plane. */
static inline double face_distance(const Mesh *mesh, int64_t f, const double *o, const double *d)
{
    const double *n = mesh->normals + 3 * f, *v0 = mesh->triangles + 9 * f;
    double cos = dot3(d, n);
    if (!(fabs(cos) > 1e-12))
        return INFINITY;
    double rel[3] = {v0[0] - o[0], v0[1] - o[1], v0[2] - o[2]};
    return dot3(rel, n) / cos;
}

/* Light found by the sampled continuations of n paths: the environment where a ray escapes and
 * area lights where it hits one, weighted against light sampling by the power heuristic (no
 * MIS for camera rays, prev_pdf 0), added to radiance. Writes t (INFINITY on a miss) and face
 * (-1 on a miss, grazing rays included) and lists the rows that hit a surface in rows; returns
 * their number. */
int64_t nerf_surface_hits(int64_t n, const double *origin, const double *direction,
                          const double *throughput, const double *prev_pdf, const int64_t *index,
                          int64_t *face, const Mesh *mesh, const Lights *lights, double *radiance,
                          double *t, int64_t *rows)
{
    const double p_select = lights->n_groups > 0 ? 1.0 / (double)lights->n_groups : 0.0;
    int64_t count = 0;
    for (int64_t i = 0; i < n; ++i) {
        const double *o = origin + 3 * i, *d = direction + 3 * i, *beta = throughput + 3 * i;
        double *out = radiance + 3 * index[i];
        t[i] = face[i] >= 0 ? face_distance(mesh, face[i], o, d) : INFINITY;
        if (!(t[i] < INFINITY))
            face[i] = -1;
        if (face[i] < 0) {
            if (mesh->has_env) {
                double p_light = p_select * (1.0 / (4.0 * PI));
                double w = prev_pdf[i] > 0.0 ? power_heuristic(prev_pdf[i], p_light) : 1.0;
                double mix = fmin(fmax(0.5 * (d[2] + 1.0), 0.0), 1.0);
                for (int k = 0; k < 3; ++k) {
                    double le = mesh->env_bottom[k] + mix * (mesh->env_top[k] - mesh->env_bottom[k]);
                    out[k] += beta[k] * le * w;
                }
            }
            continue;
        }
        if (mesh->emission != NULL) {
            const double *le = mesh->emission + 3 * face[i];
            if (le[0] > 0.0 || le[1] > 0.0 || le[2] > 0.0) {
                double cos_l = fabs(dot3(mesh->normals + 3 * face[i], d));
                double pdf = cos_l > 1e-12
                                 ? t[i] * t[i] / (fmax(cos_l, 1e-12) * lights->total_area)
                                 : 0.0;
                double p_light = p_select * pdf;
                double w = prev_pdf[i] > 0.0 ? power_heuristic(prev_pdf[i], p_light) : 1.0;
                for (int k = 0; k < 3; ++k)
                    out[k] += beta[k] * le[k] * w;
            }
        }
        rows[count++] = i;
    }
    return count;
}

/* The vertices of the m hit rows (rows into the path arrays; t and face from
 * nerf_surface_hits), from 8 uniforms each (u[0..6] as nerf_surface_vertex, u[7] Russian
 * roulette when roulette is set: survival min(1, max_c throughput), the survivors' throughput
 * divided by it). The continuing paths are written compacted to next_* (returns their number),
 * the shadow rays with a positive contribution (times the throughput) compacted to shadow_*
 * (their number in *n_shadow); shadow_t_max is the distance to the light shortened as
 * vertices.shadow_rays does. albedo: per hit row (m, 3) or NULL. u: the uniforms, or NULL to
 * draw them from a stream per path, from (seed, index). next_embree and shadow_embree (6
 * floats per ray: origin, direction) are the rays in Embree's frame, for its next call. */
int64_t nerf_surface_scatter(int64_t m, const int64_t *rows, const double *origin,
                             const double *direction, const double *throughput,
                             const int64_t *index, const double *t, const int64_t *face,
                             const Mesh *mesh, const Materials *materials, const Lights *lights,
                             const double *albedo, const double *u, uint64_t seed, double eps,
                             int64_t roulette,
                             double *next_origin, double *next_direction,
                             double *next_throughput, double *next_pdf, int64_t *next_index,
                             float *next_embree, double *shadow_origin,
                             double *shadow_direction, double *shadow_t_max,
                             double *shadow_contribution, int64_t *shadow_index,
                             float *shadow_embree, int64_t *n_shadow)
{
    int64_t kept = 0, shadows = 0;
    for (int64_t j = 0; j < m; ++j) {
        const int64_t i = rows[j], f = face[i];
        const double *beta = throughput + 3 * i, *uj = u + 8 * j;
        double drawn[8];
        if (u == NULL) { /* the row's own stream */
            uint64_t state = stream(seed, index[i]);
            for (int k = 0; k < 8; ++k)
                drawn[k] = uniform(&state);
            uj = drawn;
        }
        double so[3], sd[3], sdist, c[3], no[3], nd[3], nw[3];
        double pdf = vertex_one(origin + 3 * i, direction + 3 * i, t[i], mesh->normals + 3 * f,
                                mesh->surface[f], albedo != NULL ? albedo + 3 * j : NULL, uj,
                                eps, materials, lights, so, sd, &sdist, c, no, nd, nw);
        if (c[0] > 0.0 || c[1] > 0.0 || c[2] > 0.0) {
            for (int k = 0; k < 3; ++k) {
                shadow_origin[3 * shadows + k] = so[k];
                shadow_direction[3 * shadows + k] = sd[k];
                shadow_contribution[3 * shadows + k] = beta[k] * c[k];
            }
            shadow_t_max[shadows] = isfinite(sdist) ? sdist * (1.0 - 1e-6) - 2.0 * eps : sdist;
            embree_ray(mesh, so, sd, shadow_embree + 6 * shadows, shadow_embree + 6 * shadows + 3);
            shadow_index[shadows++] = index[i];
        }
        double b[3] = {beta[0] * nw[0], beta[1] * nw[1], beta[2] * nw[2]};
        if (roulette) {
            double q = fmin(fmax(fmax(b[0], fmax(b[1], b[2])), 0.0), 1.0);
            if (!(uj[7] < q))
                continue;
            for (int k = 0; k < 3; ++k)
                b[k] = b[k] / fmax(q, 1e-300);
        }
        if (!(b[0] > 0.0 || b[1] > 0.0 || b[2] > 0.0))
            continue;
        for (int k = 0; k < 3; ++k) {
            next_origin[3 * kept + k] = no[k];
            next_direction[3 * kept + k] = nd[k];
            next_throughput[3 * kept + k] = b[k];
        }
        next_pdf[kept] = pdf;
        embree_ray(mesh, no, nd, next_embree + 6 * kept, next_embree + 6 * kept + 3);
        next_index[kept++] = index[i];
    }
    *n_shadow = shadows;
    return kept;
}

/* The s shadow rays with Embree's first face each: where no surface lies before t_max (as
 * MeshIntersector.occluded: a hit at a distance below t_max occludes), their contribution is
 * added to radiance. */
void nerf_shadow_add(int64_t s, const int64_t *face, const double *origin,
                     const double *direction, const double *t_max, const double *contribution,
                     const int64_t *index, const Mesh *mesh, double *radiance)
{
    for (int64_t j = 0; j < s; ++j) {
        if (face[j] >= 0) {
            double t = face_distance(mesh, face[j], origin + 3 * j, direction + 3 * j);
            if (t < INFINITY && t < t_max[j])
                continue;
        }
        for (int k = 0; k < 3; ++k)
            radiance[3 * index[j] + k] += contribution[3 * j + k];
    }
}

/* ---- camera rays: their first hits (MeshIntersector.intersect) ---------------------------- */

/* n rays (origin, unit direction, float64) in Embree's frame: 6 floats each (embree_ray). */
void nerf_embree_rays(int64_t n, const double *origin, const double *direction, const Mesh *mesh,
                      float *out)
{
    for (int64_t i = 0; i < n; ++i)
        embree_ray(mesh, origin + 3 * i, direction + 3 * i, out + 6 * i, out + 6 * i + 3);
}

/* The first hits of n rays from Embree's first faces (-1: a miss; set to -1 where the ray
 * grazes the face's plane): the float64 distance from the face's plane (INFINITY on a miss),
 * the face's normal (0 on a miss) and its surface index (-1 on a miss). */
void nerf_first_hits(int64_t n, const double *origin, const double *direction, int64_t *face,
                     const Mesh *mesh, double *t, double *normal, int64_t *surface)
{
    for (int64_t i = 0; i < n; ++i) {
        t[i] = face[i] >= 0 ? face_distance(mesh, face[i], origin + 3 * i, direction + 3 * i)
                            : INFINITY;
        if (!(t[i] < INFINITY))
            face[i] = -1;
        const double *n_face = face[i] >= 0 ? mesh->normals + 3 * face[i] : NULL;
        for (int k = 0; k < 3; ++k)
            normal[3 * i + k] = n_face != NULL ? n_face[k] : 0.0;
        surface[i] = face[i] >= 0 ? mesh->surface[face[i]] : -1;
    }
}

/* ---- medium vertices (path_tracing._scatter_in_medium) ------------------------------------ */

/* The Henyey-Greenstein phase function of nerf/reference/phase.py: its value (= pdf) at the
 * scattering cosine cos = dot(-wi, wo). */
static inline double hg_eval_cos(double g, double cos)
{
    double denom = fmax(1.0 + g * g - 2.0 * g * cos, 1e-12);
    return (1.0 - g * g) / (4.0 * PI * denom * sqrt(denom));
}

/* The mixture sum_k w_k p_k(wo, wi) of the m media's lobes (m = 1: the one lobe). */
static inline double phase_mixture(int64_t m, const double *g, const double *w, const double *wo,
                                   const double *wi)
{
    const double cos = -dot3(wo, wi);
    if (m == 1)
        return hg_eval_cos(g[0], cos);
    double p = 0.0;
    for (int64_t k = 0; k < m; ++k)
        p += w[k] * hg_eval_cos(g[k], cos);
    return p;
}

/* n medium collisions at points, wo pointing back along the arriving ray, lobe weights w (n, m)
 * of the m media's asymmetries g (Scene.phase_eval / phase_sample): next-event estimation's
 * light sample from u_light (4 per row: the group, then its sample; NULL: none, the outputs
 * 0), as vertices.light_samples with the phase function for f, and the continuation sampled
 * from u_phase (3 per row: cosine, azimuth, lobe; NULL: none, next_* untouched), as
 * Scene.phase_sample. Writes light_wi (3), light_distance and contribution (3: phase value /
 * p_select times the MIS weight, before visibility and throughput), next_direction (3) and
 * next_pdf. */
void nerf_medium_vertex(int64_t n, const double *points, const double *wo, const double *w,
                        int64_t m, const double *g, const double *u_light, const double *u_phase,
                        const Lights *lights, double *light_wi, double *light_distance,
                        double *contribution, double *next_direction, double *next_pdf)
{
    for (int64_t i = 0; i < n; ++i) {
        const double *o = wo + 3 * i, *wi_w = w + m * i;
        double *c = contribution + 3 * i, *lw = light_wi + 3 * i;
        c[0] = c[1] = c[2] = 0.0;
        if (u_light != NULL && lights->n_groups > 0) {
            const double *ul = u_light + 4 * i;
            int64_t grp = (int64_t)(ul[0] * (double)lights->n_groups);
            grp = grp < lights->n_groups - 1 ? grp : lights->n_groups - 1;
            const double p_select = 1.0 / (double)lights->n_groups;
            double value[3];
            double pdf_light = sample_light(lights, grp, points + 3 * i, ul + 1, lw,
                                            light_distance + i, value);
            double f = phase_mixture(m, g, wi_w, o, lw);
            double mis = pdf_light > 0.0 ? power_heuristic(p_select * pdf_light, f) : 1.0;
            for (int k = 0; k < 3; ++k)
                c[k] = f * value[k] / p_select * mis;
        } else {
            lw[0] = lw[1] = lw[2] = 0.0;
            light_distance[i] = 0.0;
        }
        if (u_phase == NULL)
            continue;
        const double *up = u_phase + 3 * i;
        int64_t lobe = 0; /* the number of cdf entries <= u, clamped */
        if (m > 1) {
            double cdf = 0.0;
            for (int64_t k = 0; k < m; ++k) {
                cdf += wi_w[k];
                lobe += up[2] >= cdf;
            }
            lobe = lobe < m - 1 ? lobe : m - 1;
        }
        const double gk = g[lobe];
        double cos_theta;
        if (fabs(gk) < 1e-4) {
            cos_theta = 1.0 - 2.0 * up[0];
        } else {
            double sq = (1.0 - gk * gk) / (1.0 - gk + 2.0 * gk * up[0]);
            cos_theta = fmin(fmax((1.0 + gk * gk - sq * sq) / (2.0 * gk), -1.0), 1.0);
        }
        double axis[3] = {-o[0], -o[1], -o[2]}, s[3], t[3];
        frame(axis, s, t);
        double sin_theta = sqrt(fmax(1.0 - cos_theta * cos_theta, 0.0));
        double phi = 2.0 * PI * up[1];
        double a = sin_theta * cos(phi), b = sin_theta * sin(phi);
        double *nd = next_direction + 3 * i;
        for (int k = 0; k < 3; ++k)
            nd[k] = a * s[k] + b * t[k] + cos_theta * axis[k];
        next_pdf[i] = m == 1 ? hg_eval_cos(gk, cos_theta) : phase_mixture(m, g, wi_w, o, nd);
    }
}

/* ---- Embree 4 called from here (nerf/reference/native_embree.py) -------------------------- */

/* The functions of the libembree4 that embreex bundles, looked up by the caller (this file is
 * compiled without Embree's headers). */
typedef struct {
    void *(*new_device)(const char *config);
    void *(*new_scene)(void *device);
    void (*set_scene_flags)(void *scene, int flags);
    void *(*new_geometry)(void *device, int type);
    void *(*set_new_geometry_buffer)(void *geometry, int type, unsigned slot, int format,
                                     size_t byte_stride, size_t count);
    void (*commit_geometry)(void *geometry);
    unsigned (*attach_geometry)(void *scene, void *geometry);
    void (*release_geometry)(void *geometry);
    void (*commit_scene)(void *scene);
    void (*intersect1)(void *scene, void *rayhit, void *arguments);
    void (*release_scene)(void *scene);
    void (*release_device)(void *device);
    int (*get_device_error)(void *device);
} EmbreeApi;

/* Embree 4's RTCRayHit: the ray (48 bytes), then the hit; the hit's tail (instance ids, whose
 * number depends on how the library was built) gets spare room. */
typedef struct {
    float org[3], tnear, dir[3], time, tfar;
    uint32_t mask, id, flags;
    float ng[3], u, v;
    uint32_t prim_id, geom_id, instance[9];
} __attribute__((aligned(16))) EmbreeRayHit;

enum { EMBREE_GEOMETRY_TRIANGLE = 0, EMBREE_BUFFER_INDEX = 0, EMBREE_BUFFER_VERTEX = 1 };
enum { EMBREE_FORMAT_UINT3 = 0x5003, EMBREE_FORMAT_FLOAT3 = 0x9003, EMBREE_SCENE_ROBUST = 4 };
#define EMBREE_INVALID 0xFFFFFFFFu

/* A robust scene (the flag embreex sets: the same faces as its scene) of nv float32 vertices
 * (3 each) and nf triangles; writes the device to *device; returns the scene or NULL. */
void *nerf_embree_scene(const EmbreeApi *api, int64_t nv, const float *vertices, int64_t nf,
                        const int64_t *faces, void **device)
{
    *device = api->new_device(NULL);
    if (*device == NULL)
        return NULL;
    void *scene = api->new_scene(*device);
    void *geometry = api->new_geometry(*device, EMBREE_GEOMETRY_TRIANGLE);
    float *vb = api->set_new_geometry_buffer(geometry, EMBREE_BUFFER_VERTEX, 0,
                                             EMBREE_FORMAT_FLOAT3, 3 * sizeof(float), nv);
    uint32_t *ib = api->set_new_geometry_buffer(geometry, EMBREE_BUFFER_INDEX, 0,
                                                EMBREE_FORMAT_UINT3, 3 * sizeof(uint32_t), nf);
    if (scene == NULL || geometry == NULL || vb == NULL || ib == NULL) {
        if (geometry != NULL)
            api->release_geometry(geometry);
        if (scene != NULL)
            api->release_scene(scene);
        api->release_device(*device);
        *device = NULL;
        return NULL;
    }
    for (int64_t i = 0; i < 3 * nv; ++i)
        vb[i] = vertices[i];
    for (int64_t i = 0; i < 3 * nf; ++i)
        ib[i] = (uint32_t)faces[i];
    api->commit_geometry(geometry);
    api->attach_geometry(scene, geometry);
    api->release_geometry(geometry);
    api->set_scene_flags(scene, EMBREE_SCENE_ROBUST);
    api->commit_scene(scene);
    if (api->get_device_error(*device) != 0) { /* e.g. out of memory: embreex traces instead */
        api->release_scene(scene);
        api->release_device(*device);
        *device = NULL;
        return NULL;
    }
    return scene;
}

void nerf_embree_release(const EmbreeApi *api, void *scene, void *device)
{
    if (scene != NULL)
        api->release_scene(scene);
    if (device != NULL)
        api->release_device(device);
}

/* The first face along each of n rays (6 floats: origin, direction, in the scene's frame) from
 * t = 0 on, -1 where none: what embreex's EmbreeScene.run returns. */
void nerf_embree_faces(const EmbreeApi *api, void *scene, int64_t n, const float *rays,
                       int64_t *face)
{
    for (int64_t i = 0; i < n; ++i) {
        const float *r = rays + 6 * i;
        EmbreeRayHit rh;
        for (int k = 0; k < 3; ++k) {
            rh.org[k] = r[k];
            rh.dir[k] = r[3 + k];
        }
        rh.tnear = 0.0f;
        rh.time = 0.0f;
        rh.tfar = INFINITY;
        rh.mask = EMBREE_INVALID;
        rh.id = 0;
        rh.flags = 0;
        rh.geom_id = EMBREE_INVALID;
        rh.prim_id = EMBREE_INVALID;
        api->intersect1(scene, &rh, NULL);
        face[i] = rh.geom_id == EMBREE_INVALID ? -1 : (int64_t)rh.prim_id;
    }
}
