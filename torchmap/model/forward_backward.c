/* The compiled two-state forward-backward pass of torchmap.model.native (see its docstring).  */
/* native.py compiles this file once per machine and source version (cc -O3 -fopenmp, into    */
/* $TORCHMAP_CACHE, named by a hash of this text) and loads it with ctypes.                    */

#include <math.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <xmmintrin.h>
#define TM_AVX2 __attribute__((target("avx2,fma")))
#define TM_AVX512 __attribute__((target("avx512f,avx512dq,avx512vl,avx512bw,avx2,fma")))
/* 2 = AVX-512, 1 = AVX2 + FMA, 0 = the compiler's baseline (SSE2 on x86-64) */
static int tm_level(void) {
#ifdef TM_LEVEL
  return TM_LEVEL; /* fixed at build time (for measurements) */
#endif
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl")
      && __builtin_cpu_supports("avx512bw")) return 2;
  return (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) ? 1 : 0;
}
/* float32 passes flush subnormals to zero (values below 2^-126 of a normalised message, i.e.  */
/* terms that cannot change a float32 result), so that no step takes the slow subnormal path. */
#define TM_FTZ_ON unsigned int csr_ = _mm_getcsr(); _mm_setcsr(csr_ | 0x8040);
#define TM_FTZ_OFF _mm_setcsr(csr_);
#else
#define TM_AVX2
#define TM_AVX512
static int tm_level(void) { return 0; }
#define TM_FTZ_ON
#define TM_FTZ_OFF
#endif

/* Inputs, one of two kinds:                                                                   */
/* - ratios (hmm.ScaledEmission): one number per step, r >= +0: q_occ = 1, q_free = r;         */
/*   r <= -0 (sign bit set): q_occ = -r, q_free = 1;                                           */
/* - log-emission pairs (e0, e1) per step, turned into that ratio on the way in:               */
/*   r = +-exp(-|e0 - e1|) with the sign of e0 - e1 (-0 keeps an impossible occupied state),   */
/*   log_scale = sum_t max(e0, e1), both in registers (a vectorised exp), so the pairs are     */
/*   read once and nothing but the outputs is written.                                         */
/* The recursions run in probability space, W cells side by side in one vector (8 float64 or  */
/* 16 float32 lanes with AVX-512, 4 or 8 with AVX2 and the baseline, picked at run time):      */
/* - messages are not normalised by a division: every K steps (see tm_every: every step when   */
/*   transitions are extreme, up to 256 steps in float64) they are multiplied by the power of  */
/*   two that brings their sum into [1, 2) (exact, integer operations on the exponent; counted */
/*   for the likelihood), so the check is off the recursion's critical path;                   */
/* - each step's xi terms are normalised by their own sum (p(y) times that step's scale        */
/*   factors, so no scale needs to be remembered); the log-likelihood and the log_scale        */
/*   accumulate in float64 in both precisions, and so do the xi sums (float32: over chunks of  */
/*   TM_CHUNK steps summed in float32).                                                        */
/* - the input is read row by row (each cell's steps are contiguous), W values of W rows at a  */
/*   time transposed in registers, and the next block's rows are prefetched meanwhile.         */
/* ll includes the log_scale of pairs; for ratio inputs the caller adds it.                    */
/* Two lane sets: 64-byte vectors (8 float64 / 16 float32 lanes) for AVX-512, 32-byte ones    */
/* (4 / 8 lanes) for AVX2 and the baseline, whose 16 registers the wide set would overflow.    */
/* The block code below is written in the names VD, VL, BD, BL, GD, WD, TRD, EVD, ODD         */
/* (float64 lanes) and VF, VI, BF, BI, GF, WF, TRF, EVF, ODF, HF (float32 lanes), defined to   */
/* one set before each instantiation.                                                          */
typedef double tm_d8 __attribute__((vector_size(64)));
typedef int64_t tm_l8 __attribute__((vector_size(64)));
typedef float tm_f16 __attribute__((vector_size(64)));
typedef int32_t tm_i16 __attribute__((vector_size(64)));
typedef double tm_d4 __attribute__((vector_size(32)));
typedef int64_t tm_l4 __attribute__((vector_size(32)));
typedef float tm_f8 __attribute__((vector_size(32)));
typedef float tm_f4 __attribute__((vector_size(16)));
typedef int32_t tm_i8 __attribute__((vector_size(32)));
#define TM_LN2 0.69314718055994530942
#define TM_B4(c) {c, c, c, c}
#define TM_B8(c) {c, c, c, c, c, c, c, c}
#define TM_B16(c) {c, c, c, c, c, c, c, c, c, c, c, c, c, c, c, c}
/* blend: where mask (all ones) take A else B, bitwise, exact */
#define TM_SEL(V, VI, M, A, B) ((V)(((M) & (VI)(A)) | (~(M) & (VI)(B))))
/* 4 / 8 / 16 lanes of P[k][I], P an array of row pointers */
#define TM_G4(P, I) {P[0][I], P[1][I], P[2][I], P[3][I]}
#define TM_G8(P, I) {P[0][I], P[1][I], P[2][I], P[3][I], P[4][I], P[5][I], P[6][I], P[7][I]}
#define TM_G16(P, I) {P[0][I], P[1][I], P[2][I], P[3][I], P[4][I], P[5][I], P[6][I], P[7][I], \
                      P[8][I], P[9][I], P[10][I], P[11][I], P[12][I], P[13][I], P[14][I], P[15][I]}

