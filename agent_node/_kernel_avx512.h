/* AVX-512 versions of the K = 32 loops of _kernel_body.h (included there when KTH_AVX512 is set).
 *
 * Each output element goes through exactly the operations of the portable loop, in the same
 * order; only independent chains (other samples, other rows) are interleaved so that the fma
 * latency is hidden. A row of 36 floats is three registers: lanes 0-15, 16-31 and 32-35 (masked). */
#include <immintrin.h>

#define KTH_TAIL ((__mmask16)0x000F)

static inline __m512 kth_ld(const float *p, int j) {
    return j < 2 ? _mm512_loadu_ps(p + 16 * j) : _mm512_maskz_loadu_ps(KTH_TAIL, p + 32);
}

static inline void kth_st(float *p, int j, __m512 v) {
    if (j < 2)
        _mm512_storeu_ps(p + 16 * j, v);
    else
        _mm512_mask_storeu_ps(p + 32, KTH_TAIL, v);
}

/* numpy's AVX512F float32 exp (simd_exp_f32), lane for lane. */
static inline __m512 kth_exp16(__m512 x) {
    const __m512 zero = _mm512_setzero_ps();
    __mmask16 nan = _mm512_cmp_ps_mask(x, x, _CMP_NEQ_UQ);
    x = _mm512_mask_mov_ps(x, nan, zero);
    __mmask16 big = _mm512_cmp_ps_mask(x, _mm512_set1_ps(88.72283935546875f), _CMP_GE_OQ);
    __mmask16 small = _mm512_cmp_ps_mask(x, _mm512_set1_ps(-103.97208404541015625f), _CMP_LE_OQ);
    x = _mm512_mask_mov_ps(x, nan | big | small, zero);
    __m512 k = _mm512_mul_ps(x, _mm512_set1_ps(1.442695040888963407359924681001892137f));
    k = _mm512_add_ps(k, _mm512_set1_ps(0x1.800000p+23f));
    k = _mm512_sub_ps(k, _mm512_set1_ps(0x1.800000p+23f));
    x = _mm512_fmadd_ps(k, _mm512_set1_ps(-6.93145752e-1f), x);
    x = _mm512_fmadd_ps(k, _mm512_set1_ps(-1.42860677e-6f), x);
    __m512 num = _mm512_fmadd_ps(_mm512_set1_ps(5.082762527590693718096e-04f), x,
                                 _mm512_set1_ps(6.757896990527504603057e-03f));
    num = _mm512_fmadd_ps(num, x, _mm512_set1_ps(5.114512081637298353406e-02f));
    num = _mm512_fmadd_ps(num, x, _mm512_set1_ps(2.473615434895520810817e-01f));
    num = _mm512_fmadd_ps(num, x, _mm512_set1_ps(7.257664613233124478488e-01f));
    num = _mm512_fmadd_ps(num, x, _mm512_set1_ps(9.999999999980870924916e-01f));
    __m512 den = _mm512_fmadd_ps(_mm512_set1_ps(2.159509375685829852307e-02f), x,
                                 _mm512_set1_ps(-2.742335390411667452936e-01f));
    den = _mm512_fmadd_ps(den, x, _mm512_set1_ps(1.0f));
    __m512 p = _mm512_scalef_ps(_mm512_div_ps(num, den), k);
    p = _mm512_mask_mov_ps(p, nan, _mm512_set1_ps(NAN));
    p = _mm512_mask_mov_ps(p, big, _mm512_set1_ps(INFINITY));
    return _mm512_mask_mov_ps(p, small, zero);
}

static inline __m512 kth_sigmoid16(__m512 z) {
    const __m512 one = _mm512_set1_ps(1.0f);
    __m512 e = kth_exp16(_mm512_sub_ps(_mm512_setzero_ps(), z));
    return _mm512_div_ps(one, _mm512_add_ps(e, one));
}

/* In-place sigmoid of n floats. */
static void kth_sigmoid_n(float *a, int n) {
    int i = 0;
    for (; i + 16 <= n; i += 16) _mm512_storeu_ps(a + i, kth_sigmoid16(_mm512_loadu_ps(a + i)));
    if (i < n) {
        __mmask16 m = (__mmask16)((1u << (n - i)) - 1u);
        _mm512_mask_storeu_ps(a + i, m, kth_sigmoid16(_mm512_maskz_loadu_ps(m, a + i)));
    }
}

/* y[k] = chain_d fma(x[k][d], w[d]) (+ b) for 32 samples, 36 outputs; 4 samples at a time. */
static void kth_layer36(const float *x, int xstride, int n_in, const float *w, const float *b, float *y) {
    for (int k0 = 0; k0 < KTH_K; k0 += 4) {
        __m512 acc[4][3];
        for (int s = 0; s < 4; s++)
            for (int j = 0; j < 3; j++) acc[s][j] = _mm512_setzero_ps();
        for (int d = 0; d < n_in; d++) {
            const float *wd = w + (ptrdiff_t)d * KTH_H;
            __m512 w0 = kth_ld(wd, 0), w1 = kth_ld(wd, 1), w2 = kth_ld(wd, 2);
            for (int s = 0; s < 4; s++) {
                __m512 xs = _mm512_set1_ps(x[(ptrdiff_t)(k0 + s) * xstride + d]);
                acc[s][0] = _mm512_fmadd_ps(xs, w0, acc[s][0]);
                acc[s][1] = _mm512_fmadd_ps(xs, w1, acc[s][1]);
                acc[s][2] = _mm512_fmadd_ps(xs, w2, acc[s][2]);
            }
        }
        for (int s = 0; s < 4; s++)
            for (int j = 0; j < 3; j++) {
                __m512 v = acc[s][j];
                if (b) v = _mm512_add_ps(v, kth_ld(b, j));
                kth_st(y + (ptrdiff_t)(k0 + s) * KTH_H, j, v);
            }
    }
}

