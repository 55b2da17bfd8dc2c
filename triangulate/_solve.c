/*
 * triangulate._solve: the labelled triangulation of triangulate.linear, one point at a time in C.
 *
 * The numpy path of triangulate.linear (_solve_block) batches every step over
 * all points; on a frame's ~50 points that is nearly all call overhead. This
 * module does the same arithmetic with a loop over points, each over cameras,
 * on the per-camera parameters directly (no matrix-product bases):
 *
 *   undistort(cams, p, nrm_out, slow_out) -> int
 *       Distorted pixels to undistorted normalised coordinates: the three
 *       Newton steps of triangulate.views.undistort_normalized_fast, then the
 *       residual check. Writes nrm_out; slow_out is 1 where the residual after
 *       the steps is above 1e-12 (finite input): the caller recomputes those by
 *       calib.undistort_normalized. Returns the number of such observations.
 *
 *   hypotheses(cams, p1, p2, n1, n2, max_enumerate, use_alt_out) -> int
 *       triangulate.hypotheses.choose_hypotheses point by point (see py_hypotheses):
 *       which views of each point take their alternative centre.
 *
 *   undistort_rows(cams, cam, xy, nrm_out, slow_out) -> int
 *       The same for observations of mixed cameras (triangulate.views.undistort_rows):
 *       cam (M,) int64 camera indices, xy (M, 2) px, nrm_out (M, 2), slow_out (M,) uint8.
 *
 *   solve(cams, p, nrm, sigma, refine, iterations, tol_m, robust, threshold_px,
 *         covariance, block, per_point, X_out, rms_out, used_out, res_out, cov_out,
 *         n_views_out, status_out) -> (n_bad, n_one)
 *       Per point: the linear solution (DLT rows (x r3 - r1) . X = t1 - x t3
 *       of every seen view, 3x3 normal equations solved in closed form, the
 *       conditioning test |det| > 1e-12 tr^3); if `refine`, Gauss-Newton on
 *       the reprojection error weighted by the per-view 2x2 pixel metric
 *       (F D)^T (F D) / sigma^2 (D the distortion's Jacobian at the
 *       observation), at most `iterations` steps; if `robust`, the points
 *       with a used view off by more than `threshold_px` (or no linear
 *       solution) take the views of the best pair (most inliers, then
 *       smallest error; first pair on ties; none if no pair has 2 inliers)
 *       and are solved again; then the residuals, the RMS over the views
 *       used, (if `covariance`) the inverse of the Gauss-Newton matrix, and
 *       the status code of triangulate.linear.STATUS (0 ok, 1 fewer than 2
 *       views seen, 2 no solution, 3 fewer than 2 views used); the points not
 *       ok are blanked (NaN point, RMS and covariance, no views used).
 *       Returns the number of points not ok and of those with status 1; or
 *       (-1, 0) if a sigma is not positive, (-2, 0) if threshold_px is not,
 *       checked in that order before anything is computed.
 *       Points are processed in blocks of `block` (the numpy path's _BLOCK):
 *       with per_point = 0 the Gauss-Newton stop test (every |dx| <= tol_m)
 *       is over the whole block, as in numpy (and over the block's re-solved
 *       points for the robust re-solve), so results match the numpy path to
 *       rounding; with per_point = 1 each point stops on its own step.
 *
 * Argument layouts (every array a C-contiguous float64 buffer unless said;
 * n_cams from `cams`, N from `X_out`):
 *   cams      (n_cams, 21): R (9, row-major, camera-from-world), t (3, m),
 *             fx, fy, cx, cy (px), k1, k2, p1, p2, k3 (OpenCV)
 *   p         (n_cams, N, 2) distorted pixels, NaN = unseen
 *   nrm       (n_cams, N, 2) undistorted normalised coordinates, NaN = unseen
 *             (a view is seen where its x is finite)
 *   sigma     (n_cams, N) px, the 2D noise of each view (weights 1 / sigma^2), or (1,): one for all
 *   X_out     (N, 3) m, written: NaN where not solved
 *   rms_out   (N,) px, written: NaN where no view used
 *   used_out  (n_cams, N) uint8 / bool, written: views used with a finite residual
 *   res_out   (n_cams, N, 2) px, written: observation minus reprojection
 *   cov_out   (N, 3, 3) m^2, written: NaN where not computed or degenerate
 *   n_views_out (N,) int64, status_out (N,) int8, written
 *   nrm_out   (n_cams, N, 2), slow_out (n_cams, N) uint8: undistort's outputs
 * The GIL is released while computing.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define NPAR 21
#define MIN_DET 1e-12
#define NEWTON_STEPS 3
#define VD 5 /* per view of a point in a block: x, y, w00, w01, w11 */

enum { T0 = 9, FX = 12, FY = 13, CX = 14, CY = 15, K1 = 16, K2 = 17, P1 = 18, P2 = 19, K3 = 20 };

typedef struct {
    const double *cam, *p, *nrm, *sig; /* sig: sigma_px */
    Py_ssize_t n; /* points */
    int nc, sig_scalar, refine, iterations, robust, covariance, per_point;
    double tol, thr;
    double *X, *rms, *res, *cov;
    unsigned char *used;
    signed char *status;
    long long *n_views;
    Py_ssize_t n_bad, n_one;
    /* block scratch */
    double *vd, *Xb;
    double *rows, *rb; /* a point's per-view DLT rows; the block's residuals (robust) */
    unsigned char *ub, *kb, *inl, *inl_best, *rv;
    int *vlist;
    Py_ssize_t *grp;
} Ctx;

