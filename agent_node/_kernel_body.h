/* The learner kernel's per-row work, included once per instruction set by _kernel.c with
 * KTH_SUFFIX set (the functions get names like update_row_avx512). Every sum is written in the
 * order torch/MKL/numpy use on the reference machine (agent_node/kernel.py documents each), and
 * the file is compiled with -ffp-contract=off, so the bits do not depend on the target. */

#ifdef KTH_AVX2
#define KTH_SIG_TO kth2_sigmoid_to
#else
/* out[i] = kth_sigmoid(z[i]) for n floats */
static void KTH_FN(sigmoid_to)(const float *z, float *out, int n) {
    for (int i = 0; i < n; i++) out[i] = kth_sigmoid(z[i]);
}
#define KTH_SIG_TO KTH_FN(sigmoid_to)
#endif

/* out[i] = exp(x[i]) (kth_expf), or with sigmoid kth_sigmoid(x[i]), by this build's vector code: for the
 * tests (the kernel's own calls take these registers inside its products). */
static void KTH_FN(map_n)(const float *x, float *out, ptrdiff_t n, int sigmoid) {
    ptrdiff_t i = 0;
#if defined(KTH_AVX2)
    for (; i + 8 <= n; i += 8) {
        const __m256 v = _mm256_loadu_ps(x + i);
        _mm256_storeu_ps(out + i, sigmoid ? kth2_sigmoid8(v) : kth2_exp8(v));
    }
#elif defined(KTH_AVX512)
    for (; i + 16 <= n; i += 16) {
        const __m512 v = _mm512_loadu_ps(x + i);
        _mm512_storeu_ps(out + i, sigmoid ? kth_sigmoid16(v) : kth_exp16(v));
    }
#endif
    for (; i < n; i++) out[i] = sigmoid ? kth_sigmoid(x[i]) : kth_expf(x[i]);
}

/* out[i] = a[i] * b[i] + c[i] rounded once, by this build's multiply-add: for the tests. */
static void KTH_FN(fma_n)(const float *a, const float *b, const float *c, float *out, ptrdiff_t n) {
    for (ptrdiff_t i = 0; i < n; i++) out[i] = KTH_FMAF(a[i], b[i], c[i]);
}

#ifdef KTH_AVX512
#define KTH_MM36 kth_layer36
#define KTH_MM5 kth_layer5
#define KTH_SIG_N kth_sigmoid_n
#define KTH_GRAD36 kth_grad36
#define KTH_GRAD5 kth_grad5
#elif defined(KTH_AVX2)
/* (update32 has a sample-lane version below) */
#else
/* y[k] = chain_d fma(x[k][d], w[d]) (+ b) for 32 samples, 36 outputs: a K = 32 product (MKL's
 * batched gemm: one sequential fma per contraction index from +0, the bias added last). */
static void KTH_FN(mm36)(const float *x, int xstride, int n_in, const float *w, const float *b, float *y) {
    for (int k = 0; k < KTH_K; k++) {
        float acc[KTH_H];
        for (int h = 0; h < KTH_H; h++) acc[h] = 0.0f;
        const float *xk = x + (ptrdiff_t)k * xstride;
        for (int d = 0; d < n_in; d++) {
            const float xd = xk[d], *wd = w + (ptrdiff_t)d * KTH_H;
            for (int h = 0; h < KTH_H; h++) acc[h] = KTH_FMAF(xd, wd[h], acc[h]);
        }
        float *yk = y + (ptrdiff_t)k * KTH_H;
        for (int h = 0; h < KTH_H; h++) yk[h] = b ? acc[h] + b[h] : acc[h];
    }
}

/* The same for 5 outputs of 36 inputs (the output layer); the 32 samples' chains side by side. */
static void KTH_FN(mm5)(const float *x, const float *w, const float *b, float *y) {
    for (int a = 0; a < KTH_A; a++) {
        float acc[KTH_K];
        for (int k = 0; k < KTH_K; k++) acc[k] = 0.0f;
        for (int j = 0; j < KTH_H; j++) {
            const float wj = w[j * KTH_A + a];
            for (int k = 0; k < KTH_K; k++) acc[k] = KTH_FMAF(x[k * KTH_H + j], wj, acc[k]);
        }
        for (int k = 0; k < KTH_K; k++) y[k * KTH_A + a] = acc[k] + b[a];
    }
}

