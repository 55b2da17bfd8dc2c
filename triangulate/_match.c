/*
 * triangulate._match: one frame's correspondence search, the loop numpy cannot do cheaply.
 *
 *   match(cam, nrm, blob, R, t, centers, focal, dlt_basis, seed_pairs, n_cams,
 *         tol_px, near_px, pair_tol_px, min_sin2, min_support, min_views, max_rounds) -> bytearray
 *
 *       The rows of triangulate.matching.match_frame: int64 (n_points, n_cams),
 *       the observation index of each point in each camera, -1 none, in the
 *       numpy path's order (the first search's rounds, then the second's, then
 *       the two-view pairs; within a round, the winners in sorted row order).
 *       A bytearray, so that np.frombuffer makes a writable array.
 *
 * Arguments (each a C-contiguous buffer of the dtype given, passed as numpy arrays):
 *   cam        (M,) int64        camera of each observation, sorted ascending, 0 .. n_cams-1
 *   nrm        (M, 2) float64    undistorted normalised coordinates
 *   blob       (M,) int64        blob of each observation, >= 0 (an occluded blob's two centres share it)
 *   R          (n_cams, 3, 3) float64, t (n_cams, 3), centers (n_cams, 3) m, focal (n_cams,) px:
 *                                the RigArrays quantities (cam_from_world: X_cam = R X + t)
 *   dlt_basis  (4 n_cams, 12) float64   RigArrays.dlt_basis (the linear solve's normal equations)
 *   seed_pairs (n_cams, n_cams) bool    camera pairs of the first search
 *   tol_px, near_px = 1.25 tol_px, pair_tol_px (px), min_sin2 = sin(min_angle)^2,
 *   min_support, min_views, max_rounds: ReconstructOptions' fields.
 *
 * The algorithm is matching.py's, step for step and formula for formula (so that
 * threshold comparisons agree; results may differ from numpy's in the last bits, where
 * numpy's matrix products round differently):
 *
 *   1. Rays d (unit, world) of every observation. Epipolar distance of observations i, j of
 *      cameras a < b: |n . d_j| with n = (c_b - c_a) x d_i scaled by f_b / |n|. Pairs within
 *      near_px are the epipolar neighbours (kept as sorted adjacency lists, not an M x M
 *      matrix: a few per observation), pairs within tol_px the candidate seeds, in (i, j)
 *      order. A first test in float, four j at a time (SSE2), loosened well beyond its
 *      rounding, picks the few j that get the exact distance in double. A seed is valid when
 *      the rays meet at more than min_angle, in front of both.
 *   2. Two searches: seeds of the seed_pairs camera pairs, then the other valid seeds whose
 *      blobs are both unused. A seed's point is the midpoint of the rays' closest approach;
 *      verification takes in every camera the nearest observation within tol_px (ties to the
 *      earlier observation) among the unused epipolar neighbours of both seeds (q's list,
 *      ascending, against p's marked). Rows of fewer than min_support views are dropped,
 *      duplicates merged: rows sorted lexicographically (a stable merge sort of the rows
 *      packed into 64-bit keys), the first of equal rows kept.
 *   3. Solve a row: the linear DLT normal equations of its views (the coefficients
 *      (x^2 + y^2, x, y, 1) times dlt_basis, summed view by view), solved by the adjugate
 *      (degenerate below a relative determinant of 1e-12, triangulate.linear._MIN_DET, or
 *      with fewer than two views); views off by more than tol_px, or behind the camera, are
 *      dropped; a row that lost a view is solved once more (and cleaned again). Its views nv
 *      and RMS (px) are those of the last solve.
 *   4. Rounds (max_rounds): drop rows under min_support views, merge duplicates (sorted),
 *      score nv - rms / tol_px; a row wins when it is the best row of every blob it uses
 *      (highest score, ties to the lower index); winners are output, their blobs marked used,
 *      the other rows lose the used blobs' views and are solved again.
 *   5. min_views == 2: among the valid seeds within pair_tol_px whose blobs are unused, the
 *      pairs of blobs that have no other such partner, one observation pair per blob pair
 *      (the first), ordered by the lower blob.
 *
 *   match_frames(cam, nrm, blob, ..., max_rounds, bounds) -> (rows, frames)
 *
 *       match() of every frame of a table in one call: bounds (F + 1,) int64 ascending from 0 to
 *       M, frame f holding the observations bounds[f] .. bounds[f+1] (cam sorted within each, blob
 *       >= 0 the blob within its frame). rows: the rows of every frame in turn, observation indices
 *       of the whole table (-1 none); frames: (n_points,) int64, the f of each row. A frame of
 *       fewer than 2 observations has none (as match_frame). With a last argument true, a third
 *       bytearray: the two-view step's candidates, every seed pair (p, q) within pair_tol_px
 *       whose blobs the searches left, as records (int64 p, int64 q, float64 e), table indices.
 *
 *   ambiguous(key, cam, row, nrm, R, centers, focal, p, q, n_cams, tol_px, out) -> None
 *
 *       triangulate.ghosts.ambiguous_pairs, formula for formula: key (M,) int64 frame * n_cams +
 *       camera, sorted; cam, row (M,) int64; nrm (M, 2); p, q (k,) int64 observations of each
 *       two-view point; out (k,) uint8 written: 1 where another observation (not of the same
 *       row) of q's frame and camera lies within tol_px of p's epipolar plane (px of its camera),
 *       or one of p's within tol_px of q's.
 *
 * Memory: O(M + n_blobs + pairs + neighbours) from PyMem_Raw* (callable without the GIL,
 * which is released for the whole search); no fixed limit but M < 2^31. Bad arrays (sizes,
 * cam unsorted or out of range, negative blobs) raise ValueError; no memory, MemoryError.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif

#define MIN_DET 1e-12 /* triangulate.linear._MIN_DET */

typedef struct {
    int32_t p, q;
    double e, s, u;
    int ok;
} Pair;

typedef struct {
    void *v;
    Py_ssize_t n, cap, size;
} Vec;

typedef struct { /* a candidate two-view pair: observations (of the whole table) and distance */
    int64_t p, q;
    double e;
} Cand;

static int vec_grow(Vec *a, Py_ssize_t at_least) {
    Py_ssize_t cap = a->cap ? 2 * a->cap : 256;
    if (cap < at_least) cap = at_least;
    void *v = PyMem_RawRealloc(a->v, (size_t)cap * (size_t)a->size);
    if (!v) return -1;
    a->v = v;
    a->cap = cap;
    return 0;
}

/* A new element at the end (NULL: out of memory). */
static inline void *vec_push(Vec *a) {
    if (a->n == a->cap && vec_grow(a, 0) < 0) return NULL;
    return (char *)a->v + (a->n++) * a->size;
}

typedef struct {
    /* inputs */
    Py_ssize_t M, nb;
    int nc;
    const int64_t *cam, *blob;
    const double *nrm, *R, *t, *C, *focal, *basis;
    const unsigned char *seed_pairs;
    double tol, tol2, near_px, pair_tol, min_sin2;
    long min_support, min_views, max_rounds;
    int kbits, kper, kw;    /* a row's sort key: kw words of kper fields of kbits bits */
    /* working arrays */
    Py_ssize_t *starts;     /* nc + 1 */
    double *f2;             /* nc */
    double *d;              /* M x 3 */
    Py_ssize_t *adj_start;  /* M + 1 */
    int32_t *adj;           /* epipolar neighbours, each list ascending */
    unsigned char *used;    /* nb */
    unsigned char *mark;    /* M, zero between seeds */
    int32_t *best;          /* nb */
    double *bestd2;         /* nc */
    Vec found;              /* int32 rows of nc */
    Vec *cand;              /* NULL, or: the free seed pairs within pair_tol after the searches (Cand) */
} Ctx;

