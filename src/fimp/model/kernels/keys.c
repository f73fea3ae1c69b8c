/* The lane attention's absorbed form (fimp.model.layers.key_attention: the keys are also the
 * values) for the chunks of fimp.model.layers._ChunkedKeyAttention, forward and backward, float32
 * on AVX2 + FMA.
 *
 * Per agent (query rows q [Q, D], keys K [nk, D], a key mask [nk] of which at least one is set):
 *   forward   S^T = K q^T [nk, Q], P^T = softmax over the keys of scale * S^T (masked keys 0), O = P K;
 *   backward  dP^T = K g^T, dS'^T = scale P^T * (dP^T - delta) with delta = rowsum(g * O),
 *             dq = dS' K, dK = P^T g + dS'^T q.
 * The probabilities are kept transposed, [nk, Q] per agent, so that every product reads its matrices
 * where they lie (tile.h's product(): only q^T and g^T, [D, Q], are packed) and the softmax runs
 * down the columns, Q queries per vector. The PyTorch version (blocked baddbmm / softmax / bmm) runs
 * the same products through MKL's batched sgemm over blocks of agents, whose keys (about 136 KB per
 * agent at 531 keys) drop out of the cache between its passes; here each agent's keys stay in L2
 * for all its products.
 *
 * Rows: q, g, O and dq are [A, Q, D] tables addressed by the agent rows ``rows`` (the chunk's agents);
 * K / dK are the chunk's own [n, nk, D]. Returns 0, or 1 where scratch memory cannot be allocated.
 */
#define _POSIX_C_SOURCE 200112L
#include "tile.h"
#include "vexp.h"

/* P^T [nk, Q] = column softmax of scale * S^T over the keys set in mask (the others 0), in place */
static void softmax_columns(float *restrict s, int64_t nk, int64_t nq, const uint8_t *mask, float scale, float *restrict mx,
                            float *restrict sum)
{
    for (int64_t j = 0; j < nq; ++j) { mx[j] = -INFINITY; sum[j] = 0.f; }
    for (int64_t i = 0; i < nk; ++i) {
        if (!mask[i]) continue;
        const float *row = s + i * nq;
        for (int64_t j = 0; j < nq; ++j) mx[j] = row[j] > mx[j] ? row[j] : mx[j];
    }
    for (int64_t i = 0; i < nk; ++i) {
        float *row = s + i * nq;
        if (!mask[i]) {
            for (int64_t j = 0; j < nq; ++j) row[j] = 0.f;
            continue;
        }
        for (int64_t j = 0; j < nq; ++j) {
            const float e = fimp_expf(scale * (row[j] - mx[j]));
            row[j] = e;
            sum[j] += e;
        }
    }
    for (int64_t j = 0; j < nq; ++j) sum[j] = 1.f / sum[j];
    for (int64_t i = 0; i < nk; ++i) {
        float *row = s + i * nq;
        for (int64_t j = 0; j < nq; ++j) row[j] *= sum[j];
    }
}

static float *scratch(int64_t floats)
{
    float *p = NULL;
    return posix_memalign((void **)&p, 64, sizeof(float) * (floats > 0 ? floats : 1)) ? NULL : p;
}

/* pt [n, nk, Q], out [A, Q, D] (rows of ``rows``); keys [n, nk, D], mask [n, nk] */
int fimp_keys_forward_f32(int64_t n, int64_t nq, int64_t nk, int64_t d, const float *q, const int64_t *rows,
                          const float *keys, const uint8_t *mask, float scale, float *pt, float *out)
{
    const int64_t wq = product_work(nq, d), wd = product_work(d, nk);
    float *work = scratch((wq > wd ? wq : wd) + 2 * nq);
    if (!work) return 1;
    float *mx = work + (wq > wd ? wq : wd), *sum = mx + nq;
    int bad = 0;
    for (int64_t r = 0; r < n && !bad; ++r) {
        const float *qr = q + rows[r] * nq * d, *kr = keys + r * nk * d;
        float *p = pt + r * nk * nq;
        bad |= product(nk, nq, d, kr, d, 1, qr, 1, d, p, nq, NULL, 0, 0, work, NULL, 0, NULL);  /* S^T = K q^T */
        softmax_columns(p, nk, nq, mask + r * nk, scale, mx, sum);
        bad |= product(nq, d, nk, p, 1, nq, kr, d, 1, out + rows[r] * nq * d, d, NULL, 0, 0, work, NULL, 0, NULL);  /* O = P K */
    }
    free(work);
    return bad;
}

/* dq [A, Q, D] (rows of ``rows``; NULL: not wanted), dk [n, nk, D] (NULL: not wanted) */
int fimp_keys_backward_f32(int64_t n, int64_t nq, int64_t nk, int64_t d, const float *q, const int64_t *rows,
                           const float *keys, const float *pt, const float *out, const float *g, float scale,
                           float *dq, float *dk)
{
    const int64_t wq = product_work(nq, d), wd = product_work(d, nk > nq ? nk : nq);
    const int64_t w = wq > wd ? wq : wd;
    float *work = scratch(w + nq + nk * nq);
    if (!work) return 1;
    float *delta = work + w, *ds = delta + nq;
    int bad = 0;
    for (int64_t r = 0; r < n && !bad; ++r) {
        const float *qr = q + rows[r] * nq * d, *gr = g + rows[r] * nq * d, *orow = out + rows[r] * nq * d;
        const float *kr = keys + r * nk * d, *p = pt + r * nk * nq;
        for (int64_t j = 0; j < nq; ++j) {
            float acc = 0.f;
            for (int64_t c = 0; c < d; ++c) acc += gr[j * d + c] * orow[j * d + c];
            delta[j] = acc;
        }
        bad |= product(nk, nq, d, kr, d, 1, gr, 1, d, ds, nq, NULL, 0, 0, work, NULL, 0, NULL);  /* dP^T = K g^T */
        for (int64_t i = 0; i < nk; ++i)
            for (int64_t j = 0; j < nq; ++j) ds[i * nq + j] = scale * p[i * nq + j] * (ds[i * nq + j] - delta[j]);
        if (dq) bad |= product(nq, d, nk, ds, 1, nq, kr, d, 1, dq + rows[r] * nq * d, d, NULL, 0, 0, work, NULL, 0, NULL);  /* dS' K */
        if (dk) {
            float *dkr = dk + r * nk * d;
            bad |= product(nk, d, nq, p, nq, 1, gr, d, 1, dkr, d, NULL, 0, 0, work, NULL, 0, NULL);   /* P^T g */
            bad |= product(nk, d, nq, ds, nq, 1, qr, d, 1, dkr, d, NULL, 0, 1, work, NULL, 0, NULL);  /* + dS'^T q */
        }
    }
    free(work);
    return bad;
}
