/*
 * Native CPU kernels for the fused NeRF MLP (nerf/fields/kernels/fused.py): the elementwise work between its
 * matrix products, done in one pass over memory where PyTorch needs several.
 *
 * - nerf_relu_grad_colsum_*: the ReLU backward (grad = out > 0 ? grad : 0, in place) and the
 *   bias gradient (the column sums of the result) in one pass; optionally with the gradient of a
 *   one-output head fed by the same layer (NeRF's density) folded in.
 * - nerf_relu_bf16: an in-place ReLU; nerf_row_dot_bf16: a one-output linear layer.
 * - nerf_frequency_encode: NeRF's positional encoding [p, sin(f_0 p), cos(f_0 p), ...] written
 *   straight into a bfloat16 or float32 matrix (PyTorch: a broadcast multiply, sin, cos, a stack,
 *   a concatenation and a cast).
 * - nerf_hash_encode_*: instant-ngp's multiresolution hash encoding (nerf/fields/hashgrid.py)
 *   and its backward pass, in float32 and float64: the eight corners of every level recomputed
 *   from the points (no index tensors), the table gathered and the gradient scattered row by row.
 * - nerf_vm_products_*: TensoRF's vector-matrix factors (nerf/fields/factors.py) and their
 *   backward pass, in float32 and float64: the 3 x 4 plane and 3 x 2 line taps of every point
 *   formed in place (no index tensors), the plane-line products gathered and the gradient
 *   scattered channel by channel.
 * - nerf_row_sparse_adam_f32: lazy Adam on the touched rows of a table (nerf/train/optim.py) in
 *   one pass over the rows, their gradient and mark zeroed, instead of gathers and scatters.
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
#include <float.h>
#include <math.h>
#include <stddef.h>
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

/*
 * The ABI: the one declaration of everything Python calls or fills in
 * (nerf/fields/kernels/abi.py reads it from the built library and declares nothing itself).
 *
 * - NERF_EXPORTS lists every exported function: return type, name, argument types. It declares
 *   the prototypes below, so a definition that drifts from the table does not compile, and
 *   nerf_abi_functions() exports it as text, one "return|name|(arguments)" line per function,
 *   from which Python builds every ctypes restype and argtypes.
 * - NERF_STRUCTS / NERF_FIELDS list the structures Python fills in and their fields, in order;
 *   NERF_CONSTANTS the status codes Python tells apart. nerf_abi_layout() exports each
 *   structure's sizeof, each field's offsetof and size, and each constant's value; Python checks
 *   its ctypes mirrors against them when it loads the library and does not use a library that
 *   disagrees.
 * - NERF_ABI_VERSION changes whenever the meaning of an export changes without its types or
 *   layout changing (Python refuses any other version). nerf_abi_version and nerf_abi_functions
 *   keep their signatures in every version: Python calls them before it has read the table.
 *
 * Scratch that Python allocates for a kernel is sized by the kernel's own *_floats export.
 */
#define NERF_ABI_VERSION 1

#define AMX_MAX_INPUTS 2
#define AMX_OUT_OF_MEMORY (-1)
#define AMX_BAD_TABLE (-2)

/* One matrix of a tiled network (see the AMX section below). */
typedef struct {
    int32_t width;     /* columns */
    int32_t is_f32;    /* 1: float32 network output, 0: bf16 */
    void *data;        /* (rows, width), or NULL: per-thread tile scratch */
    const float *grad; /* float32 outputs: (rows, width) gradient, for the backward pass */
} nerf_amx_buffer;

/* One linear layer of a tiled network (see the AMX section below). */
typedef struct {
    int32_t out, n_out, relu, n_in;
    int32_t in[AMX_MAX_INPUTS];
    const uint16_t *wf[AMX_MAX_INPUTS];
    const uint16_t *wb[AMX_MAX_INPUTS];
    const float *bias;
    float *grad_w[AMX_MAX_INPUTS];
    float *grad_b;
} nerf_amx_layer;

#define NERF_EXPORTS(X)                                                                           \
    X(int, nerf_abi_version, (void))                                                              \
    X(const char *, nerf_abi_functions, (void))                                                   \
    X(int, nerf_abi_layout, (int, const char **, const char **, int64_t *, int64_t *))            \
    X(int64_t, nerf_relu_grad_colsum_partial_floats, (int64_t, int))                              \
    X(int, nerf_relu_grad_colsum_bf16,                                                            \
      (uint16_t *, const uint16_t *, float *, int64_t, int64_t, int, const float *,              \
       const float *, float *))                                                                   \
    X(int, nerf_relu_grad_colsum_f32,                                                             \
      (float *, const float *, float *, int64_t, int64_t, int, const float *, const float *,      \
       float *))                                                                                  \
    X(int, nerf_relu_bf16, (uint16_t *, int64_t, int))                                            \
    X(int, nerf_row_dot_bf16, (const uint16_t *, const float *, float, float *, int64_t, int64_t, \
                               int))                                                              \
    X(int, nerf_frequency_encode, (const float *, void *, const float *, int64_t, int64_t,        \
                                   int64_t, int, int, int64_t, int))                              \
    X(int, nerf_amx_init, (void))                                                                 \
    X(int, nerf_amx_forward, (const nerf_amx_buffer *, int, const nerf_amx_layer *, int, int64_t, \
                              int64_t, int))                                                      \
    X(int, nerf_amx_backward,                                                                     \
      (const nerf_amx_buffer *, int, nerf_amx_layer *, int, int64_t, int64_t, int))              \
    X(int, nerf_hash_encode_f32, (const float *, const float *, float *, int64_t,                 \
                                  const int64_t *, int, int, int))                                \
    X(int, nerf_hash_encode_f64, (const double *, const double *, double *, int64_t,              \
                                  const int64_t *, int, int, int))                                \
    X(int, nerf_hash_encode_backward_f32, (const float *, const float *, float *, uint8_t *,      \
                                           int64_t, const int64_t *, int, int, int))              \
    X(int, nerf_hash_encode_backward_f64, (const double *, const double *, double *, uint8_t *,   \
                                           int64_t, const int64_t *, int, int, int))              \
    X(int, nerf_vm_products_f32, (const float *, const float *, const float *, float *, int64_t,  \
                                  int64_t, int, int, int))                                        \
    X(int, nerf_vm_products_f64, (const double *, const double *, const double *, double *,       \
                                  int64_t, int64_t, int, int, int))                               \
    X(int, nerf_vm_products_backward_f32,                                                         \
      (const float *, const float *, const float *, const float *, float *, float *, uint8_t *,   \
       uint8_t *, int64_t, int64_t, int, int, int))                                               \
    X(int, nerf_vm_products_backward_f64,                                                         \
      (const double *, const double *, const double *, const double *, double *, double *,        \
       uint8_t *, uint8_t *, int64_t, int64_t, int, int, int))                                    \
    X(int, nerf_row_sparse_adam_f32, (float *, float *, float *, float *, uint8_t *, int64_t,     \
                                      int64_t, const float *, int))

#define NERF_STRUCTS(X) X(nerf_amx_buffer) X(nerf_amx_layer)

#define NERF_FIELDS(X)                                                                            \
    X(nerf_amx_buffer, width)                                                                     \
    X(nerf_amx_buffer, is_f32)                                                                    \
    X(nerf_amx_buffer, data)                                                                      \
    X(nerf_amx_buffer, grad)                                                                      \
    X(nerf_amx_layer, out)                                                                        \
    X(nerf_amx_layer, n_out)                                                                      \
    X(nerf_amx_layer, relu)                                                                       \
    X(nerf_amx_layer, n_in)                                                                       \
    X(nerf_amx_layer, in)                                                                         \
    X(nerf_amx_layer, wf)                                                                         \
    X(nerf_amx_layer, wb)                                                                         \
    X(nerf_amx_layer, bias)                                                                       \
    X(nerf_amx_layer, grad_w)                                                                     \
    X(nerf_amx_layer, grad_b)

#define NERF_CONSTANTS(X) X(AMX_MAX_INPUTS) X(AMX_OUT_OF_MEMORY) X(AMX_BAD_TABLE)

#define NERF_DECLARE(ret, name, args) ret name args;
NERF_EXPORTS(NERF_DECLARE)

