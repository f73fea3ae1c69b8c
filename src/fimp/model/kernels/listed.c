/* Listed attention (fimp.model.layers.listed_attention): forward and backward as plain loops.
 *
 * Row r attends to its k listed slots s. The key of slot (r, s) is ks[j] + kr[p] and its value
 * vs[j] + vr[p], with j = src_rows[r * k + s] (a row of the [S, 2C] table kv_src = [ks | vs]) and
 * p = pair[r * k + s] (a row of the [P, 2C] table kv_rel = [kr | vr]; pair NULL: p = r * k + s).
 * Logits per head h (d = C / H consecutive channels): scale * q_h . key_h (+ bias[r, s]); softmax
 * over the slots with keep[r, s] != 0; message = sum_s a_s value_s, channel c weighted by its head.
 *
 * The same maths as the blocked PyTorch version; here the keys and values of a slot are read
 * straight from the two tables and never stored, and every per-slot product stays in registers.
 * Serial on purpose: the backward adds into rows of kv_src / kv_rel shared by many slots.
 * The softmax runs over all heads of a slot at once (heads innermost, so the loops vectorize) with
 * float's exp from vexp.h (glibc's scalar expf was about a third of the forward: at C = 64 on the
 * 1-thread Zen 3 dev CPU, 19 200 rows x 10 slots, the forward of 3 layers measured 51 -> 36 ms).
 * The rows of the tables a slot reads (and, in the backward, adds into) are prefetched whole,
 * LISTED_AHEAD slots ahead: they are scattered over tables of several MB (backward 102 -> 94 ms).
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); double and float.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "softmax.h"
#include "vexp.h"

#ifndef LISTED_AHEAD
#define LISTED_AHEAD 2 /* 1, 2, 4, 6, 10 measured: 2 - 10 alike, 1 slower */
#endif
/* prefetch the n floats / doubles at p, one cache line (64 bytes) at a time */
#define LISTED_PREFETCH(p, n, rw)                                                                    \
    do {                                                                                             \
        const char *p_ = (const char *)(p);                                                          \
        for (int64_t o_ = 0; o_ < (int64_t)(n) * (int64_t)sizeof(*(p)); o_ += 64) __builtin_prefetch(p_ + o_, rw); \
    } while (0)

#define DEFINE_LISTED(T, SUF, EXP)                                                                   \
static inline __attribute__((always_inline)) int                                                   \
listed_forward_##SUF(const T *q, const T *kv_src, const T *kv_rel, const T *bias,                    \
                     const int64_t *src_rows, const int64_t *pair, const uint8_t *keep,              \
                     int64_t R, int64_t K, int64_t C, int64_t H, T scale, T *msg, T *att,            \
                     const int64_t d) {                                                              \
    const int64_t C2 = 2 * C;                                                                        \
    T *logit = (T *)malloc(sizeof(T) * (size_t)(K * H + 2 * H));                                     \
    if (!logit) return 1;                                                                            \
    T *mx = logit + K * H, *sum = mx + H;                                                            \
    for (int64_t r = 0; r < R; r++) {                                                                \
        const T *qr = q + r * C;                                                                     \
        for (int64_t s = 0; s < K; s++) {                                                            \
            const int64_t slot = r * K + s;                                                          \
            if (slot + LISTED_AHEAD < R * K) {                                                                  \
                LISTED_PREFETCH(kv_src + src_rows[slot + LISTED_AHEAD] * C2, C, 0);                                \
                LISTED_PREFETCH(kv_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2, C, 0);                \
            }                                                                                        \
            const T *ks = kv_src + src_rows[slot] * C2;                                              \
            const T *kr = kv_rel + (pair ? pair[slot] : slot) * C2;                                  \
            for (int64_t h = 0; h < H; h++) {                                                        \
                T acc = 0;                                                                           \
                for (int64_t t = h * d; t < (h + 1) * d; t++) acc += (ks[t] + kr[t]) * qr[t];        \
                logit[s * H + h] = acc * scale + (bias ? bias[slot] : (T)0);                         \
            }                                                                                        \
        }                                                                                            \
        T *ar = att + r * K * H;                                                                     \
        /* the softmax over the slots, all heads at once (heads innermost: the loops vectorize) */   \
        for (int64_t h = 0; h < H; h++) { mx[h] = -INFINITY; sum[h] = 0; }                           \
        for (int64_t s = 0; s < K; s++)                                                              \
            if (keep[r * K + s])                                                                     \
                for (int64_t h = 0; h < H; h++) mx[h] = logit[s * H + h] > mx[h] ? logit[s * H + h] : mx[h]; \
        for (int64_t s = 0; s < K; s++) {                                                            \
            if (!keep[r * K + s]) { for (int64_t h = 0; h < H; h++) ar[s * H + h] = 0; continue; }   \
            for (int64_t h = 0; h < H; h++) {                                                        \
                const T e = EXP(logit[s * H + h] - mx[h]);                                           \
                ar[s * H + h] = e;                                                                   \
                sum[h] += e;                                                                         \
            }                                                                                        \
        }                                                                                            \
        for (int64_t s = 0; s < K; s++)                                                              \
            for (int64_t h = 0; h < H; h++) ar[s * H + h] /= sum[h];                                 \
        T *mr = msg + r * C;                                                                         \
        for (int64_t c = 0; c < C; c++) mr[c] = 0;                                                   \
        for (int64_t s = 0; s < K; s++) {                                                            \
            const int64_t slot = r * K + s;                                                          \
            if (slot + LISTED_AHEAD < R * K) {                                                                  \
                LISTED_PREFETCH(kv_src + src_rows[slot + LISTED_AHEAD] * C2 + C, C, 0);                            \
                LISTED_PREFETCH(kv_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2 + C, C, 0);            \
            }                                                                                        \
            if (!keep[slot]) continue;                                                               \
            const T *vs = kv_src + src_rows[slot] * C2 + C;                                          \
            const T *vr = kv_rel + (pair ? pair[slot] : slot) * C2 + C;                              \
            for (int64_t h = 0; h < H; h++) {                                                        \
                const T a = ar[s * H + h];                                                           \
                for (int64_t t = h * d; t < (h + 1) * d; t++) mr[t] += a * (vs[t] + vr[t]);          \
            }                                                                                        \
        }                                                                                            \
    }                                                                                                \
    free(logit);                                                                                     \
    return 0;                                                                                        \
}                                                                                                    \
                                                                                                     \
