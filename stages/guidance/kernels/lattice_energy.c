/* The sub-voxel likelihood's energy and its gradient in one pass over the lattice.
 *
 * Reads the decoder's (B, R, R, R) logits, interpolates them trilinearly onto the lattice
 * `factor` times finer (cell centres, align_corners=False: what stages/guidance/upsample.py
 * computes) one lattice row at a time, and without storing the lattice:
 *   free[b]  = sum_c free_count[b, c] * softplus(L[b, c])                 (dense counts)
 *   occ[b]   = sum_k hit_count[b, k] * softplus(-L[b, hit_voxel[b, k]])   (hit lists)
 *   grad[b]  = d(w_occ[b] * occ[b] + w_free[b] * free[b]) / d logits[b]    (B, R, R, R)
 * The gradient is the adjoint of the interpolation applied to w_free * free_count * sigmoid(L)
 * (+ w_occ * hit_count * (sigmoid(L) - 1) at the hits), accumulated row by row into one
 * (R, R) plane per lattice plane (`planes`), which a second pass sums into the coarse planes.
 * Every sum runs in a fixed order, so the results do not depend on the number of threads.
 * Built by stages/guidance/lattice_kernel.py; tests/guidance/test_lattice_kernel.py checks it
 * against the PyTorch path.
 */
#include <math.h>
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

static inline float softplus(float x) {
    return (x > 0.0f ? x : 0.0f) + log1pf(expf(-fabsf(x)));
}

static inline float sigmoid(float x) {
    float e = expf(-fabsf(x));
    return x >= 0.0f ? 1.0f / (1.0f + e) : e / (1.0f + e);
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

/* One lattice plane I of object b: its free-term sum, and the adjoint of its rows along the
 * last two axes added into plane (R, R), zeroed here. row and crow are scratch of R floats, lrow
 * and g of n. */
static double lattice_plane(const float *x, const float *free_count, float w_free, int r, int n, int I,
                            const AxisTable *t, float *plane, float *row, float *lrow, float *g, float *crow) {
    double total = 0.0;
    memset(plane, 0, sizeof(float) * r * r);
    for (int J = 0; J < n; ++J) {
        const float *a00 = x + ((long)t->lo[I] * r + t->lo[J]) * r, *a01 = x + ((long)t->lo[I] * r + t->hi[J]) * r;
        const float *a10 = x + ((long)t->hi[I] * r + t->lo[J]) * r, *a11 = x + ((long)t->hi[I] * r + t->hi[J]) * r;
        float wi = t->w[I], wj = t->w[J];
        for (int k = 0; k < r; ++k) {
            float near = a00[k] + wj * (a01[k] - a00[k]), far = a10[k] + wj * (a11[k] - a10[k]);
            row[k] = near + wi * (far - near);
        }
        interpolate_row(row, r, n / r, t, lrow);
        const float *fc = free_count + ((long)I * n + J) * n;
        float part = 0.0f;
        #pragma omp simd reduction(+:part)
        for (int K = 0; K < n; ++K) {
            float l = lrow[K], e = expf(-fabsf(l)), inv = 1.0f / (1.0f + e);
            part += fc[K] * ((l > 0.0f ? l : 0.0f) + log1pf(e));
            g[K] = w_free * fc[K] * (l >= 0.0f ? inv : e * inv);
        }
        total += part;
        adjoint_row(g, r, n / r, t, crow);
        float *p0 = plane + (long)t->lo[J] * r, *p1 = plane + (long)t->hi[J] * r;
        for (int k = 0; k < r; ++k) {
            p0[k] += (1.0f - wj) * crow[k];
            p1[k] += wj * crow[k];
        }
    }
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

/* The occupancy term of one object's hit list, its gradient added into grad (R^3). */
static double hit_terms(const float *x, const int64_t *hit_voxel, const float *hit_count, int k, float w_occ,
                        int r, int n, const AxisTable *t, float *grad) {
    double total = 0.0;
    for (int h = 0; h < k; ++h) {
        float count = hit_count[h];
        if (count == 0.0f) continue;
        int64_t c = hit_voxel[h];
        int idx[3] = {(int)(c / ((int64_t)n * n)), (int)((c / n) % n), (int)(c % n)};
        long corner[8];
        float weight[8], l = 0.0f;
        for (int m = 0; m < 8; ++m) {
            long flat = 0;
            float wm = 1.0f;
            for (int axis = 0; axis < 3; ++axis) {
                int f = idx[axis], high = (m >> (2 - axis)) & 1;
                flat = flat * r + (high ? t->hi[f] : t->lo[f]);
                wm *= high ? t->w[f] : 1.0f - t->w[f];
            }
            corner[m] = flat;
            weight[m] = wm;
            l += wm * x[flat];
        }
        total += count * softplus(-l);
        float g = w_occ * count * (sigmoid(l) - 1.0f);
        for (int m = 0; m < 8; ++m) grad[corner[m]] += weight[m] * g;
    }
    return total;
}

/* Entry point (see the file's comment). planes: B * n * R * R floats of scratch; partial: B * n
 * doubles of scratch. Returns 0, or -1 when the axis tables cannot be allocated. */
int lattice_energy(const float *logits, int batch, int r, int factor, const float *free_count,
                   const int64_t *hit_voxel, const float *hit_count, int k, const float *w_occ,
                   const float *w_free, double *occ_out, double *free_out, float *grad, float *planes,
                   double *partial, int threads) {
    int n = r * factor;
    long cube = (long)r * r * r, lattice = (long)n * n * n, plane = (long)r * r;
    AxisTable t;
    if (axis_table(r, factor, &t) != 0) {
        free_table(&t);
        return -1;
    }
    #pragma omp parallel num_threads(threads)
    {
        float *row = malloc(sizeof(float) * r), *lrow = malloc(sizeof(float) * n), *g = malloc(sizeof(float) * n), *crow = malloc(sizeof(float) * r);
        #pragma omp for collapse(2) schedule(static)
        for (int b = 0; b < batch; ++b)
            for (int I = 0; I < n; ++I)
                partial[(long)b * n + I] = lattice_plane(logits + b * cube, free_count + b * lattice, w_free[b], r, n,
                                                         I, &t, planes + ((long)b * n + I) * plane, row, lrow, g, crow);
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
        free(row);
        free(lrow);
        free(g);
        free(crow);
    }
    free_table(&t);
    return 0;
}