/* ------------------------------------------------------------------ one row's solve */

/* Solve one row S (nc observations, -1 none) as matching._Frame.solve: cleans S in place,
 * returns the views and the RMS of the last solve. */
static void solve_row(const Ctx *x, int32_t *S, double *rms_out, long *nv_out) {
    const int nc = x->nc;
    long nv = 0;
    double sum = 0.0;
    for (int pass = 0; pass < 2; pass++) {
        double Ab[12] = {0};
        int nseen = 0;
        for (int c = 0; c < nc; c++) {
            if (S[c] < 0) continue;
            nseen++;
            double px = x->nrm[2 * S[c]], py = x->nrm[2 * S[c] + 1], r2 = px * px + py * py;
            const double *B0 = x->basis + 12 * c, *B1 = B0 + 12 * nc, *B2 = B1 + 12 * nc, *B3 = B2 + 12 * nc;
            for (int k = 0; k < 12; k++) Ab[k] += r2 * B0[k] + px * B1[k] + py * B2[k] + B3[k];
        }
        /* triangulate.linear._solve_sym3: cofactors cof[i][j] = a[i+1][j+1] a[i+2][j+2] -
         * a[i+1][j+2] a[i+2][j+1] (indices mod 3), det = a[0] . cof[0], x = cof b / det. */
        const double *a = Ab, *b = Ab + 9;
        double cof[9];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                int i1 = (i + 1) % 3, i2 = (i + 2) % 3, j1 = (j + 1) % 3, j2 = (j + 2) % 3;
                cof[3 * i + j] = a[3 * i1 + j1] * a[3 * i2 + j2] - a[3 * i1 + j2] * a[3 * i2 + j1];
            }
        double det = a[0] * cof[0] + a[1] * cof[1] + a[2] * cof[2];
        double tr = a[0] + a[4] + a[8];
        int ok = fabs(det) > MIN_DET * (tr * tr * tr) && nseen >= 2;
        double X[3];
        for (int i = 0; i < 3; i++)
            X[i] = (cof[3 * i] * b[0] + cof[3 * i + 1] * b[1] + cof[3 * i + 2] * b[2]) / det;
        int lost = 0;
        nv = 0;
        sum = 0.0;
        for (int c = 0; c < nc; c++) {
            if (S[c] < 0) continue;
            int good = 0;
            double e2 = 0.0;
            if (ok) {
                const double *Rc = x->R + 9 * c, *tc = x->t + 3 * c;
                double xc[3];
                for (int k = 0; k < 3; k++)
                    xc[k] = X[0] * Rc[3 * k] + X[1] * Rc[3 * k + 1] + X[2] * Rc[3 * k + 2] + tc[k];
                double iz = 1.0 / xc[2];
                double ex = xc[0] * iz - x->nrm[2 * S[c]], ey = xc[1] * iz - x->nrm[2 * S[c] + 1];
                e2 = (ex * ex + ey * ey) * x->f2[c];
                good = e2 <= x->tol2 && xc[2] > 0;
            }
            if (good) {
                nv++;
                sum += e2;
            } else {
                S[c] = -1;
                lost = 1;
            }
        }
        if (!lost) break;
    }
    *nv_out = nv;
    *rms_out = nv ? sqrt(sum / (double)nv) : NAN;
}

/* ------------------------------------------------------------------ rows: sort, merge */

/* Rows of a search: S (n x nc), rms, nv; the sort's keys and index buffers. */
typedef struct {
    int32_t *S, *S2;
    double *rms, *rms2;
    long *nv, *nv2;
    uint64_t *key;
    int32_t *idx, *tmp;
    unsigned char *win;
    Py_ssize_t n;
} Rows;

static inline void copy_row(int32_t *dst, const int32_t *src, int nc) {
    for (int c = 0; c < nc; c++) dst[c] = src[c];
}

static inline int key_less(const uint64_t *a, const uint64_t *b, int kw) {
    for (int w = 0; w < kw; w++)
        if (a[w] != b[w]) return a[w] < b[w];
    return 0;
}

/* Stable sort of idx[0..n) by key (kw words each): insertion sort of runs of 16, then merges. */
static void sort_idx(int32_t *idx, int32_t *tmp, Py_ssize_t n, const uint64_t *key, int kw) {
    const Py_ssize_t RUN = 16;
    int32_t *src = idx, *dst = tmp;
    for (Py_ssize_t lo = 0; lo < n; lo += RUN) {
        Py_ssize_t hi = lo + RUN < n ? lo + RUN : n;
        for (Py_ssize_t i = lo + 1; i < hi; i++) {
            int32_t v = src[i];
            Py_ssize_t j = i;
            for (; j > lo && key_less(key + (Py_ssize_t)v * kw, key + (Py_ssize_t)src[j - 1] * kw, kw); j--)
                src[j] = src[j - 1];
            src[j] = v;
        }
    }
    for (Py_ssize_t width = RUN; width < n; width *= 2) {
        for (Py_ssize_t lo = 0; lo < n; lo += 2 * width) {
            Py_ssize_t mid = lo + width < n ? lo + width : n, hi = lo + 2 * width < n ? lo + 2 * width : n;
            Py_ssize_t i = lo, j = mid, k = lo;
            while (i < mid && j < hi)
                dst[k++] = key_less(key + (Py_ssize_t)src[j] * kw, key + (Py_ssize_t)src[i] * kw, kw) ? src[j++]
                                                                                                   : src[i++];
            while (i < mid) dst[k++] = src[i++];
            while (j < hi) dst[k++] = src[j++];
        }
        int32_t *t = src; src = dst; dst = t;
    }
    if (src != idx) memcpy(idx, src, (size_t)n * sizeof(int32_t));
}

/* Keep the first of each distinct row, in sorted row order (matching._unique_rows): the rows
 * (S + 1, each in [0, M]) packed into kw words of per fields of bits bits, first column highest,
 * so that the words compare as the rows do. */
static void unique_rows(const Ctx *x, Rows *r) {
    const int nc = x->nc, kw = x->kw, per = x->kper, bits = x->kbits;
    Py_ssize_t n = r->n, m = 0;
    if (n < 2) return;
    for (Py_ssize_t i = 0; i < n; i++) {
        const int32_t *row = r->S + i * nc;
        for (int w = 0; w < kw; w++) {
            uint64_t k = 0;
            for (int c = w * per; c < nc && c < (w + 1) * per; c++) k = (k << bits) | (uint64_t)(row[c] + 1);
            r->key[i * kw + w] = k;
        }
        r->idx[i] = (int32_t)i;
    }
    sort_idx(r->idx, r->tmp, n, r->key, kw);
    for (Py_ssize_t k = 0; k < n; k++) {
        Py_ssize_t i = r->idx[k];
        if (k) {
            const uint64_t *ka = r->key + i * kw, *kb = r->key + (Py_ssize_t)r->idx[k - 1] * kw;
            int w = 0;
            while (w < kw && ka[w] == kb[w]) w++;
            if (w == kw) continue; /* the same row as the one before */
        }
        copy_row(r->S2 + m * nc, r->S + i * nc, nc);
        r->rms2[m] = r->rms[i];
        r->nv2[m] = r->nv[i];
        m++;
    }
    int32_t *ts = r->S; r->S = r->S2; r->S2 = ts;
    double *tr = r->rms; r->rms = r->rms2; r->rms2 = tr;
    long *tn = r->nv; r->nv = r->nv2; r->nv2 = tn;
    r->n = m;
}

