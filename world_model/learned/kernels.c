/* The planner's hot path in C (world_model/fast.py's C path), loaded through ctypes (world_model/ckernels.py).
 *
 * rssm_imagine runs a whole population's imagination, prior rollout and reward head, as matmul
 * micro-kernels over packed weights with the elementwise work fused into their epilogues (see below);
 * rssm_imagine_bf16 is the same with its matmuls in bfloat16 where the CPU has AVX512_BF16 (further below).
 * exp and log are Cephes-style polynomials: the scalar versions here are written so the compiler
 * vectorizes them (libm's expf/logf are scalar calls unless -ffast-math); with AVX-512 the epilogues use
 * intrinsic versions. GCC only if-converts the clamps and selects under -ffinite-math-only
 * -fno-signed-zeros (no reassociation: the polynomials are evaluated as written), so the scalar code handles
 * NaN by integer tests the compiler cannot fold (the AVX-512 code by clamps in inline asm): a NaN among the
 * inputs gives NaN outputs, which the MPC's non-finite check relies on, and an inf gives what torch gives.
 * Accuracy: exp within ~2 ulp, so activations agree with torch's to ~1e-6.
 *
 * All matrices are row-major float32 with a row stride (ld, in elements) of their own.
 */
#include <stdint.h>
#include <string.h>

static inline float from_bits(uint32_t i) {
    float f;
    memcpy(&f, &i, sizeof f);
    return f;
}

static inline uint32_t to_bits(float f) {
    uint32_t i;
    memcpy(&i, &f, sizeof i);
    return i;
}

/* 1 where x is NaN: an integer test, which GCC cannot fold away under -ffinite-math-only. */
static inline uint32_t nan_in(float x) { return (to_bits(x) & 0x7fffffffu) > 0x7f800000u; }

/* a where take (0 or 1), else b: a bit blend, since GCC does not if-convert a float select on an integer test
 * (and left some on float tests as branches). */
static inline float select_(uint32_t take, float a, float b) {
    uint32_t m = -take;
    return from_bits((to_bits(a) & m) | (to_bits(b) & ~m));
}

/* y, or x where x is NaN. */
static inline float keep_nan(float x, float y) { return select_(nan_in(x), x, y); }

/* nan_if(nan_in(a) | nan_in(b) | ..., y): y, or NaN where any input is NaN. Each input is tested on its
 * own: a probe sum of them would be NaN for inf - inf, where torch's result is finite. */
static inline float nan_if(uint32_t any, float y) { return select_(any, from_bits(0x7fc00000u), y); }

static inline float exp_(float x) {
    /* e^x = 2^n · e^r, n = round(x / ln 2), |r| <= ln2 / 2; clamped to float's range. */
    x = x > 88.3762626647949f ? 88.3762626647949f : x;
    x = x < -87.3365447504f ? -87.3365447504f : x;
    float fx = x * 1.44269504088896341f + 0.5f;
    int n = (int)fx;
    n -= (float)n > fx; /* floor */
    float fn = (float)n;
    float r = x - fn * 0.693359375f + fn * 2.12194440e-4f;
    float y = 1.9875691500e-4f;
    y = y * r + 1.3981999507e-3f;
    y = y * r + 8.3334519073e-3f;
    y = y * r + 4.1665795894e-2f;
    y = y * r + 1.6666665459e-1f;
    y = y * r + 5.0000001201e-1f;
    y = y * r * r + r + 1.0f;
    return y * from_bits((uint32_t)(n + 127) << 23);
}

static inline float log_(float x) {
    /* ln x for x >= 1 (all softplus needs): x = m · 2^e, m in [sqrt(1/2), sqrt(2)). */
    uint32_t bits = to_bits(x);
    int e = (int)((bits >> 23) & 0xff) - 126;
    float m = from_bits((bits & 0x007fffff) | 0x3f000000); /* in [0.5, 1) */
    int small = m < 0.707106781186547524f;
    e -= small;
    m = m - 1.0f + (float)small * m; /* 2m - 1 below sqrt(1/2), else m - 1 */
    float z = m * m;
    float y = 7.0376836292e-2f;
    y = y * m - 1.1514610310e-1f;
    y = y * m + 1.1676998740e-1f;
    y = y * m - 1.2420140846e-1f;
    y = y * m + 1.4249322787e-1f;
    y = y * m - 1.6668057665e-1f;
    y = y * m + 2.0000714765e-1f;
    y = y * m - 2.4999993993e-1f;
    y = y * m + 3.3333331174e-1f;
    y = y * m * z;
    float fe = (float)e;
    y += -2.12194440e-4f * fe;
    y += -0.5f * z;
    return m + y + 0.693359375f * fe;
}

/* ELU(x) = max(x, e^min(x, 0) - 1) (e^x - 1 >= x): min/max instead of a select, so it vectorizes. */
static inline float elu_(float x) {
    return keep_nan(x, __builtin_fmaxf(x, exp_(__builtin_fminf(x, 0.0f)) - 1.0f));
}
static inline float sigmoid_(float x) { return 1.0f / (1.0f + exp_(-x)); }
static inline float tanh_(float x) { return 2.0f / (1.0f + exp_(-2.0f * x)) - 1.0f; }
/* softplus(x) = max(x, 0) + ln(1 + e^-|x|). */
static inline float softplus_(float x) {
    return __builtin_fmaxf(x, 0.0f) + log_(1.0f + exp_(-__builtin_fabsf(x)));
}

/* ------------------------------------------------------------------------------------------------
 * The whole imagination of a population in one call: the prior rollout and the reward head, as matmul
 * micro-kernels whose epilogues apply the bias, GRU gates, ELU and prior sample while the output tile is
 * still in registers or L1. A block of R rows is carried through all H steps, so its activations stay in
 * L1/L2 and the weights (1.5 MB at PlaNet size) stream from L2.
 *
 * Why: timed alone, these matmul shapes run at the fp32 peak, but a step issued as separate library calls
 * (matmul, then a pass over its output) streamed [rows, 800] intermediates through L2 and paid per-call and
 * per-op overhead. Weights are packed once (world_model/fast.py, ``pack_weights``) into 16-column blocks,
 * K-major, so a micro-kernel reads them as one sequential stream; padded columns are zero. Each dot product
 * is summed in k order; results agree with torch's to ~1e-6.
 */
#define VL 16
#define MAX_HEAD 8  /* reward head layers */
#if defined(__AVX512F__)
typedef float v16 __attribute__((vector_size(64)));
#define MR 12       /* rows per dense micro-tile: 12 x 2 vectors = 24 accumulators (a block's last: 8 or 4) */
#define MR_GRU 6    /* rows per GRU micro-tile: 6 x 3 gate vectors (+ n's other part) (last: 4 or 2) */
static inline v16 vzero(void) { return (v16){0}; }
static inline v16 vadd(v16 a, v16 b) { return a + b; }
static inline v16 vfma(v16 c, float s, v16 x) { return c + s * x; }  /* contracted to one FMA, as c += s * x */
static inline v16 vfmav(v16 c, v16 a, v16 b) { return c + a * b; }
#else
/* Without AVX-512 a 64-byte GCC vector is lowered through the stack (a GRU-shaped tile ran at 3 GFLOP/s on an
 * AVX2 Zen 3 core against torch's 87), so 16 lanes are a few native vectors side by side: the same
 * arithmetic per lane, in the same order. Native registers are fewer and narrower, so the tiles are smaller
 * (-DMR=, -DMR_GRU= override them). */
#if defined(__AVX__)
#define VPARTS 2
/* Dense layers one 16-column block at a time, 6 rows (BLIS's Haswell shape): 6 x 2 ymm accumulators, 2 weight
 * ymm and a broadcast fill 15 of the 16 registers, where 2 rows x 32 columns held 8 accumulators, FMA latency
 * x pipes on Zen 3 with no slack (17 % fewer cycles in those layers there). The prior's output layer needs
 * both 16-column halves of a block at once, so it keeps 2-row tiles (MR_PAIR). */
#ifndef MR
#define MR 6
#endif
#define DENSE_NV 1
#define MR_PAIR 2
/* GRU tiles of 4 rows x 8 units (one ymm each of r, u, n): 12 accumulators, the 3 weight vectors and a
 * broadcast fill the 16 registers, so each weight load serves 4 rows. The 16-unit tiles of 2 rows had no
 * register left for the weights and loaded each twice, as an FMA operand, 14 loads per 12 FMAs. */
#ifndef MR_GRU
#define MR_GRU 4
#endif
#define GRU_UNITS 8
/* A GRU phase's weight panel (K x 48 floats: 38 KB at PlaNet's 200 units) overflows Zen 3's 32-KB L1, so
 * each 2-row tile streamed it from L2; K is taken in chunks of at most GRU_KC (two of 100 there) whose panel
 * stays in L1 across the row block, the accumulators carried through the tile's scratch between chunks. */
#ifndef GRU_KC
#define GRU_KC 128
#endif
#else
#define VPARTS 4 /* SSE / NEON: 16-byte vectors */
#endif
typedef float vpart __attribute__((vector_size(64 / VPARTS)));
typedef struct {
    vpart p[VPARTS];
} v16;
#ifndef MR
#define MR 2
#endif
#ifndef MR_GRU
#define MR_GRU 2
#endif
static inline v16 vzero(void) { return (v16){{{0}}}; }
static inline v16 vadd(v16 a, v16 b) {
    for (int i = 0; i < VPARTS; i++) a.p[i] += b.p[i];
    return a;
}
static inline v16 vfma(v16 c, float s, v16 x) {
    for (int i = 0; i < VPARTS; i++) c.p[i] += s * x.p[i];
    return c;
}
static inline v16 vfmav(v16 c, v16 a, v16 b) {
    for (int i = 0; i < VPARTS; i++) c.p[i] += a.p[i] * b.p[i];
    return c;
}
/* Part by part: one memcpy of the whole struct went through a stack temporary, whose narrower stores the
 * wider loads then could not forward from (a ~4x slower GRU). */
static inline v16 load16(const float *p) {
    v16 v;
    for (int i = 0; i < VPARTS; i++) memcpy(&v.p[i], p + i * (VL / VPARTS), sizeof v.p[i]);
    return v;
}

static inline void store16(float *p, v16 v) {
    for (int i = 0; i < VPARTS; i++) memcpy(p + i * (VL / VPARTS), &v.p[i], sizeof v.p[i]);
}
#endif

#ifndef GRU_UNITS
#define GRU_UNITS 16 /* units per GRU micro-tile: a whole 16-unit block */
#endif
#ifndef GRU_KC
#define GRU_KC 1048576 /* one chunk: a whole phase's panel fits the L1 of the AVX-512 CPUs it was tuned on */
#endif
#ifndef DENSE_NV
#define DENSE_NV 2 /* column blocks per dense micro-tile (1 or 2) */
#endif
#ifndef MR_PAIR
#define MR_PAIR MR /* rows per tile of the prior's output layer, which takes two column blocks at once */
#endif
/* The update's observe loop (observe_forward / observe_backward, below): rows per micro-tile, column blocks. */
#if defined(__AVX512F__)
#ifndef MR_LOOP
#define MR_LOOP 8  /* rows per loop micro-tile: 8 x 2 vectors = 16 accumulators */
#endif
#define NV_LOOP 2
#elif defined(__AVX2__)
#ifndef MR_LOOP
#define MR_LOOP 6  /* 6 rows x one 16-column block: 12 ymm accumulators, 2 for the weights, a broadcast */
#endif
#define NV_LOOP 1
#else
#ifndef MR_LOOP
#define MR_LOOP 2
#endif
#define NV_LOOP 1
#endif
#if MR_LOOP < 1 || MR_LOOP > 8
#error "MR_LOOP: 1 to 8 rows"
#endif

