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
 * PyTorch loop. Float uses the vectorizable exp of vexp.h; double libm's exp / tanh.
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); double and float.
 */
#include <math.h>
#include <stdint.h>

#include "vexp.h"

static inline __attribute__((always_inline)) float sigmoid_f32(float x) { return 1.0f / (1.0f + fimp_expf(-x)); }
/* 1 - 2 / (1 + e^2x): e^2x saturates to 0 / inf-like at both ends, so the result does at -1 / 1 */
static inline __attribute__((always_inline)) float tanh_f32(float x) { return 1.0f - 2.0f / (1.0f + fimp_expf(2.0f * x)); }
static inline __attribute__((always_inline)) double sigmoid_f64(double x) { return 1.0 / (1.0 + exp(-x)); }
static inline __attribute__((always_inline)) double tanh_f64(double x) { return tanh(x); }

#define DEFINE_GRU(T, SUF)                                                                          \
int fimp_gru_forward_##SUF(const T *restrict gi, int64_t gi_stride, const T *restrict gh,           \
                           const T *restrict hp, int64_t hp_stride, int64_t R, int64_t C,           \
                           T *restrict h, int64_t h_stride, T *restrict save) {                     \
    for (int64_t r = 0; r < R; r++) {                                                               \
        const T *restrict a = gi + r * gi_stride, *restrict b = gh + r * 3 * C;                     \
        const T *restrict p = hp + r * hp_stride;                                                   \
        T *restrict o = h + r * h_stride, *restrict sv = save + r * 4 * C;                          \
        for (int64_t c = 0; c < C; c++) {                                                           \
            const T rg = sigmoid_##SUF(a[c] + b[c]);                                                \
            const T zg = sigmoid_##SUF(a[C + c] + b[C + c]);                                        \
            const T hn = b[2 * C + c];                                                              \
            const T n = tanh_##SUF(a[2 * C + c] + rg * hn);                                         \
            o[c] = n + zg * (p[c] - n);                                                             \
            sv[c] = rg;                                                                             \
            sv[C + c] = zg;                                                                         \
            sv[2 * C + c] = n;                                                                      \
            sv[3 * C + c] = hn;                                                                     \
        }                                                                                           \
    }                                                                                               \
    return 0;                                                                                       \
}                                                                                                   \
                                                                                                    \
/* dh' = go + carry; carry <- z dh'; dgh = [da_r | da_z | dgh_n]; dgi (+)= [da_r | da_z | da_n] */  \
int fimp_gru_backward_##SUF(const T *restrict go, int64_t go_stride, T *restrict carry,             \
                            const T *restrict save, const T *restrict hp, int64_t hp_stride,        \
                            int64_t R, int64_t C, T *restrict dgh, T *restrict dgi,                 \
                            int64_t dgi_stride, int64_t add) {                                      \
    for (int64_t r = 0; r < R; r++) {                                                               \
        const T *restrict g = go + r * go_stride, *restrict sv = save + r * 4 * C;                  \
        const T *restrict p = hp + r * hp_stride;                                                   \
        T *restrict cr = carry + r * C, *restrict dh3 = dgh + r * 3 * C, *restrict di = dgi + r * dgi_stride;\
        for (int64_t c = 0; c < C; c++) {                                                           \
            const T dh = g[c] + cr[c];                                                              \
            const T rg = sv[c], zg = sv[C + c], n = sv[2 * C + c], hn = sv[3 * C + c];              \
            const T dan = dh * (1 - zg) * (1 - n * n);                                              \
            const T dar = dan * hn * rg * (1 - rg);                                                 \
            const T daz = dh * (p[c] - n) * zg * (1 - zg);                                          \
            cr[c] = dh * zg;                                                                        \
            dh3[c] = dar;                                                                           \
            dh3[C + c] = daz;                                                                       \
            dh3[2 * C + c] = dan * rg;                                                              \
            if (add) {                                                                              \
                di[c] += dar;                                                                       \
                di[C + c] += daz;                                                                   \
                di[2 * C + c] += dan;                                                               \
            } else {                                                                                \
                di[c] = dar;                                                                        \
                di[C + c] = daz;                                                                    \
                di[2 * C + c] = dan;                                                                \
            }                                                                                       \
        }                                                                                           \
    }                                                                                               \
    return 0;                                                                                       \
}

DEFINE_GRU(float, f32)
DEFINE_GRU(double, f64)