int nerf_abi_version(void) { return NERF_ABI_VERSION; }

#define NERF_DESCRIBE(ret, name, args) #ret "|" #name "|" #args "\n"
static const char abi_functions[] = NERF_EXPORTS(NERF_DESCRIBE);

const char *nerf_abi_functions(void) { return abi_functions; }

typedef struct {
    const char *group, *name; /* structure and field ("" for the structure), or "constant" */
    int64_t value, size;      /* offsetof and size; sizeof; the constant's value */
} abi_entry;

#define NERF_STRUCT_ENTRY(T) {#T, "", (int64_t)sizeof(T), (int64_t)sizeof(T)},
#define NERF_FIELD_ENTRY(T, F) {#T, #F, (int64_t)offsetof(T, F), (int64_t)sizeof(((T *)0)->F)},
#define NERF_CONSTANT_ENTRY(C) {"constant", #C, (int64_t)(C), 0},
static const abi_entry abi_layout[] = {NERF_STRUCTS(NERF_STRUCT_ENTRY) NERF_FIELDS(
    NERF_FIELD_ENTRY) NERF_CONSTANTS(NERF_CONSTANT_ENTRY)};

/* Entry `index` of the layout table: 0, or -1 past its end. */
int nerf_abi_layout(int index, const char **group, const char **name, int64_t *value,
                    int64_t *size)
{
    if (index < 0 || (size_t)index >= sizeof abi_layout / sizeof abi_layout[0])
        return -1;
    *group = abi_layout[index].group;
    *name = abi_layout[index].name;
    *value = abi_layout[index].value;
    *size = abi_layout[index].size;
    return 0;
}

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

static inline void thread_index(int *t, int *nt)
{
#ifdef _OPENMP
    *t = omp_get_thread_num();
    *nt = omp_get_num_threads();
#else
    *t = 0;
    *nt = 1;
#endif
}

static inline void thread_rows(int64_t rows, int64_t *lo, int64_t *hi, int *thread)
{
    int t, nt;
    thread_index(&t, &nt);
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
 * grad, out: (rows, cols) row-major; partial: (threads, cols) float32, zeroed, of
 * nerf_relu_grad_colsum_partial_floats(cols, threads) floats (the caller sums its rows; so does
 * wpartial's). out == NULL: no
 * ReLU (only the column sums). r, w (optional, float32, rows and cols long): a rank-one term
 * added first -- the gradient that a one-output head (NeRF's density) sends back into this
 * layer's output -- and then wpartial[t, c] += r[i] out[i, c], that head's weight gradient, read
 * from the same pass over out.
 */
/* The row of a (threads, cols) partial-sum array that thread t accumulates into. */
static inline float *partial_row(float *partial, int t, int64_t cols)
{
    return partial + (int64_t)t * cols;
}

/* Floats of each partial-sum array of nerf_relu_grad_colsum_*, or -1 for invalid sizes. */
int64_t nerf_relu_grad_colsum_partial_floats(int64_t cols, int threads)
{
    if (cols < 1 || threads < 1)
        return -1;
    return (int64_t)threads * cols;
}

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
            float *total = partial_row(partial, t, cols);                                      \
            float *wtotal = wpartial ? partial_row(wpartial, t, cols) : NULL;                  \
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
 * bfloat16 (as_bf16 != 0) or float32, rows `stride` elements apart (0: width; columns past width
 * are set to zero); freqs: n_freq float32 factors. Per row the layout is
 * [x, sin(f_0 x), cos(f_0 x), sin(f_1 x), cos(f_1 x), ...], each block dim wide. The argument
 * f_k * x is one float32 product, as in PyTorch.
 */
#define ENC_BLOCK 32

int nerf_frequency_encode(const float *x, void *out, const float *freqs, int64_t rows,
                          int64_t dim, int64_t n_freq, int include_input, int as_bf16,
                          int64_t stride, int threads)
{
    int64_t width = dim * ((include_input ? 1 : 0) + 2 * n_freq);
    if (stride == 0)
        stride = width;
    if (width < 1 || threads < 1 || stride < width)
        return -1;
    /* Zeroed once: the columns past width are never written. */
    float *tiles = (float *)calloc((size_t)threads * ENC_BLOCK * (size_t)stride, sizeof(float));
    if (!tiles)
        return -1;
    PARALLEL(threads)
    {
        int64_t lo, hi;
        int t;
        thread_rows(rows, &lo, &hi, &t);
        /* A tile of ENC_BLOCK rows is filled column by column in L1 (sin and cos vectorised over
           its rows), then converted and stored row-major in one contiguous, vectorised sweep. */
        float *tile = tiles + (int64_t)t * ENC_BLOCK * stride;
        float xs[ENC_BLOCK], s[ENC_BLOCK], c[ENC_BLOCK];
        for (int64_t r0 = lo; r0 < hi; r0 += ENC_BLOCK) {
            int64_t n = r0 + ENC_BLOCK < hi ? ENC_BLOCK : hi - r0;
            for (int64_t d = 0; d < dim; ++d) {
                for (int64_t i = 0; i < ENC_BLOCK; ++i)
                    xs[i] = i < n ? x[(r0 + i) * dim + d] : 0.0f;
                if (include_input)
                    for (int64_t i = 0; i < n; ++i)
                        tile[i * stride + d] = xs[i];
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
                        tile[i * stride + off] = s[i];
                        tile[i * stride + off + dim] = c[i];
                    }
                }
            }
            int64_t count = n * stride;
            if (as_bf16)
                store_bf16((uint16_t *)out + r0 * stride, tile, count);
            else
                memcpy((float *)out + r0 * stride, tile, (size_t)count * sizeof(float));
        }
    }
    free(tiles);
    return 0;
}

/*
 * A whole MLP, forward and backward, tile by tile on AMX (Intel's bf16 matrix units).
 *
 * The layer-at-a-time pass (nerf/fields/kernels/fused.py) streams every activation through memory between
 * products; at NeRF's widths (128) that traffic, not the arithmetic, sets its speed. Here a tile
 * of `tile_rows` rows goes through every layer while it sits in L2: each product reads the
 * previous layer's output where it was just written. Hidden activations live in per-thread tile
 * scratch: the forward pass writes only the network's outputs to memory, and the backward pass
 * recomputes a tile's activations (AMX has the arithmetic to spare) before taking the tile's
 * gradients from the outputs down to the inputs, all in L2.
 *
 * A network is a list of buffers and a list of layers in forward (topological) order:
 *
 *     buffer b: a (rows, width) matrix -- bf16 (an input encoding or a hidden activation, width a
 *               multiple of 32) or float32 (a network output, no activation, width <= the
 *               layer's n_out: the first columns of its product);
 *               data == NULL: per-thread scratch for one tile (a layer's output only;
 *               recomputed by the backward pass); else the caller's memory (inputs, outputs).
 *     layer l:  out = act(sum_s in_s W_s^T + bias), act = ReLU or identity; n_out a multiple of
 *               32; each input s a bf16 buffer whose width is the block of W_s it multiplies.
 *
 * Weights come packed by the caller in AMX's B layout (pairs of reduction indices interleaved):
 *     wf[s]: [n_out/16][width/32][16][16][2], wf[nb][kb][p][n][j] = W_s[16 nb + n][32 kb + 2p + j]
 *     wb[s]: [width/16][n_out/32][16][16][2], wb[nb][kb][p][n][j] = W_s[32 kb + 2p + j][16 nb + n]
 * (wb == NULL: the gradient of that input is not needed). Products accumulate in float32;
 * activations are rounded to bf16 once (round to nearest even), as oneDNN's bf16 layers do.
 *
 * Backward: float32 buffers carry their incoming gradient in `grad` (rows, width). Per layer the
 * gradient before the activation, G, is rounded to bf16, like the layer-at-a-time pass. The ReLU
 * mask is PyTorch's (threshold_backward: kept where out > 0 or NaN); since this file's ReLU
 * writes +0 wherever it masks, that is "out is not zero" on the bits;
 *     grad_b += sum over rows of G;  grad_w[s] += G^T in_s  (float32, (n_out, width_s));
 *     d in_s += G W_s  (float32, in L2, for the layers below).
 * Weight gradients accumulate per thread over its tiles (float32), then across threads.
 * Returns 0; -1 when out of memory (nothing written); AMX_BAD_TABLE (-2) for an invalid table.
 *
 * AMX needs the kernel's permission (arch_prctl) and a tile configuration per thread; each
 * parallel region saves the caller's configuration (oneDNN's) and puts it back at the end.
 */
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512F__) && \
    defined(__AVX512BF16__) && defined(__linux__)
