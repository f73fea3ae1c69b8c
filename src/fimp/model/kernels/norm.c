/* LayerNorm over the last dimension (fimp.model.layers.LayerNorm): forward and backward.
 *
 * x [R, C] rows; y = (x - mean) * rstd * w + b with mean and the biased variance of each row,
 * rstd = 1 / sqrt(var + eps); with relu set, y = max(0, that) (the ReLU of fimp.model.layers.MLP
 * fused in: the backward then takes the forward's y and cuts the gradient where y <= 0, as
 * PyTorch's threshold_backward does, so no separate ReLU pass runs either way). PyTorch's CPU
 * kernel spends about 150 cycles on a row of 32; here a row's sums run as vector partial sums (the
 * compiler may reassociate them: the only place in the kernels where it may, hence NORM_SUMS; the
 * rounding differs from a sequential sum by a few ulp) and the products along the row in whole
 * vectors. The backward takes the forward's mean and rstd, and adds its rows' weight and bias
 * gradients into dw, db (one partial per call: the caller sums the calls').
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); float and double
 * (norm_body.h, included once per type).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__clang__)
#define NORM_SUMS
#define NORM_SUMS_BODY _Pragma("clang fp reassociate(on)")
#elif defined(__GNUC__)
#define NORM_SUMS __attribute__((optimize("associative-math", "no-signed-zeros")))
#define NORM_SUMS_BODY
#else
#define NORM_SUMS
#define NORM_SUMS_BODY
#endif

#define T float
#define SUF(name) name##_f32
#define SQRT sqrtf
#include "norm_body.h"
#undef T
#undef SUF
#undef SQRT

#define T double
#define SUF(name) name##_f64
#define SQRT sqrt
#include "norm_body.h"
#undef T
#undef SUF
#undef SQRT