static int better(double a, double b) { return a > b || (isnan(b) && !isnan(a)); }

/* The greedy rounds of matching._search on solved rows; appends the winners to x->found. */
static int rounds(Ctx *x, Rows *r) {
    const int nc = x->nc;
    for (long round = 0; round < x->max_rounds; round++) {
        Py_ssize_t m = 0;
        for (Py_ssize_t i = 0; i < r->n; i++) {
            if (r->nv[i] < x->min_support) continue;
            if (m != i) {
                copy_row(r->S + m * nc, r->S + i * nc, nc);
                r->rms[m] = r->rms[i];
                r->nv[m] = r->nv[i];
            }
            m++;
        }
        r->n = m;
        unique_rows(x, r);
        if (!r->n) break;
        /* winners: the best of every blob they use (highest score, ties to the lower index) */
        double *score = r->rms2; /* free scratch here */
        for (Py_ssize_t i = 0; i < r->n; i++) score[i] = (double)r->nv[i] - r->rms[i] / x->tol;
        for (Py_ssize_t i = 0; i < r->n; i++)
            for (int c = 0; c < nc; c++) {
                int32_t o = r->S[i * nc + c];
                if (o < 0) continue;
                int64_t bl = x->blob[o];
                if (x->best[bl] < 0 || better(score[i], score[x->best[bl]])) x->best[bl] = (int32_t)i;
            }
        for (Py_ssize_t i = 0; i < r->n; i++) {
            int w = 1;
            for (int c = 0; c < nc && w; c++) {
                int32_t o = r->S[i * nc + c];
                if (o >= 0 && x->best[x->blob[o]] != i) w = 0;
            }
            r->win[i] = (unsigned char)w;
        }
        for (Py_ssize_t i = 0; i < r->n; i++) /* reset best for the next round */
            for (int c = 0; c < nc; c++)
                if (r->S[i * nc + c] >= 0) x->best[x->blob[r->S[i * nc + c]]] = -1;
        for (Py_ssize_t i = 0; i < r->n; i++) {
            if (!r->win[i]) continue;
            int32_t *row = (int32_t *)vec_push(&x->found);
            if (!row) return -1;
            copy_row(row, r->S + i * nc, nc);
            for (int c = 0; c < nc; c++)
                if (row[c] >= 0) x->used[x->blob[row[c]]] = 1;
        }
        /* the others lose the used blobs and are solved again */
        m = 0;
        for (Py_ssize_t i = 0; i < r->n; i++) {
            if (r->win[i]) continue;
            int32_t *row = r->S + m * nc;
            if (m != i) {
                copy_row(row, r->S + i * nc, nc);
                r->rms[m] = r->rms[i];
                r->nv[m] = r->nv[i];
            }
            int hit = 0;
            for (int c = 0; c < nc; c++)
                if (row[c] >= 0 && x->used[x->blob[row[c]]]) {
                    row[c] = -1;
                    hit = 1;
                }
            if (hit) solve_row(x, row, &r->rms[m], &r->nv[m]);
            m++;
        }
        r->n = m;
    }
    return 0;
}

/* ------------------------------------------------------------------ seeds */

/* Verified candidates of the seeds `pick` (indices into pairs), then the rounds. */
static int search(Ctx *x, const Pair *pairs, const Py_ssize_t *pick, Py_ssize_t n_pick) {
    const int nc = x->nc;
    int rc = -1;
    Rows r;
    memset(&r, 0, sizeof(r));
    size_t n = (size_t)(n_pick ? n_pick : 1);
    r.S = PyMem_RawMalloc(n * nc * sizeof(int32_t));
    r.S2 = PyMem_RawMalloc(n * nc * sizeof(int32_t));
    r.rms = PyMem_RawMalloc(n * sizeof(double));
    r.rms2 = PyMem_RawMalloc(n * sizeof(double));
    r.nv = PyMem_RawMalloc(n * sizeof(long));
    r.nv2 = PyMem_RawMalloc(n * sizeof(long));
    r.key = PyMem_RawMalloc(n * (size_t)x->kw * sizeof(uint64_t));
    r.idx = PyMem_RawMalloc(n * sizeof(int32_t));
    r.tmp = PyMem_RawMalloc(n * sizeof(int32_t));
    r.win = PyMem_RawMalloc(n);
    if (!r.S || !r.S2 || !r.rms || !r.rms2 || !r.nv || !r.nv2 || !r.key || !r.idx || !r.tmp || !r.win) goto done;
    const double *C = x->C, *d = x->d;
    for (Py_ssize_t k = 0; k < n_pick; k++) {
        const Pair *pr = pairs + pick[k];
        int32_t p = pr->p, q = pr->q;
        const double *dp = d + 3 * p, *dq = d + 3 * q;
        const double *cp = C + 3 * x->cam[p], *cq = C + 3 * x->cam[q];
        double X[3];
        for (int i = 0; i < 3; i++) X[i] = 0.5 * (cp[i] + pr->s * dp[i] + cq[i] + pr->u * dq[i]);
        int32_t *row = r.S + r.n * nc;
        for (int c = 0; c < nc; c++) row[c] = -1;
        r.rms[r.n] = 0.0;
        r.nv[r.n] = 0;
        /* the unused epipolar neighbours of both p and q, ascending: q's marked as p's */
        const int32_t *a = x->adj + x->adj_start[p], *ae = x->adj + x->adj_start[p + 1];
        const int32_t *b = x->adj + x->adj_start[q], *be = x->adj + x->adj_start[q + 1];
        for (const int32_t *o = a; o < ae; o++) x->mark[*o] = 1;
        for (; b < be; b++) {
            int32_t o = *b;
            if (!x->mark[o]) continue;
            if (x->used[x->blob[o]]) continue;
            int c = (int)x->cam[o];
            const double *Rc = x->R + 9 * c, *tc = x->t + 3 * c;
            double xc[3];
            for (int i = 0; i < 3; i++)
                xc[i] = X[0] * Rc[3 * i] + X[1] * Rc[3 * i + 1] + X[2] * Rc[3 * i + 2] + tc[i];
            double ex = xc[0] / xc[2] - x->nrm[2 * o], ey = xc[1] / xc[2] - x->nrm[2 * o + 1];
            double d2 = (ex * ex + ey * ey) * x->f2[c];
            if (d2 <= x->tol2 && xc[2] > 0 && (row[c] < 0 || d2 < x->bestd2[c])) {
                row[c] = o;
                x->bestd2[c] = d2;
            }
        }
        for (const int32_t *o = a; o < ae; o++) x->mark[*o] = 0;
        row[x->cam[p]] = p;
        row[x->cam[q]] = q;
        long views = 0;
        for (int c = 0; c < nc; c++) views += row[c] >= 0;
        if (views >= x->min_support) r.n++;
    }
    unique_rows(x, &r);
    for (Py_ssize_t i = 0; i < r.n; i++) solve_row(x, r.S + i * nc, &r.rms[i], &r.nv[i]);
    rc = r.n ? rounds(x, &r) : 0;
done:
    PyMem_RawFree(r.S);
    PyMem_RawFree(r.S2);
    PyMem_RawFree(r.rms);
    PyMem_RawFree(r.rms2);
    PyMem_RawFree(r.nv);
    PyMem_RawFree(r.nv2);
    PyMem_RawFree(r.key);
    PyMem_RawFree(r.idx);
    PyMem_RawFree(r.tmp);
    PyMem_RawFree(r.win);
    return rc;
}

