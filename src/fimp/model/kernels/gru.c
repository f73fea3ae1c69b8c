/* GRU step gates (fimp.model.future.zone_gru under autograd): forward and backward of one step.
 *
 * PyTorch's GRU cell, gates in the order r, z, n: with the input projection gi = W_ih x + b_ih and
 * the hidden one gh = W_hh h + b_hh (both [3C] per row, computed by matmuls outside),
 *   r = sigmoid(gi_r + gh_r), z = sigmoid(gi_z + gh_z), n = tanh(gi_n + r * gh_n),
 *   h' = n + z (h - n).
 * The forward stores [r | z | n | gh_n] (4C per row) for the backward, which turns the gradient
 * of h' (plus the carry from the later steps) into the gradients of the pre-activations: dgh
 * (for W_hh, b_hh and the carry through h, by matmuls outside), dgi (added over the steps that
 * share one input), and the direct part z dh' of the carry, written over the carry in place.
 * One pass per row instead of the dozen elementwise ops (and their autograd nodes) of the
 * PyTorch loop. Float uses the exp of vexp.h; double libm's exp / tanh (the plain scalar loops).
 *
 * Float runs on explicit vectors of GRU_LANES floats (the columns past the last whole vector by
 * the scalar code): the same operations in the same order as the scalar code, so the same values,
 * bit for bit. GCC's own vectorization of the plain loop (taken at run time, its alias checks pass)
 * ran at about 4.7 ns per element with the rows in cache (some 15 cycles for 2 sigmoids and a
 * tanh on a 2-core Zen 3): each exp is a chain of about 30 dependent operations (some 60 cycles of
 * latency), and the three of a column, n waiting on r, a chain of about 150 per vector of columns,
 * of which the core's out-of-order window holds too few to keep its pipes busy. It also stalled on
 * memory: with the window full of those chains, the loads of the next rows (the strided gi and h
 * rows) started late. So the vector forward runs each row in passes that are each a loop of short
 * chains (the exps of r and z, their divisions, the exp of n, then n and h'), clamps the exp's
 * input by vmaxps / vminps on AVX (2 operations instead of 2 compares and 2 blends, same values),
 * and both directions prefetch the rows GRU_AHEAD ahead.
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); double and float.
 */
#include <math.h>
#include <stdint.h>

#if defined(__AVX__)
#include <immintrin.h>
#endif

#include "vexp.h"

static inline __attribute__((always_inline)) float sigmoid_f32(float x) { return 1.0f / (1.0f + fimp_expf(-x)); }
/* 1 - 2 / (1 + e^2x): e^2x saturates to 0 / inf-like at both ends, so the result does at -1 / 1 */
static inline __attribute__((always_inline)) float tanh_f32(float x) { return 1.0f - 2.0f / (1.0f + fimp_expf(2.0f * x)); }
static inline __attribute__((always_inline)) double sigmoid_f64(double x) { return 1.0 / (1.0 + exp(-x)); }
static inline __attribute__((always_inline)) double tanh_f64(double x) { return tanh(x); }

/* the scalar gates of columns [c0, C) of one row (double: all of them; float: the columns past
 * the last whole vector) */
#define DEFINE_GRU_COLUMNS(T, SUF)                                                                  \
static inline __attribute__((always_inline)) void gru_forward_columns_##SUF(                       \
        const T *restrict a, const T *restrict b, const T *restrict p, int64_t c0, int64_t C,       \
        T *restrict o, T *restrict sv) {                                                            \
    for (int64_t c = c0; c < C; c++) {                                                              \
        const T rg = sigmoid_##SUF(a[c] + b[c]);                                                    \
        const T zg = sigmoid_##SUF(a[C + c] + b[C + c]);                                            \
        const T hn = b[2 * C + c];                                                                  \
        const T n = tanh_##SUF(a[2 * C + c] + rg * hn);                                             \
        o[c] = n + zg * (p[c] - n);                                                                 \
        sv[c] = rg;                                                                                 \
        sv[C + c] = zg;                                                                             \
        sv[2 * C + c] = n;                                                                          \
        sv[3 * C + c] = hn;                                                                         \
    }                                                                                               \
}                                                                                                   \
                                                                                                    \
