/*
 * Native CPU kernels for the fused NeRF MLP (nerf/fused.py): the elementwise work between its
 * matrix products, done in one pass over memory where PyTorch needs several.
 *
 * - nerf_relu_grad_colsum_*: the ReLU backward (grad = out > 0 ? grad : 0, in place) and the
 *   bias gradient (the column sums of the result) in one pass; optionally with the gradient of a
 *   one-output head fed by the same layer (NeRF's density) folded in.
 * - nerf_relu_bf16: an in-place ReLU; nerf_row_dot_bf16: a one-output linear layer.
 * - nerf_frequency_encode: NeRF's positional encoding [p, sin(f_0 p), cos(f_0 p), ...] written
 *   straight into a bfloat16 or float32 matrix (PyTorch: a broadcast multiply, sin, cos, a stack,
 *   a concatenation and a cast).
 *
 * bfloat16 is stored as uint16_t (the upper half of an IEEE float32). The ReLU keeps what
 * PyTorch's keeps -- x > 0 and NaN of either sign (x <= 0 ? 0 : x) -- tested on the bits, since
 * the file is compiled with -ffast-math. Per-thread scratch rows live on the heap, allocated per
 * call before the parallel region (a failed allocation returns -1 with nothing written), so no
 * kernel needs more than a few hundred bytes of an OpenMP worker's stack. Column sums accumulate in
 * float32 over blocks of rows, then across blocks, then across threads (the caller adds the
 * per-thread partials), so the rounding error grows with the block count, not the row count.
 * Threads come from the OpenMP runtime PyTorch itself uses (libgomp, loaded by torch before this
 * library), sized by the caller to torch.get_num_threads().
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__AVX512BF16__) && defined(__AVX512F__)
#include <immintrin.h>
#define HAVE_AVX512_BF16 1
#endif

#define ROW_BLOCK 256

static inline float bf16_to_float(uint16_t h)
{
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* Round to nearest even, as PyTorch's float -> bfloat16 conversion does; NaN stays a quiet NaN. */
static inline uint16_t float_to_bf16(float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    if ((u & 0x7fffffffu) > 0x7f800000u)
        return (uint16_t)((u >> 16) | 0x40u);
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

/* dst[j] = bf16(src[j]) for n values. With AVX512-BF16, 16 at a time in one instruction
   (vcvtneps2bf16: round to nearest even like float_to_bf16, NaN stays NaN; it flushes
   float32 subnormals, below 1.2e-38, to zero). */
static inline void store_bf16(uint16_t *dst, const float *src, int64_t n)
{
    int64_t j = 0;
#ifdef HAVE_AVX512_BF16
    for (; j + 16 <= n; j += 16) {
        __m256bh v = _mm512_cvtneps_pbh(_mm512_loadu_ps(src + j));
        _mm256_storeu_si256((__m256i *)(dst + j), (__m256i)v);
    }
#endif
#pragma omp simd
    for (int64_t k = j; k < n; ++k)
        dst[k] = float_to_bf16(src[k]);
}

#ifdef _OPENMP
#define PARALLEL(threads) _Pragma("omp parallel num_threads(threads)")
#else
#define PARALLEL(threads)
#endif

static inline void thread_rows(int64_t rows, int64_t *lo, int64_t *hi, int *thread)
{
#ifdef _OPENMP
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
    int t = 0, nt = 1;
#endif
    *lo = rows * t / nt;
    *hi = rows * (t + 1) / nt;
    *thread = t;
}

/*
 * The ReLU backward and bias gradient of a layer, in place:
 *
 *     grad[i, c] = out[i, c] > 0 ? grad[i, c] + r[i] w[c] : 0,   partial[t, c] += grad[i, c]
 *
 * (out > 0 here includes NaN: see KEEP below.)
 * grad, out: (rows, cols) row-major; partial: (threads, cols) float32, zeroed. out == NULL: no
 * ReLU (only the column sums). r, w (optional, float32, rows and cols long): a rank-one term
 * added first -- the gradient that a one-output head (NeRF's density) sends back into this
 * layer's output -- and then wpartial[t, c] += r[i] out[i, c], that head's weight gradient, read
 * from the same pass over out.
 */
#define RELU_GRAD_COLSUM(NAME, T, LOAD, KEEP, ZERO, STORE_ROW)                                   \
    int NAME(T *grad, const T *out, float *partial, int64_t rows, int64_t cols, int threads,     \
             const float *r, const float *w, float *wpartial)                                  \
    {                                                                                          \
        if (cols < 1 || threads < 1 || (r && (!out || !w || !wpartial)))                       \
            return -1;                                                                         \
        float *scratch = (float *)malloc((size_t)threads * 3 * (size_t)cols * sizeof(float));  \
        if (!scratch)                                                                          \
            return -1;                                                                         \
        PARALLEL(threads)                                                                      \
        {                                                                                      \
            int64_t lo, hi;                                                                    \
            int t;                                                                             \
            thread_rows(rows, &lo, &hi, &t);                                                   \
            float *total = partial + (int64_t)t * cols;                                        \
            float *wtotal = wpartial ? wpartial + (int64_t)t * cols : NULL;                    \
            float *block = scratch + (int64_t)t * 3 * cols, *wblock = block + cols;            \
            float *row = wblock + cols;                                                        \
            for (int64_t r0 = lo; r0 < hi; r0 += ROW_BLOCK) {                                  \
                int64_t r1 = r0 + ROW_BLOCK < hi ? r0 + ROW_BLOCK : hi;                        \
                memset(block, 0, (size_t)cols * sizeof(float));                                \
                if (r)                                                                         \
                    memset(wblock, 0, (size_t)cols * sizeof(float));                           \
                for (int64_t i = r0; i < r1; ++i) {                                            \
                    T *g = grad + i * cols;                                                    \
                    const T *o = out ? out + i * cols : NULL;                                  \
                    if (r) {                                                                   \
                        /* Two sweeps over the row (in L1), each of which vectorises. */      \
                        float ri = r[i];                                                       \
                        _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c)                 \
                        {                                                                      \
                            float oc = LOAD(o[c]);                                             \
                            row[c] = KEEP(o[c]) ? LOAD(g[c]) + ri * w[c] : 0.0f;               \
                            wblock[c] += ri * oc;                                              \
                        }                                                                      \
                        STORE_ROW(g, row, cols);                                               \
                        _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c) block[c] +=     \
                            LOAD(g[c]);                                                        \
                    } else if (o) {                                                            \
                        _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c)                 \
                        {                                                                      \
                            T v = KEEP(o[c]) ? g[c] : ZERO;                                    \
                            g[c] = v;                                                          \
                            block[c] += LOAD(v);                                               \
                        }                                                                      \
                    } else {                                                                   \
                        _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c) block[c] +=     \
                            LOAD(g[c]);                                                        \
                    }                                                                          \
                }                                                                              \
                _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c) total[c] += block[c];   \
                if (r) {                                                                       \
                    _Pragma("omp simd") for (int64_t c = 0; c < cols; ++c) wtotal[c] +=        \
                        wblock[c];                                                             \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
        free(scratch);                                                                         \
        return 0;                                                                              \
    }

