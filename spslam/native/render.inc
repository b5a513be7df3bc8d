/* The fused ray renderer and loss (see spslam/native/__init__.py, render_loss), included by
 * kernels.c once per scalar type: T is the type, FN(name) its suffixed name (name_f, name_d).
 *
 * Per ray, in the order of spslam.render.render_rays and spslam.losses.total_loss: the samples'
 * voxel search, trilinear embedding and geometry MLP (tanh; t = 1 outside the allocated voxels),
 * the bell weights cut after the first surface crossing and normalised, the colour of the
 * samples above the weight threshold (tri-plane sum, colour MLP, sigmoid), the rendered colour
 * and depth, the four loss terms; then, when asked, the loss's gradient w.r.t. the ray origin
 * and direction by the chain rule through the same quantities (the decoders and tables are
 * constants here). Every ray is independent and its sums run in sample order, so any split of
 * the rays over threads gives the same bits. seconds[0], seconds[1] receive the time spent in
 * the forward and the backward part.
 *
 * For mapping (the field optimised too), with p_out not NULL: every sample's point, voxel and
 * colour flag (p_out, vpos_out, kept_out; N x S), the gradient of the interpolated embedding of
 * the samples inside the map (g_emb, N x S x E) and of the summed tri-plane feature of the
 * coloured ones (g_feat, N x S x C), for the tables' scatter after the call, and the decoders'
 * weight gradients added into g_dec (one row per block of `chunk` rays: geometry then colour
 * decoder, pack_mlp layout): the caller splits the rays at block boundaries and sums the rows
 * in order, so the sums do not depend on the split either.
 */

#define MAX_LAYERS 8

/* out[0:width] = sum over j in order of coef[j] * rows[j * width : (j + 1) * width]: the
 * product of a vector and a row-major matrix, vectorised over the width (accumulators in
 * registers at the decoders' default width, 32) */
CLONED
static void FN(vec_mat)(const T *restrict coef, const T *restrict rows, int64_t n,
                        int64_t width, T *restrict out) {
    if (width == 32) {
        T acc[32];
        for (int k = 0; k < 32; k++) acc[k] = 0;
        for (int64_t j = 0; j < n; j++) {
            const T cj = coef[j], *restrict row = rows + 32 * j;
            for (int k = 0; k < 32; k++) acc[k] += cj * row[k];
        }
        for (int k = 0; k < 32; k++) out[k] = acc[k];
        return;
    }
    for (int64_t k = 0; k < width; k++) out[k] = 0;
    for (int64_t j = 0; j < n; j++) {
        const T cj = coef[j], *restrict row = rows + width * j;
        for (int64_t k = 0; k < width; k++) out[k] += cj * row[k];
    }
}

/* gW (rows x cols, then the bias, rows) += g (rows) outer x (cols), and the bias += g: a layer's
 * weight and bias gradient */
CLONED
static void FN(outer_add)(const T *restrict g, int64_t rows, const T *restrict x, int64_t cols,
                          T *restrict gW) {
    T *restrict gb = gW + rows * cols;
    for (int64_t j = 0; j < rows; j++) {
        const T gj = g[j];
        T *restrict row = gW + j * cols;
        for (int64_t i = 0; i < cols; i++) row[i] += gj * x[i];
        gb[j] += gj;
    }
}

/* vec_mat of two coefficient vectors at once (c1, o1 NULL: just the first): each row is read
 * once for both, and each output's sum runs in the same order as vec_mat's */
