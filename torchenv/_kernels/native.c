/* CPU kernels for the float32 no-autograd fast paths: built by native.py, declared in bindings.py, called by
 * ops.py.
 *
 * They compute what the torch paths of core/sampling.py, core/conversion.py and augment/rotation.py compute
 * (the conventions of core/geometry.py, bilinear filtering of padded textures with border clamping) in one
 * pass per pixel, without the temporaries of eager elementwise torch code. tests/kernels/test_equivalence.py
 * pins every kernel to its torch path.
 *
 * Each kernel works on the flattened (batch, pixel) range [q0, q1), split over nt threads with OpenMP. Built
 * with -fopenmp the library shares the OpenMP runtime torch has loaded (same soname), so its threads are the
 * ones torch's own kernels just used, not a second pool competing for the cores.
 */
#include <math.h>
#include <stdint.h>

#define SPLIT(q0, q1, nt, CALL)                                                           \
    do {                                                                                  \
        if (nt <= 1) { /* no parallel region at all: safe in forked DataLoader workers */ \
            CALL(q0, q1);                                                                 \
            break;                                                                        \
        }                                                                                 \
        _Pragma("omp parallel for num_threads(nt) schedule(static, 1)")                   \
        for (int th_ = 0; th_ < nt; th_++) {                                              \
            int64_t a_ = q0 + (q1 - q0) * th_ / nt, b_ = q0 + (q1 - q0) * (th_ + 1) / nt; \
            CALL(a_, b_);                                                                 \
        }                                                                                 \
    } while (0)

/* Whether the threads are real (OpenMP), else ops.py splits the work over Python threads. */
int te_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

#define CHUNK 256
#define PI 3.14159265358979323846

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
 * the row-major 3x3 m first when m is not NULL. Invalid directions (zero, infinite or NaN; any finite non-zero scale is valid) give (0, 0),
 * the +Y pole; directions on the y axis give u = 0.
 *
 * Each coordinate comes as an exact quadrant part and a small rest, u = uq + ua, v = vq + va: uq in {0, 1/4, 1/2,
 * 3/4, 1} and |ua| <= 1/8 (the octant angle atan(min / max) / 2pi), vq in {0, 1/2, 1} and |va| <= 1/4. Texel
 * coordinates then keep the precision of the octant angle whatever the map size, and d and (-x, y, -z) differ
 * by exactly uq = 1/2 with the same ua: the seam cannot be seen, to the last bit. */