/* Whether the ReLU keeps x (x > 0, or NaN of either sign: PyTorch's x <= 0 ? 0 : x), on the
   bits: a bfloat16 or float32 is > 0 when its sign bit is clear and it is not +0 (-0 masks);
   it is NaN when its exponent is all ones and its mantissa is not zero. */
#define BF16_KEEP(x) ((int16_t)(x) > 0 || ((x) & 0x7fffu) > 0x7f80u)

static inline int f32_keep(float x)
{
    uint32_t u;
    memcpy(&u, &x, sizeof u);
    return (int32_t)u > 0 || (u & 0x7fffffffu) > 0x7f800000u;
}
#define F32_KEEP(x) f32_keep(x)
#define F32_LOAD(x) (x)
#define F32_STORE_ROW(dst, src, n) memcpy(dst, src, (size_t)(n) * sizeof(float))

RELU_GRAD_COLSUM(nerf_relu_grad_colsum_bf16, uint16_t, bf16_to_float, BF16_KEEP, (uint16_t)0,
                 store_bf16)
RELU_GRAD_COLSUM(nerf_relu_grad_colsum_f32, float, F32_LOAD, F32_KEEP, 0.0f, F32_STORE_ROW)

/* In-place ReLU of n values. */
int nerf_relu_bf16(uint16_t *x, int64_t n, int threads)
{
    PARALLEL(threads)
    {
        int64_t lo, hi;
        int t;
        thread_rows(n, &lo, &hi, &t);
        _Pragma("omp simd") for (int64_t i = lo; i < hi; ++i) x[i] =
            BF16_KEEP(x[i]) ? x[i] : (uint16_t)0;
    }
    return 0;
}

