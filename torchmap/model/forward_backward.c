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
typedef double tm_d8 __attribute__((vector_size(64)));
typedef int64_t tm_l8 __attribute__((vector_size(64)));
typedef float tm_f16 __attribute__((vector_size(64)));
typedef int32_t tm_i16 __attribute__((vector_size(64)));
#define TM_TINY 0x1p-300
#define TM_LIFT 0x1p300
#define TM_LN2 0.69314718055994530942
#define D8(c) ((tm_d8){c, c, c, c, c, c, c, c})
#define L8(c) ((tm_l8){c, c, c, c, c, c, c, c})
#define F16(c) ((tm_f16){c, c, c, c, c, c, c, c, c, c, c, c, c, c, c, c})
#define I16(c) ((tm_i16){c, c, c, c, c, c, c, c, c, c, c, c, c, c, c, c})
/* blend: where mask (all ones) take A else B, bitwise, exact */
#define TM_SEL(V, VI, M, A, B) ((V)(((M) & (VI)(A)) | (~(M) & (VI)(B))))
/* 8 / 16 lanes of P[k][I], P an array of row pointers */
#define G8(P, I) {P[0][I], P[1][I], P[2][I], P[3][I], P[4][I], P[5][I], P[6][I], P[7][I]}
#define G16(P, I) {P[0][I], P[1][I], P[2][I], P[3][I], P[4][I], P[5][I], P[6][I], P[7][I], \
                   P[8][I], P[9][I], P[10][I], P[11][I], P[12][I], P[13][I], P[14][I], P[15][I]}

/* exp(x) for x <= 0 (-inf gives 0), float64: Cody-Waite reduction by ln 2, degree-13 Taylor   */
/* polynomial (truncation 4e-18 on |r| <= ln2/2), 2^n in two factors so that subnormal         */
/* results round once. Within 2 ulp of the correctly rounded value. NaN gives garbage (the     */
/* caller counts NaN inputs itself).                                                           */
#define TM_EXPN_D(X) ({                                                                          \
    const tm_d8 x_ = TM_SEL(tm_d8, tm_l8, (X) < D8(-746.0), D8(-746.0), (X));                    \
    const tm_d8 k_ = x_ * D8(1.4426950408889634074) + D8(0x1.8p52);                              \
    const tm_l8 n_ = (tm_l8)k_ - (tm_l8)D8(0x1.8p52);                                            \
    const tm_d8 nd_ = k_ - D8(0x1.8p52);                                                         \
    const tm_d8 r_ = (x_ - nd_ * D8(6.93147180369123816490e-01)) - nd_ * D8(1.90821492927058770002e-10); \
    const tm_d8 r2_ = r_ * r_, r4_ = r2_ * r2_;                                                  \
    const tm_d8 p01_ = D8(1.0) + r_, p23_ = D8(0.5) + r_ * D8(1.0 / 6);                          \
    const tm_d8 p45_ = D8(1.0 / 24) + r_ * D8(1.0 / 120), p67_ = D8(1.0 / 720) + r_ * D8(1.0 / 5040); \
    const tm_d8 p89_ = D8(1.0 / 40320) + r_ * D8(1.0 / 362880);                                  \
    const tm_d8 pab_ = D8(1.0 / 3628800) + r_ * D8(1.0 / 39916800);                              \
    const tm_d8 pcd_ = D8(1.0 / 479001600) + r_ * D8(1.0 / 6227020800);                          \
    const tm_d8 s0_ = (p01_ + p23_ * r2_) + (p45_ + p67_ * r2_) * r4_;                           \
    const tm_d8 s1_ = (p89_ + pab_ * r2_) + pcd_ * r4_;                                          \
    const tm_d8 p_ = s0_ + s1_ * (r4_ * r4_);                                                    \
    const tm_l8 h_ = n_ >> 1;                                                                    \
    p_ * (tm_d8)((h_ + L8(1023)) << 52) * (tm_d8)((n_ - h_ + L8(1023)) << 52); })