#if defined(__AVX512F__)
static inline v16 load16(const float *p) {
    v16 v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void store16(float *p, v16 v) { memcpy(p, &v, sizeof v); }
#endif

/* The epilogues' activations on 16 lanes. With AVX-512, exp is a rounding by the 1.5 * 2^23 trick, a
 * polynomial and scalef (no clamps but the argument's), and 1/d is rcp14 + one Newton step (~1 ulp)
 * instead of a division: a PlaNet evaluation ~5 % faster. NaN passes through every op but the clamps;
 * those are vmaxps/vminps in inline asm with the argument as the source returned on NaN (under
 * -ffinite-math-only GCC would treat the intrinsics as commutative and may swap their operands), or, where
 * a plain min/max may drop a NaN (elu16's inner clamp), a later max_keep restores it. The integer NaN
 * tests this replaced cost ~1 % of an evaluation. Without AVX-512, the scalar code above (with its NaN
 * tests), vectorized by GCC. */
#if defined(__AVX512F__)
#include <immintrin.h>

/* max(c, x) and min(c, x), x where x is NaN. */
static inline __m512 max_keep(__m512 c, __m512 x) {
    __m512 y;
    __asm__("vmaxps %1, %2, %0" : "=v"(y) : "v"(x), "v"(c));
    return y;
}

static inline __m512 min_keep(__m512 c, __m512 x) {
    __m512 y;
    __asm__("vminps %1, %2, %0" : "=v"(y) : "v"(x), "v"(c));
    return y;
}

/* e^r on |r| <= ln2/2 by a degree-6 minimax polynomial (Lawson fit of the relative error: 1.9e-9, ~1.6 ulp
 * after float32 rounding), in Horner form: two fewer ops than exp_'s Cephes form, as accurate. */
static inline __m512 exp_reduced16(__m512 r) {
    __m512 y = _mm512_set1_ps(1.383683062158525e-3f);
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(8.374815806746483e-3f));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.166822507977486e-2f));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.6666419804096222e-1f));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.9999991059303284e-1f));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.0f));
    return _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.0f));
}

/* e^(s x), s x clamped to [-104, 88]: e^r 2^n with n = round(s x / ln 2) by the 1.5 * 2^23 trick (exact for
 * |n| < 2^22; 2 ops where mul + roundscale is 3) and r = s x - n ln 2 in two parts; s is a constant
 * (1, -1, -2), folded into the reduction so the callers need not negate or double the argument. */
static inline __m512 exp16s(__m512 x, const float s) {
    const float lo = s > 0 ? -104.0f / s : 88.0f / s, hi = s > 0 ? 88.0f / s : -104.0f / s;
    const __m512 magic = _mm512_set1_ps(12582912.0f);
    x = min_keep(_mm512_set1_ps(hi), max_keep(_mm512_set1_ps(lo), x));
    __m512 n = _mm512_sub_ps(_mm512_fmadd_ps(x, _mm512_set1_ps(s * 1.44269504088896341f), magic), magic);
    __m512 r;
    if (s == 1.0f) r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
    else if (s == -1.0f) r = _mm512_fnmsub_ps(n, _mm512_set1_ps(0.693359375f), x);
    else r = _mm512_fnmsub_ps(n, _mm512_set1_ps(0.693359375f), _mm512_mul_ps(x, _mm512_set1_ps(-s)));
    r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
    return _mm512_scalef_ps(exp_reduced16(r), n);
}

static inline __m512 exp16(__m512 x) { return exp16s(x, 1.0f); }

/* 1 / (1 + e^(s x)) for s = -1 (the sigmoid) or -2 (the tanh's): 1 + e >= 1 and finite, so rcp14 + one
 * Newton step is exact to ~1 ulp. */
static inline __m512 inv1p_exp16(__m512 x, const float s) {
    __m512 d = _mm512_add_ps(_mm512_set1_ps(1.0f), exp16s(x, s));
    __m512 y = _mm512_rcp14_ps(d);
    return _mm512_fmadd_ps(_mm512_fnmadd_ps(d, y, _mm512_set1_ps(1.0f)), y, y);
}

static inline __m512 sigmoid16(__m512 x) { return inv1p_exp16(x, -1.0f); }

/* ELU(x) = max(e^min(x, 0) - 1, x) */
static inline __m512 elu16(__m512 x) {
    return max_keep(_mm512_sub_ps(exp16(_mm512_min_ps(_mm512_setzero_ps(), x)), _mm512_set1_ps(1.0f)), x);
}

/* ln y for y in [1, 2] (all softplus needs): log_'s polynomial on y or y / 2, whichever is in
 * [sqrt(1/2), sqrt(2)). */