static inline __attribute__((always_inline)) void gru_backward_columns_##SUF(                      \
        const T *restrict g, T *restrict cr, const T *restrict sv, const T *restrict p, int64_t c0, \
        int64_t C, T *restrict dh3, T *restrict di, int64_t add) {                                  \
    for (int64_t c = c0; c < C; c++) {                                                              \
        const T dh = g[c] + cr[c];                                                                  \
        const T rg = sv[c], zg = sv[C + c], n = sv[2 * C + c], hn = sv[3 * C + c];                  \
        const T dan = dh * (1 - zg) * (1 - n * n);                                                  \
        const T dar = dan * hn * rg * (1 - rg);                                                     \
        const T daz = dh * (p[c] - n) * zg * (1 - zg);                                              \
        cr[c] = dh * zg;                                                                            \
        dh3[c] = dar;                                                                               \
        dh3[C + c] = daz;                                                                           \
        dh3[2 * C + c] = dan * rg;                                                                  \
        if (add) {                                                                                  \
            di[c] += dar;                                                                           \
            di[C + c] += daz;                                                                       \
            di[2 * C + c] += dan;                                                                   \
        } else {                                                                                    \
            di[c] = dar;                                                                            \
            di[C + c] = daz;                                                                        \
            di[2 * C + c] = dan;                                                                    \
        }                                                                                           \
    }                                                                                               \
}

DEFINE_GRU_COLUMNS(float, f32)
DEFINE_GRU_COLUMNS(double, f64)

/* double: the scalar loops */
int fimp_gru_forward_f64(const double *restrict gi, int64_t gi_stride, const double *restrict gh,
                         const double *restrict hp, int64_t hp_stride, int64_t R, int64_t C,
                         double *restrict h, int64_t h_stride, double *restrict save) {
    for (int64_t r = 0; r < R; r++)
        gru_forward_columns_f64(gi + r * gi_stride, gh + r * 3 * C, hp + r * hp_stride, 0, C, h + r * h_stride,
                                save + r * 4 * C);
    return 0;
}

/* dh' = go + carry; carry <- z dh'; dgh = [da_r | da_z | dgh_n]; dgi (+)= [da_r | da_z | da_n] */
int fimp_gru_backward_f64(const double *restrict go, int64_t go_stride, double *restrict carry,
                          const double *restrict save, const double *restrict hp, int64_t hp_stride,
                          int64_t R, int64_t C, double *restrict dgh, double *restrict dgi,
                          int64_t dgi_stride, int64_t add) {
    for (int64_t r = 0; r < R; r++)
        gru_backward_columns_f64(go + r * go_stride, carry + r * C, save + r * 4 * C, hp + r * hp_stride, 0, C,
                                 dgh + r * 3 * C, dgi + r * dgi_stride, add);
    return 0;
}

/* ---- float: explicit vectors ---- */

/* 8 lanes (one AVX register) with AVX, else 4 (SSE, NEON). Wider GCC vectors than the machine's
 * are split, but GCC 12 turns their float compares into one scalar compare per lane. */
#if defined(__AVX__)
#define GRU_LANES 8
#else
#define GRU_LANES 4
#endif
/* columns per pass of the vector forward: a bound on its loops (which GCC then unrolls; about 10%
 * faster than passes over a whole row of any width) */
#define GRU_BLOCK 64
/* rows prefetched ahead (forward: 1, 2 and 4 measured alike, 8 slower; backward: 2 best of 2, 4, 8) */
#define GRU_AHEAD 2

typedef float gru_vf __attribute__((vector_size(sizeof(float) * GRU_LANES)));
typedef int32_t gru_vi __attribute__((vector_size(sizeof(int32_t) * GRU_LANES)));
/* for loads and stores at any float's address */
typedef float gru_vfu __attribute__((vector_size(sizeof(float) * GRU_LANES), aligned(sizeof(float)), may_alias));

static inline __attribute__((always_inline)) gru_vf gru_ld(const float *p) { return *(const gru_vfu *)p; }
static inline __attribute__((always_inline)) void gru_st(float *p, gru_vf v) { *(gru_vfu *)p = v; }

