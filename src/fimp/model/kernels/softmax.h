/* The softmax backward shared by the attention kernels (listed.c, short.c).
 *
 * For one query's weights a [n, H] (n keys, H heads innermost) and the gradients of those weights
 * dl [n, H], overwrites dl with the gradients of the logits times ``scale``:
 * dlogit[s, h] = a[s, h] (dl[s, h] - sum_s' a[s', h] dl[s', h]) scale. A key with weight 0 (masked)
 * gets 0.
 */
#ifndef FIMP_SOFTMAX_H
#define FIMP_SOFTMAX_H
#include <stdint.h>

#define FIMP_DEFINE_SOFTMAX_BACKWARD(T, SUF)                                                         \
static inline __attribute__((always_inline)) void                                                  \
fimp_softmax_backward_##SUF(const T *a, T *dl, int64_t n, int64_t H, T scale) {                      \
    for (int64_t h = 0; h < H; h++) {                                                                \
        T dot = 0;                                                                                   \
        for (int64_t s = 0; s < n; s++) dot += a[s * H + h] * dl[s * H + h];                         \
        for (int64_t s = 0; s < n; s++) dl[s * H + h] = a[s * H + h] * (dl[s * H + h] - dot) * scale; \
    }                                                                                                \
}

FIMP_DEFINE_SOFTMAX_BACKWARD(float, f32)
FIMP_DEFINE_SOFTMAX_BACKWARD(double, f64)

#endif
