/* Dropout (fimp.model.layers.Dropout): the keep-mask, the scaled output and the backward in one
 * pass each.
 *
 * Element i is kept when u_i >= threshold, u_i a uniform 32-bit integer: the two halves of the
 * SplitMix64 output number i / 2 of the stream seeded by ``seed`` (a counter-based stream, so any
 * split of the elements between threads gives the same mask) (Steele, Lea and Flood 2014;
 * the generator of java.util.SplittableRandom, which passes BigCrush). threshold =
 * round(p * 2^32), so the drop probability is p to within 2^-33. The caller draws ``seed`` from
 * PyTorch's generator, so torch.manual_seed makes the masks reproducible. With ``res`` the forward
 * adds the residual branch's input in the same pass (out = res + dropout(x): one pass less than the
 * dropout and the add; the same mask and values).
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); double and float.
 */
#include <stddef.h>
#include <stdint.h>

static inline uint64_t splitmix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

#define GAMMA 0x9E3779B97F4A7C15ULL

#define DEFINE_DROPOUT(T, SUF)                                                                       \
/* res NULL: out = dropout(x); else out = res + dropout(x) (the residual add in the same pass) */    \
static inline __attribute__((always_inline)) void dropout_rows_##SUF(                               \
        const T *x, const T *res, T *out, uint8_t *keep, int64_t n, uint64_t threshold, T scale,     \
        uint64_t seed, uint64_t word0, const int add) {                                              \
    /* elements 2 w and 2 w + 1 of the whole tensor use word w; this call starts at word0 */         \
    int64_t i = 0;                                                                                   \
    for (uint64_t w = word0 + 1; i + 1 < n; i += 2, w++) {                                           \
        const uint64_t r = splitmix64(seed + w * GAMMA);                                             \
        const uint8_t k0 = (r & 0xFFFFFFFFULL) >= threshold, k1 = (r >> 32) >= threshold;            \
        keep[i] = k0;                                                                                \
        keep[i + 1] = k1;                                                                            \
        const T o0 = x[i] * (k0 ? scale : (T)0), o1 = x[i + 1] * (k1 ? scale : (T)0); /* NaN stays NaN */ \
        out[i] = add ? res[i] + o0 : o0;                                                             \
        out[i + 1] = add ? res[i + 1] + o1 : o1;                                                     \
    }                                                                                                \
    if (i < n) {                                                                                     \
        const uint64_t r = splitmix64(seed + (word0 + (uint64_t)(i / 2) + 1) * GAMMA);               \
        keep[i] = (r & 0xFFFFFFFFULL) >= threshold;                                                  \
        const T o = x[i] * (keep[i] ? scale : (T)0);                                                 \
        out[i] = add ? res[i] + o : o;                                                               \
    }                                                                                                \
}                                                                                                    \
                                                                                                     \
int fimp_dropout_forward_##SUF(const T *x, const T *res, T *out, uint8_t *keep, int64_t n,          \
                                uint64_t threshold, T scale, uint64_t seed, uint64_t word0) {        \
    if (res)                                                                                         \
        dropout_rows_##SUF(x, res, out, keep, n, threshold, scale, seed, word0, 1);                  \
    else                                                                                             \
        dropout_rows_##SUF(x, NULL, out, keep, n, threshold, scale, seed, word0, 0);                 \
    return 0;                                                                                        \
}                                                                                                    \
                                                                                                     \
int fimp_dropout_backward_##SUF(const T *g, const uint8_t *keep, int64_t n, T scale, T *d_x) {     \
    for (int64_t i = 0; i < n; i++) d_x[i] = g[i] * (keep[i] ? scale : (T)0);                        \
    return 0;                                                                                        \
}

DEFINE_DROPOUT(float, f32)
DEFINE_DROPOUT(double, f64)
