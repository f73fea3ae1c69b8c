/* The register tile and blocked product of gemm.c, shared with keys.c (AVX2 + FMA, float).
 *
 * product(): C[m, n] = (accumulate ? C : 0) + A B (+ bias) (then ReLU) with A(i, p) = a[i * rsa + p * csa]
 * (any strides), B(p, j) = b[p * rsb + j * csb], C row-major with row stride ldc; k >= 1. A is read where
 * it lies; B too where its rows are contiguous and whole 16-float panels, else packed per block of the
 * sum into zero-padded panels (in ``work``, product_work(n, k) floats, or a buffer of its own where NULL).
 * The sum over p runs in order, in blocks of KC (each block added onto C). With ``keep`` (row stride
 * ldk, C's shape) a result is zeroed where keep's entry is not > 0; with ``colsum`` (n floats) the
 * columns' sums of the final C are added into it. Returns 0, or 1 where the panel buffer cannot be allocated.
 */
#ifndef FIMP_TILE_H
#define FIMP_TILE_H
#include <stdint.h>
#include <stdlib.h>

#if !defined(__AVX2__) || !defined(__FMA__)
#error "tile.h (gemm.c, keys.c) needs AVX2 and FMA (this CPU, as -march=native sees it, lacks them)"
#endif
#include <immintrin.h>

#define MR 6   /* rows of C per register tile */
#define NR 16  /* columns of C per register tile: two 8-float vectors */
#define KC 256 /* length of one block of the sum: a B panel of KC x 16 floats (16 KB) stays in L1 */
#define MC 96  /* rows of A per pass over the B panels (at K = 64: 24 KB of A in L1 / L2) */

/* C[6 x 16] = (first ? bias or 0 : C) + A[6 x kc] B[kc x 16]; A's row r at a[r], step csa; B's row p
 * at b + p * ldb (16 contiguous floats); ReLU on the result where relu; where keep, each result zeroed
 * where keep's entry (row stride ldk) is not > 0 (a ReLU's backward by its output); where colsum, the
 * tile's column sums (after both) added into colsum[0..16) */