/* exp(x) for x <= 0 (-inf gives 0), float64: Cody-Waite reduction by ln 2, degree-13 Taylor   */
/* polynomial (truncation 4e-18 on |r| <= ln2/2), 2^n in two factors so that subnormal         */
/* results round once. Within 2 ulp of the correctly rounded value. NaN gives garbage (the     */
/* caller counts NaN inputs itself).                                                           */
#define TM_EXPN_D(X) ({                                                                          \
    const VD x_ = TM_SEL(VD, VL, (X) < BD(-746.0), BD(-746.0), (X));                    \
    const VD k_ = x_ * BD(1.4426950408889634074) + BD(0x1.8p52);                              \
    const VL n_ = (VL)k_ - (VL)BD(0x1.8p52);                                            \
    const VD nd_ = k_ - BD(0x1.8p52);                                                         \
    const VD r_ = (x_ - nd_ * BD(6.93147180369123816490e-01)) - nd_ * BD(1.90821492927058770002e-10); \
    const VD r2_ = r_ * r_, r4_ = r2_ * r2_;                                                  \
    const VD p01_ = BD(1.0) + r_, p23_ = BD(0.5) + r_ * BD(1.0 / 6);                          \
    const VD p45_ = BD(1.0 / 24) + r_ * BD(1.0 / 120), p67_ = BD(1.0 / 720) + r_ * BD(1.0 / 5040); \
    const VD p89_ = BD(1.0 / 40320) + r_ * BD(1.0 / 362880);                                  \
    const VD pab_ = BD(1.0 / 3628800) + r_ * BD(1.0 / 39916800);                              \
    const VD pcd_ = BD(1.0 / 479001600) + r_ * BD(1.0 / 6227020800);                          \
    const VD s0_ = (p01_ + p23_ * r2_) + (p45_ + p67_ * r2_) * r4_;                           \
    const VD s1_ = (p89_ + pab_ * r2_) + pcd_ * r4_;                                          \
    const VD p_ = s0_ + s1_ * (r4_ * r4_);                                                    \
    const VL h_ = n_ >> 1;                                                                    \
    p_ * (VD)((h_ + BL(1023)) << 52) * (VD)((n_ - h_ + BL(1023)) << 52); })

/* exp(x) for x <= 0, float32: the same scheme, degree-7 polynomial (truncation 5e-9).         */
#define TM_EXPN_F(X) ({                                                                          \
    const VF x_ = TM_SEL(VF, VI, (X) < BF(-104.0f), BF(-104.0f), (X));             \
    const VF k_ = x_ * BF(1.44269504f) + BF(0x1.8p23f);                                    \
    const VI n_ = (VI)k_ - (VI)BF(0x1.8p23f);                                       \
    const VF nd_ = k_ - BF(0x1.8p23f);                                                      \
    const VF r_ = (x_ - nd_ * BF(0.693359375f)) - nd_ * BF(-2.12194440e-4f);               \
    const VF r2_ = r_ * r_;                                                                  \
    const VF p01_ = BF(1.0f) + r_, p23_ = BF(0.5f) + r_ * BF(1.0f / 6);                   \
    const VF p45_ = BF(1.0f / 24) + r_ * BF(1.0f / 120), p67_ = BF(1.0f / 720) + r_ * BF(1.0f / 5040); \
    const VF p_ = (p01_ + p23_ * r2_) + (p45_ + p67_ * r2_) * (r2_ * r2_);                   \
    const VI h_ = n_ >> 1;                                                                   \
    p_ * (VF)((h_ + BI(127)) << 23) * (VF)((n_ - h_ + BI(127)) << 23); })

/* (q_occ, q_free) of a ratio vector: m = sign-bit mask, a = |v| */
#define TM_Q(V, VI, SH, MAXI, ONE, R, Q0, Q1) do { const VI b_ = (VI)(R); const VI m_ = b_ >> SH;    \
    const V a_ = (V)(b_ & (MAXI)); Q0 = TM_SEL(V, VI, m_, a_, ONE); Q1 = TM_SEL(V, VI, m_, ONE, a_); } while (0)

/* Two-vector shuffles with constant lane indices (index >= lanes: from the second vector).    */
#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
#define TM_SHUF(a, b, MT, ...) __builtin_shufflevector(a, b, __VA_ARGS__)
#else
#define TM_SHUF(a, b, MT, ...) __builtin_shuffle(a, b, (MT){__VA_ARGS__})
#endif
/* In-place transposes of a square tile v[W] of W-lane vectors (log2 W rounds of block swaps). */
#define TM_TR4(V, MT, v) do { \
    { const V a_ = (v)[0], b_ = (v)[1]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 4, 2, 6); (v)[1] = TM_SHUF(a_, b_, MT, 1, 5, 3, 7); } \
    { const V a_ = (v)[2], b_ = (v)[3]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 4, 2, 6); (v)[3] = TM_SHUF(a_, b_, MT, 1, 5, 3, 7); } \
    { const V a_ = (v)[0], b_ = (v)[2]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 4, 5); (v)[2] = TM_SHUF(a_, b_, MT, 2, 3, 6, 7); } \
    { const V a_ = (v)[1], b_ = (v)[3]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 4, 5); (v)[3] = TM_SHUF(a_, b_, MT, 2, 3, 6, 7); } \
  } while (0)
