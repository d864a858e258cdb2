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
/* The recursions run in probability space, W cells side by side in one 64-byte vector (8      */
/* float64 or 16 float32 lanes; AVX-512, or two AVX2 halves, picked at run time):              */
/* - float64: messages are not normalised per step but multiplied by 2^300 when they fall      */
/*   below 2^-300 (exact; counted for the likelihood);                                         */
/* - float32: after every step the messages are multiplied by the power of two that brings     */
/*   their sum into [1, 2) (exact, integer operations on the exponent; counted), since float32 */
/*   has no room for a 2^300 margin;                                                           */
/* - each step's xi terms are normalised by their own sum (p(y) times that step's scale        */
/*   factors, so no scale needs to be remembered); the xi sums, the log-likelihood and the     */
/*   log_scale accumulate in float64 in both precisions.                                       */
/* ll includes the log_scale of pairs; for ratio inputs the caller adds it.                    */
/* Two lane sets: 64-byte vectors (8 float64 / 16 float32 lanes) for AVX-512, 32-byte ones    */
/* (4 / 8 lanes) for AVX2 and the baseline, whose 16 registers the wide set would overflow.    */
/* The block code below is written in the names VD, VL, BD, BL, GD, WD (float64 lanes) and    */
/* VF, VI, BF, BI, GF, WF (float32 lanes), defined to one set before each instantiation.      */
typedef double tm_d8 __attribute__((vector_size(64)));
typedef int64_t tm_l8 __attribute__((vector_size(64)));
typedef float tm_f16 __attribute__((vector_size(64)));
typedef int32_t tm_i16 __attribute__((vector_size(64)));
typedef double tm_d4 __attribute__((vector_size(32)));
typedef int64_t tm_l4 __attribute__((vector_size(32)));
typedef float tm_f8 __attribute__((vector_size(32)));
typedef int32_t tm_i8 __attribute__((vector_size(32)));
#define TM_TINY 0x1p-300
#define TM_LIFT 0x1p300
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

