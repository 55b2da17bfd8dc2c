/*
 * detect._cutdisc: the cut-disc model of detect.cut_disc, its normal equations and the
 * batched Levenberg-Marquardt fit, one window at a time in double precision.
 *
 *   model(p, xs, ys, blur, c, n_samples, out) -> None
 *       mu (k, S, S) of the k windows' models p (k, q), q = 7, 9 or 10.
 *
 *   normal(p, xs, ys, data, sw, blur, c, n_samples, H, g, cost) -> None
 *       The weighted normal matrix H (k, q, q) = J' J, the gradient g (k, q) = J' r and
 *       the cost r' r of the weighted residuals r = sw * (data - mu).
 *
 *   cost(p, xs, ys, data, sw, blur, c, n_samples, out) -> None
 *       The cost r' r alone (k,).
 *
 *   asymmetry(data, sw, mask, background, theta, xs, ys, out) -> None
 *       The third moment of each window's light along theta in standard deviations, as
 *       detect.motion_blur_test.asymmetry (mask uint8).
 *
 *   windows(values, mask, others, data, ring, use, k, S) -> None
 *       The pixels of detect.occlusion_test's windows: data (values, 0 where not finite),
 *       ring (finite, 2 px or more from the blob and from other blobs, not another's) and
 *       use (finite, not within 2 px of another blob unless the blob's own), the 2 px
 *       dilations taken over the windows stacked as one image (k S rows), as OpenCV's
 *       dilate of that stack gives them (uint8 masks in and out).
 *
 *   prepare(data, ring, mask, use, background, v_pool, sat, v, top, contrast) -> None
 *       Each window's noise and the pixels the fits use (detect.occlusion_test): the
 *       ring's MAD variance (at least 1/12; v_pool where the ring has fewer than 16
 *       pixels), the blob's brightest pixel, the clipped core left out of `use` (in place:
 *       the dtype's maximum `sat`, or a plateau of 3 pixels or more within max(1, 2 sigma,
 *       2 % of the contrast) of the top) and the contrast max(data - background, 0).
 *
 *   centre_sigma(p, xs, ys, sw, scale, blur, c, n_samples, out) -> None
 *       sqrt(scale / 2 (C_00 + C_11)) of the covariance C = (J' J)^-1 of each fit (NaN where
 *       J' J is not finite or its determinant not positive): the centre's sigma per axis.
 *
 *   lm(p, data, sw, xs, ys, lower, upper, free, blur, c, n_samples, iterations,
 *      cost, lam, active) -> None
 *       Up to `iterations` Levenberg-Marquardt steps of every window still `active`,
 *       in place on p (k, q), cost (k,), lam (k,) and active (k,) uint8: the same
 *       steps, bounds and stopping rules as the numpy path of detect.cut_disc
 *       (fit_cut_discs). The parameters are clipped to their bounds and the cost of
 *       every window (active or not) is computed at entry, so that the fit can be
 *       resumed with new weights.
 *
 * The model: mu = b + A P(r) E(t), P = sig((R - r) / s) (1 - c r^2 / R^2), E = sig(-t / s),
 * t = (x - x0) cos(theta) + (y - y0) sin(theta) - d, sig(z) = 1 / (1 + exp(-1.702 z));
 * with 9 or 10 parameters and n_samples > 1 (or 10 parameters) the mean of n_samples cut
 * discs spread evenly along the blur vector (lx, ly), the tenth parameter the blur s.
 * Every array is C-contiguous float64 (active: uint8), allocated by the caller.
 * Pixels of zero weight are skipped.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define QMAX 10
#define LOGISTIC 1.702

typedef struct {
    int q, ns;
    double blur, c;
    double ct, st; /* cos and sin of the window's edge direction (set per window) */
} Model;

static inline double sigm(double z) { return 1.0 / (1.0 + exp(-LOGISTIC * z)); }

