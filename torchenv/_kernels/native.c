/* CPU kernels for the float32 no-autograd fast paths: built by native.py, declared in bindings.py, called by
 * ops.py.
 *
 * They compute what the torch paths of core/sampling.py, core/conversion.py and augment/rotation.py compute
 * (the conventions of core/geometry.py, bilinear filtering of padded textures with border clamping) in one
 * pass per pixel, without the temporaries of eager elementwise torch code: each output texel's source
 * coordinates are computed where they are used (the area conversions alone read precomputed sparse rows).
 * tests/kernels/test_equivalence.py pins every kernel to its torch path.
 *
 * Each kernel works on the flattened (batch, pixel) range [q0, q1), split over nt threads with OpenMP. Built
 * with -fopenmp the library shares the OpenMP runtime torch has loaded (same soname), so its threads are the
 * ones torch's own kernels just used, not a second pool competing for the cores.
 */
#define _DEFAULT_SOURCE /* madvise and MADV_HUGEPAGE under -std=c11 */
/* No fused multiply-adds: the vector and scalar mixes must round alike, whichever texels each one gets (gcc
 * contracts nothing under -std=c11 and ignores the pragma; clang would contract within an expression) */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#ifdef __AVX__
#include <immintrin.h>
#endif
#ifdef __linux__
#include <sys/mman.h>
#endif

#define SPLIT(q0, q1, nt, CALL)                                                           \
    do {                                                                                  \
        if (nt <= 1) { /* no parallel region at all: safe in forked DataLoader workers */ \
            CALL(q0, q1);                                                                 \
            break;                                                                        \
        }                                                                                 \
        /* 8 pieces per thread, handed out as threads come free: a core taken by another process delays    \
         * one piece, not half of the work */                                                              \
        const int np_ = 8 * nt;                                                           \
        _Pragma("omp parallel for num_threads(nt) schedule(dynamic, 1)")                  \
        for (int th_ = 0; th_ < np_; th_++) {                                             \
            int64_t a_ = q0 + (q1 - q0) * th_ / np_, b_ = q0 + (q1 - q0) * (th_ + 1) / np_; \
            CALL(a_, b_);                                                                 \
        }                                                                                 \
    } while (0)

/* Ask for transparent huge pages for the 2 MiB pages inside [out, out + count floats), before anything writes
 * there. A fresh output of hundreds of MB is otherwise faulted in 4 KiB at a time, which on a virtual machine
 * costs as much as the conversion filling it (400 MB: 0.17 s in 4 KiB pages, 0.03 s in huge pages). Only a
 * hint: nothing changes where THP is "never", or off Linux. */
void te_advise_huge(float *out, int64_t count) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    const uintptr_t huge = (uintptr_t)1 << 21, a = ((uintptr_t)out + huge - 1) & ~(huge - 1),
                    e = ((uintptr_t)(out + count)) & ~(huge - 1);
    if (e > a) madvise((void *)a, e - a, MADV_HUGEPAGE);  /* a refusal changes nothing: ignored */
#else
    (void)out, (void)count;
#endif
}

/* Whether the threads are real (OpenMP), else ops.py splits the work over Python threads. */
int te_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

#define CHUNK 256
/* The fused conversions visit whole rows in bands of BAND rows, column chunk by column chunk, and the polar
 * faces of e2c in chunks of POLAR_CHUNK columns: the source texels of a chunk stay in cache for its next row,
 * and a band's first row, placed without its taps prefetched, is rare (4096x8192 on Zen 3: 1.2x faster than
 * bands of 16 rows; polar faces 1.25x faster than in chunks of 256, whose arcs reach further) */
#define BAND 128
#define POLAR_CHUNK 64
#define PI 3.14159265358979323846

/* The bilinear mixes load their taps without vector gathers: gathers are microcoded on AMD (Zen 3: scalar loads
 * are 1.2-1.4x faster) and slowed by the Downfall (GDS) microcode on Intel, where compilers now avoid them too.
 * With AVX, mix() loads each pair of neighbouring taps in one 64-bit load (pairs4) and does its arithmetic on
 * eight texels at a time; elsewhere the taps are loaded one by one. The loops around them (angles, placement)
 * stay vectorised. */
#if defined(__clang__)
#define NO_GATHER __attribute__((noinline))
#define SCALAR_LOOP _Pragma("clang loop vectorize(disable) interleave(disable)")
#elif defined(__GNUC__)
#define NO_GATHER __attribute__((noinline, optimize("no-tree-vectorize")))
#define SCALAR_LOOP
#else
#define NO_GATHER
#define SCALAR_LOOP
#endif

/* atan(t) for t in [0, 1]: Abramowitz & Stegun 4.4.49, |error| <= 2e-8 rad before float rounding.
 * Branch-free, so the loops that call it vectorise. */
static inline float atan01(float t) {
    float s = t * t;
    float p = 0.0028662257f;
    p = p * s - 0.0161657367f;
    p = p * s + 0.0429096138f;
    p = p * s - 0.0752896400f;
    p = p * s + 0.1065626393f;
    p = p * s - 0.1420889944f;
    p = p * s + 0.1999355085f;
    p = p * s - 0.3333314528f;
    return t + t * s * p;
}

/* u = atan2(z, x) / 2pi in [0, 1], v = acos(y / |d|) / pi, of n directions (x, y, z interleaved), rotated by
 * the row-major 3x3 m first when m is not NULL. Invalid directions (zero, infinite or NaN; any finite non-zero
 * scale is valid) give (0, 0), the +Y pole; directions on the y axis give u = 0.
 *
 * Each coordinate comes as an exact quadrant part and a small rest, u = uq + ua, v = vq + va: uq in {0, 1/4, 1/2,
 * 3/4, 1} and |ua| <= 1/8 (the octant angle atan(min / max) / 2pi), vq in {0, 1/2, 1} and |va| <= 1/4. Texel
 * coordinates then keep the precision of the octant angle whatever the map size, and d and (-x, y, -z) differ
 * by exactly uq = 1/2 with the same ua: the seam cannot be seen, to the last bit. */
static inline void lon_part(float x, float z, int ok, float *uq, float *ua, float *r);
static inline void colat_part(float r, float y, int ok, float *vq, float *va);

static inline void lonlat1(float x, float y, float z, float *uq, float *ua, float *vq, float *va) {
    float ax = fabsf(x), ay = fabsf(y), az = fabsf(z);
    /* valid at any scale: all finite (NaN fails <), not all zero */
    int ok = (ax < INFINITY) & (ay < INFINITY) & (az < INFINITY) & ((ax + ay + az) > 0.0f);
    /* scaled by the largest component (divided: 1 / s overflows for subnormal s), so that |(x, z)| below
     * neither under- nor overflows; the angles do not depend on the scale */
    float s = ax > ay ? ax : ay;  /* not fmaxf: its NaN rule keeps the loops from vectorising (and s is */
    s = s > az ? s : az;           /* only used where all three are finite) */
    s = ok ? s : 1.0f;
    float r;
    lon_part(x / s, z / s, ok, uq, ua, &r);
    colat_part(r, y / s, ok, vq, va);
}

/* The two halves of lonlat1, for a direction already divided by its largest component (ok: it was valid).
 * Longitude: u = uq + ua and r = |(x, z)|; it is the octant angle a, then theta = a or pi/2 - a, pi - theta
 * for x < 0, 2 pi - . for z < 0 (-0 < 0 is false: both zeros of the seam give pi). */