/* The j < n with (v . (bx, by, bz)_j)^2 <= T (into hit), in float: the epipolar distances'
 * first test, loosened enough (by the caller) that no pair within the exact test is missed. */
static Py_ssize_t hit_lim(Py_ssize_t *hit, const float *bx, const float *by, const float *bz, Py_ssize_t n,
                          float v0, float v1, float v2, float T) {
    Py_ssize_t k = 0, j = 0;
#ifdef __SSE2__
    /* four at a time, the last four masked (the arrays are readable 4 past their ends) */
    const __m128 V0 = _mm_set1_ps(v0), V1 = _mm_set1_ps(v1), V2 = _mm_set1_ps(v2), TT = _mm_set1_ps(T);
    for (; j < n; j += 4) {
        __m128 e = _mm_add_ps(_mm_add_ps(_mm_mul_ps(V0, _mm_loadu_ps(bx + j)), _mm_mul_ps(V1, _mm_loadu_ps(by + j))),
                              _mm_mul_ps(V2, _mm_loadu_ps(bz + j)));
        int m = _mm_movemask_ps(_mm_cmple_ps(_mm_mul_ps(e, e), TT));
        if (n - j < 4) m &= (1 << (n - j)) - 1;
        if (!m) continue;
        hit[k] = j; /* branch-free: which of the four is not predictable */
        k += m & 1;
        hit[k] = j + 1;
        k += (m >> 1) & 1;
        hit[k] = j + 2;
        k += (m >> 2) & 1;
        hit[k] = j + 3;
        k += (m >> 3) & 1;
    }
#else
    for (; j < n; j++) {
        float e = v0 * bx[j] + v1 * by[j] + v2 * bz[j];
        if (e * e <= T) hit[k++] = j;
    }
#endif
    return k;
}

/* Epipolar neighbours (CSR into x->adj) and the seed pairs within tol_px, with their rays'
 * closest approach (matching._epipolar, _seed_rays). */
static int epipolar(Ctx *x, Vec *pairs) {
    const Py_ssize_t M = x->M;
    const int nc = x->nc;
    const double *C = x->C, *d = x->d;
    const double near_px = x->near_px, tol = x->tol, lim = near_px > tol ? near_px : tol;
    Vec near = {NULL, 0, 0, 2 * sizeof(int32_t)};
    int rc = -1;
    /* The rays in float (by component, for the SSE loop), one block's distances, and per camera
     * the first test's bound on (n . d)^2 / |n|^2: (lim / f + 1e-6)^2. Float rounding moves
     * n . d by less than 4e-7 |n| |d| (|d| = 1), so the test misses no pair within lim. */
    double *eb = PyMem_RawMalloc((size_t)(M + 1) * sizeof(double));
    float *dxs = PyMem_RawCalloc((size_t)(3 * M + nc + 4), sizeof(float));
    Py_ssize_t *hit = PyMem_RawMalloc((size_t)(M + 4) * sizeof(Py_ssize_t));
    /* room for the usual frame (a few neighbours and pairs an observation): no reallocation */
    if (!eb || !dxs || !hit || vec_grow(&near, 8 * M) < 0 || vec_grow(pairs, 4 * M) < 0) goto done;
    float *dys = dxs + M, *dzs = dxs + 2 * M, *bound = dxs + 3 * M;
    for (int c = 0; c < nc; c++) {
        double r = lim / x->focal[c] + 1e-6;
        bound[c] = (float)(r * r * (1.0 + 1e-5));
    }
    for (Py_ssize_t j = 0; j < M; j++) {
        dxs[j] = (float)d[3 * j];
        dys[j] = (float)d[3 * j + 1];
        dzs[j] = (float)d[3 * j + 2];
    }
    for (Py_ssize_t i = 0; i < M; i++) {
        int a = (int)x->cam[i];
        const double dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
        for (int bc = a + 1; bc < nc; bc++) {
            Py_ssize_t lo = x->starts[bc], hi = x->starts[bc + 1];
            if (lo == hi) continue;
            double ux = C[3 * bc] - C[3 * a], uy = C[3 * bc + 1] - C[3 * a + 1], uz = C[3 * bc + 2] - C[3 * a + 2];
            double n0 = uy * dz - uz * dy, n1 = uz * dx - ux * dz, n2 = ux * dy - uy * dx;
            double q2 = n0 * n0 + n1 * n1 + n2 * n2;
            double T = q2 * bound[bc];
            if (!(T > 1e-30)) T = INFINITY; /* |n| tiny (float would underflow) or NaN: test all */
            const Py_ssize_t nj = hit_lim(hit, dxs + lo, dys + lo, dzs + lo, hi - lo, (float)n0, (float)n1,
                                          (float)n2, (float)T);
            if (!nj) continue;
            /* the exact distance (matching._epipolar's formula) of the first test's hits */
            double s = x->focal[bc] / sqrt(q2);
            const double v0 = n0 * s, v1 = n1 * s, v2 = n2 * s; /* NaN for a ray through a centre */
            Py_ssize_t n_hit = 0;
            for (Py_ssize_t h = 0; h < nj; h++) {
                Py_ssize_t j = lo + hit[h];
                double e = fabs(v0 * d[3 * j] + v1 * d[3 * j + 1] + v2 * d[3 * j + 2]);
                if (e <= lim) {
                    hit[n_hit] = hit[h];
                    eb[n_hit++] = e;
                }
            }
            for (Py_ssize_t h = 0; h < n_hit; h++) {
                const double e = eb[h];
                const Py_ssize_t j = hit[h];
                if (e <= near_px) {
                    int32_t *nr = (int32_t *)vec_push(&near);
                    if (!nr) goto done;
                    nr[0] = (int32_t)i;
                    nr[1] = (int32_t)(lo + j);
                }
                if (e <= tol) {
                    Pair *pr = (Pair *)vec_push(pairs);
                    if (!pr) goto done;
                    pr->p = (int32_t)i;
                    pr->q = (int32_t)(lo + j);
                    pr->e = e;
                }
            }
        }
    }
    /* adjacency lists: (i, j) come in row-major order, so every list is filled ascending */
    x->adj = PyMem_RawMalloc((size_t)(2 * near.n + 1) * sizeof(int32_t));
    if (!x->adj) goto done;
    const int32_t *nv = (const int32_t *)near.v;
    memset(x->adj_start, 0, (size_t)(M + 1) * sizeof(Py_ssize_t));
    for (Py_ssize_t k = 0; k < near.n; k++) {
        x->adj_start[nv[2 * k] + 1]++;
        x->adj_start[nv[2 * k + 1] + 1]++;
    }
    for (Py_ssize_t i = 0; i < M; i++) x->adj_start[i + 1] += x->adj_start[i];
    Py_ssize_t *fill = PyMem_RawMalloc((size_t)(M + 1) * sizeof(Py_ssize_t));
    if (!fill) goto done;
    memcpy(fill, x->adj_start, (size_t)(M + 1) * sizeof(Py_ssize_t));
    for (Py_ssize_t k = 0; k < near.n; k++) {
        int32_t i = nv[2 * k], j = nv[2 * k + 1];
        x->adj[fill[i]++] = j;
        x->adj[fill[j]++] = i;
    }
    PyMem_RawFree(fill);
    /* seed rays: closest approach, valid at more than min_angle and in front of both */
    Pair *pr = (Pair *)pairs->v;
    for (Py_ssize_t k = 0; k < pairs->n; k++) {
        const double *dp = d + 3 * pr[k].p, *dq = d + 3 * pr[k].q;
        const double *cp = C + 3 * x->cam[pr[k].p], *cq = C + 3 * x->cam[pr[k].q];
        double w[3] = {cp[0] - cq[0], cp[1] - cq[1], cp[2] - cq[2]};
        double b = dp[0] * dq[0] + dp[1] * dq[1] + dp[2] * dq[2];
        double e1 = dp[0] * w[0] + dp[1] * w[1] + dp[2] * w[2];
        double e2 = dq[0] * w[0] + dq[1] * w[1] + dq[2] * w[2];
        double den = 1.0 - b * b;
        int ok = den > x->min_sin2;
        double s = (b * e2 - e1) / den, u = (e2 - b * e1) / den; /* not finite where den is 0: not ok */
        pr[k].s = s;
        pr[k].u = u;
        pr[k].ok = ok & (s > 0) & (u > 0);
    }
    rc = 0;
done:
    PyMem_RawFree(near.v);
    PyMem_RawFree(eb);
    PyMem_RawFree(dxs);
    PyMem_RawFree(hit);
    return rc;
}