#define TM_TR8(V, MT, v) do { \
    { const V a_ = (v)[0], b_ = (v)[1]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 8, 2, 10, 4, 12, 6, 14); (v)[1] = TM_SHUF(a_, b_, MT, 1, 9, 3, 11, 5, 13, 7, 15); } \
    { const V a_ = (v)[2], b_ = (v)[3]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 8, 2, 10, 4, 12, 6, 14); (v)[3] = TM_SHUF(a_, b_, MT, 1, 9, 3, 11, 5, 13, 7, 15); } \
    { const V a_ = (v)[4], b_ = (v)[5]; (v)[4] = TM_SHUF(a_, b_, MT, 0, 8, 2, 10, 4, 12, 6, 14); (v)[5] = TM_SHUF(a_, b_, MT, 1, 9, 3, 11, 5, 13, 7, 15); } \
    { const V a_ = (v)[6], b_ = (v)[7]; (v)[6] = TM_SHUF(a_, b_, MT, 0, 8, 2, 10, 4, 12, 6, 14); (v)[7] = TM_SHUF(a_, b_, MT, 1, 9, 3, 11, 5, 13, 7, 15); } \
    { const V a_ = (v)[0], b_ = (v)[2]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 8, 9, 4, 5, 12, 13); (v)[2] = TM_SHUF(a_, b_, MT, 2, 3, 10, 11, 6, 7, 14, 15); } \
    { const V a_ = (v)[1], b_ = (v)[3]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 8, 9, 4, 5, 12, 13); (v)[3] = TM_SHUF(a_, b_, MT, 2, 3, 10, 11, 6, 7, 14, 15); } \
    { const V a_ = (v)[4], b_ = (v)[6]; (v)[4] = TM_SHUF(a_, b_, MT, 0, 1, 8, 9, 4, 5, 12, 13); (v)[6] = TM_SHUF(a_, b_, MT, 2, 3, 10, 11, 6, 7, 14, 15); } \
    { const V a_ = (v)[5], b_ = (v)[7]; (v)[5] = TM_SHUF(a_, b_, MT, 0, 1, 8, 9, 4, 5, 12, 13); (v)[7] = TM_SHUF(a_, b_, MT, 2, 3, 10, 11, 6, 7, 14, 15); } \
    { const V a_ = (v)[0], b_ = (v)[4]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 8, 9, 10, 11); (v)[4] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 12, 13, 14, 15); } \
    { const V a_ = (v)[1], b_ = (v)[5]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 8, 9, 10, 11); (v)[5] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 12, 13, 14, 15); } \
    { const V a_ = (v)[2], b_ = (v)[6]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 8, 9, 10, 11); (v)[6] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 12, 13, 14, 15); } \
    { const V a_ = (v)[3], b_ = (v)[7]; (v)[3] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 8, 9, 10, 11); (v)[7] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 12, 13, 14, 15); } \
  } while (0)
#define TM_TR16(V, MT, v) do { \
    { const V a_ = (v)[0], b_ = (v)[1]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[1] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[2], b_ = (v)[3]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[3] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[4], b_ = (v)[5]; (v)[4] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[5] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[6], b_ = (v)[7]; (v)[6] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[7] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[8], b_ = (v)[9]; (v)[8] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[9] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[10], b_ = (v)[11]; (v)[10] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[11] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[12], b_ = (v)[13]; (v)[12] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[13] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[14], b_ = (v)[15]; (v)[14] = TM_SHUF(a_, b_, MT, 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30); (v)[15] = TM_SHUF(a_, b_, MT, 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31); } \
    { const V a_ = (v)[0], b_ = (v)[2]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[2] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[1], b_ = (v)[3]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[3] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[4], b_ = (v)[6]; (v)[4] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[6] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[5], b_ = (v)[7]; (v)[5] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[7] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[8], b_ = (v)[10]; (v)[8] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[10] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[9], b_ = (v)[11]; (v)[9] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[11] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[12], b_ = (v)[14]; (v)[12] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[14] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[13], b_ = (v)[15]; (v)[13] = TM_SHUF(a_, b_, MT, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29); (v)[15] = TM_SHUF(a_, b_, MT, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31); } \
    { const V a_ = (v)[0], b_ = (v)[4]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[4] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[1], b_ = (v)[5]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[5] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[2], b_ = (v)[6]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[6] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[3], b_ = (v)[7]; (v)[3] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[7] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[8], b_ = (v)[12]; (v)[8] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[12] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[9], b_ = (v)[13]; (v)[9] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[13] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[10], b_ = (v)[14]; (v)[10] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[14] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[11], b_ = (v)[15]; (v)[11] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27); (v)[15] = TM_SHUF(a_, b_, MT, 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31); } \
    { const V a_ = (v)[0], b_ = (v)[8]; (v)[0] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[8] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[1], b_ = (v)[9]; (v)[1] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[9] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[2], b_ = (v)[10]; (v)[2] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[10] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[3], b_ = (v)[11]; (v)[3] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[11] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[4], b_ = (v)[12]; (v)[4] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[12] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[5], b_ = (v)[13]; (v)[5] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[13] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[6], b_ = (v)[14]; (v)[6] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[14] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
    { const V a_ = (v)[7], b_ = (v)[15]; (v)[7] = TM_SHUF(a_, b_, MT, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23); (v)[15] = TM_SHUF(a_, b_, MT, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31); } \
  } while (0)