static inline void lon_part(float x, float z, int ok, float *uq, float *ua, float *r) {
    const float turn = (float)(0.5 / PI);
    float ax = fabsf(x), az = fabsf(z);
    float hi = ax > az ? ax : az, lo = ax > az ? az : ax;
    int on = ok & (hi > 0.0f);
    float t = lo / (hi > 0.0f ? hi : 1.0f);
    float a = t == 1.0f ? 0.125f : atan01(t) * turn;  /* the diagonals exactly */
    float q = az > ax ? 0.25f : 0.0f, sg = az > ax ? -1.0f : 1.0f;
    q = x < 0.0f ? 0.5f - q : q;
    sg = x < 0.0f ? -sg : sg;
    q = z < 0.0f ? 1.0f - q : q;
    sg = z < 0.0f ? -sg : sg;
    *uq = on ? q : 0.0f;
    *ua = on ? sg * a : 0.0f;
    *r = hi * sqrtf(1.0f + t * t); /* with no underflow of x^2 for tiny x */
}

/* Colatitude: atan2(r, y) the same way (r >= 0), v = vq + va. */
static inline void colat_part(float r, float y, int ok, float *vq, float *va) {
    const float half_turn = (float)(1.0 / PI);
    float ay = fabsf(y);
    float hi2 = r > ay ? r : ay, lo2 = r > ay ? ay : r;
    float t2 = lo2 / (hi2 > 0.0f ? hi2 : 1.0f);
    float b = t2 == 1.0f ? 0.25f : atan01(t2) * half_turn;
    float p = r > ay ? 0.5f : 0.0f, sp = r > ay ? -1.0f : 1.0f;
    p = y < 0.0f ? 1.0f - p : p;
    sp = y < 0.0f ? -sp : sp;
    *vq = ok ? p : 0.0f;
    *va = ok ? sp * b : 0.0f;
}

static void lonlat(const float *restrict d, const float *restrict m, int64_t n, float *restrict uq,
                   float *restrict ua, float *restrict vq, float *restrict va) {
    if (!m) {
        for (int64_t i = 0; i < n; i++)
            lonlat1(d[3 * i], d[3 * i + 1], d[3 * i + 2], uq + i, ua + i, vq + i, va + i);
        return;
    }
    const float m0 = m[0], m1 = m[1], m2 = m[2], m3 = m[3], m4 = m[4], m5 = m[5], m6 = m[6], m7 = m[7], m8 = m[8];
    for (int64_t i = 0; i < n; i++) {
        float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
        /* scale by the largest component before rotating: tiny vectors keep their bits, huge ones do not
         * overflow in the products (angles do not depend on the scale) */
        float ax = fabsf(dx), ay = fabsf(dy), az = fabsf(dz);
        float s = ax > ay ? ax : ay;  /* branch-free (no fmaxf, no if): the loop vectorises */
        s = s > az ? s : az;
        s = (s > 0.0f) & (s < INFINITY) ? s : 1.0f;
        dx /= s, dy /= s, dz /= s;
        lonlat1(m0 * dx + m1 * dy + m2 * dz, m3 * dx + m4 * dy + m5 * dz, m6 * dx + m7 * dy + m8 * dz, uq + i,
                ua + i, vq + i, va + i);
    }
}

/* Integer tap and weight of the continuous index e + q w + a w (e, q w exact; texel k spans [k - 0.5, k + 0.5]
 * in grid_sample's align_corners=False): floor, or round half to even for nearest. */
static inline int32_t split(float e, float q, float a, float w, int nearest, float *f) {
    float base = e + q * w;  /* exact: a few integers and halves */
    float bi = floorf(base);
    float t = (base - bi) + a * w;  /* the one rounding, at the scale of the octant */
    if (nearest) {
        float r = floorf(t + 0.5f);
        int32_t tie = (t + 0.5f == r) & ((int32_t)(bi + r) & 1);  /* halfway: to even, as nearbyint */
        *f = 0.0f;
        return (int32_t)(bi + r) - tie;
    }
    float n = floorf(t);
    *f = t - n;
    return (int32_t)(bi + n);
}

/* Texel coordinates of (u, v) in padded levels (x0, y0, w, h) of an atlas, level lvl[i] (or table[0] if lvl is
 * NULL): the top-left tap k[i] (flat index in a channel plane) and the weights fx, fy of bilinear filtering, or
 * with nearest the texel itself. The continuous index in a padded level is x0 + 1 + u w - 0.5: for u, v in
 * [0, 1] every tap lies inside the level with its padding, so there is nothing to clamp. */
static void coords(const float *restrict uq, const float *restrict ua, const float *restrict vq,
                   const float *restrict va, const float *restrict table, const int32_t *restrict lvl, int64_t len,
                   int64_t aw, int nearest, int32_t *restrict k, float *restrict fx, float *restrict fy) {
    const int32_t a = (int32_t)aw;
    if (lvl) {
        for (int64_t i = 0; i < len; i++) {
            const float *lv = table + 4 * (int64_t)lvl[i];
            int32_t ix = split(lv[0] + 0.5f, uq[i], ua[i], lv[2], 0, fx + i);
            int32_t iy = split(lv[1] + 0.5f, vq[i], va[i], lv[3], 0, fy + i);
            k[i] = iy * a + ix;
        }
        return;
    }
    const float x0 = table[0] + 0.5f, y0 = table[1] + 0.5f, w = table[2], h = table[3];
    if (nearest) {
        for (int64_t i = 0; i < len; i++) {
            int32_t ix = split(x0, uq[i], ua[i], w, 1, fx + i);
            int32_t iy = split(y0, vq[i], va[i], h, 1, fy + i);
            k[i] = iy * a + ix;
        }
        return;
    }
    for (int64_t i = 0; i < len; i++) {
        int32_t ix = split(x0, uq[i], ua[i], w, 0, fx + i);
        int32_t iy = split(y0, vq[i], va[i], h, 0, fy + i);
        k[i] = iy * a + ix;
    }
}

#ifdef __AVX__
/* Texels (j, j + 1) of t at four taps as one vector (j0, j0 + 1, j1, j1 + 1 | j2, j2 + 1, j3, j3 + 1): one
 * 64-bit load per pair, where scalar loads take two and a gather (microcoded on AMD) is slower still. The
 * shuffles of mix() then split the pairs into left and right taps of eight texels in order. */
static inline __m256 pairs4(const float *t, int32_t j0, int32_t j1, int32_t j2, int32_t j3) {
    const __m128 a = _mm_castsi128_ps(_mm_loadl_epi64((const __m128i *)(t + j0)));
    const __m128 b = _mm_castsi128_ps(_mm_loadl_epi64((const __m128i *)(t + j2)));
    const __m128 lo = _mm_loadh_pi(a, (const __m64 *)(t + j1)), hi = _mm_loadh_pi(b, (const __m64 *)(t + j3));
    return _mm256_insertf128_ps(_mm256_castps128_ps256(lo), hi, 1);
}
#endif

/* out[c * ocs + i] = the bilinear mix of the taps k[i] + {0, 1, aw, aw + 1} (or the texel k[i] alone with
 * nearest) of channel plane c. Mixes are weighted sums, not a + f (b - a): infinite texels stay infinite. */