/* exp(x) for x <= 0, float32: the same scheme, degree-7 polynomial (truncation 5e-9).         */
#define TM_EXPN_F(X) ({                                                                          \
    const tm_f16 x_ = TM_SEL(tm_f16, tm_i16, (X) < F16(-104.0f), F16(-104.0f), (X));             \
    const tm_f16 k_ = x_ * F16(1.44269504f) + F16(0x1.8p23f);                                    \
    const tm_i16 n_ = (tm_i16)k_ - (tm_i16)F16(0x1.8p23f);                                       \
    const tm_f16 nd_ = k_ - F16(0x1.8p23f);                                                      \
    const tm_f16 r_ = (x_ - nd_ * F16(0.693359375f)) - nd_ * F16(-2.12194440e-4f);               \
    const tm_f16 r2_ = r_ * r_;                                                                  \
    const tm_f16 p01_ = F16(1.0f) + r_, p23_ = F16(0.5f) + r_ * F16(1.0f / 6);                   \
    const tm_f16 p45_ = F16(1.0f / 24) + r_ * F16(1.0f / 120), p67_ = F16(1.0f / 720) + r_ * F16(1.0f / 5040); \
    const tm_f16 p_ = (p01_ + p23_ * r2_) + (p45_ + p67_ * r2_) * (r2_ * r2_);                   \
    const tm_i16 h_ = n_ >> 1;                                                                   \
    p_ * (tm_f16)((h_ + I16(127)) << 23) * (tm_f16)((n_ - h_ + I16(127)) << 23); })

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
  enum { W = 8 };                                                                                \
  tm_d8 *a0 = buf, *a1 = buf + T, *rr = buf + 2 * T;                                             \
  const E* row[W];                                                                               \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1);                      \
  const tm_d8 one = D8(1.0), tiny = D8(TM_TINY), lift = D8(TM_LIFT);                             \
  const tm_l8 maxi = L8(INT64_MAX);                                                              \
  tm_d8 A00, A01, A10, A11, x0, x1, q0, q1, r, ls = D8(0.0);                                     \
  tm_l8 bad = L8(0), cnt = L8(0);                                                                \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    A00[k] = exp((double)lA[n * 4]); A01[k] = exp((double)lA[n * 4 + 1]);                        \
    A10[k] = exp((double)lA[n * 4 + 2]); A11[k] = exp((double)lA[n * 4 + 3]);                    \
    x0[k] = exp((double)lp[n * 2]); x1[k] = exp((double)lp[n * 2 + 1]);                          \
  }                                                                                              \
  for (int64_t t = 0;; ) {                                                                       \
    if (PAIRS) {                                                                                 \
      const tm_d8 e0 = G8(row, 2 * t), e1 = G8(row, 2 * t + 1), d = e0 - e1;                     \
      ls += TM_SEL(tm_d8, tm_l8, e0 >= e1, e0, e1);                                              \
      bad -= (d != d);                                                                           \
      const tm_l8 sg = (tm_l8)d & ~maxi;                                                         \
      r = (tm_d8)((tm_l8)TM_EXPN_D((tm_d8)((tm_l8)d | ~maxi)) | sg);                             \
      rr[t] = r;                                                                                 \
    } else r = (tm_d8)G8(row, t);                                                                \
    TM_Q(tm_d8, tm_l8, 63, maxi, one, r, q0, q1);                                                \
    if (t == 0) { x0 *= q0; x1 *= q1; }                                                          \
    else {                                                                                       \
      const tm_d8 y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1;              \
      x0 = y0; x1 = y1;                                                                          \
    }                                                                                            \
    const tm_l8 low = (x0 + x1) < tiny;                                                          \
    const tm_d8 f = TM_SEL(tm_d8, tm_l8, low, lift, one);                                        \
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
  tm_d8 b0 = one, b1 = one, X00 = D8(0.0), X01 = X00, X10 = X00, X11 = X00;                      \
  for (int64_t t = T - 1; t >= 1; --t) {                                                         \
    if (full) {                                                                                  \
      const tm_d8 g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1);                                   \
      if (full == 2) for (int k = 0; k < W; ++k) {                                               \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0 - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k];                          \
    }                                                                                            \
    r = PAIRS ? rr[t] : (tm_d8)G8(row, t);                                                       \
    TM_Q(tm_d8, tm_l8, 63, maxi, one, r, q0, q1);                                                \
    const tm_d8 u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1];                      \
    const tm_d8 t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const tm_d8 iz = one / ((t00 + t01) + (t10 + t11));                                          \
    X00 += t00 * iz; X01 += t01 * iz; X10 += t10 * iz; X11 += t11 * iz;                          \
    const tm_d8 c0 = A00 * u0 + A01 * u1, c1 = A10 * u0 + A11 * u1;                              \
    const tm_d8 f = TM_SEL(tm_d8, tm_l8, TM_SEL(tm_d8, tm_l8, c0 > c1, c0, c1) < tiny, lift, one); \
    b0 = c0 * f; b1 = c1 * f;                                                                    \
  }                                                                                              \
  const tm_d8 g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1);                                       \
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
  enum { W = 16 };                                                                               \
  TM_FTZ_ON                                                                                      \
  tm_f16 *a0 = (tm_f16*)buf, *a1 = a0 + T, *rr = a0 + 2 * T;                                     \
  const E* row[W];                                                                               \
  for (int k = 0; k < W; ++k) row[k] = in + (n0 + k) * T * (PAIRS ? 2 : 1);                      \
  const tm_f16 one = F16(1.0f);                                                                  \
  const tm_i16 maxi = I16(INT32_MAX), ebits = I16(0xff);                                         \
  tm_f16 A00, A01, A10, A11, x0, x1, q0, q1, r;                                                  \
  tm_i16 bad = I16(0), cnt = I16(0);                                                             \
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
      const tm_f16 e0 = G16(row, 2 * t), e1 = G16(row, 2 * t + 1), d = e0 - e1;                  \
      const tm_f16 top = TM_SEL(tm_f16, tm_i16, e0 >= e1, e0, e1);                               \
      for (int k = 0; k < W; ++k) ls[k] += (double)top[k];                                       \
      bad -= (d != d);                                                                           \
      const tm_i16 sg = (tm_i16)d & ~maxi;                                                       \
      r = (tm_f16)((tm_i16)TM_EXPN_F((tm_f16)((tm_i16)d | ~maxi)) | sg);                         \
      rr[t] = r;                                                                                 \
    } else { const tm_f16 v_ = G16(row, t); r = v_; }                                            \
    TM_Q(tm_f16, tm_i16, 31, maxi, one, r, q0, q1);                                              \
    if (t == 0) { x0 *= q0; x1 *= q1; }                                                          \
    else {                                                                                       \
      const tm_f16 y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1;             \
      x0 = y0; x1 = y1;                                                                          \
    }                                                                                            \
    /* times 2^(127 - e), e = the biased exponent of the sum: the sum lands in [1, 2) */         \
    const tm_i16 e = ((tm_i16)(x0 + x1) >> 23) & ebits;                                          \
    const tm_f16 f = (tm_f16)((I16(254) - e) << 23);                                             \
    cnt += e - I16(127); x0 *= f; x1 *= f;                                                       \
    a0[t] = x0; a1[t] = x1;                                                                      \
    if (++t == T) break;                                                                         \
  }                                                                                              \
  int64_t nbad = 0;                                                                              \
  for (int k = 0; k < W; ++k) {                                                                  \
    nbad += bad[k];                                                                              \
    const double v = log((double)x0[k] + (double)x1[k]) + (double)cnt[k] * TM_LN2;               \
    ll[n0 + k] = (S)(PAIRS ? v + ls[k] : v);                                                     \
  }                                                                                              \
  tm_f16 b0 = one, b1 = one;                                                                     \
  for (int64_t t = T - 1; t >= 1; --t) {                                                         \
    if (full) {                                                                                  \
      const tm_f16 g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1);                                  \
      if (full == 2) for (int k = 0; k < W; ++k) {                                               \
        gam[((n0 + k) * T + t) * 2] = (S)g[k]; gam[((n0 + k) * T + t) * 2 + 1] = (S)(1.0f - g[k]); } \
      else for (int k = 0; k < W; ++k) gam[(n0 + k) * T + t] = (S)g[k];                          \
    }                                                                                            \
    if (PAIRS) r = rr[t]; else { const tm_f16 v_ = G16(row, t); r = v_; }                        \
    TM_Q(tm_f16, tm_i16, 31, maxi, one, r, q0, q1);                                              \
    const tm_f16 u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1];                     \
    const tm_f16 t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const tm_f16 iz = one / ((t00 + t01) + (t10 + t11));                                         \
    const tm_f16 w00 = t00 * iz, w01 = t01 * iz, w10 = t10 * iz, w11 = t11 * iz;                 \
    for (int k = 0; k < W; ++k) {                                                                \
      X00[k] += (double)w00[k]; X01[k] += (double)w01[k]; X10[k] += (double)w10[k]; X11[k] += (double)w11[k]; } \
    const tm_f16 c0 = A00 * u0 + A01 * u1, c1 = A10 * u0 + A11 * u1;                             \
    const tm_i16 e = ((tm_i16)(c0 + c1) >> 23) & ebits;                                          \
    const tm_f16 f = (tm_f16)((I16(254) - e) << 23);                                             \
    b0 = c0 * f; b1 = c1 * f;                                                                    \
  }                                                                                              \
  const tm_f16 g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1);                                      \
  for (int k = 0; k < W; ++k) {                                                                  \
    const int64_t n = n0 + k;                                                                    \
    if (full == 2) { gam[n * T * 2] = (S)g[k]; gam[n * T * 2 + 1] = (S)(1.0f - g[k]); }          \
    else gam[full ? n * T : n] = (S)g[k];                                                        \
    xi[n * 4] = (S)X00[k]; xi[n * 4 + 1] = (S)X01[k]; xi[n * 4 + 2] = (S)X10[k]; xi[n * 4 + 3] = (S)X11[k]; \
  }                                                                                              \
  TM_FTZ_OFF                                                                                     \
  return nbad;                                                                                   \
}