static inline __m512 log12_16(__m512 y) {
    __mmask16 big = _mm512_cmp_ps_mask(y, _mm512_set1_ps(1.41421356237309505f), _CMP_GT_OQ);
    __m512 m = _mm512_sub_ps(_mm512_mask_mul_ps(y, big, y, _mm512_set1_ps(0.5f)), _mm512_set1_ps(1.0f));
    __m512 e = _mm512_maskz_mov_ps(big, _mm512_set1_ps(1.0f));
    __m512 z = _mm512_mul_ps(m, m);
    __m512 p = _mm512_set1_ps(7.0376836292e-2f);
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(-1.1514610310e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(1.1676998740e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(-1.2420140846e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(1.4249322787e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(-1.6668057665e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(2.0000714765e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(-2.4999993993e-1f));
    p = _mm512_fmadd_ps(p, m, _mm512_set1_ps(3.3333331174e-1f));
    p = _mm512_mul_ps(_mm512_mul_ps(p, m), z);
    p = _mm512_fmadd_ps(e, _mm512_set1_ps(-2.12194440e-4f), p);
    p = _mm512_fmadd_ps(z, _mm512_set1_ps(-0.5f), p);
    return _mm512_fmadd_ps(e, _mm512_set1_ps(0.693359375f), _mm512_add_ps(m, p));
}

/* softplus(x) = max(x, 0) + ln(1 + e^-|x|) */
static inline __m512 softplus16(__m512 x) {
    __m512 e = exp16s(_mm512_abs_ps(x), -1.0f);
    return _mm512_add_ps(max_keep(_mm512_setzero_ps(), x), log12_16(_mm512_add_ps(_mm512_set1_ps(1.0f), e)));
}

static inline v16 act16(v16 x, int act) { return act ? (v16)elu16((__m512)x) : x; }

/* The GRU outputs ho[r * ld] (16 units) of a micro-tile's mr rows from their pre-activations less the biases
 * b: r, u and n's h part in registers (gr, gu, gh), n's x part in gx[r], and the previous state hp[r * ld].
 * Phase by phase over the rows (all r, then u, then n, then h) rather than row after row: the rows'
 * independent sigmoid chains sit next to each other in program order, which the out-of-order core
 * overlaps better (~1-2 % of an evaluation). */
static inline __attribute__((always_inline)) void gru_tile_out(int mr, const v16 *gr, const v16 *gu, const v16 *gh,
                                                               const float (*gx)[4 * VL], const float *restrict b,
                                                               const float *restrict hp, float *restrict ho,
                                                               int64_t ld) {
    __m512 r[MR_GRU], u[MR_GRU], n[MR_GRU];
    for (int i = 0; i < mr; i++) r[i] = sigmoid16(_mm512_add_ps((__m512)gr[i], _mm512_loadu_ps(b)));
    for (int i = 0; i < mr; i++) u[i] = sigmoid16(_mm512_add_ps((__m512)gu[i], _mm512_loadu_ps(b + VL)));
    for (int i = 0; i < mr; i++) { /* tanh y = 2 / (1 + e^-2y) - 1 */
        __m512 xn = _mm512_add_ps(_mm512_loadu_ps(gx[i] + 2 * VL), _mm512_loadu_ps(b + 2 * VL));
        __m512 hh = _mm512_add_ps((__m512)gh[i], _mm512_loadu_ps(b + 3 * VL));
        n[i] = _mm512_fmsub_ps(_mm512_set1_ps(2.0f), inv1p_exp16(_mm512_fmadd_ps(r[i], hh, xn), -2.0f),
                               _mm512_set1_ps(1.0f));
    }
    for (int i = 0; i < mr; i++) {
        __m512 h = _mm512_loadu_ps(hp + i * ld);
        _mm512_storeu_ps(ho + i * ld, _mm512_fmadd_ps(u[i], _mm512_sub_ps(h, n[i]), n[i]));
    }
}

/* z[:n] = mean + (softplus(raw) + min_std) e[:n] (or mean when e is NULL) from acc = (mean, raw) - bias. */
static inline void prior_sample(float *restrict z, const float *restrict acc, const float *restrict b,
                                const float *restrict e, int64_t n, float min_std) {
    __mmask16 lanes = (__mmask16)((1u << n) - 1u);
    __m512 mean = _mm512_add_ps(_mm512_loadu_ps(acc), _mm512_loadu_ps(b));
    if (e) {
        __m512 raw = _mm512_add_ps(_mm512_loadu_ps(acc + VL), _mm512_loadu_ps(b + VL));
        __m512 std = _mm512_add_ps(softplus16(raw), _mm512_set1_ps(min_std));
        mean = _mm512_fmadd_ps(std, _mm512_maskz_loadu_ps(lanes, e), mean);
    }
    _mm512_mask_storeu_ps(z, lanes, mean);
}
#else
static inline v16 act16(v16 x, int act) {
    if (!act) return x;
    float t[VL];
    store16(t, x);
    for (int j = 0; j < VL; j++) t[j] = elu_(t[j]);
    return load16(t);
}

static inline void gru_tile_out(int mr, const v16 *gr, const v16 *gu, const v16 *gh, const float (*gx)[4 * VL],
                                const float *restrict b, const float *restrict hp, float *restrict ho, int64_t ld) {
    for (int i = 0; i < mr; i++) {
        float tr[VL], tu[VL], th[VL];
        store16(tr, gr[i]), store16(tu, gu[i]), store16(th, gh[i]);
        for (int j = 0; j < VL; j++) {
            float pr = tr[j] + b[j], pu = tu[j] + b[VL + j];
            float xn = gx[i][2 * VL + j] + b[2 * VL + j], hh = th[j] + b[3 * VL + j], h = hp[i * ld + j];
            float r = sigmoid_(pr), u = sigmoid_(pu);
            float n = tanh_(xn + r * hh);
            ho[i * ld + j] = nan_if(nan_in(pr) | nan_in(pu) | nan_in(xn) | nan_in(hh) | nan_in(h), n + u * (h - n));
        }
    }
}

static inline void prior_sample(float *restrict z, const float *restrict acc, const float *restrict b,
                                const float *restrict e, int64_t n, float min_std) {
    if (e) {
        for (int64_t j = 0; j < n; j++) {
            float mean = acc[j] + b[j], raw = acc[VL + j] + b[VL + j];
            z[j] = nan_if(nan_in(mean) | nan_in(raw) | nan_in(e[j]), mean + (softplus_(raw) + min_std) * e[j]);
        }
    } else {
        for (int64_t j = 0; j < n; j++) z[j] = acc[j] + b[j];
    }
}
#endif

typedef struct {
    int64_t D, S, U, A;              /* deter, stoch, hidden width, action */
    const float *w_x, *b_x;          /* [ceil(U/16)][S + A][16], [..16]: the GRU input layer on [z, a] */
    const float *w_gx, *w_gh, *b_g;  /* [ceil(D/16)][U or D][48]: W_ih, W_hh's r, u, n columns of each 16-unit
                                        block; [ceil(D/16)][64]: b_ih + b_hh for r and u, then b_ih_n, b_hh_n */
    const float *w_p1, *b_p1;        /* [ceil(U/16)][D][16]: the prior's first layer */
    const float *w_p2, *b_p2;        /* [ceil(S/16)][U][32]: its output layer, mean and raw-std columns */
    int64_t n_head;                  /* reward head layers, input [h, z], ELU between, the last 1 wide */
    int64_t head_width[MAX_HEAD];    /* their output widths */
    const float *w_head[MAX_HEAD], *b_head[MAX_HEAD]; /* [ceil(width/16)][in][16], [..16]; the last layer,
                                                         when not the first: [pad16(in)] (see dense_layer) */
    float min_std;
} rssm_weights;

static inline int64_t pad16(int64_t n) { return (n + VL - 1) / VL * VL; }

/* -DLATENT_MPC_PROFILE (through $LATENT_MPC_CFLAGS) builds a copy that sums the time-stamp counter over each
 * stage of a step into rssm_profile_cycles: the GRU input layer, the GRU, the prior's two layers (the
 * second with the sample) and the reward head's layers (benchmarks/kernel_ab.py --profile reads it). */
#ifdef LATENT_MPC_PROFILE
#include <x86intrin.h>
uint64_t rssm_profile_cycles[4 + MAX_HEAD];
#define PROFILE_START uint64_t prof_t0 = __rdtsc();
#define PROFILE_STAGE(i)                                  \
    {                                                     \
        uint64_t prof_t1 = __rdtsc();                     \
        rssm_profile_cycles[i] += prof_t1 - prof_t0;      \
        prof_t0 = prof_t1;                                \
    }
#else
#define PROFILE_START
#define PROFILE_STAGE(i)
#endif

/* Rows of the micro-tile that starts ``left`` rows before the block's end: ``full``, or the shorter rest. */
static inline int tile_rows(int64_t left, int full) { return left < full ? (int)left : full; }

/* What a dense micro-tile does with its accumulators: out = them (the prior's output layer, whose epilogue
 * needs both halves), them + bias, or ELU(them + bias). */
enum { EPI_STORE, EPI_BIAS, EPI_ELU };

/* A dense micro-tile's epilogue: its mr rows of accumulators (c1 too when nv is 2) to out, as epi says. */
static inline __attribute__((always_inline)) void tile_store(const v16 *c0, const v16 *c1, int nv, int epi,
                                                             const float *bias, float *restrict out, int64_t ldo,
                                                             int mr) {
    for (int r = 0; r < mr; r++) {
        if (epi == EPI_STORE) {
            store16(out + r * ldo, c0[r]);
            if (nv == 2) store16(out + r * ldo + VL, c1[r]);
        } else {
            store16(out + r * ldo, act16(vadd(c0[r], load16(bias)), epi == EPI_ELU));
            if (nv == 2) store16(out + r * ldo + VL, act16(vadd(c1[r], load16(bias + VL)), epi == EPI_ELU));
        }
    }
}

/* out[r, :16 nv] = epi(a1[r, :K1] @ B[:K1] + a2[r, :K2] @ B[K1:]) for the mr (<= MR) rows of a1, a2
 * (strides ld1, ld2), B being the streams B0, B1 of [K1 + K2][ldb]. Inlined with constant mr, nv and epi,
 * so the accumulators stay in registers through both inputs and the epilogue. */
static inline __attribute__((always_inline)) void tile_dense_n(const float *restrict a1, int64_t ld1, int64_t K1,
                                                               const float *restrict a2, int64_t ld2, int64_t K2,
                                                               const float *restrict b0, const float *restrict b1,
                                                               int64_t ldb, int nv, int epi, const float *bias,
                                                               float *restrict out, int64_t ldo, int mr) {
    v16 c0[MR], c1[MR];
    for (int r = 0; r < mr; r++) c0[r] = c1[r] = vzero();
    const float *restrict as[2] = {a1, a2};
    const int64_t lds[2] = {ld1, ld2}, Ks[2] = {K1, K2};
    for (int part = 0; part < 2; part++) { /* a1's K1 rows of B, then a2's K2 */
        const float *restrict a = as[part];
        for (int64_t k = 0; k < Ks[part]; k++) {
            v16 x0 = load16(b0 + k * ldb);
            v16 x1 = nv == 2 ? load16(b1 + k * ldb) : x0;
#pragma GCC unroll 12
            for (int r = 0; r < mr; r++) {
                float s = a[r * lds[part] + k];
                c0[r] = vfma(c0[r], s, x0);
                if (nv == 2) c1[r] = vfma(c1[r], s, x1);
            }
        }
        b0 += Ks[part] * ldb, b1 += Ks[part] * ldb;
    }
    tile_store(c0, c1, nv, epi, bias, out, ldo, mr);
}

/* A row block's last, shorter tile (MR 12: 8 or 4 rows, MR 6: 4 or 2; blocks are multiples of 4 rows). Kept
 * out of line so the full tiles' code stays as it is: inlining every variant measured slower. */
#if MR > 4
#define TAIL_CASE(NV, EPI)                                                                            \
    if (nv == NV && epi == EPI) {                                                                     \
        if (mr == 8) tile_dense_n(a1, ld1, K1, a2, ld2, K2, b0, b1, ldb, NV, EPI, bias, out, ldo, 8);     \
        else if (mr == 4) tile_dense_n(a1, ld1, K1, a2, ld2, K2, b0, b1, ldb, NV, EPI, bias, out, ldo, 4); \
        else tile_dense_n(a1, ld1, K1, a2, ld2, K2, b0, b1, ldb, NV, EPI, bias, out, ldo, 2);             \
        return;                                                                                       \
    }
#else /* MR <= 4 divides every block (a multiple of 4 rows): no shorter tiles */
#define TAIL_CASE(NV, EPI)
#endif
static __attribute__((noinline)) void tile_dense_tail(const float *restrict a1, int64_t ld1, int64_t K1,
                                                      const float *restrict a2, int64_t ld2, int64_t K2,
                                                      const float *restrict b0, const float *restrict b1, int64_t ldb,
                                                      int nv, int epi, const float *bias, float *restrict out,
                                                      int64_t ldo, int mr) {
    TAIL_CASE(2, EPI_ELU) TAIL_CASE(2, EPI_BIAS) TAIL_CASE(2, EPI_STORE)
    TAIL_CASE(1, EPI_ELU) TAIL_CASE(1, EPI_BIAS) TAIL_CASE(1, EPI_STORE)
}
#undef TAIL_CASE

/* tile_dense_n over mr rows: 12 inline (nv and epi constant at the call site), fewer out of line. */
static inline __attribute__((always_inline)) void tile_dense(const float *restrict a1, int64_t ld1, int64_t K1,
                                                             const float *restrict a2, int64_t ld2, int64_t K2,
                                                             const float *restrict b0, const float *restrict b1,
                                                             int64_t ldb, int nv, int epi, const float *bias,
                                                             float *restrict out, int64_t ldo, int mr) {
    if (mr == MR) tile_dense_n(a1, ld1, K1, a2, ld2, K2, b0, b1, ldb, nv, epi, bias, out, ldo, MR);
    else tile_dense_tail(a1, ld1, K1, a2, ld2, K2, b0, b1, ldb, nv, epi, bias, out, ldo, mr);
}

/* out[r, :pad16(N)] = act(a1[r, :K1] @ W[:K1] + a2[r, :K2] @ W[K1:] + b) for R rows (a multiple of 4);
 * W is packed [ceil(N/16)][K1 + K2][16]; act 1: ELU, 0: none. One output without a second input (the
 * reward head's last layer) is a dot product per row instead, W then being [pad16(K1)]: a 16-column tile
 * would do 16x its multiply-adds (0.8 % of a PlaNet transition). It reads a1's row padding, which the
 * buffers keep finite, against W's zero padding. */
static void dense_layer(const float *a1, int64_t ld1, int64_t K1, const float *a2, int64_t ld2, int64_t K2,
                        const float *W, const float *b, int64_t N, int64_t R, int act, float *out, int64_t ldo) {
    if (N == 1 && K2 == 0 && !act) {
        for (int64_t r = 0; r < R; r++) {
            v16 sum = vzero();
            for (int64_t k = 0; k < K1; k += VL) sum = vfmav(sum, load16(a1 + r * ld1 + k), load16(W + k));
            float lanes[VL], y = b[0];
            store16(lanes, sum);
            for (int j = 0; j < VL; j++) y += lanes[j];
            out[r * ldo] = y;
        }
        return;
    }
    const int64_t nb = (N + VL - 1) / VL, K = K1 + K2;
    for (int64_t jb = 0; jb < nb; jb += DENSE_NV) {
        const int nv = DENSE_NV == 2 && jb + 1 < nb ? 2 : 1;
        const float *b0 = W + jb * K * VL, *b1 = b0 + K * VL, *bias = b + jb * VL;
        for (int64_t i = 0; i < R; i += MR) {
            const int mr = tile_rows(R - i, MR);
            const float *x1 = a1 + i * ld1, *x2 = K2 ? a2 + i * ld2 : NULL;
            float *o = out + i * ldo + jb * VL;
            if (nv == 2 && act) tile_dense(x1, ld1, K1, x2, ld2, K2, b0, b1, VL, 2, EPI_ELU, bias, o, ldo, mr);
            else if (nv == 2) tile_dense(x1, ld1, K1, x2, ld2, K2, b0, b1, VL, 2, EPI_BIAS, bias, o, ldo, mr);
            else if (act) tile_dense(x1, ld1, K1, x2, ld2, K2, b0, b1, VL, 1, EPI_ELU, bias, o, ldo, mr);
            else tile_dense(x1, ld1, K1, x2, ld2, K2, b0, b1, VL, 1, EPI_BIAS, bias, o, ldo, mr);
        }
    }
}

/* A chunk [k0, k0 + K) of one phase of the GRU's pre-activations for a 16-unit block and mr (<= MR_GRU)
 * rows, W's three columns of each k being (r, u, n); acc[r] holds r, u, n's x part, n's h part. The x phase
 * (h 0) sums a[r, :] @ W into r, u and n's x part; the h phase (h 1) adds it to r and u and sums it into n's
 * h part. The first chunk of a phase (first 1) starts its sums (from zero, or from the x phase's r and u);
 * a later one continues the sums in acc, so each is still summed in k order. Every chunk but the h
 * phase's last stores its sums to acc; that one (final 1) writes the GRU's output rows ho[r * ld] from the
 * previous state hp[r * ld] and the biases b. Two phases rather than one, so that a phase's weights (wb,
 * from the chunk's first k) stay in L1 across the row block's micro-tiles. */
static inline __attribute__((always_inline)) void tile_gru_n(const float *restrict a, int64_t lda, int64_t K,
                                                             const float *restrict wb, int h, int first, int final,
                                                             float acc[][4 * VL], const float *restrict b,
                                                             const float *restrict hp, float *restrict ho,
                                                             int64_t ld, int mr) {
    v16 cr[MR_GRU], cu[MR_GRU], cn[MR_GRU];
    const int n_slot = h ? 3 : 2;
    for (int r = 0; r < mr; r++) {
        cr[r] = h || !first ? load16(acc[r]) : vzero();
        cu[r] = h || !first ? load16(acc[r] + VL) : vzero();
        cn[r] = first ? vzero() : load16(acc[r] + n_slot * VL);
    }
    for (int64_t k = 0; k < K; k++) {
        v16 b0 = load16(wb + k * 48), b1 = load16(wb + k * 48 + 16), b2 = load16(wb + k * 48 + 32);
#pragma GCC unroll 6
        for (int r = 0; r < mr; r++) {
            float s = a[r * lda + k];
            cr[r] = vfma(cr[r], s, b0);
            cu[r] = vfma(cu[r], s, b1);
            cn[r] = vfma(cn[r], s, b2);
        }
    }
    if (final) {
        gru_tile_out(mr, cr, cu, cn, acc, b, hp, ho, ld);
        return;
    }
    for (int r = 0; r < mr; r++) {
        store16(acc[r], cr[r]);
        store16(acc[r] + VL, cu[r]);
        store16(acc[r] + n_slot * VL, cn[r]);
    }
}

/* A row block's last, shorter GRU tile (4 or 2 rows), out of line like tile_dense_tail. */
#define GRU_TAIL(H, FIRST, FINAL)                                                        \
    if (h == H && first == FIRST && final == FINAL) {                                    \
        if (mr == 4) tile_gru_n(a, lda, K, wb, H, FIRST, FINAL, acc, b, hp, ho, ld, 4);   \
        else tile_gru_n(a, lda, K, wb, H, FIRST, FINAL, acc, b, hp, ho, ld, 2);           \
        return;                                                                          \
    }
static __attribute__((noinline)) void tile_gru_tail(const float *restrict a, int64_t lda, int64_t K,
                                                    const float *restrict wb, int h, int first, int final,
                                                    float acc[][4 * VL], const float *restrict b,
                                                    const float *restrict hp, float *restrict ho, int64_t ld,
                                                    int mr) {
#if MR_GRU > 4
    GRU_TAIL(0, 1, 0) GRU_TAIL(0, 0, 0) GRU_TAIL(1, 1, 0) GRU_TAIL(1, 0, 0) GRU_TAIL(1, 1, 1) GRU_TAIL(1, 0, 1)
#else /* MR_GRU <= 2 divides every block: never called */
    (void)a, (void)lda, (void)K, (void)wb, (void)h, (void)first, (void)final, (void)acc, (void)b, (void)hp, (void)ho,
        (void)ld, (void)mr;
#endif
}
#undef GRU_TAIL

static inline __attribute__((always_inline)) void tile_gru(const float *restrict a, int64_t lda, int64_t K,
                                                           const float *restrict wb, int h, int first, int final,
                                                           float acc[][4 * VL], const float *restrict b,
                                                           const float *restrict hp, float *restrict ho, int64_t ld,
                                                           int mr) {
    if (mr == MR_GRU) tile_gru_n(a, lda, K, wb, h, first, final, acc, b, hp, ho, ld, MR_GRU);
    else tile_gru_tail(a, lda, K, wb, h, first, final, acc, b, hp, ho, ld, mr);
}

#if GRU_UNITS == 8
/* tile_gru_n's sums for 8 of the block's 16 units (lanes o .. o + 7 of each gate) and MR_GRU rows, always
 * stored to acc: the output is written from acc once both halves are summed (gru_phase). */
static inline __attribute__((always_inline)) void tile_gru_half(const float *restrict a, int64_t lda, int64_t K,
                                                                const float *restrict wb, int h, int first,
                                                                float acc[][4 * VL], int o) {
    vpart cr[MR_GRU], cu[MR_GRU], cn[MR_GRU];
    const int n_slot = h ? 3 : 2;
    for (int r = 0; r < MR_GRU; r++) {
        cr[r] = cu[r] = cn[r] = (vpart){0};
        if (h || !first) memcpy(&cr[r], acc[r] + o, sizeof cr[r]), memcpy(&cu[r], acc[r] + VL + o, sizeof cu[r]);
        if (!first) memcpy(&cn[r], acc[r] + n_slot * VL + o, sizeof cn[r]);
    }
    for (int64_t k = 0; k < K; k++) {
        vpart w0, w1, w2;
        memcpy(&w0, wb + k * 48 + o, sizeof w0);
        memcpy(&w1, wb + k * 48 + VL + o, sizeof w1);
        memcpy(&w2, wb + k * 48 + 2 * VL + o, sizeof w2);
        /* in registers: GCC would fold each load into every row's FMA instead, 3 loads per row */
        __asm__("" : "+x"(w0), "+x"(w1), "+x"(w2));
#pragma GCC unroll 4
        for (int r = 0; r < MR_GRU; r++) {
            float s = a[r * lda + k];
            cr[r] += s * w0;
            cu[r] += s * w1;
            cn[r] += s * w2;
        }
    }
    for (int r = 0; r < MR_GRU; r++) {
        memcpy(acc[r] + o, &cr[r], sizeof cr[r]);
        memcpy(acc[r] + VL + o, &cu[r], sizeof cu[r]);
        memcpy(acc[r] + n_slot * VL + o, &cn[r], sizeof cn[r]);
    }
}
#endif

/* One GRU phase (h 0: x @ W_ih on a = xb; h 1: h @ W_hh on a = hp, then the output) for a 16-unit block over
 * the R rows, K taken in chunks of at most GRU_KC (equal ones), each chunk over all rows before the next. */
static inline __attribute__((always_inline)) void gru_phase(const float *restrict a, int64_t lda, int64_t K,
                                                            const float *restrict wb, int h, float acc[][4 * VL],
                                                            const float *restrict b, const float *restrict hp,
                                                            float *restrict ho, int64_t ld, int64_t R) {
    const int64_t chunks = (K + GRU_KC - 1) / GRU_KC, kc = (K + chunks - 1) / chunks;
    for (int64_t k0 = 0; k0 < K; k0 += kc) {
        const int64_t kn = K - k0 < kc ? K - k0 : kc;
        const int first = k0 == 0;
#if GRU_UNITS == 8 /* R is a multiple of MR_GRU (4) */
        for (int o = 0; o < VL; o += GRU_UNITS)
            for (int64_t i = 0; i < R; i += MR_GRU)
                tile_gru_half(a + i * lda + k0, lda, kn, wb + k0 * 48, h, first, acc + i, o);
    }
    if (h) {
        for (int64_t i = 0; i < R; i++) {
            v16 gr = load16(acc[i]), gu = load16(acc[i] + VL), gh = load16(acc[i] + 3 * VL);
            gru_tile_out(1, &gr, &gu, &gh, acc + i, b, hp + i * ld, ho + i * ld, ld);
        }
    }
#else
        const int final = h && k0 + kn == K;
        for (int64_t i = 0; i < R; i += MR_GRU) {
            const int mr = tile_rows(R - i, MR_GRU);
            const float *ai = a + i * lda + k0, *wk = wb + k0 * 48;
            if (final) tile_gru(ai, lda, kn, wk, 1, first, 1, acc + i, b, hp + i * ld, ho + i * ld, ld, mr);
            else if (first) tile_gru(ai, lda, kn, wk, h, 1, 0, acc + i, b, NULL, NULL, 0, mr);
            else tile_gru(ai, lda, kn, wk, h, 0, 0, acc + i, b, NULL, NULL, 0, mr);
        }
    }
#endif
}

static int64_t head_pad(const rssm_weights *w) {
    int64_t m = VL;
    for (int64_t l = 0; l < w->n_head; l++) m = pad16(w->head_width[l]) > m ? pad16(w->head_width[l]) : m;
    return m;
}

/* Floats of scratch rssm_imagine needs for row blocks of R rows and horizon H. */
/* Which vector path and tiles this build compiled (ckernels.build_info): the build follows the CPU it was
 * compiled for (-march=native), so a CPU without AVX-512 gets the portable path by itself. */
#define LM_STR2(x) #x
#define LM_STR(x) LM_STR2(x)
#if defined(__AVX512F__)
#define LM_PATH "avx512"
#elif defined(__AVX2__)
#define LM_PATH "avx2"
#elif defined(__AVX__)
#define LM_PATH "avx"
#else
#define LM_PATH "portable-16-byte"
#endif
const char *rssm_build(void) {
    return LM_PATH " MR=" LM_STR(MR) " MR_GRU=" LM_STR(MR_GRU) " DENSE_NV=" LM_STR(DENSE_NV) " MR_PAIR=" LM_STR(MR_PAIR)
        " GRU_UNITS=" LM_STR(GRU_UNITS) " GRU_KC=" LM_STR(GRU_KC)
        " MR_LOOP=" LM_STR(MR_LOOP);
}

int64_t rssm_workspace(const rssm_weights *w, int64_t R, int64_t H) {
    return R * (2 * pad16(w->D) + 2 * pad16(w->U) + pad16(w->S) + 4 * VL + H * w->A + 2 * head_pad(w));
}

/* A row block's start: h0, z0 and the actions of its m valid rows (row strides ld_h0, ld_z0; actions [m][H][A])
 * into hb, zb, ab; the last block's padding rows start from zeros (finite, no denormal garbage). */
static void block_start(const rssm_weights *w, int64_t H, int64_t R, int64_t m, const float *h0, int64_t ld_h0,
                        const float *z0, int64_t ld_z0, const float *actions, float *hb, float *zb, float *ab) {
    const int64_t D = w->D, S = w->S, A = w->A, Dp = pad16(D), Sp = pad16(S);
    if (m < R) {
        memset(hb + m * Dp, 0, sizeof(float) * (R - m) * Dp);
        memset(zb + m * Sp, 0, sizeof(float) * (R - m) * Sp);
        memset(ab + m * H * A, 0, sizeof(float) * (R - m) * H * A);
    }
    for (int64_t r = 0; r < m; r++) {
        memcpy(hb + r * Dp, h0 + r * ld_h0, sizeof(float) * D);
        memcpy(zb + r * Sp, z0 + r * ld_z0, sizeof(float) * S);
        memcpy(ab + r * H * A, actions + r * H * A, sizeof(float) * H * A);
    }
}

/* A step's outputs for the block's m valid rows: the reward (y's first column) and, with feat, h_t and z_t. */
static void step_out(const rssm_weights *w, int64_t m, const float *y, int64_t ld_y, const float *hn,
                     const float *zb, float *rewards, int64_t ld_r, float *feat, int64_t ld_f) {
    const int64_t D = w->D, S = w->S;
    for (int64_t r = 0; r < m; r++) rewards[r * ld_r] = y[r * ld_y];
    if (feat) {
        for (int64_t r = 0; r < m; r++) {
            memcpy(feat + r * ld_f, hn + r * pad16(D), sizeof(float) * D);
            memcpy(feat + r * ld_f + D, zb + r * pad16(S), sizeof(float) * S);
        }
    }
}

/* Imagine H prior steps from (h0, z0) under ``actions`` [rows][H][A] (contiguous), R rows (a multiple of
 * 4; micro-tiles of 12 and 6 rows, a block's last ones shorter) at a time, and predict their rewards:
 * x_t = ELU([z_{t-1}, a_t] W_x + b_x); h_t = GRU(x_t, h_{t-1}); z_t = mean + (softplus(raw) + min_std) e_t
 * with (mean, raw) = ELU(h_t W_p1 + b_p1) W_p2 + b_p2 (z_t = mean when noise is NULL); r_t = head([h_t, z_t]).
 * noise [H][rows][S] (strides st_n, ld_n); writes rewards [rows][H] (row stride ld_r) and, when feat is not
 * NULL, h_t, z_t into feat [H][rows][D + S] (strides st_f, ld_f). */
void rssm_imagine(const rssm_weights *w, int64_t rows, int64_t H, int64_t R, const float *restrict h0, int64_t ld_h0,
                  const float *restrict z0, int64_t ld_z0, const float *restrict actions,
                  const float *restrict noise, int64_t st_n, int64_t ld_n, float *restrict rewards, int64_t ld_r,
                  float *restrict feat, int64_t st_f, int64_t ld_f, float *restrict work) {
    const int64_t D = w->D, S = w->S, U = w->U, A = w->A;
    const int64_t Dp = pad16(D), Up = pad16(U), Sp = pad16(S), Wp = head_pad(w);
    float *hb[2] = {work, work + R * Dp};
    float *xb = work + 2 * R * Dp, *pb = xb + R * Up, *zb = pb + R * Up;
    float(*gacc)[4 * VL] = (float(*)[4 * VL])(zb + R * Sp);
    float *ab = zb + R * Sp + R * 4 * VL, *yb[2] = {ab + R * H * A, ab + R * H * A + R * Wp};
    float acc[MR][2 * VL] __attribute__((aligned(64)));
    /* zeros: the micro-kernels also read the buffers' padding lanes (against zero weights), which must be finite */
    memset(work, 0, sizeof(float) * rssm_workspace(w, R, H));
    for (int64_t r0 = 0; r0 < rows; r0 += R) {
        const int64_t m = rows - r0 < R ? rows - r0 : R; /* valid rows; the rest compute on zeros */
        block_start(w, H, R, m, h0 + r0 * ld_h0, ld_h0, z0 + r0 * ld_z0, ld_z0, actions + r0 * H * A, hb[0], zb, ab);
        for (int64_t t = 0; t < H; t++) {
            float *hp = hb[t & 1], *hn = hb[(t + 1) & 1];
            PROFILE_START
            dense_layer(zb, Sp, S, ab + t * A, H * A, A, w->w_x, w->b_x, U, R, 1, xb, Up);
            PROFILE_STAGE(0)
            /* h = GRU(x, h_prev) */
            for (int64_t jb = 0; jb < Dp / VL; jb++) {
                const float *wx = w->w_gx + jb * U * 48, *wh = w->w_gh + jb * D * 48, *b = w->b_g + jb * 64;
                gru_phase(xb, Up, U, wx, 0, gacc, b, NULL, NULL, 0, R);
                gru_phase(hp, Dp, D, wh, 1, gacc, b, hp + jb * VL, hn + jb * VL, Dp, R);
            }
            PROFILE_STAGE(1)
            dense_layer(hn, Dp, D, NULL, 0, 0, w->w_p1, w->b_p1, U, R, 1, pb, Up);
            PROFILE_STAGE(2)
            /* z = mean + (softplus(raw) + min_std) e */
            for (int64_t sb = 0; sb < Sp / VL; sb++) {
                const float *b0 = w->w_p2 + sb * U * 2 * VL, *b = w->b_p2 + sb * 2 * VL;
                const int64_t n = S - sb * VL < VL ? S - sb * VL : VL;
                for (int64_t i = 0; i < R; i += MR_PAIR) {
                    const int mr = tile_rows(R - i, MR_PAIR);
#if MR_PAIR == MR
                    tile_dense(pb + i * Up, Up, U, NULL, 0, 0, b0, b0 + VL, 2 * VL, 2, EPI_STORE, NULL, acc[0],
                               2 * VL, mr);
#else /* MR_PAIR (2) divides every block: one inlined shape */
                    tile_dense_n(pb + i * Up, Up, U, NULL, 0, 0, b0, b0 + VL, 2 * VL, 2, EPI_STORE, NULL, acc[0],
                                 2 * VL, MR_PAIR);
#endif
                    for (int64_t r = 0; r < mr; r++) {
                        const float *e = noise && i + r < m ? noise + t * st_n + (r0 + i + r) * ld_n + sb * VL : NULL;
                        prior_sample(zb + (i + r) * Sp + sb * VL, acc[r], b, e, n, w->min_std);
                    }
                }
            }
            PROFILE_STAGE(3)
            /* the reward head on [h_t, z_t] */
            const float *y = hn;
            int64_t ld_y = Dp, K = D;
            for (int64_t l = 0; l < w->n_head; l++) {
                const int last = l == w->n_head - 1;
                dense_layer(y, ld_y, K, l == 0 ? zb : NULL, Sp, l == 0 ? S : 0, w->w_head[l], w->b_head[l],
                            w->head_width[l], R, !last, yb[l & 1], Wp);
                y = yb[l & 1], ld_y = Wp, K = w->head_width[l];
                PROFILE_STAGE(4 + l)
            }
            step_out(w, m, y, Wp, hn, zb, rewards + r0 * ld_r + t, ld_r, feat ? feat + t * st_f + r0 * ld_f : NULL,
                     ld_f);
        }
    }
}

/* ------------------------------------------------------------------------------------------------
 * rssm_imagine with its matmuls in bfloat16 (AVX512_BF16's dot products, float32 sums): the same step, but
 * every matmul input is rounded to bfloat16 (nearest even) once per layer and each weight once when packed
 * (fast.py's ``pack_pairs``). A dot product then takes two k at a time: the weights of k and k + 1 sit side
 * by side ([blocks][ceil(K/2)][columns][2]), an input row is its bf16 values in order (a 32-bit word per
 * pair), and one vdpbf16ps adds both products to each float32 lane: twice the multiply-adds of an FMA per
 * instruction. The epilogues (biases, gates, ELU, the sample) and the reward head's last layer (a float32 dot
 * product) are rssm_imagine's. Results differ from the float32 kernel by bfloat16's rounding (8 bits).
 * Built where the compiler targets AVX512_BF16; elsewhere rssm_imagine_bf16 returns -1. */
#if defined(__AVX512F__) && defined(__AVX512BF16__)
#include <immintrin.h>
#define BF16_OK 1
typedef struct {
    const uint32_t *w_x;              /* [ceil(U/16)][ceil(S/2) + ceil(A/2)][16]: on z, then a */
    const uint32_t *w_gx, *w_gh;      /* [ceil(D/16)][ceil(U or D / 2)][48] */
    const uint32_t *w_p1;             /* [ceil(U/16)][ceil(D/2)][16] */
    const uint32_t *w_p2;             /* [ceil(S/16)][ceil(U/2)][32] */
    const uint32_t *w_head[MAX_HEAD]; /* all but the last (1-wide) layer: [ceil(width/16)][pairs of in][16] */
    int64_t n_value;                  /* the value head on [h_H, z_H] (0: none), laid out as the reward head: */
    int64_t value_width[MAX_HEAD];
    const float *w_value[MAX_HEAD], *b_value[MAX_HEAD]; /* its biases, and its float32 last layer's vector */
    const uint32_t *w_value_q[MAX_HEAD];                /* its other layers as pairs */
} rssm_pairs;

static inline int64_t pairs_of(int64_t K) { return (K + 1) / 2; }
static inline int64_t pair_ld(int64_t K) { return pad16(pairs_of(K)); }

/* out[r, :ceil(K/2)] = a[r, :K] as bf16 pairs (K odd: a zero after the last), R rows. */
static void to_pairs(const float *restrict a, int64_t lda, int64_t K, int64_t R, uint32_t *restrict out,
                     int64_t ldo) {
    for (int64_t r = 0; r < R; r++) {
        const float *x = a + r * lda;
        uint32_t *o = out + r * ldo;
        for (int64_t k = 0; k < K; k += 32) {
            const int64_t left = K - k;
            const __mmask16 m0 = left >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << left) - 1u);
            const __mmask16 m1 = left >= 32 ? (__mmask16)0xffff
                                 : left > 16 ? (__mmask16)((1u << (left - 16)) - 1u) : (__mmask16)0;
            __m512bh v = _mm512_cvtne2ps_pbh(_mm512_maskz_loadu_ps(m1, x + k + 16), _mm512_maskz_loadu_ps(m0, x + k));
            const int64_t words = left >= 32 ? 16 : (left + 1) / 2;
            _mm512_mask_storeu_epi32(o + k / 2, (__mmask16)((1u << words) - 1u), (__m512i)v);
        }
    }
}

/* tile_dense_n over pairs: out[r, :16 nv] = epi(a1[r] . B[:P1] + a2[r] . B[P1:]) for mr rows, a1, a2 bf16 pair
 * rows (strides ld1, ld2, in words), B's streams b0, b1 of [P1 + P2][ldb] words. */
static inline __attribute__((always_inline)) void tile_dense_bf_n(const uint32_t *restrict a1, int64_t ld1,
                                                                  int64_t P1, const uint32_t *restrict a2,
                                                                  int64_t ld2, int64_t P2,
                                                                  const uint32_t *restrict b0,
                                                                  const uint32_t *restrict b1, int64_t ldb, int nv,
                                                                  int epi, const float *bias, float *restrict out,
                                                                  int64_t ldo, int mr) {
    v16 c0[MR], c1[MR];
    for (int r = 0; r < mr; r++) c0[r] = c1[r] = vzero();
    const uint32_t *restrict as[2] = {a1, a2};
    const int64_t lds[2] = {ld1, ld2}, Ps[2] = {P1, P2};
    for (int part = 0; part < 2; part++) {
        const uint32_t *restrict a = as[part];
        for (int64_t k = 0; k < Ps[part]; k++) {
            __m512bh x0 = (__m512bh)_mm512_loadu_si512(b0 + k * ldb);
            __m512bh x1 = nv == 2 ? (__m512bh)_mm512_loadu_si512(b1 + k * ldb) : x0;
#pragma GCC unroll 12
            for (int r = 0; r < mr; r++) {
                __m512bh s = (__m512bh)_mm512_set1_epi32((int)a[r * lds[part] + k]);
                c0[r] = (v16)_mm512_dpbf16_ps((__m512)c0[r], s, x0);
                if (nv == 2) c1[r] = (v16)_mm512_dpbf16_ps((__m512)c1[r], s, x1);
            }
        }
        b0 += Ps[part] * ldb, b1 += Ps[part] * ldb;
    }
    tile_store(c0, c1, nv, epi, bias, out, ldo, mr);
}

#define BF_TILE(NV, EPI, MRC) tile_dense_bf_n(a1, ld1, P1, a2, ld2, P2, b0, b1, ldb, NV, EPI, bias, out, ldo, MRC)
#define BF_TILES(NV, EPI)                                  \
    if (nv == NV && epi == EPI) {                          \
        if (mr == MR) BF_TILE(NV, EPI, MR);                \
        else if (mr == 8) BF_TILE(NV, EPI, 8);             \
        else if (mr == 4) BF_TILE(NV, EPI, 4);             \
        else BF_TILE(NV, EPI, 2);                          \
        return;                                            \
    }
static void tile_dense_bf(const uint32_t *a1, int64_t ld1, int64_t P1, const uint32_t *a2, int64_t ld2, int64_t P2,
                          const uint32_t *b0, const uint32_t *b1, int64_t ldb, int nv, int epi, const float *bias,
                          float *out, int64_t ldo, int mr) {
    BF_TILES(2, EPI_ELU) BF_TILES(2, EPI_BIAS) BF_TILES(2, EPI_STORE)
    BF_TILES(1, EPI_ELU) BF_TILES(1, EPI_BIAS) BF_TILES(1, EPI_STORE)
}
#undef BF_TILES
#undef BF_TILE

/* dense_layer over pairs (N > 1 or a second input: the 1-wide last head layer stays dense_layer's). */
static void dense_layer_bf(const uint32_t *a1, int64_t ld1, int64_t K1, const uint32_t *a2, int64_t ld2, int64_t K2,
                           const uint32_t *W, const float *b, int64_t N, int64_t R, int act, float *out,
                           int64_t ldo) {
    const int64_t nb = (N + VL - 1) / VL, P1 = pairs_of(K1), P2 = K2 ? pairs_of(K2) : 0, P = P1 + P2;
    for (int64_t jb = 0; jb < nb; jb += DENSE_NV) {
        const int nv = DENSE_NV == 2 && jb + 1 < nb ? 2 : 1;
        const uint32_t *b0 = W + jb * P * VL, *b1 = b0 + P * VL;
        const float *bias = b + jb * VL;
        for (int64_t i = 0; i < R; i += MR) {
            const int mr = tile_rows(R - i, MR);
            tile_dense_bf(a1 + i * ld1, ld1, P1, P2 ? a2 + i * ld2 : NULL, ld2, P2, b0, b1, VL, nv,
                          act ? EPI_ELU : EPI_BIAS, bias, out + i * ldo + jb * VL, ldo, mr);
        }
    }
}

/* One GRU phase over pairs (h 0: x; h 1: h, then the outputs) for a 16-unit block, mr rows, K whole. */
static inline __attribute__((always_inline)) void tile_gru_bf_n(const uint32_t *restrict a, int64_t lda, int64_t P,
                                                                const uint32_t *restrict wb, int h,
                                                                float acc[][4 * VL], const float *restrict b,
                                                                const float *restrict hp, float *restrict ho,
                                                                int64_t ld, int mr) {
    __m512 cr[MR_GRU], cu[MR_GRU], cn[MR_GRU];
    for (int r = 0; r < mr; r++) {
        cr[r] = h ? _mm512_loadu_ps(acc[r]) : _mm512_setzero_ps();
        cu[r] = h ? _mm512_loadu_ps(acc[r] + VL) : _mm512_setzero_ps();
        cn[r] = _mm512_setzero_ps();
    }
    for (int64_t k = 0; k < P; k++) {
        __m512bh w0 = (__m512bh)_mm512_loadu_si512(wb + k * 48), w1 = (__m512bh)_mm512_loadu_si512(wb + k * 48 + 16),
                 w2 = (__m512bh)_mm512_loadu_si512(wb + k * 48 + 32);
#pragma GCC unroll 6
        for (int r = 0; r < mr; r++) {
            __m512bh s = (__m512bh)_mm512_set1_epi32((int)a[r * lda + k]);
            cr[r] = _mm512_dpbf16_ps(cr[r], s, w0);
            cu[r] = _mm512_dpbf16_ps(cu[r], s, w1);
            cn[r] = _mm512_dpbf16_ps(cn[r], s, w2);
        }
    }
    if (h) {
        v16 gr[MR_GRU], gu[MR_GRU], gh[MR_GRU];
        for (int r = 0; r < mr; r++) gr[r] = (v16)cr[r], gu[r] = (v16)cu[r], gh[r] = (v16)cn[r];
        gru_tile_out(mr, gr, gu, gh, acc, b, hp, ho, ld);
        return;
    }
    for (int r = 0; r < mr; r++) {
        _mm512_storeu_ps(acc[r], cr[r]);
        _mm512_storeu_ps(acc[r] + VL, cu[r]);
        _mm512_storeu_ps(acc[r] + 2 * VL, cn[r]);
    }
}

static void gru_phase_bf(const uint32_t *a, int64_t lda, int64_t K, const uint32_t *wb, int h, float acc[][4 * VL],
                         const float *b, const float *hp, float *ho, int64_t ld, int64_t R) {
    const int64_t P = pairs_of(K);
    for (int64_t i = 0; i < R; i += MR_GRU) {
        const int mr = tile_rows(R - i, MR_GRU);
        const uint32_t *ai = a + i * lda;
        const float *hpi = hp ? hp + i * ld : NULL;
        float *hoi = ho ? ho + i * ld : NULL;
        if (mr == MR_GRU) tile_gru_bf_n(ai, lda, P, wb, h, acc + i, b, hpi, hoi, ld, MR_GRU);
        else if (mr == 4) tile_gru_bf_n(ai, lda, P, wb, h, acc + i, b, hpi, hoi, ld, 4);
        else tile_gru_bf_n(ai, lda, P, wb, h, acc + i, b, hpi, hoi, ld, 2);
    }
}

/* The widest layer of either head, padded (the heads' scratch rows). */
static int64_t heads_pad(const rssm_weights *w, const rssm_pairs *q) {
    int64_t m = head_pad(w);
    for (int64_t l = 0; l < q->n_value; l++) m = pad16(q->value_width[l]) > m ? pad16(q->value_width[l]) : m;
    return m;
}

/* A head (the reward's or the value's: n layers of the given widths, ELU between, the last 1 wide) on [h, z],
 * given as pairs hq, zq, for R rows; its output column is returned (row stride Wp), in yb[0] or yb[1]. */
static const float *head_bf(int64_t n, const int64_t *width, const uint32_t *const *wq, const float *const *wf,
                            const float *const *b, const uint32_t *hq, int64_t lhq, int64_t D, const uint32_t *zq,
                            int64_t lzq, int64_t S, int64_t R, float *const *yb, uint32_t *yq, int64_t Wp) {
    const float *y = NULL;
    int64_t K = D;
    const int64_t lyq = pair_ld(Wp);
    for (int64_t l = 0; l < n; l++) {
        const int last = l == n - 1;
        if (l == 0) {
            dense_layer_bf(hq, lhq, D, zq, lzq, S, wq[0], b[0], width[0], R, !last, yb[0], Wp);
        } else if (last) {  /* the 1-wide last layer: a float32 dot product per row (dense_layer's) */
            dense_layer(y, Wp, K, NULL, 0, 0, wf[l], b[l], 1, R, 0, yb[l & 1], Wp);
        } else {
            to_pairs(y, Wp, K, R, yq, lyq);
            dense_layer_bf(yq, lyq, K, NULL, 0, 0, wq[l], b[l], width[l], R, 1, yb[l & 1], Wp);
        }
        y = yb[l & 1], K = width[l];
    }
    return y;
}

/* rssm_imagine's workspace (its head rows as wide as either head's) plus the pair copies of every matmul input. */
int64_t rssm_workspace_bf16(const rssm_weights *w, const rssm_pairs *q, int64_t R, int64_t H) {
    const int64_t Wp = heads_pad(w, q);
    const int64_t base = rssm_workspace(w, R, H) + 2 * R * (Wp - head_pad(w));
    return base + R * (pair_ld(w->S) + pair_ld(w->A) + pair_ld(w->U) + 2 * pair_ld(w->D) + pair_ld(w->U) +
                       pair_ld(Wp));
}

int64_t rssm_imagine_bf16(const rssm_weights *w, const rssm_pairs *q, int64_t rows, int64_t H, int64_t R,
                          const float *restrict h0, int64_t ld_h0, const float *restrict z0, int64_t ld_z0,
                          const float *restrict actions, const float *restrict noise, int64_t st_n, int64_t ld_n,
                          float *restrict rewards, int64_t ld_r, float *restrict feat, int64_t st_f, int64_t ld_f,
                          float *restrict values, int64_t ld_v, float *restrict work) {
    const int64_t D = w->D, S = w->S, U = w->U, A = w->A;
    const int64_t Dp = pad16(D), Up = pad16(U), Sp = pad16(S), Wp = heads_pad(w, q);
    const int64_t lzq = pair_ld(S), laq = pair_ld(A), lxq = pair_ld(U), lhq = pair_ld(D);
    float *hb[2] = {work, work + R * Dp};
    float *xb = work + 2 * R * Dp, *pb = xb + R * Up, *zb = pb + R * Up;
    float(*gacc)[4 * VL] = (float(*)[4 * VL])(zb + R * Sp);
    float *ab = zb + R * Sp + R * 4 * VL, *yb[2] = {ab + R * H * A, ab + R * H * A + R * Wp};
    uint32_t *zq = (uint32_t *)(yb[1] + R * Wp), *aq = zq + R * lzq, *xq = aq + R * laq;
    uint32_t *hq[2] = {xq + R * lxq, xq + R * lxq + R * lhq}, *pq = hq[1] + R * lhq, *yq = pq + R * lxq;
    float acc[MR][2 * VL] __attribute__((aligned(64)));
    memset(work, 0, sizeof(float) * rssm_workspace_bf16(w, q, R, H));
    for (int64_t r0 = 0; r0 < rows; r0 += R) {
        const int64_t m = rows - r0 < R ? rows - r0 : R;
        block_start(w, H, R, m, h0 + r0 * ld_h0, ld_h0, z0 + r0 * ld_z0, ld_z0, actions + r0 * H * A, hb[0], zb, ab);
        to_pairs(hb[0], Dp, D, R, hq[0], lhq);
        to_pairs(zb, Sp, S, R, zq, lzq);
        for (int64_t t = 0; t < H; t++) {
            float *hp = hb[t & 1], *hn = hb[(t + 1) & 1];
            uint32_t *hpq = hq[t & 1], *hnq = hq[(t + 1) & 1];
            to_pairs(ab + t * A, H * A, A, R, aq, laq);
            dense_layer_bf(zq, lzq, S, aq, laq, A, q->w_x, w->b_x, U, R, 1, xb, Up);
            to_pairs(xb, Up, U, R, xq, lxq);
            for (int64_t jb = 0; jb < Dp / VL; jb++) {
                const uint32_t *wx = q->w_gx + jb * pairs_of(U) * 48, *wh = q->w_gh + jb * pairs_of(D) * 48;
                const float *b = w->b_g + jb * 64;
                gru_phase_bf(xq, lxq, U, wx, 0, gacc, b, NULL, NULL, 0, R);
                gru_phase_bf(hpq, lhq, D, wh, 1, gacc, b, hp + jb * VL, hn + jb * VL, Dp, R);
            }
            to_pairs(hn, Dp, D, R, hnq, lhq);
            dense_layer_bf(hnq, lhq, D, NULL, 0, 0, q->w_p1, w->b_p1, U, R, 1, pb, Up);
            to_pairs(pb, Up, U, R, pq, lxq);
            for (int64_t sb = 0; sb < Sp / VL; sb++) {
                const uint32_t *b0 = q->w_p2 + sb * pairs_of(U) * 2 * VL;
                const float *b = w->b_p2 + sb * 2 * VL;
                const int64_t n = S - sb * VL < VL ? S - sb * VL : VL;
                for (int64_t i = 0; i < R; i += MR_PAIR) {
                    const int mr = tile_rows(R - i, MR_PAIR);
                    tile_dense_bf(pq + i * lxq, lxq, pairs_of(U), NULL, 0, 0, b0, b0 + VL, 2 * VL, 2, EPI_STORE, NULL,
                                  acc[0], 2 * VL, mr);
                    for (int64_t r = 0; r < mr; r++) {
                        const float *e = noise && i + r < m ? noise + t * st_n + (r0 + i + r) * ld_n + sb * VL : NULL;
                        prior_sample(zb + (i + r) * Sp + sb * VL, acc[r], b, e, n, w->min_std);
                    }
                }
            }
            to_pairs(zb, Sp, S, R, zq, lzq); /* the head's input now, the next step's GRU input layer's next */
            if (values && t == H - 1 && q->n_value) { /* V(s_H), the plan's terminal value, on the same pairs */
                const float *v = head_bf(q->n_value, q->value_width, q->w_value_q, q->w_value, q->b_value, hnq, lhq,
                                         D, zq, lzq, S, R, yb, yq, Wp);
                for (int64_t r = 0; r < m; r++) values[(r0 + r) * ld_v] = v[r * Wp];
            }
            const float *y = head_bf(w->n_head, w->head_width, q->w_head, w->w_head, w->b_head, hnq, lhq, D, zq,
                                     lzq, S, R, yb, yq, Wp);
            step_out(w, m, y, Wp, hn, zb, rewards + r0 * ld_r + t, ld_r, feat ? feat + t * st_f + r0 * ld_f : NULL,
                     ld_f);
        }
    }
    return 0;
}
#else
#define BF16_OK 0
typedef struct rssm_pairs rssm_pairs; /* only passed through */
int64_t rssm_workspace_bf16(const rssm_weights *w, const rssm_pairs *q, int64_t R, int64_t H) {
    (void)q;
    return rssm_workspace(w, R, H);
}
int64_t rssm_imagine_bf16(const rssm_weights *w, const rssm_pairs *q, int64_t rows, int64_t H, int64_t R,
                          const float *h0, int64_t ld_h0, const float *z0, int64_t ld_z0, const float *actions,
                          const float *noise, int64_t st_n, int64_t ld_n, float *rewards, int64_t ld_r, float *feat,
                          int64_t st_f, int64_t ld_f, float *values, int64_t ld_v, float *work) {
    (void)w, (void)q, (void)rows, (void)H, (void)R, (void)h0, (void)ld_h0, (void)z0, (void)ld_z0, (void)actions,
        (void)noise, (void)st_n, (void)ld_n, (void)rewards, (void)ld_r, (void)feat, (void)st_f, (void)ld_f,
        (void)values, (void)ld_v, (void)work;
    return -1;
}
#endif
/* 1 where rssm_imagine_bf16 is built (the compiler targets AVX512_BF16), else 0. */
int64_t rssm_has_bf16(void) { return BF16_OK; }

/* The machine's peak at the kernels' own vector width (bench_planner's fraction_of_fma_peak): ``iters`` rounds
 * of FMA_CHAINS independent chains, each a dependent acc = b + acc * a on 16 lanes (one zmm, or VPARTS native
 * vectors), so that chains x parts cover FMA latency x pipes on the CPUs measured and nothing but the FMA
 * units limits it (a, b and the accumulators stay in registers; acc converges to 2, no denormals). ``out``
 * gets the lanes' sum, so the loop cannot be dropped. Returns the time-stamp counter's ticks over the loop
 * (reference cycles, not the core's clock; 0 where there is no TSC). */
#if defined(__AVX512F__)
#define FMA_CHAINS 16 /* 16 of the 32 zmm */
#elif defined(__AVX__)
#define FMA_CHAINS 6 /* 12 of the 16 ymm, a and b in 4 more */
#else
#define FMA_CHAINS 3 /* 12 of the 16 xmm / 32 NEON registers */
#endif
#if defined(__x86_64__) && !defined(LATENT_MPC_PROFILE)
#include <x86intrin.h>
#endif

int64_t fma_peak_flops_per_iter(void) { return (int64_t)FMA_CHAINS * VL * 2; }

uint64_t fma_peak(int64_t iters, float *out) {
    float init[VL * (FMA_CHAINS + 2)];
    for (int i = 0; i < VL * FMA_CHAINS; i++) init[i] = (float)(i % 7) * 0.125f;
    for (int i = 0; i < VL; i++) init[VL * FMA_CHAINS + i] = 0.5f, init[VL * (FMA_CHAINS + 1) + i] = 1.0f;
    v16 acc[FMA_CHAINS];
    for (int c = 0; c < FMA_CHAINS; c++) acc[c] = load16(init + VL * c);
    const v16 a = load16(init + VL * FMA_CHAINS), b = load16(init + VL * (FMA_CHAINS + 1));
#if defined(__x86_64__)
    uint64_t t0 = __rdtsc();
#endif
    for (int64_t it = 0; it < iters; it++) {
#pragma GCC unroll 16
        for (int c = 0; c < FMA_CHAINS; c++) acc[c] = vfmav(b, acc[c], a);
    }
#if defined(__x86_64__)
    uint64_t ticks = __rdtsc() - t0;
#else
    uint64_t ticks = 0;
#endif
    float lanes[VL], sum = 0.0f;
    for (int c = 0; c < FMA_CHAINS; c++) {
        store16(lanes, acc[c]);
        for (int i = 0; i < VL; i++) sum += lanes[i];
    }
    *out = sum;
    return ticks;
}

/* ------------------------------------------------------------------------------------------------
 * The training update's observe loop (world_model/learned/fused.py, ``--fused on``): the filtering recursion
 * over L steps of B rows, forward and hand-written backward, one call each, so no step pays torch's per-op
 * dispatch and the small [B]-row matmuls run as register tiles over packed weights instead of library calls
 * (16-row matmuls are where sgemm is least efficient). What does not feed the recurrence (the weight
 * gradients, the prior, the embedding's and action's shares) stays in torch, batched over all B·L rows.
 * Weights are packed as for rssm_imagine ([ceil(N/16)][K][16], zero padding); every sum runs in k order.
 */

/* out[r, c0 : c0 + 16 nv] (+)= a[r, :K] @ W for mr rows, W's column blocks w0 (and w1), the columns past N
 * not stored. */
static inline __attribute__((always_inline)) void loop_tile(int mr, int nv, int64_t K, const float *restrict a,
                                                            int64_t lda, const float *restrict w0,
                                                            const float *restrict w1, int64_t c0, int64_t N,
                                                            float *restrict out, int64_t ldo, int accumulate) {
    v16 acc[MR_LOOP][2];
    for (int r = 0; r < mr; r++)
        for (int v = 0; v < nv; v++) acc[r][v] = vzero();
    for (int64_t k = 0; k < K; k++) {
        v16 b0 = load16(w0 + k * VL), b1 = nv > 1 ? load16(w1 + k * VL) : vzero();
        for (int r = 0; r < mr; r++) {
            float s = a[r * lda + k];
            acc[r][0] = vfma(acc[r][0], s, b0);
            if (nv > 1) acc[r][1] = vfma(acc[r][1], s, b1);
        }
    }
    for (int v = 0; v < nv; v++) {
        int64_t c = c0 + v * VL, cols = N - c < VL ? N - c : VL;
        for (int r = 0; r < mr; r++) {
            float *o = out + r * ldo + c;
            if (cols == VL && !accumulate) {
                store16(o, acc[r][v]);
                continue;
            }
            float t[VL];
            store16(t, acc[r][v]);
            for (int64_t i = 0; i < cols; i++) o[i] = accumulate ? o[i] + t[i] : t[i];
        }
    }
}

/* out[:M, :N] = a[:M, :K] @ W (accumulate: out += it); W packed [ceil(N/16)][K][16]. */
static void loop_matmul(int64_t M, int64_t K, int64_t N, const float *a, int64_t lda, const float *wp, float *out,
                        int64_t ldo, int accumulate) {
    int64_t nb = (N + VL - 1) / VL;
    for (int64_t j = 0; j < nb; j += NV_LOOP) {
        int two = NV_LOOP > 1 && j + 1 < nb;
        const float *w0 = wp + j * K * VL, *w1 = wp + (j + 1) * K * VL;
        for (int64_t m = 0, mr; m < M; m += mr) {
            int64_t left = M - m;
            /* Between one and two tiles left: two of half each (16 rows: 6, 5, 5 at 6), since a short last tile
             * has too few accumulators to cover the FMA latency. */
            mr = left < MR_LOOP ? left : MR_LOOP;
            if (left > MR_LOOP && left < 2 * MR_LOOP) mr = (left + 1) / 2;
            const float *am = a + m * lda;
            float *om = out + m * ldo;
#define LOOP_TILE(mr)                                                                  \
    do {                                                                               \
        if (two) loop_tile(mr, 2, K, am, lda, w0, w1, j * VL, N, om, ldo, accumulate); \
        else loop_tile(mr, 1, K, am, lda, w0, w1, j * VL, N, om, ldo, accumulate);     \
    } while (0)
            switch (mr) { /* a case for every tile height up to MR_LOOP */
#if MR_LOOP >= 8
            case 8: LOOP_TILE(8); break;
#endif
#if MR_LOOP >= 7
            case 7: LOOP_TILE(7); break;
#endif
#if MR_LOOP >= 6
            case 6: LOOP_TILE(6); break;
#endif
#if MR_LOOP >= 5
            case 5: LOOP_TILE(5); break;
#endif
#if MR_LOOP >= 4
            case 4: LOOP_TILE(4); break;
#endif
#if MR_LOOP >= 3
            case 3: LOOP_TILE(3); break;
#endif
#if MR_LOOP >= 2
            case 2: LOOP_TILE(2); break;
#endif
            default: LOOP_TILE(1); break;
            }
#undef LOOP_TILE
        }
    }
}

/* out [ceil(N/16)][K][16] = w [K, N] with strides (sk, sn), zero-padded: fast.blocks16's layout, packed in one
 * pass from a weight or its transpose (the update packs ten weights per step; torch's pad/stack/permute made
 * three copies of each). */
void pack16(const float *w, int64_t K, int64_t N, int64_t sk, int64_t sn, float *out) {
    for (int64_t j = 0; j < (N + VL - 1) / VL; j++) {
        float *o = out + j * K * VL;
        if (sn == 1) { /* rows of w: 16 contiguous floats in, 16 out */
            int64_t cols = N - j * VL < VL ? N - j * VL : VL;
            for (int64_t k = 0; k < K; k++) {
                memcpy(o + k * VL, w + k * sk + j * VL, (size_t)cols * sizeof(float));
                for (int64_t c = cols; c < VL; c++) o[k * VL + c] = 0.0f;
            }
            continue;
        }
        for (int64_t c = 0; c < VL; c++) { /* columns of w (rows of its transpose): each read in k order */
            int64_t col = j * VL + c;
            if (col >= N) {
                for (int64_t k = 0; k < K; k++) o[k * VL + c] = 0.0f;
                continue;
            }
            const float *src = w + col * sn;
            for (int64_t k = 0; k < K; k++) o[k * VL + c] = src[k * sk];
        }
    }
}

/* Sizes, weights and buffers of one observe loop (ckernels.ObserveLoop). Time-major buffers [L, B, k] are
 * contiguous; hs, zs have L + 1 rows of B (row 0: the state before the first step). */
typedef struct {
    int64_t L, B, S, D, H, wants_state;
    float min_std;
    /* packed weights: forward (x @ W^T) and backward (g @ W) */
    const float *f_w1z, *f_wih, *f_whh, *f_wq1h, *f_wq2, *b_wq2, *b_wq1h, *b_wih, *b_whh, *b_w1z;
    const float *b_ih, *b_hh, *bq2;
    /* forward inputs [L, B, *]: a_part (H), e_part (H), noise (S) */
    const float *a_part, *e_part, *noise;
    /* forward outputs, kept for the backward */
    float *hs, *zs, *x, *gh, *rz, *n, *hmn, *q, *o, *std;
    /* backward: upstream gradients [L, B, *] (d_h D, d_z S, d_m S, d_s S), outputs d_o (2S), d_qpre (H),
     * d_gi, d_gh (3D), d_xpre (H), the state's gradients carry_h [B, D], carry_z [B, S]; scratch of
     * B * max(3D, D + S) floats */
    const float *d_h, *d_z, *d_m, *d_s;
    float *d_o, *d_qpre, *d_gi, *d_gh, *d_xpre, *carry_h, *carry_z, *scratch;
} observe_loop;

/* The loop's elementwise steps, one row each, as functions over restrict pointers: inlined into the step
 * loops, their many row pointers could alias as far as GCC knew, so it left them scalar. The selects are bit
 * blends (both sides computed, the same values as the branch), which GCC vectorizes. */
static inline void gru_gates(int64_t D, float *restrict gi, float *restrict gh, const float *restrict b_ih,
                             const float *restrict b_hh, float *restrict rz, const float *restrict h,
                             float *restrict n, float *restrict hmn, float *restrict h1) {
    for (int64_t c = 0; c < 3 * D; c++) gi[c] += b_ih[c], gh[c] += b_hh[c];
    for (int64_t c = 0; c < 2 * D; c++) rz[c] = sigmoid_(gi[c] + gh[c]);
    for (int64_t c = 0; c < D; c++) {
        float nv = tanh_(gi[2 * D + c] + rz[c] * gh[2 * D + c]), d = h[c] - nv;
        n[c] = nv, hmn[c] = d, h1[c] = nv + rz[D + c] * d;
    }
}

static inline void posterior_sample(int64_t S, float *restrict o, const float *restrict bq2, const float *restrict e,
                                    float min_std, float *restrict sd, float *restrict z1) {
    for (int64_t c = 0; c < 2 * S; c++) o[c] += bq2[c];
    for (int64_t c = 0; c < S; c++) {
        float raw = o[S + c], soft = softplus_(raw), s = select_(raw > 20.0f, raw, soft) + min_std; /* torch's threshold */
        sd[c] = s, z1[c] = o[c] + s * e[c];
    }
}

static inline void posterior_grad(int64_t S, const float *restrict d_z, const float *restrict d_s,
                                  const float *restrict d_m, const float *restrict cz, const float *restrict e,
                                  const float *restrict o, float *restrict d_o) {
    for (int64_t c = 0; c < S; c++) {
        float zz = d_z[c] + cz[c], gs = d_s[c] + zz * e[c], raw = o[S + c], sg = gs * sigmoid_(raw);
        d_o[c] = d_m[c] + zz;
        d_o[S + c] = select_(raw > 20.0f, gs, sg); /* softplus' */
    }
}

/* d *= ELU'(x) from ELU's result y: 1 where y > 0, else y + 1. */
static inline void elu_grad(int64_t n, float *restrict d, const float *restrict y) {
    for (int64_t i = 0; i < n; i++) {
        d[i] *= select_(y[i] > 0.0f, 1.0f, y[i] + 1.0f);
    }
}

static inline void gru_grad(int64_t D, const float *restrict dh, const float *restrict rz, const float *restrict gh,
                            const float *restrict n, const float *restrict hmn, float *restrict dgi,
                            float *restrict dgh, float *restrict ch) {
    for (int64_t c = 0; c < D; c++) {
        float dn = dh[c], zg = rz[D + c], rg = rz[c], nv = n[c];
        float kept = dn * zg, gn = (dn - kept) * (1.0f - nv * nv);
        float gr = gn * gh[2 * D + c] * (rg * (1.0f - rg)), gz = dn * hmn[c] * (zg * (1.0f - zg));
        dgi[2 * D + c] = gn, dgi[c] = gr, dgi[D + c] = gz;
        dgh[c] = gr, dgh[D + c] = gz, dgh[2 * D + c] = gn * rg;
        ch[c] = kept;
    }
}

void observe_forward(const observe_loop *p) {
    const int64_t B = p->B, S = p->S, D = p->D, H = p->H, G = 3 * D;
    float *gi = p->scratch; /* [B, 3D] */
    for (int64_t t = 0; t < p->L; t++) {
        const float *h = p->hs + t * B * D, *z = p->zs + t * B * S, *e = p->noise + t * B * S;
        float *x = p->x + t * B * H, *gh = p->gh + t * B * G, *rz = p->rz + t * B * 2 * D, *n = p->n + t * B * D;
        float *hmn = p->hmn + t * B * D, *h1 = p->hs + (t + 1) * B * D, *q = p->q + t * B * H;
        float *o = p->o + t * B * 2 * S, *sd = p->std + t * B * S, *z1 = p->zs + (t + 1) * B * S;
        memcpy(x, p->a_part + t * B * H, (size_t)(B * H) * sizeof(float));
        loop_matmul(B, S, H, z, S, p->f_w1z, x, H, 1);
        for (int64_t i = 0; i < B * H; i++) x[i] = elu_(x[i]);
        loop_matmul(B, H, G, x, H, p->f_wih, gi, G, 0);
        loop_matmul(B, D, G, h, D, p->f_whh, gh, G, 0);
        for (int64_t r = 0; r < B; r++) gru_gates(D, gi + r * G, gh + r * G, p->b_ih, p->b_hh, rz + r * 2 * D,
                                                  h + r * D, n + r * D, hmn + r * D, h1 + r * D);
        memcpy(q, p->e_part + t * B * H, (size_t)(B * H) * sizeof(float));
        loop_matmul(B, D, H, h1, D, p->f_wq1h, q, H, 1);
        for (int64_t i = 0; i < B * H; i++) q[i] = elu_(q[i]);
        loop_matmul(B, H, 2 * S, q, H, p->f_wq2, o, 2 * S, 0);
        for (int64_t r = 0; r < B; r++)
            posterior_sample(S, o + r * 2 * S, p->bq2, e + r * S, p->min_std, sd + r * S, z1 + r * S);
    }
}

void observe_backward(const observe_loop *p) {
    const int64_t B = p->B, S = p->S, D = p->D, H = p->H, G = 3 * D;
    float *dh = p->scratch; /* [B, D] */
    float *ch = p->carry_h, *cz = p->carry_z;
    memset(ch, 0, (size_t)(B * D) * sizeof(float));
    memset(cz, 0, (size_t)(B * S) * sizeof(float));
    for (int64_t t = p->L - 1; t >= 0; t--) {
        const float *e = p->noise + t * B * S, *o = p->o + t * B * 2 * S, *q = p->q + t * B * H;
        const float *x = p->x + t * B * H, *gh = p->gh + t * B * G, *rz = p->rz + t * B * 2 * D;
        const float *n = p->n + t * B * D, *hmn = p->hmn + t * B * D;
        float *d_o = p->d_o + t * B * 2 * S, *d_qpre = p->d_qpre + t * B * H, *d_gi = p->d_gi + t * B * G;
        float *d_gh = p->d_gh + t * B * G, *d_xpre = p->d_xpre + t * B * H;
        for (int64_t r = 0; r < B; r++)
            posterior_grad(S, p->d_z + (t * B + r) * S, p->d_s + (t * B + r) * S, p->d_m + (t * B + r) * S,
                           cz + r * S, e + r * S, o + r * 2 * S, d_o + r * 2 * S);
        loop_matmul(B, 2 * S, H, d_o, 2 * S, p->b_wq2, d_qpre, H, 0);
        elu_grad(B * H, d_qpre, q);
        for (int64_t i = 0; i < B * D; i++) dh[i] = p->d_h[t * B * D + i] + ch[i];
        loop_matmul(B, H, D, d_qpre, H, p->b_wq1h, dh, D, 1);
        for (int64_t r = 0; r < B; r++)
            gru_grad(D, dh + r * D, rz + r * 2 * D, gh + r * G, n + r * D, hmn + r * D, d_gi + r * G, d_gh + r * G,
                     ch + r * D);
        loop_matmul(B, G, H, d_gi, G, p->b_wih, d_xpre, H, 0);
        elu_grad(B * H, d_xpre, x);
        if (t > 0 || p->wants_state) {
            loop_matmul(B, G, D, d_gh, G, p->b_whh, ch, D, 1); /* ch held kept */
            loop_matmul(B, H, S, d_xpre, H, p->b_w1z, cz, S, 0);
        }
    }
}
