/* The selective scan on the CPU: a fused forward and a fused backward kernel, float32.
 *
 * Per (batch b, channel c), over time t (the maths of mamba_ssm's selective_scan_fn):
 *
 *     dt_t  = softplus(delta_t + bias)          (bias and softplus optional)
 *     x_t   = exp(dt_t * A) * x_{t-1} + dt_t * u_t * B_t        x_{-1} = 0,  x_t in R^N
 *     y_t   = <C_t, x_t> + D * u_t              (D optional)
 *     out_t = y_t * silu(z_t)                   (z optional)
 *
 * Layouts (all contiguous):  u, delta, z, out : [batch, d, L]   A : [d, N]   B, C : [batch, L, N]
 * (B and C transposed by the caller, so that the N values of one step are adjacent)   D, bias : [d].
 * N must be a multiple of 8: the caller pads A with 0 and B, C with 0 (a state that starts at 0,
 * never decays and is never read).
 *
 * Speed: one pass over time per channel. The state x (N floats) stays in registers as vectors of
 * 8 floats (GCC/Clang vector extensions: AVX on x86-64 with -march=native, NEON pairs on ARM);
 * exponentials are computed on whole vectors by branch-free arithmetic (vexp2); the softplus
 * runs in a vectorised pass over a channel's time steps before the recurrence (inside it, it cost
 * 10% more), D and the gate in one after it; OpenMP threads split the channels. Denormals are flushed to zero
 * inside the kernels: a decaying state would otherwise crawl through the slow denormal path. The
 * vector code is written out because GCC does not vectorise the scalar form (the clamps inside
 * an exp become branches).
 */
#include "selective_scan.h"

#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__SSE__)
#include <xmmintrin.h>
#endif
#if defined(__AVX__)
#include <immintrin.h>
#endif

#define BWD_CHUNK 64  /* time steps whose states the backward pass holds at once */
#define LOG2E 1.44269504088896341f

typedef float vf __attribute__((vector_size(VW * 4)));
typedef int32_t vi __attribute__((vector_size(VW * 4)));
typedef float vf_unaligned __attribute__((vector_size(VW * 4), aligned(4)));
typedef float vf4 __attribute__((vector_size(16)));

static inline vf load(const float *p) { return *(const vf_unaligned *)p; }
static inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }
static inline vf splat(float x) { return (vf){0} + x; }

/* The lane sums of eight vectors, as one vector: r[i] = sum of a[i]'s lanes. Three rounds of
 * pairwise adds (7 adds, 14 shuffles), against 8 separate horizontal sums (~50 operations). */
static inline vf hsum8(const vf *a) {
#define PAIRS(x, y) (__builtin_shufflevector(x, y, 0, 8, 2, 10, 4, 12, 6, 14) + \
                     __builtin_shufflevector(x, y, 1, 9, 3, 11, 5, 13, 7, 15))
#define QUADS(x, y) (__builtin_shufflevector(x, y, 0, 1, 8, 9, 4, 5, 12, 13) + \
                     __builtin_shufflevector(x, y, 2, 3, 10, 11, 6, 7, 14, 15))
#define HALVES(x, y) (__builtin_shufflevector(x, y, 0, 1, 2, 3, 8, 9, 10, 11) + \
                      __builtin_shufflevector(x, y, 4, 5, 6, 7, 12, 13, 14, 15))
    const vf p01 = PAIRS(a[0], a[1]), p23 = PAIRS(a[2], a[3]), p45 = PAIRS(a[4], a[5]), p67 = PAIRS(a[6], a[7]);
    return HALVES(QUADS(p01, p23), QUADS(p45, p67));
#undef PAIRS
#undef QUADS
#undef HALVES
}

static inline float hsum(vf v) { /* the sum of the 8 lanes, by halving */
    vf4 s = __builtin_shufflevector(v, v, 0, 1, 2, 3) + __builtin_shufflevector(v, v, 4, 5, 6, 7);
    s += __builtin_shufflevector(s, s, 2, 3, 0, 1);
    s += __builtin_shufflevector(s, s, 1, 0, 3, 2);
    return s[0];
}

#if defined(__AVX__)
static inline vf vmax(vf a, vf b) { return (vf)_mm256_max_ps((__m256)a, (__m256)b); }
static inline vf vmin(vf a, vf b) { return (vf)_mm256_min_ps((__m256)a, (__m256)b); }
static inline vf vrecip(vf x) { /* 12-bit estimate and one Newton step: ~23 bits, no division */
    const vf r = (vf)_mm256_rcp_ps((__m256)x);
    return r * (2.0f - x * r);
}
#else
static inline vf vrecip(vf x) { return 1.0f / x; }
static inline vf vmax(vf a, vf b) { const vi m = a < b; return (vf)(((vi)a & ~m) | ((vi)b & m)); }
static inline vf vmin(vf a, vf b) { const vi m = a > b; return (vf)(((vi)a & ~m) | ((vi)b & m)); }
#endif

