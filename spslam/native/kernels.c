/* Fused CPU kernels of the scene field's two table lookups (see spslam/native/__init__.py).
 *
 * Each kernel is written once for a scalar type T and compiled for float and double
 * (the _f and _d suffixes). Every loop runs over a caller-given range of points or channels, so
 * the caller can split the work over threads; no kernel reorders a floating-point sum between
 * calls, so results are the same for any split (the scatter kernels split channels, never
 * points). Compiled without -ffast-math: IEEE semantics, NaN and inf propagate as in torch.
 */
#include <tgmath.h> /* exp, tanh, floor, fabs of the argument's type */
#include <stdint.h>
#include <stdlib.h>
#include <time.h>

/* CLONED: a function compiled twice, for x86-64-v3 (AVX2 and FMA) and for the baseline, the
 * clone run chosen when the library loads, by the CPU's features. With -DSPSLAM_NO_CLONES (the
 * fallback build of spslam/native/__init__.py: another architecture, or a compiler without that
 * target) it is one baseline function. */
#ifdef SPSLAM_NO_CLONES
#define CLONED
#else
#define CLONED __attribute__((target_clones("arch=x86-64-v3", "default")))
#endif

/* VECTOR: compiled twice too, for AVX2 without FMA and for the baseline: wider vectors of the
 * same IEEE multiplies and adds (no fused multiply-add to contract them into), so both clones
 * give the same bits; the lookups' kernels, whose results the tests and the checkpoints pin. */
#ifdef SPSLAM_NO_CLONES
#define VECTOR
#else
#define VECTOR __attribute__((target_clones("avx2", "default")))
#endif

#define COORD_LIMIT (1LL << 20)
#define BITS 21
#define BLOCK_SHIFT 3
#define BLOCK_MASK 7
#define CELLS 512

static inline int64_t pack_key(int64_t i, int64_t j, int64_t k) {
    return ((i + COORD_LIMIT) << (2 * BITS)) | ((j + COORD_LIMIT) << BITS) | (k + COORD_LIMIT);
}

/* first position of key in sorted[0..n) or -1 */
static inline int64_t find_sorted(const int64_t *sorted, int64_t n, int64_t key) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (sorted[mid] < key) lo = mid + 1; else hi = mid;
    }
    return (lo < n && sorted[lo] == key) ? lo : -1;
}


/* <a, b> over d values with 8 partial sums combined in a fixed order: SIMD-friendly without
 * -ffast-math and the same bits for the same inputs */
#define DEFINE_DOT(T, S)                                                                           \
static inline T dot_##S(const T *restrict a, const T *restrict b, int64_t d) {                     \
    T acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};                                                           \
    int64_t k = 0;                                                                                 \
    for (; k + 8 <= d; k += 8)                                                                     \
        for (int j = 0; j < 8; j++) acc[j] += a[k + j] * b[k + j];                                 \
    for (; k < d; k++) acc[k & 7] += a[k] * b[k];                                                  \
    return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));      \
}
DEFINE_DOT(float, f)
DEFINE_DOT(double, d)


/* prefetch the table rows of point n + PF_AHEAD (and its voxel's row list PF_AHEAD further):
 * the lookups are latency-bound random reads, and a point's rows are known in advance. With idx,
 * point n is idx[n] (the scatter of a subset of the points, see trilerp_bwd_table). */
#define PF_AHEAD 4
#define RING 8 /* a power of two above PF_AHEAD */
#define AT(idx, n) ((idx) ? (idx)[n] : (n))
static inline void prefetch_voxel(const int64_t *vox_rows, const int64_t *vpos, int64_t n,
                                  int64_t hi, const char *table, int64_t row_bytes,
                                  const int64_t *idx) {
    if (n + 2 * PF_AHEAD < hi)
        __builtin_prefetch(vox_rows + 8 * vpos[AT(idx, n + 2 * PF_AHEAD)]);
    if (n + PF_AHEAD < hi) {
        const int64_t *r = vox_rows + 8 * vpos[AT(idx, n + PF_AHEAD)];
        for (int c = 0; c < 8; c++) __builtin_prefetch(table + row_bytes * r[c]);
    }
}

/* voxel position of one point (see voxel_find); last_key / last_pos cache the last block found
 * (samples along a ray mostly stay in one block) */