NO_GATHER static void mix(const float *restrict tex, int64_t plane, int channels, int64_t aw, const int32_t *restrict k,
                const float *restrict fx, const float *restrict fy, int nearest, int64_t len, float *restrict out,
                int64_t ocs) {
    const int32_t a = (int32_t)aw;
    for (int c = 0; c < channels; c++) {
        const float *restrict t = tex + c * plane;
        float *restrict o = out + c * ocs;
        if (nearest) {
            SCALAR_LOOP
            for (int64_t i = 0; i < len; i++) o[i] = t[k[i]];
            continue;
        }
        int64_t i = 0;
#ifdef __AVX__
        for (; i + 8 <= len; i += 8) {  /* eight texels at a time, the same arithmetic */
            const int32_t *kk = k + i;
            const __m256 one = _mm256_set1_ps(1.0f), x1 = _mm256_loadu_ps(fx + i), y1 = _mm256_loadu_ps(fy + i);
            const __m256 x0 = _mm256_sub_ps(one, x1), y0 = _mm256_sub_ps(one, y1);
            const __m256 p = pairs4(t, kk[0], kk[1], kk[4], kk[5]), q = pairs4(t, kk[2], kk[3], kk[6], kk[7]);
            const __m256 r = pairs4(t + a, kk[0], kk[1], kk[4], kk[5]), s = pairs4(t + a, kk[2], kk[3], kk[6], kk[7]);
            const __m256 t00 = _mm256_shuffle_ps(p, q, 0x88), t01 = _mm256_shuffle_ps(p, q, 0xdd);
            const __m256 t10 = _mm256_shuffle_ps(r, s, 0x88), t11 = _mm256_shuffle_ps(r, s, 0xdd);
            const __m256 top = _mm256_add_ps(_mm256_mul_ps(x0, t00), _mm256_mul_ps(x1, t01));
            const __m256 bot = _mm256_add_ps(_mm256_mul_ps(x0, t10), _mm256_mul_ps(x1, t11));
            _mm256_storeu_ps(o + i, _mm256_add_ps(_mm256_mul_ps(y0, top), _mm256_mul_ps(y1, bot)));
        }
#endif
        SCALAR_LOOP
        for (; i < len; i++) {
            int32_t j = k[i];
            float top = (1.0f - fx[i]) * t[j] + fx[i] * t[j + 1];
            float bot = (1.0f - fx[i]) * t[j + a] + fx[i] * t[j + a + 1];
            o[i] = (1.0f - fy[i]) * top + fy[i] * bot;
        }
    }
}

/* Equirect lookup along directions (sampling.radial_sample, augment.rotate_equirect).
 *
 * tex:    atlas (B, C, ah, aw), batch stride tbs (0: one atlas for the batch); table (levels, 4) floats
 *         (x0, y0, w, h) of each padded level (padding excluded).
 * dirs:   (B, n, 3), batch stride dbs (0: shared).
 * lod:    (B, n) level per pixel with strides (lbs, lps), or NULL for lod_scalar; bias added, NaN gives 0,
 *         then clamped to [0, levels - 1].
 * mode:   0 nearest, 1 bilinear (level 0), 2 linear-mipmap-nearest, 3 linear-mipmap-linear.
 * out:    (B, C, n) with strides (obs, ocs, 1). */
static void radial_range(const float *tex, int64_t tbs, int channels, int64_t ah, int64_t aw, const float *table,
                         int levels, const float *dirs, int64_t dbs, const float *lod, int64_t lbs, int64_t lps,
                         double lod_scalar, double bias, int mode, float *out, int64_t obs, int64_t ocs, int64_t n,
                         int64_t q0, int64_t q1) {
    float uq[CHUNK], ua[CHUNK], vq[CHUNK], va[CHUNK];
    int32_t k0[CHUNK], k1[CHUNK], l0[CHUNK], l1[CHUNK];
    float fx0[CHUNK], fy0[CHUNK], fx1[CHUNK], fy1[CHUNK], f[CHUNK], s0[CHUNK], s1[CHUNK];
    const int64_t plane = ah * aw;
    const double top = levels - 1;
    for (int64_t q = q0; q < q1;) {
        const int64_t b = q / n, p0 = q % n;
        int64_t len = n - p0 < CHUNK ? n - p0 : CHUNK;
        if (len > q1 - q) len = q1 - q;
        lonlat(dirs + b * dbs + 3 * p0, 0, len, uq, ua, vq, va);
        const float *t = tex + b * tbs;
        float *o = out + b * obs + p0;
        if (mode < 2) {
            coords(uq, ua, vq, va, table, 0, len, aw, mode == 0, k0, fx0, fy0);
            mix(t, plane, channels, aw, k0, fx0, fy0, mode == 0, len, o, ocs);
            q += len;
            continue;
        }
        int any = 0;  /* any pixel between two levels */
        for (int64_t i = 0; i < len; i++) {
            /* lod + bias in the precision torch uses: float32 for a level tensor, double for a number */
            double l = lod ? (double)(lod[b * lbs + (p0 + i) * lps] + (float)bias) : lod_scalar + bias;
            l = isnan(l) ? 0.0 : (l < 0 ? 0.0 : (l > top ? top : l));
            double lf = floor(mode == 2 ? l + 0.5 : l);
            l0[i] = (int32_t)lf;
            l1[i] = l0[i] + 1 > levels - 1 ? levels - 1 : l0[i] + 1;
            f[i] = mode == 2 ? 0.0f : (float)(l - lf);
            any |= f[i] != 0.0f;
        }
        coords(uq, ua, vq, va, table, l0, len, aw, 0, k0, fx0, fy0);
        if (!any) {
            mix(t, plane, channels, aw, k0, fx0, fy0, 0, len, o, ocs);
            q += len;
            continue;
        }
        coords(uq, ua, vq, va, table, l1, len, aw, 0, k1, fx1, fy1);
        for (int c = 0; c < channels; c++) {
            mix(t + c * plane, plane, 1, aw, k0, fx0, fy0, 0, len, s0, 0);
            mix(t + c * plane, plane, 1, aw, k1, fx1, fy1, 0, len, s1, 0);
            float *oc = o + c * ocs;
            for (int64_t i = 0; i < len; i++) oc[i] = (1.0f - f[i]) * s0[i] + f[i] * s1[i];
        }
        q += len;
    }
}

/* Taps of (u, v) in an unpadded (h, w) map: what the padded layout of sampling.pad_equirect holds, as indices.
 * Columns wrap; the row above row 0 (below row h - 1) is that row seen across the pole, shifted by w / 2. */
static inline int32_t wrap_col(int32_t j, int32_t w) { return j < 0 ? j + w : (j >= w ? j - w : j); }

/* Flat index of texel (i, j) of the padded layout, i in [-1, h] and j in [-1, w]: the row above row 0 (below
 * row h - 1) is that row seen across the pole, half a turn round. */
static inline int32_t texel(int32_t i, int32_t j, int32_t w, int32_t h) {
    int32_t s = (i < 0) | (i >= h) ? w / 2 : 0;
    int32_t r = i < 0 ? 0 : (i >= h ? h - 1 : i);
    return r * w + wrap_col(wrap_col(j, w) + s, w);
}

static inline void wrap1(float uq, float ua, float vq, float va, int32_t w, int32_t h, int nearest, int32_t *k00,
                         int32_t *k01, int32_t *k10, int32_t *k11, float *fx, float *fy) {
    /* padded indices (ties of nearest then round as in the padded texture), minus one for the unpadded map */
    int32_t ix = split(0.5f, uq, ua, (float)w, nearest, fx) - 1;
    int32_t iy = split(0.5f, vq, va, (float)h, nearest, fy) - 1;
    *k00 = texel(iy, ix, w, h);
    if (nearest) return;
    *k01 = texel(iy, ix + 1, w, h);
    *k10 = texel(iy + 1, ix, w, h);
    *k11 = texel(iy + 1, ix + 1, w, h);
}

