/*
 * The hardware ceilings of nerf-bench's roofline (nerf/bench/peaks.py): what the CPU's vector
 * and matrix units and its memory can do at most, measured by kernels that do nothing else.
 *
 * - nerf_peak_fma_*: a register-resident fp32 FMA loop, ACCUMULATORS independent vector
 *   accumulators per thread (enough to cover the FMA latency on two FMA pipes), no memory
 *   traffic. One function per vector unit: generic 128-bit (any compiler, any CPU), AVX2 + FMA
 *   (256-bit) and AVX-512F (512-bit), each compiled for its unit with a target attribute, so one
 *   build serves every x86 CPU; Python calls only the ones /proc/cpuinfo says the CPU runs.
 * - nerf_peak_amx_bf16: AMX's bf16 tile product (TDPBF16PS) on tiles loaded once: four
 *   independent 16 x 16 fp32 accumulators from two A and two B tiles, nothing but the matrix
 *   unit busy. Compiled where the compiler accepts the AMX targets (NERF_PEAKS_AMX, set by the
 *   build's probe); run only where the CPU has AMX and the kernel granted the tile state
 *   (nerf_peak_amx_init: Linux's arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)).
 * - nerf_triad_f32: STREAM's triad a = b + s c, threads over contiguous row ranges.
 * - nerf_stream_fma_f32: x = x m + c repeated `fmas` times on every element of x, in blocks of
 *   BLOCK floats held in registers: 2 fmas FLOPs per 8 bytes read and written, a kernel of known
 *   arithmetic intensity (the roofline's synthetic tests).
 *
 * Every kernel returns a value computed from its accumulators, so the compiler cannot drop the
 * loop. Threads come from the OpenMP runtime PyTorch uses (libgomp), as for mlp_kernels.c.
 * The ABI: nerf_peaks_abi_version and the function table below, in the format of
 * mlp_kernels.c's (nerf/fields/kernels/abi.py parses it).
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__x86_64__) || defined(_M_X64)
#define PEAKS_X86 1
#include <immintrin.h>
#endif
#if defined(NERF_PEAKS_AMX) && defined(PEAKS_X86) && defined(__linux__)
#define PEAKS_HAVE_AMX 1
#include <sys/syscall.h>
#include <unistd.h>
#endif

#define NERF_PEAKS_ABI_VERSION 1
#define ACCUMULATORS 12
#define BLOCK 64

/* The units this build carries (bit flags of nerf_peaks_units). */
#define UNIT_GENERIC 1
#define UNIT_AVX2 2
#define UNIT_AVX512 4
#define UNIT_AMX 8

#define NERF_PEAKS_EXPORTS(X)                                                                    \
    X(int, nerf_peaks_abi_version, (void))                                                       \
    X(const char *, nerf_peaks_functions, (void))                                                \
    X(int, nerf_peaks_units, (void))                                                             \
    X(double, nerf_peak_fma_generic, (int64_t, float, float, int))                               \
    X(double, nerf_peak_fma_avx2, (int64_t, float, float, int))                                  \
    X(double, nerf_peak_fma_avx512, (int64_t, float, float, int))                                \
    X(int, nerf_peak_amx_init, (void))                                                           \
    X(double, nerf_peak_amx_bf16, (int64_t, int))                                                \
    X(double, nerf_triad_f32, (float *, const float *, const float *, float, int64_t, int64_t,  \
                               int))                                                             \
    X(double, nerf_stream_fma_f32, (float *, int64_t, int, float, float, int64_t, int))

#define NERF_PEAKS_DECLARE(ret, name, args) ret name args;
NERF_PEAKS_EXPORTS(NERF_PEAKS_DECLARE)

int nerf_peaks_abi_version(void) { return NERF_PEAKS_ABI_VERSION; }

#define NERF_PEAKS_DESCRIBE(ret, name, args) #ret "|" #name "|" #args "\n"
static const char peaks_functions[] = NERF_PEAKS_EXPORTS(NERF_PEAKS_DESCRIBE);

const char *nerf_peaks_functions(void) { return peaks_functions; }

int nerf_peaks_units(void)
{
    int units = UNIT_GENERIC;
#ifdef PEAKS_X86
    units |= UNIT_AVX2 | UNIT_AVX512;
#endif
#ifdef PEAKS_HAVE_AMX
    units |= UNIT_AMX;
#endif
    return units;
}

#ifdef _OPENMP
/* Over `threads` threads, summing each one's `total` (both names as in the caller). */
#define PARALLEL_SUM _Pragma("omp parallel num_threads(threads) reduction(+ : total)")
#else
#define PARALLEL_SUM
#endif

static inline void thread_range(int64_t n, int64_t *lo, int64_t *hi)
{
#ifdef _OPENMP
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
    int t = 0, nt = 1;
#endif
    *lo = n * t / nt;
    *hi = n * (t + 1) / nt;
}

/* `iterations` rounds of ACCUMULATORS independent acc = acc * m + c per thread, in vectors of
   the width W floats of type V; 2 * W * ACCUMULATORS * iterations FLOPs per thread. */