#define DEFINE_FIND(T, S)                                                                          \
static inline int64_t find_one_##S(const T *p, T vs, T lim, const int64_t *blocks,                 \
                                   const int64_t *block_rows, int64_t nblocks,                     \
                                   const int32_t *slots, int64_t *last_key, int64_t *last_pos) {   \
    T g[3];                                                                                        \
    int ok = 1;                                                                                    \
    for (int a = 0; a < 3; a++) {                                                                  \
        g[a] = p[a] / vs;                                                                          \
        if (!isfinite(g[a]) || !(fabs(g[a]) < lim)) ok = 0;                                        \
    }                                                                                              \
    if (!ok || nblocks == 0) return -1;                                                            \
    int64_t b[3];                                                                                  \
    for (int a = 0; a < 3; a++) b[a] = (int64_t)floor(g[a]);                                       \
    int64_t key = pack_key(b[0] >> BLOCK_SHIFT, b[1] >> BLOCK_SHIFT, b[2] >> BLOCK_SHIFT);         \
    if (key != *last_key) {                                                                        \
        *last_key = key;                                                                           \
        *last_pos = find_sorted(blocks, nblocks, key);                                             \
    }                                                                                              \
    if (*last_pos < 0) return -1;                                                                  \
    int64_t cell = ((b[0] & BLOCK_MASK) * 8 + (b[1] & BLOCK_MASK)) * 8 + (b[2] & BLOCK_MASK);      \
    return (int64_t)slots[block_rows[*last_pos] * CELLS + cell];                                   \
}
DEFINE_FIND(float, f)
DEFINE_FIND(double, d)

#define DEFINE_KERNELS(T, S)                                                                       \
/* voxel position (in the voxel index) of each point, -1 where the voxel is not complete or        \
 * the point not finite / out of range */                                                          \
void voxel_find_##S(const T *pts, int64_t lo, int64_t hi, double voxel_size,                       \
                    const int64_t *blocks, const int64_t *block_rows, int64_t nblocks,             \
                    const int32_t *slots, int64_t *out) {                                          \
    const T vs = (T)voxel_size, lim = (T)(COORD_LIMIT - 2);                                        \
    int64_t last_key = -1, last_pos = -1; /* packed keys are non-negative */                       \
    for (int64_t n = lo; n < hi; n++)                                                              \
        out[n] = find_one_##S(pts + 3 * n, vs, lim, blocks, block_rows, nblocks, slots,            \
                              &last_key, &last_pos);                                               \
}                                                                                                  \
                                                                                                   \