/* The model and (with jac != NULL) its q derivatives at one pixel (dx, dy from the centre). */
static inline double pixel(const double *p, const Model *m, double dx, double dy, double *jac) {
    const int q = m->q;
    const double A = p[2], b = p[3], R = p[4], ct = m->ct, st = m->st, d = p[6];
    const double R2 = R * R, c = m->c;
    if (q >= 9 && (m->ns > 1 || q == 10)) {
        const int n = m->ns;
        const double lx = p[7], ly = p[8];
        const double s = q == 10 ? p[9] : m->blur;
        const double k = LOGISTIC / s;
        const int whole = d >= 1e6;
        double M = 0, S0 = 0, S1 = 0, SR = 0, SA0 = 0, SA1 = 0, St = 0, Sd = 0, Ss = 0;
        for (int j = 0; j < n; j++) {
            const double a = (j + 0.5) / n - 0.5;
            const double dxj = dx - a * lx, dyj = dy - a * ly;
            const double r2 = dxj * dxj + dyj * dyj, r = sqrt(r2);
            const double F = sigm((R - r) / s), L = 1.0 - (c / R2) * r2, P = F * L;
            double E = 1.0, t = 0.0;
            if (!whole) {
                t = dxj * ct + dyj * st - d;
                E = sigm(-t / s);
            }
            M += P * E;
            if (jac) {
                const double g = k * F * (1.0 - F);
                const double dPdr_r = -g * L / (r > 1e-9 ? r : 1e-9) - F * (2.0 * c / R2);
                const double u = E * dPdr_r;
                double jx = -u * dxj, jy = -u * dyj, APd = 0.0;
                if (!whole) {
                    APd = -k * P * E * (1.0 - E);
                    jx -= APd * ct;
                    jy -= APd * st;
                    St += APd * (dyj * ct - dxj * st);
                    Sd -= APd;
                }
                S0 += jx;
                S1 += jy;
                SA0 += a * jx;
                SA1 += a * jy;
                SR += E * (g * L + F * (2.0 * c / (R2 * R)) * r2);
                if (q == 10) {
                    double ds = -E * L * g * (R - r) / s;
                    if (!whole) ds += APd * (-t / s);
                    Ss += ds;
                }
            }
        }
        M /= n;
        if (jac) {
            const double w = A / n;
            jac[0] = w * S0;
            jac[1] = w * S1;
            jac[2] = M;
            jac[3] = 1.0;
            jac[4] = w * SR;
            jac[5] = w * St;
            jac[6] = w * Sd;
            jac[7] = w * SA0;
            jac[8] = w * SA1;
            if (q == 10) jac[9] = w * Ss;
        }
        return b + A * M;
    }
    const double s = m->blur, k = LOGISTIC / s;
    /* the whole disc (an edge 1e6 px away): E = 1 exactly, as the logistic gives it */
    const double t = dx * ct + dy * st - d;
    const double E = d >= 1e6 ? 1.0 : sigm(-t / s), AE = A * E;
    const double r2 = dx * dx + dy * dy, r = sqrt(r2);
    const double F = sigm((R - r) / s), L = 1.0 - (c / R2) * r2, P = F * L;
    if (jac) {
        const double g = k * F * (1.0 - F);
        const double dPdr_r = -g * L / (r > 1e-9 ? r : 1e-9) - F * (2.0 * c / R2);
        const double APd = -k * A * P * E * (1.0 - E);
        const double u = AE * dPdr_r;
        jac[0] = -u * dx - APd * ct;
        jac[1] = -u * dy - APd * st;
        jac[2] = E * P;
        jac[3] = 1.0;
        jac[4] = AE * (g * L + F * (2.0 * c / (R2 * R)) * r2);
        jac[5] = APd * (dy * ct - dx * st);
        jac[6] = -APd;
        for (int i = 7; i < q; i++) jac[i] = 0.0;
    }
    return b + AE * P;
}

/* Cost, and with H != NULL the normal matrix (upper triangle filled, then mirrored) and
 * gradient, of one window. */