/* 2^t on a vector; exp(x) is vexp2(x * LOG2E), and the decays fold LOG2E into A once.
 * t = k + f with k = round(t) and |f| <= 1/2; 2^f = 1 + f q(f) with q of degree 3 fitted for
 * relative error (2^f within 3.0e-6 in float32, about 50 ulp: far inside mamba's fp32 test
 * tolerances, rtol 6e-4); 2^k is added straight into the exponent bits. A degree-4 q (2e-7)
 * costs one more FMA per state vector and step, and the multiply-add pipes are what bound the
 * recurrence (it runs within ~15% of their throughput): 12% of the scan's time (N = 16) for 15x
 * less error that no caller can see. The constant term is exactly 1, so a decay's error
 * shrinks with |f|: a slow decay applied over its ~1/|f| steps of memory drifts by at most ~q's
 * error, not by ~L ulps, and dt = 0 (a masked token) gives exactly 1. The input is
 * clamped to [-125, 127], so nothing overflows; 2^-125 stands in for a true underflow (anything
 * it multiplies is flushed to zero soon after). 12 vector operations, no branch, no call. */
static inline __attribute__((always_inline)) vf vexp2_in_range(vf t) { /* t in [-125, 127] */
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer */
    const vf shifted = t + magic; /* round(t) sits in the low mantissa bits */
    const vf f = t - (shifted - magic);
    vf q = splat(9.583296254e-03f);
    q = q * f + 5.590562150e-02f;
    q = q * f + 2.402407974e-01f;
    q = q * f + 6.931242347e-01f;
    const vf p = q * f + 1.0f;
    return (vf)((vi)p + ((vi)shifted << 23)); /* p * 2^round(t); the magic's bits shift out */
}

static inline vf vexp2(vf t) { return vexp2_in_range(vmin(vmax(t, splat(-125.0f)), splat(127.0f))); }

/* The decay 2^(a * dt) of the recurrence; the clamp is skipped where the caller has checked
 * that |a * dt| <= 125 over the whole channel (the common case: dt and |A| are small). */
static inline __attribute__((always_inline)) vf decay(vf a, float dt, int clamp) {
    return clamp ? vexp2(a * dt) : vexp2_in_range(a * dt);
}

/* Whether some |A log2(e) * dt| over a channel can leave [-125, 125], given the channel's
 * largest |dt| (channel_dt's result; NaN if a dt is). */
static int needs_clamp(const float *A, int64_t N, float dt_max) {
    float a_max = 0.0f;
    for (int64_t n = 0; n < N; ++n) a_max = A[n] > a_max ? A[n] : (-A[n] > a_max ? -A[n] : a_max);
    return !(a_max * LOG2E * dt_max <= 125.0f); /* also true for NaN */
}

/* sigmoid(x) = 1 / (1 + e^-x); the clamp inside vexp2 keeps it in [0, 1]. */
static inline vf vsigmoid(vf x) { return vrecip(1.0f + vexp2(x * -LOG2E)); }

/* softplus(x) = max(x, 0) + log1p(e^-|x|). With e = e^-|x| in (0, 1], log1p(e) = e (1 + e q(e)),
 * q of degree 5 fitted (least squares reweighted towards the minimax) for relative error:
 * 1.6e-6 in float32, below vexp2's 3.0e-6, so softplus is within ~4.5e-6 of libm's. The factor e
 * keeps small e precise; -|x| <= 0 needs only vexp2's lower clamp (a NaN still takes it); no
 * division. (It replaced a series in e / (2 + e), which needed a reciprocal and three more
 * multiplies: 4% of the whole scan at d = 512.) */
static inline vf vsoftplus(vf x) {
    const vf e = vexp2_in_range(vmax(vmin(x, -x) * LOG2E, splat(-125.0f)));
    vf q = splat(1.45886485e-02f);
    q = q * e - 6.78529367e-02f;
    q = q * e + 1.51030853e-01f;
    q = q * e - 2.36115828e-01f;
    q = q * e + 3.31404954e-01f;
    q = q * e - 4.99907494e-01f;
    return vmax(x, splat(0.0f)) + (q * e + 1.0f) * e;
}

static inline unsigned int enter_ftz(void) {
#if defined(__SSE__)
    const unsigned int old = _mm_getcsr();
    _mm_setcsr(old | 0x8040); /* flush-to-zero and denormals-are-zero */
    return old;
#else
    return 0;
#endif
}

static inline void leave_ftz(unsigned int old) {
#if defined(__SSE__)
    _mm_setcsr(old);
#else
    (void)old;
#endif
}

/* A channel's optional inputs and scalars, so the per-channel functions take one argument. */
typedef struct {
    const float *bias, *D, *z; /* bias, D: [d] (read at this channel), z: [L] or NULL */
    int softplus;
    int64_t c; /* the channel index */
} options;

/* dt for a channel's L steps into dt_out (vectorised over time; a scalar tail). With the
 * softplus, also its derivative sigmoid(delta + bias) into slope (when slope is not NULL).
 * Returns the largest |dt|, NaN if some dt is NaN, for needs_clamp (found here, on the vectors
 * as they are made: a scalar pass of its own took 5% of the forward). */