/* The even / odd lanes of the concatenation of a and b (pairs (e0, e1) split by state). */
#define TM_EVEN4(a, b, MT) TM_SHUF(a, b, MT, 0, 2, 4, 6)
#define TM_ODD4(a, b, MT) TM_SHUF(a, b, MT, 1, 3, 5, 7)
#define TM_EVEN8(a, b, MT) TM_SHUF(a, b, MT, 0, 2, 4, 6, 8, 10, 12, 14)
#define TM_ODD8(a, b, MT) TM_SHUF(a, b, MT, 1, 3, 5, 7, 9, 11, 13, 15)
#define TM_EVEN16(a, b, MT) TM_SHUF(a, b, MT, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30)
#define TM_ODD16(a, b, MT) TM_SHUF(a, b, MT, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31)
/* One step of log-emission pairs (E0, E1: W cells) to the signed ratio R, adding to the      */
/* block's log_scale (ls) and NaN count (bad).                                                */
#define TM_PAIR_D(E0, E1, R) do { const VD e0p_ = (E0), e1p_ = (E1), d_ = e0p_ - e1p_; \
    ls += TM_SEL(VD, VL, e0p_ >= e1p_, e0p_, e1p_); bad -= (d_ != d_); \
    const VL sg_ = (VL)d_ & ~maxi; R = (VD)((VL)TM_EXPN_D((VD)((VL)d_ | ~maxi)) | sg_); } while (0)
/* float32: the log_scale in two float64 halves (lsl, lsh) */
#define TM_PAIR_F(E0, E1, R) do { const VF e0p_ = (E0), e1p_ = (E1), d_ = e0p_ - e1p_; \
    TM_ADD_HALVES(TM_SEL(VF, VI, e0p_ >= e1p_, e0p_, e1p_), lsl, lsh); bad -= (d_ != d_); \
    const VI sg_ = (VI)d_ & ~maxi; R = (VF)((VI)TM_EXPN_F((VF)((VI)d_ | ~maxi)) | sg_); } while (0)
/* LO += float64 of the lower half of the float32 vector V, HI += of its upper half */
#define TM_ADD_HALVES(V, LO, HI) do { const VF v_ = (V); HF h_[2]; memcpy(h_, &v_, sizeof h_); \
    LO += __builtin_convertvector(h_[0], VD); HI += __builtin_convertvector(h_[1], VD); } while (0)

/* E = the biased exponent of the positive vector S, F = the power of two 2^(bias - E) that    */
/* brings S into [1, 2) (exact); float64 and float32 lanes.                                    */
#define TM_POW2_D(S, E, F) const VL E = ((VL)(S) >> 52) & BL(0x7ff); const VD F = (VD)((BL(2046) - E) << 52)
#define TM_POW2_F(S, E, F) const VI E = ((VI)(S) >> 23) & BI(0xff); const VF F = (VF)((BI(254) - E) << 23)
/* The next block's rows (contiguous: W rows of T steps of E, times 2 for pairs) are fetched  */
/* into L2 while this block's forward pass runs, a T-th of them per step. Into L2, not L1: the */
/* block's three T-vector buffers and the next block's rows (19 + 13 kB at T = 100) would fill */
/* Zen 4's 32 kB L1, and rows fetched into L1 were evicted before the tile loads read them     */
/* (perf: a fifth of the float32 pairs pass on those loads; 0.80-0.84x its time into L2).      */
#define TM_PREFETCH_SETUP(E, PAIRS) \
  const uintptr_t pf_ = (uintptr_t)in + (uintptr_t)((n0 + W) * T * (PAIRS ? 2 : 1) * (int64_t)sizeof(E)); \
  const int64_t pf_step_ = ((int64_t)(W * T * (PAIRS ? 2 : 1) * sizeof(E) / 64) + T - 1) / T
#define TM_PREFETCH_STEP(t) \
  for (int64_t j_ = 0; j_ < pf_step_; ++j_) __builtin_prefetch((const void*)(pf_ + 64 * ((t) * pf_step_ + j_)), 0, 2)

/* How often a block renormalises its messages: every K steps instead of every step, so that   */
/* the check is off the recursion's critical path most of the time. One step shrinks the sum of */
/* the forward messages by at most amin, the smallest transition probability of the block      */
/* (the state whose ratio is 1 keeps sum_i x_i A_ij >= amin sum x), and the larger backward     */
/* message by at most amin^2 (b_min / b_max >= amin after any step). K is chosen so that        */
/* BUDGET bits of shrinkage at most separate two checks: a forward times a backward message,   */
/* times amin^2, then stays far above the smallest normal number (float64 budget 300 bits,     */
/* float32 30). Messages are brought back into [1, 2) at a check by a power of two (exact).    */
/* A block with amin = 0 or below 2^-BUDGET/2 checks every step.                               */
static inline int64_t tm_every(double amin, int per_step, double budget) {
  if (!(amin > 0.0)) return 1;
  const double bits = per_step * (1.0 - log2(amin)); /* one bit of margin for round-off */
  const double k = budget / bits;
  return k < 1.0 ? 1 : (k > 256.0 ? 256 : (int64_t)k);
}