static inline __attribute__((always_inline)) int                                                   \
listed_backward_##SUF(const T *g, const T *q, const T *kv_src, const T *kv_rel,                      \
                      const int64_t *src_rows, const int64_t *pair, const uint8_t *keep,             \
                      const T *att, int64_t R, int64_t K, int64_t C, int64_t H, T scale,             \
                      T *d_q, T *d_src, T *d_rel, T *d_bias, const int64_t d) {                      \
    const int64_t C2 = 2 * C;                                                                        \
    T *dl = (T *)malloc(sizeof(T) * (size_t)(K * H));                                                \
    if (!dl) return 1;                                                                               \
    for (int64_t r = 0; r < R; r++) {                                                                \
        const T *gr = g + r * C, *qr = q + r * C, *ar = att + r * K * H;                             \
        /* d_att[s, h] = value_s,h . g_h, and the values' gradients a[s, h] * g */                   \
        for (int64_t s = 0; s < K; s++) {                                                            \
            const int64_t slot = r * K + s;                                                          \
            if (slot + LISTED_AHEAD < R * K) {                                                                  \
                LISTED_PREFETCH(d_src + src_rows[slot + LISTED_AHEAD] * C2 + C, C, 1);                          \
                LISTED_PREFETCH(d_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2 + C, C, 1);          \
                LISTED_PREFETCH(kv_src + src_rows[slot + LISTED_AHEAD] * C2 + C, C, 0);                         \
                LISTED_PREFETCH(kv_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2 + C, C, 0);         \
            }                                                                                        \
            if (!keep[slot]) { for (int64_t h = 0; h < H; h++) dl[s * H + h] = 0; continue; }        \
            const int64_t j = src_rows[slot], p = pair ? pair[slot] : slot;                          \
            const T *vs = kv_src + j * C2 + C, *vr = kv_rel + p * C2 + C;                            \
            T *dvs = d_src + j * C2 + C, *dvr = d_rel + p * C2 + C;                                  \
            for (int64_t h = 0; h < H; h++) {                                                        \
                const T a = ar[s * H + h];                                                           \
                T acc = 0;                                                                           \
                for (int64_t t = h * d; t < (h + 1) * d; t++) {                                      \
                    acc += (vs[t] + vr[t]) * gr[t];                                                  \
                    const T dv = a * gr[t];                                                          \
                    dvs[t] += dv;                                                                    \
                    dvr[t] += dv;                                                                    \
                }                                                                                    \
                dl[s * H + h] = acc;                                                                 \
            }                                                                                        \
        }                                                                                            \
        /* softmax backward per head: dlogit = a * (d_att - sum_s a * d_att) */                      \
        fimp_softmax_backward_##SUF(ar, dl, K, H, (T)1);                                             \
        T *dqr = d_q + r * C;                                                                        \
        for (int64_t c = 0; c < C; c++) dqr[c] = 0;                                                  \
        for (int64_t s = 0; s < K; s++) {                                                            \
            const int64_t slot = r * K + s;                                                          \
            if (d_bias) {                                                                            \
                T acc = 0;                                                                           \
                for (int64_t h = 0; h < H; h++) acc += dl[s * H + h];                                \
                d_bias[slot] = acc;                                                                  \
            }                                                                                        \
            if (slot + LISTED_AHEAD < R * K) {                                                                  \
                LISTED_PREFETCH(d_src + src_rows[slot + LISTED_AHEAD] * C2, C, 1);                              \
                LISTED_PREFETCH(d_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2, C, 1);              \
                LISTED_PREFETCH(kv_src + src_rows[slot + LISTED_AHEAD] * C2, C, 0);                             \
                LISTED_PREFETCH(kv_rel + (pair ? pair[slot + LISTED_AHEAD] : slot + LISTED_AHEAD) * C2, C, 0);             \
            }                                                                                        \
            if (!keep[slot]) continue;                                                               \
            const int64_t j = src_rows[slot], p = pair ? pair[slot] : slot;                          \
            const T *ks = kv_src + j * C2, *kr = kv_rel + p * C2;                                    \
            T *dks = d_src + j * C2, *dkr = d_rel + p * C2;                                          \
            for (int64_t h = 0; h < H; h++) {                                                        \
                const T dc = dl[s * H + h] * scale;                                                  \
                for (int64_t t = h * d; t < (h + 1) * d; t++) {                                      \
                    dqr[t] += (ks[t] + kr[t]) * dc;                                                  \
                    const T dk = dc * qr[t];                                                         \
                    dks[t] += dk;                                                                    \
                    dkr[t] += dk;                                                                    \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
    }                                                                                                \
    free(dl);                                                                                        \
    return 0;                                                                                        \
}                                                                                                    \
                                                                                                     \
/* the head width as a constant for the common widths, so the per-head loops unroll / vectorize */   \
int fimp_listed_forward_##SUF(const T *q, const T *kv_src, const T *kv_rel, const T *bias,          \
                              const int64_t *src_rows, const int64_t *pair, const uint8_t *keep,     \
                              int64_t R, int64_t K, int64_t C, int64_t H, T scale, T *msg, T *att) { \
    switch (C / H) {                                                                                 \
    case 4: return listed_forward_##SUF(q, kv_src, kv_rel, bias, src_rows, pair, keep, R, K, C, H,  \
                                        scale, msg, att, 4);                                         \
    case 8: return listed_forward_##SUF(q, kv_src, kv_rel, bias, src_rows, pair, keep, R, K, C, H,  \
                                        scale, msg, att, 8);                                         \
    case 16: return listed_forward_##SUF(q, kv_src, kv_rel, bias, src_rows, pair, keep, R, K, C, H, \
                                         scale, msg, att, 16);                                       \
    default: return listed_forward_##SUF(q, kv_src, kv_rel, bias, src_rows, pair, keep, R, K, C, H, \
                                         scale, msg, att, C / H);                                    \
    }                                                                                                \
}                                                                                                    \
                                                                                                     \