/* A symmetric 3x3 matrix by its six entries. */
typedef struct {
    double xx, xy, xz, yy, yz, zz;
} Sym3;

/* Solve the symmetric system A x = b by the adjugate; x NULL: no solve. Returns the
 * conditioning test |det| > 1e-12 tr^3; fills cof (the adjugate, row-major 9) and *det. */
static int solve3(const Sym3 *A, const double *b, double *x, double *cof, double *det) {
    double c00 = A->yy * A->zz - A->yz * A->yz, c01 = A->yz * A->xz - A->xy * A->zz;
    double c02 = A->xy * A->yz - A->yy * A->xz, c11 = A->zz * A->xx - A->xz * A->xz;
    double c12 = A->xz * A->xy - A->xx * A->yz, c22 = A->xx * A->yy - A->xy * A->xy;
    double d = A->xx * c00 + A->xy * c01 + A->xz * c02;
    double tr = A->xx + A->yy + A->zz;
    cof[0] = c00;
    cof[1] = cof[3] = c01;
    cof[2] = cof[6] = c02;
    cof[4] = c11;
    cof[5] = cof[7] = c12;
    cof[8] = c22;
    *det = d;
    if (x) {
        x[0] = (c00 * b[0] + c01 * b[1] + c02 * b[2]) / d;
        x[1] = (c01 * b[0] + c11 * b[1] + c12 * b[2]) / d;
        x[2] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) / d;
    }
    return fabs(d) > MIN_DET * (tr * tr * tr);
}

/* Linear solution from the views w (0/1) of one point; NaN if fewer than 2 or ill conditioned. */
static int linear(const Ctx *k, const double *vd, const unsigned char *w, double *X) {
    Sym3 A = {0, 0, 0, 0, 0, 0};
    double b0 = 0, b1 = 0, b2 = 0, cof[9], det;
    int cnt = 0;
    for (int c = 0; c < k->nc; c++) {
        if (!w[c]) continue;
        cnt++;
        const double *R = k->cam + c * NPAR, *t = R + T0;
        double x = vd[c * VD], y = vd[c * VD + 1];
        /* rows (x r3 - r1) . X = t1 - x t3 and (y r3 - r2) . X = t2 - y t3 */
        double u0 = x * R[6] - R[0], u1 = x * R[7] - R[1], u2 = x * R[8] - R[2], hu = t[0] - x * t[2];
        double v0 = y * R[6] - R[3], v1 = y * R[7] - R[4], v2 = y * R[8] - R[5], hv = t[1] - y * t[2];
        A.xx += u0 * u0 + v0 * v0;
        A.xy += u0 * u1 + v0 * v1;
        A.xz += u0 * u2 + v0 * v2;
        A.yy += u1 * u1 + v1 * v1;
        A.yz += u1 * u2 + v1 * v2;
        A.zz += u2 * u2 + v2 * v2;
        b0 += u0 * hu + v0 * hv;
        b1 += u1 * hu + v1 * hv;
        b2 += u2 * hu + v2 * hv;
    }
    double b[3] = {b0, b1, b2};
    int ok = solve3(&A, b, X, cof, &det) && cnt >= 2;
    if (!ok) X[0] = X[1] = X[2] = NAN;
    return ok;
}

/* Projection of X into camera c, distorted pixels; NaN where at or behind the camera. */
static void project(const double *cp, const double *X, double *u) {
    double X0 = X[0], X1 = X[1], X2 = X[2];
    double xc = X0 * cp[0] + X1 * cp[1] + X2 * cp[2] + cp[T0];
    double yc = X0 * cp[3] + X1 * cp[4] + X2 * cp[5] + cp[T0 + 1];
    double zc = X0 * cp[6] + X1 * cp[7] + X2 * cp[8] + cp[T0 + 2];
    double iz = zc > 0 ? 1.0 / zc : NAN;
    double x = xc * iz, y = yc * iz;
    double x2 = x * x, y2 = y * y, xy2 = 2.0 * x * y, r2 = x2 + y2;
    double radial = 1.0 + r2 * (cp[K1] + r2 * (cp[K2] + r2 * cp[K3]));
    u[0] = cp[FX] * (x * radial + cp[P1] * xy2 + cp[P2] * (r2 + 2.0 * x2)) + cp[CX];
    u[1] = cp[FY] * (y * radial + cp[P1] * (r2 + 2.0 * y2) + cp[P2] * xy2) + cp[CY];
}

/* Observation pp minus the projection of X into camera cp, px; NaN where unseen (not projected). */
static void residual(const double *cp, const double *X, const double *pp, double *r) {
    if (isnan(pp[0]) && isnan(pp[1])) {
        r[0] = r[1] = NAN;
        return;
    }
    double pred[2];
    project(cp, X, pred);
    r[0] = pp[0] - pred[0];
    r[1] = pp[1] - pred[1];
}

/* Gauss-Newton normal equations H, g of one point over the views use. With the
 * rows u = r1 - x r3, v = r2 - y r3 of the Jacobian (times 1/z) and the view's
 * metric W: H += (u, v) W (u, v)^T / z^2, g += (u, v) W e / z. */