/* The exported pass: blocks of W cells over OpenMP threads; a last block of fewer than W      */
/* cells is copied into a padded block (the padding repeats the last cell) and run the same.  */
/* Returns the number of NaN ratios (pairs input).                                             */
#define FB(NAME, BLOCK, WIDTH, PAIRS, E, S)                                                      \
BLOCK(NAME##_b0, PAIRS, E, S, )                                                                  \
BLOCK(NAME##_b1, PAIRS, E, S, TM_AVX2)                                                           \
BLOCK(NAME##_b2, PAIRS, E, S, TM_AVX512)                                                         \
int64_t NAME(const E* in, const S* lA, const S* lp, S* gam, S* xi, S* ll,                        \
             int64_t N, int64_t T, int full, int nthreads) {                                     \
  const int64_t nb = (N + WIDTH - 1) / WIDTH, per = PAIRS ? 2 : 1;                               \
  const int level = tm_level();                                                                  \
  int64_t bad = 0;                                                                               \
  _Pragma("omp parallel num_threads(nthreads) reduction(+:bad)")                                 \
  {                                                                                              \
    tm_d8* buf = (tm_d8*)aligned_alloc(64, sizeof(tm_d8) * 3 * (size_t)T);                       \
    _Pragma("omp for schedule(static)")                                                          \
    for (int64_t b = 0; b < nb; ++b) {                                                           \
      if (WIDTH * b + WIDTH <= N) {                                                              \
        if (level == 2) bad += NAME##_b2(in, lA, lp, gam, xi, ll, WIDTH * b, T, full, buf);      \
        else if (level == 1) bad += NAME##_b1(in, lA, lp, gam, xi, ll, WIDTH * b, T, full, buf); \
        else bad += NAME##_b0(in, lA, lp, gam, xi, ll, WIDTH * b, T, full, buf);                 \
      } else {                                                                                   \
        const int64_t gper = full == 2 ? 2 * T : (full ? T : 1);                                 \
        E* pin = (E*)malloc(sizeof(E) * WIDTH * per * (size_t)T);                                \
        S* pg = (S*)malloc(sizeof(S) * WIDTH * (size_t)gper);                                    \
        S pA[4 * WIDTH], pp[2 * WIDTH], pxi[4 * WIDTH], pll[WIDTH];                              \
        for (int k = 0; k < WIDTH; ++k) {                                                        \
          const int64_t n = (WIDTH * b + k < N) ? WIDTH * b + k : N - 1;                         \
          memcpy(pin + k * per * T, in + n * per * T, sizeof(E) * per * (size_t)T);              \
          for (int j = 0; j < 4; ++j) pA[k * 4 + j] = lA[n * 4 + j];                             \
          pp[k * 2] = lp[n * 2]; pp[k * 2 + 1] = lp[n * 2 + 1];                                  \
        }                                                                                        \
        if (level == 2) bad += NAME##_b2(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);            \
        else if (level == 1) bad += NAME##_b1(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);       \
        else bad += NAME##_b0(pin, pA, pp, pg, pxi, pll, 0, T, full, buf);                       \
        for (int64_t n = WIDTH * b; n < N; ++n) {                                                \
          const int k = (int)(n - WIDTH * b);                                                    \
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

/* torchmap_fb_<input>_<output dtype>: pairs in float64 or float32 arithmetic (the input's),  */
/* ratios (r64 / r32) in the arithmetic of the output dtype (s64 / s32).                       */
FB(torchmap_fb_pairs_f64, FB64_BLOCK, 8, 1, double, double)
FB(torchmap_fb_pairs_f32, FB32_BLOCK, 16, 1, float, float)
FB(torchmap_fb_r64_s64, FB64_BLOCK, 8, 0, double, double)
FB(torchmap_fb_r32_s64, FB64_BLOCK, 8, 0, float, double)
FB(torchmap_fb_r64_s32, FB32_BLOCK, 16, 0, double, float)
FB(torchmap_fb_r32_s32, FB32_BLOCK, 16, 0, float, float)
