/* The sub-voxel likelihood's energy and its gradient in one pass over the lattice.
 *
 * Reads the decoder's (B, R, R, R) logits, interpolates them trilinearly onto the lattice
 * `factor` times finer (cell centres, align_corners=False: what stages/guidance/upsample.py
 * computes) one lattice row at a time, and without storing the lattice (only the logits
 * interpolated along the last axis, `xk`, R * R rows of the lattice's length per object):
 *   free[b]  = sum_c free_count[b, c] * softplus(L[b, c])                 (dense counts)
 *   occ[b]   = sum_k hit_count[b, k] * softplus(-L[b, hit_voxel[b, k]])   (hit lists)
 *   grad[b]  = d(w_occ[b] * occ[b] + w_free[b] * free[b]) / d logits[b]    (B, R, R, R)
 * The gradient is the adjoint of the interpolation applied to w_free * free_count * sigmoid(L)
 * (+ w_occ * hit_count * (sigmoid(L) - 1) at the hits), accumulated row by row into one
 * (R, R) plane per lattice plane (`planes`), which a second pass sums into the coarse planes;
 * the hits are gathered in blocks so that their softplus and sigmoid run as one vector loop.
 * Every sum runs in a fixed order, so the results do not depend on the number of threads.
 * Built by stages/guidance/lattice_kernel.py; tests/guidance/test_lattice_kernel.py checks it
 * against the PyTorch path.
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef OBSGUIDE_LIBMVEC
/* glibc's vector math (libmvec) for the loop over a lattice row, without -ffast-math */
float expf(float) __attribute__((simd("notinbranch")));
float log1pf(float) __attribute__((simd("notinbranch")));
#endif

typedef struct {
    int *lo, *hi;   /* coarse cells a lattice index reads along one axis */
    float *w;       /* weight of hi (lo gets 1 - w) */
} AxisTable;

static int axis_table(int r, int factor, AxisTable *t) {
    int n = r * factor;
    t->lo = malloc(sizeof(int) * n);
    t->hi = malloc(sizeof(int) * n);
    t->w = malloc(sizeof(float) * n);
    if (!t->lo || !t->hi || !t->w) return -1;
    for (int f = 0; f < n; ++f) {
        int i = f / factor;
        double offset = (f % factor + 0.5) / factor - 0.5;
        int neighbour = offset < 0 ? (i > 0 ? i - 1 : i) : (i < r - 1 ? i + 1 : i);
        t->lo[f] = i;
        t->hi[f] = neighbour;
        t->w[f] = (float)fabs(offset);
    }
    return 0;
}

static void free_table(AxisTable *t) {
    free(t->lo);
    free(t->hi);
    free(t->w);
}

/* Linear interpolation of a coarse row (R) onto the lattice row (factor * R), phase by phase:
 * lattice cell factor * k + a reads coarse cell k and its neighbour k - 1 (phases before the
 * cell's centre) or k + 1 (after it), the neighbour clamped at the ends. */
static void interpolate_row(const float *row, int r, int factor, const AxisTable *t, float *out) {
    for (int a = 0; a < factor; ++a) {
        float w = t->w[a];
        if ((a + 0.5) / factor < 0.5) {
            out[a] = row[0];
            for (int k = 1; k < r; ++k) out[k * factor + a] = row[k] + w * (row[k - 1] - row[k]);
        } else {
            for (int k = 0; k < r - 1; ++k) out[k * factor + a] = row[k] + w * (row[k + 1] - row[k]);
            out[(r - 1) * factor + a] = row[r - 1];
        }
    }
}

/* The transpose of interpolate_row: crow (R) = sum over the lattice row's cells of their weights
 * times g (factor * R). */
static void adjoint_row(const float *g, int r, int factor, const AxisTable *t, float *crow) {
    memset(crow, 0, sizeof(float) * r);
    for (int a = 0; a < factor; ++a) {
        float w = t->w[a];
        for (int k = 0; k < r; ++k) crow[k] += (1.0f - w) * g[k * factor + a];
        if ((a + 0.5) / factor < 0.5) {
            crow[0] += w * g[a];
            for (int k = 1; k < r; ++k) crow[k - 1] += w * g[k * factor + a];
        } else {
            for (int k = 0; k < r - 1; ++k) crow[k + 1] += w * g[k * factor + a];
            crow[r - 1] += w * g[(r - 1) * factor + a];
        }
    }
}