CLONED
static void FN(vec_mat2)(const T *restrict c0, const T *restrict c1, const T *restrict rows,
                         int64_t n, int64_t width, T *restrict o0, T *restrict o1) {
    if (!c1) {
        FN(vec_mat)(c0, rows, n, width, o0);
        return;
    }
    if (width == 32) {
        T a0[32], a1[32];
        for (int k = 0; k < 32; k++) a0[k] = a1[k] = 0;
        for (int64_t j = 0; j < n; j++) {
            const T x0 = c0[j], x1 = c1[j], *restrict row = rows + 32 * j;
            for (int k = 0; k < 32; k++) {
                a0[k] += x0 * row[k];
                a1[k] += x1 * row[k];
            }
        }
        for (int k = 0; k < 32; k++) {
            o0[k] = a0[k];
            o1[k] = a1[k];
        }
        return;
    }
    for (int64_t k = 0; k < width; k++) o0[k] = o1[k] = 0;
    for (int64_t j = 0; j < n; j++) {
        const T x0 = c0[j], x1 = c1[j], *restrict row = rows + width * j;
        for (int64_t k = 0; k < width; k++) {
            o0[k] += x0 * row[k];
            o1[k] += x1 * row[k];
        }
    }
}

/* outer_add of two samples (g1 NULL: one), the first's terms added first into every element */
CLONED
static void FN(outer_add2)(const T *restrict g0, const T *restrict g1, int64_t rows,
                           const T *restrict x0, const T *restrict x1, int64_t cols,
                           T *restrict gW) {
    if (!g1) {
        FN(outer_add)(g0, rows, x0, cols, gW);
        return;
    }
    T *restrict gb = gW + rows * cols;
    for (int64_t j = 0; j < rows; j++) {
        const T a = g0[j], b = g1[j];
        T *restrict row = gW + j * cols;
        for (int64_t i = 0; i < cols; i++) {
            row[i] += a * x0[i];
            row[i] += b * x1[i];
        }
        gb[j] += a;
        gb[j] += b;
    }
}

/* o += b, then the ReLU where relu */
static inline void FN(bias_relu)(T *restrict o, const T *restrict b, int64_t n, int relu) {
    for (int64_t j = 0; j < n; j++) o[j] += b[j];
    if (relu)
        for (int64_t j = 0; j < n; j++) o[j] = o[j] < (T)0 ? (T)0 : o[j];
}

/* g zeroed where the ReLU's output a is not positive */
static inline void FN(relu_mask)(T *restrict g, const T *restrict a, int64_t n) {
    for (int64_t j = 0; j < n; j++) g[j] = a[j] > (T)0 ? g[j] : (T)0;
}

/* a Linear+ReLU stack (spslam.field.mlp) on two inputs x0, x1 (x1 NULL: one): w packs, layer
 * by layer, W_k transposed (n_in x n_out, row-major) then b_k (pack_mlp(..., transposed=True));
 * acts (layers x hid) receive the hidden activations, out the outputs */
static void FN(mlp_fwd2)(const T *w, int64_t n_in, int64_t hid, int64_t layers, int64_t n_out,
                         const T *x0, const T *x1, T *acts0, T *acts1, T *out0, T *out1) {
    const T *W = w, *in0 = x0, *in1 = x1;
    int64_t din = n_in;
    for (int64_t k = 0; k <= layers; k++) {
        const int64_t dout = k == layers ? n_out : hid;
        const T *b = W + dout * din;
        T *o0 = k == layers ? out0 : acts0 + k * hid;
        T *o1 = x1 ? (k == layers ? out1 : acts1 + k * hid) : 0;
        FN(vec_mat2)(in0, in1, W, din, dout, o0, o1);
        FN(bias_relu)(o0, b, dout, k < layers);
        if (o1) FN(bias_relu)(o1, b, dout, k < layers);
        W = b + dout;
        in0 = o0;
        in1 = o1;
        din = dout;
    }
}

/* gradients g_in0, g_in1 (n_in) of the MLP's inputs from those of its outputs g0, g1 (n_out;
 * g1 NULL: one sample), with w packed as pack_mlp (W_k row-major, n_out x n_in); buf holds
 * 4 x hid scalars. With gw (w's layout), also adds the weights' and biases' gradient, the
 * inputs x and hidden activations acts being the forward pass's. */