/* One block of W cells: cells n0 .. n0 + W - 1 of the input. PAIRS: 1 = log-emission pairs,    */
/* 0 = ratios. full: 0 = gamma_occ at t = 0 (gam (N,)), 1 = gamma_occ (N, T), 2 = both states  */
/* (N, T, 2). buf: 3 T vectors (forward messages and the ratios, step-major). Returns the     */
/* number of NaN ratios (pairs: NaN input, or both states -inf).                               */
/* The input's rows are read W steps of a cell at a time (pairs: split by state and turned    */
/* into ratios along the row) and transposed in registers, so each step's W cells come from   */
/* one vector load; the last steps that do not fill a tile, and inputs of another width than  */
/* the lanes, are gathered one value at a time.                                                */
#define FB64_BLOCK(NAME, PAIRS, E, S, ATTR) \
ATTR static int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll, \
                         int64_t n0, int64_t T, int full, void* buf) { \
  enum { W = WD }; \
  VD *a0 = (VD*)buf, *a1 = a0 + T, *rr = a0 + 2 * T; \
  const E* row[W]; \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1); \
  const VD one = BD(1.0); \
  const VL maxi = BL(INT64_MAX); \
  VD A00, A01, A10, A11, x0, x1, q0, q1, r, ls = BD(0.0); \
  VL bad = BL(0), cnt = BL(0); \
  double amin = 1.0; \
  for (int k = 0; k < W; ++k) { \
    const int64_t n = n0 + k; \
    A00[k] = exp((double)lA[n * 4]); A01[k] = exp((double)lA[n * 4 + 1]); \
    A10[k] = exp((double)lA[n * 4 + 2]); A11[k] = exp((double)lA[n * 4 + 3]); \
    x0[k] = exp((double)lp[n * 2]); x1[k] = exp((double)lp[n * 2 + 1]); \
    amin = fmin(amin, fmin(fmin(A00[k], A01[k]), fmin(A10[k], A11[k]))); \
  } \
  const int64_t kf = tm_every(amin, 1, 300.0), kb = tm_every(amin, 2, 300.0); \
  /* the ratios, step-major: rr[t] holds step t of the W cells */ \
  int64_t t = 0; \
  VD lsr[W]; /* pairs: the log_scale of each cell, summed along its row W steps at a time */ \
  for (int k = 0; k < W; ++k) lsr[k] = BD(0.0); \
  if (sizeof(E) == sizeof(double)) { \
    for (; t + W <= T; t += W) { \
      VD v[W]; \
      for (int k = 0; k < W; ++k) { \
        if (PAIRS) { /* W steps of cell k: the ratios along the row, then transposed */ \
          VD lo, hi; memcpy(&lo, row[k] + 2 * t, sizeof(VD)); memcpy(&hi, row[k] + 2 * t + W, sizeof(VD)); \
          const VD e0 = EVD(lo, hi, VL), e1 = ODD(lo, hi, VL), d = e0 - e1; \
          lsr[k] += TM_SEL(VD, VL, e0 >= e1, e0, e1); bad -= (d != d); \
          const VL sg = (VL)d & ~maxi; v[k] = (VD)((VL)TM_EXPN_D((VD)((VL)d | ~maxi)) | sg); \
        } else memcpy(&v[k], row[k] + t, sizeof(VD)); \
      } \
      TRD(VD, VL, v); \
      for (int j = 0; j < W; ++j) rr[t + j] = v[j]; \
    } \
  } \
  for (; t < T; ++t) { \
    if (PAIRS) { const VD e0_ = GD(row, 2 * t), e1_ = GD(row, 2 * t + 1); TM_PAIR_D(e0_, e1_, r); rr[t] = r; } \
    else rr[t] = (VD)GD(row, t); \
  } \
  int64_t left = kf; \
  TM_PREFETCH_SETUP(E, PAIRS); \
  for (t = 0;; ) { \
    TM_PREFETCH_STEP(t); \
    TM_Q(VD, VL, 63, maxi, one, rr[t], q0, q1); \
    if (t == 0) { x0 *= q0; x1 *= q1; } \
    else { \
      const VD y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1; \
      x0 = y0; x1 = y1; \
    } \
    if (--left == 0) { \
      left = kf; \
      TM_POW2_D(x0 + x1, e, f); \
      cnt += e - BL(1023); x0 *= f; x1 *= f; \
    } \
    a0[t] = x0; a1[t] = x1; \
    if (++t == T) break; \
  } \
  int64_t nbad = 0; \
  for (int k = 0; k < W; ++k) { \
    nbad += bad[k]; \
    const double v = log(x0[k] + x1[k]) + (double)cnt[k] * TM_LN2; \
    double lk = ls[k]; \
    for (int j = 0; j < W; ++j) lk += lsr[k][j]; \
    ll[n0 + k] = (S)(PAIRS ? v + lk : v); \
  } \
  VD b0 = one, b1 = one, X00 = BD(0.0), X01 = X00, X10 = X00, X11 = X00; \
  left = kb; \
  for (t = T - 1; t >= 1; --t) { \
    if (full) { \
      const VD g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1); \
      if (full == 2) for (int k = 0; k < W; ++k) { \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0 - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k]; \
    } \
    TM_Q(VD, VL, 63, maxi, one, rr[t], q0, q1); \
    const VD u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1]; \
    const VD t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const VD iz = one / ((t00 + t01) + (t10 + t11)); \
    X00 += t00 * iz; X01 += t01 * iz; X10 += t10 * iz; X11 += t11 * iz; \
    b0 = A00 * u0 + A01 * u1; b1 = A10 * u0 + A11 * u1; \
    if (--left == 0) { \
      left = kb; \
      TM_POW2_D(b0 + b1, e, f); \
      b0 *= f; b1 *= f; \
    } \
  } \
  const VD g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1); \
  for (int k = 0; k < W; ++k) { \
    const int64_t n = n0 + k; \
    if (full == 2) { gam[n * T * 2] = (S)g[k]; gam[n * T * 2 + 1] = (S)(1.0 - g[k]); } \
    else gam[full ? n * T : n] = (S)g[k]; \
    xi[n * 4] = (S)X00[k]; xi[n * 4 + 1] = (S)X01[k]; xi[n * 4 + 2] = (S)X10[k]; xi[n * 4 + 3] = (S)X11[k]; \
  } \
  return nbad; \
}

