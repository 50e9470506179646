/* AVX2 + FMA versions of the K = 32 loops of _kernel_body.h (included there when KTH_AVX2 is set).
 *
 * As in _kernel_avx512.h, each output element goes through exactly the operations of the
 * portable loop, in the same order; only independent chains (other samples, other rows) run
 * side by side. The products of the update run in sample lanes (kth2_lanes_block); in the gradient
 * products a row of 36 floats is four 8-lane registers and one 4-lane one (lanes 32-35). */
#include <immintrin.h>

#define KTH2_ROW(OP) OP(0) OP(1) OP(2) OP(3)

/* Keeps a loaded vector in a register: GCC would fold the load into each fma that uses it, one load per use,
 * and the gradient products are bound by loads (no effect on any value). */
#define KTH2_IN_REGISTER(v) __asm__("" : "+x"(v))

/* e^r by kth_expf's P5/Q2 rational approximation after its Cody-Waite reduction of xr; *k_out the multiple k
 * of ln 2 taken out (an integer-valued float). */
static inline __m256 kth2_exp_reduced(__m256 xr, __m256 *k_out) {
    __m256 k = _mm256_mul_ps(xr, _mm256_set1_ps(1.442695040888963407359924681001892137f));
    k = _mm256_add_ps(k, _mm256_set1_ps(0x1.800000p+23f));
    k = _mm256_sub_ps(k, _mm256_set1_ps(0x1.800000p+23f));
    __m256 r = _mm256_fmadd_ps(k, _mm256_set1_ps(-6.93145752e-1f), xr);
    r = _mm256_fmadd_ps(k, _mm256_set1_ps(-1.42860677e-6f), r);
    __m256 num = _mm256_fmadd_ps(_mm256_set1_ps(5.082762527590693718096e-04f), r,
                                 _mm256_set1_ps(6.757896990527504603057e-03f));
    num = _mm256_fmadd_ps(num, r, _mm256_set1_ps(5.114512081637298353406e-02f));
    num = _mm256_fmadd_ps(num, r, _mm256_set1_ps(2.473615434895520810817e-01f));
    num = _mm256_fmadd_ps(num, r, _mm256_set1_ps(7.257664613233124478488e-01f));
    num = _mm256_fmadd_ps(num, r, _mm256_set1_ps(9.999999999980870924916e-01f));
    __m256 den = _mm256_fmadd_ps(_mm256_set1_ps(2.159509375685829852307e-02f), r,
                                 _mm256_set1_ps(-2.742335390411667452936e-01f));
    den = _mm256_fmadd_ps(den, r, _mm256_set1_ps(1.0f));
    *k_out = k;
    return _mm256_div_ps(num, den);
}

/* numpy's float32 exp, lane for lane: the operations of kth_expf (_kernel_math.h). */
static inline __m256 kth2_exp8(__m256 x) {
    const __m256i bias = _mm256_set1_epi32(127);
    __m256 k;
    const __m256 common = _mm256_and_ps(_mm256_cmp_ps(x, _mm256_set1_ps(-87.0f), _CMP_GT_OQ),
                                        _mm256_cmp_ps(x, _mm256_set1_ps(88.0f), _CMP_LT_OQ));
    if (_mm256_movemask_ps(common) == 0xff) {
        /* -87 < x < 88 in every lane (none NaN, none special): |k| <= 127, so 2^k is a normal float and
         * p * 2^k rounds once, as p * 2^k1 * 2^k2 below does (its first product is exact) */
        const __m256 p = kth2_exp_reduced(x, &k);
        const __m256i ki = _mm256_cvttps_epi32(k);
        return _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(ki, bias), 23)));
    }
    const __m256 zero = _mm256_setzero_ps();
    const __m256 nan = _mm256_cmp_ps(x, x, _CMP_NEQ_UQ);
    const __m256 big = _mm256_cmp_ps(x, _mm256_set1_ps(88.72283935546875f), _CMP_GE_OQ);
    const __m256 small = _mm256_cmp_ps(x, _mm256_set1_ps(-103.97208404541015625f), _CMP_LE_OQ);
    const __m256 xr = _mm256_blendv_ps(x, zero, _mm256_or_ps(nan, _mm256_or_ps(big, small)));
    __m256 p = kth2_exp_reduced(xr, &k);
    /* p * 2^k1 * 2^k2 with k1 = k / 2 (truncated towards 0) and k2 = k - k1, as kth_expf */
    const __m256i ki = _mm256_cvttps_epi32(k);
    const __m256i k1 = _mm256_srai_epi32(_mm256_add_epi32(ki, _mm256_srli_epi32(ki, 31)), 1);
    const __m256i k2 = _mm256_sub_epi32(ki, k1);
    const __m256 s1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k1, bias), 23));
    const __m256 s2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k2, bias), 23));
    p = _mm256_mul_ps(_mm256_mul_ps(p, s1), s2);
    p = _mm256_blendv_ps(p, x, nan);
    p = _mm256_blendv_ps(p, _mm256_set1_ps(INFINITY), big);
    return _mm256_blendv_ps(p, zero, small);
}