/* trilinear weights w[8] (corner order a*4 + b*2 + c) and their derivatives dw[8][3] */           \
static inline void trilinear_##S(const T *p, T vs, T *w, T (*dw)[3]) {                             \
    T f[3];                                                                                        \
    for (int a = 0; a < 3; a++) {                                                                  \
        T g = p[a] / vs;                                                                           \
        f[a] = g - floor(g);                                                                       \
    }                                                                                              \
    for (int c = 0; c < 8; c++) {                                                                  \
        T u[3], du[3];                                                                             \
        for (int a = 0; a < 3; a++) {                                                              \
            int bit = (c >> (2 - a)) & 1;                                                          \
            u[a] = bit ? f[a] : (T)1 - f[a];                                                       \
            du[a] = bit ? (T)1 : (T)-1;                                                            \
        }                                                                                          \
        w[c] = u[0] * u[1] * u[2];                                                                 \
        if (dw) {                                                                                  \
            dw[c][0] = du[0] * u[1] * u[2];                                                        \
            dw[c][1] = u[0] * du[1] * u[2];                                                        \
            dw[c][2] = u[0] * u[1] * du[2];                                                        \
        }                                                                                          \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
/* out[n] = sum_c w_c(p_n) table[rows[vpos[n], c]] */                                              \
VECTOR                                                                                             \
void trilerp_fwd_##S(const T *table, int64_t d, const int64_t *vox_rows, const int64_t *vpos,      \
                     double voxel_size, const T *pts, int64_t lo, int64_t hi, T *restrict out) {   \
    const T vs = (T)voxel_size;                                                                    \
    for (int64_t n = lo; n < hi; n++) {                                                            \
        T w[8];                                                                                    \
        trilinear_##S(pts + 3 * n, vs, w, 0);                                                      \
        const int64_t *r = vox_rows + 8 * vpos[n];                                                 \
        prefetch_voxel(vox_rows, vpos, n, hi, (const char *)table, d * (int64_t)sizeof(T), 0);     \
        T *o = out + d * n;                                                                        \
        for (int64_t k = 0; k < d; k++) o[k] = 0;                                                  \
        for (int c = 0; c < 8; c++) {                                                              \
            const T *t = table + d * r[c];                                                         \
            for (int64_t k = 0; k < d; k++) o[k] += w[c] * t[k];                                   \
        }                                                                                          \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
/* gradient w.r.t. the points: g_pts[n] = sum_c <grad[n], table[row_c]> dw_c / voxel_size */       \
VECTOR                                                                                             \
void trilerp_bwd_pts_##S(const T *table, int64_t d, const int64_t *vox_rows,                       \
                         const int64_t *vpos, double voxel_size, const T *pts, int64_t lo,         \
                         int64_t hi, const T *grad, T *g_pts) {                                    \
    const T vs = (T)voxel_size;                                                                    \
    for (int64_t n = lo; n < hi; n++) {                                                            \
        T w[8], dw[8][3], acc[3] = {0, 0, 0};                                                      \
        trilinear_##S(pts + 3 * n, vs, w, dw);                                                     \
        const int64_t *r = vox_rows + 8 * vpos[n];                                                 \
        prefetch_voxel(vox_rows, vpos, n, hi, (const char *)table, d * (int64_t)sizeof(T), 0);     \
        const T *g = grad + d * n;                                                                 \
        for (int c = 0; c < 8; c++) {                                                              \
            const T *t = table + d * r[c];                                                         \
            T s = dot_##S(g, t, d);                                                                \
            for (int a = 0; a < 3; a++) acc[a] += s * dw[c][a];                                    \
        }                                                                                          \
        for (int a = 0; a < 3; a++) g_pts[3 * n + a] = acc[a] / vs;                                \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
/* g_table[row_c, k0:k1] += w_c(p_n) grad[n, k0:k1] for every point n in order; with idx (not      \
 * NULL), for the points n = idx[0..m) of the arrays, in that order */                             \
VECTOR                                                                                             \
void trilerp_bwd_table_##S(int64_t d, const int64_t *vox_rows, const int64_t *vpos,                \
                           double voxel_size, const T *pts, int64_t m, const T *restrict grad,     \
                           int64_t k0, int64_t k1, T *restrict g_table, const int64_t *idx) {      \
    const T vs = (T)voxel_size;                                                                    \
    for (int64_t i = 0; i < m; i++) {                                                              \
        const int64_t n = AT(idx, i);                                                              \
        T w[8];                                                                                    \
        trilinear_##S(pts + 3 * n, vs, w, 0);                                                      \
        const int64_t *r = vox_rows + 8 * vpos[n];                                                 \
        prefetch_voxel(vox_rows, vpos, i, m, (const char *)g_table, d * (int64_t)sizeof(T), idx);  \
        const T *g = grad + d * n;                                                                 \
        for (int c = 0; c < 8; c++) {                                                              \
            T *t = g_table + d * r[c];                                                             \
            for (int64_t k = k0; k < k1; k++) t[k] += w[c] * g[k];                                 \
        }                                                                                          \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
/* the 12 tri-plane vertices of a point (4 per plane xy | xz | yz): rows (-1 outside the box),     \
 * bilinear weights, and the weights' derivatives w.r.t. the plane's two grid coordinates */       \
static inline void plane_corners_##S(const T *p, T cell, const int64_t *origin,                    \
                                     const int64_t *size, int64_t *rows, T *w, T (*dw)[2],         \
                                     int *ax) {                                                    \
    static const int A[3] = {0, 0, 1}, B[3] = {1, 2, 2};                                           \
    T g[3];                                                                                        \
    const T top = (T)((size[0] > size[1] ? (size[0] > size[2] ? size[0] : size[2])                 \
                                         : (size[1] > size[2] ? size[1] : size[2])) + 1);          \
    int finite = 1;                                                                                \
    for (int a = 0; a < 3; a++) {                                                                  \
        g[a] = p[a] / cell - (T)origin[a];                                                         \
        finite &= isfinite(g[a]) != 0;                                                             \
    }                                                                                              \
    for (int a = 0; a < 3; a++) { /* a non-finite point goes outside the box on every axis */      \
        if (!finite || g[a] < (T)-2) g[a] = (T)-2;                                                 \
        if (g[a] > top) g[a] = top;                                                                \
    }                                                                                              \
    int64_t off = 0;                                                                               \
    for (int q = 0; q < 3; q++) {                                                                  \
        int a = A[q], b = B[q];                                                                    \
        T fa0 = floor(g[a]), fb0 = floor(g[b]);                                                    \
        T fa = g[a] - fa0, fb = g[b] - fb0;                                                        \
        int64_t i0 = (int64_t)fa0, j0 = (int64_t)fb0;                                              \
        for (int c = 0; c < 4; c++) {                                                              \
            int di = c >> 1, dj = c & 1;                                                           \
            int64_t i = i0 + di, j = j0 + dj;                                                      \
            int in = i >= 0 && i < size[a] && j >= 0 && j < size[b];                               \
            T ua = di ? fa : (T)1 - fa, ub = dj ? fb : (T)1 - fb;                                  \
            int k = 4 * q + c;                                                                     \
            rows[k] = in ? off + i * size[b] + j : -1;                                             \
            w[k] = in ? ua * ub : (T)0;                                                            \
            if (dw) {                                                                              \
                dw[k][0] = in ? (di ? ub : -ub) : (T)0;                                            \
                dw[k][1] = in ? (dj ? ua : -ua) : (T)0;                                            \
            }                                                                                      \
        }                                                                                          \
        if (ax) { ax[2 * q] = a; ax[2 * q + 1] = b; }                                              \
        off += size[a] * size[b];                                                                  \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
typedef struct {                                                                                   \
    int64_t rows[12];                                                                              \
    T w[12], dw[12][2];                                                                            \
    int ax[6];                                                                                     \
} corners_##S;                                                                                     \
                                                                                                   \
/* the corners of point n (idx[n] with idx) into ring slot n % RING, their rows prefetched (see    \
 * PF_AHEAD) */                                                                                    \
static inline void plane_stage_##S(corners_##S *ring, int64_t n, int64_t hi, const T *pts,         \
                                   T ce, const int64_t *origin, const int64_t *size,               \
                                   const char *table, int64_t row_bytes, int grads,                \
                                   const int64_t *idx) {                                           \
    if (n >= hi) return;                                                                           \
    corners_##S *c = ring + n % RING;                                                              \
    plane_corners_##S(pts + 3 * AT(idx, n), ce, origin, size, c->rows, c->w, grads ? c->dw : 0,    \
                      c->ax);                                                                      \
    for (int k = 0; k < 12; k++)                                                                   \
        if (c->rows[k] >= 0) __builtin_prefetch(table + row_bytes * c->rows[k]);                   \
}                                                                                                  \
                                                                                                   \
VECTOR                                                                                             \
void triplane_fwd_##S(const T *feat, int64_t d, const int64_t *origin, const int64_t *size,        \
                      double cell, const T *pts, int64_t lo, int64_t hi, T *restrict out) {        \
    const T ce = (T)cell;                                                                          \
    corners_##S ring[RING];                                                                        \
    const int64_t rb = d * (int64_t)sizeof(T);                                                     \
    for (int64_t n = lo; n < lo + PF_AHEAD; n++)                                                   \
        plane_stage_##S(ring, n, hi, pts, ce, origin, size, (const char *)feat, rb, 0, 0);         \
    for (int64_t n = lo; n < hi; n++) {                                                            \
        plane_stage_##S(ring, n + PF_AHEAD, hi, pts, ce, origin, size, (const char *)feat, rb,     \
                        0, 0);                                                                     \
        const corners_##S *c = ring + n % RING;                                                    \
        T *o = out + d * n;                                                                        \
        for (int64_t k = 0; k < d; k++) o[k] = 0;                                                  \
        for (int q = 0; q < 12; q++) {                                                             \
            if (c->rows[q] < 0) continue;                                                          \
            const T *t = feat + d * c->rows[q];                                                    \
            const T wq = c->w[q];                                                                  \
            for (int64_t k = 0; k < d; k++) o[k] += wq * t[k];                                     \
        }                                                                                          \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
VECTOR                                                                                             \
void triplane_bwd_pts_##S(const T *feat, int64_t d, const int64_t *origin,                         \
                          const int64_t *size, double cell, const T *pts, int64_t lo,              \
                          int64_t hi, const T *grad, T *g_pts) {                                   \
    const T ce = (T)cell;                                                                          \
    corners_##S ring[RING];                                                                        \
    const int64_t rb = d * (int64_t)sizeof(T);                                                     \
    for (int64_t n = lo; n < lo + PF_AHEAD; n++)                                                   \
        plane_stage_##S(ring, n, hi, pts, ce, origin, size, (const char *)feat, rb, 1, 0);         \
    for (int64_t n = lo; n < hi; n++) {                                                            \
        plane_stage_##S(ring, n + PF_AHEAD, hi, pts, ce, origin, size, (const char *)feat, rb,     \
                        1, 0);                                                                     \
        const corners_##S *c = ring + n % RING;                                                    \
        const T *g = grad + d * n;                                                                 \
        T acc[3] = {0, 0, 0};                                                                      \
        for (int q = 0; q < 12; q++) {                                                             \
            if (c->rows[q] < 0) continue;                                                          \
            T s = dot_##S(g, feat + d * c->rows[q], d);                                            \
            acc[c->ax[2 * (q / 4)]] += s * c->dw[q][0];                                            \
            acc[c->ax[2 * (q / 4) + 1]] += s * c->dw[q][1];                                        \
        }                                                                                          \
        for (int a = 0; a < 3; a++) g_pts[3 * n + a] = acc[a] / ce;                                \
    }                                                                                              \
}                                                                                                  \
                                                                                                   \
VECTOR                                                                                             \
void triplane_bwd_table_##S(int64_t d, const int64_t *origin, const int64_t *size,                 \
                           double cell, const T *pts, int64_t m, const T *restrict grad,           \
                           int64_t k0, int64_t k1, T *restrict g_feat, const int64_t *idx) {       \
    const T ce = (T)cell;                                                                          \
    corners_##S ring[RING];                                                                        \
    const int64_t rb = d * (int64_t)sizeof(T);                                                     \
    for (int64_t i = 0; i < PF_AHEAD; i++)                                                         \
        plane_stage_##S(ring, i, m, pts, ce, origin, size, (const char *)g_feat, rb, 0, idx);      \
    for (int64_t i = 0; i < m; i++) {                                                              \
        plane_stage_##S(ring, i + PF_AHEAD, m, pts, ce, origin, size, (const char *)g_feat, rb,    \
                        0, idx);                                                                   \
        const corners_##S *c = ring + i % RING;                                                    \
        const T *g = grad + d * AT(idx, i);                                                        \
        for (int q = 0; q < 12; q++) {                                                             \
            if (c->rows[q] < 0) continue;                                                          \
            T *t = g_feat + d * c->rows[q];                                                        \
            const T wq = c->w[q];                                                                  \
            for (int64_t k = k0; k < k1; k++) t[k] += wq * g[k];                                   \
        }                                                                                          \
    }                                                                                              \
}