/* The same in float32 arithmetic (W = 16 or 8 lanes); the xi sums, the log_scale and the      */
/* likelihood accumulate in float64, in two half-width float64 vectors each.                   */
/* float32 xi terms are summed in float32 over this many steps at a time (error <= 8 ulp of the
   chunk's sum), then in float64 */
#define TM_CHUNK 8
#define FB32_BLOCK(NAME, PAIRS, E, S, ATTR) \
ATTR static int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll, \
                         int64_t n0, int64_t T, int full, void* buf) { \
  enum { W = WF, H = WF / 2 }; \
  TM_FTZ_ON \
  VF *a0 = (VF*)buf, *a1 = a0 + T, *rr = a0 + 2 * T; \
  const E* row[W]; \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1); \
  const VF one = BF(1.0f); \
  const VI maxi = BI(INT32_MAX); \
  VF A00, A01, A10, A11, x0, x1, q0, q1, r; \
  VI bad = BI(0), cnt = BI(0); \
  VD lsl = BD(0.0), lsh = lsl, X00l = lsl, X00h = lsl, X01l = lsl, X01h = lsl, X10l = lsl, X10h = lsl, X11l = lsl, X11h = lsl; \
  double amin = 1.0; \
  for (int k = 0; k < W; ++k) { \
    const int64_t n = n0 + k; \
    A00[k] = (float)exp((double)lA[n * 4]); A01[k] = (float)exp((double)lA[n * 4 + 1]); \
    A10[k] = (float)exp((double)lA[n * 4 + 2]); A11[k] = (float)exp((double)lA[n * 4 + 3]); \
    x0[k] = (float)exp((double)lp[n * 2]); x1[k] = (float)exp((double)lp[n * 2 + 1]); \
    amin = fmin(amin, fmin(fmin((double)A00[k], (double)A01[k]), fmin((double)A10[k], (double)A11[k]))); \
  } \
  const int64_t kf = tm_every(amin, 1, 30.0), kb = tm_every(amin, 2, 30.0); \
  int64_t t = 0; \
  VD lsr[W]; /* pairs: the log_scale of each cell, summed along its row in float64 */ \
  for (int k = 0; k < W; ++k) lsr[k] = BD(0.0); \
  if (sizeof(E) == sizeof(float)) { \
    for (; t + W <= T; t += W) { \
      VF v[W]; \
      for (int k = 0; k < W; ++k) { \
        if (PAIRS) { \
          VF lo, hi; memcpy(&lo, row[k] + 2 * t, sizeof(VF)); memcpy(&hi, row[k] + 2 * t + W, sizeof(VF)); \
          const VF e0 = EVF(lo, hi, VI), e1 = ODF(lo, hi, VI), d = e0 - e1; \
          VD tl_ = BD(0.0), th_ = tl_; TM_ADD_HALVES(TM_SEL(VF, VI, e0 >= e1, e0, e1), tl_, th_); lsr[k] += tl_ + th_; \
          bad -= (d != d); \
          const VI sg = (VI)d & ~maxi; v[k] = (VF)((VI)TM_EXPN_F((VF)((VI)d | ~maxi)) | sg); \
        } else memcpy(&v[k], row[k] + t, sizeof(VF)); \
      } \
      TRF(VF, VI, v); \
      for (int j = 0; j < W; ++j) rr[t + j] = v[j]; \
    } \
  } \
  for (; t < T; ++t) { \
    if (PAIRS) { const VF e0_ = GF(row, 2 * t), e1_ = GF(row, 2 * t + 1); TM_PAIR_F(e0_, e1_, r); rr[t] = r; } \
    else { const VF v_ = GF(row, t); rr[t] = v_; } \
  } \
  int64_t left = kf; \
  TM_PREFETCH_SETUP(E, PAIRS); \
  for (t = 0;; ) { \
    TM_PREFETCH_STEP(t); \
    TM_Q(VF, VI, 31, maxi, one, rr[t], q0, q1); \
    if (t == 0) { x0 *= q0; x1 *= q1; } \
    else { \
      const VF y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1; \
      x0 = y0; x1 = y1; \
    } \
    if (--left == 0) { \
      left = kf; \
      TM_POW2_F(x0 + x1, e, f); \
      cnt += e - BI(127); x0 *= f; x1 *= f; \
    } \
    a0[t] = x0; a1[t] = x1; \
    if (++t == T) break; \
  } \
  int64_t nbad = 0; \
  for (int k = 0; k < W; ++k) { \
    nbad += bad[k]; \
    const double v = log((double)x0[k] + (double)x1[k]) + (double)cnt[k] * TM_LN2; \
    double lk = k < H ? lsl[k] : lsh[k - H]; \
    for (int j = 0; j < H; ++j) lk += lsr[k][j]; \
    ll[n0 + k] = (S)(PAIRS ? v + lk : v); \
  } \
  VF b0 = one, b1 = one, Y00 = BF(0.0f), Y01 = Y00, Y10 = Y00, Y11 = Y00; \
  left = kb; \
  int chunk = TM_CHUNK; \
  for (t = T - 1; t >= 1; --t) { \
    if (full) { \
      const VF g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1); \
      if (full == 2) for (int k = 0; k < W; ++k) { \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0f - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k]; \
    } \
    TM_Q(VF, VI, 31, maxi, one, rr[t], q0, q1); \
    const VF u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1]; \
    const VF t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const VF iz = one / ((t00 + t01) + (t10 + t11)); \
    /* xi terms summed in float32 over CHUNK steps, those sums in float64 */ \
    Y00 += t00 * iz; Y01 += t01 * iz; Y10 += t10 * iz; Y11 += t11 * iz; \
    if (--chunk == 0 || t == 1) { \
      chunk = TM_CHUNK; \
      TM_ADD_HALVES(Y00, X00l, X00h); TM_ADD_HALVES(Y01, X01l, X01h); \
      TM_ADD_HALVES(Y10, X10l, X10h); TM_ADD_HALVES(Y11, X11l, X11h); \
      Y00 = BF(0.0f); Y01 = Y00; Y10 = Y00; Y11 = Y00; \
    } \
    b0 = A00 * u0 + A01 * u1; b1 = A10 * u0 + A11 * u1; \
    if (--left == 0) { \
      left = kb; \
      TM_POW2_F(b0 + b1, e, f); \
      b0 *= f; b1 *= f; \
    } \
  } \
  const VF g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1); \
  for (int k = 0; k < W; ++k) { \
    const int64_t n = n0 + k; \
    if (full == 2) { gam[n * T * 2] = (S)g[k]; gam[n * T * 2 + 1] = (S)(1.0f - g[k]); } \
    else gam[full ? n * T : n] = (S)g[k]; \
    xi[n * 4] = (S)(k < H ? X00l[k] : X00h[k - H]); xi[n * 4 + 1] = (S)(k < H ? X01l[k] : X01h[k - H]); \
    xi[n * 4 + 2] = (S)(k < H ? X10l[k] : X10h[k - H]); xi[n * 4 + 3] = (S)(k < H ? X11l[k] : X11h[k - H]); \
  } \
  TM_FTZ_OFF \
  return nbad; \
}