/* One lattice plane I of object b from its logits interpolated along the last axis (xk, R * R
 * rows of n): its free-term sum, and the adjoint of its rows along the last two axes into plane
 * (R, R). tmp is scratch of R * n floats, g of n. */
static double lattice_plane(const float *xk, const float *free_count, float w_free, int r, int n, int I,
                            const AxisTable *t, float *plane, float *tmp, float *g) {
    double total = 0.0;
    memset(tmp, 0, sizeof(float) * r * n);
    float wi = t->w[I];
    for (int J = 0; J < n; ++J) {
        const float *a00 = xk + ((long)t->lo[I] * r + t->lo[J]) * n, *a01 = xk + ((long)t->lo[I] * r + t->hi[J]) * n;
        const float *a10 = xk + ((long)t->hi[I] * r + t->lo[J]) * n, *a11 = xk + ((long)t->hi[I] * r + t->hi[J]) * n;
        float wj = t->w[J];
        const float *fc = free_count + ((long)I * n + J) * n;
        float part = 0.0f;
        #pragma omp simd reduction(+:part)
        for (int K = 0; K < n; ++K) {
            float near = a00[K] + wj * (a01[K] - a00[K]), far = a10[K] + wj * (a11[K] - a10[K]);
            float l = near + wi * (far - near), e = expf(-fabsf(l)), inv = 1.0f / (1.0f + e);
            part += fc[K] * ((l > 0.0f ? l : 0.0f) + log1pf(e));
            g[K] = w_free * fc[K] * (l >= 0.0f ? inv : e * inv);
        }
        total += part;
        float *t0 = tmp + (long)t->lo[J] * n, *t1 = tmp + (long)t->hi[J] * n;
        for (int K = 0; K < n; ++K) t0[K] += (1.0f - wj) * g[K];
        for (int K = 0; K < n; ++K) t1[K] += wj * g[K];
    }
    for (int c = 0; c < r; ++c) adjoint_row(tmp + (long)c * n, r, n / r, t, plane + (long)c * r);
    return total;
}

/* The coarse plane i of one object: the lattice planes' adjoints weighted along the first axis. */
static void coarse_plane(const float *planes, int r, int n, int i, const AxisTable *t, float *out) {
    long size = (long)r * r;
    memset(out, 0, sizeof(float) * size);
    for (int I = 0; I < n; ++I) {
        float coef = (t->lo[I] == i ? 1.0f - t->w[I] : 0.0f) + (t->hi[I] == i ? t->w[I] : 0.0f);
        if (coef == 0.0f) continue;
        const float *p = planes + I * size;
        for (long c = 0; c < size; ++c) out[c] += coef * p[c];
    }
}

#define HIT_BLOCK 64

/* The 8 coarse cells a lattice cell c (flat index in n^3) reads and their trilinear weights;
 * returns its interpolated logit. */
static float hit_corners(const float *x, int64_t c, int r, int n, const AxisTable *t, long *corner, float *weight) {
    int64_t nn = (int64_t)n * n, rest = c % nn;
    int i = (int)(c / nn), j = (int)(rest / n), k = (int)(rest % n);
    long rr = (long)r * r, ilo = t->lo[i] * rr, ihi = t->hi[i] * rr, jlo = t->lo[j] * r, jhi = t->hi[j] * r;
    long klo = t->lo[k], khi = t->hi[k];
    float wi = t->w[i], wj = t->w[j], wk = t->w[k], a0 = 1.0f - wi, b0 = 1.0f - wj, c0 = 1.0f - wk;
    corner[0] = ilo + jlo + klo; corner[1] = ilo + jlo + khi; corner[2] = ilo + jhi + klo; corner[3] = ilo + jhi + khi;
    corner[4] = ihi + jlo + klo; corner[5] = ihi + jlo + khi; corner[6] = ihi + jhi + klo; corner[7] = ihi + jhi + khi;
    weight[0] = a0 * b0 * c0; weight[1] = a0 * b0 * wk; weight[2] = a0 * wj * c0; weight[3] = a0 * wj * wk;
    weight[4] = wi * b0 * c0; weight[5] = wi * b0 * wk; weight[6] = wi * wj * c0; weight[7] = wi * wj * wk;
    float l = 0.0f;
    for (int p = 0; p < 8; ++p) l += weight[p] * x[corner[p]];
    return l;
}