static float channel_dt(const float *delta, const options *o, int64_t L, float *dt_out, float *slope) {
    const float bias = o->bias ? o->bias[o->c] : 0.0f;
    vf largest = splat(0.0f), nan_probe = splat(0.0f); /* dt * 0 is NaN for a NaN (or infinite) dt */
    int64_t t = 0;
    for (; t + VW <= L; t += VW) {
        const vf v = load(delta + t) + bias, dt = o->softplus ? vsoftplus(v) : v;
        store(dt_out + t, dt);
        largest = vmax(largest, o->softplus ? dt : vmax(dt, -dt)); /* softplus is >= 0 */
        nan_probe += dt * 0.0f;
        if (slope) store(slope + t, o->softplus ? vsigmoid(v) : splat(1.0f));
    }
    float dt_max = hsum(nan_probe);
    for (int k = 0; k < VW; ++k) dt_max = largest[k] > dt_max ? largest[k] : dt_max; /* keeps a NaN */
    for (; t < L; ++t) { /* the tail, through one padded vector */
        const vf v = splat(delta[t] + bias);
        dt_out[t] = o->softplus ? vsoftplus(v)[0] : v[0];
        const float magnitude = dt_out[t] < 0.0f ? -dt_out[t] : dt_out[t];
        dt_max = magnitude > dt_max || magnitude != magnitude ? magnitude : dt_max;
        if (slope) slope[t] = o->softplus ? vsigmoid(v)[0] : 1.0f;
    }
    return dt_max;
}

/* One channel forward: the recurrence, then D and the gate in one pass. ypre (if not NULL)
 * receives y + D u before the gate, which the backward pass needs when z is given. Inlined with
 * a constant number of state vectors V = N / 8 where the caller knows it, so the loops over the
 * state unroll. (Applying D and the gate to each 8 outputs inside the recurrence, as they are
 * stored, measured 2% slower.) */
static inline __attribute__((always_inline)) void channel_fwd(
    const float *restrict u, const float *restrict dt, const float *restrict A, const float *restrict B,
    const float *restrict C, const options *o, float *restrict out, float *restrict ypre, int64_t L, int V,
    int clamp) {
    vf x[MAX_STATE / VW], a[MAX_STATE / VW];
    for (int j = 0; j < V; ++j) {
        x[j] = splat(0.0f);
        a[j] = load(A + j * VW) * LOG2E;
    }
    vf acc[VW]; /* <C_t, x_t> as lanes, for 8 steps; summed together by hsum8 */
    for (int64_t t = 0; t < L; ++t) {
        const float dt_t = dt[t], du = dt_t * u[t];
        const float *Bt = B + t * V * VW, *Ct = C + t * V * VW;
        vf y = splat(0.0f);
        for (int j = 0; j < V; ++j) {
            x[j] = decay(a[j], dt_t, clamp) * x[j] + load(Bt + j * VW) * du;
            y += load(Ct + j * VW) * x[j];
        }
        acc[t % VW] = y;
        if (t % VW == VW - 1) store(out + t - (VW - 1), hsum8(acc));
    }
    for (int64_t t = L - L % VW; t < L; ++t) out[t] = hsum(acc[t % VW]);
    const float D = o->D ? o->D[o->c] : 0.0f;
    const float *z = o->z;
    int64_t t = 0;
    for (; t + VW <= L; t += VW) {
        const vf y = load(out + t) + D * load(u + t);
        if (ypre) store(ypre + t, y);
        if (!z) {
            store(out + t, y);
            continue;
        }
        const vf zt = load(z + t);
        store(out + t, y * zt * vsigmoid(zt));
    }
    for (; t < L; ++t) {
        out[t] += D * u[t];
        if (ypre) ypre[t] = out[t];
        if (z) out[t] *= z[t] * vsigmoid(splat(z[t]))[0];
    }
}

/* One channel's forward from its delta: dt (into the dt scratch row), the clamp check, and
 * channel_fwd with constant V and clamp for the common shapes, so that their loops unroll. */
static void channel_forward(const float *u, const float *delta, const float *A, const float *B, const float *C,
                            const options *o, float *out, float *ypre, int64_t L, int V, float *dt) {
    const int clamp = needs_clamp(A, (int64_t)V * VW, channel_dt(delta, o, L, dt, NULL));
    if (V == 2 && !clamp)
        channel_fwd(u, dt, A, B, C, o, out, ypre, L, 2, 0);
    else if (V == 2)
        channel_fwd(u, dt, A, B, C, o, out, ypre, L, 2, 1);
    else
        channel_fwd(u, dt, A, B, C, o, out, ypre, L, V, 1);
}

/* bias, D, z may be NULL; ypre may be NULL (else [batch, d, L], written when z is given). */
int drivemamba_scan_fwd(const float *u, const float *delta, const float *A, const float *B, const float *C,
                        const float *D, const float *z, const float *bias, int softplus, float *out,
                        float *ypre, int64_t batch, int64_t d, int64_t L, int64_t N, int n_threads) {
    if (N > MAX_STATE || N % VW != 0) return 1;
    const int V = (int)(N / VW);
    int failed = 0;
#pragma omp parallel num_threads(n_threads)
    {
        const unsigned int csr = enter_ftz();
        float *dt = malloc(sizeof(float) * (size_t)(L > 0 ? L : 1));
        if (!dt) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(static)
        for (int64_t bc = 0; bc < batch * d; ++bc) {
            if (!dt) continue;
            const int64_t b = bc / d, c = bc % d, o = bc * L, bo = b * L * N;
            const options opt = {bias, D, z ? z + o : NULL, softplus, c};
            channel_forward(u + o, delta + o, A + c * N, B + bo, C + bo, &opt, out + o, ypre ? ypre + o : NULL, L, V,
                            dt);
        }
        free(dt);
        leave_ftz(csr);
    }
    return failed ? 2 : 0;
}

