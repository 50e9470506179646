/* Scalar float32 building blocks of the learner kernel, each reproducing the rounding of the
 * torch/numpy operation it replaces (see agent_node/kernel.py for the map).
 *
 * Only IEEE-754 basic operations and fused multiply-adds are used, and the file must be compiled
 * with -ffp-contract=off (no implicit fusing): every result is then fixed by the operation order
 * written here, whatever the instruction set the compiler targets.
 *
 * The first part is shared; the second is included once per build by _kernel.c, with KTH_SUFFIX
 * (the build's name) and KTH_FMAF (its fused multiply-add: fmaf, one instruction where the build
 * has FMA, or kth_fma_exact) set. */
#ifndef KTH_KERNEL_MATH_H
#define KTH_KERNEL_MATH_H

#include <math.h>
#include <stdint.h>
#include <string.h>

#define KTH_CAT2(a, b) a##_##b
#define KTH_CAT(a, b) KTH_CAT2(a, b)
#define KTH_FN(name) KTH_CAT(name, KTH_SUFFIX)

/* fmaf(a, b, c), the same bits, without an FMA instruction (baseline x86-64, where fmaf is a libm
 * call that switches the rounding mode). a * b is exact in double (24 + 24 bits <= 53); the sum
 * s = p + c rounded to nearest and its exact error e (TwoSum) give the sum rounded to odd: s where
 * exact or odd, else s's neighbour towards p + c; rounding that to float is the correctly rounded
 * a * b + c (rounding to odd with 53 >= 2 * 24 + 2 bits, then to nearest: Boldo & Melquiond 2008).
 * Integer steps only where SSE2 has them (no 64-bit compare), so that the compiler vectorises it
 * in double lanes. Inf and NaN: s as it is. */
static inline float kth_fma_exact(float a, float b, float c) {
    const double p = (double)a * (double)b, z = (double)c;
    const double s = p + z;
    const double pz = s - z, zz = s - pz;
    const double e = (p - pz) + (z - zz);
    uint64_t u, ue;
    memcpy(&u, &s, 8);
    memcpy(&ue, &e, 8);
    const uint64_t e2 = ue << 1; /* |e|'s bits: non-zero where the sum was inexact */
    const uint64_t inexact = (e2 | (0 - e2)) >> 63;
    const uint64_t finite = 1 ^ (((u & 0x7ff0000000000000ull) + (1ull << 52)) >> 63);
    const uint64_t move = 0 - (inexact & finite & ~u & 1); /* all ones where s is even and inexact */
    /* one unit in the last place away from 0 where e has the sign of s (+1), towards 0 where not (-1) */
    const uint64_t step = (0 - ((u ^ ue) >> 63)) | 1;
    u += step & move;
    double odd;
    memcpy(&odd, &u, 8);
    return (float)odd;
}

/* This build's float32 exp and sigmoid (kth_expf_avx2, ...). */
#define kth_expf KTH_FN(kth_expf)
#define kth_sigmoid KTH_FN(kth_sigmoid)

#endif

#ifdef KTH_SUFFIX
/* numpy's float32 exp (its AVX512F/AVX2 SIMD routine: Cody-Waite reduction, P5/Q2 rational
 * approximation, scaling by 2^k), for one element. */
static inline float kth_expf(float x) {
    const float xmax = 88.72283935546875f, xmin = -103.97208404541015625f;
    const float log2e = 1.442695040888963407359924681001892137f;
    const float magic = 0x1.800000p+23f;
    const float c1 = -6.93145752e-1f, c2 = -1.42860677e-6f;
    int nan = x != x, big = x >= xmax, small = x <= xmin;
    /* x, or +0 where special, and the special results below, by masks: a loop over kth_expf stays
     * branch-free and vectorises (the division may not be speculated past a branch) */
    uint32_t ux, uxr;
    memcpy(&ux, &x, 4);
    const uint32_t special = 0u - (uint32_t)(nan | big | small);
    uxr = ux & ~special;
    float xr;
    memcpy(&xr, &uxr, 4);
    float k = xr * log2e;
    k = k + magic;
    k = k - magic;
    float r = KTH_FMAF(k, c1, xr);
    r = KTH_FMAF(k, c2, r);
    float num = KTH_FMAF(5.082762527590693718096e-04f, r, 6.757896990527504603057e-03f);
    num = KTH_FMAF(num, r, 5.114512081637298353406e-02f);
    num = KTH_FMAF(num, r, 2.473615434895520810817e-01f);
    num = KTH_FMAF(num, r, 7.257664613233124478488e-01f);
    num = KTH_FMAF(num, r, 9.999999999980870924916e-01f);
    float den = KTH_FMAF(2.159509375685829852307e-02f, r, -2.742335390411667452936e-01f);
    den = KTH_FMAF(den, r, 1.0f);
    float p = num / den;
    /* p * 2^k with one rounding (as vscalefps): the first factor 2^(k/2) keeps p normal, exact. */
    int32_t ki = (int32_t)k, k1 = ki / 2, k2 = ki - k1;
    uint32_t u1 = (uint32_t)(k1 + 127) << 23, u2 = (uint32_t)(k2 + 127) << 23;
    float s1, s2;
    memcpy(&s1, &u1, 4);
    memcpy(&s2, &u2, 4);
    p = (p * s1) * s2;
    /* x for NaN, +inf above xmax, +0 below xmin */
    uint32_t up;
    memcpy(&up, &p, 4);
    up = (up & ~special) | (ux & (0u - (uint32_t)nan)) | (0x7f800000u & (0u - (uint32_t)big));
    memcpy(&p, &up, 4);
    return p;
}

/* numpy's in-place 1 / (1 + exp(-z)) of agent_node/qnet.py (a true division). */
static inline float kth_sigmoid(float z) {
    float e = kth_expf(-z);
    return 1.0f / (e + 1.0f);
}
#endif