static void FN(mlp_bwd2)(const T *w, int64_t n_in, int64_t hid, int64_t layers, int64_t n_out,
                         const T *x0, const T *x1, const T *acts0, const T *acts1,
                         const T *g0, const T *g1, T *g_in0, T *g_in1, T *buf, T *gw) {
    int64_t off[MAX_LAYERS + 2], o = 0;
    for (int64_t k = 0; k <= layers; k++) {
        int64_t din = k == 0 ? n_in : hid, dout = k == layers ? n_out : hid;
        off[k] = o;
        o += dout * din + dout;
    }
    /* g0, g1: the gradient of layer k's output, before its ReLU */
    for (int64_t k = layers; k >= 0; k--) {
        int64_t din = k == 0 ? n_in : hid, dout = k == layers ? n_out : hid;
        if (gw)
            FN(outer_add2)(g0, g1, dout, k == 0 ? x0 : acts0 + (k - 1) * hid,
                           g1 ? (k == 0 ? x1 : acts1 + (k - 1) * hid) : 0, din, gw + off[k]);
        T *r0 = k == 0 ? g_in0 : buf + (k & 1) * 2 * hid;
        T *r1 = g1 ? (k == 0 ? g_in1 : buf + (k & 1) * 2 * hid + hid) : 0;
        FN(vec_mat2)(g0, g1, w + off[k], dout, din, r0, r1);
        if (k > 0) {
            FN(relu_mask)(r0, acts0 + (k - 1) * hid, din);
            if (r1) FN(relu_mask)(r1, acts1 + (k - 1) * hid, din);
        }
        g0 = r0;
        g1 = r1;
    }
}

/* the number of weights and biases of a Linear stack */
static inline int64_t FN(mlp_size)(int64_t n_in, int64_t hid, int64_t layers, int64_t n_out) {
    int64_t n = 0;
    for (int64_t k = 0; k <= layers; k++) {
        int64_t din = k == 0 ? n_in : hid, dout = k == layers ? n_out : hid;
        n += dout * din + dout;
    }
    return n;
}

static inline T FN(sigmoid)(T x) {
    return x >= 0 ? (T)1 / ((T)1 + exp(-x)) : exp(x) / ((T)1 + exp(x));
}

/* sigmoid(u) and sigmoid(-u) from one exponential */
static inline void FN(sigmoid_pair)(T u, T *pos, T *neg) {
    T ex = exp(-fabs(u)), big = (T)1 / ((T)1 + ex), small = ex / ((T)1 + ex);
    *pos = u >= 0 ? big : small;
    *neg = u >= 0 ? small : big;
}

/* the sample points p (ns x 3) of one ray and their voxels vpos (ns), the corner lists of the
 * voxels prefetched */
static inline void FN(search_ray)(const T *o, const T *d, const T *z, int64_t ns, T vs, T lim,
                                  const int64_t *blocks, const int64_t *block_rows,
                                  int64_t nblocks, const int32_t *slots,
                                  const int64_t *vox_rows, T *p, int64_t *vpos) {
    int64_t last_key = -1, last_pos = -1;
    for (int64_t i = 0; i < ns; i++) {
        T *pi = p + 3 * i;
        for (int a = 0; a < 3; a++) pi[a] = o[a] + z[i] * d[a];
        vpos[i] = FN(find_one)(pi, vs, lim, blocks, block_rows, nblocks, slots, &last_key,
                               &last_pos);
        if (vpos[i] >= 0) __builtin_prefetch(vox_rows + 8 * vpos[i]);
    }
}

/* prefetch the embedding rows of one ray's samples */
static inline void FN(fetch_rows)(const int64_t *vpos, int64_t ns, const int64_t *vox_rows,
                                  const T *emb, int64_t e) {
    for (int64_t i = 0; i < ns; i++) {
        if (vpos[i] < 0) continue;
        const int64_t *rows = vox_rows + 8 * vpos[i];
        for (int q = 0; q < 8; q++) __builtin_prefetch(emb + e * rows[q]);
    }
}

/* prm: truncation, colour weight threshold, loss weights rgb, depth, sdf, free space, and the
 * factor of every ray's loss (1 / rays for a mean). loss[r] receives ray r's weighted loss;
 * g_orig, g_dir (r x 3), when not NULL, its gradient. */