/* Transpose 8 vectors in place: r[i][k] becomes r[k][i] (unpack, shuffle, swap of halves). */
static inline void transpose8(vf *r) {
    _Static_assert(VW == 8, "transpose8 is written for 8 lanes");
#define LO(x, y) __builtin_shufflevector(x, y, 0, 8, 1, 9, 4, 12, 5, 13)
#define HI(x, y) __builtin_shufflevector(x, y, 2, 10, 3, 11, 6, 14, 7, 15)
#define EVEN(x, y) __builtin_shufflevector(x, y, 0, 1, 8, 9, 4, 5, 12, 13)
#define ODD(x, y) __builtin_shufflevector(x, y, 2, 3, 10, 11, 6, 7, 14, 15)
#define LOW_HALVES(x, y) __builtin_shufflevector(x, y, 0, 1, 2, 3, 8, 9, 10, 11)
#define HIGH_HALVES(x, y) __builtin_shufflevector(x, y, 4, 5, 6, 7, 12, 13, 14, 15)
    const vf t0 = LO(r[0], r[1]), t1 = HI(r[0], r[1]), t2 = LO(r[2], r[3]), t3 = HI(r[2], r[3]);
    const vf t4 = LO(r[4], r[5]), t5 = HI(r[4], r[5]), t6 = LO(r[6], r[7]), t7 = HI(r[6], r[7]);
    const vf s0 = EVEN(t0, t2), s1 = ODD(t0, t2), s2 = EVEN(t1, t3), s3 = ODD(t1, t3);
    const vf s4 = EVEN(t4, t6), s5 = ODD(t4, t6), s6 = EVEN(t5, t7), s7 = ODD(t5, t7);
    r[0] = LOW_HALVES(s0, s4), r[1] = LOW_HALVES(s1, s5), r[2] = LOW_HALVES(s2, s6), r[3] = LOW_HALVES(s3, s7);
    r[4] = HIGH_HALVES(s0, s4), r[5] = HIGH_HALVES(s1, s5), r[6] = HIGH_HALVES(s2, s6), r[7] = HIGH_HALVES(s3, s7);
#undef LO
#undef HI
#undef EVEN
#undef ODD
#undef LOW_HALVES
#undef HIGH_HALVES
}

/* Between a block of channels of a strided tensor (element (t, c0 + k) at x[t * st + k * sc]) and
 * contiguous per-channel rows (row[k * L + t]): gather (to_rows) or scatter. Where the block's
 * 8 channels of a step are adjacent (sc = 1, the rows layout), 8 steps at a time through a
 * register transpose; otherwise element by element. */
static void block_rows(float *x, int64_t st, int64_t sc, int64_t width, int64_t L, float *row, int to_rows) {
    int64_t t = 0;
    if (sc == 1 && width == VW) {
        for (; t + VW <= L; t += VW) {
            vf r[VW];
            for (int i = 0; i < VW; ++i) r[i] = to_rows ? load(x + (t + i) * st) : load(row + i * L + t);
            transpose8(r);
            for (int i = 0; i < VW; ++i) to_rows ? store(row + i * L + t, r[i]) : store(x + (t + i) * st, r[i]);
        }
    }
    for (; t < L; ++t)
        for (int64_t k = 0; k < width; ++k) {
            if (to_rows)
                row[k * L + t] = x[t * st + k * sc];
            else
                x[t * st + k * sc] = row[k * L + t];
        }
}

/* B or C from mamba's [batch, N, L] to the kernels' [batch, L, Np] (Np >= N; states N..Np-1
 * zero): each group of 8 states is a block of per-state rows scattered by block_rows (8 x 8
 * register transposes), the groups split over the threads. torch's own copy of the transposed
 * view took ~2% of a d = 512 forward. */
int drivemamba_state_to_steps(const float *x, float *out, int64_t batch, int64_t N, int64_t L, int64_t Np,
                              int n_threads) {
    if (Np < N || Np % VW != 0) return 1;
    const int64_t groups = Np / VW;
#pragma omp parallel for num_threads(n_threads) schedule(static) collapse(2)
    for (int64_t b = 0; b < batch; ++b)
        for (int64_t g = 0; g < groups; ++g) {
            const int64_t n0 = g * VW, width = N - n0 < VW ? (N - n0 > 0 ? N - n0 : 0) : VW;
            float *dst = out + b * L * Np + n0;
            if (width) /* block_rows only reads its rows when scattering */
                block_rows(dst, Np, 1, width, L, (float *)(x + b * N * L + n0 * L), 0);
            for (int64_t t = 0; t < L; ++t) /* the padded states */
                for (int64_t k = width; k < VW; ++k) dst[t * Np + k] = 0.0f;
        }
    return 0;
}

/* The forward of 8 adjacent channels of one batch row in the rows layout, one channel to a
 * vector lane: u, delta, z, out point at step 0 of the block's first channel, the block's 8
 * values of step t lie at t * s (s: that tensor's step stride) and are read and written as one
 * vector, so nothing is transposed and the 8 outputs of a step need no horizontal sum. The
 * state is N vectors (state n of the 8 channels); B and C ([L, N], this batch row's) are
 * broadcast. In chunks of ROWS_CHUNK steps: dt and dt * u of the chunk, the recurrence, then D and
 * the gate, each a loop of independent vectors. A: [d, N] at the block's first channel. */