/* kth_sigmoid, lane for lane: 1 / (exp(-z) + 1). */
static inline __m256 kth2_sigmoid8(__m256 z) {
    const __m256 one = _mm256_set1_ps(1.0f);
    const __m256 e = kth2_exp8(_mm256_xor_ps(z, _mm256_set1_ps(-0.0f)));
    return _mm256_div_ps(one, _mm256_add_ps(e, one));
}

/* In-place sigmoid of n floats. */
static void kth2_sigmoid_n(float *a, int n) {
    int i = 0;
    for (; i + 8 <= n; i += 8) _mm256_storeu_ps(a + i, kth2_sigmoid8(_mm256_loadu_ps(a + i)));
    for (; i < n; i++) a[i] = kth_sigmoid(a[i]);
}

/* out[i] = kth_sigmoid(z[i]) for n floats (the last n % 8 through a zero-padded register). */
static void kth2_sigmoid_to(const float *z, float *out, int n) {
    int i = 0;
    for (; i + 8 <= n; i += 8) _mm256_storeu_ps(out + i, kth2_sigmoid8(_mm256_loadu_ps(z + i)));
    if (i < n) {
        float pad[8] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
        memcpy(pad, z + i, sizeof(float) * (size_t)(n - i));
        _mm256_storeu_ps(pad, kth2_sigmoid8(_mm256_loadu_ps(pad)));
        memcpy(out + i, pad, sizeof(float) * (size_t)(n - i));
    }
}

/* The K = 32 products in sample lanes: an array "T" holds feature f of sample k at [f * 32 + k] (a feature's 32
 * samples are four registers), so every output is one register lane and needs no tail. yT[h][k] =
 * chain_d fma(xT[d][k], w(d, h)) (+ b[h]) for outputs h0 .. h0 + NH - 1 and the 16 samples from k0, with the
 * weight (d, h) at w[d * wd + h * wh]: each chain is the portable loop's, twelve chains side by side. */
static inline __attribute__((always_inline)) void kth2_lanes_block(const float *xT, int n_in, const float *w, int wd,
                                                                   int wh, const float *b, float *yT, int h0, int nh,
                                                                   int k0) {
    __m256 acc[6][2];
    for (int i = 0; i < 6; i++) acc[i][0] = acc[i][1] = _mm256_setzero_ps();
    for (int d = 0; d < n_in; d++) {
        const __m256 x0 = _mm256_loadu_ps(xT + d * KTH_K + k0), x1 = _mm256_loadu_ps(xT + d * KTH_K + k0 + 8);
        const float *wp = w + (ptrdiff_t)d * wd + (ptrdiff_t)h0 * wh;
        for (int i = 0; i < nh; i++) {
            const __m256 s = _mm256_broadcast_ss(wp + i * wh);
            acc[i][0] = _mm256_fmadd_ps(x0, s, acc[i][0]);
            acc[i][1] = _mm256_fmadd_ps(x1, s, acc[i][1]);
        }
    }
    for (int i = 0; i < nh; i++) {
        __m256 v0 = acc[i][0], v1 = acc[i][1];
        if (b) {
            const __m256 bh = _mm256_broadcast_ss(b + h0 + i);
            v0 = _mm256_add_ps(v0, bh);
            v1 = _mm256_add_ps(v1, bh);
        }
        _mm256_storeu_ps(yT + (h0 + i) * KTH_K + k0, v0);
        _mm256_storeu_ps(yT + (h0 + i) * KTH_K + k0 + 8, v1);
    }
}