void FN(render_loss)(const T *orig, const T *dirs, const T *zs, const T *dgt, const T *cgt,
                     int64_t ns, const T *emb, int64_t e, const int64_t *vox_rows,
                     const int64_t *blocks, const int64_t *block_rows, int64_t nblocks,
                     const int32_t *slots, double voxel_size, const T *gw, const T *cw,
                     const T *gwt, const T *cwt,
                     int64_t layers, int64_t hid, const T *feat, int64_t c,
                     const int64_t *origin, const int64_t *size, double cell, const double *prm,
                     int64_t lo, int64_t hi, T *loss, T *g_orig, T *g_dir, double *seconds,
                     T *p_out, int64_t *vpos_out, int8_t *kept_out, T *g_emb, T *g_feat,
                     T *g_dec, int64_t chunk) {
    const T vs = (T)voxel_size, lim = (T)(COORD_LIMIT - 2), ce = (T)cell;
    const T tr = (T)prm[0], cmin = (T)prm[1], l_rgb = (T)prm[2], l_d = (T)prm[3];
    const T l_s = (T)prm[4], l_f = (T)prm[5], fac = (T)prm[6];
    const int64_t la = layers * hid, wide = (e > c ? e : c) > hid ? (e > c ? e : c) : hid;
    /* per sample: 18 scalars, the hidden activations of both decoders, their inputs and the
     * inputs' gradients; then the decoders' backward buffer */
    T *mem = (T *)malloc(sizeof(T) * (size_t)(ns * (18 + 2 * la + 2 * (e + c)) + 4 * wide));
    int64_t *list = (int64_t *)malloc(sizeof(int64_t) * (size_t)(ns + 1));
    int64_t *vring = (int64_t *)malloc(sizeof(int64_t) * (size_t)(3 * ns));
    T *pring = (T *)malloc(sizeof(T) * (size_t)(9 * ns));
    if (!mem || !vring || !pring || !list) { /* no memory: NaN losses, which the caller reports */
        for (int64_t r = lo; r < hi; r++) loss[r] = (T)NAN;
        free(mem);
        free(vring);
        free(pring);
        free(list);
        return;
    }
    T *t = mem, *wr = t + ns, *wn = wr + ns, *keep = wn + ns, *kept = keep + ns;
    T *gt = kept + ns, *ga = gt + ns, *ca = ga + ns * la, *col = ca + ns * la;
    T *gcol = col + 3 * ns, *sp = gcol + 3 * ns, *sn = sp + ns;
    T *xe = sn + ns, *xc = xe + ns * e; /* decoder inputs */
    T *gxe = xc + ns * c, *gxc = gxe + ns * e; /* and their gradients */
    T *a1s = gxc + ns * c, *o3s = a1s + ns; /* decoder outputs */
    T *buf = o3s + 3 * ns;                  /* 4 x hid */
    const int64_t n_geo = FN(mlp_size)(e, hid, layers, 1);
    /* three rays in flight: the voxel search of ray r + 2 (its voxels' corner lists
     * prefetched), the corner rows of ray r + 1 prefetched, ray r computed */
#define SEARCH(q) FN(search_ray)(orig + 3 * (q), dirs + 3 * (q), zs + ns * (q), ns, vs, lim,    \
                                 blocks, block_rows, nblocks, slots, vox_rows,                   \
                                 pring + 3 * ns * ((q) % 3), vring + ns * ((q) % 3))
