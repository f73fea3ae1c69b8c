/* Short unmasked self-attention (fimp.model.layers.short_attention): forward and backward.
 *
 * Every row r holds a sequence of S steps with fused projections qkv[r, i] = [q | k | v] (3C);
 * heads of d = C / H consecutive channels. logits[i, j, h] = scale * q_i,h . k_j,h, softmax over
 * the keys j, out[r, i] = sum_j a[i, j, h(c)] v_j. Rows are independent and each row's S x 3C
 * values fit in L1, so the loops read qkv once and keep every product in registers; only the
 * weights att [R, S, S, H] are stored for the backward. The softmax runs over all heads at once
 * with float's exp from vexp.h (glibc's scalar expf was a large part of the forward).
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); double and float.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "softmax.h"
#include "vexp.h"

#define DEFINE_SHORT(T, SUF, EXP)                                                                    \
static inline __attribute__((always_inline)) int                                                   \
short_forward_##SUF(const T *qkv, int64_t R, int64_t S, int64_t C, int64_t H, T scale, T *out,       \
                    T *att, const int64_t d) {                                                       \
    const int64_t C3 = 3 * C;                                                                        \
    T *mx = (T *)malloc(sizeof(T) * (size_t)(2 * H));                                                \
    if (!mx) return 1;                                                                               \
    T *sum = mx + H;                                                                                 \
    for (int64_t r = 0; r < R; r++) {                                                                \
        const T *x = qkv + r * S * C3;                                                               \
        T *ar = att + r * S * S * H, *o = out + r * S * C;                                           \
        for (int64_t i = 0; i < S; i++) {                                                            \
            const T *qi = x + i * C3;                                                                \
            T *ai = ar + i * S * H;                                                                  \
            for (int64_t j = 0; j < S; j++) {                                                        \
                const T *kj = x + j * C3 + C;                                                        \
                for (int64_t h = 0; h < H; h++) {                                                    \
                    T acc = 0;                                                                       \
                    for (int64_t t = h * d; t < (h + 1) * d; t++) acc += qi[t] * kj[t];              \
                    ai[j * H + h] = acc * scale;                                                     \
                }                                                                                    \
            }                                                                                        \
            /* the softmax over the keys, all heads at once (heads innermost: the loops vectorize) */ \
            for (int64_t h = 0; h < H; h++) { mx[h] = ai[h]; sum[h] = 0; }                           \
            for (int64_t j = 1; j < S; j++)                                                          \
                for (int64_t h = 0; h < H; h++) mx[h] = ai[j * H + h] > mx[h] ? ai[j * H + h] : mx[h]; \
            for (int64_t j = 0; j < S; j++)                                                          \
                for (int64_t h = 0; h < H; h++) {                                                    \
                    const T e = EXP(ai[j * H + h] - mx[h]);                                          \
                    ai[j * H + h] = e;                                                               \
                    sum[h] += e;                                                                     \
                }                                                                                    \
            for (int64_t j = 0; j < S; j++)                                                          \
                for (int64_t h = 0; h < H; h++) ai[j * H + h] /= sum[h];                             \
            T *oi = o + i * C;                                                                       \
            for (int64_t c = 0; c < C; c++) oi[c] = 0;                                               \
            for (int64_t j = 0; j < S; j++) {                                                        \
                const T *vj = x + j * C3 + 2 * C;                                                    \
                for (int64_t h = 0; h < H; h++) {                                                    \
                    const T a = ai[j * H + h];                                                       \
                    for (int64_t t = h * d; t < (h + 1) * d; t++) oi[t] += a * vj[t];                \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
    }                                                                                                \
    free(mx);                                                                                        \
    return 0;                                                                                        \
}                                                                                                    \
                                                                                                     \