#define ROWS_CHUNK 64
static inline __attribute__((always_inline)) void block_fwd_lanes(
    const float *restrict u, int64_t su, const float *restrict delta, int64_t sdelta, const float *restrict z,
    int64_t sz, float *restrict out, int64_t sout, const float *restrict A, const float *restrict B,
    const float *restrict C, int64_t N, vf bias, vf D, int softplus, int64_t L) {
    vf x[MAX_STATE], a[MAX_STATE];
    float a_max = 0.0f;
    for (int64_t n = 0; n < N; ++n) {
        for (int k = 0; k < VW; ++k) {
            a[n][k] = A[k * N + n] * LOG2E;
            a_max = a[n][k] > a_max ? a[n][k] : (-a[n][k] > a_max ? -a[n][k] : a_max);
        }
        x[n] = splat(0.0f);
    }
    vf dt[ROWS_CHUNK], du[ROWS_CHUNK], y[ROWS_CHUNK];
    for (int64_t t0 = 0; t0 < L; t0 += ROWS_CHUNK) {
        const int len = L - t0 < ROWS_CHUNK ? (int)(L - t0) : ROWS_CHUNK;
        vf dt_max = splat(0.0f);
        for (int i = 0; i < len; ++i) {
            const vf v = load(delta + (t0 + i) * sdelta) + bias;
            dt[i] = softplus ? vsoftplus(v) : v;
            du[i] = dt[i] * load(u + (t0 + i) * su);
            dt_max = vmax(dt_max, vmax(dt[i], -dt[i]));
        }
        const vi ok = dt_max * a_max <= splat(125.0f); /* false for NaN */
        int clamp = 0;
        for (int k = 0; k < VW; ++k) clamp |= !ok[k];
        for (int i = 0; i < len; ++i) {
            const float *Bt = B + (t0 + i) * N, *Ct = C + (t0 + i) * N;
            vf yt = splat(0.0f);
            if (clamp) {
                for (int64_t n = 0; n < N; ++n) {
                    x[n] = vexp2(a[n] * dt[i]) * x[n] + du[i] * Bt[n];
                    yt += x[n] * Ct[n];
                }
            } else {
                for (int64_t n = 0; n < N; ++n) {
                    x[n] = vexp2_in_range(a[n] * dt[i]) * x[n] + du[i] * Bt[n];
                    yt += x[n] * Ct[n];
                }
            }
            y[i] = yt;
        }
        for (int i = 0; i < len; ++i) {
            vf yt = y[i] + D * load(u + (t0 + i) * su);
            if (z) {
                const vf zt = load(z + (t0 + i) * sz);
                yt *= zt * vsigmoid(zt);
            }
            store(out + (t0 + i) * sout, yt);
        }
    }
}

/* The forward on strided u, delta, z and out: element (b, t, c) of each lies at
 * base + b * s[0] + t * s[1] + c * s[2] (s: that tensor's strides, in floats), so that the
 * [batch, L, d] rows of a token sequence (or any view) are read and written where they are; A,
 * B, C, D, bias as for drivemamba_scan_fwd. The threads take blocks of 8 channels of one batch
 * row. A tensor whose steps are adjacent (s[1] = 1) is used in place; the others are gathered
 * into contiguous per-channel rows (and the output scattered back) by register transposes. z and
 * sz may be NULL. */
static int scan_fwd_strided(const float *u, const int64_t *su, const float *delta, const int64_t *sdelta,
                            const float *A, const float *B, const float *C, const float *D, const float *z,
                            const int64_t *sz, const float *bias, int softplus, float *out, const int64_t *sout,
                            int64_t batch, int64_t d, int64_t L, int64_t N, int n_threads) {
    const int V = (int)(N / VW);
    const int64_t blocks = (d + VW - 1) / VW;
    int failed = 0;
#pragma omp parallel num_threads(n_threads)
    {
        const unsigned int csr = enter_ftz();
        /* a block's gathered u, delta, z and its outputs (VW rows of L each), and one dt row */
        const size_t row = (size_t)(L > 0 ? L : 1);
        float *scratch = malloc(sizeof(float) * row * (4 * VW + 1));
        if (!scratch) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(static)
        for (int64_t bk = 0; bk < batch * blocks; ++bk) {
            if (!scratch) continue;
            const int64_t b = bk / blocks, c0 = bk % blocks * VW, width = d - c0 < VW ? d - c0 : VW;
            if (width == VW && su[2] == 1 && sdelta[2] == 1 && (!z || sz[2] == 1) && sout[2] == 1) {
                /* the rows layout: the block's channels are a step's adjacent floats */
                vf bias8 = splat(0.0f), D8 = splat(0.0f);
                for (int k = 0; k < VW; ++k) {
                    if (bias) bias8[k] = bias[c0 + k];
                    if (D) D8[k] = D[c0 + k];
                }
                const float *zb = z ? z + b * sz[0] + c0 : NULL;
                const int64_t zs = z ? sz[1] : 0, bo = b * L * N;
                if (N == 16) /* constant N for the common shape, so that its loops unroll */
                    block_fwd_lanes(u + b * su[0] + c0, su[1], delta + b * sdelta[0] + c0, sdelta[1], zb, zs,
                                    out + b * sout[0] + c0, sout[1], A + c0 * N, B + bo, C + bo, 16, bias8, D8,
                                    softplus, L);
                else
                    block_fwd_lanes(u + b * su[0] + c0, su[1], delta + b * sdelta[0] + c0, sdelta[1], zb, zs,
                                    out + b * sout[0] + c0, sout[1], A + c0 * N, B + bo, C + bo, N, bias8, D8,
                                    softplus, L);
                continue;
            }
            float *u8 = scratch, *delta8 = u8 + VW * row, *z8 = delta8 + VW * row, *out8 = z8 + VW * row;
            float *dt = out8 + VW * row;
            /* where (b, c0)'s channel rows start, and their stride: in place, or in the block */
#define ROWS(x, s, buf, rs)                                                                             \
    const float *x##_rows = x && s[1] != 1 ? buf : x ? x + b * s[0] + c0 * s[2] : NULL;                  \
    const int64_t rs = x && s[1] != 1 ? L : x ? s[2] : 0;                                                \
    if (x && s[1] != 1) block_rows((float *)(x + b * s[0] + c0 * s[2]), s[1], s[2], width, L, buf, 1);
            ROWS(u, su, u8, u_rs)
            ROWS(delta, sdelta, delta8, delta_rs)
            ROWS(z, sz, z8, z_rs)
#undef ROWS
            float *out_base = out + b * sout[0] + c0 * sout[2];
            const int in_place = sout[1] == 1;
            for (int64_t k = 0; k < width; ++k) {
                const int64_t c = c0 + k, bo = b * L * N;
                const options opt = {bias, D, z ? z_rows + k * z_rs : NULL, softplus, c};
                float *o = in_place ? out_base + k * sout[2] : out8 + k * L;
                channel_forward(u_rows + k * u_rs, delta_rows + k * delta_rs, A + c * N, B + bo, C + bo, &opt, o,
                                NULL, L, V, dt);
            }
            if (!in_place) block_rows(out_base, sout[1], sout[2], width, L, out8, 0);
        }
        free(scratch);
        leave_ftz(csr);
    }
    return failed ? 2 : 0;
}

