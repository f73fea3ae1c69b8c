/* The body of norm.c for one float type T, with SUF(name) naming its functions; included once per
 * type by norm.c (which says what it computes).
 */

NORM_SUMS int SUF(fimp_norm_forward)(const T *restrict x, const T *restrict w, const T *restrict b, T eps,
                                     int64_t R, int64_t C, T *restrict y, T *restrict mean, T *restrict rstd) {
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
        for (int64_t c = 0; c < C; c++) yr[c] = (xr[c] - mu) * rs * w[c] + b[c];
        mean[r] = mu;
        rstd[r] = rs;
    }
    return 0;
}

/* g, x [R, C]; writes dx [R, C] and this call's sums over its rows dw, db [C] */
NORM_SUMS int SUF(fimp_norm_backward)(const T *restrict g, const T *restrict x, const T *restrict mean,
                                      const T *restrict rstd, const T *restrict w, int64_t R, int64_t C,
                                      T *restrict dx, T *restrict dw, T *restrict db) {
    NORM_SUMS_BODY
    for (int64_t c = 0; c < C; c++) dw[c] = db[c] = 0;
    for (int64_t r = 0; r < R; r++) {
        const T *xr = x + r * C, *gr = g + r * C, mu = mean[r], rs = rstd[r];
        T *dr = dx + r * C;
        T a = 0, bb = 0;
        for (int64_t c = 0; c < C; c++) {
            const T xh = (xr[c] - mu) * rs, gw = gr[c] * w[c];
            a += gw;
            bb += gw * xh;
            dw[c] += gr[c] * xh;
            db[c] += gr[c];
        }
        a /= (T)C;
        bb /= (T)C;
        for (int64_t c = 0; c < C; c++) dr[c] = rs * (gr[c] * w[c] - a - (xr[c] - mu) * rs * bb);
    }
    return 0;
}