/* d_src and d_rel must be zero-filled by the caller (gradients are added into them) */              \
int fimp_listed_backward_##SUF(const T *g, const T *q, const T *kv_src, const T *kv_rel,            \
                               const int64_t *src_rows, const int64_t *pair, const uint8_t *keep,    \
                               const T *att, int64_t R, int64_t K, int64_t C, int64_t H, T scale,    \
                               T *d_q, T *d_src, T *d_rel, T *d_bias) {                              \
    switch (C / H) {                                                                                 \
    case 4: return listed_backward_##SUF(g, q, kv_src, kv_rel, src_rows, pair, keep, att, R, K, C,  \
                                         H, scale, d_q, d_src, d_rel, d_bias, 4);                    \
    case 8: return listed_backward_##SUF(g, q, kv_src, kv_rel, src_rows, pair, keep, att, R, K, C,  \
                                         H, scale, d_q, d_src, d_rel, d_bias, 8);                    \
    case 16: return listed_backward_##SUF(g, q, kv_src, kv_rel, src_rows, pair, keep, att, R, K, C, \
                                          H, scale, d_q, d_src, d_rel, d_bias, 16);                  \
    default: return listed_backward_##SUF(g, q, kv_src, kv_rel, src_rows, pair, keep, att, R, K, C, \
                                          H, scale, d_q, d_src, d_rel, d_bias, C / H);               \
    }                                                                                                \
}

DEFINE_LISTED(float, f32, fimp_expf)
DEFINE_LISTED(double, f64, exp)
