/* The compiled two-state forward-backward pass of torchmap.model.native (see its docstring).  */
/* native.py compiles this file once per machine and source version (cc -O3 -fopenmp, into    */
/* $TORCHMAP_CACHE, named by a hash of this text) and loads it with ctypes.                    */

#include <math.h>
#include <stdlib.h>
#include <stdint.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define TM_AVX2 __attribute__((target("avx2,fma")))
static int tm_has_avx2(void) { __builtin_cpu_init(); return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
#else
#define TM_AVX2
static int tm_has_avx2(void) { return 0; }
#endif

/* The forward-backward pass on scaled emissions (hmm.ScaledEmission): one number per step, */
/* r >= +0: q_occ = 1, q_free = r; r <= -0 (sign bit set): q_occ = -r, q_free = 1.          */
/* - no exp, log, division or branch on the recursions' dependency chains: the messages are */
/*   not normalised per step but multiplied by 2^300 when they fall below 2^-300 (exact;     */
/*   counted for the likelihood), and each step's xi terms are normalised by their own sum   */
/*   (p(y) times that step's scale factors, so no scale needs to be remembered);             */
/* - four cells per vector (GCC/Clang vector extensions, AVX2 where the CPU has it, chosen   */
/*   at run time), so the four chains run side by side.                                      */
/* ll excludes the emissions' log_scale, which the caller adds.                              */
typedef double tm_v4 __attribute__((vector_size(32)));
typedef int64_t tm_v4i __attribute__((vector_size(32)));
#define TM_TINY 0x1p-300
#define TM_LIFT 0x1p300
/* blend: where mask (all ones) take A else B, bitwise, exact */
#define TM_SEL(M, A, B) ((tm_v4)(((M) & (tm_v4i)(A)) | (~(M) & (tm_v4i)(B))))
/* (q_occ, q_free) of four ratios: m = sign-bit mask, a = |v| */
#define TM_Q(V, Q0, Q1) do { const tm_v4i b_ = (tm_v4i)(V); const tm_v4i m_ = b_ >> 63;           \
    const tm_v4 a_ = (tm_v4)(b_ & (tm_v4i){INT64_MAX, INT64_MAX, INT64_MAX, INT64_MAX});          \
    const tm_v4 one_ = {1.0, 1.0, 1.0, 1.0}; Q0 = TM_SEL(m_, a_, one_); Q1 = TM_SEL(m_, one_, a_); } while (0)

#define FBR_V4(NAME, R, S, ATTR)                                                                 \
ATTR static void NAME(const R* r, const S* lA, const S* lp, S* gam, S* xi, S* ll,                 \
                      int64_t n0, int64_t T, int full, tm_v4* a0, tm_v4* a1) {                     \
  const R *r0 = r + n0 * T, *r1 = r0 + T, *r2 = r1 + T, *r3 = r2 + T;                             \
  const tm_v4 one = {1.0, 1.0, 1.0, 1.0}, tiny = {TM_TINY, TM_TINY, TM_TINY, TM_TINY};             \
  const tm_v4 lift = {TM_LIFT, TM_LIFT, TM_LIFT, TM_LIFT};                                         \
  tm_v4 A00, A01, A10, A11, x0, x1, q0, q1;                                                        \
  for (int k = 0; k < 4; ++k) {                                                                   \
    const int64_t n = n0 + k;                                                                     \
    A00[k] = exp((double)lA[n * 4]); A01[k] = exp((double)lA[n * 4 + 1]);                         \
    A10[k] = exp((double)lA[n * 4 + 2]); A11[k] = exp((double)lA[n * 4 + 3]);                     \
    x0[k] = exp((double)lp[n * 2]); x1[k] = exp((double)lp[n * 2 + 1]);                           \
  }                                                                                               \
  tm_v4i cnt = {0, 0, 0, 0};                                                                      \
  TM_Q(((tm_v4){r0[0], r1[0], r2[0], r3[0]}), q0, q1);                                            \
  x0 *= q0; x1 *= q1;                                                                             \
  for (int64_t t = 0;;) {                                                                         \
    const tm_v4i low = (x0 + x1) < tiny;                                                          \
    const tm_v4 f = TM_SEL(low, lift, one);                                                       \
    cnt -= low; x0 *= f; x1 *= f;                                                                 \
    a0[t] = x0; a1[t] = x1;                                                                       \
    if (++t == T) break;                                                                          \
    TM_Q(((tm_v4){r0[t], r1[t], r2[t], r3[t]}), q0, q1);                                          \
    const tm_v4 y0 = (x0 * A00 + x1 * A10) * q0, y1 = (x0 * A01 + x1 * A11) * q1;                 \
    x0 = y0; x1 = y1;                                                                             \
  }                                                                                               \
  for (int k = 0; k < 4; ++k)                                                                     \
    ll[n0 + k] = (S)(log(x0[k] + x1[k]) - (double)cnt[k] * (300.0 * 0.69314718055994530942));     \
  tm_v4 b0 = one, b1 = one, X00 = one - one, X01 = X00, X10 = X00, X11 = X00;                     \
  for (int64_t t = T - 1; t >= 1; --t) {                                                          \
    if (full) {                                                                                   \
      const tm_v4 g0 = a0[t] * b0, g = g0 / (g0 + a1[t] * b1);                                    \
      for (int k = 0; k < 4; ++k) gam[(n0 + k) * T + t] = (S)g[k];                                \
    }                                                                                             \
    TM_Q(((tm_v4){r0[t], r1[t], r2[t], r3[t]}), q0, q1);                                          \
    const tm_v4 u0 = q0 * b0, u1 = q1 * b1, f0 = a0[t - 1], f1 = a1[t - 1];                       \
    const tm_v4 t00 = f0 * A00 * u0, t01 = f0 * A01 * u1, t10 = f1 * A10 * u0, t11 = f1 * A11 * u1; \
    const tm_v4 iz = one / ((t00 + t01) + (t10 + t11));                                           \
    X00 += t00 * iz; X01 += t01 * iz; X10 += t10 * iz; X11 += t11 * iz;                           \
    const tm_v4 c0 = A00 * u0 + A01 * u1, c1 = A10 * u0 + A11 * u1;                               \
    const tm_v4 f = TM_SEL(TM_SEL(c0 > c1, c0, c1) < tiny, lift, one);                            \
    b0 = c0 * f; b1 = c1 * f;                                                                     \
  }                                                                                               \
  const tm_v4 g0 = a0[0] * b0, g = g0 / (g0 + a1[0] * b1);                                        \
  for (int k = 0; k < 4; ++k) {                                                                   \
    const int64_t n = n0 + k;                                                                     \
    gam[full ? n * T : n] = (S)g[k];                                                              \
    xi[n * 4] = (S)X00[k]; xi[n * 4 + 1] = (S)X01[k]; xi[n * 4 + 2] = (S)X10[k]; xi[n * 4 + 3] = (S)X11[k]; \
  }                                                                                               \
}

