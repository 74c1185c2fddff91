/* Fused elementwise kernels of the planner's hot path (world_model/fast.py), loaded through ctypes.
 *
 * Each kernel replaces 4-8 eager torch passes (bias broadcast copy, clamp, exp, sub, max, ...) by one
 * pass over the rows while they are in cache. exp and log are Cephes-style polynomials written so the
 * compiler vectorizes them (libm's expf/logf are scalar calls unless -ffast-math). GCC only if-converts
 * the clamps and selects under -ffinite-math-only -fno-signed-zeros (no reassociation: the polynomials
 * are evaluated as written), so NaN is handled by bit tests the compiler cannot fold: a NaN (or an
 * inf - inf) among a kernel's inputs gives NaN outputs, which the MPC's non-finite check relies on.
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

/* y, or the probe (a sum of the inputs) where that is NaN; a bit blend, since GCC does not if-convert
 * a float select on an integer test. */
static inline float keep_nan(float probe, float y) {
    uint32_t nan = -(uint32_t)((to_bits(probe) & 0x7fffffffu) > 0x7f800000u);
    return from_bits((to_bits(probe) & nan) | (to_bits(y) & ~nan));
}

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

/* x[i, :] = ELU(x[i, :] + b) for rows x cols; b may be NULL (no bias). */
void bias_elu(float *restrict x, int64_t rows, int64_t cols, int64_t ld, const float *restrict b) {
    for (int64_t i = 0; i < rows; i++) {
        float *xi = x + i * ld;
        if (b) {
#pragma omp simd
            for (int64_t j = 0; j < cols; j++) xi[j] = elu_(xi[j] + b[j]);
        } else {
#pragma omp simd
            for (int64_t j = 0; j < cols; j++) xi[j] = elu_(xi[j]);
        }
    }
}

/* The GRU cell's gates (torch.nn.GRUCell, gate order r, u, n) from the two projections without bias:
 * gi = x W_ih [rows, 3D], gh = h W_hh [rows, 3D];
 * r = σ(gi_r + b_ih_r + gh_r + b_hh_r), u = σ(... u ...), n = tanh(gi_n + b_ih_n + r (gh_n + b_hh_n)),
 * h_out = (1 - u) n + u h_prev. */
void gru_gates(const float *restrict gi, int64_t ld_gi, const float *restrict gh, int64_t ld_gh, const float *restrict b_ih,
               const float *restrict b_hh, const float *restrict h_prev, int64_t ld_hp, float *restrict h_out, int64_t ld_ho,
               int64_t rows, int64_t D) {
    for (int64_t i = 0; i < rows; i++) {
        const float *a = gi + i * ld_gi, *c = gh + i * ld_gh, *hp = h_prev + i * ld_hp;
        float *ho = h_out + i * ld_ho;
#pragma omp simd
        for (int64_t j = 0; j < D; j++) {
            float pr = a[j] + b_ih[j] + c[j] + b_hh[j];
            float pu = a[D + j] + b_ih[D + j] + c[D + j] + b_hh[D + j];
            float hn = c[2 * D + j] + b_hh[2 * D + j];
            float xn = a[2 * D + j] + b_ih[2 * D + j];
            float r = sigmoid_(pr), u = sigmoid_(pu);
            float n = tanh_(xn + r * hn);
            ho[j] = keep_nan(pr + pu + hn + xn + hp[j], n + u * (hp[j] - n));
        }
    }
}

/* The prior's sample from its output layer without bias, stats = p W [rows, 2S]:
 * mean = stats[:S] + b[:S], std = softplus(stats[S:] + b[S:]) + min_std, z = mean + std · noise
 * (z = mean when noise is NULL). */
void prior_sample(const float *restrict stats, int64_t ld_s, const float *restrict b, const float *restrict noise, int64_t ld_n,
                  float *restrict z, int64_t ld_z, int64_t rows, int64_t S, float min_std) {
    for (int64_t i = 0; i < rows; i++) {
        const float *s = stats + i * ld_s;
        float *zi = z + i * ld_z;
        if (noise) {
            const float *e = noise + i * ld_n;
#pragma omp simd
            for (int64_t j = 0; j < S; j++) {
                float mean = s[j] + b[j], raw = s[S + j] + b[S + j];
                zi[j] = keep_nan(mean + raw + e[j], mean + (softplus_(raw) + min_std) * e[j]);
            }
        } else {
#pragma omp simd
            for (int64_t j = 0; j < S; j++) zi[j] = s[j] + b[j];
        }
    }
}