/* xc of fimp_expf: x < -87 ? -87 : (x > 88 ? 88 : x) */
static inline __attribute__((always_inline)) gru_vf gru_clamp(gru_vf x) {
    const gru_vf zero = {0};
#if defined(__AVX__)
    /* vmaxps(a, b) = a > b ? a : b and vminps(a, b) = a < b ? a : b (b where either is NaN), so
     * max(-87, x) = x < -87 ? -87 : x and min(88, y) = y > 88 ? 88 : y, a NaN x giving x */
    return (gru_vf)_mm256_min_ps((__m256)(zero + 88.0f), _mm256_max_ps((__m256)(zero - 87.0f), (__m256)x));
#else
    const gru_vi lo = x < -87.0f;
    x = (gru_vf)(((gru_vi)(zero - 87.0f) & lo) | ((gru_vi)x & ~lo));
    const gru_vi hi = x > 88.0f;
    return (gru_vf)(((gru_vi)(zero + 88.0f) & hi) | ((gru_vi)x & ~hi));
#endif
}

/* fimp_expf of vexp.h on a vector: its FIMP_EXPF_CORE, 2^n by the exponent bits, 0 below -87 */
static inline __attribute__((always_inline)) gru_vf gru_expf(gru_vf x) {
    const gru_vi low = x < -87.0f;
    const gru_vf xc = gru_clamp(x);
    gru_vf n, p;
    FIMP_EXPF_CORE(gru_vf, xc, n, p);
    const gru_vi bits = (__builtin_convertvector(n, gru_vi) + 127) << 23;
    return (gru_vf)((gru_vi)(p * (gru_vf)bits) & ~low);
}

/* columns [c0, c0 + w) of one row, w a multiple of GRU_LANES up to GRU_BLOCK (a bound the compiler
 * unrolls by), in passes that are each a loop of short chains, through the gates' places in save:
 * e^-(a + b) of r and z, then r and z, then e^2(a + r hn) of n, then n and h' */
static inline __attribute__((always_inline)) void gru_forward_block(const float *restrict a, const float *restrict b,
                                                                    const float *restrict p, int64_t w, int64_t C,
                                                                    float *restrict o, float *restrict sv) {
    for (int64_t c = 0; c < w; c += GRU_LANES) {
        gru_st(sv + c, gru_expf(-(gru_ld(a + c) + gru_ld(b + c))));
        gru_st(sv + C + c, gru_expf(-(gru_ld(a + C + c) + gru_ld(b + C + c))));
    }
    for (int64_t c = 0; c < w; c += GRU_LANES) {
        gru_st(sv + c, 1.0f / (1.0f + gru_ld(sv + c)));
        gru_st(sv + C + c, 1.0f / (1.0f + gru_ld(sv + C + c)));
    }
    for (int64_t c = 0; c < w; c += GRU_LANES) {
        const gru_vf hn = gru_ld(b + 2 * C + c);
        gru_st(sv + 3 * C + c, hn);
        gru_st(sv + 2 * C + c, gru_expf(2.0f * (gru_ld(a + 2 * C + c) + gru_ld(sv + c) * hn)));
    }
    for (int64_t c = 0; c < w; c += GRU_LANES) {
        const gru_vf n = 1.0f - 2.0f / (1.0f + gru_ld(sv + 2 * C + c));
        gru_st(o + c, n + gru_ld(sv + C + c) * (gru_ld(p + c) - n));
        gru_st(sv + 2 * C + c, n);
    }
}

static inline __attribute__((always_inline)) void gru_forward_rows_f32(const float *restrict gi, int64_t gi_stride,
                                                                       const float *restrict gh,
                                                                       const float *restrict hp, int64_t hp_stride,
                                                                       int64_t R, int64_t C, float *restrict h,
                                                                       int64_t h_stride, float *restrict save) {
    const int64_t cv = C - C % GRU_LANES;  /* the columns of whole vectors */
    for (int64_t r = 0; r < R; r++) {
        const float *restrict a = gi + r * gi_stride, *restrict b = gh + r * 3 * C;
        const float *restrict p = hp + r * hp_stride;
        float *restrict o = h + r * h_stride, *restrict sv = save + r * 4 * C;
        if (r + GRU_AHEAD < R) {
            for (int64_t c = 0; c < 3 * C; c += 16) {
                __builtin_prefetch(a + GRU_AHEAD * gi_stride + c);
                __builtin_prefetch(b + GRU_AHEAD * 3 * C + c);
            }
            for (int64_t c = 0; c < C; c += 16) {
                __builtin_prefetch(p + GRU_AHEAD * hp_stride + c);
                __builtin_prefetch(o + GRU_AHEAD * h_stride + c, 1);
            }
        }
        for (int64_t c0 = 0; c0 < cv; c0 += GRU_BLOCK)
            gru_forward_block(a + c0, b + c0, p + c0, cv - c0 < GRU_BLOCK ? cv - c0 : GRU_BLOCK, C, o + c0, sv + c0);
        gru_forward_columns_f32(a, b, p, cv, C, o, sv);
    }
}