#define HAVE_AMX 1
#include <sys/syscall.h>
#include <unistd.h>
#endif

#ifdef HAVE_AMX
#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tile_config;

int nerf_amx_init(void)
{
    return syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 ? 0 : -1;
}

/* Every tile 16 rows x 64 bytes; returns the caller's configuration for amx_end. */
static inline void amx_begin(tile_config *saved)
{
    _tile_storeconfig(saved);
    tile_config c;
    memset(&c, 0, sizeof c);
    c.palette = 1;
    for (int i = 0; i < 8; ++i) {
        c.rows[i] = 16;
        c.colsb[i] = 64;
    }
    _tile_loadconfig(&c);
}

static inline void amx_end(const tile_config *saved)
{
    if (saved->palette)
        _tile_loadconfig(saved);
    else
        _tile_release();
}

typedef struct {
    const nerf_amx_buffer *bufs;
    int64_t tile_rows;
    int64_t r0;        /* first row of the current tile */
    char **scratch;    /* per buffer: this thread's tile scratch, or NULL */
} amx_view;

static inline char *buffer_rows(const amx_view *v, int b)
{
    const nerf_amx_buffer *buf = &v->bufs[b];
    size_t elem = buf->is_f32 ? 4 : 2;
    if (!buf->data)
        return v->scratch[b];
    return (char *)buf->data + (size_t)v->r0 * buf->width * elem;
}

static inline __m512 bf16x16_to_f32(const uint16_t *p)
{
    __m512i w = _mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)p));
    return _mm512_castsi512_ps(_mm512_slli_epi32(w, 16));
}

static inline void store_bf16x16(uint16_t *p, __m512 v)
{
    _mm256_storeu_si256((__m256i *)p, (__m256i)_mm512_cvtneps_pbh(v));
}

/* Lanes of v the ReLU keeps: not (v <= 0), i.e. v > 0 or NaN (an unordered compare). */
static inline __mmask16 relu_keep(__m512 v)
{
    return _mm512_cmp_ps_mask(v, _mm512_setzero_ps(), _CMP_NLE_UQ);
}

/* Forward of one layer over `rows` (a multiple of 32) rows; acc: (32, n_out) float32 scratch. */
static void amx_layer_forward(const amx_view *v, const nerf_amx_layer *L, int64_t rows, float *acc)
{
    const nerf_amx_buffer *ob = &v->bufs[L->out];
    char *out = buffer_rows(v, L->out);
    int n = L->n_out, nb_count = n / 16;
    const uint16_t *in[AMX_MAX_INPUTS];
    int64_t in_width[AMX_MAX_INPUTS];
    for (int s = 0; s < L->n_in; ++s) {
        in[s] = (const uint16_t *)buffer_rows(v, L->in[s]);
        in_width[s] = v->bufs[L->in[s]].width;
    }
    for (int64_t r = 0; r < rows; r += 32) {
        for (int nb = 0; nb < nb_count; nb += 2) {
            _tile_zero(0);
            _tile_zero(1);
            _tile_zero(2);
            _tile_zero(3);
            for (int s = 0; s < L->n_in; ++s) {
                int64_t k_blocks = in_width[s] / 32, stride = in_width[s] * 2;
                const uint16_t *a = in[s] + r * in_width[s];
                const uint16_t *b0 = L->wf[s] + (int64_t)nb * k_blocks * 512;
                const uint16_t *b1 = b0 + k_blocks * 512;
                for (int64_t kb = 0; kb < k_blocks; ++kb) {
                    _tile_loadd(4, a + kb * 32, stride);
                    _tile_loadd(5, a + 16 * in_width[s] + kb * 32, stride);
                    _tile_loadd(6, b0 + kb * 512, 64);
                    _tile_loadd(7, b1 + kb * 512, 64);
                    _tile_dpbf16ps(0, 4, 6);
                    _tile_dpbf16ps(1, 4, 7);
                    _tile_dpbf16ps(2, 5, 6);
                    _tile_dpbf16ps(3, 5, 7);
                }
            }
            _tile_stored(0, acc + nb * 16, n * 4);
            _tile_stored(1, acc + nb * 16 + 16, n * 4);
            _tile_stored(2, acc + 16 * n + nb * 16, n * 4);
            _tile_stored(3, acc + 16 * n + nb * 16 + 16, n * 4);
        }
        /* Epilogue: bias, activation, conversion, for these 32 rows. */
        for (int64_t i = 0; i < 32; ++i) {
            const float *a = acc + i * n;
            if (ob->is_f32) { /* a network output: no activation here */
                float *o = (float *)out + (r + i) * ob->width;
                for (int c = 0; c < ob->width; ++c)
                    o[c] = a[c] + L->bias[c];
                continue;
            }
            uint16_t *o = (uint16_t *)out + (r + i) * ob->width;
            for (int c = 0; c < n; c += 16) {
                __m512 x = _mm512_add_ps(_mm512_loadu_ps(a + c), _mm512_loadu_ps(L->bias + c));
                if (L->relu)
                    x = _mm512_maskz_mov_ps(relu_keep(x), x);
                store_bf16x16(o + c, x);
            }
        }
    }
}

/* 16 x 16 transpose of 32-bit lanes: r[i] lane j -> r[j] lane i. */
static inline void transpose16x16(__m512i r[16])
{
    __m512i t[16], u[16];
    for (int i = 0; i < 8; ++i) {
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    for (int g = 0; g < 4; ++g) {
        u[4 * g] = _mm512_unpacklo_epi64(t[4 * g], t[4 * g + 2]);
        u[4 * g + 1] = _mm512_unpackhi_epi64(t[4 * g], t[4 * g + 2]);
        u[4 * g + 2] = _mm512_unpacklo_epi64(t[4 * g + 1], t[4 * g + 3]);
        u[4 * g + 3] = _mm512_unpackhi_epi64(t[4 * g + 1], t[4 * g + 3]);
    }
    /* u[4 g + c], 128-bit lane L: rows 4g..4g+3 of column 4L + c. */
    for (int c = 0; c < 4; ++c) {
        __m512i v0 = _mm512_shuffle_i32x4(u[c], u[4 + c], 0x44);
        __m512i v1 = _mm512_shuffle_i32x4(u[c], u[4 + c], 0xEE);
        __m512i w0 = _mm512_shuffle_i32x4(u[8 + c], u[12 + c], 0x44);
        __m512i w1 = _mm512_shuffle_i32x4(u[8 + c], u[12 + c], 0xEE);
        r[c] = _mm512_shuffle_i32x4(v0, w0, 0x88);
        r[4 + c] = _mm512_shuffle_i32x4(v0, w0, 0xDD);
        r[8 + c] = _mm512_shuffle_i32x4(v1, w1, 0x88);
        r[12 + c] = _mm512_shuffle_i32x4(v1, w1, 0xDD);
    }
}

/* Rows 2p and 2p + 1 of a bf16 matrix, 16 columns from col, as 16 pairs (AMX's B layout). */
static inline __m512i pair_rows(const uint16_t *x, int64_t stride, int64_t p, int64_t col)
{
    __m512i lo = _mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)(x + 2 * p * stride + col)));
    __m512i hi =
        _mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)(x + (2 * p + 1) * stride + col)));
    return _mm512_or_si512(lo, _mm512_slli_epi32(hi, 16));
}

typedef struct {
    float *grad_acc;   /* per buffer: (tile_rows, width) float32 gradient, or NULL */
    int has_grad;      /* whether anything was added for the current tile */
} amx_grad_slot;