static int cmp_i64(const void *pa, const void *pb) {
    int64_t a = *(const int64_t *)pa, b = *(const int64_t *)pb;
    return a < b ? -1 : a > b;
}

/* Two-view points (matching._lone_pairs), appended to x->found. */
static int lone_pairs(Ctx *x, const Pair *pairs, Py_ssize_t n_pairs) {
    const Py_ssize_t nb = x->nb;
    const int nc = x->nc;
    int rc = -1;
    Py_ssize_t n = 0;
    Py_ssize_t *idx = PyMem_RawMalloc((size_t)(n_pairs + 1) * sizeof(Py_ssize_t));
    int64_t *keys = PyMem_RawMalloc((size_t)(n_pairs + 1) * sizeof(int64_t));
    Py_ssize_t *deg = PyMem_RawCalloc((size_t)nb, sizeof(Py_ssize_t));
    Py_ssize_t *first = PyMem_RawMalloc((size_t)nb * sizeof(Py_ssize_t));
    if (!idx || !keys || !deg || !first) goto done;
    for (Py_ssize_t k = 0; k < n_pairs; k++) {
        const Pair *pr = pairs + k;
        if (!(pr->ok && pr->e <= x->pair_tol)) continue;
        int64_t bp = x->blob[pr->p], bq = x->blob[pr->q];
        if (x->used[bp] || x->used[bq]) continue;
        int64_t lo = bp < bq ? bp : bq, hi = bp < bq ? bq : bp;
        idx[n] = k;
        keys[n++] = lo * (int64_t)nb + hi;
    }
    qsort(keys, (size_t)n, sizeof(int64_t), cmp_i64);
    for (Py_ssize_t k = 0; k < n; k++) {
        if (k && keys[k] == keys[k - 1]) continue;
        deg[keys[k] / nb]++;
        deg[keys[k] % nb]++;
    }
    for (Py_ssize_t b = 0; b < nb; b++) first[b] = -1;
    for (Py_ssize_t k = 0; k < n; k++) {
        const Pair *pr = pairs + idx[k];
        int64_t bp = x->blob[pr->p], bq = x->blob[pr->q];
        if (deg[bp] != 1 || deg[bq] != 1) continue;
        int64_t lo = bp < bq ? bp : bq;
        if (first[lo] < 0) first[lo] = idx[k];
    }
    for (Py_ssize_t b = 0; b < nb; b++) {
        if (first[b] < 0) continue;
        int32_t *row = (int32_t *)vec_push(&x->found);
        if (!row) goto done;
        for (int c = 0; c < nc; c++) row[c] = -1;
        const Pair *pr = pairs + first[b];
        row[x->cam[pr->p]] = pr->p;
        row[x->cam[pr->q]] = pr->q;
    }
    rc = 0;
done:
    PyMem_RawFree(idx);
    PyMem_RawFree(keys);
    PyMem_RawFree(deg);
    PyMem_RawFree(first);
    return rc;
}

/* The whole search (no Python object touched: runs without the GIL). */
static int run(Ctx *x) {
    const Py_ssize_t M = x->M;
    const int nc = x->nc;
    int rc = -1;
    Vec pairs = {NULL, 0, 0, sizeof(Pair)};
    Py_ssize_t *pick = NULL;
    x->adj = NULL; /* (freed at the end: a Ctx may run several frames) */
    x->starts = PyMem_RawMalloc((size_t)(nc + 1) * sizeof(Py_ssize_t));
    x->f2 = PyMem_RawMalloc((size_t)nc * sizeof(double));
    x->bestd2 = PyMem_RawMalloc((size_t)nc * sizeof(double));
    x->d = PyMem_RawMalloc((size_t)M * 3 * sizeof(double));
    x->adj_start = PyMem_RawMalloc((size_t)(M + 1) * sizeof(Py_ssize_t));
    x->used = PyMem_RawCalloc((size_t)x->nb, 1);
    x->mark = PyMem_RawCalloc((size_t)M + 1, 1);
    x->best = PyMem_RawMalloc((size_t)x->nb * sizeof(int32_t));
    if (!x->starts || !x->f2 || !x->bestd2 || !x->d || !x->adj_start || !x->used || !x->mark || !x->best) goto done;
    x->kbits = 1;
    while (x->kbits < 32 && ((int64_t)1 << x->kbits) <= (int64_t)M) x->kbits++;
    x->kper = 64 / x->kbits;
    x->kw = (nc + x->kper - 1) / x->kper;
    for (Py_ssize_t b = 0; b < x->nb; b++) x->best[b] = -1;
    for (int c = 0; c < nc; c++) x->f2[c] = x->focal[c] * x->focal[c];
    for (Py_ssize_t c = 0, i = 0; c <= nc; c++) {
        while (i < M && x->cam[i] < c) i++;
        x->starts[c] = i;
    }
    /* rays: R^T (x, y, 1) / |(x, y, 1)| */
    for (Py_ssize_t i = 0; i < M; i++) {
        const double *Rc = x->R + 9 * x->cam[i];
        double px = x->nrm[2 * i], py = x->nrm[2 * i + 1];
        double nrm = sqrt(1.0 + px * px + py * py);
        for (int k = 0; k < 3; k++) x->d[3 * i + k] = (px * Rc[k] + py * Rc[3 + k] + Rc[6 + k]) / nrm;
    }
    if (epipolar(x, &pairs) < 0) goto done;
    if (pairs.n >= INT32_MAX) { /* rows are indexed by int32 */
        rc = -2;
        goto done;
    }
    const Pair *pr = (const Pair *)pairs.v;
    pick = PyMem_RawMalloc((size_t)(pairs.n + 1) * sizeof(Py_ssize_t));
    if (!pick) goto done;
    for (int search_no = 1; search_no <= 2; search_no++) {
        Py_ssize_t n = 0;
        for (Py_ssize_t k = 0; k < pairs.n; k++) {
            if (!pr[k].ok) continue;
            int first = x->seed_pairs[nc * x->cam[pr[k].p] + x->cam[pr[k].q]] != 0;
            if (search_no == 1 ? first
                               : !first && !x->used[x->blob[pr[k].p]] && !x->used[x->blob[pr[k].q]])
                pick[n++] = k;
        }
        if (n && search(x, pr, pick, n) < 0) goto done;
    }
    if (x->min_views == 2 && lone_pairs(x, pr, pairs.n) < 0) goto done;
    if (x->cand) /* the two-view step's candidates, for a caller that picks them itself */
        for (Py_ssize_t k = 0; k < pairs.n; k++) {
            if (!(pr[k].ok && pr[k].e <= x->pair_tol)) continue;
            if (x->used[x->blob[pr[k].p]] || x->used[x->blob[pr[k].q]]) continue;
            Cand *cd = (Cand *)vec_push(x->cand);
            if (!cd) goto done;
            cd->p = pr[k].p;
            cd->q = pr[k].q;
            cd->e = pr[k].e;
        }
    rc = 0;
done:
    PyMem_RawFree(pairs.v);
    PyMem_RawFree(pick);
    PyMem_RawFree(x->starts);
    PyMem_RawFree(x->f2);
    PyMem_RawFree(x->bestd2);
    PyMem_RawFree(x->d);
    PyMem_RawFree(x->adj_start);
    PyMem_RawFree(x->adj);
    PyMem_RawFree(x->used);
    PyMem_RawFree(x->mark);
    PyMem_RawFree(x->best);
    return rc;
}