static inline void lonlat1(float x, float y, float z, float *uq, float *ua, float *vq, float *va) {
    const float turn = (float)(0.5 / PI), half_turn = (float)(1.0 / PI);
    float ax = fabsf(x), ay = fabsf(y), az = fabsf(z);
    /* valid at any scale: all finite (NaN fails <), not all zero */
    int ok = (ax < INFINITY) & (ay < INFINITY) & (az < INFINITY) & ((ax + ay + az) > 0.0f);
    /* scaled by the largest component (divided: 1 / s overflows for subnormal s), so that |(x, z)| below
     * neither under- nor overflows; the angles do not depend on the scale */
    float s = fmaxf(fmaxf(ax, ay), az);
    s = ok ? s : 1.0f;
    x /= s, y /= s, z /= s, ax /= s, ay /= s, az /= s;
    /* longitude: octant angle a, then theta = a or pi/2 - a, pi - theta for x < 0, 2 pi - . for z < 0
     * (-0 < 0 is false: both zeros of the seam give pi) */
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
    /* colatitude: atan2(r, y) the same way (r >= 0) */
    float r = hi * sqrtf(1.0f + t * t); /* |(x, z)|, with no underflow of x^2 for tiny x */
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
        float s = fmaxf(fmaxf(fabsf(dx), fabsf(dy)), fabsf(dz));
        if (s > 0.0f && s < INFINITY) {
            dx /= s;
            dy /= s;
            dz /= s;
        }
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

/* out[c * ocs + i] = the bilinear mix of the taps k[i] + {0, 1, aw, aw + 1} (or the texel k[i] alone with
 * nearest) of channel plane c. Mixes are weighted sums, not a + f (b - a): infinite texels stay infinite. */
static void mix(const float *restrict tex, int64_t plane, int channels, int64_t aw, const int32_t *restrict k,
                const float *restrict fx, const float *restrict fy, int nearest, int64_t len, float *restrict out,
                int64_t ocs) {
    const int32_t a = (int32_t)aw;
    for (int c = 0; c < channels; c++) {
        const float *restrict t = tex + c * plane;
        float *restrict o = out + c * ocs;
        if (nearest) {
            for (int64_t i = 0; i < len; i++) o[i] = t[k[i]];
            continue;
        }
        for (int64_t i = 0; i < len; i++) {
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

/* Bilinear taps precomputed per output pixel (the conversions): out[b, c, pos[p]] is the bilinear mix with
 * weights (fx[p], fy[p]) of the texels base[p] + {0, 1, row, row + 1} of channel plane c (stride cs) of map b
 * (stride tbs). pos NULL means pos[p] = p. Pixels whose taps are not neighbours get base 0 and are written
 * again by te_gather_f32 after this (tables.py: the texels 0, 1, row and row + 1 they read are inside the map). */
static void taps_range(const float *tex, int64_t tbs, int channels, int64_t cs, int64_t row, const int32_t *base,
                 const float *fx, const float *fy, const int32_t *pos, float *out, int64_t obs, int64_t ocs,
                 int64_t n, int64_t q0, int64_t q1) {
    for (int64_t q = q0; q < q1;) {
        const int64_t b = q / n, p0 = q % n;
        int64_t len = n - p0 < 4 * CHUNK ? n - p0 : 4 * CHUNK;  /* blocks: the taps stay in cache per channel */
        if (len > q1 - q) len = q1 - q;
        const float *t = tex + b * tbs;
        float *o = out + b * obs;
        for (int c = 0; c < channels; c++) {
            const float *tc = t + c * cs;
            float *oc = o + c * ocs;
            for (int64_t p = p0; p < p0 + len; p++) {
                const float *s = tc + base[p];
                float top = (1.0f - fx[p]) * s[0] + fx[p] * s[1];
                float bot = (1.0f - fx[p]) * s[row] + fx[p] * s[row + 1];
                oc[pos ? pos[p] : p] = (1.0f - fy[p]) * top + fy[p] * bot;
            }
        }
        q += len;
    }
}

/* General taps for the few pixels whose footprint crosses an edge of the source layout: out[b, c, pix[g]] =
 * sum over k < taps of w[g, k] * tex[b, c, off[g, k]]. */
static void gather_range(const float *tex, int64_t tbs, int channels, int64_t cs, const int32_t *pix,
                   const int32_t *off, const float *w, int taps, float *out, int64_t obs, int64_t ocs, int64_t m,
                   int64_t q0, int64_t q1) {
    for (int64_t q = q0; q < q1; q++) {
        const int64_t b = q / m, g = q % m;
        const float *t = tex + b * tbs;
        for (int c = 0; c < channels; c++) {
            float acc = 0.0f;
            for (int k = 0; k < taps; k++) acc += w[g * taps + k] * t[c * cs + off[g * taps + k]];
            out[b * obs + c * ocs + pix[g]] = acc;
        }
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
static inline void mix4(const float *restrict t, const int32_t *restrict k00, const int32_t *restrict k01,
                        const int32_t *restrict k10, const int32_t *restrict k11, const float *restrict fx,
                        const float *restrict fy, int64_t len, float *restrict o, float alpha, int add) {
#define MIX4(STORE)                                                                   \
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
static void csr_range(const float *tex, int64_t tbs, int channels, int64_t cs, const int64_t *rowptr,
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
            float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f;
#pragma omp simd reduction(+ : a0, a1, a2)
            for (int64_t k = k0; k < k1; k++) {
                a0 += w[k] * t0[col[k]];
                a1 += w[k] * t1[col[k]];
                a2 += w[k] * t2[col[k]];
            }
            o[c * ocs] = a0;
            o[(c + 1) * ocs] = a1;
            o[(c + 2) * ocs] = a2;
        }
        for (; c < channels; c++) {
            const float *tc = t + c * cs;
            float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
            for (int64_t k = k0; k < k1; k++) acc += w[k] * tc[col[k]];
            o[c * ocs] = acc;
        }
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

void te_taps_f32(const float *tex, int64_t tbs, int channels, int64_t cs, int64_t row, const int32_t *base,
                 const float *fx, const float *fy, const int32_t *pos, float *out, int64_t obs, int64_t ocs,
                 int64_t n, int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) taps_range(tex, tbs, channels, cs, row, base, fx, fy, pos, out, obs, ocs, n, a, b)
    SPLIT(q0, q1, nt, CALL);
#undef CALL
}

void te_gather_f32(const float *tex, int64_t tbs, int channels, int64_t cs, const int32_t *pix,
                   const int32_t *off, const float *w, int taps, float *out, int64_t obs, int64_t ocs, int64_t m,
                   int64_t q0, int64_t q1, int nt) {
#define CALL(a, b) gather_range(tex, tbs, channels, cs, pix, off, w, taps, out, obs, ocs, m, a, b)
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