static inline __attribute__((always_inline)) int                                                   \
short_backward_##SUF(const T *g, const T *qkv, const T *att, int64_t R, int64_t S, int64_t C,        \
                     int64_t H, T scale, T *d_qkv, const int64_t d) {                                \
    const int64_t C3 = 3 * C;                                                                        \
    T *dl = (T *)malloc(sizeof(T) * (size_t)(S * H));                                                \
    if (!dl) return 1;                                                                               \
    for (int64_t r = 0; r < R; r++) {                                                                \
        const T *x = qkv + r * S * C3, *gr = g + r * S * C, *ar = att + r * S * S * H;               \
        T *dx = d_qkv + r * S * C3;                                                                  \
        for (int64_t c = 0; c < S * C3; c++) dx[c] = 0;                                              \
        for (int64_t i = 0; i < S; i++) {                                                            \
            const T *gi = gr + i * C, *ai = ar + i * S * H, *qi = x + i * C3;                        \
            /* d_a[j, h] = g_i,h . v_j,h and d_v_j += a[i, j, h] g_i */                              \
            for (int64_t j = 0; j < S; j++) {                                                        \
                const T *vj = x + j * C3 + 2 * C;                                                    \
                T *dvj = dx + j * C3 + 2 * C;                                                        \
                for (int64_t h = 0; h < H; h++) {                                                    \
                    const T a = ai[j * H + h];                                                       \
                    T acc = 0;                                                                       \
                    for (int64_t t = h * d; t < (h + 1) * d; t++) { acc += gi[t] * vj[t]; dvj[t] += a * gi[t]; } \
                    dl[j * H + h] = acc;                                                             \
                }                                                                                    \
            }                                                                                        \
            fimp_softmax_backward_##SUF(ai, dl, S, H, scale); /* then the logits' scale */         \
            T *dqi = dx + i * C3;                                                                    \
            for (int64_t j = 0; j < S; j++) {                                                        \
                const T *kj = x + j * C3 + C;                                                        \
                T *dkj = dx + j * C3 + C;                                                            \
                for (int64_t h = 0; h < H; h++) {                                                    \
                    const T dc = dl[j * H + h];                                                      \
                    for (int64_t t = h * d; t < (h + 1) * d; t++) { dqi[t] += dc * kj[t]; dkj[t] += dc * qi[t]; } \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
    }                                                                                                \
    free(dl);                                                                                        \
    return 0;                                                                                        \
}                                                                                                    \
                                                                                                     \
int fimp_short_forward_##SUF(const T *qkv, int64_t R, int64_t S, int64_t C, int64_t H, T scale,     \
                             T *out, T *att) {                                                       \
    switch (C / H) {                                                                                 \
    case 4: return short_forward_##SUF(qkv, R, S, C, H, scale, out, att, 4);                         \
    case 8: return short_forward_##SUF(qkv, R, S, C, H, scale, out, att, 8);                         \
    case 16: return short_forward_##SUF(qkv, R, S, C, H, scale, out, att, 16);                       \
    default: return short_forward_##SUF(qkv, R, S, C, H, scale, out, att, C / H);                    \
    }                                                                                                \
}                                                                                                    \
                                                                                                     \
int fimp_short_backward_##SUF(const T *g, const T *qkv, const T *att, int64_t R, int64_t S,         \
                              int64_t C, int64_t H, T scale, T *d_qkv) {                             \
    switch (C / H) {                                                                                 \
    case 4: return short_backward_##SUF(g, qkv, att, R, S, C, H, scale, d_qkv, 4);                   \
    case 8: return short_backward_##SUF(g, qkv, att, R, S, C, H, scale, d_qkv, 8);                   \
    case 16: return short_backward_##SUF(g, qkv, att, R, S, C, H, scale, d_qkv, 16);                 \
    default: return short_backward_##SUF(g, qkv, att, R, S, C, H, scale, d_qkv, C / H);              \
    }                                                                                                \
}

DEFINE_SHORT(float, f32, fimp_expf)
DEFINE_SHORT(double, f64, exp)
