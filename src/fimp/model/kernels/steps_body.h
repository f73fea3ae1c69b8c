/* The body of steps.c for one float type T (IT: the signed integer of its width), with SUF(name)
 * naming its functions and VEXP its exp of a vector; included once per type by steps.c (which says
 * what it computes). VT holds one value of each of the L = STEPS_LANES rows of a group (GCC / Clang
 * vector extensions: every operation on it is whole-vector arithmetic on the L rows).
 */
#define L STEPS_LANES

/* rows r0 + u (u < n) of x[r, s, c] = base[r * row + s * step + c], s < S, into the lane tile
   tile[s * C + c] (lanes n .. L zero) */
static void SUF(steps_gather)(const T *base, int64_t row, int64_t step, int64_t n, int64_t S, int64_t C, VT *tile) {
    T *t = (T *)tile;
    for (int64_t s = 0; s < S; s++)
        for (int64_t c = 0; c < C; c++, t += L) {
            const T *x = base + s * step + c;
            for (int64_t u = 0; u < L; u++) t[u] = u < n ? x[u * row] : (T)0;
        }
}

/* the inverse of steps_gather for the n valid lanes */
static void SUF(steps_scatter)(const VT *tile, int64_t row, int64_t step, int64_t n, int64_t S, int64_t C, T *base) {
    const T *t = (const T *)tile;
    for (int64_t s = 0; s < S; s++)
        for (int64_t c = 0; c < C; c++, t += L) {
            T *x = base + s * step + c;
            for (int64_t u = 0; u < n; u++) x[u * row] = t[u];
        }
}

/* a where the mask m is set (all bits), else b */
static inline __attribute__((always_inline)) VT SUF(steps_sel)(VI m, VT a, VT b) {
    return (VT)(((VI)a & m) | ((VI)b & ~m));
}

/* the forward for d = C / H channels per head (a constant where inlined by the dispatcher below,
   so that a head's d accumulators stay in registers) */
static inline __attribute__((always_inline)) int
SUF(steps_forward)(const T *q, int64_t q_row, int64_t q_step, const T *k, const T *v, int64_t kv_row,
                   int64_t kv_step, const uint8_t *mask, int64_t R, int64_t Sq, int64_t S, int64_t C,
                   int64_t H, T scale, T *out, T *att, const int64_t d) {
    VT *buf = (VT *)malloc(sizeof(VT) * (size_t)(2 * Sq * C + 2 * S * C + S));
    if (!buf) return 1;
    VT *Q = buf, *O = Q + Sq * C, *K = O + Sq * C, *V = K + S * C, *mb = V + S * C;
    const VT zero = {0}, ninf = zero - (T)INFINITY;
    for (int64_t r0 = 0; r0 < R; r0 += L) {
        const int64_t n = R - r0 < L ? R - r0 : L;
        SUF(steps_gather)(q + r0 * q_row, q_row, q_step, n, Sq, C, Q);
        SUF(steps_gather)(k + r0 * kv_row, kv_row, kv_step, n, S, C, K);
        SUF(steps_gather)(v + r0 * kv_row, kv_row, kv_step, n, S, C, V);
        for (int64_t j = 0; j < S; j++)
            for (int64_t u = 0; u < L; u++)
                ((T *)mb)[j * L + u] = (mask && u < n && !mask[(r0 + u) * S + j]) ? (T)-INFINITY : (T)0;
        VT *ag = (VT *)(att + r0 * Sq * H * S);  /* this group's weights [Sq][H][S] of lanes */
        for (int64_t i = 0; i < Sq; i++)
            for (int64_t h = 0; h < H; h++) {
                VT *a = ag + (i * H + h) * S, mx = ninf, sm = zero;
                const VT *qi = Q + i * C + h * d;
                for (int64_t j = 0; j < S; j++) {
                    const VT *kj = K + j * C + h * d;
                    VT l = zero;
                    for (int64_t t = 0; t < d; t++) l += qi[t] * kj[t];
                    l = l * scale + mb[j];
                    a[j] = l;
                    mx = SUF(steps_sel)(l > mx, l, mx);
                }
                mx = SUF(steps_sel)(mx == ninf, zero, mx);  /* a row without keys: weights 0 below */
                for (int64_t j = 0; j < S; j++) {
                    const VT e = VEXP(a[j] - mx);
                    a[j] = e;
                    sm += e;
                }
                const VT inv = SUF(steps_sel)(sm > zero, (T)1 / sm, zero);
                VT acc[STEPS_MAX_D];
                for (int64_t t = 0; t < d; t++) acc[t] = zero;
                for (int64_t j = 0; j < S; j++) {
                    const VT w = a[j] * inv, *vj = V + j * C + h * d;
                    a[j] = w;
                    for (int64_t t = 0; t < d; t++) acc[t] += w * vj[t];
                }
                for (int64_t t = 0; t < d; t++) O[i * C + h * d + t] = acc[t];
            }
        SUF(steps_scatter)(O, Sq * C, C, n, Sq, C, out + r0 * Sq * C);
    }
    free(buf);
    return 0;
}

/* the backward for d = C / H channels per head (as steps_forward); g [R, Sq, C] contiguous;
   writes every element of d_q (the Sq query steps, q's strides) and of d_k, d_v (all S steps,
   kv's strides) */