static void normal_equations(const Ctx *k, const double *vd, const unsigned char *use, const double *X,
                             Sym3 *H, double *g) {
    Sym3 h = {0, 0, 0, 0, 0, 0};
    double g0 = 0, g1 = 0, g2 = 0, X0 = X[0], X1 = X[1], X2 = X[2];
    for (int c = 0; c < k->nc; c++) {
        if (!use[c]) continue;
        const double *R = k->cam + c * NPAR, *t = R + T0, *v = vd + c * VD;
        double zc = X0 * R[6] + X1 * R[7] + X2 * R[8] + t[2];
        if (!(zc > 0)) continue; /* numpy: iz = 0, no weight */
        double xc = X0 * R[0] + X1 * R[1] + X2 * R[2] + t[0];
        double yc = X0 * R[3] + X1 * R[4] + X2 * R[5] + t[1];
        double iz = 1.0 / zc, x = xc * iz, y = yc * iz;
        double e0 = v[0] - x, e1 = v[1] - y, iz2 = iz * iz;
        double a = iz2 * v[2], cc = iz2 * v[3], d = iz2 * v[4];
        double a0 = (v[2] * e0 + v[3] * e1) * iz, a1 = (v[3] * e0 + v[4] * e1) * iz;
        double u0 = R[0] - x * R[6], u1 = R[1] - x * R[7], u2 = R[2] - x * R[8];
        double w0 = R[3] - y * R[6], w1 = R[4] - y * R[7], w2 = R[5] - y * R[8];
        double m0 = a * u0 + cc * w0, m1 = a * u1 + cc * w1, m2 = a * u2 + cc * w2; /* W (u, v) rows */
        double n0 = cc * u0 + d * w0, n1 = cc * u1 + d * w1, n2 = cc * u2 + d * w2;
        h.xx += u0 * m0 + w0 * n0;
        h.xy += u0 * m1 + w0 * n1;
        h.xz += u0 * m2 + w0 * n2;
        h.yy += u1 * m1 + w1 * n1;
        h.yz += u1 * m2 + w1 * n2;
        h.zz += u2 * m2 + w2 * n2;
        g0 += a0 * u0 + a1 * w0;
        g1 += a0 * u1 + a1 * w1;
        g2 += a0 * u2 + a1 * w2;
    }
    *H = h;
    g[0] = g0;
    g[1] = g1;
    g[2] = g2;
}

/* One Gauss-Newton step of point X (in place); returns max |dx| (0 where not solvable). */
static double gn_step(const Ctx *k, const double *vd, const unsigned char *use, double *X) {
    if (!(isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]))) return 0.0; /* numpy: dx = 0 */
    Sym3 H;
    double g[3], dx[3], cof[9], det;
    normal_equations(k, vd, use, X, &H, g);
    if (!solve3(&H, g, dx, cof, &det)) return 0.0;
    double m = 0.0;
    for (int j = 0; j < 3; j++) {
        X[j] += dx[j];
        m = fmax(m, fabs(dx[j]));
    }
    return m;
}

/* Gauss-Newton of the block's points grp[0..m): with one stop test for them all (numpy's),
 * or each point on its own. */
static void gauss_newton(const Ctx *k, const Py_ssize_t *grp, Py_ssize_t m) {
    int nc = k->nc;
    if (k->per_point) {
        for (Py_ssize_t q = 0; q < m; q++) {
            Py_ssize_t i = grp[q];
            for (int it = 0; it < k->iterations; it++)
                if (!(gn_step(k, k->vd + i * nc * VD, k->ub + i * nc, k->Xb + 3 * i) > k->tol)) break;
        }
        return;
    }
    for (int it = 0; it < k->iterations; it++) {
        double mx = 0.0;
        for (Py_ssize_t q = 0; q < m; q++) {
            Py_ssize_t i = grp[q];
            mx = fmax(mx, gn_step(k, k->vd + i * nc * VD, k->ub + i * nc, k->Xb + 3 * i));
        }
        if (!(mx > k->tol)) break;
    }
}

/* The DLT normal equations of view c alone: A (six entries) then b (three), into out (9). */
static void view_rows(const Ctx *k, const double *vd, int c, double *out) {
    const double *R = k->cam + c * NPAR, *t = R + T0;
    double x = vd[c * VD], y = vd[c * VD + 1];
    double u0 = x * R[6] - R[0], u1 = x * R[7] - R[1], u2 = x * R[8] - R[2], hu = t[0] - x * t[2];
    double v0 = y * R[6] - R[3], v1 = y * R[7] - R[4], v2 = y * R[8] - R[5], hv = t[1] - y * t[2];
    out[0] = u0 * u0 + v0 * v0;
    out[1] = u0 * u1 + v0 * v1;
    out[2] = u0 * u2 + v0 * v2;
    out[3] = u1 * u1 + v1 * v1;
    out[4] = u1 * u2 + v1 * v2;
    out[5] = u2 * u2 + v2 * v2;
    out[6] = u0 * hu + v0 * hv;
    out[7] = u1 * hu + v1 * hv;
    out[8] = u2 * hu + v2 * hv;
}

/* The views of point i (block-local) after the robust check, into keep; returns 1 if changed.
 * A point is checked if it has 2 or more views and one off by more than the threshold (a view
 * with a NaN residual, the point behind its camera, has no weight and is skipped) or no
 * solution. Then each pair of its views, in numpy's order (0,1), (0,2), ..., gets a linear
 * solution and a score: inliers
 * (views within the threshold) minus their squared errors over threshold^2 (n_cams + 1), -1
 * under 2 inliers; the first best pair's inliers are kept (none if its score is negative). */