/* The strided forward (above); with reverse, the recurrence runs from step L - 1 down to 0 (the
 * backward direction of a bidirectional layer, without flipping its inputs and output): the
 * forward over the time-reversed sequence, each tensor read from its last step with its step
 * stride negated, B and C copied in reverse order. */
int drivemamba_scan_fwd_strided(const float *u, const int64_t *su, const float *delta, const int64_t *sdelta,
                                const float *A, const float *B, const float *C, const float *D, const float *z,
                                const int64_t *sz, const float *bias, int softplus, int reverse, float *out,
                                const int64_t *sout, int64_t batch, int64_t d, int64_t L, int64_t N,
                                int n_threads) {
    if (N > MAX_STATE || N % VW != 0) return 1;
    if (!reverse || L <= 1)
        return scan_fwd_strided(u, su, delta, sdelta, A, B, C, D, z, sz, bias, softplus, out, sout, batch, d, L, N,
                                n_threads);
    const int64_t ru[3] = {su[0], -su[1], su[2]}, rdelta[3] = {sdelta[0], -sdelta[1], sdelta[2]};
    const int64_t rout[3] = {sout[0], -sout[1], sout[2]};
    int64_t rz[3] = {0, 0, 0};
    if (z) rz[0] = sz[0], rz[1] = -sz[1], rz[2] = sz[2];
    float *BC = malloc(sizeof(float) * (size_t)(2 * batch * L * N));
    if (!BC) return 2;
    float *Br = BC, *Cr = BC + batch * L * N;
    for (int64_t b = 0; b < batch; ++b)
        for (int64_t t = 0; t < L; ++t) {
            memcpy(Br + (b * L + t) * N, B + (b * L + L - 1 - t) * N, sizeof(float) * (size_t)N);
            memcpy(Cr + (b * L + t) * N, C + (b * L + L - 1 - t) * N, sizeof(float) * (size_t)N);
        }
    const int status = scan_fwd_strided(u + (L - 1) * su[1], ru, delta + (L - 1) * sdelta[1], rdelta, A, Br, Cr, D,
                                        z ? z + (L - 1) * sz[1] : NULL, z ? rz : NULL, bias, softplus,
                                        out + (L - 1) * sout[1], rout, batch, d, L, N, n_threads);
    free(BC);
    return status;
}

/* Per-thread scratch of the backward pass. */
typedef struct {
    float *dt, *slope, *g;  /* [L]: dt, d(dt)/d(delta), dLoss/d(y before D and the gate) */
    vf *starts, *xs, *as;   /* chunk start states [n_chunks][V], a chunk's states and decays */
} scratch;

/* One channel backward, given g_out = dLoss/dout. First the gate: g = g_out * silu(z) and
 * dz = g_out * ypre * silu'(z). The recurrence's states are needed in reverse order: a forward
 * pass keeps the state entering every BWD_CHUNK steps; then the chunks are visited last to
 * first, each recomputing its states and decays into buffers that stay in L1, and running the
 * adjoint h_{t-1} = a_t * (h_t + g_t C_t) through them. dB and dC are summed over channels, so
 * they go to this thread's own buffers; dA, dD and dbias to this channel's entries, which only
 * this thread writes. */