static PyObject *py_match(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b_cam, b_nrm, b_blob, b_R, b_t, b_C, b_f, b_basis, b_seed;
    int nc;
    double tol, near_px, pair_tol, min_sin2;
    long min_support, min_views, max_rounds;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*iddddlll", &b_cam, &b_nrm, &b_blob, &b_R, &b_t, &b_C,
                          &b_f, &b_basis, &b_seed, &nc, &tol, &near_px, &pair_tol, &min_sin2,
                          &min_support, &min_views, &max_rounds))
        return NULL;
    PyObject *res = NULL;
    Ctx x;
    memset(&x, 0, sizeof(x));
    Py_ssize_t M = b_cam.len / 8;
    if (nc < 1 || b_cam.len != 8 * M || b_nrm.len != 16 * M || b_blob.len != 8 * M ||
        b_R.len != 72 * (Py_ssize_t)nc || b_t.len != 24 * (Py_ssize_t)nc || b_C.len != 24 * (Py_ssize_t)nc ||
        b_f.len != 8 * (Py_ssize_t)nc || b_basis.len != 4 * 12 * 8 * (Py_ssize_t)nc ||
        b_seed.len != (Py_ssize_t)nc * nc) {
        PyErr_SetString(PyExc_ValueError, "match: array sizes inconsistent with M observations and n_cams");
        goto done;
    }
    if (M >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "match: too many observations (2^31 or more)");
        goto done;
    }
    x.M = M;
    x.nc = nc;
    x.cam = (const int64_t *)b_cam.buf;
    x.blob = (const int64_t *)b_blob.buf;
    x.nrm = (const double *)b_nrm.buf;
    x.R = (const double *)b_R.buf;
    x.t = (const double *)b_t.buf;
    x.C = (const double *)b_C.buf;
    x.focal = (const double *)b_f.buf;
    x.basis = (const double *)b_basis.buf;
    x.seed_pairs = (const unsigned char *)b_seed.buf;
    x.tol = tol;
    x.tol2 = tol * tol;
    x.near_px = near_px;
    x.pair_tol = pair_tol;
    x.min_sin2 = min_sin2;
    x.min_support = min_support;
    x.min_views = min_views;
    x.max_rounds = max_rounds;
    x.found.size = (Py_ssize_t)nc * (Py_ssize_t)sizeof(int32_t);
    int64_t max_blob = -1;
    for (Py_ssize_t i = 0; i < M; i++) {
        if (x.cam[i] < 0 || x.cam[i] >= nc || (i && x.cam[i] < x.cam[i - 1])) {
            PyErr_SetString(PyExc_ValueError, "match: cam must be sorted ascending, in 0 .. n_cams - 1");
            goto done;
        }
        if (x.blob[i] < 0) {
            PyErr_SetString(PyExc_ValueError, "match: blob indices must be >= 0");
            goto done;
        }
        if (x.blob[i] > max_blob) max_blob = x.blob[i];
    }
    if (max_blob >= PY_SSIZE_T_MAX / 16) {
        PyErr_NoMemory();
        goto done;
    }
    x.nb = (Py_ssize_t)(max_blob + 1);
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run(&x);
    Py_END_ALLOW_THREADS
    if (rc == -2) {
        PyErr_SetString(PyExc_ValueError, "match: 2^31 or more epipolar pairs");
        goto done;
    }
    if (rc < 0) {
        PyErr_NoMemory();
        goto done;
    }
    res = PyByteArray_FromStringAndSize(NULL, x.found.n * nc * 8);
    if (!res) goto done;
    int64_t *out = (int64_t *)PyByteArray_AS_STRING(res);
    const int32_t *rows = (const int32_t *)x.found.v;
    for (Py_ssize_t k = 0; k < x.found.n * nc; k++) out[k] = rows[k];
done:
    PyMem_RawFree(x.found.v);
    PyBuffer_Release(&b_cam);
    PyBuffer_Release(&b_nrm);
    PyBuffer_Release(&b_blob);
    PyBuffer_Release(&b_R);
    PyBuffer_Release(&b_t);
    PyBuffer_Release(&b_C);
    PyBuffer_Release(&b_f);
    PyBuffer_Release(&b_basis);
    PyBuffer_Release(&b_seed);
    return res;
}