/* Backward of one layer over the current tile (`rows` rows, a multiple of 32). */
static void amx_layer_backward(const amx_view *v, const nerf_amx_layer *L, int64_t rows,
                               amx_grad_slot *slots, uint16_t *g, uint16_t *gt, uint16_t *xp,
                               float **grad_w, float *grad_b)
{
    const nerf_amx_buffer *ob = &v->bufs[L->out];
    int n = L->n_out;
    int64_t T = v->tile_rows;
    const float *g_out;
    int64_t g_stride;
    if (ob->is_f32) {
        g_out = ob->grad + v->r0 * ob->width;
        g_stride = ob->width;
    } else {
        if (!slots[L->out].has_grad)
            return; /* nothing reads this layer's output: all of its gradients are zero */
        g_out = slots[L->out].grad_acc;
        g_stride = ob->width;
    }
    const uint16_t *out = (const uint16_t *)buffer_rows(v, L->out);
    /* One sweep per 16 columns and 32 rows: G = mask * g_out rounded to bf16, stored row-major
       (rows, n) for the input gradient and, paired and transposed in registers, as G^T in AMX's
       A layout (gt[c][r] = G[r][c], (n, T)) for the weight gradient; the bias gradient sums the
       same rounded values. */
    for (int c = 0; c < n; c += 16) {
        __mmask16 cols = 0xffff;
        if (ob->is_f32) {
            int left = ob->width - c;
            cols = left >= 16 ? 0xffff : left > 0 ? (__mmask16)((1u << left) - 1) : 0;
        }
        __m512 bias_sum = _mm512_setzero_ps();
        for (int64_t kb = 0; kb < rows / 32; ++kb) {
            __m512i pairs[16];
            for (int p = 0; p < 16; ++p) {
                __m512i half[2];
                for (int j = 0; j < 2; ++j) {
                    int64_t i = kb * 32 + 2 * p + j;
                    __m512 x = _mm512_maskz_loadu_ps(cols, g_out + i * g_stride + c);
                    if (L->relu) /* out came from relu_keep: +0 where masked, else kept */
                        x = _mm512_maskz_mov_ps(
                            _mm256_test_epi16_mask(
                                _mm256_loadu_si256((const __m256i *)(out + i * n + c)),
                                _mm256_set1_epi16(0x7fff)),
                            x);
                    __m256i rounded = (__m256i)_mm512_cvtneps_pbh(x);
                    _mm256_storeu_si256((__m256i *)(g + i * n + c), rounded);
                    half[j] = _mm512_cvtepu16_epi32(rounded);
                    bias_sum = _mm512_add_ps(bias_sum,
                                             _mm512_castsi512_ps(_mm512_slli_epi32(half[j], 16)));
                }
                pairs[p] = _mm512_or_si512(half[0], _mm512_slli_epi32(half[1], 16));
            }
            transpose16x16(pairs);
            for (int m = 0; m < 16; ++m)
                _mm512_storeu_si512((void *)(gt + (int64_t)(c + m) * T + kb * 32), pairs[m]);
        }
        _mm512_storeu_ps(grad_b + c, _mm512_add_ps(_mm512_loadu_ps(grad_b + c), bias_sum));
    }
    for (int s = 0; s < L->n_in; ++s) {
        const nerf_amx_buffer *ib = &v->bufs[L->in[s]];
        int64_t k = ib->width;
        const uint16_t *x = (const uint16_t *)buffer_rows(v, L->in[s]);
        /* The input in B layout: xp[p][col][j] = x[2p + j][col], (rows / 2, k, 2). */
        for (int64_t p = 0; p < rows / 2; ++p)
            for (int64_t col = 0; col < k; col += 16)
                _mm512_storeu_si512((void *)(xp + (p * k + col) * 2), pair_rows(x, k, p, col));
        /* grad_w (n, k) += G^T x. */
        float *dw = grad_w[s];
        for (int mb = 0; mb < n; mb += 32) {
            for (int64_t nb = 0; nb < k; nb += 32) {
                float *c00 = dw + (int64_t)mb * k + nb;
                _tile_loadd(0, c00, k * 4);
                _tile_loadd(1, c00 + 16, k * 4);
                _tile_loadd(2, c00 + 16 * k, k * 4);
                _tile_loadd(3, c00 + 16 * k + 16, k * 4);
                for (int64_t kb = 0; kb < rows / 32; ++kb) {
                    _tile_loadd(4, gt + (int64_t)mb * T + kb * 32, T * 2);
                    _tile_loadd(5, gt + (int64_t)(mb + 16) * T + kb * 32, T * 2);
                    _tile_loadd(6, xp + (kb * 16 * k + nb) * 2, k * 4);
                    _tile_loadd(7, xp + (kb * 16 * k + nb + 16) * 2, k * 4);
                    _tile_dpbf16ps(0, 4, 6);
                    _tile_dpbf16ps(1, 4, 7);
                    _tile_dpbf16ps(2, 5, 6);
                    _tile_dpbf16ps(3, 5, 7);
                }
                _tile_stored(0, c00, k * 4);
                _tile_stored(1, c00 + 16, k * 4);
                _tile_stored(2, c00 + 16 * k, k * 4);
                _tile_stored(3, c00 + 16 * k + 16, k * 4);
            }
        }
        /* d x (rows, k) += G W_s, into the input's gradient slot. */
        if (!L->wb[s] || !slots[L->in[s]].grad_acc)
            continue;
        amx_grad_slot *slot = &slots[L->in[s]];
        int k_blocks = n / 32;
        for (int64_t r = 0; r < rows; r += 32) {
            for (int64_t nb = 0; nb < k; nb += 32) {
                float *c00 = slot->grad_acc + r * k + nb;
                if (slot->has_grad) {
                    _tile_loadd(0, c00, k * 4);
                    _tile_loadd(1, c00 + 16, k * 4);
                    _tile_loadd(2, c00 + 16 * k, k * 4);
                    _tile_loadd(3, c00 + 16 * k + 16, k * 4);
                } else {
                    _tile_zero(0);
                    _tile_zero(1);
                    _tile_zero(2);
                    _tile_zero(3);
                }
                const uint16_t *b0 = L->wb[s] + (nb / 16) * k_blocks * 512;
                const uint16_t *b1 = b0 + k_blocks * 512;
                for (int kb = 0; kb < k_blocks; ++kb) {
                    _tile_loadd(4, g + r * n + kb * 32, n * 2);
                    _tile_loadd(5, g + (r + 16) * n + kb * 32, n * 2);
                    _tile_loadd(6, b0 + kb * 512, 64);
                    _tile_loadd(7, b1 + kb * 512, 64);
                    _tile_dpbf16ps(0, 4, 6);
                    _tile_dpbf16ps(1, 4, 7);
                    _tile_dpbf16ps(2, 5, 6);
                    _tile_dpbf16ps(3, 5, 7);
                }
                _tile_stored(0, c00, k * 4);
                _tile_stored(1, c00 + 16, k * 4);
                _tile_stored(2, c00 + 16 * k, k * 4);
                _tile_stored(3, c00 + 16 * k + 16, k * 4);
            }
        }
        slot->has_grad = 1;
    }
}

/* 0 for a valid table, else AMX_BAD_TABLE. Walks the layers in order: every input must be
   the caller's data or an earlier layer's output, and no buffer is written twice. */
static int amx_check(const nerf_amx_buffer *bufs, int n_bufs, const nerf_amx_layer *layers,
                     int n_layers, int64_t rows, int64_t tile_rows, int threads, int backward)
{
    if (rows < 0 || rows % 32 || tile_rows < 32 || tile_rows % 32 || threads < 1 || n_bufs < 1 ||
        n_layers < 1)
        return AMX_BAD_TABLE;
    char *defined = (char *)calloc((size_t)n_bufs, 1);
    int status = defined ? 0 : -1;
    for (int b = 0; !status && b < n_bufs; ++b) {
        if (bufs[b].width < 1 || (!bufs[b].is_f32 && bufs[b].width % 32) ||
            (backward && bufs[b].is_f32 && !bufs[b].grad))
            status = AMX_BAD_TABLE;
        defined[b] = bufs[b].data != NULL;
    }
    for (int l = 0; !status && l < n_layers; ++l) /* outputs are defined by their layer only */
        if (layers[l].out >= 0 && layers[l].out < n_bufs)
            defined[layers[l].out] = 0;
    for (int l = 0; !status && l < n_layers; ++l) {
        const nerf_amx_layer *L = &layers[l];
        if (L->out < 0 || L->out >= n_bufs || defined[L->out] || L->n_out < 32 ||
            L->n_out % 32 || L->n_in < 1 || L->n_in > AMX_MAX_INPUTS || !L->bias ||
            (backward && !L->grad_b)) {
            status = AMX_BAD_TABLE;
            break;
        }
        const nerf_amx_buffer *ob = &bufs[L->out];
        if (ob->is_f32 ? ob->width > L->n_out || L->relu : ob->width != L->n_out)
            status = AMX_BAD_TABLE;
        for (int s = 0; !status && s < L->n_in; ++s)
            if (L->in[s] < 0 || L->in[s] >= n_bufs || !defined[L->in[s]] || bufs[L->in[s]].is_f32 ||
                !L->wf[s] || (backward && !L->grad_w[s]))
                status = AMX_BAD_TABLE;
        defined[L->out] = 1;
    }
    free(defined);
    return status;
}