static void KTH_FN(sig_n)(float *a, int n) {
    for (int i = 0; i < n; i++) a[i] = kth_sigmoid(a[i]);
}

/* p -= lr * chain_k fma(a[k][i], dz[k][j]) for p (n_a, 36): a K = 32 gradient product, then SGD. */
static void KTH_FN(grad36)(const float *a, int astride, int n_a, const float *dz, float *p, float lr) {
    for (int i = 0; i < n_a; i++) {
        float g[KTH_H];
        for (int j = 0; j < KTH_H; j++) g[j] = 0.0f;
        for (int k = 0; k < KTH_K; k++) {
            const float ai = a[(ptrdiff_t)k * astride + i], *dk = dz + (ptrdiff_t)k * KTH_H;
            for (int j = 0; j < KTH_H; j++) g[j] = KTH_FMAF(ai, dk[j], g[j]);
        }
        float *pi = p + (ptrdiff_t)i * KTH_H;
        for (int j = 0; j < KTH_H; j++) pi[j] = pi[j] - g[j] * lr;
    }
}

/* The same for p (36, 5), the 36 rows' chains side by side (per action). */
static void KTH_FN(grad5)(const float *h, const float *dz3, float *p, float lr) {
    for (int a = 0; a < KTH_A; a++) {
        float g[KTH_H];
        for (int i = 0; i < KTH_H; i++) g[i] = 0.0f;
        for (int k = 0; k < KTH_K; k++) {
            const float dk = dz3[k * KTH_A + a], *hk = h + (ptrdiff_t)k * KTH_H;
            for (int i = 0; i < KTH_H; i++) g[i] = KTH_FMAF(hk[i], dk, g[i]);
        }
        for (int i = 0; i < KTH_H; i++) p[i * KTH_A + a] = p[i * KTH_A + a] - g[i] * lr;
    }
}
#define KTH_MM36 KTH_FN(mm36)
#define KTH_MM5 KTH_FN(mm5)
#define KTH_SIG_N KTH_FN(sig_n)
#define KTH_GRAD36 KTH_FN(grad36)
#define KTH_GRAD5 KTH_FN(grad5)
#endif

/* One-row product with bias, n_out = H = 36 (MKL's one-row gemm): columns 0-31 take the
 * inputs in blocks of 8 with the running sum c (starting at the bias) as
 * c = (fma(x4, fma(x6, c)) + fma(x5, p7)) + (fma(x0, p2) + fma(x1, p3)), then fma for the
 * inputs past the last block; columns 32-35 are one fma chain starting at the bias. */
static void KTH_FN(layer1_hidden)(const float *x, int n_in, const float *w, const float *b, float *y) {
    float c[32];
    const int nb = n_in / 8;
    for (int h = 0; h < 32; h++) c[h] = b[h];
    for (int blk = 0; blk < nb; blk++) {
        const float *xb = x + 8 * blk, *wb = w + (ptrdiff_t)8 * blk * KTH_H;
        for (int h = 0; h < 32; h++) {
            float cc = KTH_FMAF(xb[6], wb[6 * KTH_H + h], c[h]);
            cc = KTH_FMAF(xb[4], wb[4 * KTH_H + h], cc);
            float d57 = KTH_FMAF(xb[5], wb[5 * KTH_H + h], xb[7] * wb[7 * KTH_H + h]);
            float d02 = KTH_FMAF(xb[0], wb[0 * KTH_H + h], xb[2] * wb[2 * KTH_H + h]);
            float d13 = KTH_FMAF(xb[1], wb[1 * KTH_H + h], xb[3] * wb[3 * KTH_H + h]);
            c[h] = (cc + d57) + (d02 + d13);
        }
    }
    for (int d = 8 * nb; d < n_in; d++)
        for (int h = 0; h < 32; h++) c[h] = KTH_FMAF(x[d], w[(ptrdiff_t)d * KTH_H + h], c[h]);
    float z[KTH_H];
    for (int h = 0; h < 32; h++) z[h] = c[h];
    for (int h = 32; h < KTH_H; h++) {
        float t = b[h];
        for (int d = 0; d < n_in; d++) t = KTH_FMAF(x[d], w[(ptrdiff_t)d * KTH_H + h], t);
        z[h] = t;
    }
    KTH_SIG_TO(z, y, KTH_H);
}