/* One block of W cells: cells n0 .. n0 + W - 1 of the input. PAIRS: 1 = log-emission pairs,    */
/* 0 = ratios. full: 0 = gamma_occ at t = 0 (gam (N,)), 1 = gamma_occ (N, T), 2 = both states  */
/* (N, T, 2). buf: 3 T vectors (forward messages and, for pairs, the ratios). Returns the      */
/* number of NaN ratios (pairs: NaN input, or both states -inf).                               */
#define FB64_BLOCK(NAME, PAIRS, E, S, ATTR)                                                       \
ATTR static int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll,            \
                         int64_t n0, int64_t T, int full, tm_d8* buf) {                          \
  enum { W = WD };                                                                                \
  VD *a0 = (VD*)buf, *a1 = a0 + T, *rr = a0 + 2 * T;                                                \
  const E* row[W];                                                                               \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1);                      \
  const VD one = BD(1.0), tiny = BD(TM_TINY), lift = BD(TM_LIFT);                             \
  const VL maxi = BL(INT64_MAX);                                                              \
  VD A00, A01, A10, A11, x0, x1, q0, q1, r, ls = BD(0.0);                                     \
  VL bad = BL(0), cnt = BL(0);                                                                \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    A00[k] = exp((double)lA[n * 4]); A01[k] = exp((double)lA[n * 4 + 1]);                        \
    A10[k] = exp((double)lA[n * 4 + 2]); A11[k] = exp((double)lA[n * 4 + 3]);                    \
    x0[k] = exp((double)lp[n * 2]); x1[k] = exp((double)lp[n * 2 + 1]);                          \
  }                                                                                              \
  for (int64_t t = 0;; ) {                                                                       \
    if (PAIRS) {                                                                                 \
      const VD e0 = GD(row, 2 * t), e1 = GD(row, 2 * t + 1), d = e0 - e1;                     \
      ls += TM_SEL(VD, VL, e0 >= e1, e0, e1);                                              \
      bad -= (d != d);                                                                           \
      const VL sg = (VL)d & ~maxi;                                                         \
      r = (VD)((VL)TM_EXPN_D((VD)((VL)d | ~maxi)) | sg);                             \
      rr[t] = r;                                                                                 \
    } else r = (VD)GD(row, t);                                                                \
    TM_Q(VD, VL, 63, maxi, one, r, q0, q1);                                                \
    if (t == 0) { x0 *= q0; x1 *= q1; }                                                          \
    else {                                                                                       \
      const VD y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1;              \
      x0 = y0; x1 = y1;                                                                          \
    }                                                                                            \
    const VL low = (x0 + x1) < tiny;                                                          \
    const VD f = TM_SEL(VD, VL, low, lift, one);                                        \
    cnt -= low; x0 *= f; x1 *= f;                                                                \
    a0[t] = x0; a1[t] = x1;                                                                      \
    if (++t == T) break;                                                                         \
  }                                                                                              \
  int64_t nbad = 0;                                                                              \
  for (int k = 0; k < W; ++k) {                                                                  \
    nbad += bad[k];                                                                              \
    const double v = log(x0[k] + x1[k]) - (double)cnt[k] * (300.0 * TM_LN2);                     \
    ll[n0 + k] = (S)(PAIRS ? v + ls[k] : v);                                                     \
  }                                                                                              \
  VD b0 = one, b1 = one, X00 = BD(0.0), X01 = X00, X10 = X00, X11 = X00;                      \
  for (int64_t t = T - 1; t >= 1; --t) {                                                         \
    if (full) {                                                                                  \
      const VD g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1);                                   \
      if (full == 2) for (int k = 0; k < W; ++k) {                                               \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0 - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k];                          \
    }                                                                                            \
    r = PAIRS ? rr[t] : (VD)GD(row, t);                                                       \
    TM_Q(VD, VL, 63, maxi, one, r, q0, q1);                                                \
    const VD u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1];                      \
    const VD t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const VD iz = one / ((t00 + t01) + (t10 + t11));                                          \
    X00 += t00 * iz; X01 += t01 * iz; X10 += t10 * iz; X11 += t11 * iz;                          \
    const VD c0 = A00 * u0 + A01 * u1, c1 = A10 * u0 + A11 * u1;                              \
    const VD f = TM_SEL(VD, VL, TM_SEL(VD, VL, c0 > c1, c0, c1) < tiny, lift, one); \
    b0 = c0 * f; b1 = c1 * f;                                                                    \
  }                                                                                              \
  const VD g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1);                                       \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    if (full == 2) { gam[n * T * 2] = (S)g[k]; gam[n * T * 2 + 1] = (S)(1.0 - g[k]); }           \
    else gam[full ? n * T : n] = (S)g[k];                                                        \
    xi[n * 4] = (S)X00[k]; xi[n * 4 + 1] = (S)X01[k]; xi[n * 4 + 2] = (S)X10[k]; xi[n * 4 + 3] = (S)X11[k]; \
  }                                                                                              \
  return nbad;                                                                                   \
}