/* The occupancy term of one object's hit list, its gradient added into grad (R^3): blocks of
 * hits, each gathered (hit_corners), then its softplus and sigmoid in one vector loop, then
 * scattered. Count-0 entries (the list's padding) add nothing, whatever their logit. */
static double hit_terms(const float *x, const int64_t *hit_voxel, const float *hit_count, int k, float w_occ,
                        int r, int n, const AxisTable *t, float *grad) {
    double total = 0.0;
    long corner[HIT_BLOCK][8];
    float weight[HIT_BLOCK][8], l[HIT_BLOCK], sp[HIT_BLOCK], gs[HIT_BLOCK];
    while (k > 0 && hit_count[k - 1] == 0.0f) --k;
    for (int start = 0; start < k; start += HIT_BLOCK) {
        int m = k - start < HIT_BLOCK ? k - start : HIT_BLOCK;
        const float *cnt = hit_count + start;
        for (int q = 0; q < m; ++q) l[q] = hit_corners(x, hit_voxel[start + q], r, n, t, corner[q], weight[q]);
        #pragma omp simd
        for (int q = 0; q < m; ++q) {
            float v = l[q], e = expf(-fabsf(v)), inv = 1.0f / (1.0f + e);
            sp[q] = (v < 0.0f ? -v : 0.0f) + log1pf(e);
            gs[q] = w_occ * cnt[q] * ((v >= 0.0f ? inv : e * inv) - 1.0f);
        }
        for (int q = 0; q < m; ++q) {
            if (cnt[q] == 0.0f) continue;
            total += cnt[q] * sp[q];
            for (int p = 0; p < 8; ++p) grad[corner[q][p]] += weight[q][p] * gs[q];
        }
    }
    return total;
}

/* Entry point (see the file's comment). planes: B * n * R * R floats of scratch; partial: B * n
 * doubles; xk: B * R * R * n floats. Returns 0, or -1 when the axis tables or the threads'
 * scratch cannot be allocated. */
int lattice_energy(const float *logits, int batch, int r, int factor, const float *free_count,
                   const int64_t *hit_voxel, const float *hit_count, int k, const float *w_occ,
                   const float *w_free, double *occ_out, double *free_out, float *grad, float *planes,
                   double *partial, float *xk, int threads) {
    int n = r * factor;
    long cube = (long)r * r * r, lattice = (long)n * n * n, plane = (long)r * r;
    long scratch = (long)r * n + n;
    AxisTable t;
    float *thread_scratch = malloc(sizeof(float) * scratch * threads);
    if (axis_table(r, factor, &t) != 0 || !thread_scratch) {
        free_table(&t);
        free(thread_scratch);
        return -1;
    }
    #pragma omp parallel num_threads(threads)
    {
        float *tmp = thread_scratch + scratch * omp_get_thread_num(), *g = tmp + (long)r * n;
        #pragma omp for collapse(2) schedule(static)
        for (int b = 0; b < batch; ++b)
            for (int c = 0; c < r * r; ++c)
                interpolate_row(logits + b * cube + (long)c * r, r, factor, &t, xk + ((long)b * r * r + c) * n);
        #pragma omp for collapse(2) schedule(static)
        for (int b = 0; b < batch; ++b)
            for (int I = 0; I < n; ++I)
                partial[(long)b * n + I] = lattice_plane(xk + (long)b * r * r * n, free_count + b * lattice, w_free[b],
                                                         r, n, I, &t, planes + ((long)b * n + I) * plane, tmp, g);
        #pragma omp for collapse(2) schedule(static)
        for (int b = 0; b < batch; ++b)
            for (int i = 0; i < r; ++i)
                coarse_plane(planes + (long)b * n * plane, r, n, i, &t, grad + b * cube + i * plane);
        #pragma omp for schedule(static)
        for (int b = 0; b < batch; ++b) {
            double total = 0.0;
            for (int I = 0; I < n; ++I) total += partial[(long)b * n + I];
            free_out[b] = total;
            occ_out[b] = hit_terms(logits + b * cube, hit_voxel + (long)b * k, hit_count + (long)b * k, k, w_occ[b],
                                   r, n, &t, grad + b * cube);
        }
    }
    free(thread_scratch);
    free_table(&t);
    return 0;
}
