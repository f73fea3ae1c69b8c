/* The body of norm.c for one float type T, with SUF(name) naming its functions; included once per
 * type by norm.c (which says what it computes).
 */

/* x [R, C] -> y [R, C] (with relu: max(0, LN(x)), NaN kept as torch.relu keeps it), mean, rstd [R] */
NORM_SUMS int SUF(fimp_norm_forward)(const T *restrict x, const T *restrict w, const T *restrict b, T eps,
                                     int64_t R, int64_t C, int64_t relu, T *restrict y, T *restrict mean,
                                     T *restrict rstd) {
    NORM_SUMS_BODY
    for (int64_t r = 0; r < R; r++) {
        const T *xr = x + r * C;
        T *yr = y + r * C;
        T s = 0, v = 0;
        for (int64_t c = 0; c < C; c++) s += xr[c];
        const T mu = s / (T)C;
        for (int64_t c = 0; c < C; c++) {
            const T d = xr[c] - mu;
            v += d * d;
        }
        const T rs = (T)1 / SQRT(v / (T)C + eps);
        if (relu) {
            for (int64_t c = 0; c < C; c++) {
                const T o = (xr[c] - mu) * rs * w[c] + b[c];
                yr[c] = o <= 0 ? (T)0 : o;
            }
        } else {
            for (int64_t c = 0; c < C; c++) yr[c] = (xr[c] - mu) * rs * w[c] + b[c];
        }
        mean[r] = mu;
        rstd[r] = rs;
    }
    return 0;
}

/* The backward's rows, with (relu) or without the ReLU's mask: g's entries where the forward's
 * output y <= 0 count as 0 (PyTorch's threshold_backward(g, y, 0), so the mask is the forward's own
 * output, never a recomputed pre-activation whose rounding could differ). A constant relu in each
 * call below, so each gets its own loops. */
static inline NORM_SUMS void SUF(norm_backward_rows)(const T *restrict g, const T *restrict x, const T *restrict y,
                                                     const T *restrict mean, const T *restrict rstd,
                                                     const T *restrict w, int64_t R, int64_t C, const int relu,
                                                     T *restrict dx, T *restrict dw, T *restrict db) {
    NORM_SUMS_BODY
    for (int64_t r = 0; r < R; r++) {
        const T *xr = x + r * C, *gr = g + r * C, *yr = relu ? y + r * C : x, mu = mean[r], rs = rstd[r];
        T *dr = dx + r * C;
        T a = 0, bb = 0;
        for (int64_t c = 0; c < C; c++) {
            const T gv = gr[c], gc = relu && yr[c] <= 0 ? (T)0 : gv; /* g read unconditionally: a plain vector load */
            const T xh = (xr[c] - mu) * rs, gw = gc * w[c];
            a += gw;
            bb += gw * xh;
            dw[c] += gc * xh;
            db[c] += gc;
        }
        a /= (T)C;
        bb /= (T)C;
        for (int64_t c = 0; c < C; c++) {
            const T gv = gr[c], gc = relu && yr[c] <= 0 ? (T)0 : gv;
            dr[c] = rs * (gc * w[c] - a - (xr[c] - mu) * rs * bb);
        }
    }
}

/* g, x [R, C] (and y [R, C], the forward's output, where it ran with relu; else NULL); writes
 * dx [R, C] and this call's sums over its rows dw, db [C] */
NORM_SUMS int SUF(fimp_norm_backward)(const T *restrict g, const T *restrict x, const T *restrict y,
                                      const T *restrict mean, const T *restrict rstd, const T *restrict w, int64_t R,
                                      int64_t C, T *restrict dx, T *restrict dw, T *restrict db) {
    NORM_SUMS_BODY
    for (int64_t c = 0; c < C; c++) dw[c] = db[c] = 0;
    if (y)
        SUF(norm_backward_rows)(g, x, y, mean, rstd, w, R, C, 1, dx, dw, db);
    else
        SUF(norm_backward_rows)(g, x, NULL, mean, rstd, w, R, C, 0, dx, dw, db);
    return 0;
}