/* The exported pass: blocks of W cells over OpenMP threads (W = WIDE lanes with AVX-512,     */
/* NARROW otherwise); a last block of fewer than W cells is copied into a padded block (the    */
/* padding repeats the last cell) and run the same. Returns the number of NaN ratios (pairs:  */
/* nonzero for NaN input or a step where both states are -inf).                                */
#define FB(NAME, WIDE, NARROW, PAIRS, E, S)                                                      \
int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll,                        \
             int64_t N, int64_t T, int full, int nthreads) {                                     \
  const int level = tm_level();                                                                  \
  const int64_t W = level == 2 ? WIDE : NARROW, nb = (N + W - 1) / W, per = PAIRS ? 2 : 1;       \
  int64_t bad = 0;                                                                               \
  _Pragma("omp parallel num_threads(nthreads) reduction(+:bad)")                                 \
  {                                                                                              \
    tm_d8* buf = (tm_d8*)aligned_alloc(64, sizeof(tm_d8) * 3 * (size_t)T);                       \
    _Pragma("omp for schedule(static)")                                                          \
    for (int64_t b = 0; b < nb; ++b) {                                                           \
      if (W * b + W <= N) {                                                                      \
        if (level == 2) bad += NAME##_b2(in, lA, lp, gam, xi, ll, W * b, T, full, buf);          \
        else if (level == 1) bad += NAME##_b1(in, lA, lp, gam, xi, ll, W * b, T, full, buf);     \
        else bad += NAME##_b0(in, lA, lp, gam, xi, ll, W * b, T, full, buf);                     \
      } else {                                                                                   \
        const int64_t gper = full == 2 ? 2 * T : (full ? T : 1);                                 \
        E* pin = (E*)malloc(sizeof(E) * W * per * (size_t)T);                                    \
        S* pg = (S*)malloc(sizeof(S) * W * (size_t)gper);                                        \
        S pA[4 * 16], pp[2 * 16], pxi[4 * 16], pll[16];                                          \
        for (int k = 0; k < W; ++k) {                                                            \
          const int64_t n = (W * b + k < N) ? W * b + k : N - 1;                                 \
          memcpy(pin + k * per * T, in + n * per * T, sizeof(E) * per * (size_t)T);              \
          for (int j = 0; j < 4; ++j) pA[k * 4 + j] = lA[n * 4 + j];                             \
          pp[k * 2] = lp[n * 2]; pp[k * 2 + 1] = lp[n * 2 + 1];                                  \
        }                                                                                        \
        if (level == 2) bad += NAME##_b2(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);            \
        else if (level == 1) bad += NAME##_b1(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);       \
        else bad += NAME##_b0(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);                       \
        for (int64_t n = W * b; n < N; ++n) {                                                    \
          const int k = (int)(n - W * b);                                                        \
          memcpy(gam + n * gper, pg + k * gper, sizeof(S) * (size_t)gper);                       \
          for (int j = 0; j < 4; ++j) xi[n * 4 + j] = pxi[k * 4 + j];                            \
          ll[n] = pll[k];                                                                        \
        }                                                                                        \
        free(pg);                                                                                \
        free(pin);                                                                               \
      }                                                                                          \
    }                                                                                            \
    free(buf);                                                                                   \
  }                                                                                              \
  return bad;                                                                                    \
}

