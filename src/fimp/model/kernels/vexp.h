/* exp for the softmax loops of the kernels: float as a polynomial the compiler vectorizes.
 *
 * glibc's expf is a scalar call of about 15 cycles, and the softmax of every row calls it once
 * per slot and head (millions of times per training step), which measured as the largest part
 * of the attention kernels' forward. fimp_expf is Cephes' expf (Moshier): x = n ln 2 + r with
 * |r| <= ln 2 / 2 (ln 2 in two parts, so r is exact), e^r by a degree-7 polynomial, 2^n by
 * writing the exponent bits; relative error below 2e-7 (about 1 ulp). Inputs below -87 (the
 * smallest normal float is e^-87.3) give 0, NaN gives NaN. Double keeps libm's exp.
 */
#ifndef FIMP_VEXP_H
#define FIMP_VEXP_H
#include <math.h>
#include <stdint.h>

/* The core of fimp_expf for xc in [-87, 88], on a float or a GCC / Clang float vector type T (steps.c
 * uses it on whole vectors): n = round(xc / ln 2) by the 1.5 * 2^23 trick (no call to rintf, which
 * blocks vectorizing), r = xc - n ln 2 (ln 2 in two parts, so r is exact), p = e^r by the polynomial. */
#define FIMP_EXPF_CORE(T, xc, n, p)                                                                  \
    do {                                                                                             \
        n = ((xc) * 1.44269504088896341f + 12582912.0f) - 12582912.0f;                               \
        T r_ = (xc) - n * 0.693359375f;                                                              \
        r_ = r_ - n * -2.12194440e-4f;                                                               \
        p = (T){0} + 1.9875691500e-4f;                                                               \
        p = p * r_ + 1.3981999507e-3f;                                                               \
        p = p * r_ + 8.3334519073e-3f;                                                               \
        p = p * r_ + 4.1665795894e-2f;                                                               \
        p = p * r_ + 1.6666665459e-1f;                                                               \
        p = p * r_ + 5.0000001201e-1f;                                                               \
        p = p * (r_ * r_) + r_ + 1.0f;                                                               \
    } while (0)

static inline __attribute__((always_inline)) float fimp_expf(float x) {
    const float xc = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    float n, p;
    FIMP_EXPF_CORE(float, xc, n, p);
    const int32_t bits = ((int32_t)n + 127) << 23;
    float two_n;
    __builtin_memcpy(&two_n, &bits, sizeof two_n);
    return x < -87.0f ? 0.0f : p * two_n;
}

#endif