#define FETCH(q) FN(fetch_rows)(vring + ns * ((q) % 3), ns, vox_rows, emb, e)
    if (lo < hi) SEARCH(lo);
    if (lo + 1 < hi) SEARCH(lo + 1);
    if (lo < hi) FETCH(lo);
    double t_fwd = 0, t_bwd = 0, t_mark = now_seconds();
    for (int64_t r = lo; r < hi; r++) {
        if (r + 2 < hi) SEARCH(r + 2);
        if (r + 1 < hi) FETCH(r + 1);
        const T *z = zs + ns * r, D = dgt[r], *p = pring + 3 * ns * (r % 3);
        const int64_t *vpos = vring + ns * (r % 3);
        int64_t m = 0; /* the samples inside the map, in order (list) */
        for (int64_t i = 0; i < ns; i++) {
            t[i] = (T)1;
            if (vpos[i] < 0) continue;
            T w8[8];
            FN(trilinear)(p + 3 * i, vs, w8, 0);
            const int64_t *rows = vox_rows + 8 * vpos[i];
            T *x = xe + i * e;
            for (int64_t k = 0; k < e; k++) x[k] = 0;
            for (int q = 0; q < 8; q++) {
                const T *row = emb + e * rows[q];
                for (int64_t k = 0; k < e; k++) x[k] += w8[q] * row[k];
            }
            list[m++] = i;
        }
        for (int64_t q = 0; q < m; q += 2) { /* the decoder, two samples at a time */
            const int64_t i = list[q], j = q + 1 < m ? list[q + 1] : -1;
            FN(mlp_fwd2)(gwt, e, hid, layers, 1, xe + i * e, j < 0 ? 0 : xe + j * e,
                         ga + i * la, j < 0 ? 0 : ga + j * la, a1s + i, j < 0 ? 0 : a1s + j);
            t[i] = tanh(a1s[i]);
            if (j >= 0) t[j] = tanh(a1s[j]);
        }
        /* bell weights, cut after the first crossing, normalised */
        int64_t first = -1;
        for (int64_t i = 0; i + 1 < ns && first < 0; i++)
            if (t[i] * t[i + 1] < (T)0) first = i;
        T wsum = 0;
        for (int64_t i = 0; i < ns; i++) {
            FN(sigmoid_pair)(t[i] / tr, sp + i, sn + i);
            keep[i] = (first < 0 || z[i] < z[first] + tr) ? (T)1 : (T)0;
            wr[i] = sp[i] * sn[i] * keep[i];
            wsum += wr[i];
        }
        T wn_sum = 0, wk_sum = 0, sc[3] = {0, 0, 0}, dh = 0;
        for (int64_t i = 0; i < ns; i++) {
            wn[i] = wr[i] / (wsum + (T)1e-8);
            kept[i] = wn[i] > cmin ? (T)1 : (T)0;
            wn_sum += wn[i];
            dh += wn[i] * z[i];
            if (kept[i] == (T)0) continue;
            int64_t prow[12];
            T pw[12];
            FN(plane_corners)(p + 3 * i, ce, origin, size, prow, pw, 0, 0);
            for (int q = 0; q < 12; q++)
                for (int64_t k = 0; prow[q] >= 0 && k < c; k += 64 / (int64_t)sizeof(T))
                    __builtin_prefetch(feat + c * prow[q] + k);
        }
        int64_t mk = 0; /* the samples that weigh, in order (list) */
        for (int64_t i = 0; i < ns; i++) {
            if (kept[i] == (T)0) continue;
            int64_t prow[12];
            T pw[12];
            FN(plane_corners)(p + 3 * i, ce, origin, size, prow, pw, 0, 0);
            T *x = xc + i * c;
            for (int64_t k = 0; k < c; k++) x[k] = 0;
            for (int q = 0; q < 12; q++) {
                if (prow[q] < 0) continue;
                const T *row = feat + c * prow[q];
                for (int64_t k = 0; k < c; k++) x[k] += pw[q] * row[k];
            }
            list[mk++] = i;
        }
        for (int64_t q = 0; q < mk; q += 2) { /* their colour, two at a time */
            const int64_t i = list[q], j = q + 1 < mk ? list[q + 1] : -1;
            FN(mlp_fwd2)(cwt, c, hid, layers, 3, xc + i * c, j < 0 ? 0 : xc + j * c,
                         ca + i * la, j < 0 ? 0 : ca + j * la, o3s + 3 * i,
                         j < 0 ? 0 : o3s + 3 * j);
        }
        for (int64_t q = 0; q < mk; q++) {
            const int64_t i = list[q];
            wk_sum += wn[i];
            for (int a = 0; a < 3; a++) {
                col[3 * i + a] = FN(sigmoid)(o3s[3 * i + a]);
                sc[a] += wn[i] * col[3 * i + a];
            }
        }
        const T scale = wn_sum / (wk_sum + (T)1e-12);
        /* losses */
        T ec[3], ergb = 0, ed = dh - D, s_sdf = 0, s_fs = 0;
        int64_t m_sdf = 0, m_fs = 0;
        for (int a = 0; a < 3; a++) {
            ec[a] = sc[a] * scale - cgt[3 * r + a];
            ergb += ec[a] * ec[a];
        }
        for (int64_t i = 0; i < ns; i++) {
            if (fabs(z[i] - D) < tr) {
                T v = t[i] * tr - (D - z[i]);
                s_sdf += v * v;
                m_sdf++;
            }
            if (z[i] < D - tr) {
                s_fs += (t[i] - (T)1) * (t[i] - (T)1);
                m_fs++;
            }
        }
        const T n_sdf = m_sdf > 0 ? (T)m_sdf : (T)1, n_fs = m_fs > 0 ? (T)m_fs : (T)1;
        loss[r] = (l_rgb * ergb / (T)3 + l_d * ed * ed + l_s * s_sdf / n_sdf + l_f * s_fs / n_fs)
                  * fac;
        if (!g_orig) continue;
        double t_mid = now_seconds();
        t_fwd += t_mid - t_mark;
        t_mark = t_mid;
        /* backward: rendered colour and depth -> normalised weights -> raw weights -> t */
        T gC[3], gsc = 0, wdot = 0;
        const T gD = (T)2 * l_d * ed * fac, inv_k = (T)1 / (wk_sum + (T)1e-12);
        for (int a = 0; a < 3; a++) {
            gC[a] = (T)2 * l_rgb / (T)3 * ec[a] * fac;
            gsc += gC[a] * sc[a];
        }
        for (int64_t i = 0; i < ns; i++) { /* d loss / d wn_i, kept in gt for now */
            T g = gD * z[i] + gsc * inv_k;
            if (kept[i] != (T)0) {
                g += scale * (gC[0] * col[3 * i] + gC[1] * col[3 * i + 1] + gC[2] * col[3 * i + 2]);
                g -= gsc * wn_sum * inv_k * inv_k;
                for (int a = 0; a < 3; a++) gcol[3 * i + a] = gC[a] * wn[i] * scale;
            }
            gt[i] = g;
            wdot += g * wn[i];
        }
        for (int64_t i = 0; i < ns; i++) {
            const T s1 = sp[i], s2 = sn[i];
            T gwr = (gt[i] - wdot) / (wsum + (T)1e-8);
            T g = gwr * keep[i] * s1 * s2 * (s2 - s1) / tr;
            if (fabs(z[i] - D) < tr)
                g += (T)2 * l_s / n_sdf * (t[i] * tr - (D - z[i])) * tr * fac;
            if (z[i] < D - tr)
                g += (T)2 * l_f / n_fs * (t[i] - (T)1) * fac;
            gt[i] = g;
        }
        /* t and colour -> sample points -> the ray */
        T go[3] = {0, 0, 0}, gd[3] = {0, 0, 0};
        T *gdec = g_dec ? g_dec + (r / chunk) * (n_geo + FN(mlp_size)(c, hid, layers, 3)) : 0;
        if (p_out)
            for (int64_t i = 0; i < ns; i++) {
                for (int a = 0; a < 3; a++) p_out[3 * (r * ns + i) + a] = p[3 * i + a];
                vpos_out[r * ns + i] = vpos[i];
                kept_out[r * ns + i] = kept[i] != (T)0;
            }
        /* the decoders backward, two samples at a time: the gradients of their inputs */
        T *gdc = gdec ? gdec + n_geo : 0;
        m = 0;
        for (int64_t i = 0; i < ns; i++)
            if (vpos[i] >= 0) {
                gt[i] *= (T)1 - t[i] * t[i]; /* through the tanh */
                list[m++] = i;
            }
        for (int64_t q = 0; q < m; q += 2) {
            const int64_t i = list[q], j = q + 1 < m ? list[q + 1] : -1;
            FN(mlp_bwd2)(gw, e, hid, layers, 1, xe + i * e, j < 0 ? 0 : xe + j * e, ga + i * la,
                         j < 0 ? 0 : ga + j * la, gt + i, j < 0 ? 0 : gt + j, gxe + i * e,
                         j < 0 ? 0 : gxe + j * e, buf, gdec);
        }
        mk = 0;
        for (int64_t i = 0; i < ns; i++)
            if (kept[i] != (T)0) {
                for (int a = 0; a < 3; a++) { /* through the sigmoid */
                    T cv = col[3 * i + a];
                    gcol[3 * i + a] *= cv * ((T)1 - cv);
                }
                list[mk++] = i;
            }
        for (int64_t q = 0; q < mk; q += 2) {
            const int64_t i = list[q], j = q + 1 < mk ? list[q + 1] : -1;
            FN(mlp_bwd2)(cw, c, hid, layers, 3, xc + i * c, j < 0 ? 0 : xc + j * c, ca + i * la,
                         j < 0 ? 0 : ca + j * la, gcol + 3 * i, j < 0 ? 0 : gcol + 3 * j,
                         gxc + i * c, j < 0 ? 0 : gxc + j * c, buf, gdc);
        }
        for (int64_t i = 0; i < ns; i++) {
            T gp[3] = {0, 0, 0};
            const T *pi = p + 3 * i;
            if (vpos[i] >= 0) {
                T w8[8], dw[8][3], acc[3] = {0, 0, 0};
                const T *gx = gxe + i * e;
                if (g_emb)
                    for (int64_t k = 0; k < e; k++) g_emb[(r * ns + i) * e + k] = gx[k];
                FN(trilinear)(pi, vs, w8, dw);
                const int64_t *rows = vox_rows + 8 * vpos[i];
                for (int q = 0; q < 8; q++) {
                    T s = FN(dot)(gx, emb + e * rows[q], e);
                    for (int a = 0; a < 3; a++) acc[a] += s * dw[q][a];
                }
                for (int a = 0; a < 3; a++) gp[a] += acc[a] / vs;
            }
            if (kept[i] != (T)0) {
                int64_t prow[12];
                T pw[12], pdw[12][2], acc[3] = {0, 0, 0};
                int ax[6];
                const T *gx = gxc + i * c;
                if (g_feat)
                    for (int64_t k = 0; k < c; k++) g_feat[(r * ns + i) * c + k] = gx[k];
                FN(plane_corners)(pi, ce, origin, size, prow, pw, pdw, ax);
                for (int q = 0; q < 12; q++) {
                    if (prow[q] < 0) continue;
                    T s = FN(dot)(gx, feat + c * prow[q], c);
                    acc[ax[2 * (q / 4)]] += s * pdw[q][0];
                    acc[ax[2 * (q / 4) + 1]] += s * pdw[q][1];
                }
                for (int a = 0; a < 3; a++) gp[a] += acc[a] / ce;
            }
            for (int a = 0; a < 3; a++) {
                go[a] += gp[a];
                gd[a] += z[i] * gp[a];
            }
        }
        for (int a = 0; a < 3; a++) {
            g_orig[3 * r + a] = go[a];
            g_dir[3 * r + a] = gd[a];
        }
        t_mid = now_seconds();
        t_bwd += t_mid - t_mark;
        t_mark = t_mid;
    }
    seconds[0] = t_fwd + (now_seconds() - t_mark); /* a forward-only call: all of it */
    seconds[1] = t_bwd;
#undef SEARCH
#undef FETCH
    free(mem);
    free(vring);
    free(pring);
    free(list);
}