/* A 64-byte aligned block of `bytes` from a thread's region, advancing *next. */
static inline char *take(char **next, size_t bytes)
{
    char *block = *next;
    *next += (bytes + 63) & ~(size_t)63;
    return block;
}

/* Tile scratch of the buffers without data: its size (with alignment slack), and its placement
   in a thread's region (scratch[b] for those buffers). */
static size_t tile_scratch_bytes(const nerf_amx_buffer *bufs, int n_bufs, int64_t tile_rows)
{
    size_t bytes = 0;
    for (int b = 0; b < n_bufs; ++b)
        if (!bufs[b].data)
            bytes += (size_t)tile_rows * bufs[b].width * (bufs[b].is_f32 ? 4 : 2) + 64;
    return bytes;
}

static void place_tile_scratch(const nerf_amx_buffer *bufs, int n_bufs, int64_t tile_rows,
                               char **next, char **scratch)
{
    for (int b = 0; b < n_bufs; ++b)
        if (!bufs[b].data)
            scratch[b] = take(next, (size_t)tile_rows * bufs[b].width * (bufs[b].is_f32 ? 4 : 2));
}

int nerf_amx_forward(const nerf_amx_buffer *bufs, int n_bufs, const nerf_amx_layer *layers,
                     int n_layers, int64_t rows, int64_t tile_rows, int threads)
{
    int status = amx_check(bufs, n_bufs, layers, n_layers, rows, tile_rows, threads, 0);
    if (status)
        return status;
    int max_n = 32;
    for (int l = 0; l < n_layers; ++l)
        max_n = layers[l].n_out > max_n ? layers[l].n_out : max_n;
    size_t per_thread = 32 * (size_t)max_n * 4 + tile_scratch_bytes(bufs, n_bufs, tile_rows) + 64;
    char *memory = (char *)malloc((size_t)threads * per_thread + 64);
    char **slots = (char **)calloc((size_t)threads * n_bufs, sizeof(char *));
    if (!memory || !slots) {
        free(memory);
        free(slots);
        return -1;
    }
    int64_t n_tiles = (rows + tile_rows - 1) / tile_rows;
    PARALLEL(threads)
    {
        int t, nt;
        thread_index(&t, &nt);
        char *next = (char *)(((uintptr_t)(memory + (size_t)t * per_thread) + 63) & ~(uintptr_t)63);
        float *acc = (float *)take(&next, 32 * (size_t)max_n * 4);
        amx_view view = {bufs, tile_rows, 0, slots + (size_t)t * n_bufs};
        place_tile_scratch(bufs, n_bufs, tile_rows, &next, view.scratch);
        tile_config saved;
        amx_begin(&saved);
        for (int64_t tile = t; tile < n_tiles; tile += nt) {
            view.r0 = tile * tile_rows;
            int64_t count = rows - view.r0 < tile_rows ? rows - view.r0 : tile_rows;
            for (int l = 0; l < n_layers; ++l)
                amx_layer_forward(&view, &layers[l], count, acc);
        }
        amx_end(&saved);
    }
    free(memory);
    free(slots);
    return 0;
}

int nerf_amx_backward(const nerf_amx_buffer *bufs, int n_bufs, nerf_amx_layer *layers,
                      int n_layers, int64_t rows, int64_t tile_rows, int threads)
{
    int status = amx_check(bufs, n_bufs, layers, n_layers, rows, tile_rows, threads, 1);
    if (status)
        return status;
    /* Which buffers need a gradient slot: those some layer back-propagates into. */
    int *wants = (int *)calloc((size_t)n_bufs, sizeof(int));
    if (!wants)
        return -1;
    int max_n = 32, max_k = 32;
    size_t weights = 0, bias = 0, slot_floats = 0;
    for (int l = 0; l < n_layers; ++l) {
        const nerf_amx_layer *L = &layers[l];
        max_n = L->n_out > max_n ? L->n_out : max_n;
        bias += L->n_out;
        for (int s = 0; s < L->n_in; ++s) {
            int k = bufs[L->in[s]].width;
            max_k = k > max_k ? k : max_k;
            weights += (size_t)L->n_out * k;
            if (L->wb[s])
                wants[L->in[s]] = 1;
        }
    }
    for (int b = 0; b < n_bufs; ++b)
        if (wants[b] && !bufs[b].is_f32)
            slot_floats += (size_t)tile_rows * bufs[b].width;
    size_t recompute = tile_scratch_bytes(bufs, n_bufs, tile_rows); /* recomputed per tile */
    /* Per thread: weight and bias gradients, gradient slots (float32); G, G^T, x pairs (bf16);
       the recomputed activations and the forward's (32, n) accumulator. */
    size_t per_thread = (weights + bias + slot_floats) * 4 + recompute + 32 * (size_t)max_n * 4 +
                        (size_t)tile_rows * max_n * 2 * 2 + (size_t)tile_rows * max_k * 2 +
                        ((size_t)n_layers * (AMX_MAX_INPUTS + 1) + n_bufs + 4) * 64; /* rounding */
    char *memory = (char *)calloc(1, (size_t)threads * per_thread + 64);
    char **scratch = (char **)calloc((size_t)threads * n_bufs, sizeof(char *));
    amx_grad_slot *all_slots = (amx_grad_slot *)calloc((size_t)threads * n_bufs, sizeof(amx_grad_slot));
    float **grad_w = (float **)calloc((size_t)threads * n_layers * AMX_MAX_INPUTS, sizeof(float *));
    float **grad_b = (float **)calloc((size_t)threads * n_layers, sizeof(float *));
    if (!memory || !scratch || !all_slots || !grad_w || !grad_b) {
        free(wants);
        free(memory);
        free(scratch);
        free(all_slots);
        free(grad_w);
        free(grad_b);
        return -1;
    }
    int64_t n_tiles = (rows + tile_rows - 1) / tile_rows;
    PARALLEL(threads)
    {
        int t, nt;
        thread_index(&t, &nt);
        char *next = (char *)(((uintptr_t)(memory + (size_t)t * per_thread) + 63) & ~(uintptr_t)63);
        float **my_w = grad_w + (size_t)t * n_layers * AMX_MAX_INPUTS;
        float **my_b = grad_b + (size_t)t * n_layers;
        for (int l = 0; l < n_layers; ++l) {
            for (int s = 0; s < layers[l].n_in; ++s)
                my_w[l * AMX_MAX_INPUTS + s] =
                    (float *)take(&next, (size_t)layers[l].n_out * bufs[layers[l].in[s]].width * 4);
            my_b[l] = (float *)take(&next, (size_t)layers[l].n_out * 4);
        }
        amx_grad_slot *slots = all_slots + (size_t)t * n_bufs;
        for (int b = 0; b < n_bufs; ++b)
            if (wants[b] && !bufs[b].is_f32)
                slots[b].grad_acc = (float *)take(&next, (size_t)tile_rows * bufs[b].width * 4);
        uint16_t *g = (uint16_t *)take(&next, (size_t)tile_rows * max_n * 2);
        uint16_t *gt = (uint16_t *)take(&next, (size_t)tile_rows * max_n * 2);
        uint16_t *xp = (uint16_t *)take(&next, (size_t)tile_rows * max_k * 2);
        float *acc = (float *)take(&next, 32 * (size_t)max_n * 4);
        amx_view view = {bufs, tile_rows, 0, scratch + (size_t)t * n_bufs};
        place_tile_scratch(bufs, n_bufs, tile_rows, &next, view.scratch);
        tile_config saved;
        amx_begin(&saved);
        for (int64_t tile = t; tile < n_tiles; tile += nt) {
            view.r0 = tile * tile_rows;
            int64_t count = rows - view.r0 < tile_rows ? rows - view.r0 : tile_rows;
            for (int b = 0; b < n_bufs; ++b)
                slots[b].has_grad = 0;
            /* The activations not kept by the forward pass, recomputed while the tile is in L2
               (a network output is not needed: no activation follows it). */
            for (int l = 0; l < n_layers; ++l)
                if (!bufs[layers[l].out].data && !bufs[layers[l].out].is_f32)
                    amx_layer_forward(&view, &layers[l], count, acc);
            for (int l = n_layers - 1; l >= 0; --l)
                amx_layer_backward(&view, &layers[l], count, slots, g, gt, xp,
                                   my_w + l * AMX_MAX_INPUTS, my_b[l]);
        }
        amx_end(&saved);
    }
    /* Across threads, into the caller's arrays (which it zeroed or wants added to); each thread
       sums its share of every array's elements. */
    PARALLEL(threads)
    {
        for (int l = 0; l < n_layers; ++l) {
            const nerf_amx_layer *L = &layers[l];
            for (int s = 0; s <= L->n_in; ++s) {
                int64_t count = s < L->n_in ? (int64_t)L->n_out * bufs[L->in[s]].width : L->n_out;
                float *dst = s < L->n_in ? L->grad_w[s] : L->grad_b;
                int64_t lo, hi;
                int me;
                thread_rows(count, &lo, &hi, &me);
                for (int t = 0; t < threads; ++t) {
                    const float *src = s < L->n_in
                                           ? grad_w[((size_t)t * n_layers + l) * AMX_MAX_INPUTS + s]
                                           : grad_b[(size_t)t * n_layers + l];
                    if (!src) /* OpenMP gave the first region fewer threads */
                        continue;
                    for (int64_t i = lo; i < hi; ++i)
                        dst[i] += src[i];
                }
            }
        }
    }
    free(wants);
    free(memory);
    free(scratch);
    free(all_slots);
    free(grad_w);
    free(grad_b);
    return 0;
}
#else
int nerf_amx_init(void) { return -1; }
int nerf_amx_forward(const nerf_amx_buffer *bufs, int n_bufs, const nerf_amx_layer *layers,
                     int n_layers, int64_t rows, int64_t tile_rows, int threads)
{
    (void)bufs, (void)n_bufs, (void)layers, (void)n_layers, (void)rows, (void)tile_rows,
        (void)threads;
    return -1;
}
int nerf_amx_backward(const nerf_amx_buffer *bufs, int n_bufs, nerf_amx_layer *layers,
                      int n_layers, int64_t rows, int64_t tile_rows, int threads)
{
    (void)bufs, (void)n_bufs, (void)layers, (void)n_layers, (void)rows, (void)tile_rows,
        (void)threads;
    return -1;
}
#endif

