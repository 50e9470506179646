/* AVX2 + FMA versions of the K = 32 loops of _kernel_body.h (included there when KTH_AVX2 is set).
 *
 * As in _kernel_avx512.h, each output element goes through exactly the operations of the
 * portable loop, in the same order; only independent chains (other samples, other rows) run
 * side by side. A row of 36 floats is four 8-lane registers and one 4-lane one (lanes 32-35). */
#include <immintrin.h>

#define KTH2_ROW(OP) OP(0) OP(1) OP(2) OP(3)

/* numpy's float32 exp, lane for lane: the operations of kth_expf (_kernel_math.h). */
static inline __m256 kth2_exp8(__m256 x) {
    const __m256 zero = _mm256_setzero_ps();
    const __m256 nan = _mm256_cmp_ps(x, x, _CMP_NEQ_UQ);
    const __m256 big = _mm256_cmp_ps(x, _mm256_set1_ps(88.72283935546875f), _CMP_GE_OQ);
    const __m256 small = _mm256_cmp_ps(x, _mm256_set1_ps(-103.97208404541015625f), _CMP_LE_OQ);
    const __m256 special = _mm256_or_ps(nan, _mm256_or_ps(big, small));
    /* no lane NaN, >= xmax or <= xmin (the common case): the blends below would each return p unchanged */
    const int any_special = _mm256_movemask_ps(special);
    const __m256 xr = any_special ? _mm256_blendv_ps(x, zero, special) : x;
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
    __m256 p = _mm256_div_ps(num, den);
    /* p * 2^k1 * 2^k2 with k1 = k / 2 (truncated towards 0) and k2 = k - k1, as kth_expf */
    const __m256i ki = _mm256_cvttps_epi32(k);
    const __m256i k1 = _mm256_srai_epi32(_mm256_add_epi32(ki, _mm256_srli_epi32(ki, 31)), 1);
    const __m256i k2 = _mm256_sub_epi32(ki, k1);
    const __m256i bias = _mm256_set1_epi32(127);
    const __m256 s1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k1, bias), 23));
    const __m256 s2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k2, bias), 23));
    p = _mm256_mul_ps(_mm256_mul_ps(p, s1), s2);
    if (!any_special) return p;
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

/* y[k] = chain_d fma(x[k][d], w[d]) (+ b) for 32 samples, 36 outputs; 2 samples at a time. */
static void kth2_layer36(const float *x, int xstride, int n_in, const float *w, const float *b, float *y) {
    for (int k0 = 0; k0 < KTH_K; k0 += 2) {
        __m256 a0[4], a1[4];
        __m128 t0 = _mm_setzero_ps(), t1 = _mm_setzero_ps();
        for (int j = 0; j < 4; j++) a0[j] = a1[j] = _mm256_setzero_ps();
        const float *x0 = x + (ptrdiff_t)k0 * xstride, *x1 = x0 + xstride;
        for (int d = 0; d < n_in; d++) {
            const float *wd = w + (ptrdiff_t)d * KTH_H;
            const __m256 s0 = _mm256_set1_ps(x0[d]), s1 = _mm256_set1_ps(x1[d]);
            for (int j = 0; j < 4; j++) {
                const __m256 wj = _mm256_loadu_ps(wd + 8 * j);
                a0[j] = _mm256_fmadd_ps(s0, wj, a0[j]);
                a1[j] = _mm256_fmadd_ps(s1, wj, a1[j]);
            }
            const __m128 wt = _mm_loadu_ps(wd + 32);
            t0 = _mm_fmadd_ps(_mm256_castps256_ps128(s0), wt, t0);
            t1 = _mm_fmadd_ps(_mm256_castps256_ps128(s1), wt, t1);
        }
        float *y0 = y + (ptrdiff_t)k0 * KTH_H, *y1 = y0 + KTH_H;
        for (int j = 0; j < 4; j++) {
            __m256 v0 = a0[j], v1 = a1[j];
            if (b) {
                const __m256 bj = _mm256_loadu_ps(b + 8 * j);
                v0 = _mm256_add_ps(v0, bj);
                v1 = _mm256_add_ps(v1, bj);
            }
            _mm256_storeu_ps(y0 + 8 * j, v0);
            _mm256_storeu_ps(y1 + 8 * j, v1);
        }
        if (b) {
            const __m128 bt = _mm_loadu_ps(b + 32);
            t0 = _mm_add_ps(t0, bt);
            t1 = _mm_add_ps(t1, bt);
        }
        _mm_storeu_ps(y0 + 32, t0);
        _mm_storeu_ps(y1 + 32, t1);
    }
}

/* y[k] = chain_j fma(x[k][j], w[j]) + b for 32 samples, 5 outputs (lanes 0-4 of one register per sample). */
static void kth2_layer5(const float *x, const float *w, const float *b, float *y) {
    const __m256i m5 = _mm256_setr_epi32(-1, -1, -1, -1, -1, 0, 0, 0);
    const __m256 bias = _mm256_maskload_ps(b, m5);
    for (int k0 = 0; k0 < KTH_K; k0 += 8) {
        __m256 acc[8];
        for (int s = 0; s < 8; s++) acc[s] = _mm256_setzero_ps();
        for (int j = 0; j < KTH_H; j++) {
            const __m256 wj = _mm256_maskload_ps(w + j * KTH_A, m5);
            for (int s = 0; s < 8; s++)
                acc[s] = _mm256_fmadd_ps(_mm256_set1_ps(x[(k0 + s) * KTH_H + j]), wj, acc[s]);
        }
        for (int s = 0; s < 8; s++) _mm256_maskstore_ps(y + (k0 + s) * KTH_A, m5, _mm256_add_ps(acc[s], bias));
    }
}

/* p[i0], p[i0 + 1] -= lr * chain_k fma(a[k][i], dz[k]) for rows of 36 (NI = 1 or 2 rows). */
static inline void kth2_grad_rows(const float *a, int astride, int i0, int ni, const float *dz, float *p, float lr) {
    __m256 acc[2][4];
    __m128 tail[2] = {_mm_setzero_ps(), _mm_setzero_ps()};
    for (int s = 0; s < 2; s++)
        for (int j = 0; j < 4; j++) acc[s][j] = _mm256_setzero_ps();
    for (int k = 0; k < KTH_K; k++) {
        const float *dk = dz + k * KTH_H, *ak = a + (ptrdiff_t)k * astride + i0;
        const __m256 s0 = _mm256_set1_ps(ak[0]), s1 = _mm256_set1_ps(ni > 1 ? ak[1] : 0.0f);
        for (int j = 0; j < 4; j++) {
            const __m256 dj = _mm256_loadu_ps(dk + 8 * j);
            acc[0][j] = _mm256_fmadd_ps(s0, dj, acc[0][j]);
            acc[1][j] = _mm256_fmadd_ps(s1, dj, acc[1][j]);
        }
        const __m128 dt = _mm_loadu_ps(dk + 32);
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

/* p -= lr * chain_k fma(a[k][i], dz[k][j]) for p (n_a, 36); 2 rows i at a time. */
static void kth2_grad36(const float *a, int astride, int n_a, const float *dz, float *p, float lr) {
    int i0 = 0;
    for (; i0 + 2 <= n_a; i0 += 2) kth2_grad_rows(a, astride, i0, 2, dz, p, lr);
    if (i0 < n_a) kth2_grad_rows(a, astride, i0, 1, dz, p, lr);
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