static double window_normal(const double *p, const Model *m0, const double *xs, const double *ys,
                            const double *data, const double *sw, Py_ssize_t S, double *H,
                            double *g) {
    Model mm = *m0;
    const Model *m = &mm;
    mm.ct = cos(p[5]);
    mm.st = sin(p[5]);
    const int q = m->q;
    double jac[QMAX];
    double cost = 0.0;
    if (H) {
        memset(H, 0, sizeof(double) * q * q);
        memset(g, 0, sizeof(double) * q);
    }
    for (Py_ssize_t i = 0; i < S; i++) {
        const double dy = ys[i] - p[1];
        for (Py_ssize_t j = 0; j < S; j++) {
            const double w = sw[i * S + j];
            if (w == 0.0) continue;
            const double dx = xs[j] - p[0];
            const double mu = pixel(p, m, dx, dy, H ? jac : NULL);
            const double r = w * (data[i * S + j] - mu);
            cost += r * r;
            if (H) {
                for (int a = 0; a < q; a++) {
                    const double ja = w * jac[a];
                    g[a] += ja * r;
                    double *row = H + a * q;
                    for (int b = a; b < q; b++) row[b] += ja * w * jac[b];
                }
            }
        }
    }
    if (H)
        for (int a = 0; a < q; a++)
            for (int b = 0; b < a; b++) H[a * q + b] = H[b * q + a];
    return cost;
}

static inline double clip1(double v, double lo, double hi) {
    /* np.clip: NaN stays NaN */
    if (v < lo) return lo;
    if (v > hi) return hi;
    return v;
}

static void clip_params(double *p, const double *lo, const double *hi, int q, int cut, double blur) {
    for (int i = 0; i < q; i++) p[i] = clip1(p[i], lo[i], hi[i]);
    if (cut) p[6] = clip1(p[6], -0.9 * p[4], p[4] + 3.0 * blur);
}

/* Solve A x = b (n x n, A overwritten) by Gaussian elimination with partial pivoting;
 * returns 0 when singular. */
static int solve(double *A, double *b, int n) {
    for (int col = 0; col < n; col++) {
        int piv = col;
        double best = fabs(A[col * n + col]);
        for (int r = col + 1; r < n; r++)
            if (fabs(A[r * n + col]) > best) {
                best = fabs(A[r * n + col]);
                piv = r;
            }
        if (!(best > 0.0)) return 0;
        if (piv != col) {
            for (int j = 0; j < n; j++) {
                double t = A[col * n + j];
                A[col * n + j] = A[piv * n + j];
                A[piv * n + j] = t;
            }
            double t = b[col];
            b[col] = b[piv];
            b[piv] = t;
        }
        for (int r = col + 1; r < n; r++) {
            double f = A[r * n + col] / A[col * n + col];
            if (f == 0.0) continue;
            for (int j = col; j < n; j++) A[r * n + j] -= f * A[col * n + j];
            b[r] -= f * b[col];
        }
    }
    for (int r = n - 1; r >= 0; r--) {
        double v = b[r];
        for (int j = r + 1; j < n; j++) v -= A[r * n + j] * b[j];
        b[r] = v / A[r * n + r];
    }
    return 1;
}

static int get(PyObject *o, Py_buffer *b, Py_ssize_t bytes, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, b, flags) < 0) return 0;
    if (b->len != bytes) {
        PyErr_Format(PyExc_ValueError, "_cutdisc: %s has %zd bytes, expected %zd", name, b->len, bytes);
        PyBuffer_Release(b);
        return 0;
    }
    return 1;
}

static int check_model(Py_ssize_t k, int q, Py_ssize_t S, int ns) {
    if (k < 0 || S < 1 || (q != 7 && q != 9 && q != 10) || ns < 1) {
        PyErr_SetString(PyExc_ValueError, "_cutdisc: bad shape (q must be 7, 9 or 10)");
        return 0;
    }
    return 1;
}

static PyObject *py_model(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *op, *oxs, *oys, *oout;
    Py_ssize_t k, S;
    int q, ns;
    double blur, c;
    if (!PyArg_ParseTuple(args, "OOOOninddi", &op, &oxs, &oys, &oout, &k, &q, &S, &blur, &c, &ns))
        return NULL;
    if (!check_model(k, q, S, ns)) return NULL;
    Py_buffer bp, bx, by, bo;
    if (!get(op, &bp, k * q * 8, 0, "p")) return NULL;
    if (!get(oxs, &bx, k * S * 8, 0, "xs")) goto e1;
    if (!get(oys, &by, k * S * 8, 0, "ys")) goto e2;
    if (!get(oout, &bo, k * S * S * 8, 1, "out")) goto e3;
    Model m = {q, ns, blur, c, 1.0, 0.0};
    const double *P = bp.buf, *X = bx.buf, *Y = by.buf;
    double *out = bo.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t w = 0; w < k; w++) {
        const double *p = P + w * q, *xs = X + w * S, *ys = Y + w * S;
        m.ct = cos(p[5]);
        m.st = sin(p[5]);
        double *o = out + w * S * S;
        for (Py_ssize_t i = 0; i < S; i++) {
            const double dy = ys[i] - p[1];
            for (Py_ssize_t j = 0; j < S; j++) o[i * S + j] = pixel(p, &m, xs[j] - p[0], dy, NULL);
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&bo);
    PyBuffer_Release(&by);
    PyBuffer_Release(&bx);
    PyBuffer_Release(&bp);
    Py_RETURN_NONE;
e3:
    PyBuffer_Release(&by);
e2:
    PyBuffer_Release(&bx);
e1:
    PyBuffer_Release(&bp);
    return NULL;
}