/* ------------------------------------------------------------------------------------------
 * Multiresolution hash encoding (instant-ngp), the kernels of nerf/fields/hashgrid.py.
 *
 * Points come normalised to the unit cube, [0, 1]^3 (clamped by the caller). Level l has N_l
 * cells a side and N_l + 1 vertices; levels[3 l .. 3 l + 2] = {N_l, rows of its table, first row
 * of its table in the one (total rows, F) table}. A level is dense when its rows are (N_l + 1)^3:
 * vertex (i, j, k) is row i + (N_l + 1) (j + (N_l + 1) k); otherwise its rows are a power of two
 * and the vertex is row (i ^ j * 2654435761 ^ k * 805459861) mod rows, in uint32 arithmetic.
 * Corner c = 4 dx + 2 dy + dz of the cell containing the point has weight
 * prod_a (d_a ? f_a : 1 - f_a) for the point's fractional position f in the cell.
 *
 * The forward pass runs over (level, block of points) tasks; the backward pass over levels only,
 * each thread adding into the rows of its own levels in the order of the points, so its sums
 * are the same on every run and thread count (levels own disjoint rows: no atomics).
 * ------------------------------------------------------------------------------------------ */
#define HASH_PRIME_Y 2654435761u
#define HASH_PRIME_Z 805459861u
#define HASH_BLOCK 256

static int hash_levels_valid(const int64_t *levels, int n_levels, int n_features)
{
    if (n_levels < 1 || n_features < 1)
        return 0;
    for (int l = 0; l < n_levels; ++l) {
        int64_t res = levels[3 * l], rows = levels[3 * l + 1];
        if (res < 1 || rows < 1 || rows > ((int64_t)1 << 31) || levels[3 * l + 2] < 0)
            return 0;
        int64_t side = res + 1;
        if (rows != side * side * side && (rows & (rows - 1)) != 0)
            return 0;
    }
    return 1;
}

/*
 * The corners of a block of points in one level: row[c][i] (within the level's table) and
 * weight[c][i]. Per axis the two vertex coordinates' terms are formed once -- i, j (N+1),
 * k (N+1)^2 for a dense level, i, j * PY, k * PZ for a hashed one -- and each corner combines
 * three of them (a sum, or a xor and a mask): loops over the block's points that vectorise.
 */