static inline __attribute__((always_inline)) void tile(int64_t kc, const float *const *a, int64_t csa,
        const float *restrict b, int64_t ldb, float *restrict c, int64_t ldc, const float *bias, int first, int relu,
        const float *keep, int64_t ldk, float *colsum)
{
    __m256 c00, c01, c10, c11, c20, c21, c30, c31, c40, c41, c50, c51;
    const float *a0 = a[0], *a1 = a[1], *a2 = a[2], *a3 = a[3], *a4 = a[4], *a5 = a[5];
    if (first) {
        __m256 b0 = bias ? _mm256_loadu_ps(bias) : _mm256_setzero_ps();
        __m256 b1 = bias ? _mm256_loadu_ps(bias + 8) : _mm256_setzero_ps();
        c00 = c10 = c20 = c30 = c40 = c50 = b0;
        c01 = c11 = c21 = c31 = c41 = c51 = b1;
    } else {
        c00 = _mm256_loadu_ps(c + 0 * ldc); c01 = _mm256_loadu_ps(c + 0 * ldc + 8);
        c10 = _mm256_loadu_ps(c + 1 * ldc); c11 = _mm256_loadu_ps(c + 1 * ldc + 8);
        c20 = _mm256_loadu_ps(c + 2 * ldc); c21 = _mm256_loadu_ps(c + 2 * ldc + 8);
        c30 = _mm256_loadu_ps(c + 3 * ldc); c31 = _mm256_loadu_ps(c + 3 * ldc + 8);
        c40 = _mm256_loadu_ps(c + 4 * ldc); c41 = _mm256_loadu_ps(c + 4 * ldc + 8);
        c50 = _mm256_loadu_ps(c + 5 * ldc); c51 = _mm256_loadu_ps(c + 5 * ldc + 8);
    }
#pragma GCC unroll 4
    for (int64_t p = 0; p < kc; ++p) {
        __m256 b0 = _mm256_loadu_ps(b), b1 = _mm256_loadu_ps(b + 8), x;
        b += ldb;
        x = _mm256_broadcast_ss(a0); c00 = _mm256_fmadd_ps(x, b0, c00); c01 = _mm256_fmadd_ps(x, b1, c01);
        x = _mm256_broadcast_ss(a1); c10 = _mm256_fmadd_ps(x, b0, c10); c11 = _mm256_fmadd_ps(x, b1, c11);
        x = _mm256_broadcast_ss(a2); c20 = _mm256_fmadd_ps(x, b0, c20); c21 = _mm256_fmadd_ps(x, b1, c21);
        x = _mm256_broadcast_ss(a3); c30 = _mm256_fmadd_ps(x, b0, c30); c31 = _mm256_fmadd_ps(x, b1, c31);
        x = _mm256_broadcast_ss(a4); c40 = _mm256_fmadd_ps(x, b0, c40); c41 = _mm256_fmadd_ps(x, b1, c41);
        x = _mm256_broadcast_ss(a5); c50 = _mm256_fmadd_ps(x, b0, c50); c51 = _mm256_fmadd_ps(x, b1, c51);
        a0 += csa; a1 += csa; a2 += csa; a3 += csa; a4 += csa; a5 += csa;
    }
    if (relu) {
        const __m256 z = _mm256_setzero_ps();
        c00 = _mm256_max_ps(c00, z); c01 = _mm256_max_ps(c01, z); c10 = _mm256_max_ps(c10, z); c11 = _mm256_max_ps(c11, z);
        c20 = _mm256_max_ps(c20, z); c21 = _mm256_max_ps(c21, z); c30 = _mm256_max_ps(c30, z); c31 = _mm256_max_ps(c31, z);
        c40 = _mm256_max_ps(c40, z); c41 = _mm256_max_ps(c41, z); c50 = _mm256_max_ps(c50, z); c51 = _mm256_max_ps(c51, z);
    }
    if (keep) {
        const __m256 z = _mm256_setzero_ps();
#define FIMP_KEEP(r, v0, v1)                                                                                  \
        v0 = _mm256_and_ps(v0, _mm256_cmp_ps(_mm256_loadu_ps(keep + r * ldk), z, _CMP_GT_OQ));                \
        v1 = _mm256_and_ps(v1, _mm256_cmp_ps(_mm256_loadu_ps(keep + r * ldk + 8), z, _CMP_GT_OQ));
        FIMP_KEEP(0, c00, c01) FIMP_KEEP(1, c10, c11) FIMP_KEEP(2, c20, c21)
        FIMP_KEEP(3, c30, c31) FIMP_KEEP(4, c40, c41) FIMP_KEEP(5, c50, c51)
#undef FIMP_KEEP
    }
    if (colsum) {
        __m256 s0 = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(c00, c10), _mm256_add_ps(c20, c30)), _mm256_add_ps(c40, c50));
        __m256 s1 = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(c01, c11), _mm256_add_ps(c21, c31)), _mm256_add_ps(c41, c51));
        _mm256_storeu_ps(colsum, _mm256_add_ps(_mm256_loadu_ps(colsum), s0));
        _mm256_storeu_ps(colsum + 8, _mm256_add_ps(_mm256_loadu_ps(colsum + 8), s1));
    }
    _mm256_storeu_ps(c + 0 * ldc, c00); _mm256_storeu_ps(c + 0 * ldc + 8, c01);
    _mm256_storeu_ps(c + 1 * ldc, c10); _mm256_storeu_ps(c + 1 * ldc + 8, c11);
    _mm256_storeu_ps(c + 2 * ldc, c20); _mm256_storeu_ps(c + 2 * ldc + 8, c21);
    _mm256_storeu_ps(c + 3 * ldc, c30); _mm256_storeu_ps(c + 3 * ldc + 8, c31);
    _mm256_storeu_ps(c + 4 * ldc, c40); _mm256_storeu_ps(c + 4 * ldc + 8, c41);
    _mm256_storeu_ps(c + 5 * ldc, c50); _mm256_storeu_ps(c + 5 * ldc + 8, c51);
}