static PyObject *py_normal(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[8];
    Py_ssize_t k, S;
    int q, ns;
    double blur, c;
    if (!PyArg_ParseTuple(args, "OOOOOOOOninddi", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &k, &q, &S, &blur, &c, &ns))
        return NULL;
    if (!check_model(k, q, S, ns)) return NULL;
    /* p, xs, ys, data, sw, H, g, cost */
    const Py_ssize_t bytes[8] = {k * q * 8, k * S * 8, k * S * 8, k * S * S * 8, k * S * S * 8,
                                 k * q * q * 8, k * q * 8, k * 8};
    const char *names[8] = {"p", "xs", "ys", "data", "sw", "H", "g", "cost"};
    Py_buffer b[8];
    int got = 0;
    for (; got < 8; got++)
        if (!get(o[got], &b[got], bytes[got], got >= 5, names[got])) break;
    if (got == 8) {
        Model m = {q, ns, blur, c, 1.0, 0.0};
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t w = 0; w < k; w++) {
            ((double *)b[7].buf)[w] = window_normal(
                (double *)b[0].buf + w * q, &m, (double *)b[1].buf + w * S, (double *)b[2].buf + w * S,
                (double *)b[3].buf + w * S * S, (double *)b[4].buf + w * S * S,
                S, (double *)b[5].buf + w * q * q, (double *)b[6].buf + w * q);
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 8) return NULL;
    Py_RETURN_NONE;
}

/* LM steps of one window (see the module comment). */
static void window_lm(double *p, const Model *m, const double *xs, const double *ys,
                      const double *data, const double *sw, Py_ssize_t S, const double *lo,
                      const double *hi, const double *free, int iterations, double *cost,
                      double *lam, uint8_t *active) {
    const int q = m->q, cut = free[6] > 0;
    double H[QMAX * QMAX], g[QMAX], Ht[QMAX * QMAX], gt[QMAX], A[QMAX * QMAX], delta[QMAX];
    double pt[QMAX];
    clip_params(p, lo, hi, q, cut, m->blur);
    if (!*active) {
        *cost = window_normal(p, m, xs, ys, data, sw, S, NULL, NULL);
        return;
    }
    *cost = window_normal(p, m, xs, ys, data, sw, S, H, g);
    for (int it = 0; it < iterations; it++) {
        double dmax = 0.0, dg[QMAX];
        for (int a = 0; a < q; a++) {
            for (int b = 0; b < q; b++) A[a * q + b] = H[a * q + b] * free[a] * free[b];
            A[a * q + a] += 1.0 - free[a];
            dg[a] = A[a * q + a];
            if (dg[a] > dmax) dmax = dg[a];
            delta[a] = g[a] * free[a];
        }
        for (int a = 0; a < q; a++) {
            double d = dg[a] > 1e-9 * dmax ? dg[a] : 1e-9 * dmax;
            A[a * q + a] += *lam * d;
        }
        int ok = solve(A, delta, q);
        double cost_t = INFINITY;
        if (ok) {
            for (int a = 0; a < q; a++) pt[a] = p[a] + delta[a];
            clip_params(pt, lo, hi, q, cut, m->blur);
            cost_t = window_normal(pt, m, xs, ys, data, sw, S, Ht, gt);
        }
        const int acc = ok && isfinite(cost_t) && cost_t <= *cost;
        const int conv = acc && ((*cost - cost_t <= 0.1 + 3e-4 * cost_t)
                                 || (fabs(delta[0]) < 3e-3 && fabs(delta[1]) < 3e-3));
        if (acc) {
            memcpy(p, pt, sizeof(double) * q);
            memcpy(H, Ht, sizeof(double) * q * q);
            memcpy(g, gt, sizeof(double) * q);
            *cost = cost_t;
            *lam = *lam / 4.0 > 1e-7 ? *lam / 4.0 : 1e-7;
        } else {
            *lam *= 8.0;
        }
        if (conv || *lam >= 1e6) {
            *active = 0;
            return;
        }
    }
}

