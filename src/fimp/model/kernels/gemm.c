/* Single-precision matrix product C = A B (+ bias) (then ReLU) for the CPU training step's linear
 * layers, on AVX2 + FMA (fimp.model.linear.kernel_product).
 *
 * Why: at the step's shapes (tens of thousands of rows, 64-256 features, one thread) MKL's sgemm
 * runs on AMD Zen 3 at about 40-60 GFLOP/s; this 6 x 16 register-tile kernel, which reads A where it
 * lies and packs only a B that is not row-contiguous (the small weight), at about 55-80.
 *
 * The tile and the blocked loops are in tile.h (shared with keys.c), which says the arguments; float
 * only (the products that use it are float32). Returns 0, or 1 where the panel buffer cannot be allocated.
 */
#define _POSIX_C_SOURCE 200112L
#include "tile.h"

int fimp_gemm_f32(int64_t m, int64_t n, int64_t k, const float *a, int64_t rsa, int64_t csa,
                  const float *b, int64_t rsb, int64_t csb, float *c, int64_t ldc, const float *bias, int64_t relu,
                  const float *keep, int64_t ldk, float *colsum)
{
    return product(m, n, k, a, rsa, csa, b, rsb, csb, c, ldc, bias, (int)relu, 0, NULL, keep, ldk, colsum);
}