static void wrap_coords(const float *restrict uq, const float *restrict ua, const float *restrict vq,
                        const float *restrict va, int64_t len, int32_t w, int32_t h, int nearest,
                        int32_t *restrict k00, int32_t *restrict k01, int32_t *restrict k10,
                        int32_t *restrict k11, float *restrict fx, float *restrict fy) {
    if (nearest) {  /* separate loops: a flag tested inside would stop the vectoriser */
        for (int64_t i = 0; i < len; i++)
            wrap1(uq[i], ua[i], vq[i], va[i], w, h, 1, k00 + i, k01 + i, k10 + i, k11 + i, fx + i, fy + i);
    } else {
        for (int64_t i = 0; i < len; i++)
            wrap1(uq[i], ua[i], vq[i], va[i], w, h, 0, k00 + i, k01 + i, k10 + i, k11 + i, fx + i, fy + i);
    }
}

/* o[i] (=, or += with add) alpha * the bilinear mix of t at the four taps of each pixel. */
NO_GATHER static void mix4(const float *restrict t, const int32_t *restrict k00, const int32_t *restrict k01,
                        const int32_t *restrict k10, const int32_t *restrict k11, const float *restrict fx,
                        const float *restrict fy, int64_t len, float *restrict o, float alpha, int add) {
#define MIX4(STORE)                                                                   \
    SCALAR_LOOP                                                                       \
    for (int64_t i = 0; i < len; i++) {                                               \
        float t00 = t[k00[i]], t01 = t[k01[i]], t10 = t[k10[i]], t11 = t[k11[i]];    \
        float top = (1.0f - fx[i]) * t00 + fx[i] * t01;                                        \
        float bot = (1.0f - fx[i]) * t10 + fx[i] * t11;                                        \
        STORE;                                                                        \
    }
    if (add) {
        MIX4(o[i] += alpha * ((1.0f - fy[i]) * top + fy[i] * bot))
    } else if (alpha == 1.0f) {
        MIX4(o[i] = (1.0f - fy[i]) * top + fy[i] * bot)
    } else {
        MIX4(o[i] = alpha * ((1.0f - fy[i]) * top + fy[i] * bot))
    }
#undef MIX4
}

/* Equirect lookup of an unpadded (B, C, h, w) map, level of detail 0 (nearest or bilinear): as te_radial_f32
 * with mode 0 or 1, without the padded copy. tbs and cs: batch and channel strides of the map. */
static void equirect_range(const float *tex, int64_t tbs, int64_t cs, int channels, int32_t h, int32_t w,
                           const float *dirs, int64_t dbs, const float *rot, int64_t rbs, int nearest, float *out,
                           int64_t obs, int64_t ocs, float alpha, int add, int64_t n, int64_t q0, int64_t q1) {
    float uq[CHUNK], ua[CHUNK], vq[CHUNK], va[CHUNK], fx[CHUNK], fy[CHUNK];
    int32_t k00[CHUNK], k01[CHUNK], k10[CHUNK], k11[CHUNK];
    for (int64_t q = q0; q < q1;) {
        const int64_t b = q / n, p0 = q % n;
        int64_t len = n - p0 < CHUNK ? n - p0 : CHUNK;
        if (len > q1 - q) len = q1 - q;
        lonlat(dirs + b * dbs + 3 * p0, rot ? rot + b * rbs : 0, len, uq, ua, vq, va);
        wrap_coords(uq, ua, vq, va, len, w, h, nearest, k00, k01, k10, k11, fx, fy);
        for (int c = 0; c < channels; c++) {
            const float *restrict t = tex + b * tbs + c * cs;
            float *restrict o = out + b * obs + c * ocs + p0;
            if (!nearest) {
                mix4(t, k00, k01, k10, k11, fx, fy, len, o, alpha, add);
            } else if (add) {
                for (int64_t i = 0; i < len; i++) o[i] += alpha * t[k00[i]];
            } else {
                for (int64_t i = 0; i < len; i++) o[i] = alpha * t[k00[i]];
            }
        }
        q += len;
    }
}

/* Sparse rows (CSR, the area filter of the conversions): out[b, c, pos[r]] = sum over k in [rowptr[r],
 * rowptr[r + 1]) of w[k] * tex[b, c, col[k]], over the flattened (map, row) range [q0, q1). Row pointers are
 * 64-bit (a table may hold more than 2^31 weights); columns are offsets in one map, 32-bit. */
NO_GATHER static void csr_range(const float *tex, int64_t tbs, int channels, int64_t cs, const int64_t *rowptr,
                      const int32_t *col, const float *w, const int32_t *pos, int64_t rows, float *out, int64_t obs,
                      int64_t ocs, int64_t q0, int64_t q1) {
    for (int64_t q = q0; q < q1; q++) {
        const int64_t b = q / rows, r = q % rows;
        const int64_t k0 = rowptr[r], k1 = rowptr[r + 1];
        float *o = out + b * obs + (pos ? pos[r] : r);
        const float *t = tex + b * tbs;
        int c = 0;
        for (; c + 3 <= channels; c += 3) {  /* three channels per pass over the row: its taps are read once */
            const float *t0 = t + c * cs, *t1 = t0 + cs, *t2 = t1 + cs;
            /* two sums per channel, of the even and the odd weights: each add waits on the one two back, not
             * on the one before */
            float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f, b0 = 0.0f, b1 = 0.0f, b2 = 0.0f;
            int64_t k = k0;
            SCALAR_LOOP
            for (; k + 2 <= k1; k += 2) {
                const int32_t j = col[k], l = col[k + 1];
                a0 += w[k] * t0[j], b0 += w[k + 1] * t0[l];
                a1 += w[k] * t1[j], b1 += w[k + 1] * t1[l];
                a2 += w[k] * t2[j], b2 += w[k + 1] * t2[l];
            }
            if (k < k1) a0 += w[k] * t0[col[k]], a1 += w[k] * t1[col[k]], a2 += w[k] * t2[col[k]];
            o[c * ocs] = a0 + b0;
            o[(c + 1) * ocs] = a1 + b1;
            o[(c + 2) * ocs] = a2 + b2;
        }
        for (; c < channels; c++) {  /* the same two sums: every channel count rounds alike */
            const float *tc = t + c * cs;
            float a = 0.0f, b = 0.0f;
            int64_t k = k0;
            SCALAR_LOOP
            for (; k + 2 <= k1; k += 2) a += w[k] * tc[col[k]], b += w[k + 1] * tc[col[k + 1]];
            if (k < k1) a += w[k] * tc[col[k]];
            o[c * ocs] = a + b;
        }
    }
}

/* ----------------------------------------------------------------------------- fused conversions
 *
 * The bilinear conversions with each output texel's source taps computed on the fly: no table to build (a
 * one-shot conversion costs what a repeated one does) and nothing allocated but the output. They compute what
 * the torch paths of core/conversion.py compute: the sampling position in float64 as the cached grids do, then
 * bilinear filtering of the seamless padded source (cube atlas borders from the neighbour faces, corner borders
 * the mean of the three texels meeting there; equirect columns wrapped, rows across the poles half a turn
 * round). */

/* GL cube-face table of geometry.py: d = origin + sc s_axis + tc t_axis on face f. */
static const double FACE_O[6][3] = {{1, 0, 0}, {-1, 0, 0}, {0, 1, 0}, {0, -1, 0}, {0, 0, 1}, {0, 0, -1}};
static const double FACE_S[6][3] = {{0, 0, -1}, {0, 0, 1}, {1, 0, 0}, {1, 0, 0}, {1, 0, 0}, {-1, 0, 0}};
static const double FACE_T[6][3] = {{0, -1, 0}, {0, -1, 0}, {0, 0, 1}, {0, 0, -1}, {0, -1, 0}, {0, -1, 0}};