/* yT = the product above for all 32 samples and 36 outputs (MKL's batched gemm order: see kth_layer36 of the
 * portable build). */
static void kth2_lanes36(const float *xT, int n_in, const float *w, int wd, int wh, const float *b, float *yT) {
    for (int k0 = 0; k0 < KTH_K; k0 += 16)
        for (int h0 = 0; h0 < KTH_H; h0 += 6) kth2_lanes_block(xT, n_in, w, wd, wh, b, yT, h0, 6, k0);
}

/* The same for the 5 outputs of the output layer (w (36, 5)). */
static void kth2_lanes5(const float *xT, const float *w, const float *b, float *yT) {
    for (int k0 = 0; k0 < KTH_K; k0 += 16) kth2_lanes_block(xT, KTH_H, w, KTH_A, 1, b, yT, 0, KTH_A, k0);
}

/* dst[c * dst_stride + r0 + i] = src[r0 + i][c0 + c] for i < NR, c < NC (NR, NC 4 or 8), in registers. */
static inline __attribute__((always_inline)) void kth2_transpose_block(const float *const *src, int r0, int c0, int nr,
                                                                       int nc, float *dst, int dst_stride) {
    __m256 v[8], t[8];
    for (int i = 0; i < 8; i++)
        v[i] = i >= nr ? _mm256_setzero_ps()
               : nc == 8 ? _mm256_loadu_ps(src[r0 + i] + c0)
                         : _mm256_castps128_ps256(_mm_loadu_ps(src[r0 + i] + c0));
    for (int i = 0; i < 8; i += 2) {
        t[i] = _mm256_unpacklo_ps(v[i], v[i + 1]);
        t[i + 1] = _mm256_unpackhi_ps(v[i], v[i + 1]);
    }
    for (int i = 0; i < 8; i += 4) {
        v[i] = _mm256_shuffle_ps(t[i], t[i + 2], 0x44);
        v[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], 0xEE);
        v[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0x44);
        v[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0xEE);
    }
    /* v[i] now holds columns i (low half) and i + 4 (high half) of rows 0-3, v[i + 4] those of rows 4-7 */
    for (int i = 0; i < 4; i++) {
        float *lo = dst + (ptrdiff_t)(c0 + i) * dst_stride + r0, *hi = lo + (ptrdiff_t)4 * dst_stride;
        if (nr == 8) {
            _mm256_storeu_ps(lo, _mm256_permute2f128_ps(v[i], v[i + 4], 0x20));
            if (nc == 8) _mm256_storeu_ps(hi, _mm256_permute2f128_ps(v[i], v[i + 4], 0x31));
        } else {
            _mm_storeu_ps(lo, _mm256_castps256_ps128(v[i]));
            if (nc == 8) _mm_storeu_ps(hi, _mm256_extractf128_ps(v[i], 1));
        }
    }
}

/* dst[c * dst_stride + r] = src[r][c] for r < rows, c < cols, row r at src[r]: 8 x 8 blocks, and 4-wide ones
 * for the last rows and columns when rows or cols is 4 past a multiple of 8. */
static void kth2_transpose_rows(const float *const *src, int rows, int cols, float *dst, int dst_stride) {
    int r0 = 0;
    for (; r0 + 4 <= rows; r0 += 8) {
        const int nr = r0 + 8 <= rows ? 8 : 4;
        int c0 = 0;
        for (; c0 + 8 <= cols; c0 += 8)
            if (nr == 8)
                kth2_transpose_block(src, r0, c0, 8, 8, dst, dst_stride);
            else
                kth2_transpose_block(src, r0, c0, 4, 8, dst, dst_stride);
        if (c0 + 4 <= cols) {
            if (nr == 8)
                kth2_transpose_block(src, r0, c0, 8, 4, dst, dst_stride);
            else
                kth2_transpose_block(src, r0, c0, 4, 4, dst, dst_stride);
            c0 += 4;
        }
        for (; c0 < cols; c0++)
            for (int i = 0; i < nr; i++) dst[(ptrdiff_t)c0 * dst_stride + r0 + i] = src[r0 + i][c0];
        if (nr == 4) {
            r0 += 4;
            break;
        }
    }
    for (; r0 < rows; r0++)
        for (int c = 0; c < cols; c++) dst[(ptrdiff_t)c * dst_stride + r0] = src[r0][c];
}