static PyObject *py_lm(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[11];
    Py_ssize_t k, S;
    int q, ns, iterations;
    double blur, c;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOninddii", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &k, &q, &S, &blur, &c, &ns,
                          &iterations))
        return NULL;
    if (!check_model(k, q, S, ns)) return NULL;
    /* p, data, sw, xs, ys, lower, upper, free, cost, lam, active */
    const Py_ssize_t bytes[11] = {k * q * 8, k * S * S * 8, k * S * S * 8, k * S * 8, k * S * 8,
                                  k * q * 8, k * q * 8, k * q * 8, k * 8, k * 8, k};
    const char *names[11] = {"p", "data", "sw", "xs", "ys", "lower", "upper", "free", "cost",
                             "lam", "active"};
    const int writable[11] = {1, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1};
    Py_buffer b[11];
    int got = 0;
    for (; got < 11; got++)
        if (!get(o[got], &b[got], bytes[got], writable[got], names[got])) break;
    if (got == 11) {
        Model m = {q, ns, blur, c, 1.0, 0.0};
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t w = 0; w < k; w++) {
            window_lm((double *)b[0].buf + w * q, &m, (double *)b[3].buf + w * S,
                      (double *)b[4].buf + w * S, (double *)b[1].buf + w * S * S,
                      (double *)b[2].buf + w * S * S, S, (double *)b[5].buf + w * q,
                      (double *)b[6].buf + w * q, (double *)b[7].buf + w * q, iterations,
                      (double *)b[8].buf + w, (double *)b[9].buf + w, (uint8_t *)b[10].buf + w);
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 11) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_cost(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[6];
    Py_ssize_t k, S;
    int q, ns;
    double blur, c;
    if (!PyArg_ParseTuple(args, "OOOOOOninddi", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &k, &q,
                          &S, &blur, &c, &ns))
        return NULL;
    if (!check_model(k, q, S, ns)) return NULL;
    const Py_ssize_t bytes[6] = {k * q * 8, k * S * 8, k * S * 8, k * S * S * 8, k * S * S * 8, k * 8};
    const char *names[6] = {"p", "xs", "ys", "data", "sw", "out"};
    Py_buffer b[6];
    int got = 0;
    for (; got < 6; got++)
        if (!get(o[got], &b[got], bytes[got], got == 5, names[got])) break;
    if (got == 6) {
        Model m = {q, ns, blur, c, 1.0, 0.0};
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t w = 0; w < k; w++)
            ((double *)b[5].buf)[w] = window_normal(
                (double *)b[0].buf + w * q, &m, (double *)b[1].buf + w * S, (double *)b[2].buf + w * S,
                (double *)b[3].buf + w * S * S, (double *)b[4].buf + w * S * S, S, NULL, NULL);
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 6) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_asymmetry(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[8];
    Py_ssize_t k, S;
    if (!PyArg_ParseTuple(args, "OOOOOOOOnn", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7],
                          &k, &S))
        return NULL;
    if (k < 0 || S < 1) {
        PyErr_SetString(PyExc_ValueError, "_cutdisc: bad shape");
        return NULL;
    }
    /* data, sw, mask, background, theta, xs, ys, out */
    const Py_ssize_t bytes[8] = {k * S * S * 8, k * S * S * 8, k * S * S, k * 8, k * 8, k * S * 8,
                                 k * S * 8, k * 8};
    const char *names[8] = {"data", "sw", "mask", "background", "theta", "xs", "ys", "out"};
    Py_buffer b[8];
    int got = 0;
    for (; got < 8; got++)
        if (!get(o[got], &b[got], bytes[got], got == 7, names[got])) break;
    if (got == 8) {
        for (Py_ssize_t w = 0; w < k; w++) {
            const double *data = (double *)b[0].buf + w * S * S, *sw = (double *)b[1].buf + w * S * S;
            const uint8_t *mask = (uint8_t *)b[2].buf + w * S * S;
            const double bg = ((double *)b[3].buf)[w], th = ((double *)b[4].buf)[w];
            const double *xs = (double *)b[5].buf + w * S, *ys = (double *)b[6].buf + w * S;
            const double ct = cos(th), st = sin(th);
            double W = 0, Wt = 0;
            for (Py_ssize_t i = 0; i < S * S; i++) {
                if (!(sw[i] > 0 && mask[i])) continue;
                const double img = data[i] - bg;
                if (img > 0) {
                    W += img;
                    Wt += img * (xs[i % S] * ct + ys[i / S] * st);
                }
            }
            if (!(W > 1e-9)) W = 1e-9;
            const double tc = Wt / W;
            double m2 = 0, m3 = 0;
            for (Py_ssize_t i = 0; i < S * S; i++) {
                if (!(sw[i] > 0 && mask[i])) continue;
                const double img = data[i] - bg;
                if (img > 0) {
                    const double d = xs[i % S] * ct + ys[i / S] * st - tc;
                    m2 += img * d * d;
                    m3 += img * d * d * d;
                }
            }
            m2 /= W;
            m3 /= W;
            double var = 0;
            for (Py_ssize_t i = 0; i < S * S; i++) {
                if (!(sw[i] > 0 && mask[i])) continue;
                if (data[i] - bg > 0) {
                    const double d = xs[i % S] * ct + ys[i / S] * st - tc;
                    const double infl = (d * d * d - m3 - 3.0 * m2 * d) / W;
                    var += infl * infl / (sw[i] * sw[i]);
                }
            }
            ((double *)b[7].buf)[w] = m3 / sqrt(var);
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 8) return NULL;
    Py_RETURN_NONE;
}