/* The same in float32 arithmetic, W = 16 lanes; float64 sums (xi, log_scale, likelihood).    */
#define FB32_BLOCK(NAME, PAIRS, E, S, ATTR)                                                       \
ATTR static int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll,            \
                         int64_t n0, int64_t T, int full, tm_d8* buf) {                          \
  enum { W = WF };                                                                               \
  TM_FTZ_ON                                                                                      \
  VF *a0 = (VF*)buf, *a1 = a0 + T, *rr = a0 + 2 * T;                                     \
  const E* row[W];                                                                               \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1);                      \
  const VF one = BF(1.0f);                                                                  \
  const VI maxi = BI(INT32_MAX), ebits = BI(0xff);                                         \
  VF A00, A01, A10, A11, x0, x1, q0, q1, r;                                                  \
  VI bad = BI(0), cnt = BI(0);                                                             \
  double ls[W], X00[W], X01[W], X10[W], X11[W];                                                  \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    A00[k] = (float)exp((double)lA[n * 4]); A01[k] = (float)exp((double)lA[n * 4 + 1]);          \
    A10[k] = (float)exp((double)lA[n * 4 + 2]); A11[k] = (float)exp((double)lA[n * 4 + 3]);      \
    x0[k] = (float)exp((double)lp[n * 2]); x1[k] = (float)exp((double)lp[n * 2 + 1]);            \
    ls[k] = 0.0; X00[k] = 0.0; X01[k] = 0.0; X10[k] = 0.0; X11[k] = 0.0;                         \
  }                                                                                              \
  for (int64_t t = 0;; ) {                                                                       \
    if (PAIRS) {                                                                                 \
      const VF e0 = GF(row, 2 * t), e1 = GF(row, 2 * t + 1), d = e0 - e1;                  \
      const VF top = TM_SEL(VF, VI, e0 >= e1, e0, e1);                               \
      for (int k = 0; k < W; ++k) ls[k] += (double)top[k];                                       \
      bad -= (d != d);                                                                           \
      const VI sg = (VI)d & ~maxi;                                                       \
      r = (VF)((VI)TM_EXPN_F((VF)((VI)d | ~maxi)) | sg);                         \
      rr[t] = r;                                                                                 \
    } else { const VF v_ = GF(row, t); r = v_; }                                            \
    TM_Q(VF, VI, 31, maxi, one, r, q0, q1);                                              \
    if (t == 0) { x0 *= q0; x1 *= q1; }                                                          \
    else {                                                                                       \
      const VF y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1;             \
      x0 = y0; x1 = y1;                                                                          \
    }                                                                                            \
    /* times 2^(127 - e), e = the biased exponent of the sum: the sum lands in [1, 2) */         \
    const VI e = ((VI)(x0 + x1) >> 23) & ebits;                                          \
    const VF f = (VF)((BI(254) - e) << 23);                                             \
    cnt += e - BI(127); x0 *= f; x1 *= f;                                                       \
    a0[t] = x0; a1[t] = x1;                                                                      \
    if (++t == T) break;                                                                         \
  }                                                                                              \
  int64_t nbad = 0;                                                                              \
  for (int k = 0; k < W; ++k) {                                                                  \
    nbad += bad[k];                                                                              \
    const double v = log((double)x0[k] + (double)x1[k]) + (double)cnt[k] * TM_LN2;               \
    ll[n0 + k] = (S)(PAIRS ? v + ls[k] : v);                                                     \
  }                                                                                              \
  VF b0 = one, b1 = one;                                                                     \
  for (int64_t t = T - 1; t >= 1; --t) {                                                         \
    if (full) {                                                                                  \
      const VF g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1);                                  \
      if (full == 2) for (int k = 0; k < W; ++k) {                                               \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0f - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k];                          \
    }                                                                                            \
    if (PAIRS) r = rr[t]; else { const VF v_ = GF(row, t); r = v_; }                        \
    TM_Q(VF, VI, 31, maxi, one, r, q0, q1);                                              \
    const VF u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1];                     \
    const VF t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const VF iz = one / ((t00 + t01) + (t10 + t11));                                         \
    const VF w00 = t00 * iz, w01 = t01 * iz, w10 = t10 * iz, w11 = t11 * iz;                 \
    for (int k = 0; k < W; ++k) {                                                                \
      X00[k] += (double)w00[k]; X01[k] += (double)w01[k]; X10[k] += (double)w10[k]; X11[k] += (double)w11[k]; } \
    const VF c0 = A00 * u0 + A01 * u1, c1 = A10 * u0 + A11 * u1;                             \
    const VI e = ((VI)(c0 + c1) >> 23) & ebits;                                          \
    const VF f = (VF)((BI(254) - e) << 23);                                             \
    b0 = c0 * f; b1 = c1 * f;                                                                    \
  }                                                                                              \
  const VF g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1);                                      \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    if (full == 2) { gam[n * T * 2] = (S)g[k]; gam[n * T * 2 + 1] = (S)(1.0f - g[k]); }          \
    else gam[full ? n * T : n] = (S)g[k];                                                        \
    xi[n * 4] = (S)X00[k]; xi[n * 4 + 1] = (S)X01[k]; xi[n * 4 + 2] = (S)X10[k]; xi[n * 4 + 3] = (S)X11[k]; \
  }                                                                                              \
  TM_FTZ_OFF                                                                                     \
  return nbad;                                                                                   \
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