/* The same for rows src_stride apart. */
static void kth2_transpose(const float *src, int src_stride, int rows, int cols, float *dst, int dst_stride) {
    const float *rowp[KTH_MAXD];
    for (int r = 0; r < rows; r++) rowp[r] = src + (ptrdiff_t)r * src_stride;
    kth2_transpose_rows(rowp, rows, cols, dst, dst_stride);
}

/* colsum32 of _kernel_body.h (torch.sum over the 32 samples of g (32, n), n = 36 or 5) with the columns in
 * lanes: columns below 32 (below 4 for n = 5) as rows 0-15 plus rows 16-31, the others as four interleaved
 * partial sums added left to right; each column's additions in colsum32's order. */
static void kth2_colsum32(const float *g, int n, float *out) {
    const int vec = n >= 16 ? 32 : 4;
    int h = 0;
    for (; h + 8 <= vec; h += 8) {
        __m256 s0 = _mm256_setzero_ps(), s1 = _mm256_setzero_ps();
        for (int k = 0; k < 16; k++) s0 = _mm256_add_ps(s0, _mm256_loadu_ps(g + k * n + h));
        for (int k = 16; k < 32; k++) s1 = _mm256_add_ps(s1, _mm256_loadu_ps(g + k * n + h));
        _mm256_storeu_ps(out + h, _mm256_add_ps(s0, s1));
    }
    for (; h + 4 <= vec; h += 4) {
        __m128 s0 = _mm_setzero_ps(), s1 = _mm_setzero_ps();
        for (int k = 0; k < 16; k++) s0 = _mm_add_ps(s0, _mm_loadu_ps(g + k * n + h));
        for (int k = 16; k < 32; k++) s1 = _mm_add_ps(s1, _mm_loadu_ps(g + k * n + h));
        _mm_storeu_ps(out + h, _mm_add_ps(s0, s1));
    }
    for (; h + 4 <= n; h += 4) {
        __m128 s[4] = {_mm_setzero_ps(), _mm_setzero_ps(), _mm_setzero_ps(), _mm_setzero_ps()};
        for (int k = 0; k < 32; k++) s[k % 4] = _mm_add_ps(s[k % 4], _mm_loadu_ps(g + k * n + h));
        _mm_storeu_ps(out + h, _mm_add_ps(_mm_add_ps(_mm_add_ps(s[0], s[1]), s[2]), s[3]));
    }
    for (; h < n; h++) {
        float s[4] = {0.0f, 0.0f, 0.0f, 0.0f};
        for (int k = 0; k < 32; k++) s[k % 4] = s[k % 4] + g[k * n + h];
        out[h] = ((s[0] + s[1]) + s[2]) + s[3];
    }
}

/* p[i0], p[i0 + 1] -= lr * chain_k fma(a(k, i), dz[k]) for rows of 36 (NI = 1 or 2 rows), a(k, i) at
 * a[k * ks + i * is]. */