static int cmp_double(const void *a, const void *b) {
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static PyObject *py_prepare(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[9];
    Py_ssize_t k, S;
    double v_pool, sat;
    if (!PyArg_ParseTuple(args, "OOOOOddOOOnn", &o[0], &o[1], &o[2], &o[3], &o[4], &v_pool, &sat,
                          &o[5], &o[6], &o[7], &k, &S))
        return NULL;
    if (k < 0 || S < 1) {
        PyErr_SetString(PyExc_ValueError, "_cutdisc: bad shape");
        return NULL;
    }
    /* data, ring, mask, use (in place), background, v, top, contrast */
    const Py_ssize_t ss = S * S;
    const Py_ssize_t bytes[8] = {k * ss * 8, k * ss, k * ss, k * ss, k * 8, k * 8, k * 8, k * ss * 8};
    const char *names[8] = {"data", "ring", "mask", "use", "background", "v", "top", "contrast"};
    const int writable[8] = {0, 0, 0, 1, 0, 1, 1, 1};
    Py_buffer b[8];
    int got = 0;
    for (; got < 8; got++)
        if (!get(o[got], &b[got], bytes[got], writable[got], names[got])) break;
    double *buf = got == 8 ? (double *)malloc(sizeof(double) * (size_t)(ss > 0 ? ss : 1)) : NULL;
    if (got == 8 && !buf) PyErr_NoMemory();
    if (buf) {
        for (Py_ssize_t w = 0; w < k; w++) {
            const double *data = (double *)b[0].buf + w * ss;
            const uint8_t *ring = (uint8_t *)b[1].buf + w * ss, *mask = (uint8_t *)b[2].buf + w * ss;
            uint8_t *use = (uint8_t *)b[3].buf + w * ss;
            const double bg = ((double *)b[4].buf)[w];
            double *contrast = (double *)b[7].buf + w * ss;
            Py_ssize_t n = 0;
            for (Py_ssize_t i = 0; i < ss; i++)
                if (ring[i]) buf[n++] = data[i] - bg;
            double v = v_pool;
            if (n >= 16) {
                qsort(buf, (size_t)n, sizeof(double), cmp_double);
                const Py_ssize_t half = (n - 1) / 2;
                const double med = buf[half];
                for (Py_ssize_t i = 0; i < n; i++) buf[i] = fabs(buf[i] - med);
                qsort(buf, (size_t)n, sizeof(double), cmp_double);
                const double sd = 1.4826 * buf[half];
                v = sd * sd > 1.0 / 12.0 ? sd * sd : 1.0 / 12.0;
            }
            double top = -INFINITY;
            for (Py_ssize_t i = 0; i < ss; i++) {
                if (mask[i] && data[i] > top) top = data[i];
                const double cn = data[i] - bg;
                contrast[i] = cn > 0.0 ? cn : 0.0;
            }
            double tol = 2.0 * sqrt(v);
            const double rel = 0.02 * (top - bg > 0.0 ? top - bg : 0.0);
            if (rel > tol) tol = rel;
            if (1.0 > tol) tol = 1.0;
            Py_ssize_t flat = 0;
            for (Py_ssize_t i = 0; i < ss; i++)
                if (mask[i] && data[i] >= top - tol) flat++;
            double clip = flat >= 3 ? top - tol : sat;
            if (clip > sat) clip = sat;
            for (Py_ssize_t i = 0; i < ss; i++)
                if (!(data[i] < clip)) use[i] = 0;
            ((double *)b[5].buf)[w] = v;
            ((double *)b[6].buf)[w] = top;
        }
        free(buf);
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 8 || !buf) return NULL;
    Py_RETURN_NONE;
}

/* numpy's det(H) > 0: the sign of the product of an LU elimination's pivots and swaps. */
static int det_positive(const double *H, int n) {
    double A[QMAX * QMAX];
    memcpy(A, H, sizeof(double) * n * n);
    double det = 1.0;
    for (int col = 0; col < n; col++) {
        int piv = col;
        for (int r = col + 1; r < n; r++)
            if (fabs(A[r * n + col]) > fabs(A[piv * n + col])) piv = r;
        if (A[piv * n + col] == 0.0) return 0;
        if (piv != col) {
            for (int j = 0; j < n; j++) {
                double t = A[col * n + j];
                A[col * n + j] = A[piv * n + j];
                A[piv * n + j] = t;
            }
            det = -det;
        }
        det *= A[col * n + col] > 0 ? 1.0 : -1.0;
        for (int r = col + 1; r < n; r++) {
            const double f = A[r * n + col] / A[col * n + col];
            for (int j = col; j < n; j++) A[r * n + j] -= f * A[col * n + j];
        }
    }
    return det > 0;
}

static PyObject *py_centre_sigma(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[6];
    Py_ssize_t k, S;
    int q, ns;
    double blur, c;
    if (!PyArg_ParseTuple(args, "OOOOOOninddi", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &k, &q,
                          &S, &blur, &c, &ns))
        return NULL;
    if (!check_model(k, q, S, ns)) return NULL;
    /* p, xs, ys, sw, scale, out */
    const Py_ssize_t bytes[6] = {k * q * 8, k * S * 8, k * S * 8, k * S * S * 8, k * 8, k * 8};
    const char *names[6] = {"p", "xs", "ys", "sw", "scale", "out"};
    Py_buffer b[6];
    int got = 0;
    for (; got < 6; got++)
        if (!get(o[got], &b[got], bytes[got], got == 5, names[got])) break;
    if (got == 6) {
        Model m = {q, ns, blur, c, 1.0, 0.0};
        double *zeros = (double *)calloc((size_t)(S * S), sizeof(double));
        if (!zeros) {
            PyErr_NoMemory();
            got = -got;
        } else {
            for (Py_ssize_t w = 0; w < k; w++) {
                double H[QMAX * QMAX], g[QMAX], A[QMAX * QMAX], e[QMAX];
                window_normal((double *)b[0].buf + w * q, &m, (double *)b[1].buf + w * S,
                              (double *)b[2].buf + w * S, zeros, (double *)b[3].buf + w * S * S, S,
                              H, g);
                double out = NAN;
                int finite = 1;
                for (int i = 0; i < q * q; i++) finite &= isfinite(H[i]) != 0;
                if (finite && det_positive(H, q)) {
                    double var = 0.0;
                    int ok = 1;
                    for (int col = 0; col < 2 && ok; col++) {
                        memcpy(A, H, sizeof(double) * q * q);
                        for (int i = 0; i < q; i++) e[i] = i == col ? 1.0 : 0.0;
                        ok = solve(A, e, q);
                        if (ok) var += e[col];
                    }
                    if (ok) out = sqrt(0.5 * ((double *)b[4].buf)[w] * var);
                }
                ((double *)b[5].buf)[w] = out;
            }
            free(zeros);
        }
    }
    for (int i = 0; i < (got < 0 ? -got : got); i++) PyBuffer_Release(&b[i]);
    if (got != 6) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_windows(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[6];
    Py_ssize_t k, S;
    if (!PyArg_ParseTuple(args, "OOOOOOnn", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &k, &S))
        return NULL;
    if (k < 0 || S < 1) {
        PyErr_SetString(PyExc_ValueError, "_cutdisc: bad shape");
        return NULL;
    }
    const Py_ssize_t ss = S * S, rows = k * S;
    const Py_ssize_t bytes[6] = {k * ss * 8, k * ss, k * ss, k * ss * 8, k * ss, k * ss};
    const char *names[6] = {"values", "mask", "others", "data", "ring", "use"};
    Py_buffer b[6];
    int got = 0;
    for (; got < 6; got++)
        if (!get(o[got], &b[got], bytes[got], got >= 3, names[got])) break;
    if (got == 6) {
        const double *V = b[0].buf;
        const uint8_t *M = b[1].buf, *O = b[2].buf;
        double *D = b[3].buf;
        uint8_t *RG = b[4].buf, *U = b[5].buf;
        for (Py_ssize_t r = 0; r < rows; r++) {
            const Py_ssize_t r0 = r - 2 > 0 ? r - 2 : 0, r1 = r + 2 < rows - 1 ? r + 2 : rows - 1;
            for (Py_ssize_t j = 0; j < S; j++) {
                const Py_ssize_t j0 = j - 2 > 0 ? j - 2 : 0, j1 = j + 2 < S - 1 ? j + 2 : S - 1;
                int near = 0, near_o = 0;
                for (Py_ssize_t rr = r0; rr <= r1 && !(near && near_o); rr++)
                    for (Py_ssize_t jj = j0; jj <= j1; jj++) {
                        near |= M[rr * S + jj] != 0;
                        near_o |= O[rr * S + jj] != 0;
                    }
                const Py_ssize_t i = r * S + j;
                const int fin = isfinite(V[i]) != 0;
                D[i] = fin ? V[i] : 0.0;
                RG[i] = (uint8_t)(fin && !near && !near_o && !O[i]);
                U[i] = (uint8_t)(fin && !(near_o && !M[i]));
            }
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 6) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"windows", py_windows, METH_VARARGS,
     "windows(values, mask, others, data, ring, use, k, S): the windows' pixels"},
    {"centre_sigma", py_centre_sigma, METH_VARARGS,
     "centre_sigma(p, xs, ys, sw, scale, out, k, q, S, blur, c, n_samples): the centres' sigma"},
    {"prepare", py_prepare, METH_VARARGS,
     "prepare(data, ring, mask, use, background, v_pool, sat, v, top, contrast, k, S): noise and pixels"},
    {"cost", py_cost, METH_VARARGS, "cost(p, xs, ys, data, sw, out, k, q, S, blur, c, n_samples): the costs"},
    {"asymmetry", py_asymmetry, METH_VARARGS,
     "asymmetry(data, sw, mask, background, theta, xs, ys, out, k, S): third moments in sigmas"},
    {"model", py_model, METH_VARARGS, "model(p, xs, ys, out, k, q, S, blur, c, n_samples): the cut discs"},
    {"normal", py_normal, METH_VARARGS,
     "normal(p, xs, ys, data, sw, H, g, cost, k, q, S, blur, c, n_samples): normal equations"},
    {"lm", py_lm, METH_VARARGS,
     "lm(p, data, sw, xs, ys, lower, upper, free, cost, lam, active, k, q, S, blur, c, n_samples, "
     "iterations): Levenberg-Marquardt steps in place"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cutdisc",
                                    "The cut-disc model and its batched fit (see detect.cut_disc).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__cutdisc(void) { return PyModule_Create(&module); }