static int robust_views(const Ctx *k, Py_ssize_t s, Py_ssize_t i, unsigned char *keep) {
    int nc = k->nc, nused = 0;
    const double *vd = k->vd + i * nc * VD, *X = k->Xb + 3 * i;
    const unsigned char *u = k->ub + i * nc;
    Py_ssize_t n = k->n, gi = s + i;
    double mx = 0.0, pred[2], *res = k->rb + i * nc * 2;
    for (int c = 0; c < nc; c++) { /* the residuals of every view, kept for the output */
        const double *pp = k->p + 2 * (c * n + gi);
        residual(k->cam + c * NPAR, X, pp, res + 2 * c);
        if (!u[c]) continue;
        k->vlist[nused++] = c;
        double r0 = res[2 * c], r1 = res[2 * c + 1], rn = sqrt(r0 * r0 + r1 * r1);
        if (rn > mx) mx = rn; /* NaN (the point behind that camera, no weight): skipped */
    }
    if (nused < 2) return 0;
    int finite = isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]);
    if (!(mx > k->thr || !finite)) return 0;
    for (int q = 0; q < nused; q++) view_rows(k, vd, k->vlist[q], k->rows + 9 * k->vlist[q]);
    double scale = k->thr * k->thr * (nc + 1), best = -INFINITY, Xp[3], cof[9], det;
    int have = 0;
    for (int a = 0; a < nc; a++)
        for (int b = a + 1; b < nc; b++) {
            if (!(u[a] && u[b])) { /* no solution: score -1 */
                if (-1.0 > best) best = -1.0;
                continue;
            }
            const double *ra = k->rows + 9 * a, *rb = k->rows + 9 * b;
            Sym3 A = {ra[0] + rb[0], ra[1] + rb[1], ra[2] + rb[2],
                      ra[3] + rb[3], ra[4] + rb[4], ra[5] + rb[5]};
            double rhs[3] = {ra[6] + rb[6], ra[7] + rb[7], ra[8] + rb[8]};
            double score = -1.0;
            if (solve3(&A, rhs, Xp, cof, &det)) {
                int count = 0;
                double cost = 0.0;
                for (int c = 0; c < nc; c++) k->inl[c] = 0;
                for (int q = 0; q < nused; q++) { /* branch-free: the views' projections overlap */
                    int c = k->vlist[q];
                    project(k->cam + c * NPAR, Xp, pred);
                    const double *pp = k->p + 2 * (c * n + gi);
                    double d0 = pp[0] - pred[0], d1 = pp[1] - pred[1], e = sqrt(d0 * d0 + d1 * d1);
                    int in = e <= k->thr;
                    k->inl[c] = (unsigned char)in;
                    count += in;
                    cost += in ? e * e : 0.0;
                }
                if (count >= 2) score = count - cost / scale;
            }
            if (score > best) { /* np.argmax: the first of equal scores */
                best = score;
                have = score >= 0;
                if (have)
                    for (int c = 0; c < nc; c++) k->inl_best[c] = k->inl[c];
            }
        }
    int changed = 0;
    for (int c = 0; c < nc; c++) {
        keep[c] = have ? k->inl_best[c] : 0;
        changed |= keep[c] != u[c];
    }
    return changed;
}

/* Pixel metric of one view: (F D)^T (F D) * iv at the observation (x, y), as three values. */
static void pixel_metric(const double *cp, double x, double y, double iv, double *w) {
    double k1 = cp[K1], k2 = cp[K2], p1 = cp[P1], p2 = cp[P2], k3 = cp[K3];
    double r2 = x * x + y * y;
    double radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    double drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
    double a = cp[FX] * (radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x);
    double b0 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y;
    double b = cp[FX] * b0, c = cp[FY] * b0;
    double d = cp[FY] * (radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x);
    w[0] = (a * a + c * c) * iv;
    w[1] = (a * b + c * d) * iv;
    w[2] = (b * b + d * d) * iv;
}