static inline __attribute__((always_inline)) int
SUF(steps_backward)(const T *g, const T *q, int64_t q_row, int64_t q_step, const T *k, const T *v,
                    int64_t kv_row, int64_t kv_step, const T *att, int64_t R, int64_t Sq, int64_t S,
                    int64_t C, int64_t H, T scale, T *d_q, T *d_k, T *d_v, const int64_t d) {
    VT *buf = (VT *)malloc(sizeof(VT) * (size_t)(3 * Sq * C + 4 * S * C + S));
    if (!buf) return 1;
    VT *Q = buf, *G = Q + Sq * C, *dQ = G + Sq * C, *K = dQ + Sq * C, *V = K + S * C;
    VT *dK = V + S * C, *dV = dK + S * C, *dl = dV + S * C;
    const VT zero = {0};
    for (int64_t r0 = 0; r0 < R; r0 += L) {
        const int64_t n = R - r0 < L ? R - r0 : L;
        SUF(steps_gather)(q + r0 * q_row, q_row, q_step, n, Sq, C, Q);
        SUF(steps_gather)(g + r0 * Sq * C, Sq * C, C, n, Sq, C, G);
        SUF(steps_gather)(k + r0 * kv_row, kv_row, kv_step, n, S, C, K);
        SUF(steps_gather)(v + r0 * kv_row, kv_row, kv_step, n, S, C, V);
        for (int64_t x = 0; x < 2 * S * C; x++) dK[x] = zero;  /* dK and dV */
        const VT *ag = (const VT *)(att + r0 * Sq * H * S);
        for (int64_t i = 0; i < Sq; i++)
            for (int64_t h = 0; h < H; h++) {
                const VT *a = ag + (i * H + h) * S, *gi = G + i * C + h * d, *qi = Q + i * C + h * d;
                /* d_a[j] = g_i,h . v_j,h and d_v_j += a[j] g_i; the softmax's sum a . d_a */
                VT dot = zero;
                for (int64_t j = 0; j < S; j++) {
                    const VT *vj = V + j * C + h * d;
                    VT *dvj = dV + j * C + h * d, da = zero;
                    for (int64_t t = 0; t < d; t++) {
                        da += gi[t] * vj[t];
                        dvj[t] += a[j] * gi[t];
                    }
                    dl[j] = da;
                    dot += a[j] * da;
                }
                /* softmax backward (a masked key has weight 0 and gets 0), then the logits' scale;
                   d_q_i = sum_j dl[j] k_j, d_k_j += dl[j] q_i */
                VT acc[STEPS_MAX_D];
                for (int64_t t = 0; t < d; t++) acc[t] = zero;
                for (int64_t j = 0; j < S; j++) {
                    const VT dj = a[j] * (dl[j] - dot) * scale, *kj = K + j * C + h * d;
                    VT *dkj = dK + j * C + h * d;
                    for (int64_t t = 0; t < d; t++) {
                        acc[t] += dj * kj[t];
                        dkj[t] += dj * qi[t];
                    }
                }
                for (int64_t t = 0; t < d; t++) dQ[i * C + h * d + t] = acc[t];
            }
        SUF(steps_scatter)(dQ, q_row, q_step, n, Sq, C, d_q + r0 * q_row);
        SUF(steps_scatter)(dK, kv_row, kv_step, n, S, C, d_k + r0 * kv_row);
        SUF(steps_scatter)(dV, kv_row, kv_step, n, S, C, d_v + r0 * kv_row);
    }
    free(buf);
    return 0;
}

int SUF(fimp_steps_forward)(const T *q, int64_t q_row, int64_t q_step, const T *k, const T *v, int64_t kv_row,
                            int64_t kv_step, const uint8_t *mask, int64_t R, int64_t Sq, int64_t S, int64_t C,
                            int64_t H, T scale, T *out, T *att) {
    switch (C / H) {
    case 4: return SUF(steps_forward)(q, q_row, q_step, k, v, kv_row, kv_step, mask, R, Sq, S, C, H, scale, out, att, 4);
    case 8: return SUF(steps_forward)(q, q_row, q_step, k, v, kv_row, kv_step, mask, R, Sq, S, C, H, scale, out, att, 8);
    case 16: return SUF(steps_forward)(q, q_row, q_step, k, v, kv_row, kv_step, mask, R, Sq, S, C, H, scale, out, att, 16);
    default: return 2;  /* more than STEPS_MAX_D channels per head: the caller's fallback */
    }
}

int SUF(fimp_steps_backward)(const T *g, const T *q, int64_t q_row, int64_t q_step, const T *k, const T *v,
                             int64_t kv_row, int64_t kv_step, const T *att, int64_t R, int64_t Sq, int64_t S,
                             int64_t C, int64_t H, T scale, T *d_q, T *d_k, T *d_v) {
    switch (C / H) {
    case 4: return SUF(steps_backward)(g, q, q_row, q_step, k, v, kv_row, kv_step, att, R, Sq, S, C, H, scale, d_q, d_k, d_v, 4);
    case 8: return SUF(steps_backward)(g, q, q_row, q_step, k, v, kv_row, kv_step, att, R, Sq, S, C, H, scale, d_q, d_k, d_v, 8);
    case 16: return SUF(steps_backward)(g, q, q_row, q_step, k, v, kv_row, kv_step, att, R, Sq, S, C, H, scale, d_q, d_k, d_v, 16);
    default: return 2;  /* more than STEPS_MAX_D channels per head: the caller's fallback */
    }
}

#undef L