/* match_frames: match() of every frame of a table in one call (see the header). */
static PyObject *py_match_frames(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b_cam, b_nrm, b_blob, b_R, b_t, b_C, b_f, b_basis, b_seed, b_bounds;
    int nc;
    double tol, near_px, pair_tol, min_sin2;
    long min_support, min_views, max_rounds;
    int want_cand = 0;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*iddddllly*|p", &b_cam, &b_nrm, &b_blob, &b_R, &b_t, &b_C,
                          &b_f, &b_basis, &b_seed, &nc, &tol, &near_px, &pair_tol, &min_sin2,
                          &min_support, &min_views, &max_rounds, &b_bounds, &want_cand))
        return NULL;
    PyObject *res = NULL, *rows_out = NULL, *frames_out = NULL, *cand_out = NULL;
    Ctx x;
    memset(&x, 0, sizeof(x));
    Vec fr = {NULL, 0, 0, sizeof(int32_t)}; /* the frame (bound index) of each row found */
    Vec cand = {NULL, 0, 0, sizeof(Cand)};
    if (want_cand) x.cand = &cand;
    Py_ssize_t M = b_cam.len / 8, F = b_bounds.len / 8 - 1;
    const int64_t *bounds = b_bounds.buf;
    if (nc < 1 || b_cam.len != 8 * M || b_nrm.len != 16 * M || b_blob.len != 8 * M ||
        b_R.len != 72 * (Py_ssize_t)nc || b_t.len != 24 * (Py_ssize_t)nc || b_C.len != 24 * (Py_ssize_t)nc ||
        b_f.len != 8 * (Py_ssize_t)nc || b_basis.len != 4 * 12 * 8 * (Py_ssize_t)nc ||
        b_seed.len != (Py_ssize_t)nc * nc || b_bounds.len % 8 || F < 0) {
        PyErr_SetString(PyExc_ValueError, "match_frames: array sizes inconsistent with M observations and n_cams");
        goto done;
    }
    if (M >= INT32_MAX || F >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "match_frames: too many observations (2^31 or more)");
        goto done;
    }
    if (bounds[0] != 0 || bounds[F] != M) {
        PyErr_SetString(PyExc_ValueError, "match_frames: bounds must run from 0 to M");
        goto done;
    }
    const int64_t *cam = b_cam.buf, *blob = b_blob.buf;
    for (Py_ssize_t f = 0; f < F; f++) {
        if (bounds[f + 1] < bounds[f]) {
            PyErr_SetString(PyExc_ValueError, "match_frames: bounds must be ascending");
            goto done;
        }
        for (Py_ssize_t i = bounds[f]; i < bounds[f + 1]; i++) {
            if (cam[i] < 0 || cam[i] >= nc || (i > bounds[f] && cam[i] < cam[i - 1])) {
                PyErr_SetString(PyExc_ValueError, "match_frames: cam must be sorted ascending within a frame, "
                                                  "in 0 .. n_cams - 1");
                goto done;
            }
            if (blob[i] < 0 || blob[i] >= PY_SSIZE_T_MAX / 16) {
                PyErr_SetString(PyExc_ValueError, "match_frames: blob indices must be >= 0");
                goto done;
            }
        }
    }
    x.nc = nc;
    x.R = (const double *)b_R.buf;
    x.t = (const double *)b_t.buf;
    x.C = (const double *)b_C.buf;
    x.focal = (const double *)b_f.buf;
    x.basis = (const double *)b_basis.buf;
    x.seed_pairs = (const unsigned char *)b_seed.buf;
    x.tol = tol;
    x.tol2 = tol * tol;
    x.near_px = near_px;
    x.pair_tol = pair_tol;
    x.min_sin2 = min_sin2;
    x.min_support = min_support;
    x.min_views = min_views;
    x.max_rounds = max_rounds;
    x.found.size = (Py_ssize_t)nc * (Py_ssize_t)sizeof(int32_t);
    int rc = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t f = 0; f < F && rc >= 0; f++) {
        Py_ssize_t lo = bounds[f], hi = bounds[f + 1];
        if (hi - lo < 2) continue; /* match_frame: nothing to match */
        int64_t max_blob = 0;
        for (Py_ssize_t i = lo; i < hi; i++)
            if (blob[i] > max_blob) max_blob = blob[i];
        x.M = hi - lo;
        x.nb = (Py_ssize_t)(max_blob + 1);
        x.cam = cam + lo;
        x.blob = blob + lo;
        x.nrm = (const double *)b_nrm.buf + 2 * lo;
        Py_ssize_t before = x.found.n, before_cand = cand.n;
        rc = run(&x);
        if (rc < 0) break;
        for (Py_ssize_t k = before_cand; k < cand.n; k++) {
            ((Cand *)cand.v)[k].p += lo;
            ((Cand *)cand.v)[k].q += lo;
        }
        int32_t *rows = (int32_t *)x.found.v;
        for (Py_ssize_t k = before * nc; k < x.found.n * nc; k++)
            if (rows[k] >= 0) rows[k] += (int32_t)lo;
        for (Py_ssize_t k = before; k < x.found.n; k++) {
            int32_t *v = (int32_t *)vec_push(&fr);
            if (!v) {
                rc = -1;
                break;
            }
            *v = (int32_t)f;
        }
    }
    Py_END_ALLOW_THREADS
    if (rc == -2) {
        PyErr_SetString(PyExc_ValueError, "match_frames: 2^31 or more epipolar pairs in a frame");
        goto done;
    }
    if (rc < 0) {
        PyErr_NoMemory();
        goto done;
    }
    rows_out = PyByteArray_FromStringAndSize(NULL, x.found.n * nc * 8);
    frames_out = PyByteArray_FromStringAndSize(NULL, x.found.n * 8);
    if (!rows_out || !frames_out) goto done;
    int64_t *out = (int64_t *)PyByteArray_AS_STRING(rows_out), *fo = (int64_t *)PyByteArray_AS_STRING(frames_out);
    const int32_t *rows = (const int32_t *)x.found.v, *fv = (const int32_t *)fr.v;
    for (Py_ssize_t k = 0; k < x.found.n * nc; k++) out[k] = rows[k];
    for (Py_ssize_t k = 0; k < x.found.n; k++) fo[k] = fv[k];
    if (want_cand) {
        cand_out = PyByteArray_FromStringAndSize(cand.v ? (const char *)cand.v : "", cand.n * (Py_ssize_t)sizeof(Cand));
        if (!cand_out) goto done;
        res = PyTuple_Pack(3, rows_out, frames_out, cand_out);
    } else {
        res = PyTuple_Pack(2, rows_out, frames_out);
    }
done:
    Py_XDECREF(rows_out);
    Py_XDECREF(frames_out);
    Py_XDECREF(cand_out);
    PyMem_RawFree(x.found.v);
    PyMem_RawFree(fr.v);
    PyMem_RawFree(cand.v);
    PyBuffer_Release(&b_cam);
    PyBuffer_Release(&b_nrm);
    PyBuffer_Release(&b_blob);
    PyBuffer_Release(&b_R);
    PyBuffer_Release(&b_t);
    PyBuffer_Release(&b_C);
    PyBuffer_Release(&b_f);
    PyBuffer_Release(&b_basis);
    PyBuffer_Release(&b_seed);
    PyBuffer_Release(&b_bounds);
    return res;
}

/* ------------------------------------------------------------------ two-view ambiguity */

/* First index of key >= v in the sorted key[0..n). */
static Py_ssize_t lower_bound(const int64_t *key, Py_ssize_t n, int64_t v) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = lo + (hi - lo) / 2;
        if (key[mid] < v) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}