static void solve_block(Ctx *k, Py_ssize_t s, Py_ssize_t e) {
    int nc = k->nc;
    Py_ssize_t n = k->n, m = e - s, ng = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        Py_ssize_t gi = s + i;
        double *vd = k->vd + i * nc * VD;
        unsigned char *u = k->ub + i * nc;
        for (int c = 0; c < nc; c++) {
            const double *q = k->nrm + 2 * (c * n + gi);
            double x = q[0], y = q[1];
            u[c] = isfinite(x) != 0;
            double sg = k->sig_scalar ? k->sig[0] : k->sig[c * n + gi], iv = 1.0 / (sg * sg);
            if (u[c]) /* unseen views never weigh */
                pixel_metric(k->cam + c * NPAR, x, isnan(y) ? 0.0 : y, iv, vd + c * VD + 2);
            vd[c * VD] = u[c] ? x : 0.0;
            vd[c * VD + 1] = u[c] ? y : 0.0;
        }
        linear(k, vd, u, k->Xb + 3 * i);
        k->grp[i] = i;
    }
    if (k->refine) gauss_newton(k, k->grp, m);
    if (k->robust) {
        unsigned char *keep = k->kb; /* a point's new views */
        for (Py_ssize_t i = 0; i < m; i++) {
            k->rv[i] = 1; /* its residuals are in rb */
            if (robust_views(k, s, i, keep)) {
                k->rv[i] = 0;
                unsigned char *u = k->ub + i * nc;
                for (int c = 0; c < nc; c++) u[c] = keep[c];
                linear(k, k->vd + i * nc * VD, u, k->Xb + 3 * i);
                k->grp[ng++] = i;
            }
        }
        if (k->refine && ng) gauss_newton(k, k->grp, ng);
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        Py_ssize_t gi = s + i;
        double *X = k->Xb + 3 * i, sum = 0.0;
        unsigned char *u = k->ub + i * nc;
        int cnt = 0;
        int kept = k->robust && k->rv[i];
        for (int c = 0; c < nc; c++) {
            double *r = k->res + 2 * (c * n + gi);
            if (kept) {
                r[0] = k->rb[(i * nc + c) * 2];
                r[1] = k->rb[(i * nc + c) * 2 + 1];
            } else {
                residual(k->cam + c * NPAR, X, k->p + 2 * (c * n + gi), r);
            }
            u[c] = u[c] && isfinite(r[0]) && isfinite(r[1]);
            k->used[c * n + gi] = u[c];
            if (u[c]) {
                sum += r[0] * r[0] + r[1] * r[1];
                cnt++;
            }
        }
        int seen = 0;
        for (int c = 0; c < nc; c++) seen += isfinite(k->p[2 * (c * n + gi)]) != 0;
        int st = isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]) ? 0 : 2;
        if (seen >= 2 && cnt < 2) st = 3;
        if (seen < 2) st = 1;
        k->status[gi] = (signed char)st;
        k->n_bad += st != 0;
        k->n_one += st == 1;
        double *cv = k->cov + 9 * gi;
        for (int j = 0; j < 9; j++) cv[j] = NAN;
        if (st) { /* not triangulated: blanked */
            for (int c = 0; c < nc; c++) k->used[c * n + gi] = 0;
            for (int j = 0; j < 3; j++) k->X[3 * gi + j] = NAN;
            k->rms[gi] = NAN;
            k->n_views[gi] = 0;
            continue;
        }
        k->n_views[gi] = cnt;
        k->rms[gi] = sqrt(sum / cnt);
        for (int j = 0; j < 3; j++) k->X[3 * gi + j] = X[j];
        if (k->covariance) {
            Sym3 H;
            double g[3], cof[9], det;
            normal_equations(k, k->vd + i * nc * VD, u, X, &H, g);
            if (solve3(&H, NULL, NULL, cof, &det)) {
                double inv = 1.0 / det;
                for (int j = 0; j < 9; j++) cv[j] = cof[j] * inv;
            }
        }
    }
}

static int check_len(const Py_buffer *b, Py_ssize_t items, Py_ssize_t size, const char *name) {
    if (b->len != items * size) {
        PyErr_Format(PyExc_ValueError, "_solve: %s has %zd bytes, expected %zd", name, b->len, items * size);
        return -1;
    }
    return 0;
}

static int cam_count(const Py_buffer *b) {
    if (b->len <= 0 || b->len % (NPAR * 8)) {
        PyErr_SetString(PyExc_ValueError, "_solve: cams must be (n_cams, 21) float64");
        return -1;
    }
    return (int)(b->len / (NPAR * 8));
}