/* y[k] = chain_j fma(x[k][j], w[j]) + b for 32 samples, 5 outputs (one masked register per sample). */
static void kth_layer5(const float *x, const float *w, const float *b, float *y) {
    const __mmask16 m5 = (__mmask16)0x1F;
    const __m512 bias = _mm512_maskz_loadu_ps(m5, b);
    for (int k0 = 0; k0 < KTH_K; k0 += 8) {
        __m512 acc[8];
        for (int s = 0; s < 8; s++) acc[s] = _mm512_setzero_ps();
        for (int j = 0; j < KTH_H; j++) {
            __m512 wj = _mm512_maskz_loadu_ps(m5, w + j * KTH_A);
            for (int s = 0; s < 8; s++)
                acc[s] = _mm512_fmadd_ps(_mm512_set1_ps(x[(k0 + s) * KTH_H + j]), wj, acc[s]);
        }
        for (int s = 0; s < 8; s++) _mm512_mask_storeu_ps(y + (k0 + s) * KTH_A, m5, _mm512_add_ps(acc[s], bias));
    }
}

/* p[i0 .. i0+NI-1] -= lr * chain_k fma(a[k][i], dz[k]) for rows of 36 (NI a constant: registers). */
#define KTH_GRAD_ROWS(NI)                                                                              \
    do {                                                                                               \
        __m512 acc[NI][3];                                                                             \
        for (int s = 0; s < NI; s++)                                                                   \
            for (int j = 0; j < 3; j++) acc[s][j] = _mm512_setzero_ps();                               \
        for (int k = 0; k < KTH_K; k++) {                                                              \
            const float *dk = dz + k * KTH_H, *ak = a + (ptrdiff_t)k * astride + i0;                   \
            __m512 d0 = kth_ld(dk, 0), d1 = kth_ld(dk, 1), d2 = kth_ld(dk, 2);                         \
            for (int s = 0; s < NI; s++) {                                                             \
                __m512 as = _mm512_set1_ps(ak[s]);                                                     \
                acc[s][0] = _mm512_fmadd_ps(as, d0, acc[s][0]);                                        \
                acc[s][1] = _mm512_fmadd_ps(as, d1, acc[s][1]);                                        \
                acc[s][2] = _mm512_fmadd_ps(as, d2, acc[s][2]);                                        \
            }                                                                                          \
        }                                                                                              \
        for (int s = 0; s < NI; s++) {                                                                 \
            float *pi = p + (ptrdiff_t)(i0 + s) * KTH_H;                                               \
            for (int j = 0; j < 3; j++)                                                                \
                kth_st(pi, j, _mm512_sub_ps(kth_ld(pi, j), _mm512_mul_ps(acc[s][j], lrv)));            \
        }                                                                                              \
    } while (0)

/* p -= lr * chain_k fma(a[k][i], dz[k]) for p (n_a, 36); 4 rows i at a time. */
static void kth_grad36(const float *a, int astride, int n_a, const float *dz, float *p, float lr) {
    const __m512 lrv = _mm512_set1_ps(lr);
    int i0 = 0;
    for (; i0 + 4 <= n_a; i0 += 4) KTH_GRAD_ROWS(4);
    for (; i0 < n_a; i0++) KTH_GRAD_ROWS(1);
}

/* p -= lr * chain_k fma(h[k][i], dz3[k][a]) for p (36, 5): vectors over i, one chain set per action. */
static void kth_grad5(const float *h, const float *dz3, float *p, float lr) {
    __m512 acc[KTH_A][3];
    for (int a = 0; a < KTH_A; a++)
        for (int j = 0; j < 3; j++) acc[a][j] = _mm512_setzero_ps();
    for (int k = 0; k < KTH_K; k++) {
        const float *hk = h + k * KTH_H;
        __m512 h0 = kth_ld(hk, 0), h1 = kth_ld(hk, 1), h2 = kth_ld(hk, 2);
        for (int a = 0; a < KTH_A; a++) {
            __m512 da = _mm512_set1_ps(dz3[k * KTH_A + a]);
            acc[a][0] = _mm512_fmadd_ps(h0, da, acc[a][0]);
            acc[a][1] = _mm512_fmadd_ps(h1, da, acc[a][1]);
            acc[a][2] = _mm512_fmadd_ps(h2, da, acc[a][2]);
        }
    }
    float g[KTH_A][48];
    for (int a = 0; a < KTH_A; a++)
        for (int j = 0; j < 3; j++) _mm512_storeu_ps(g[a] + 16 * j, acc[a][j]);
    for (int i = 0; i < KTH_H; i++)
        for (int a = 0; a < KTH_A; a++) p[i * KTH_A + a] = p[i * KTH_A + a] - g[a][i] * lr;
}