#define HASH_KERNELS(T, SUFFIX)                                                                 \
    static void hash_block_##SUFFIX(const T *unit, int64_t n, const int64_t *level,             \
                                    uint32_t row[8][HASH_BLOCK], T weight[8][HASH_BLOCK])      \
    {                                                                                           \
        int64_t res = level[0], rows = level[1], side = res + 1;                                \
        int dense = rows == side * side * side;                                                 \
        uint32_t mul[3] = {1u, dense ? (uint32_t)side : HASH_PRIME_Y,                           \
                           dense ? (uint32_t)(side * side) : HASH_PRIME_Z};                     \
        uint32_t mask = (uint32_t)(rows - 1);                                                   \
        uint32_t term[3][2][HASH_BLOCK];                                                        \
        T w[3][2][HASH_BLOCK];                                                                  \
        for (int a = 0; a < 3; ++a) {                                                           \
            _Pragma("omp simd") for (int64_t i = 0; i < n; ++i)                                 \
            {                                                                                   \
                T x = unit[3 * i + a] * (T)res;                                                 \
                x = x < (T)0 ? (T)0 : (x > (T)res ? (T)res : x);                                \
                int32_t b = (int32_t)x;                                                         \
                b = b > (int32_t)res - 1 ? (int32_t)res - 1 : b;                                \
                T f = x - (T)b;                                                                 \
                term[a][0][i] = (uint32_t)b * mul[a];                                           \
                term[a][1][i] = (uint32_t)(b + 1) * mul[a];                                     \
                w[a][0][i] = (T)1 - f;                                                          \
                w[a][1][i] = f;                                                                 \
            }                                                                                   \
        }                                                                                       \
        for (int c = 0; c < 8; ++c) {                                                           \
            int dx = (c >> 2) & 1, dy = (c >> 1) & 1, dz = c & 1;                               \
            if (dense) {                                                                        \
                _Pragma("omp simd") for (int64_t i = 0; i < n; ++i) row[c][i] =                 \
                    term[0][dx][i] + term[1][dy][i] + term[2][dz][i];                           \
            } else {                                                                            \
                _Pragma("omp simd") for (int64_t i = 0; i < n; ++i) row[c][i] =                 \
                    (term[0][dx][i] ^ term[1][dy][i] ^ term[2][dz][i]) & mask;                  \
            }                                                                                   \
            _Pragma("omp simd") for (int64_t i = 0; i < n; ++i) weight[c][i] =                  \
                w[0][dx][i] * w[1][dy][i] * w[2][dz][i];                                        \
        }                                                                                       \
    }                                                                                           \
                                                                                                \
    static inline __attribute__((always_inline)) void hash_gather_##SUFFIX(                    \
        const T *base, uint32_t row[8][HASH_BLOCK], T weight[8][HASH_BLOCK], int64_t m, T *dst, \
        int64_t width, int n_features)                                                          \
    {                                                                                           \
        for (int64_t i = 0; i < m; ++i) {                                                       \
            T acc[8] = {0};                                                                     \
            for (int c = 0; c < 8; ++c) {                                                       \
                const T *src = base + (int64_t)row[c][i] * n_features;                          \
                for (int f = 0; f < n_features && f < 8; ++f)                                   \
                    acc[f] += weight[c][i] * src[f];                                            \
            }                                                                                   \
            for (int f = 0; f < n_features && f < 8; ++f)                                       \
                dst[i * width + f] = acc[f];                                                    \
            for (int f = 8; f < n_features; ++f) {                                              \
                T sum = (T)0;                                                                   \
                for (int c = 0; c < 8; ++c)                                                     \
                    sum += weight[c][i] * base[(int64_t)row[c][i] * n_features + f];            \
                dst[i * width + f] = sum;                                                       \
            }                                                                                   \
        }                                                                                       \
    }                                                                                           \
                                                                                                \
    static inline __attribute__((always_inline)) void hash_scatter_##SUFFIX(                   \
        T *base, uint32_t row[8][HASH_BLOCK], T weight[8][HASH_BLOCK], int64_t m, const T *g,   \
        int64_t width, int n_features)                                                          \
    {                                                                                           \
        for (int64_t i = 0; i < m; ++i)                                                         \
            for (int c = 0; c < 8; ++c) {                                                       \
                T *dst = base + (int64_t)row[c][i] * n_features;                                \
                for (int f = 0; f < n_features; ++f)                                            \
                    dst[f] += weight[c][i] * g[i * width + f];                                  \
            }                                                                                   \
    }                                                                                           \
                                                                                                \
    int nerf_hash_encode_##SUFFIX(const T *unit, const T *table, T *out, int64_t n,             \
                                  const int64_t *levels, int n_levels, int n_features,         \
                                  int threads)                                                  \
    {                                                                                           \
        if (n < 0 || threads < 1 || !hash_levels_valid(levels, n_levels, n_features))           \
            return -1;                                                                          \
        int64_t blocks = (n + HASH_BLOCK - 1) / HASH_BLOCK, width = (int64_t)n_levels * n_features; \
        PARALLEL(threads)                                                                       \
        {                                                                                       \
            int t, nt;                                                                          \
            thread_index(&t, &nt);                                                              \
            uint32_t row[8][HASH_BLOCK];                                                        \
            T weight[8][HASH_BLOCK];                                                            \
            /* Thread t takes a contiguous run of (level, block) tasks: one level's table at a  \
               time in its cache. */                                                            \
            int64_t tasks = blocks * n_levels;                                                  \
            for (int64_t task = tasks * t / nt; task < tasks * (t + 1) / nt; ++task) {          \
                int64_t l = task / blocks, lo = (task % blocks) * HASH_BLOCK;                   \
                int64_t m = lo + HASH_BLOCK < n ? HASH_BLOCK : n - lo;                          \
                const int64_t *level = levels + 3 * l;                                          \
                hash_block_##SUFFIX(unit + 3 * lo, m, level, row, weight);                      \
                const T *base = table + level[2] * n_features;                                  \
                T *dst = out + lo * width + l * n_features;                                     \
                /* The common feature counts as constants, so the row loop unrolls. */         \
                switch (n_features) {                                                           \
                case 2: hash_gather_##SUFFIX(base, row, weight, m, dst, width, 2); break;       \
                case 4: hash_gather_##SUFFIX(base, row, weight, m, dst, width, 4); break;       \
                default: hash_gather_##SUFFIX(base, row, weight, m, dst, width, n_features);    \
                }                                                                               \
            }                                                                                   \
        }                                                                                       \
        return 0;                                                                               \
    }                                                                                           \
                                                                                                \
    int nerf_hash_encode_backward_##SUFFIX(const T *unit, const T *grad_out, T *grad_table,     \
                                           uint8_t *touched, int64_t n, const int64_t *levels,  \
                                           int n_levels, int n_features, int threads)           \
    {                                                                                           \
        if (n < 0 || threads < 1 || !hash_levels_valid(levels, n_levels, n_features))           \
            return -1;                                                                          \
        int64_t width = (int64_t)n_levels * n_features;                                         \
        PARALLEL(threads)                                                                       \
        {                                                                                       \
            int t, nt;                                                                          \
            thread_index(&t, &nt);                                                              \
            uint32_t row[8][HASH_BLOCK];                                                        \
            T weight[8][HASH_BLOCK];                                                            \
            for (int l = t; l < n_levels; l += nt) {                                            \
                const int64_t *level = levels + 3 * l;                                          \
                T *base = grad_table + level[2] * n_features;                                   \
                uint8_t *mark = touched ? touched + level[2] : NULL;                            \
                for (int64_t lo = 0; lo < n; lo += HASH_BLOCK) {                                \
                    int64_t m = lo + HASH_BLOCK < n ? HASH_BLOCK : n - lo;                      \
                    hash_block_##SUFFIX(unit + 3 * lo, m, level, row, weight);                  \
                    const T *g = grad_out + lo * width + (int64_t)l * n_features;               \
                    switch (n_features) {                                                       \
                    case 2: hash_scatter_##SUFFIX(base, row, weight, m, g, width, 2); break;    \
                    case 4: hash_scatter_##SUFFIX(base, row, weight, m, g, width, 4); break;    \
                    default: hash_scatter_##SUFFIX(base, row, weight, m, g, width, n_features); \
                    }                                                                           \
                    if (mark)                                                                   \
                        for (int c = 0; c < 8; ++c)                                             \
                            for (int64_t i = 0; i < m; ++i)                                     \
                                mark[row[c][i]] = 1;                                            \
                }                                                                               \
            }                                                                                   \
        }                                                                                       \
        return 0;                                                                               \
    }

HASH_KERNELS(float, f32)
HASH_KERNELS(double, f64)

/* ------------------------------------------------------------------------------------------
 * TensoRF's vector-matrix factors, the kernels of nerf/fields/factors.py.
 *
 * Points come in vertex units, coords in [0, R - 1]^3 (clamped by the caller). Pair p has a
 * plane over axes (VM_FIRST[p], VM_SECOND[p]) -- rows p R^2 + i R + j of the (3 R^2, C) planes
 * table -- and a line along VM_ALONG[p] -- rows p R + k of the (3 R, C) lines table. A point's
 * cell starts at b = min(floor(x), R - 2) on each axis, f = x - b; the plane is read bilinearly
 * (weights (1-fa)(1-fb), (1-fa) fb, fa (1-fb), fa fb for rows r00, r00 + 1, r00 + R, r00 + R + 1)
 * and the line linearly ((1 - fc), fc). out[n, p, c] = plane_c line_c, or with summed the sum
 * over p and c, out[n].
 *
 * The forward pass runs over points; the backward pass over (pair, channel range) tasks, each
 * adding into its own columns of its own pair's rows in the order of the points: the sums are
 * the same on every run and thread count, and there are no atomics. The chunk-0 task of a pair
 * marks the rows it read.
 * ------------------------------------------------------------------------------------------ */
static const int VM_FIRST[3] = {0, 0, 1}, VM_SECOND[3] = {1, 2, 2}, VM_ALONG[3] = {2, 1, 0};