#define FMA_LOOP(V, W, iterations, m, c, threads)                                                \
    double total = 0.0;                                                                          \
    PARALLEL_SUM                                                                 \
    {                                                                                            \
        V acc[ACCUMULATORS], vm, vc;                                                             \
        for (int j = 0; j < W; ++j) {                                                            \
            vm[j] = m;                                                                           \
            vc[j] = c;                                                                           \
        }                                                                                        \
        for (int a = 0; a < ACCUMULATORS; ++a)                                                   \
            for (int j = 0; j < W; ++j)                                                          \
                acc[a][j] = (float)(a + j);                                                      \
        for (int64_t i = 0; i < iterations; ++i) {                                               \
            _Pragma("GCC unroll 12") for (int a = 0; a < ACCUMULATORS; ++a) acc[a] =             \
                acc[a] * vm + vc;                                                                \
        }                                                                                        \
        double s = 0.0;                                                                          \
        for (int a = 0; a < ACCUMULATORS; ++a)                                                   \
            for (int j = 0; j < W; ++j)                                                          \
                s += acc[a][j];                                                                  \
        total += s;                                                                              \
    }                                                                                            \
    return total;

typedef float v4f __attribute__((vector_size(16)));

double nerf_peak_fma_generic(int64_t iterations, float m, float c, int threads)
{
    FMA_LOOP(v4f, 4, iterations, m, c, threads)
}

#ifdef PEAKS_X86
typedef float v8f __attribute__((vector_size(32)));
typedef float v16f __attribute__((vector_size(64)));

__attribute__((target("avx2,fma"))) double nerf_peak_fma_avx2(int64_t iterations, float m,
                                                                float c, int threads)
{
    FMA_LOOP(v8f, 8, iterations, m, c, threads)
}

__attribute__((target("avx512f"))) double nerf_peak_fma_avx512(int64_t iterations, float m,
                                                                 float c, int threads)
{
    FMA_LOOP(v16f, 16, iterations, m, c, threads)
}
#else
double nerf_peak_fma_avx2(int64_t iterations, float m, float c, int threads)
{
    (void)iterations, (void)m, (void)c, (void)threads;
    return -1.0;
}

double nerf_peak_fma_avx512(int64_t iterations, float m, float c, int threads)
{
    (void)iterations, (void)m, (void)c, (void)threads;
    return -1.0;
}
#endif

#ifdef PEAKS_HAVE_AMX
#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} peaks_tile_config;

int nerf_peak_amx_init(void)
{
    return syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 ? 0 : -1;
}

/* `iterations` rounds of four TDPBF16PS per thread (tiles 0-3 += A(4, 5) B(6, 7)), each
   16 x 16 x 32 multiply-adds: 4 * 16384 * iterations FLOPs per thread. The caller has
   nerf_peak_amx_init's permission; the thread's previous tile configuration is put back. */
__attribute__((target("amx-tile,amx-bf16"))) double nerf_peak_amx_bf16(int64_t iterations,
                                                                          int threads)
{
    double total = 0.0;
    PARALLEL_SUM
    {
        _Alignas(64) uint16_t a[16 * 32], b[16 * 32];
        _Alignas(64) float out[16 * 16];
        for (int i = 0; i < 16 * 32; ++i) {
            a[i] = 0x3f80; /* bf16 1.0 */
            b[i] = 0x3c00; /* bf16 2^-7 */
        }
        peaks_tile_config saved, config;
        _tile_storeconfig(&saved);
        memset(&config, 0, sizeof config);
        config.palette = 1;
        for (int t = 0; t < 8; ++t) {
            config.rows[t] = 16;
            config.colsb[t] = 64;
        }
        _tile_loadconfig(&config);
        _tile_zero(0);
        _tile_zero(1);
        _tile_zero(2);
        _tile_zero(3);
        _tile_loadd(4, a, 64);
        _tile_loadd(5, a, 64);
        _tile_loadd(6, b, 64);
        _tile_loadd(7, b, 64);
        for (int64_t i = 0; i < iterations; ++i) {
            _tile_dpbf16ps(0, 4, 6);
            _tile_dpbf16ps(1, 4, 7);
            _tile_dpbf16ps(2, 5, 6);
            _tile_dpbf16ps(3, 5, 7);
        }
        double s = 0.0;
        _tile_stored(0, out, 64);
        s += out[0];
        _tile_stored(3, out, 64);
        s += out[255];
        if (saved.palette)
            _tile_loadconfig(&saved);
        else
            _tile_release();
        total += s;
    }
    return total;
}
#else
int nerf_peak_amx_init(void) { return -1; }

double nerf_peak_amx_bf16(int64_t iterations, int threads)
{
    (void)iterations, (void)threads;
    return -1.0;
}
#endif

double nerf_triad_f32(float *a, const float *b, const float *c, float s, int64_t n,
                      int64_t repeats, int threads)
{
    double total = 0.0;
    PARALLEL_SUM
    {
        int64_t lo, hi;
        thread_range(n, &lo, &hi);
        for (int64_t r = 0; r < repeats; ++r) {
#pragma omp simd
            for (int64_t i = lo; i < hi; ++i)
                a[i] = b[i] + s * c[i];
        }
        if (hi > lo)
            total += a[lo];
    }
    return total;
}

double nerf_stream_fma_f32(float *x, int64_t n, int fmas, float m, float c, int64_t repeats,
                           int threads)
{
    double total = 0.0;
    PARALLEL_SUM
    {
        int64_t lo, hi;
        thread_range(n / BLOCK, &lo, &hi);
        for (int64_t r = 0; r < repeats; ++r) {
            for (int64_t blk = lo; blk < hi; ++blk) {
                float v[BLOCK];
                float *p = x + blk * BLOCK;
                memcpy(v, p, sizeof v);
                for (int k = 0; k < fmas; ++k) {
#pragma omp simd
                    for (int j = 0; j < BLOCK; ++j)
                        v[j] = v[j] * m + c;
                }
                memcpy(p, v, sizeof v);
            }
        }
        if (hi > lo)
            total += x[lo * BLOCK];
    }
    return total;
}
