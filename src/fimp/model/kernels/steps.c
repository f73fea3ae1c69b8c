/* Masked multi-head attention over short sequences (fimp.model.layers.step_attention): the motion
 * encoder's history steps. Forward and backward.
 *
 * Row r holds S key steps k[r, j], v[r, j] (C channels each) and Sq query steps q[r, i]; heads of
 * d = C / H consecutive channels. logits[i, h, j] = scale * q_i,h . k_j,h over the keys j with
 * mask[r, j] != 0 (all keys where mask is NULL), softmax over j, out[r, i] = sum_j a[i, h(c), j] v_j.
 * The inputs are addressed by strides (a fused [q | k | v] projection or separate tensors, no copy):
 * q[r, i, c] = q[r * q_row + i * q_step + c], k / v likewise with kv_row, kv_step.
 *
 * With d = 4 or 8 channels per head and 20 steps every dot product and softmax is too short to
 * vectorize, so the kernel runs STEPS_LANES rows at once, one per vector lane: their values are
 * gathered into lane-innermost tiles [step][channel][lane] and every loop body is then the same
 * arithmetic on STEPS_LANES independent rows (no horizontal sums, no shuffles). The weights are
 * stored for the backward in the same lane layout: att [R / STEPS_LANES (rounded up)][Sq][H][S][lane].
 * A row without any key gets zero output and weights (the model never builds one: the motion
 * encoder's token is always a key). A call's rows must start at a multiple of STEPS_LANES of the
 * whole tensor's (att is addressed per group of lanes; its rows are allocated rounded up to 16).
 * Compiled on first use by fimp.model.kernels (C99, no PyTorch headers); float and double
 * (steps_body.h, included once per type).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "vexp.h"


/* rows per vector group: one 512-bit vector of floats with AVX-512; two 256-bit ones would hold 16
 * rows without it, but then a head's d = 8 accumulators alone take all sixteen AVX2 registers and
 * spill (measured on the 1-thread Zen 3, C = 64, 640 rows x 21 steps: forward 18.4 -> 6.1 ms and
 * backward 21.6 -> 9.4 ms with 8 rows). The Python side cuts rows at multiples of 16 (both counts). */
#if defined(__AVX512F__)
#define STEPS_LANES 16
#else
#define STEPS_LANES 8
#endif
/* the most channels per head (C / H): 4, 8 and 16 are compiled, others return 2 */
#define STEPS_MAX_D 16

typedef float steps_vf __attribute__((vector_size(sizeof(float) * STEPS_LANES), aligned(sizeof(float))));
typedef int32_t steps_vi32 __attribute__((vector_size(sizeof(int32_t) * STEPS_LANES), aligned(sizeof(int32_t))));
typedef double steps_vd __attribute__((vector_size(sizeof(double) * STEPS_LANES), aligned(sizeof(double))));
typedef int64_t steps_vi64 __attribute__((vector_size(sizeof(int64_t) * STEPS_LANES), aligned(sizeof(int64_t))));

static inline __attribute__((always_inline)) steps_vf steps_self(steps_vi32 m, steps_vf a, steps_vf b) {
    return (steps_vf)(((steps_vi32)a & m) | ((steps_vi32)b & ~m));
}

/* fimp_expf of vexp.h on a whole vector (its FIMP_EXPF_CORE: the same steps and constants, so the same values) */
static inline __attribute__((always_inline)) steps_vf steps_vexpf(steps_vf x) {
    const steps_vf zero = {0};
    const steps_vi32 low = x < -87.0f;
    steps_vf xc = steps_self(low, zero - 87.0f, x);
    xc = steps_self(xc > 88.0f, zero + 88.0f, xc);
    steps_vf n, p;
    FIMP_EXPF_CORE(steps_vf, xc, n, p);
    const steps_vi32 bits = (__builtin_convertvector(n, steps_vi32) + 127) << 23;
    return steps_self(low, zero, p * (steps_vf)bits);
}

/* libm's exp per lane (double: the tests' precision, not the training path) */
static inline steps_vd steps_vexpd(steps_vd x) {
    for (int u = 0; u < STEPS_LANES; u++) x[u] = exp(x[u]);
    return x;
}

#define T float
#define VT steps_vf
#define VI steps_vi32
#define SUF(name) name##_f32
#define VEXP steps_vexpf
#include "steps_body.h"
#undef T
#undef VT
#undef VI
#undef SUF
#undef VEXP

#define T double
#define VT steps_vd
#define VI steps_vi64
#define SUF(name) name##_f64
#define VEXP steps_vexpd
#include "steps_body.h"
#undef T
#undef VT
#undef VI
#undef SUF
#undef VEXP