DEFINE_KERNELS(float, f)
DEFINE_KERNELS(double, d)


/* ------------------------------------------------------------------ key sets (integration)
 * Sorted int64 corner keys (spslam/keys.py: 21 bits per axis, k lowest). A cube dilation is
 * separable: along one axis it is the union of the 2r + 1 copies of the sorted set shifted by
 * d * step (step 1 for k, 2^21 for j, 2^42 for i), a merge of sorted lists, with no hashing or
 * sorting. The result is the same sorted unique set as the torch code's unique of all shifts. */

/* The union of in[0..n) + d * step for d in [lo, hi], sorted and unique, into out (room for
 * n * (hi - lo + 1)); returns its length, or -1 when a shift would leave an axis's 21-bit field
 * (field = (key >> shift_bits) & 0x1FFFFF must stay in [0, 2^21)). in is sorted and unique. */
int64_t keys_dilate_axis(const int64_t *in, int64_t n, int64_t lo, int64_t hi,
                         int64_t shift_bits, int64_t *out) {
    const int64_t step = (int64_t)1 << shift_bits, mask = ((int64_t)1 << BITS) - 1;
    const int64_t m = hi - lo + 1;
    if (m < 1 || m > 64) return -1;
    if (n == 0) return 0;
    for (int64_t q = 0; q < n; q++) {
        int64_t f = (in[q] >> shift_bits) & mask;
        if (f + lo < 0 || f + hi > mask) return -1;
    }
    int64_t pos[64];
    for (int64_t d = 0; d < m; d++) pos[d] = 0;
    int64_t count = 0, last = 0;
    for (;;) {
        int64_t best = INT64_MAX;
        int any = 0;
        for (int64_t d = 0; d < m; d++) {
            if (pos[d] < n) {
                int64_t v = in[pos[d]] + (d + lo) * step;
                if (!any || v < best) best = v;
                any = 1;
            }
        }
        if (!any) break;
        for (int64_t d = 0; d < m; d++)
            if (pos[d] < n && in[pos[d]] + (d + lo) * step == best) pos[d]++;
        if (count == 0 || best != last) out[count++] = best;
        last = best;
    }
    return count;
}