/* Face and face coordinates (s, t) in [0, 1] of a direction, ties to x then y (geometry.cube_coords). */
static inline int cube_face(double x, double y, double z, double *s, double *t) {
    double ax = fabs(x), ay = fabs(y), az = fabs(z), ma, sc, tc;
    int f;
    if (ax >= ay && ax >= az) {
        f = x > 0 ? 0 : 1, ma = ax, sc = x > 0 ? -z : z, tc = -y;
    } else if (ay >= az) {
        f = y > 0 ? 2 : 3, ma = ay, sc = x, tc = y > 0 ? z : -z;
    } else {
        f = z > 0 ? 4 : 5, ma = az, sc = z > 0 ? x : -x, tc = -y;
    }
    double h = 0.5 / ma;
    *s = sc * h + 0.5;
    *t = tc * h + 0.5;
    return f;
}

static inline int32_t clampi(int32_t v, int32_t lo, int32_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* What texel (pi, pj) in [0, S + 1]^2 of padded face f holds (sampling.cube_atlas), as channel-0 offsets in a
 * map whose faces are fs apart: its own texel inside; on an edge border, the edge texel of the neighbour face
 * that the border texel's extended centre projects into; at a corner, the three corner texels of the faces
 * meeting at that cube corner (returns 3, their mean), else 1. */
static int cube_padded(int f, int32_t pi, int32_t pj, int32_t S, int32_t fs, int32_t m[3]) {
    if (pi >= 1 && pi <= S && pj >= 1 && pj <= S) {
        m[0] = f * fs + (pi - 1) * S + (pj - 1);
        return 1;
    }
    double sc = ((pj - 0.5) / S) * 2 - 1, tc = ((pi - 0.5) / S) * 2 - 1, d[3];
    for (int k = 0; k < 3; k++) d[k] = FACE_O[f][k] + sc * FACE_S[f][k] + tc * FACE_T[f][k];
    if (!((pi == 0 || pi == S + 1) && (pj == 0 || pj == S + 1))) {
        double s, t;
        int g = cube_face(d[0], d[1], d[2], &s, &t);
        m[0] = g * fs + clampi((int32_t)floor(t * S), 0, S - 1) * S + clampi((int32_t)floor(s * S), 0, S - 1);
        return 1;
    }
    /* a cube corner: on each of the three faces around it (in face order) the texel at the corner's (s, t) */
    const double c[3] = {d[0] > 0 ? 1.0 : -1.0, d[1] > 0 ? 1.0 : -1.0, d[2] > 0 ? 1.0 : -1.0};
    const int faces[3] = {c[0] > 0 ? 0 : 1, c[1] > 0 ? 2 : 3, c[2] > 0 ? 4 : 5};
    for (int k = 0; k < 3; k++) {
        const int g = faces[k];
        double s = 0.5, t = 0.5;
        for (int a = 0; a < 3; a++) s += 0.5 * c[a] * FACE_S[g][a], t += 0.5 * c[a] * FACE_T[g][a];
        m[k] = g * fs + (t > 0.5 ? S - 1 : 0) * S + (s > 0.5 ? S - 1 : 0);
    }
    return 3;
}

/* Value in channel plane t of the padded cube texel that cube_padded found as (n, m). */
static inline float padded_value(const float *t, int n, const int32_t m[3]) {
    return n == 1 ? t[m[0]] : (t[m[0]] + t[m[1]] + t[m[2]]) / 3.0f;
}

/* Prefetch the cache lines of m placed taps k0 and k1 + d1 (the row below) in each channel plane: placing row
 * i + 1 and prefetching its taps before mixing row i hides the memory latency of the source, which is what
 * large conversions wait on (1.1-1.5x faster here). Every 8th texel: neighbours share their lines. Every tap
 * lies in its plane; a hint only where the compiler has none. */
#if defined(__GNUC__) || defined(__clang__)
#define PREFETCH(p) __builtin_prefetch(p)
#else
#define PREFETCH(p) ((void)(p))
#endif
static inline void prefetch_taps(const float *t, int64_t cs, int channels, const int32_t *k0, const int32_t *k1,
                                 int32_t d1, int m) {
    for (int c = 0; c < channels; c++) {
        const float *p = t + c * cs;
        for (int j = 0; j < m; j += 8) PREFETCH(p + k0[j]), PREFETCH(p + k1[j] + d1);
    }
}

/* One row chunk of c2e_range placed: each texel's top-left tap (channel-0 offset) and weights, and whether it
 * needs the border path; the row's colatitude terms for that path. */
typedef struct {
    int32_t base[CHUNK], slow[CHUNK];
    float fx[CHUNK], fy[CHUNK];
    double sr, cr;
} c2e_row;

/* The per-column terms of one chunk of m columns (see c2e_range): cos and sin of the longitude, the side face
 * it lies on, its coordinate px there and factor bt, the larger of |cos| and |sin| (ac) and their least and
 * greatest over the chunk; and on that side face what px alone decides: the column's tap offset, weight and
 * whether it is clear of the face border. */
typedef struct {
    const double *cj, *sj, *pxs, *bts, *acs;
    const int32_t *sides;
    double amin, amax;
    int32_t cbase[CHUNK], cok[CHUNK];
    float cfx[CHUNK];
} c2e_cols;

static void c2e_columns(c2e_cols *restrict c, int m, int32_t S, int32_t fs) {
    c->amin = INFINITY, c->amax = 0.0;
    for (int k = 0; k < m; k++) {
        const double x0 = floor(c->pxs[k]);
        const int32_t ix = (int32_t)x0;
        c->cok[k] = (ix >= 1) & (ix <= S - 1);
        c->cbase[k] = c->sides[k] * fs + (ix - 1) - S;  /* + iy S: the tap of padded row iy */
        c->cfx[k] = (float)(c->pxs[k] - x0);
        c->amin = c->acs[k] < c->amin ? c->acs[k] : c->amin;
        c->amax = c->acs[k] > c->amax ? c->acs[k] : c->amax;
    }
}

/* Texel k of a placed row from its padded position (px, py) on face f: top-left tap and weights, or where a tap
 * lies on the face border texel 0 and no weights (the border path writes that texel again). */
static inline void c2e_tap(c2e_row *restrict r, int k, int f, double px, double py, int32_t S, int32_t fs) {
    const double x0 = floor(px), y0 = floor(py);
    const int32_t ix = (int32_t)x0, iy = (int32_t)y0;
    const int fast = (ix >= 1) & (ix <= S - 1) & (iy >= 1) & (iy <= S - 1);
    r->base[k] = fast ? f * fs + (iy - 1) * S + (ix - 1) : 0;
    r->fx[k] = fast ? (float)(px - x0) : 0.0f;
    r->fy[k] = fast ? (float)(py - y0) : 0.0f;
    r->slow[k] = !fast;
}

/* Place row i of a chunk of m columns. Rows of a chunk that lie on side faces alone (|y| below every column's
 * larger horizontal component, strictly: no ties) or on the polar face alone take the loop of their case, the
 * same arithmetic without the other case's; the others, where the chunk crosses the polar face's border, the
 * loop that decides per texel. */
static inline void c2e_place(c2e_row *restrict r, int32_t i, int m, int32_t H, int32_t S, int32_t fs, double K,
                             const c2e_cols *restrict c) {
    /* the texel-centre directions of equirect_dirs, in float64 */
    const double colat = ((i + 0.5) / H) * PI, sr = sin(colat), cr = cos(colat), ay = fabs(cr);
    const double cot = -cr / sr, tn = 0.5 * S * sr / ay;  /* row factors */
    const int polar_f = cr > 0 ? 2 : 3;
    const double tsign = cr > 0 ? tn : -tn;
    const double *restrict cj = c->cj, *restrict sj = c->sj, *restrict pxs = c->pxs, *restrict bts = c->bts;
    const double *restrict acs = c->acs;
    const int32_t *restrict sides = c->sides, *restrict cbase = c->cbase, *restrict cok = c->cok;
    const float *restrict cfx = c->cfx;
    int32_t *restrict base = r->base, *restrict slow = r->slow;
    float *restrict fx = r->fx, *restrict fy = r->fy;
    r->sr = sr, r->cr = cr;
    if (sr * c->amin > ay) {  /* side faces only: px, and so the column's tap and weight, are the column's */
#pragma omp simd
        for (int k = 0; k < m; k++) {
            const double py = cot * bts[k] + K, y0 = floor(py);
            const int32_t iy = (int32_t)y0;
            const int fast = cok[k] & (iy >= 1) & (iy <= S - 1);
            base[k] = fast ? cbase[k] + iy * S : 0;
            fx[k] = fast ? cfx[k] : 0.0f;
            fy[k] = fast ? (float)(py - y0) : 0.0f;
            slow[k] = !fast;
        }
        return;
    }
    if (sr * c->amax < ay) {  /* the polar face only */
#pragma omp simd
        for (int k = 0; k < m; k++) c2e_tap(r, k, polar_f, cj[k] * tn + K, sj[k] * tsign + K, S, fs);
        return;
    }
#pragma omp simd
    for (int k = 0; k < m; k++) {
        /* a side face unless |y| is the largest component (ties to the side face's x, then to y before z:
         * cube_face's order) */
        const double am = sr * acs[k];
        const int side = sides[k] < 2 ? am >= ay : am > ay;
        c2e_tap(r, k, side ? sides[k] : polar_f, side ? pxs[k] : cj[k] * tn + K,
                side ? cot * bts[k] + K : sj[k] * tsign + K, S, fs);
    }
}

/* Cube maps (B, 6, C, S, S) -> equirect maps (B, C, H, 2H), bilinear (conversion._c2e_bilinear).
 *
 * cube: batch stride tbs (0: one map for the batch), face stride fs, channel stride cs, rows dense.
 * out:  (B, C, H, 2H) with strides (obs, ocs, 1). Range over the flattened (map, texel) index, n = 2 H^2. */
static void c2e_range(const float *cube, int64_t tbs, int32_t fs, int32_t cs, int channels, int32_t S, int32_t H,
                      float *out, int64_t obs, int64_t ocs, int64_t q0, int64_t q1) {
    const int32_t W = 2 * H;
    const int64_t n = (int64_t)H * W;
    /* Per column, in float64: cos and sin of its longitude, and what the side faces (+-X, +-Z) make of it.
     * There the face coordinate s depends on the column alone and t is a row factor (cot colat) times a column
     * factor (1 / max(|cos|, |sin|)); on the polar faces both are tan(colat) times cos or sin: each texel's
     * placement is one or two multiply-adds, no division. W of each once per call (or, should that allocation
     * fail, those of each chunk where they are used: slower, the same values). */
    double *tab = malloc(5 * (size_t)W * sizeof(double)), ccol[5 * CHUNK];
    int32_t *tside = malloc((size_t)W * sizeof(int32_t)), cside[CHUNK];
    if (!tab || !tside) free(tab), free(tside), tab = NULL, tside = NULL;
    const double K = 0.5 * S + 0.5;  /* padded texel index of face coordinate 0 (the face centre) */
#define C2E_COLUMN(j, cj, sj, side, px, bt, ac)                                                  \
    do {                                                                                      \
        const double lon_ = (((j) + 0.5) / W) * (2.0 * PI);                                   \
        const double c_ = cos(lon_), s_ = sin(lon_), a_ = fabs(c_), b_ = fabs(s_);            \
        const int x_ = a_ >= b_; /* ties to x, as cube_face */                               \
        const double m_ = x_ ? a_ : b_;                                                       \
        (cj) = c_, (sj) = s_, (ac) = m_, (bt) = 0.5 * S / m_;                                 \
        (side) = x_ ? (c_ > 0 ? 0 : 1) : (s_ > 0 ? 4 : 5);                                    \
        (px) = (x_ ? (c_ > 0 ? -s_ : s_) : (s_ > 0 ? c_ : -c_)) * (0.5 * S / m_) + K;         \
    } while (0)
    for (int32_t j = 0; tab && j < W; j++)
        C2E_COLUMN(j, tab[j], tab[W + j], tside[j], tab[2 * W + j], tab[3 * W + j], tab[4 * W + j]);
    /* Chunks of up to CHUNK texels within one row, visited in bands of BAND whole rows column chunk by column
     * chunk: the cube texels a band's chunk reads stay in cache for the next row (near the poles a whole row's
     * taps, circles across the polar faces, would not) */
    for (int64_t q = q0; q < q1;) {
        const int64_t b = q / n, p0 = q % n;
        const int32_t i0 = (int32_t)(p0 / W), jq = (int32_t)(p0 % W);
        int32_t rows = 1;
        int64_t row_len = W - jq < q1 - q ? W - jq : q1 - q;
        if (jq == 0 && q1 - q >= W) {  /* whole rows of this map */
            const int64_t whole = (q1 - q) / W, left = H - i0, r = whole < left ? whole : left;
            rows = (int32_t)(r < BAND ? r : BAND), row_len = W;
        }
        for (int32_t j0 = jq; j0 < jq + row_len; j0 += CHUNK) {
            const int64_t len = jq + row_len - j0 < CHUNK ? jq + row_len - j0 : CHUNK;
            c2e_cols cols;
            const double *cj = cols.cj = tab ? tab + j0 : ccol, *sj = cols.sj = tab ? tab + W + j0 : ccol + CHUNK;
            cols.pxs = tab ? tab + 2 * W + j0 : ccol + 2 * CHUNK, cols.bts = tab ? tab + 3 * W + j0 : ccol + 3 * CHUNK;
            cols.acs = tab ? tab + 4 * W + j0 : ccol + 4 * CHUNK;
            cols.sides = tab ? tside + j0 : cside;
            for (int64_t k = 0; !tab && k < len; k++)
                C2E_COLUMN(j0 + k, ccol[k], ccol[CHUNK + k], cside[k], ccol[2 * CHUNK + k], ccol[3 * CHUNK + k],
                           ccol[4 * CHUNK + k]);
            const int m = (int)len;
            c2e_columns(&cols, m, S, fs);
            const float *tb = cube + b * tbs;
            c2e_row placed[2];  /* row i, and row i + 1 placed (and its taps prefetched) before row i is mixed */
            c2e_place(&placed[0], i0, m, H, S, fs, K, &cols);
            for (int32_t i = i0; i < i0 + rows; i++) {
                const c2e_row *r = &placed[(i - i0) & 1];
                if (i + 1 < i0 + rows) {
                    c2e_row *next = &placed[(i + 1 - i0) & 1];
                    c2e_place(next, i + 1, m, H, S, fs, K, &cols);
                    prefetch_taps(tb, cs, channels, next->base, next->base, S, m);
                }
                const double sr = r->sr, cr = r->cr;
                const int32_t *slow = r->slow;
                float *ob = out + b * obs + (int64_t)i * W + j0;
                mix(tb, cs, channels, S, r->base, r->fx, r->fy, 0, m, ob, ocs);
                for (int64_t k = 0; k < len; k++) {  /* taps on a face border: a few per cent of the texels */
                    if (!slow[k]) continue;
                    double s, t;
                    const int f = cube_face(sr * cj[k], cr, sr * sj[k], &s, &t);
                    const double px = s * S + 0.5, py = t * S + 0.5;
                    const int32_t ix = (int32_t)floor(px), iy = (int32_t)floor(py);
                    const float wx = (float)(px - floor(px)), wy = (float)(py - floor(py));
                    int32_t tap[4][3];  /* the four taps' texels, found once for all the channels */
                    const int n00 = cube_padded(f, iy, ix, S, fs, tap[0]);
                    const int n01 = cube_padded(f, iy, ix + 1, S, fs, tap[1]);
                    const int n10 = cube_padded(f, iy + 1, ix, S, fs, tap[2]);
                    const int n11 = cube_padded(f, iy + 1, ix + 1, S, fs, tap[3]);
                    for (int c = 0; c < channels; c++) {
                        const float *t = tb + (int64_t)c * cs;
                        float t00 = padded_value(t, n00, tap[0]), t01 = padded_value(t, n01, tap[1]);
                        float t10 = padded_value(t, n10, tap[2]), t11 = padded_value(t, n11, tap[3]);
                        float top = (1.0f - wx) * t00 + wx * t01, bot = (1.0f - wx) * t10 + wx * t11;
                        ob[c * ocs + k] = (1.0f - wy) * top + wy * bot;
                    }
                }
            }
        }
        q += rows * row_len;
    }
#undef C2E_COLUMN
    free(tab), free(tside);
}

/* Face coordinate sc in (-1, 1) of the centre of column (or row) j of a face of size S, in float32. */
static inline float face_coord(int32_t j, int32_t S) { return (2.0f * (float)j + 1.0f) / (float)S - 1.0f; }

/* One row chunk of e2c_range placed: each texel's weights and top-left tap k00 (a flat index in a channel plane).
 * Plain: every tap inside the map, so the taps are k00 + {0, 1, W, W + 1}; then k01 and k10 hold the integer
 * x and y, and k11 is unset. Else k01, k10, k11 are the other three taps (wrap1's). */
typedef struct {
    int32_t k00[CHUNK], k01[CHUNK], k10[CHUNK], k11[CHUNK];
    float fx[CHUNK], fy[CHUNK];
    int plain;
} e2c_row;

/* Place row i of a chunk of m columns of face f (a side face: its columns' longitude taps cx, cw and |(x, z)|
 * cr; a polar face: their face coordinates sc in cw; computed once per chunk). First only each texel's top-left
 * tap, which is all mix() needs where the row is plain (its taps inside the map, none beside the seam or a
 * pole: nearly every row); the four taps of wrap1's padding only where it is not. */
static inline void e2c_place(e2c_row *restrict r, int f, int32_t i, int m, int side,
                             const int32_t *restrict cx, const float *restrict cw, const float *restrict cr,
                             int32_t S, int32_t H, int32_t W) {
    const double tc = ((i + 0.5) / S) * 2 - 1;
    const float ax = (float)FACE_S[f][0], ay = (float)FACE_S[f][1], az = (float)FACE_S[f][2];
    const float ox = (float)(FACE_O[f][0] + tc * FACE_T[f][0]), oy = (float)(FACE_O[f][1] + tc * FACE_T[f][1]),
                oz = (float)(FACE_O[f][2] + tc * FACE_T[f][2]);
    /* the integer taps kept in k01 (x) and k10 (y) for the padded case */
    int32_t *restrict k00 = r->k00, *restrict ix = r->k01, *restrict iy = r->k10;
    float *restrict fx = r->fx, *restrict fy = r->fy;
    int inside = 1;
    /* loops that vectorise: angles, taps */
    if (side) {
#pragma omp simd reduction(& : inside)
        for (int k = 0; k < m; k++) {
            float v0, v1, wy;
            colat_part(cr[k], oy, 1, &v0, &v1);
            const int32_t y = split(0.5f, v0, v1, (float)H, 0, &wy) - 1;
            inside &= (y >= 0) & (y <= H - 2) & (cx[k] >= 0) & (cx[k] <= W - 2);
            k00[k] = y * W + cx[k], ix[k] = cx[k], iy[k] = y;
            fx[k] = cw[k], fy[k] = wy;
        }
    } else {
#pragma omp simd reduction(& : inside)
        for (int k = 0; k < m; k++) {
            const float sc = cw[k];
            float u0, u1, v0, v1, wx, wy, rr;
            lon_part(ox + sc * ax, oz + sc * az, 1, &u0, &u1, &rr);
            colat_part(rr, oy + sc * ay, 1, &v0, &v1);
            const int32_t x = split(0.5f, u0, u1, (float)W, 0, &wx) - 1;
            const int32_t y = split(0.5f, v0, v1, (float)H, 0, &wy) - 1;
            inside &= (y >= 0) & (y <= H - 2) & (x >= 0) & (x <= W - 2);
            k00[k] = y * W + x, ix[k] = x, iy[k] = y;
            fx[k] = wx, fy[k] = wy;
        }
    }
    r->plain = inside;
    if (inside) return;
    for (int k = 0; k < m; k++) {  /* wrap1's taps in the padded layout (x, y read before they go) */
        const int32_t x = ix[k], y = iy[k];
        k00[k] = texel(y, x, W, H), ix[k] = texel(y, x + 1, W, H);
        iy[k] = texel(y + 1, x, W, H), r->k11[k] = texel(y + 1, x + 1, W, H);
    }
}

/* Equirect maps (B, C, H, W) -> cube maps (B, 6, C, S, S), bilinear (conversion._e2c_bilinear): the lookup of
 * te_equirect_f32 along the cube texel-centre directions, made here instead of read.
 *
 * equi: batch stride tbs (0: one map for the batch), channel stride cs, planes dense.
 * out:  (B, 6, C, S, S) with strides (obs, ofs, ocs, S, 1). Range over the flattened (map, texel) index,
 *       n = 6 S^2. */
static void e2c_range(const float *equi, int64_t tbs, int64_t cs, int channels, int32_t H, int32_t W, int32_t S,
                      float *out, int64_t obs, int64_t ofs, int64_t ocs, int64_t q0, int64_t q1) {
    const int64_t s2 = (int64_t)S * S, n = 6 * s2;
    float cw[CHUNK], cr[CHUNK];
    int32_t cx[CHUNK];
    /* chunks within one face row, whole rows in bands of BAND column chunk by column chunk (as c2e_range: the
     * equirect texels of a band's chunk stay in cache for its next row) */
    for (int64_t q = q0; q < q1;) {
        const int64_t b = q / n, p0 = q % n;
        const int f = (int)(p0 / s2);
        const int32_t i0 = (int32_t)((p0 % s2) / S), jq = (int32_t)(p0 % S);
        int32_t rows = 1;
        int64_t row_len = S - jq < q1 - q ? S - jq : q1 - q;
        if (jq == 0 && q1 - q >= S) {  /* whole rows of this face */
            const int64_t whole = (q1 - q) / S, left = S - i0, r = whole < left ? whole : left;
            rows = (int32_t)(r < BAND ? r : BAND), row_len = S;
        }
        /* the texel-centre directions of cube_dirs, on the unit cube: their largest component is the face's
         * +-1 (|sc|, |tc| < 1), so they need no scaling before lon_part and colat_part. In float32 (the
         * position then rounds about as the torch path's float32 grid does; the face axes are 0 or +-1, and the
         * centre column of an odd face is exactly sc = 0, so the seam and the poles are hit exactly) */
        const int side = f != 2 && f != 3;  /* t along -y: x, z and so u depend on the column alone */
        const float *tb = equi + b * tbs;
        const int32_t step = side ? CHUNK : POLAR_CHUNK;
        for (int32_t j0 = jq; j0 < jq + row_len; j0 += step) {
            const int m = (int)(jq + row_len - j0 < step ? jq + row_len - j0 : step);
            if (side) {  /* the column's longitude taps and |(x, z)|, once for the band's rows */
                const float ax = (float)FACE_S[f][0], az = (float)FACE_S[f][2];
                const float ox = (float)FACE_O[f][0], oz = (float)FACE_O[f][2];
#pragma omp simd
                for (int k = 0; k < m; k++) {
                    const float sc = face_coord(j0 + k, S);
                    float u0, u1, wx, r;
                    lon_part(ox + sc * ax, oz + sc * az, 1, &u0, &u1, &r);
                    cx[k] = split(0.5f, u0, u1, (float)W, 0, &wx) - 1;
                    cw[k] = wx, cr[k] = r;
                }
            } else {  /* a polar face: the column's face coordinate */
#pragma omp simd
                for (int k = 0; k < m; k++) cw[k] = face_coord(j0 + k, S);
            }
            e2c_row placed[2];  /* row i, and row i + 1 placed (and its taps prefetched) before row i is mixed */
            e2c_place(&placed[0], f, i0, m, side, cx, cw, cr, S, H, W);
            for (int32_t i = i0; i < i0 + rows; i++) {
                const e2c_row *r = &placed[(i - i0) & 1];
                if (i + 1 < i0 + rows) {
                    e2c_row *next = &placed[(i + 1 - i0) & 1];
                    e2c_place(next, f, i + 1, m, side, cx, cw, cr, S, H, W);
                    const int32_t *below = next->plain ? next->k00 : next->k10;  /* the taps' lower row */
                    prefetch_taps(tb, cs, channels, next->k00, below, next->plain ? W : 0, m);
                }
                float *o = out + b * obs + f * ofs + (int64_t)i * S + j0;
                if (r->plain)  /* the taps k00 + {0, 1, W, W + 1}: mix's, as for an atlas */
                    mix(tb, cs, channels, W, r->k00, r->fx, r->fy, 0, m, o, ocs);
                else
                    for (int c = 0; c < channels; c++)
                        mix4(tb + c * cs, r->k00, r->k01, r->k10, r->k11, r->fx, r->fy, m, o + c * ocs, 1.0f, 0);
            }
        }
        q += rows * row_len;
    }
}


/* Exported entry points: the kernels above over [q0, q1) on nt threads. */
void te_radial_f32(const float *tex, int64_t tbs, int channels, int64_t ah, int64_t aw, const float *table,
                   int levels, const float *dirs, int64_t dbs, const float *lod, int64_t lbs, int64_t lps,
                   double lod_scalar, double bias, int mode, float *out, int64_t obs, int64_t ocs, int64_t n,
                   int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) radial_range(tex, tbs, channels, ah, aw, table, levels, dirs, dbs, lod, lbs, lps, lod_scalar, \
                                bias, mode, out, obs, ocs, n, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}

void te_equirect_f32(const float *tex, int64_t tbs, int64_t cs, int channels, int32_t h, int32_t w,
                     const float *dirs, int64_t dbs, const float *rot, int64_t rbs, int nearest, float *out,
                     int64_t obs, int64_t ocs, float alpha, int add, int64_t n, int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) equirect_range(tex, tbs, cs, channels, h, w, dirs, dbs, rot, rbs, nearest, out, obs, ocs, \
                                  alpha, add, n, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}

void te_csr_f32(const float *tex, int64_t tbs, int channels, int64_t cs, const int64_t *rowptr, const int32_t *col,
                const float *w, const int32_t *pos, int64_t rows, float *out, int64_t obs, int64_t ocs, int64_t q0,
                int64_t q1, int nt) {
#define CALL(a, b) csr_range(tex, tbs, channels, cs, rowptr, col, w, pos, rows, out, obs, ocs, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}


void te_c2e_f32(const float *cube, int64_t tbs, int fs, int cs, int channels, int size, int height, float *out,
                int64_t obs, int64_t ocs, int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) c2e_range(cube, tbs, fs, cs, channels, size, height, out, obs, ocs, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}

void te_e2c_f32(const float *equi, int64_t tbs, int64_t cs, int channels, int height, int width, int size,
                float *out, int64_t obs, int64_t ofs, int64_t ocs, int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) e2c_range(equi, tbs, cs, channels, height, width, size, out, obs, ofs, ocs, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}

/* Order <= 2 SH expansions along directions: out[c][p] = sum_k coef[c][k] m_k(d_p / |d_p|) over the monomials
 * m = (1, z, y, x, xz, yz, yy, xy, xx - zz) (k < nk), the basis' normalisation folded into coef (sh.py's
 * _fold_matrix). Each direction is divided by its largest component first (no over- or underflow at any
 * scale); zero, infinite and NaN ones evaluate as +Y, as geometry.unit_planes makes them. */
static void sh2_range(const float *coef, int64_t cbs, int channels, int nk, const float *dirs, int64_t dbs,
                      float *out, int64_t obs, int64_t ocs, int64_t n, int64_t q0, int64_t q1) {
    float m[9][CHUNK];
    for (int64_t q = q0; q < q1;) {
        int64_t b = q / n, p0 = q - b * n;
        int64_t len = n - p0 < q1 - q ? n - p0 : q1 - q;
        len = len < CHUNK ? len : CHUNK;
        const float *d = dirs + b * dbs + 3 * p0;
#pragma omp simd
        for (int64_t i = 0; i < len; i++) {
            float x = d[3 * i], y = d[3 * i + 1], z = d[3 * i + 2];
            /* the squared length in double: no over- or underflow for any float components */
            double sq = (double)x * x + (double)y * y + (double)z * z;
            int ok = (sq > 0.0) & (sq < INFINITY);  /* NaN fails both */
            double r = ok ? 1.0 / sqrt(sq) : 0.0;  /* in double: 1 / |d| overflows float for subnormal d */
            x = ok ? (float)(x * r) : 0.0f, y = ok ? (float)(y * r) : 1.0f, z = ok ? (float)(z * r) : 0.0f;
            m[0][i] = 1.0f, m[1][i] = z, m[2][i] = y, m[3][i] = x;
            m[4][i] = x * z, m[5][i] = y * z, m[6][i] = y * y, m[7][i] = x * y, m[8][i] = x * x - z * z;
        }
        for (int c = 0; c < channels; c++) {
            const float *k = coef + b * cbs + c * nk;
            float *o = out + b * obs + c * ocs + p0;
            float k0 = k[0], k1 = nk > 1 ? k[1] : 0, k2 = nk > 1 ? k[2] : 0, k3 = nk > 1 ? k[3] : 0;
            if (nk > 4) {
                float k4 = k[4], k5 = k[5], k6 = k[6], k7 = k[7], k8 = k[8];
#pragma omp simd
                for (int64_t i = 0; i < len; i++)
                    o[i] = k0 + k1 * m[1][i] + k2 * m[2][i] + k3 * m[3][i] + k4 * m[4][i] + k5 * m[5][i] +
                           k6 * m[6][i] + k7 * m[7][i] + k8 * m[8][i];
            } else {
#pragma omp simd
                for (int64_t i = 0; i < len; i++) o[i] = k0 + k1 * m[1][i] + k2 * m[2][i] + k3 * m[3][i];
            }
        }
        q += len;
    }
}

void te_sh2_f32(const float *coef, int64_t cbs, int channels, int nk, const float *dirs, int64_t dbs, float *out,
                int64_t obs, int64_t ocs, int64_t n, int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) sh2_range(coef, cbs, channels, nk, dirs, dbs, out, obs, ocs, n, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}