/* One-row output layer, H x 5 (fewer than 400 multiply-adds: torch's plain loop, unfused,
 * from 0, then bias + sum). */
static void KTH_FN(layer1_out)(const float *x, const float *w, const float *b, float *q) {
    float z[KTH_A];
    for (int a = 0; a < KTH_A; a++) {
        float acc = 0.0f;
        for (int j = 0; j < KTH_H; j++) acc = acc + x[j] * w[j * KTH_A + a];
        z[a] = b[a] + acc;
    }
    KTH_SIG_TO(z, q, KTH_A);
}

/* Q-values of one observation by one network (the one-row forward). */
static void KTH_FN(forward1)(const Net *net, int n_in, const float *x, float *h1, float *h2, float *q) {
    KTH_FN(layer1_hidden)(x, n_in, net->w1, net->b1, h1);
    KTH_FN(layer1_hidden)(h1, KTH_H, net->w2, net->b2, h2);
    KTH_FN(layer1_out)(h2, net->w3, net->b3, q);
}

#ifndef KTH_AVX2 /* (kth2_colsum32 there) */
/* torch.sum over the 32 samples of a (32, n) array into out (n,): columns below the last
 * multiple of 16 (of 4 when n < 16) as rows 0-15 plus rows 16-31; the others as four
 * interleaved partial sums (rows j, j+4, ...) added left to right. */
static void KTH_FN(colsum32)(const float *g, int n, float *out) {
    const int vec = n >= 16 ? 32 : 4;
    for (int h = 0; h < n; h++) {
        if (h < vec) {
            float s0 = 0.0f, s1 = 0.0f;
            for (int k = 0; k < 16; k++) s0 = s0 + g[k * n + h];
            for (int k = 16; k < 32; k++) s1 = s1 + g[k * n + h];
            out[h] = s0 + s1;
        } else {
            float s[4] = {0.0f, 0.0f, 0.0f, 0.0f};
            for (int k = 0; k < 32; k++) s[k % 4] = s[k % 4] + g[k * n + h];
            out[h] = ((s[0] + s[1]) + s[2]) + s[3];
        }
    }
}
#endif

/* p -= g * lr elementwise (numpy: grad *= scale; param -= grad). */
static inline void KTH_FN(sgd)(float *p, const float *g, int n, float lr) {
    for (int i = 0; i < n; i++) p[i] = p[i] - g[i] * lr;
}

/* max over the feasible next actions of the target Q (np.max semantics: NaN propagates),
 * 0 when none is feasible or the transition is terminal; then y = r + gamma * q_next. */
static inline float KTH_FN(target_y)(const float *row, int n_in, const float *qt, float gamma) {
    const float *mask = row + 2 * n_in + 2;
    float best = -INFINITY;
    int any = 0;
    for (int a = 0; a < KTH_A; a++) {
        if (mask[a] > 0.5f) {
            any = 1;
            if (qt[a] > best || qt[a] != qt[a]) best = (best != best) ? best : qt[a];
        }
    }
    const float q_next = (any && !(row[2 * n_in + 7] > 0.5f)) ? best : 0.0f;
    return row[2 * n_in + 1] + gamma * q_next;
}

#ifdef KTH_AVX2
/* A network's forward on 32 samples in sample lanes (xT: n_in x 32), its layers into h1T, h2T and qT. */
static inline void KTH_FN(forward32)(const Net *net, int n_in, const float *xT, float *h1T, float *h2T, float *qT) {
    kth2_lanes36(xT, n_in, net->w1, KTH_H, 1, net->b1, h1T);
    kth2_sigmoid_n(h1T, KTH_H * KTH_K);
    kth2_lanes36(h1T, KTH_H, net->w2, KTH_H, 1, net->b2, h2T);
    kth2_sigmoid_n(h2T, KTH_H * KTH_K);
    kth2_lanes5(h2T, net->w3, net->b3, qT);
    kth2_sigmoid_n(qT, KTH_A * KTH_K);
}

/* update32 below with every K = 32 array in sample lanes (f * 32 + k, _kernel_avx2.h), the products and sigmoids
 * element by element the same operations in the same order; transposed to sample rows for the gradient products
 * and the column sums. */