static PyObject *py_solve(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bc, bp, bn, bi, bX, br, bu, bres, bcov, bnv, bst;
    int refine, iterations, robust, covariance, per_point;
    double tol, thr;
    Py_ssize_t block;
    if (!PyArg_ParseTuple(args, "y*y*y*y*pidpdpnpw*w*w*w*w*w*w*", &bc, &bp, &bn, &bi, &refine, &iterations,
                          &tol, &robust, &thr, &covariance, &block, &per_point, &bX, &br, &bu, &bres, &bcov,
                          &bnv, &bst))
        return NULL;
    Py_buffer *all[11] = {&bc, &bp, &bn, &bi, &bX, &br, &bu, &bres, &bcov, &bnv, &bst};
    PyObject *ret = NULL;
    Ctx k = {0};
    int nc = cam_count(&bc);
    if (nc < 0) goto done;
    Py_ssize_t n = bX.len / 24;
    if (check_len(&bp, nc * n * 2, 8, "p") || check_len(&bn, nc * n * 2, 8, "nrm") ||
        check_len(&bX, n * 3, 8, "X_out") || check_len(&br, n, 8, "rms_out") ||
        check_len(&bu, nc * n, 1, "used_out") ||
        check_len(&bres, nc * n * 2, 8, "res_out") || check_len(&bcov, n * 9, 8, "cov_out") ||
        check_len(&bnv, n, 8, "n_views_out") || check_len(&bst, n, 1, "status_out"))
        goto done;
    if (bi.len != 8 && check_len(&bi, nc * n, 8, "sigma")) goto done;
    const double *sg = bi.buf;
    /* (every value of an empty broadcast is fine, as numpy's all() of nothing) */
    Py_ssize_t nsg = bi.len == 8 ? (nc * n > 0 ? 1 : 0) : nc * n;
    for (Py_ssize_t j = 0; j < nsg; j++)
        if (!(sg[j] > 0)) {
            ret = Py_BuildValue("nn", (Py_ssize_t)-1, (Py_ssize_t)0);
            goto done;
        }
    if (!(thr > 0)) {
        ret = Py_BuildValue("nn", (Py_ssize_t)-2, (Py_ssize_t)0);
        goto done;
    }
    if (block < 1) {
        PyErr_SetString(PyExc_ValueError, "_solve: block must be >= 1");
        goto done;
    }
    if (iterations < 0) iterations = 0; /* numpy: range(iterations) */
    k.cam = bc.buf;
    k.p = bp.buf;
    k.nrm = bn.buf;
    k.sig = bi.buf;
    k.sig_scalar = bi.len == 8;
    k.n = n;
    k.nc = nc;
    k.refine = refine;
    k.iterations = iterations;
    k.tol = tol;
    k.robust = robust;
    k.thr = thr;
    k.covariance = covariance;
    k.per_point = per_point;
    k.X = bX.buf;
    k.rms = br.buf;
    k.used = bu.buf;
    k.res = bres.buf;
    k.cov = bcov.buf;
    k.n_views = bnv.buf;
    k.status = bst.buf;
    Py_ssize_t B = n < block ? n : block;
    if (B < 1) B = 1;
    k.vd = malloc((size_t)(B * nc * VD) * sizeof(double));
    k.Xb = malloc((size_t)(B * 3) * sizeof(double));
    k.ub = malloc((size_t)(B * nc));
    k.kb = malloc((size_t)nc);
    k.inl = malloc((size_t)nc);
    k.inl_best = malloc((size_t)nc);
    k.grp = malloc((size_t)B * sizeof(Py_ssize_t));
    k.rows = malloc((size_t)(9 * nc) * sizeof(double));
    k.rb = malloc((size_t)(B * nc * 2) * sizeof(double));
    k.rv = malloc((size_t)B);
    k.vlist = malloc((size_t)nc * sizeof(int));
    if (!k.vd || !k.Xb || !k.ub || !k.kb || !k.inl || !k.inl_best || !k.grp || !k.rows || !k.vlist || !k.rb ||
        !k.rv) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t s = 0; s < n; s += block) solve_block(&k, s, s + block < n ? s + block : n);
    Py_END_ALLOW_THREADS
    ret = Py_BuildValue("nn", k.n_bad, k.n_one);
done:
    free(k.vd);
    free(k.Xb);
    free(k.ub);
    free(k.kb);
    free(k.inl);
    free(k.inl_best);
    free(k.grp);
    free(k.rows);
    free(k.rb);
    free(k.rv);
    free(k.vlist);
    for (int q = 0; q < 11; q++) PyBuffer_Release(all[q]);
    return ret;
}

/* undistort_normalized_fast of LANES observations at once (independent chains that the
 * processor overlaps), observation l of camera cps[l], pixels px[2 l], px[2 l + 1]: three Newton
 * steps from the distorted point, then the residual check. slow[l] = 1 where the residual is
 * above 1e-12 (finite input). */
#define LANES 4
static void undistort_lanes(const double *const *cps, const double *px, double *out, unsigned char *slow,
                            int m) {
    double xd[LANES], yd[LANES], x[LANES], y[LANES], ex[LANES], ey[LANES];
    for (int l = 0; l < m; l++) {
        const double *cp = cps[l];
        xd[l] = x[l] = (px[2 * l] - cp[CX]) / cp[FX];
        yd[l] = y[l] = (px[2 * l + 1] - cp[CY]) / cp[FY];
    }
    for (int step = 0; step <= NEWTON_STEPS; step++)
        for (int l = 0; l < m; l++) {
            const double *cp = cps[l];
            double k1 = cp[K1], k2 = cp[K2], p1 = cp[P1], p2 = cp[P2], k3 = cp[K3];
            double tp1 = 2.0 * p1, tp2 = 2.0 * p2;
            double xl = x[l], yl = y[l];
            double x2 = xl * xl, y2 = yl * yl, xy = xl * yl, r2 = x2 + y2;
            double radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            double e0 = xl * radial + tp1 * xy + p2 * r2 + tp2 * x2 - xd[l];
            double e1 = yl * radial + p1 * r2 + tp1 * y2 + tp2 * xy - yd[l];
            ex[l] = e0;
            ey[l] = e1;
            if (step == NEWTON_STEPS) continue;
            double drad2 = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2));
            double a = radial + x2 * drad2 + tp1 * yl + 6.0 * p2 * xl;
            double b = xy * drad2 + tp1 * xl + tp2 * yl;
            double d = radial + y2 * drad2 + 6.0 * p1 * yl + tp2 * xl;
            double det = a * d - b * b;
            x[l] = xl - (d * e0 - b * e1) / det;
            y[l] = yl - (a * e1 - b * e0) / det;
        }
    for (int l = 0; l < m; l++) {
        out[2 * l] = x[l];
        out[2 * l + 1] = y[l];
        slow[l] = !(fabs(ex[l]) + fabs(ey[l]) <= 1e-12) && isfinite(xd[l]) && isfinite(yd[l]);
    }
}