/* floats of the B panels of product() for an n-column B and a sum of length k */
static inline int64_t product_work(int64_t n, int64_t k) { return (k < KC ? k : KC) * NR * ((n + NR - 1) / NR); }

static int product(int64_t m, int64_t n, int64_t k, const float *a, int64_t rsa, int64_t csa, const float *b, int64_t rsb,
                   int64_t csb, float *c, int64_t ldc, const float *bias, int relu, int accumulate, float *work,
                   const float *keep, int64_t ldk, float *colsum)
{
    const int64_t npan = (n + NR - 1) / NR;
    /* B is read in place where its rows are contiguous and whole panels; else (the transposed
       weight of a forward product, or a width off 16) packed per block into zero-padded panels */
    const int pack = !(csb == 1 && n % NR == 0);
    float *bp = work;
    float part[MR * NR];
    if (pack && !bp && posix_memalign((void **)&bp, 64, sizeof(float) * product_work(n, k)))
        return 1;
    for (int64_t pc = 0; pc < k; pc += KC) {
        const int64_t kc = k - pc < KC ? k - pc : KC;
        const int first = pc == 0 && !accumulate, last = pc + kc >= k;
        if (pack) {
            for (int64_t jp = 0; jp < npan; ++jp) {
                float *dst = bp + jp * kc * NR;
                const int64_t j0 = jp * NR, nr = n - j0 < NR ? n - j0 : NR;
                for (int64_t p = 0; p < kc; ++p) {
                    const float *src = b + (pc + p) * rsb + j0 * csb;
                    int64_t j = 0;
                    for (; j < nr; ++j) dst[p * NR + j] = src[j * csb];
                    for (; j < NR; ++j) dst[p * NR + j] = 0.f;
                }
            }
        }
        for (int64_t ic = 0; ic < m; ic += MC) {
            const int64_t mc = m - ic < MC ? m - ic : MC;
            for (int64_t jp = 0; jp < npan; ++jp) {
                const int64_t j0 = jp * NR, nr = n - j0 < NR ? n - j0 : NR;
                const float *bj = bias && first ? bias + j0 : NULL;
                const float *panel = pack ? bp + jp * kc * NR : b + pc * rsb + j0;
                const int64_t ldb = pack ? NR : rsb;
                for (int64_t i0 = ic; i0 < ic + mc; i0 += MR) {
                    const int64_t mr = ic + mc - i0 < MR ? ic + mc - i0 : MR;
                    const float *rows[MR];
                    /* a short last tile repeats its first row (computed, not stored) */
                    for (int64_t r = 0; r < MR; ++r) rows[r] = a + (i0 + (r < mr ? r : 0)) * rsa + pc * csa;
                    float *cc = c + i0 * ldc + j0;
                    if (mr == MR && nr == NR) {
                        tile(kc, rows, csa, panel, ldb, cc, ldc, bj, first, relu && last, last && keep ? keep + i0 * ldk + j0 : NULL,
                             ldk, last && colsum ? colsum + j0 : NULL);
                    } else {  /* an edge tile: through a 6 x 16 buffer */
                        float bb[NR];
                        if (!first)
                            for (int64_t r = 0; r < mr; ++r) for (int64_t j = 0; j < nr; ++j) part[r * NR + j] = cc[r * ldc + j];
                        if (bj) for (int64_t j = 0; j < NR; ++j) bb[j] = j < nr ? bj[j] : 0.f;
                        tile(kc, rows, csa, panel, ldb, part, NR, bj ? bb : NULL, first, relu && last, NULL, 0, NULL);
                        for (int64_t r = 0; r < mr; ++r)
                            for (int64_t j = 0; j < nr; ++j) {  /* only the tile's real rows and columns */
                                float v = part[r * NR + j];
                                if (last && keep && !(keep[(i0 + r) * ldk + j0 + j] > 0.f)) v = 0.f;
                                if (last && colsum) colsum[j0 + j] += v;
                                cc[r * ldc + j] = v;
                            }
                    }
                }
            }
        }
    }
    if (bp != work) free(bp);
    return 0;
}

#endif