/* Cells not a multiple of four: copied into a padded block of four (the padding repeats the */
/* last cell) and run through the same code.                                                 */
#define FBR(NAME, R, S)                                                                          \
FBR_V4(NAME##_v4, R, S, )                                                                         \
FBR_V4(NAME##_v4avx2, R, S, TM_AVX2)                                                              \
void NAME(const R* r, const S* lA, const S* lp, S* gam, S* xi, S* ll,                             \
          int64_t N, int64_t T, int full, int nthreads) {                                         \
  const int64_t nb = (N + 3) / 4;                                                                 \
  const int avx2 = tm_has_avx2();                                                                 \
  _Pragma("omp parallel num_threads(nthreads)")                                                   \
  {                                                                                               \
    tm_v4* buf = (tm_v4*)aligned_alloc(32, sizeof(tm_v4) * 2 * (size_t)T);                        \
    _Pragma("omp for schedule(static)")                                                           \
    for (int64_t b = 0; b < nb; ++b) {                                                            \
      if (4 * b + 4 <= N) {                                                                       \
        if (avx2) NAME##_v4avx2(r, lA, lp, gam, xi, ll, 4 * b, T, full, buf, buf + T);            \
        else NAME##_v4(r, lA, lp, gam, xi, ll, 4 * b, T, full, buf, buf + T);                     \
      } else {                                                                                    \
        R* pr = (R*)malloc(sizeof(R) * 4 * (size_t)T);                                            \
        S pA[16], pp[8], pg_small[4], pxi[16], pll[4];                                            \
        S* pg = full ? (S*)malloc(sizeof(S) * 4 * (size_t)T) : pg_small;                          \
        for (int k = 0; k < 4; ++k) {                                                             \
          const int64_t n = (4 * b + k < N) ? 4 * b + k : N - 1;                                  \
          for (int64_t t = 0; t < T; ++t) pr[k * T + t] = r[n * T + t];                           \
          for (int j = 0; j < 4; ++j) pA[k * 4 + j] = lA[n * 4 + j];                              \
          pp[k * 2] = lp[n * 2]; pp[k * 2 + 1] = lp[n * 2 + 1];                                   \
        }                                                                                         \
        NAME##_v4(pr, pA, pp, pg, pxi, pll, 0, T, full, buf, buf + T);                            \
        for (int64_t n = 4 * b; n < N; ++n) {                                                     \
          const int k = (int)(n - 4 * b);                                                         \
          if (full) for (int64_t t = 0; t < T; ++t) gam[n * T + t] = pg[k * T + t];               \
          else gam[n] = pg[k];                                                                    \
          for (int j = 0; j < 4; ++j) xi[n * 4 + j] = pxi[k * 4 + j];                             \
          ll[n] = pll[k];                                                                         \
        }                                                                                         \
        if (full) free(pg);                                                                       \
        free(pr);                                                                                 \
      }                                                                                           \
    }                                                                                             \
    free(buf);                                                                                    \
  }                                                                                               \
}

/* Log-emission pairs (N, T, 2) -> scaled emissions: ratio = +-exp(-|e0 - e1|) with the sign  */
/* of e0 - e1 (copysign keeps -0 for an impossible occupied state), log_scale = sum max(e0, e1). */
/* No branch; returns the number of NaN ratios (NaN input, or both states -inf).                */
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

FBR(torchmap_fbr_r64_s64, double, double)
FBR(torchmap_fbr_r32_s64, float, double)
FBR(torchmap_fbr_r64_s32, double, float)
FBR(torchmap_fbr_r32_s32, float, float)