/* The keys of in[0..n) (sorted, unique) absent from sorted[0..m) (sorted), in order, into out;
 * returns their number. A galloping walk: O(n log(m / n)) for a small set in a large one. */
int64_t keys_missing(const int64_t *in, int64_t n, const int64_t *sorted, int64_t m,
                     int64_t *out) {
    int64_t j = 0, count = 0;
    for (int64_t q = 0; q < n; q++) {
        const int64_t key = in[q];
        if (j < m && sorted[j] < key) { /* gallop to a bound, then bisect */
            int64_t lo = j, step = 1, hi = j + 1;
            while (hi < m && sorted[hi] < key) { lo = hi; step <<= 1; hi = j + step; }
            if (hi > m) hi = m;
            lo++; /* sorted[lo - 1] < key */
            while (lo < hi) {
                int64_t mid = lo + (hi - lo) / 2;
                if (sorted[mid] < key) lo = mid + 1; else hi = mid;
            }
            j = lo;
        }
        if (j >= m || sorted[j] != key) out[count++] = key;
    }
    return count;
}


/* For every query q[i] the leftmost position in sorted[0..m) whose key is >= q[i] (m where none
 * is), what torch.searchsorted(sorted, q) gives, into pos. Queries in ascending order (the
 * volume's lookups: sorted key sets) gallop from the last position, O(n log(m / n)) and in
 * memory order; a query below its predecessor bisects the whole range. */
