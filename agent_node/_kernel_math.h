/* Scalar float32 building blocks of the learner kernel, each reproducing the rounding of the
 * torch/numpy operation it replaces (see agent_node/kernel.py for the map).
 *
 * Only IEEE-754 basic operations and fmaf are used, and the file must be compiled with
 * -ffp-contract=off (no implicit fusing): every result is then fixed by the operation order
 * written here, whatever the instruction set the compiler targets. */
#ifndef KTH_KERNEL_MATH_H
#define KTH_KERNEL_MATH_H

#include <math.h>
#include <stdint.h>
#include <string.h>

/* numpy's float32 exp (its AVX512F/AVX2 SIMD routine: Cody-Waite reduction, P5/Q2 rational
 * approximation, scaling by 2^k), for one element. */
static inline float kth_expf(float x) {
    const float xmax = 88.72283935546875f, xmin = -103.97208404541015625f;
    const float log2e = 1.442695040888963407359924681001892137f;
    const float magic = 0x1.800000p+23f;
    const float c1 = -6.93145752e-1f, c2 = -1.42860677e-6f;
    int nan = x != x, big = x >= xmax, small = x <= xmin;
    float xr = (nan | big | small) ? 0.0f : x;
    float k = xr * log2e;
    k = k + magic;
    k = k - magic;
    float r = fmaf(k, c1, xr);
    r = fmaf(k, c2, r);
    float num = fmaf(5.082762527590693718096e-04f, r, 6.757896990527504603057e-03f);
    num = fmaf(num, r, 5.114512081637298353406e-02f);
    num = fmaf(num, r, 2.473615434895520810817e-01f);
    num = fmaf(num, r, 7.257664613233124478488e-01f);
    num = fmaf(num, r, 9.999999999980870924916e-01f);
    float den = fmaf(2.159509375685829852307e-02f, r, -2.742335390411667452936e-01f);
    den = fmaf(den, r, 1.0f);
    float p = num / den;
    /* p * 2^k with one rounding (as vscalefps): the first factor 2^(k/2) keeps p normal, exact. */
    int32_t ki = (int32_t)k, k1 = ki / 2, k2 = ki - k1;
    uint32_t u1 = (uint32_t)(k1 + 127) << 23, u2 = (uint32_t)(k2 + 127) << 23;
    float s1, s2;
    memcpy(&s1, &u1, 4);
    memcpy(&s2, &u2, 4);
    p = (p * s1) * s2;
    p = nan ? x : p;
    p = big ? INFINITY : p;
    return small ? 0.0f : p;
}

/* numpy's in-place 1 / (1 + exp(-z)) of agent_node/qnet.py (a true division). */
static inline float kth_sigmoid(float z) {
    float e = kth_expf(-z);
    return 1.0f / (e + 1.0f);
}

#endif