#define VM_KERNELS(T, SUFFIX)                                                                   \
    static inline void vm_cell_##SUFFIX(T x, int64_t res, int64_t *b, T *f)                     \
    {                                                                                           \
        int64_t i = (int64_t)x;                                                                 \
        i = i < 0 ? 0 : (i > res - 2 ? res - 2 : i);                                            \
        *b = i;                                                                                 \
        *f = x - (T)i;                                                                          \
    }                                                                                           \
                                                                                                \
    int nerf_vm_products_##SUFFIX(const T *coords, const T *planes, const T *lines, T *out,     \
                                  int64_t n, int64_t res, int channels, int summed,            \
                                  int threads)                                                  \
    {                                                                                           \
        if (n < 0 || res < 2 || channels < 1 || threads < 1)                                    \
            return -1;                                                                          \
        const int64_t C = channels;                                                             \
        PARALLEL(threads)                                                                       \
        {                                                                                       \
            int64_t lo, hi;                                                                     \
            int t;                                                                              \
            thread_rows(n, &lo, &hi, &t);                                                       \
            for (int64_t i = lo; i < hi; ++i) {                                                 \
                int64_t b[3];                                                                   \
                T f[3], total = (T)0;                                                           \
                for (int a = 0; a < 3; ++a)                                                     \
                    vm_cell_##SUFFIX(coords[3 * i + a], res, &b[a], &f[a]);                     \
                for (int p = 0; p < 3; ++p) {                                                   \
                    int ia = VM_FIRST[p], ib = VM_SECOND[p], ic = VM_ALONG[p];                  \
                    T fa = f[ia], fb = f[ib], fc = f[ic];                                       \
                    T w00 = ((T)1 - fa) * ((T)1 - fb), w01 = ((T)1 - fa) * fb;                  \
                    T w10 = fa * ((T)1 - fb), w11 = fa * fb;                                    \
                    const T *p00 = planes + (p * res * res + b[ia] * res + b[ib]) * C;          \
                    const T *p01 = p00 + C, *p10 = p00 + res * C, *p11 = p10 + C;               \
                    const T *l0 = lines + (p * res + b[ic]) * C, *l1 = l0 + C;                  \
                    if (summed) {                                                               \
                        T acc = (T)0;                                                           \
                        _Pragma("omp simd reduction(+ : acc)") for (int64_t c = 0; c < C; ++c)  \
                            acc += (w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c]) *\
                                   (((T)1 - fc) * l0[c] + fc * l1[c]);                          \
                        total += acc;                                                           \
                    } else {                                                                    \
                        T *o = out + (i * 3 + p) * C;                                           \
                        _Pragma("omp simd") for (int64_t c = 0; c < C; ++c) o[c] =              \
                            (w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c]) *       \
                            (((T)1 - fc) * l0[c] + fc * l1[c]);                                 \
                    }                                                                           \
                }                                                                               \
                if (summed)                                                                     \
                    out[i] = total;                                                             \
            }                                                                                   \
        }                                                                                       \
        return 0;                                                                               \
    }                                                                                           \
                                                                                                \
    int nerf_vm_products_backward_##SUFFIX(                                                     \
        const T *coords, const T *planes, const T *lines, const T *grad_out, T *grad_planes,    \
        T *grad_lines, uint8_t *touched_planes, uint8_t *touched_lines, int64_t n, int64_t res, \
        int channels, int summed, int threads)                                                  \
    {                                                                                           \
        if (n < 0 || res < 2 || channels < 1 || threads < 1)                                    \
            return -1;                                                                          \
        const int64_t C = channels;                                                             \
        const int chunks = threads < channels ? threads : channels;                             \
        PARALLEL(threads)                                                                       \
        {                                                                                       \
            int t, nt;                                                                          \
            thread_index(&t, &nt);                                                              \
            for (int task = t; task < 3 * chunks; task += nt) {                                 \
                int p = task / chunks, k = task % chunks;                                       \
                int64_t c0 = C * k / chunks, c1 = C * (k + 1) / chunks;                         \
                int ia = VM_FIRST[p], ib = VM_SECOND[p], ic = VM_ALONG[p];                      \
                for (int64_t i = 0; i < n; ++i) {                                               \
                    int64_t ba, bb, bc;                                                         \
                    T fa, fb, fc;                                                               \
                    vm_cell_##SUFFIX(coords[3 * i + ia], res, &ba, &fa);                        \
                    vm_cell_##SUFFIX(coords[3 * i + ib], res, &bb, &fb);                        \
                    vm_cell_##SUFFIX(coords[3 * i + ic], res, &bc, &fc);                        \
                    T w00 = ((T)1 - fa) * ((T)1 - fb), w01 = ((T)1 - fa) * fb;                  \
                    T w10 = fa * ((T)1 - fb), w11 = fa * fb, v0 = (T)1 - fc, v1 = fc;           \
                    int64_t r00 = p * res * res + ba * res + bb, l = p * res + bc;              \
                    const T *p00 = planes + r00 * C, *p01 = p00 + C;                            \
                    const T *p10 = p00 + res * C, *p11 = p10 + C;                               \
                    const T *l0 = lines + l * C, *l1 = l0 + C;                                  \
                    T *g00 = grad_planes + r00 * C, *g01 = g00 + C;                             \
                    T *g10 = g00 + res * C, *g11 = g10 + C;                                     \
                    T *h0 = grad_lines + l * C, *h1 = h0 + C;                                   \
                    const T *g = summed ? NULL : grad_out + (i * 3 + p) * C;                    \
                    T gs = summed ? grad_out[i] : (T)0;                                         \
                    for (int64_t c = c0; c < c1; ++c) {                                         \
                        T gc = summed ? gs : g[c];                                              \
                        T pv = w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c];       \
                        T lv = v0 * l0[c] + v1 * l1[c];                                         \
                        T gp = gc * lv, gl = gc * pv;                                           \
                        g00[c] += w00 * gp;                                                     \
                        g01[c] += w01 * gp;                                                     \
                        g10[c] += w10 * gp;                                                     \
                        g11[c] += w11 * gp;                                                     \
                        h0[c] += v0 * gl;                                                       \
                        h1[c] += v1 * gl;                                                       \
                    }                                                                           \
                    if (k == 0 && touched_planes) {                                             \
                        touched_planes[r00] = touched_planes[r00 + 1] = 1;                      \
                        touched_planes[r00 + res] = touched_planes[r00 + res + 1] = 1;          \
                    }                                                                           \
                    if (k == 0 && touched_lines)                                                \
                        touched_lines[l] = touched_lines[l + 1] = 1;                            \
                }                                                                               \
            }                                                                                   \
        }                                                                                       \
        return 0;                                                                               \
    }

VM_KERNELS(float, f32)
VM_KERNELS(double, f64)

/* ------------------------------------------------------------------------------------------
 * Row-sparse ("lazy") Adam, nerf/train/optim.py: for every row r with touched[r],
 *   g = grad_r + wd p_r,  m_r += (1 - b1) (g - m_r),  v_r = b2 v_r + (1 - b2) g^2,
 *   p_r -= step m_r / (sqrt(v_r / bias2) + eps),  grad_r = 0,  touched[r] = 0,
 * where hyper = {step = lr / bias1, b1, b2, eps, bias2, wd}. Other rows are not read past their
 * mark: one streaming pass, whatever the share of rows touched.
 * ------------------------------------------------------------------------------------------ */
int nerf_row_sparse_adam_f32(float *param, float *grad, float *m, float *v, uint8_t *touched,
                             int64_t rows, int64_t width, const float *hyper, int threads)
{
    if (rows < 0 || width < 1 || threads < 1)
        return -1;
    float step = hyper[0], b1 = hyper[1], b2 = hyper[2], eps = hyper[3], bias2 = hyper[4];
    float wd = hyper[5];
    PARALLEL(threads)
    {
        int64_t lo, hi;
        int t;
        thread_rows(rows, &lo, &hi, &t);
        for (int64_t r = lo; r < hi; ++r) {
            if (!touched[r])
                continue;
            touched[r] = 0;
            float *p_r = param + r * width, *g_r = grad + r * width;
            float *m_r = m + r * width, *v_r = v + r * width;
            for (int64_t c = 0; c < width; ++c) {
                float g = g_r[c] + wd * p_r[c];
                m_r[c] += (1.0f - b1) * (g - m_r[c]);
                v_r[c] = b2 * v_r[c] + (1.0f - b2) * g * g;
                /* -ffast-math takes sqrt(x) as x rsqrt(x): NaN at 0 and at denormals (flushed to
                   zero), which a zero or tiny gradient gives. From FLT_MIN up it is exact; the
                   root of FLT_MIN, 1e-19, is far below any eps Adam is run with. */
                float root = sqrtf(fmaxf(v_r[c] / bias2, FLT_MIN));
                p_r[c] -= step * m_r[c] / (root + eps);
                g_r[c] = 0.0f;
            }
        }
    }
    return 0;
}