static inline __attribute__((always_inline)) void channel_bwd(
    const float *restrict u, const float *restrict delta, const float *restrict A, const float *restrict B,
    const float *restrict C, const options *o, const float *restrict ypre, const float *restrict g_out,
    float *restrict du, float *restrict ddelta, float *restrict dz, float *restrict dA, float *restrict dD,
    float *restrict dbias, float *restrict dB, float *restrict dC, scratch *s, int64_t L, int V) {
    const int64_t n_chunks = (L + BWD_CHUNK - 1) / BWD_CHUNK, N = (int64_t)V * VW;
    float *restrict dt = s->dt, *restrict g = s->g;
    channel_dt(delta, o, L, dt, s->slope);
    for (int64_t t = 0; t < L; ++t) {
        if (o->z) {
            const float z = o->z[t], sig = vsigmoid(splat(z))[0];
            g[t] = g_out[t] * z * sig;
            dz[t] = g_out[t] * ypre[t] * sig * (1.0f + z * (1.0f - sig));
        } else {
            g[t] = g_out[t];
        }
    }

    vf x[MAX_STATE / VW], h[MAX_STATE / VW], dA_acc[MAX_STATE / VW];
    vf A_row[MAX_STATE / VW], a_row[MAX_STATE / VW]; /* A, and A log2(e) for vexp2 */
    for (int j = 0; j < V; ++j) {
        x[j] = h[j] = dA_acc[j] = splat(0.0f);
        A_row[j] = load(A + j * VW);
        a_row[j] = A_row[j] * LOG2E;
    }
    for (int64_t k = 0; k < n_chunks; ++k) { /* pass 1: the state entering each chunk */
        for (int j = 0; j < V; ++j) s->starts[k * V + j] = x[j];
        const int64_t end = (k + 1) * BWD_CHUNK < L ? (k + 1) * BWD_CHUNK : L;
        for (int64_t t = k * BWD_CHUNK; t < end; ++t) {
            const float dt_t = dt[t], du_t = dt_t * u[t];
            for (int j = 0; j < V; ++j) x[j] = vexp2(a_row[j] * dt_t) * x[j] + load(B + t * N + j * VW) * du_t;
        }
    }

    const float D = o->D ? o->D[o->c] : 0.0f;
    float dD_acc = 0.0f, dbias_acc = 0.0f;
    for (int64_t k = n_chunks - 1; k >= 0; --k) { /* pass 2: chunks in reverse */
        const int64_t t0 = k * BWD_CHUNK;
        const int64_t len = (t0 + BWD_CHUNK < L ? t0 + BWD_CHUNK : L) - t0;
        for (int j = 0; j < V; ++j) x[j] = s->starts[k * V + j];
        for (int64_t i = 0; i < len; ++i) { /* this chunk's decays a_t and states x_t */
            const float dt_t = dt[t0 + i], du_t = dt_t * u[t0 + i];
            for (int j = 0; j < V; ++j) {
                const vf a = vexp2(a_row[j] * dt_t);
                s->as[i * V + j] = a;
                x[j] = a * x[j] + load(B + (t0 + i) * N + j * VW) * du_t;
                s->xs[i * V + j] = x[j];
            }
        }
        for (int64_t i = len - 1; i >= 0; --i) {
            const int64_t t = t0 + i;
            const float dt_t = dt[t], u_t = u[t], g_t = g[t];
            const vf *xprev = i > 0 ? s->xs + (i - 1) * V : s->starts + k * V;
            vf du_acc = splat(0.0f), ddt_acc = splat(0.0f);
            for (int j = 0; j < V; ++j) {
                const int64_t off = t * N + j * VW;
                const vf Bv = load(B + off);
                const vf ht = h[j] + load(C + off) * g_t; /* dLoss/dx_t, all paths */
                store(dC + off, load(dC + off) + s->xs[i * V + j] * g_t);
                store(dB + off, load(dB + off) + ht * (dt_t * u_t));
                du_acc += ht * Bv;
                const vf ha = ht * s->as[i * V + j] * xprev[j]; /* through the decay exp(dt A) */
                ddt_acc += ht * Bv * u_t + ha * A_row[j];
                dA_acc[j] += ha * dt_t;
                h[j] = ht * s->as[i * V + j];
            }
            du[t] = hsum(du_acc) * dt_t + g_t * D;
            ddelta[t] = hsum(ddt_acc) * s->slope[t];
            dD_acc += g_t * u_t;
            dbias_acc += ddelta[t];
        }
    }
    for (int j = 0; j < V; ++j) store(dA + j * VW, load(dA + j * VW) + dA_acc[j]);
    if (dD) dD[o->c] += dD_acc;
    if (dbias) dbias[o->c] += dbias_acc;
}

/* Gradients of drivemamba_scan_fwd's output. dA [d, N], dD [d], dbias [d] are zeroed by the
 * caller (dD, dbias NULL when D, bias are); dz is NULL when z is; ypre is the forward's
 * (read when z is given). dB_parts, dC_parts: [n_threads, batch, L, N], zeroed by the caller and
 * summed over threads by the caller. Threads split the channels and loop over the batch, so
 * each channel's entries of dA, dD and dbias have one writer. */