void keys_search(const int64_t *sorted, int64_t m, const int64_t *q, int64_t n, int64_t *pos) {
    int64_t j = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t key = q[i];
        int64_t lo, hi;
        if (i > 0 && key >= q[i - 1]) { /* sorted[j - 1] < q[i - 1] <= key: search [j, m] */
            lo = j;
            int64_t step = 1;
            hi = j;
            while (hi < m && sorted[hi] < key) { lo = hi + 1; hi = j + step; step <<= 1; }
            if (hi > m) hi = m;
        } else {
            lo = 0;
            hi = m;
        }
        while (lo < hi) { /* sorted[lo - 1] < key <= sorted[hi] (bounds as m, -inf) */
            int64_t mid = lo + (hi - lo) / 2;
            if (sorted[mid] < key) lo = mid + 1; else hi = mid;
        }
        pos[i] = j = lo;
    }
}

/* The sorted union of sorted[0..m) (their rows in rows[0..m)) and the new keys add[0..n)
 * (sorted, none of them in sorted; rows first_row, first_row + 1, ... in their given order),
 * into out_keys / out_rows (room for m + n): the volume's lookup index after an append. */
void keys_merge(const int64_t *sorted, const int64_t *rows, int64_t m, const int64_t *add,
                const int64_t *add_rows, int64_t n, int64_t *out_keys, int64_t *out_rows) {
    int64_t i = 0, j = 0, o = 0;
    while (i < m && j < n) {
        if (sorted[i] < add[j]) { out_keys[o] = sorted[i]; out_rows[o++] = rows[i++]; }
        else { out_keys[o] = add[j]; out_rows[o++] = add_rows[j++]; }
    }
    while (i < m) { out_keys[o] = sorted[i]; out_rows[o++] = rows[i++]; }
    while (j < n) { out_keys[o] = add[j]; out_rows[o++] = add_rows[j++]; }
}


static inline double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* the fused renderer and loss (render.inc), once per scalar type */
#define FN__(a, b) a##_##b
#define FN_(a, b) FN__(a, b)
#define FN(name) FN_(name, SUF)
#define T float
#define SUF f
#include "render.inc"
#undef T
#undef SUF
#define T double
#define SUF d
#include "render.inc"
#undef T
#undef SUF