int fimp_gru_forward_f32(const float *restrict gi, int64_t gi_stride, const float *restrict gh,
                         const float *restrict hp, int64_t hp_stride, int64_t R, int64_t C,
                         float *restrict h, int64_t h_stride, float *restrict save) {
    gru_forward_rows_f32(gi, gi_stride, gh, hp, hp_stride, R, C, h, h_stride, save);
    return 0;
}

/* dh' = go + carry; carry <- z dh'; dgh = [da_r | da_z | dgh_n]; dgi (+)= [da_r | da_z | da_n] */
static inline __attribute__((always_inline)) void gru_backward_rows_f32(const float *restrict go, int64_t go_stride,
                                                                        float *restrict carry,
                                                                        const float *restrict save,
                                                                        const float *restrict hp, int64_t hp_stride,
                                                                        int64_t R, int64_t C, float *restrict dgh,
                                                                        float *restrict dgi, int64_t dgi_stride,
                                                                        int add) {
    const int64_t cv = C - C % GRU_LANES;
    for (int64_t r = 0; r < R; r++) {
        const float *restrict g = go + r * go_stride, *restrict sv = save + r * 4 * C;
        const float *restrict p = hp + r * hp_stride;
        float *restrict cr = carry + r * C, *restrict dh3 = dgh + r * 3 * C, *restrict di = dgi + r * dgi_stride;
        if (r + GRU_AHEAD < R) {  /* a later row's inputs (its carry and dgh rows too: measured slower) */
            for (int64_t c = 0; c < C; c += 16) {
                __builtin_prefetch(g + GRU_AHEAD * go_stride + c);
                __builtin_prefetch(p + GRU_AHEAD * hp_stride + c);
            }
            for (int64_t c = 0; c < 4 * C; c += 16) __builtin_prefetch(sv + GRU_AHEAD * 4 * C + c);
            for (int64_t c = 0; c < 3 * C; c += 16) __builtin_prefetch(di + GRU_AHEAD * dgi_stride + c, 1);
        }
        for (int64_t c = 0; c < cv; c += GRU_LANES) {
            const gru_vf dh = gru_ld(g + c) + gru_ld(cr + c);
            const gru_vf rg = gru_ld(sv + c), zg = gru_ld(sv + C + c), n = gru_ld(sv + 2 * C + c);
            const gru_vf hn = gru_ld(sv + 3 * C + c);
            const gru_vf dan = dh * (1.0f - zg) * (1.0f - n * n);
            const gru_vf dar = dan * hn * rg * (1.0f - rg);
            const gru_vf daz = dh * (gru_ld(p + c) - n) * zg * (1.0f - zg);
            gru_st(cr + c, dh * zg);
            gru_st(dh3 + c, dar);
            gru_st(dh3 + C + c, daz);
            gru_st(dh3 + 2 * C + c, dan * rg);
            if (add) {
                gru_st(di + c, gru_ld(di + c) + dar);
                gru_st(di + C + c, gru_ld(di + C + c) + daz);
                gru_st(di + 2 * C + c, gru_ld(di + 2 * C + c) + dan);
            } else {
                gru_st(di + c, dar);
                gru_st(di + C + c, daz);
                gru_st(di + 2 * C + c, dan);
            }
        }
        gru_backward_columns_f32(g, cr, sv, p, cv, C, dh3, di, add);
    }
}

int fimp_gru_backward_f32(const float *restrict go, int64_t go_stride, float *restrict carry,
                          const float *restrict save, const float *restrict hp, int64_t hp_stride,
                          int64_t R, int64_t C, float *restrict dgh, float *restrict dgi,
                          int64_t dgi_stride, int64_t add) {
    /* one loop per value of add (not a test per vector) */
    if (add)
        gru_backward_rows_f32(go, go_stride, carry, save, hp, hp_stride, R, C, dgh, dgi, dgi_stride, 1);
    else
        gru_backward_rows_f32(go, go_stride, carry, save, hp, hp_stride, R, C, dgh, dgi, dgi_stride, 0);
    return 0;
}