/* out[i] = sum_c h[i, c] w[c] + bias, accumulated in float32: a one-output linear layer (NeRF's
   density head), which a matrix product runs at a fraction of its rate. */
int nerf_row_dot_bf16(const uint16_t *h, const float *w, float bias, float *out, int64_t rows,
                      int64_t cols, int threads)
{
    PARALLEL(threads)
    {
        int64_t lo, hi;
        int t;
        thread_rows(rows, &lo, &hi, &t);
        for (int64_t i = lo; i < hi; ++i) {
            const uint16_t *hi_ = h + i * cols;
            float acc = 0.0f;
            _Pragma("omp simd reduction(+ : acc)") for (int64_t c = 0; c < cols; ++c) acc +=
                bf16_to_float(hi_[c]) * w[c];
            out[i] = acc + bias;
        }
    }
    return 0;
}

/*
 * x: (rows, dim) float32; out: (rows, width) with width = dim * (include_input + 2 * n_freq),
 * bfloat16 (as_bf16 != 0) or float32; freqs: n_freq float32 factors. Per row the layout is
 * [x, sin(f_0 x), cos(f_0 x), sin(f_1 x), cos(f_1 x), ...], each block dim wide. The argument
 * f_k * x is one float32 product, as in PyTorch.
 */
#define ENC_BLOCK 32

int nerf_frequency_encode(const float *x, void *out, const float *freqs, int64_t rows,
                          int64_t dim, int64_t n_freq, int include_input, int as_bf16,
                          int threads)
{
    int64_t width = dim * ((include_input ? 1 : 0) + 2 * n_freq);
    if (width < 1 || threads < 1)
        return -1;
    float *tiles = (float *)malloc((size_t)threads * ENC_BLOCK * (size_t)width * sizeof(float));
    if (!tiles)
        return -1;
    PARALLEL(threads)
    {
        int64_t lo, hi;
        int t;
        thread_rows(rows, &lo, &hi, &t);
        /* A tile of ENC_BLOCK rows is filled column by column in L1 (sin and cos vectorised over
           its rows), then converted and stored row-major in one contiguous, vectorised sweep. */
        float *tile = tiles + (int64_t)t * ENC_BLOCK * width;
        float xs[ENC_BLOCK], s[ENC_BLOCK], c[ENC_BLOCK];
        for (int64_t r0 = lo; r0 < hi; r0 += ENC_BLOCK) {
            int64_t n = r0 + ENC_BLOCK < hi ? ENC_BLOCK : hi - r0;
            for (int64_t d = 0; d < dim; ++d) {
                for (int64_t i = 0; i < ENC_BLOCK; ++i)
                    xs[i] = i < n ? x[(r0 + i) * dim + d] : 0.0f;
                if (include_input)
                    for (int64_t i = 0; i < n; ++i)
                        tile[i * width + d] = xs[i];
                for (int64_t k = 0; k < n_freq; ++k) {
                    float f = freqs[k];
                    /* Two loops, so that each vectorises (one sincosf call per element does
                       not). */
#pragma omp simd
                    for (int64_t i = 0; i < ENC_BLOCK; ++i)
                        s[i] = sinf(f * xs[i]);
#pragma omp simd
                    for (int64_t i = 0; i < ENC_BLOCK; ++i)
                        c[i] = cosf(f * xs[i]);
                    int64_t off = (include_input ? dim : 0) + 2 * k * dim + d;
                    for (int64_t i = 0; i < n; ++i) {
                        tile[i * width + off] = s[i];
                        tile[i * width + off + dim] = c[i];
                    }
                }
            }
            int64_t count = n * width;
            if (as_bf16) {
                store_bf16((uint16_t *)out + r0 * width, tile, count);
            } else {
                memcpy((float *)out + r0 * width, tile, (size_t)count * sizeof(float));
            }
        }
    }
    free(tiles);
    return 0;
}