static inline void kth2_grad_rows(const float *a, int ks, int is, int i0, int ni, const float *dz, float *p, float lr) {
    __m256 acc[2][4];
    __m128 tail[2] = {_mm_setzero_ps(), _mm_setzero_ps()};
    for (int s = 0; s < 2; s++)
        for (int j = 0; j < 4; j++) acc[s][j] = _mm256_setzero_ps();
    for (int k = 0; k < KTH_K; k++) {
        const float *dk = dz + k * KTH_H, *ak = a + (ptrdiff_t)k * ks + (ptrdiff_t)i0 * is;
        const __m256 s0 = _mm256_set1_ps(ak[0]), s1 = _mm256_set1_ps(ni > 1 ? ak[is] : 0.0f);
        for (int j = 0; j < 4; j++) {
            __m256 dj = _mm256_loadu_ps(dk + 8 * j);
            KTH2_IN_REGISTER(dj);
            acc[0][j] = _mm256_fmadd_ps(s0, dj, acc[0][j]);
            acc[1][j] = _mm256_fmadd_ps(s1, dj, acc[1][j]);
        }
        __m128 dt = _mm_loadu_ps(dk + 32);
        KTH2_IN_REGISTER(dt);
        tail[0] = _mm_fmadd_ps(_mm256_castps256_ps128(s0), dt, tail[0]);
        tail[1] = _mm_fmadd_ps(_mm256_castps256_ps128(s1), dt, tail[1]);
    }
    const __m256 lrv = _mm256_set1_ps(lr);
    for (int s = 0; s < ni; s++) {
        float *pi = p + (ptrdiff_t)(i0 + s) * KTH_H;
        for (int j = 0; j < 4; j++)
            _mm256_storeu_ps(pi + 8 * j, _mm256_sub_ps(_mm256_loadu_ps(pi + 8 * j), _mm256_mul_ps(acc[s][j], lrv)));
        _mm_storeu_ps(pi + 32, _mm_sub_ps(_mm_loadu_ps(pi + 32), _mm_mul_ps(tail[s], _mm256_castps256_ps128(lrv))));
    }
}

/* p -= lr * chain_k fma(a(k, i), dz[k][j]) for p (n_a, 36), a(k, i) at a[k * ks + i * is]; 2 rows i at a time. */
static void kth2_grad36(const float *a, int ks, int is, int n_a, const float *dz, float *p, float lr) {
    int i0 = 0;
    for (; i0 + 2 <= n_a; i0 += 2) kth2_grad_rows(a, ks, is, i0, 2, dz, p, lr);
    if (i0 < n_a) kth2_grad_rows(a, ks, is, i0, 1, dz, p, lr);
}

/* p -= lr * chain_k fma(h[k][i], dz3[k][a]) for p (36, 5): vectors over i (16 at a time), one chain per action. */
static void kth2_grad5(const float *h, const float *dz3, float *p, float lr) {
    float g[KTH_A][40];
    for (int i0 = 0; i0 < 32; i0 += 16) {
        __m256 acc[KTH_A][2];
        for (int a = 0; a < KTH_A; a++) acc[a][0] = acc[a][1] = _mm256_setzero_ps();
        for (int k = 0; k < KTH_K; k++) {
            const float *hk = h + k * KTH_H + i0;
            const __m256 h0 = _mm256_loadu_ps(hk), h1 = _mm256_loadu_ps(hk + 8);
            for (int a = 0; a < KTH_A; a++) {
                const __m256 da = _mm256_set1_ps(dz3[k * KTH_A + a]);
                acc[a][0] = _mm256_fmadd_ps(h0, da, acc[a][0]);
                acc[a][1] = _mm256_fmadd_ps(h1, da, acc[a][1]);
            }
        }
        for (int a = 0; a < KTH_A; a++) {
            _mm256_storeu_ps(g[a] + i0, acc[a][0]);
            _mm256_storeu_ps(g[a] + i0 + 8, acc[a][1]);
        }
    }
    __m128 tail[KTH_A];
    for (int a = 0; a < KTH_A; a++) tail[a] = _mm_setzero_ps();
    for (int k = 0; k < KTH_K; k++) {
        const __m128 ht = _mm_loadu_ps(h + k * KTH_H + 32);
        for (int a = 0; a < KTH_A; a++) tail[a] = _mm_fmadd_ps(ht, _mm_set1_ps(dz3[k * KTH_A + a]), tail[a]);
    }
    for (int a = 0; a < KTH_A; a++) _mm_storeu_ps(g[a] + 32, tail[a]);
    for (int i = 0; i < KTH_H; i++)
        for (int a = 0; a < KTH_A; a++) p[i * KTH_A + a] = p[i * KTH_A + a] - g[a][i] * lr;
}