/* triangulate.ghosts.ambiguous_pairs in plain loops (see py_ambiguous). */
static PyObject *py_ambiguous(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b_key, b_cam, b_row, b_nrm, b_R, b_C, b_f, b_p, b_q, b_out;
    int nc;
    double tol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*idw*", &b_key, &b_cam, &b_row, &b_nrm, &b_R, &b_C, &b_f,
                          &b_p, &b_q, &nc, &tol, &b_out))
        return NULL;
    PyObject *res = NULL;
    Py_ssize_t M = b_key.len / 8, k = b_p.len / 8;
    double *d = NULL;
    if (nc < 1 || b_key.len != 8 * M || b_cam.len != 8 * M || b_row.len != 8 * M || b_nrm.len != 16 * M ||
        b_R.len != 72 * (Py_ssize_t)nc || b_C.len != 24 * (Py_ssize_t)nc || b_f.len != 8 * (Py_ssize_t)nc ||
        b_p.len != 8 * k || b_q.len != 8 * k || b_out.len != k) {
        PyErr_SetString(PyExc_ValueError, "ambiguous: array sizes inconsistent");
        goto done;
    }
    const int64_t *key = b_key.buf, *cam = b_cam.buf, *row = b_row.buf, *P = b_p.buf, *Q = b_q.buf;
    const double *nrm = b_nrm.buf, *R = b_R.buf, *C = b_C.buf, *f = b_f.buf;
    for (Py_ssize_t i = 0; i < M; i++)
        if (cam[i] < 0 || cam[i] >= nc || (i && key[i] < key[i - 1])) {
            PyErr_SetString(PyExc_ValueError, "ambiguous: cam out of range or key unsorted");
            goto done;
        }
    for (Py_ssize_t i = 0; i < k; i++)
        if (P[i] < 0 || P[i] >= M || Q[i] < 0 || Q[i] >= M) {
            PyErr_SetString(PyExc_ValueError, "ambiguous: p, q out of range");
            goto done;
        }
    d = PyMem_RawMalloc((size_t)(3 * M + 1) * sizeof(double));
    if (!d) {
        PyErr_NoMemory();
        goto done;
    }
    unsigned char *out = b_out.buf;
    Py_BEGIN_ALLOW_THREADS
    /* unit rays R^T (x, y, 1) / |R^T (x, y, 1)| (ghosts._unit_rays) */
    for (Py_ssize_t i = 0; i < M; i++) {
        const double *Rc = R + 9 * cam[i];
        double x = nrm[2 * i], y = nrm[2 * i + 1], v[3];
        for (int a = 0; a < 3; a++) v[a] = Rc[a] * x + Rc[3 + a] * y + Rc[6 + a];
        double len = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
        for (int a = 0; a < 3; a++) d[3 * i + a] = v[a] / len;
    }
    for (Py_ssize_t h = 0; h < k; h++) {
        int hit = 0;
        for (int dir = 0; dir < 2 && !hit; dir++) {
            int64_t a = dir ? Q[h] : P[h], b = dir ? P[h] : Q[h]; /* the ray of a, b's camera */
            const double *ca = C + 3 * cam[a], *cb = C + 3 * cam[b], *da = d + 3 * a;
            double u0 = cb[0] - ca[0], u1 = cb[1] - ca[1], u2 = cb[2] - ca[2];
            double n0 = u1 * da[2] - u2 * da[1], n1 = u2 * da[0] - u0 * da[2], n2 = u0 * da[1] - u1 * da[0];
            double len = sqrt(n0 * n0 + n1 * n1 + n2 * n2);
            n0 /= len;
            n1 /= len;
            n2 /= len;
            Py_ssize_t lo = lower_bound(key, M, key[b]), hi = lower_bound(key, M, key[b] + 1);
            for (Py_ssize_t r = lo; r < hi && !hit; r++) {
                const double *dr = d + 3 * r;
                double e = fabs(n0 * dr[0] + n1 * dr[1] + n2 * dr[2]) * f[cam[r]];
                if (e <= tol && row[r] != row[b]) hit = 1;
            }
        }
        out[h] = (unsigned char)hit;
    }
    Py_END_ALLOW_THREADS
    res = Py_None;
    Py_INCREF(res);
done:
    PyMem_RawFree(d);
    PyBuffer_Release(&b_key);
    PyBuffer_Release(&b_cam);
    PyBuffer_Release(&b_row);
    PyBuffer_Release(&b_nrm);
    PyBuffer_Release(&b_R);
    PyBuffer_Release(&b_C);
    PyBuffer_Release(&b_f);
    PyBuffer_Release(&b_p);
    PyBuffer_Release(&b_q);
    PyBuffer_Release(&b_out);
    return res;
}

/* ------------------------------------------------------------------ a neighbouring frame's points */

/* triangulate.ghosts._near_in_frame in plain loops: for each point idx[h], whether frame
   frame[idx[h]] + df has points (has[h]) and one of them lies within sqrt(r2) (near[h]).
   frame (N,) int64 ascending, X (N, 3) float64, idx (k,) int64; has, near (k,) uint8 written. */
static PyObject *py_near_in_frame(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b_frame, b_X, b_idx, b_has, b_near;
    long long df;
    double r2;
    if (!PyArg_ParseTuple(args, "y*y*y*Ldw*w*", &b_frame, &b_X, &b_idx, &df, &r2, &b_has, &b_near))
        return NULL;
    PyObject *res = NULL;
    Py_ssize_t N = b_frame.len / 8, k = b_idx.len / 8;
    if (b_frame.len != 8 * N || b_X.len != 24 * N || b_idx.len != 8 * k || b_has.len != k || b_near.len != k) {
        PyErr_SetString(PyExc_ValueError, "near_in_frame: array sizes inconsistent");
        goto done;
    }
    const int64_t *frame = b_frame.buf, *idx = b_idx.buf;
    const double *X = b_X.buf;
    for (Py_ssize_t i = 1; i < N; i++)
        if (frame[i] < frame[i - 1]) {
            PyErr_SetString(PyExc_ValueError, "near_in_frame: frame must be ascending");
            goto done;
        }
    for (Py_ssize_t h = 0; h < k; h++)
        if (idx[h] < 0 || idx[h] >= N) {
            PyErr_SetString(PyExc_ValueError, "near_in_frame: idx out of range");
            goto done;
        }
    unsigned char *has = b_has.buf, *near = b_near.buf;
    Py_BEGIN_ALLOW_THREADS
    Py_ssize_t lo = 0, hi = 0;
    int64_t at = INT64_MIN;
    for (Py_ssize_t h = 0; h < k; h++) {
        const double *p = X + 3 * idx[h];
        int64_t want = frame[idx[h]] + (int64_t)df;
        if (want != at) { /* idx is mostly ascending: the last frame's bounds are reused */
            lo = lower_bound(frame, N, want);
            hi = lo;
            while (hi < N && frame[hi] == want) hi++;
            at = want;
        }
        int hit = 0;
        for (Py_ssize_t r = lo; r < hi && !hit; r++) {
            const double *q = X + 3 * r;
            double e0 = q[0] - p[0], e1 = q[1] - p[1], e2 = q[2] - p[2];
            if (e0 * e0 + e1 * e1 + e2 * e2 <= r2) hit = 1;
        }
        has[h] = (unsigned char)(hi > lo);
        near[h] = (unsigned char)hit;
    }
    Py_END_ALLOW_THREADS
    res = Py_None;
    Py_INCREF(res);
done:
    PyBuffer_Release(&b_frame);
    PyBuffer_Release(&b_X);
    PyBuffer_Release(&b_idx);
    PyBuffer_Release(&b_has);
    PyBuffer_Release(&b_near);
    return res;
}

static PyMethodDef methods[] = {
    {"match", py_match, METH_VARARGS,
     "match(cam, nrm, blob, R, t, centers, focal, dlt_basis, seed_pairs, n_cams, tol_px, near_px, "
     "pair_tol_px, min_sin2, min_support, min_views, max_rounds) -> bytearray of int64 (n_points, n_cams)"},
    {"match_frames", py_match_frames, METH_VARARGS,
     "match_frames(cam, nrm, blob, R, t, centers, focal, dlt_basis, seed_pairs, n_cams, tol_px, near_px, "
     "pair_tol_px, min_sin2, min_support, min_views, max_rounds, bounds) -> (rows, frames): match() of "
     "each frame bounds[f]:bounds[f+1], rows (int64 (n_points, n_cams), observation indices of the whole "
     "table) and the frame f of each (int64), as bytearrays"},
    {"ambiguous", py_ambiguous, METH_VARARGS,
     "ambiguous(key, cam, row, nrm, R, centers, focal, p, q, n_cams, tol_px, out) -> None: "
     "triangulate.ghosts.ambiguous_pairs (writes out, (k,) uint8)"},
    {"near_in_frame", py_near_in_frame, METH_VARARGS,
     "near_in_frame(frame, X, idx, df, r2, has, near) -> None: triangulate.ghosts._near_in_frame "
     "(writes has, near, (k,) uint8)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_match",
                                    "One frame's correspondence search (see _match.c).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__match(void) { return PyModule_Create(&module); }