/* Log-emission pairs (N, T, 2) -> scaled emissions (hmm.scale_emission): ratio =               */
/* +-exp(-|e0 - e1|) with the sign of e0 - e1 (copysign keeps -0 for an impossible occupied    */
/* state), log_scale = sum max(e0, e1). No branch; returns the number of NaN ratios (NaN input, */
/* or both states -inf).                                                                       */
#define SCALE(NAME, S)                                                                           \
int64_t NAME(const S* e, double* r, double* ls, int64_t N, int64_t T, int nthreads) {              \
  int64_t bad = 0;                                                                                \
  _Pragma("omp parallel for schedule(static) reduction(+:bad) num_threads(nthreads)")             \
  for (int64_t n = 0; n < N; ++n) {                                                               \
    const S* en = e + n * T * 2;                                                                  \
    double* rn = r + n * T;                                                                       \
    double acc = 0.0;                                                                             \
    for (int64_t t = 0; t < T; ++t) {                                                             \
      const double e0 = (double)en[2 * t], e1 = (double)en[2 * t + 1], d = e0 - e1;                \
      const double v = copysign(exp(-fabs(d)), d);                                                \
      acc += e0 >= e1 ? e0 : e1;                                                                  \
      rn[t] = v;                                                                                  \
      bad += (v != v);                                                                            \
    }                                                                                             \
    ls[n] = acc;                                                                                  \
  }                                                                                               \
  return bad;                                                                                     \
}

SCALE(torchmap_scale_f64, double)
SCALE(torchmap_scale_f32, float)

/* The blocks: each kernel's AVX-512 block in the wide lane set, its AVX2 and baseline blocks  */
/* in the narrow one.                                                                          */
#define TM_BLOCKS(SUFFIX, ATTR)                                                                  \
FB64_BLOCK(torchmap_fb_pairs_f64##SUFFIX, 1, double, double, ATTR)                              \
FB32_BLOCK(torchmap_fb_pairs_f32##SUFFIX, 1, float, float, ATTR)                                \
FB64_BLOCK(torchmap_fb_r64_s64##SUFFIX, 0, double, double, ATTR)                                \
FB64_BLOCK(torchmap_fb_r32_s64##SUFFIX, 0, float, double, ATTR)                                 \
FB32_BLOCK(torchmap_fb_r64_s32##SUFFIX, 0, double, float, ATTR)                                 \
FB32_BLOCK(torchmap_fb_r32_s32##SUFFIX, 0, float, float, ATTR)

#define VD tm_d8
#define VL tm_l8
#define BD(c) ((VD)TM_B8(c))
#define BL(c) ((VL)TM_B8(c))
#define GD TM_G8
#define WD 8
#define TRD TM_TR8
#define EVD TM_EVEN8
#define ODD TM_ODD8
#define EVF TM_EVEN16
#define ODF TM_ODD16
#define TRF TM_TR16
#define HF tm_f8
#define VF tm_f16
#define VI tm_i16
#define BF(c) ((VF)TM_B16(c))
#define BI(c) ((VI)TM_B16(c))
#define GF TM_G16
#define WF 16
TM_BLOCKS(_b2, TM_AVX512)
#undef VD
#undef VL
#undef BD
#undef BL
#undef GD
#undef WD
#undef TRD
#undef EVD
#undef ODD
#undef EVF
#undef ODF
#undef TRF
#undef HF
#undef VF
#undef VI
#undef BF
#undef BI
#undef GF
#undef WF
#define VD tm_d4
#define VL tm_l4
#define BD(c) ((VD)TM_B4(c))
#define BL(c) ((VL)TM_B4(c))
#define GD TM_G4
#define WD 4
#define TRD TM_TR4
#define EVD TM_EVEN4
#define ODD TM_ODD4
#define EVF TM_EVEN8
#define ODF TM_ODD8
#define TRF TM_TR8
#define HF tm_f4
#define VF tm_f8
#define VI tm_i8
#define BF(c) ((VF)TM_B8(c))
#define BI(c) ((VI)TM_B8(c))
#define GF TM_G8
#define WF 8
TM_BLOCKS(_b1, TM_AVX2)
TM_BLOCKS(_b0, )

/* torchmap_fb_<input>_<output dtype>: pairs in float64 or float32 arithmetic (the input's),  */
/* ratios (r64 / r32) in the arithmetic of the output dtype (s64 / s32).                       */
FB(torchmap_fb_pairs_f64, 8, 4, 1, double, double)
FB(torchmap_fb_pairs_f32, 16, 8, 1, float, float)
FB(torchmap_fb_r64_s64, 8, 4, 0, double, double)
FB(torchmap_fb_r32_s64, 8, 4, 0, float, double)
FB(torchmap_fb_r64_s32, 16, 8, 0, double, float)
FB(torchmap_fb_r32_s32, 16, 8, 0, float, float)