static PyObject *py_undistort(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bc, bp, bo, bs;
    if (!PyArg_ParseTuple(args, "y*y*w*w*", &bc, &bp, &bo, &bs)) return NULL;
    PyObject *ret = NULL;
    int nc = cam_count(&bc);
    if (nc < 0) goto done;
    Py_ssize_t n = bs.len / nc;
    if (bs.len % nc || check_len(&bp, nc * n * 2, 8, "p") || check_len(&bo, nc * n * 2, 8, "nrm_out")) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "_solve: slow_out must be (n_cams, N) uint8");
        goto done;
    }
    const double *cam = bc.buf, *p = bp.buf;
    double *o = bo.buf;
    unsigned char *slow = bs.buf;
    Py_ssize_t count = 0;
    Py_BEGIN_ALLOW_THREADS
    for (int c = 0; c < nc; c++) {
        const double *cps[LANES];
        for (int l = 0; l < LANES; l++) cps[l] = cam + c * NPAR;
        for (Py_ssize_t i = 0; i < n; i += LANES) {
            Py_ssize_t j = c * n + i;
            undistort_lanes(cps, p + 2 * j, o + 2 * j, slow + j, n - i < LANES ? (int)(n - i) : LANES);
        }
    }
    for (Py_ssize_t j = 0; j < nc * n; j++) count += slow[j];
    Py_END_ALLOW_THREADS
    ret = PyLong_FromSsize_t(count);
done:
    PyBuffer_Release(&bc);
    PyBuffer_Release(&bp);
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bs);
    return ret;
}

static PyObject *py_undistort_rows(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bc, bi, bp, bo, bs;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*", &bc, &bi, &bp, &bo, &bs)) return NULL;
    PyObject *ret = NULL;
    int nc = cam_count(&bc);
    if (nc < 0) goto done;
    Py_ssize_t m = bs.len;
    if (check_len(&bi, m, 8, "cam") || check_len(&bp, m * 2, 8, "xy") || check_len(&bo, m * 2, 8, "nrm_out"))
        goto done;
    const double *cam = bc.buf, *p = bp.buf;
    const long long *ci = bi.buf;
    for (Py_ssize_t j = 0; j < m; j++)
        if (ci[j] < 0 || ci[j] >= nc) {
            PyErr_SetString(PyExc_ValueError, "_solve: camera index out of range");
            goto done;
        }
    double *o = bo.buf;
    unsigned char *slow = bs.buf;
    Py_ssize_t count = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i += LANES) {
        const double *cps[LANES];
        int w = m - i < LANES ? (int)(m - i) : LANES;
        for (int l = 0; l < w; l++) cps[l] = cam + ci[i + l] * NPAR;
        undistort_lanes(cps, p + 2 * i, o + 2 * i, slow + i, w);
    }
    for (Py_ssize_t j = 0; j < m; j++) count += slow[j];
    Py_END_ALLOW_THREADS
    ret = PyLong_FromSsize_t(count);
done:
    PyBuffer_Release(&bc);
    PyBuffer_Release(&bi);
    PyBuffer_Release(&bp);
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bs);
    return ret;
}


/* ------------------------------------------------------------------ occlusion hypotheses */

/* Linear solution of one point from its views' normalised coordinates xy[2 c] (NaN x: unseen),
 * as triangulate.linear.linear_points (NaN and 0 if fewer than 2 views or ill conditioned). */
static int linear_xy(const double *cams, int nc, const double *xy, double *X) {
    Sym3 A = {0, 0, 0, 0, 0, 0};
    double b[3] = {0, 0, 0}, cof[9], det;
    int cnt = 0;
    for (int c = 0; c < nc; c++) {
        double x = xy[2 * c], y = xy[2 * c + 1];
        if (!isfinite(x)) continue;
        cnt++;
        const double *R = cams + c * NPAR, *t = R + T0;
        double u0 = x * R[6] - R[0], u1 = x * R[7] - R[1], u2 = x * R[8] - R[2], hu = t[0] - x * t[2];
        double v0 = y * R[6] - R[3], v1 = y * R[7] - R[4], v2 = y * R[8] - R[5], hv = t[1] - y * t[2];
        A.xx += u0 * u0 + v0 * v0;
        A.xy += u0 * u1 + v0 * v1;
        A.xz += u0 * u2 + v0 * v2;
        A.yy += u1 * u1 + v1 * v1;
        A.yz += u1 * u2 + v1 * v2;
        A.zz += u2 * u2 + v2 * v2;
        b[0] += u0 * hu + v0 * hv;
        b[1] += u1 * hu + v1 * hv;
        b[2] += u2 * hu + v2 * hv;
    }
    int ok = solve3(&A, b, X, cof, &det) && cnt >= 2;
    if (!ok) X[0] = X[1] = X[2] = NAN;
    return ok;
}

/* hypotheses(cams, p1, p2, n1, n2, max_enumerate, use_alt_out) -> number of ambiguous points
 *
 * triangulate.hypotheses.choose_hypotheses, point by point: p1, p2 (n_cams, N, 2) px, the
 * primary and alternative centres (NaN: unseen / no alternative); n1, n2 the same undistorted
 * to normalised coordinates. A view is ambiguous where both p1 and p2 are finite. A point of
 * k ambiguous views, 0 < k <= max_enumerate, takes the combination (bit j of the combination:
 * the alternative in its j-th ambiguous view, cameras in order) whose linear solution has the
 * smallest reprojection RMS in distorted px over its seen views (infinite where not solved or
 * behind a camera; ties to the lowest combination, 0 = all primary); with more, each
 * ambiguous view takes its alternative where it lies nearer the projection of the point solved
 * from the unambiguous views. use_alt_out (n_cams, N) uint8, written. */