static int KTH_FN(update32)(Net *on, const Net *tg, int n_in, const float *data, int row_len,
                            const int64_t *index, float lr, float gamma, const int64_t *next_index) {
    float xT[KTH_MAXD * KTH_K], nxT[KTH_MAXD * KTH_K];
    float h1T[KTH_H * KTH_K], h2T[KTH_H * KTH_K], qT[KTH_A * KTH_K], y[KTH_K];
    float dz3T[KTH_A * KTH_K], dz2T[KTH_H * KTH_K], dz1T[KTH_H * KTH_K];
    float dz3[KTH_K * KTH_A], dz2[KTH_K * KTH_H], dz1[KTH_K * KTH_H], h2[KTH_K * KTH_H], gb[KTH_H];
    int act[KTH_K];
    const float *obs[KTH_K], *next_obs[KTH_K];
    for (int k = 0; k < KTH_K; k++) {
        const float *row = data + index[k] * (ptrdiff_t)row_len;
        obs[k] = row;
        next_obs[k] = row + n_in;
        const float a = row[2 * n_in];
        if (!(a >= 0.0f && a < (float)KTH_A)) return -1;
        act[k] = (int)a;
    }
    kth2_transpose_rows(obs, KTH_K, n_in, xT, KTH_K);
    kth2_transpose_rows(next_obs, KTH_K, n_in, nxT, KTH_K);
    /* the next update's rows, a quarter at a time (so few misses are outstanding at once) */
    kth_prefetch_rows(data, row_len, next_index, 0, 8);
    /* the target network on the next observations (into h1T, h2T, qT, which the online forward then takes) */
    KTH_FN(forward32)(tg, n_in, nxT, h1T, h2T, qT);
    kth_prefetch_rows(data, row_len, next_index, 8, 16);
    for (int k = 0; k < KTH_K; k++) {
        float qk[KTH_A];
        for (int a = 0; a < KTH_A; a++) qk[a] = qT[a * KTH_K + k];
        y[k] = KTH_FN(target_y)(data + index[k] * (ptrdiff_t)row_len, n_in, qk, gamma);
    }
    KTH_FN(forward32)(on, n_in, xT, h1T, h2T, qT);
    kth_prefetch_rows(data, row_len, next_index, 16, 24);
    const float c = (float)(-2.0 / KTH_K);
    for (int k = 0; k < KTH_K; k++) {
        const float qa = qT[act[k] * KTH_K + k], err = y[k] - qa;
        const float d = ((c * err) * qa) * (1.0f - qa);
        for (int a = 0; a < KTH_A; a++) dz3T[a * KTH_K + k] = dz3[k * KTH_A + a] = 0.0f;
        dz3T[act[k] * KTH_K + k] = dz3[k * KTH_A + act[k]] = d;
    }
    /* dz2 = (dz3 @ w3^T) * h2 * (1 - h2); dz1 = (dz2 @ w2^T) * h1 * (1 - h1): w3^T's (a, h) is w3[h][a] */
    kth2_lanes36(dz3T, KTH_A, on->w3, 1, KTH_A, NULL, dz2T);
    for (int i = 0; i < KTH_K * KTH_H; i++) dz2T[i] = (dz2T[i] * h2T[i]) * (1.0f - h2T[i]);
    kth2_lanes36(dz2T, KTH_H, on->w2, 1, KTH_H, NULL, dz1T);
    for (int i = 0; i < KTH_K * KTH_H; i++) dz1T[i] = (dz1T[i] * h1T[i]) * (1.0f - h1T[i]);
    kth_prefetch_rows(data, row_len, next_index, 24, 32);
    kth2_transpose(dz1T, KTH_K, KTH_H, KTH_K, dz1, KTH_H);
    kth2_transpose(dz2T, KTH_K, KTH_H, KTH_K, dz2, KTH_H);
    kth2_transpose(h2T, KTH_K, KTH_H, KTH_K, h2, KTH_H);
    kth2_grad36(xT, 1, KTH_K, n_in, dz1, on->w1, lr);
    kth2_colsum32(dz1, KTH_H, gb);
    KTH_FN(sgd)(on->b1, gb, KTH_H, lr);
    kth2_grad36(h1T, 1, KTH_K, KTH_H, dz2, on->w2, lr);
    kth2_colsum32(dz2, KTH_H, gb);
    KTH_FN(sgd)(on->b2, gb, KTH_H, lr);
    kth2_grad5(h2, dz3, on->w3, lr);
    kth2_colsum32(dz3, KTH_A, gb);
    KTH_FN(sgd)(on->b3, gb, KTH_A, lr);
    return 0;
}
#else
/* One learner's SGD step on its K = 32 samples (replay minibatch). Returns -1 on a bad action. */
static int KTH_FN(update32)(Net *on, const Net *tg, int n_in, const float *data, int row_len,
                            const int64_t *index, float lr, float gamma, const int64_t *next_index) {
    float h1t[KTH_K * KTH_H], h2t[KTH_K * KTH_H], qt[KTH_K * KTH_A];
    float x[KTH_K * KTH_MAXD], nx[KTH_K * KTH_MAXD];
    float h1[KTH_K * KTH_H], h2[KTH_K * KTH_H], dz3[KTH_K * KTH_A];
    float dz2[KTH_K * KTH_H], dz1[KTH_K * KTH_H], y[KTH_K];
    float w2t[KTH_H * KTH_H], w3t[KTH_A * KTH_H], gb[KTH_H];
    int act[KTH_K];
    kth_prefetch_rows(data, row_len, next_index, 0, KTH_K); /* the next update's rows */
    for (int k = 0; k < KTH_K; k++) {
        const float *row = data + index[k] * (ptrdiff_t)row_len;
        memcpy(x + k * n_in, row, sizeof(float) * n_in);
        memcpy(nx + k * n_in, row + n_in, sizeof(float) * n_in);
        const float a = row[2 * n_in];
        if (!(a >= 0.0f && a < (float)KTH_A)) return -1;
        act[k] = (int)a;
    }
    KTH_MM36(nx, n_in, n_in, tg->w1, tg->b1, h1t);
    KTH_SIG_N(h1t, KTH_K * KTH_H);
    KTH_MM36(h1t, KTH_H, KTH_H, tg->w2, tg->b2, h2t);
    KTH_SIG_N(h2t, KTH_K * KTH_H);
    KTH_MM5(h2t, tg->w3, tg->b3, qt);
    KTH_SIG_N(qt, KTH_K * KTH_A);
    for (int k = 0; k < KTH_K; k++)
        y[k] = KTH_FN(target_y)(data + index[k] * (ptrdiff_t)row_len, n_in, qt + k * KTH_A, gamma);
    KTH_MM36(x, n_in, n_in, on->w1, on->b1, h1);
    KTH_SIG_N(h1, KTH_K * KTH_H);
    KTH_MM36(h1, KTH_H, KTH_H, on->w2, on->b2, h2);
    KTH_SIG_N(h2, KTH_K * KTH_H);
    KTH_MM5(h2, on->w3, on->b3, dz3); /* q, then dL/dz3 */
    KTH_SIG_N(dz3, KTH_K * KTH_A);
    const float c = (float)(-2.0 / KTH_K);
    for (int k = 0; k < KTH_K; k++) {
        float *qk = dz3 + k * KTH_A;
        const float qa = qk[act[k]], err = y[k] - qa;
        const float d = ((c * err) * qa) * (1.0f - qa);
        for (int a = 0; a < KTH_A; a++) qk[a] = 0.0f;
        qk[act[k]] = d;
    }
    for (int j = 0; j < KTH_H; j++)
        for (int a = 0; a < KTH_A; a++) w3t[a * KTH_H + j] = on->w3[j * KTH_A + a];
    for (int i = 0; i < KTH_H; i++)
        for (int j = 0; j < KTH_H; j++) w2t[j * KTH_H + i] = on->w2[i * KTH_H + j];
    /* dz2 = (dz3 @ w3^T) * h2 * (1 - h2); dz1 = (dz2 @ w2^T) * h1 * (1 - h1) */
    KTH_MM36(dz3, KTH_A, KTH_A, w3t, NULL, dz2);
    for (int i = 0; i < KTH_K * KTH_H; i++) dz2[i] = (dz2[i] * h2[i]) * (1.0f - h2[i]);
    KTH_MM36(dz2, KTH_H, KTH_H, w2t, NULL, dz1);
    for (int i = 0; i < KTH_K * KTH_H; i++) dz1[i] = (dz1[i] * h1[i]) * (1.0f - h1[i]);
    KTH_GRAD36(x, n_in, n_in, dz1, on->w1, lr);
    KTH_FN(colsum32)(dz1, KTH_H, gb);
    KTH_FN(sgd)(on->b1, gb, KTH_H, lr);
    KTH_GRAD36(h1, KTH_H, KTH_H, dz2, on->w2, lr);
    KTH_FN(colsum32)(dz2, KTH_H, gb);
    KTH_FN(sgd)(on->b2, gb, KTH_H, lr);
    KTH_GRAD5(h2, dz3, on->w3, lr);
    KTH_FN(colsum32)(dz3, KTH_A, gb);
    KTH_FN(sgd)(on->b3, gb, KTH_A, lr);
    return 0;
}