int drivemamba_scan_bwd(const float *u, const float *delta, const float *A, const float *B, const float *C,
                        const float *D, const float *z, const float *bias, int softplus, const float *ypre,
                        const float *g_out, float *du, float *ddelta, float *dA, float *dB_parts,
                        float *dC_parts, float *dD, float *dz, float *dbias, int64_t batch, int64_t d,
                        int64_t L, int64_t N, int n_threads) {
    if (N > MAX_STATE || N % VW != 0) return 1;
    const int64_t n_chunks = (L + BWD_CHUNK - 1) / BWD_CHUNK;
    const int V = (int)(N / VW);
    const size_t Lsz = (size_t)(L > 0 ? L : 1);
    int failed = 0;
#pragma omp parallel num_threads(n_threads)
    {
        const unsigned int csr = enter_ftz();
        const int tid = omp_get_thread_num();
        scratch s = {
            malloc(sizeof(float) * Lsz), malloc(sizeof(float) * Lsz), malloc(sizeof(float) * Lsz),
            /* aligned: these buffers are read and written as whole vectors */
            aligned_alloc(sizeof(vf), sizeof(vf) * (size_t)((n_chunks > 0 ? n_chunks : 1) * V)),
            aligned_alloc(sizeof(vf), sizeof(vf) * (size_t)(BWD_CHUNK * V)),
            aligned_alloc(sizeof(vf), sizeof(vf) * (size_t)(BWD_CHUNK * V)),
        };
        const int ok = s.dt && s.slope && s.g && s.starts && s.xs && s.as;
        if (!ok) {
#pragma omp atomic write
            failed = 1;
        }
        float *dB_t = dB_parts + (int64_t)tid * batch * L * N;
        float *dC_t = dC_parts + (int64_t)tid * batch * L * N;
#pragma omp for schedule(static)
        for (int64_t c = 0; c < d; ++c) {
            if (!ok) continue;
            for (int64_t b = 0; b < batch; ++b) {
                const int64_t o = (b * d + c) * L, bo = b * L * N;
                const options opt = {bias, D, z ? z + o : NULL, softplus, c};
                const float *yp = ypre ? ypre + o : NULL;
                float *dzo = dz ? dz + o : NULL;
                if (V == 2)
                    channel_bwd(u + o, delta + o, A + c * N, B + bo, C + bo, &opt, yp, g_out + o, du + o,
                                ddelta + o, dzo, dA + c * N, dD, dbias, dB_t + bo, dC_t + bo, &s, L, 2);
                else
                    channel_bwd(u + o, delta + o, A + c * N, B + bo, C + bo, &opt, yp, g_out + o, du + o,
                                ddelta + o, dzo, dA + c * N, dD, dbias, dB_t + bo, dC_t + bo, &s, L, V);
            }
        }
        free(s.dt);
        free(s.slope);
        free(s.g);
        free(s.starts);
        free(s.xs);
        free(s.as);
        leave_ftz(csr);
    }
    return failed ? 2 : 0;
}

/* Mamba's causal depthwise convolution and its SiLU, on [batch, L, d] rows (element (b, t, c) of
 * x at x[b * sx[0] + t * sx[1] + c * sx[2]]; of out at out[(b * L + t) * out_row + c], so that a
 * caller can hand out slices of the channels):
 *
 *     out[b, t, c] = silu(bias[c] + sum_k w[c, k] * x[b, t - (K - 1) + k, c])   (x = 0 before t = 0)
 *
 * i.e. nn.Conv1d(d, d, K, groups=d, padding=K - 1) cut to the first L outputs, then SiLU; with
 * reverse, the same over the time-reversed sequence, written back in the original order (the
 * backward direction's convolution, without flips). Where a step's channels are adjacent
 * (sx[2] = 1), 8 channels to a vector; threads split the steps.
 * bias may be NULL. Returns 1 for K outside [1, 16], 2 out of memory. */
int drivemamba_causal_conv1d_silu(const float *x, const int64_t *sx, const float *w, const float *bias, int reverse,
                                  float *out, int64_t out_row, int64_t batch, int64_t L, int64_t d, int64_t K,
                                  int n_threads) {
    if (K < 1 || K > 16) return 1;
    const int64_t vec_end = sx[2] == 1 ? d / VW * VW : 0; /* channels done 8 at a time */
    float *wt = malloc(sizeof(float) * (size_t)(K * (d > 0 ? d : 1))); /* w as [K, d]: tap k's 8 weights adjacent */
    if (!wt) return 2;
    for (int64_t c = 0; c < d; ++c)
        for (int64_t k = 0; k < K; ++k) wt[k * d + c] = w[c * K + k];
    const int64_t st = reverse ? -sx[1] : sx[1]; /* reversed: step t of the reversed sequence is L - 1 - t */
#pragma omp parallel for schedule(static) num_threads(n_threads)
    for (int64_t bt = 0; bt < batch * L; ++bt) {
        const int64_t b = bt / L, t = bt % L;
        const float *xb = x + b * sx[0] + (reverse ? (L - 1) * sx[1] : 0);
        float *o = out + (b * L + (reverse ? L - 1 - t : t)) * out_row;
        for (int64_t c = 0; c < vec_end; c += VW) {
            vf acc = splat(0.0f);
            if (bias) acc = load(bias + c);
            for (int64_t k = 0; k < K; ++k) {
                const int64_t s = t - (K - 1) + k;
                if (s < 0) continue;
                acc += load(wt + k * d + c) * load(xb + s * st + c);
            }
            store(o + c, acc * vsigmoid(acc));
        }
        for (int64_t c = vec_end; c < d; ++c) {
            float acc = bias ? bias[c] : 0.0f;
            for (int64_t k = 0; k < K; ++k) {
                const int64_t s = t - (K - 1) + k;
                if (s >= 0) acc += w[c * K + k] * xb[s * st + c * sx[2]];
            }
            o[c] = acc * vsigmoid(splat(acc))[0];
        }
    }
    free(wt);
    return 0;
}