static PyObject *py_hypotheses(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bc, b1, b2, bn1, bn2, bo;
    int max_enum;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*iw*", &bc, &b1, &b2, &bn1, &bn2, &max_enum, &bo)) return NULL;
    PyObject *ret = NULL;
    int nc = cam_count(&bc);
    if (nc < 0) goto done;
    if (nc > 62 || max_enum < 0 || max_enum > 20) {
        PyErr_SetString(PyExc_ValueError, "_solve.hypotheses: at most 62 cameras, max_enumerate in 0..20");
        goto done;
    }
    Py_ssize_t n = bo.len / nc;
    if (bo.len % nc || check_len(&b1, nc * n * 2, 8, "p1") || check_len(&b2, nc * n * 2, 8, "p2") ||
        check_len(&bn1, nc * n * 2, 8, "n1") || check_len(&bn2, nc * n * 2, 8, "n2")) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "_solve: use_alt_out must be (n_cams, N) uint8");
        goto done;
    }
    const double *cams = bc.buf, *p1 = b1.buf, *p2 = b2.buf, *q1 = bn1.buf, *q2 = bn2.buf;
    unsigned char *out = bo.buf;
    Py_ssize_t n_amb = 0;
    Py_BEGIN_ALLOW_THREADS
    double xy[2 * 64], X[3], u[2];
    int amb[64];
    memset(out, 0, (size_t)(nc * n));
    for (Py_ssize_t i = 0; i < n; i++) {
        int k = 0;
        for (int c = 0; c < nc; c++) {
            Py_ssize_t j = c * n + i;
            if (isfinite(p2[2 * j]) && isfinite(p1[2 * j])) amb[k++] = c;
        }
        if (!k) continue;
        n_amb++;
        if (k <= max_enum) {
            double best_rms = INFINITY;
            long best = 0;
            for (long combo = 0; combo < (1L << k); combo++) {
                int r = 0;
                for (int c = 0; c < nc; c++) {
                    Py_ssize_t j = c * n + i;
                    int alt = r < k && amb[r] == c ? (int)((combo >> r++) & 1) : 0;
                    const double *q = alt ? q2 : q1;
                    xy[2 * c] = q[2 * j];
                    xy[2 * c + 1] = q[2 * j + 1];
                }
                if (!linear_xy(cams, nc, xy, X)) continue; /* rms infinite */
                double sum = 0.0;
                int seen = 0;
                r = 0;
                for (int c = 0; c < nc; c++) {
                    Py_ssize_t j = c * n + i;
                    int alt = r < k && amb[r] == c ? (int)((combo >> r++) & 1) : 0;
                    const double *p = alt ? p2 : p1;
                    if (!isfinite(p[2 * j])) continue;
                    project(cams + c * NPAR, X, u);
                    double ex = p[2 * j] - u[0], ey = p[2 * j + 1] - u[1];
                    sum += ex * ex + ey * ey;
                    seen++;
                }
                double rms = sqrt(sum / seen);
                if (rms < best_rms) { /* NaN (behind a camera) never wins */
                    best_rms = rms;
                    best = combo;
                }
            }
            for (int r = 0; r < k; r++) out[amb[r] * n + i] = (unsigned char)((best >> r) & 1);
        } else {
            int r = 0;
            for (int c = 0; c < nc; c++) {
                Py_ssize_t j = c * n + i;
                int a = r < k && amb[r] == c;
                r += a;
                xy[2 * c] = a ? NAN : q1[2 * j];
                xy[2 * c + 1] = a ? NAN : q1[2 * j + 1];
            }
            linear_xy(cams, nc, xy, X);
            for (int r2 = 0; r2 < k; r2++) {
                int c = amb[r2];
                Py_ssize_t j = c * n + i;
                project(cams + c * NPAR, X, u);
                double d0 = hypot(p1[2 * j] - u[0], p1[2 * j + 1] - u[1]);
                double d1 = hypot(p2[2 * j] - u[0], p2[2 * j + 1] - u[1]);
                out[j] = d1 < d0;
            }
        }
    }
    Py_END_ALLOW_THREADS
    ret = PyLong_FromSsize_t(n_amb);
done:
    PyBuffer_Release(&bc);
    PyBuffer_Release(&b1);
    PyBuffer_Release(&b2);
    PyBuffer_Release(&bn1);
    PyBuffer_Release(&bn2);
    PyBuffer_Release(&bo);
    return ret;
}

static PyMethodDef methods[] = {
    {"solve", py_solve, METH_VARARGS,
     "solve(cams, p, nrm, sigma, refine, iterations, tol_m, robust, threshold_px, covariance, block, "
     "per_point, X_out, rms_out, used_out, res_out, cov_out, n_views_out, status_out) -> (n_bad, n_one) "
     "(writes the outputs)"},
    {"undistort", py_undistort, METH_VARARGS,
     "undistort(cams, p, nrm_out, slow_out) -> number of observations to recompute (slow_out = 1)"},
    {"undistort_rows", py_undistort_rows, METH_VARARGS,
     "undistort_rows(cams, cam, xy, nrm_out, slow_out) -> number of observations to recompute"},
    {"hypotheses", py_hypotheses, METH_VARARGS,
     "hypotheses(cams, p1, p2, n1, n2, max_enumerate, use_alt_out) -> number of points with an "
     "ambiguous view (writes use_alt_out)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_solve",
                                    "Labelled triangulation, one point at a time (see _solve.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__solve(void) { return PyModule_Create(&module); }