#endif

/* dz1[h] = sum_j dz2[j] * w2[h][j] for one row (MKL's one-row transposed gemv, H = 36): 16
 * lanes, lane l = fma(x[l+17], p[l+1]) (lane 0 first adds p0 by fma(x1, p0)), a halving
 * reduction, then fma for index 33 and unfused adds of the products 35 and 34. */
static void KTH_FN(back1_hidden)(const float *dz2, const float *w2, float *out) {
    for (int h = 0; h < KTH_H; h++) {
        const float *w = w2 + h * KTH_H;
        float v[16];
        v[0] = KTH_FMAF(dz2[17], w[17], KTH_FMAF(dz2[1], w[1], dz2[0] * w[0]));
        for (int l = 1; l < 16; l++) v[l] = KTH_FMAF(dz2[l + 17], w[l + 17], dz2[l + 1] * w[l + 1]);
        for (int s = 8; s >= 1; s /= 2)
            for (int l = 0; l < s; l++) v[l] = v[l] + v[l + s];
        float r = KTH_FMAF(dz2[33], w[33], v[0]);
        r = r + dz2[35] * w[35];
        out[h] = r + dz2[34] * w[34];
    }
}

/* One learner's SGD step on one transition (online learning; K = 1 shapes throughout). */
static int KTH_FN(update1)(Net *on, const Net *tg, int n_in, const float *row, float lr, float gamma) {
    float h1[KTH_H], h2[KTH_H], q[KTH_A], dz2[KTH_H], dz1[KTH_H];
    const float a = row[2 * n_in];
    if (!(a >= 0.0f && a < (float)KTH_A)) return -1;
    const int act = (int)a;
    KTH_FN(forward1)(tg, n_in, row + n_in, h1, h2, q);
    const float yv = KTH_FN(target_y)(row, n_in, q, gamma);
    KTH_FN(forward1)(on, n_in, row, h1, h2, q);
    const float qa = q[act], err = yv - qa;
    const float d = ((-2.0f * err) * qa) * (1.0f - qa);
    for (int h = 0; h < KTH_H; h++) {
        /* dz3 @ w3^T: a plain loop (under 400 multiply-adds), unfused from 0 */
        float acc = 0.0f;
        for (int b = 0; b < KTH_A; b++) acc = acc + (b == act ? d : 0.0f) * on->w3[h * KTH_A + b];
        dz2[h] = (acc * h2[h]) * (1.0f - h2[h]);
    }
    KTH_FN(back1_hidden)(dz2, on->w2, dz1);
    for (int h = 0; h < KTH_H; h++) dz1[h] = (dz1[h] * h1[h]) * (1.0f - h1[h]);
    const float *x = row;
    for (int d0 = 0; d0 < n_in; d0++)
        for (int h = 0; h < KTH_H; h++) on->w1[d0 * KTH_H + h] = on->w1[d0 * KTH_H + h] - (x[d0] * dz1[h]) * lr;
    for (int h = 0; h < KTH_H; h++) on->b1[h] = on->b1[h] - dz1[h] * lr;
    for (int i = 0; i < KTH_H; i++)
        for (int j = 0; j < KTH_H; j++) on->w2[i * KTH_H + j] = on->w2[i * KTH_H + j] - (h1[i] * dz2[j]) * lr;
    for (int h = 0; h < KTH_H; h++) on->b2[h] = on->b2[h] - dz2[h] * lr;
    for (int i = 0; i < KTH_H; i++)
        on->w3[i * KTH_A + act] = on->w3[i * KTH_A + act] - (h2[i] * d) * lr;
    on->b3[act] = on->b3[act] - d * lr;
    return 0;
}

#undef KTH_MM36
#undef KTH_MM5
#undef KTH_SIG_N
#undef KTH_GRAD36
#undef KTH_GRAD5
#undef KTH_SIG_TO
