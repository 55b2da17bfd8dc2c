/*
 * detect._ellipse: the rim points of detect.rim and the batched direct ellipse fit of
 * detect.ellipse, window by window and group by group.
 *
 *   crossings(values, mask_ok, near, level, x0, y0, x, y, group, delta) -> int
 *       The level crossings of detect.rim.level_crossings of the k windows (values
 *       (k, s, s) float64, NaN outside the image; ok (k, s, s) uint8: a pixel neither in
 *       another blob nor outside; near (k, s, s) uint8: the blob's mask dilated; level (k,)
 *       DN; x0, y0 (k,) int64 the windows' corners), in its order (window by window, the
 *       crossings along rows first, row by row, then along columns, column by column),
 *       into x, y, delta (float64) and group (int64); returns their number (ValueError
 *       when they hold fewer: 4 per pixel of `near` is enough).
 *
 *   fit(x, y, starts, min_points, max_spread, out) -> None
 *       The whole fit of each group (Halir and Flusser's reduction, the closed-form
 *       eigenvector, the ellipse's centre and axes, the Sampson RMS): out (n, 7) =
 *       x, y, semi_major, semi_minor, angle, rms, ok (1 or 0; NaN values where 0).
 *
 * The same arithmetic as the numpy path, point by point (sums in order).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

static int get(PyObject *o, Py_buffer *b, Py_ssize_t bytes, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, b, flags) < 0) return 0;
    if (bytes >= 0 && b->len != bytes) {
        PyErr_Format(PyExc_ValueError, "_ellipse: %s has %zd bytes, expected %zd", name, b->len, bytes);
        PyBuffer_Release(b);
        return 0;
    }
    return 1;
}

static int check_starts(const int64_t *st, Py_ssize_t n, Py_ssize_t m) {
    if (st[0] != 0 || st[n] != m) goto bad;
    for (Py_ssize_t g = 0; g < n; g++)
        if (st[g + 1] < st[g]) goto bad;
    return 1;
bad:
    PyErr_SetString(PyExc_ValueError, "_ellipse: starts must rise from 0 to the number of points");
    return 0;
}

/* The 15 monomial sums -> the 6x6 scatter matrix's blocks (the numpy path's _SCATTER). */
static const int SCATTER[6][6] = {{0, 1, 2, 5, 6, 9}, {1, 2, 3, 6, 7, 10}, {2, 3, 4, 7, 8, 11},
                                  {5, 6, 7, 9, 10, 12}, {6, 7, 8, 10, 11, 13}, {9, 10, 11, 12, 13, 14}};

static double det3(const double m[3][3]) {
    return m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
         - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
         + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
}

/* Largest-eigenvalue eigenvector of M (see detect.ellipse._positive_eigenvector). */
static void positive_eigenvector(const double M[3][3], double out[3]) {
    const double tr = M[0][0] + M[1][1] + M[2][2];
    double tr2 = 0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) tr2 += M[i][j] * M[j][i];
    const double b = -tr, c = 0.5 * (b * b - tr2), d = -det3(M);
    const double p = c - b * b / 3, q = (2 * b * b / 27 - c / 3) * b + d;
    const double rp = sqrt(-p / 3 > 0 ? -p / 3 : 0.0);
    double arg = -q / (2 * rp * rp * rp);
    if (arg < -1.0) arg = -1.0;
    if (arg > 1.0) arg = 1.0;
    double lam = 2 * rp * cos(acos(rp > 0 ? arg : 0.0) / 3) - b / 3;
    for (int it = 0; it < 2; it++) {
        const double df = (3 * lam + 2 * b) * lam + c;
        const double step = (((lam + b) * lam + c) * lam + d) / df;
        if (isfinite(step)) lam -= step;
    }
    double N[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) N[i][j] = M[i][j] - (i == j ? lam : 0.0);
    static const int PA[3] = {0, 0, 1}, PB[3] = {1, 2, 2}, NX[3] = {1, 2, 0}, PV[3] = {2, 0, 1};
    double cands[3][3], best_n = -1.0;
    int best = 0, nan_seen = 0;
    for (int k = 0; k < 3; k++) {
        const double *A = N[PA[k]], *B = N[PB[k]];
        double n2 = 0;
        for (int i = 0; i < 3; i++) {
            cands[k][i] = A[NX[i]] * B[PV[i]] - A[PV[i]] * B[NX[i]];
            n2 += cands[k][i] * cands[k][i];
        }
        if (!nan_seen && isnan(n2)) { /* numpy's argmax picks the first NaN */
            best = k;
            nan_seen = 1;
        } else if (!nan_seen && n2 > best_n) {
            best_n = n2;
            best = k;
        }
    }
    double n2 = 0;
    for (int i = 0; i < 3; i++) n2 += cands[best][i] * cands[best][i];
    const double r = sqrt(n2);
    for (int i = 0; i < 3; i++) out[i] = cands[best][i] / r;
}

/* x = -S3^-1 S2' by Gaussian elimination with partial pivoting (3 right-hand sides). */
static void solve3(double A[3][3], double B[3][3]) {
    for (int col = 0; col < 3; col++) {
        int piv = col;
        for (int r = col + 1; r < 3; r++)
            if (fabs(A[r][col]) > fabs(A[piv][col])) piv = r;
        if (piv != col)
            for (int j = 0; j < 3; j++) {
                double t = A[col][j]; A[col][j] = A[piv][j]; A[piv][j] = t;
                t = B[col][j]; B[col][j] = B[piv][j]; B[piv][j] = t;
            }
        for (int r = col + 1; r < 3; r++) {
            const double f = A[r][col] / A[col][col];
            for (int j = col; j < 3; j++) A[r][j] -= f * A[col][j];
            for (int j = 0; j < 3; j++) B[r][j] -= f * B[col][j];
        }
    }
    for (int r = 2; r >= 0; r--)
        for (int j = 0; j < 3; j++) {
            double v = B[r][j];
            for (int c = r + 1; c < 3; c++) v -= A[r][c] * B[c][j];
            B[r][j] = v / A[r][r];
        }
}

static PyObject *py_fit(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *ox, *oy, *ost, *oout;
    Py_ssize_t min_points;
    double max_spread;
    if (!PyArg_ParseTuple(args, "OOOndO", &ox, &oy, &ost, &min_points, &max_spread, &oout)) return NULL;
    Py_buffer b[4];
    int got = 0;
    if (!get(ox, &b[0], -1, 0, "x")) return NULL;
    got = 1;
    const Py_ssize_t m = b[0].len / 8;
    if (!get(oy, &b[1], m * 8, 0, "y")) goto done;
    got = 2;
    if (!get(ost, &b[2], -1, 0, "starts")) goto done;
    got = 3;
    const Py_ssize_t n = b[2].len / 8 - 1;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "_ellipse: starts is empty");
        goto done;
    }
    if (!get(oout, &b[3], n * 7 * 8, 1, "out")) goto done;
    got = 4;
    const int64_t *st = b[2].buf;
    if (!check_starts(st, n, m)) goto done;
    const double *x = b[0].buf, *y = b[1].buf;
    double *out = b[3].buf;
    const Py_ssize_t need = min_points > 5 ? min_points : 5;
    for (Py_ssize_t g = 0; g < n; g++) {
        const Py_ssize_t i0 = st[g], i1 = st[g + 1], cnt = i1 - i0;
        double *o = out + 7 * g;
        for (int j = 0; j < 6; j++) o[j] = NAN;
        o[6] = 0.0;
        const double c = cnt > 0 ? (double)cnt : 1.0;
        double sx = 0, sy = 0;
        for (Py_ssize_t i = i0; i < i1; i++) {
            sx += x[i];
            sy += y[i];
        }
        const double ax = sx / c, ay = sy / c;
        double ss = 0;
        for (Py_ssize_t i = i0; i < i1; i++) {
            const double u = x[i] - ax, v = y[i] - ay;
            ss += u * u + v * v;
        }
        double s = sqrt(ss / c);
        if (!(s > 0)) s = 1.0;
        double acc[15] = {0};
        for (Py_ssize_t i = i0; i < i1; i++) {
            const double u = (x[i] - ax) / s, v = (y[i] - ay) / s;
            const double u2 = u * u, v2 = v * v, uv = u * v;
            acc[0] += u2 * u2; acc[1] += u2 * uv; acc[2] += u2 * v2; acc[3] += uv * v2;
            acc[4] += v2 * v2; acc[5] += u2 * u; acc[6] += u2 * v; acc[7] += u * v2;
            acc[8] += v2 * v; acc[9] += u2; acc[10] += uv; acc[11] += v2; acc[12] += u;
            acc[13] += v; acc[14] += 1.0;
        }
        double S1[3][3], S2[3][3], S3[3][3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                S1[i][j] = acc[SCATTER[i][j]];
                S2[i][j] = acc[SCATTER[i][j + 3]];
                S3[i][j] = acc[SCATTER[i + 3][j + 3]];
            }
        const double cm = cnt > 1 ? (double)cnt : 1.0;
        if (!(cnt >= need && det3(S3) > 1e-10 * cm * cm * cm)) continue;
        double T[3][3], S3c[3][3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                T[i][j] = S2[j][i]; /* S2' */
                S3c[i][j] = S3[i][j];
            }
        solve3(S3c, T);
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) T[i][j] = -T[i][j];
        double Mr[3][3], M[3][3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double v = S1[i][j];
                for (int k = 0; k < 3; k++) v += S2[i][k] * T[k][j];
                Mr[i][j] = v;
            }
        static const int ROWS[3] = {2, 1, 0};
        static const double SCALE[3] = {0.5, -1.0, 0.5};
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) M[i][j] = Mr[ROWS[i]][j] * SCALE[i];
        double a1[3], K[6];
        positive_eigenvector(M, a1);
        for (int i = 0; i < 3; i++) {
            K[i] = a1[i];
            K[3 + i] = T[i][0] * a1[0] + T[i][1] * a1[1] + T[i][2] * a1[2];
        }
        if (a1[0] + a1[2] < 0)
            for (int i = 0; i < 6; i++) K[i] = -K[i];
        const double A = K[0], B = K[1], C = K[2], D = K[3], E = K[4], F = K[5];
        const double den = 4 * A * C - B * B;
        const double u0 = (B * E - 2 * C * D) / den, v0 = (B * D - 2 * A * E) / den;
        const double F0 = F + 0.5 * (D * u0 + E * v0);
        const double half = hypot(A - C, B) / 2;
        const double lam_small = (A + C) / 2 - half;
        const double semi_major = s * sqrt(-F0 / lam_small);
        const double semi_minor = s * sqrt(-F0 / (lam_small + 2 * half));
        double angle = 0.5 * atan2(B, A - C) + M_PI / 2;
        if (angle > M_PI / 2) angle -= M_PI;
        double d2 = 0.0;
        for (Py_ssize_t i = i0; i < i1; i++) {
            const double u = (x[i] - ax) / s, v = (y[i] - ay) / s;
            const double q = K[0] * (u * u) + K[1] * (u * v) + K[2] * (v * v) + K[3] * u + K[4] * v + K[5];
            const double gx = 2 * K[0] * u + K[1] * v + K[3];
            const double gy = K[1] * u + 2 * K[2] * v + K[4];
            d2 += q * q / (gx * gx + gy * gy);
        }
        const double rms = s * sqrt(d2 / c);
        const double cx = ax + s * u0, cy = ay + s * v0;
        if (!(den > 0 && F0 < 0 && lam_small > 0 && isfinite(cx + cy + rms))) continue;
        if (!(semi_major <= max_spread * s)) continue;
        o[0] = cx; o[1] = cy; o[2] = semi_major; o[3] = semi_minor; o[4] = angle; o[5] = rms;
        o[6] = 1.0;
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return NULL;
}

static PyObject *py_crossings(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[10];
    Py_ssize_t k, s;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOnn", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &k, &s))
        return NULL;
    if (k < 0 || s < 1) {
        PyErr_SetString(PyExc_ValueError, "_ellipse: bad window shape");
        return NULL;
    }
    const Py_ssize_t bytes[10] = {k * s * s * 8, k * s * s, k * s * s, k * 8, k * 8, k * 8,
                                  -1, -1, -1, -1};
    const char *names[10] = {"values", "ok", "near", "level", "x0", "y0", "x", "y", "group", "delta"};
    Py_buffer b[10];
    int got = 0;
    for (; got < 10; got++) {
        if (!get(o[got], &b[got], bytes[got], got >= 6, names[got])) break;
    }
    Py_ssize_t m = 0, cap = 0;
    if (got == 10) {
        cap = b[6].len / 8;
        for (int i = 7; i < 10; i++)
            if (b[i].len / 8 < cap) cap = b[i].len / 8;
    }
    if (got == 10) {
        const double *V = b[0].buf, *L = b[3].buf;
        const uint8_t *OK = b[1].buf, *NR = b[2].buf;
        const int64_t *X0 = b[4].buf, *Y0 = b[5].buf;
        double *X = b[6].buf, *Y = b[7].buf, *D = b[9].buf;
        int64_t *G = b[8].buf;
        for (Py_ssize_t w = 0; w < k; w++) {
            const double *v = V + w * s * s, lv = L[w];
            const uint8_t *ok = OK + w * s * s, *nr = NR + w * s * s;
            const double x0 = (double)X0[w], y0 = (double)Y0[w];
            for (int dir = 0; dir < 2; dir++) {
                /* dir 0: along rows (pairs (i, j), (i, j + 1)); 1: along columns (i: the column) */
                const Py_ssize_t si = dir == 0 ? s : 1, sj = dir == 0 ? 1 : s;
                for (Py_ssize_t i = 0; i < s; i++)
                    for (Py_ssize_t j = 0; j + 1 < s; j++) {
                        const Py_ssize_t a = i * si + j * sj, c = a + sj;
                        const double v1 = v[a], v2 = v[c];
                        /* NaN (outside the image) is never "above", and never ok */
                        if (!(ok[a] && ok[c] && isfinite(v1) && isfinite(v2))) continue;
                        if ((v1 >= lv) == (v2 >= lv)) continue;
                        if (!(nr[a] || nr[c])) continue;
                        if (m >= cap) goto full;
                        const double along = j + (lv - v1) / (v2 - v1);
                        X[m] = x0 + (dir == 0 ? along : (double)i);
                        Y[m] = y0 + (dir == 0 ? (double)i : along);
                        G[m] = w;
                        D[m] = fabs(v2 - v1);
                        m++;
                    }
            }
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    if (got < 10) return NULL;
    return PyLong_FromSsize_t(m);
full:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    PyErr_SetString(PyExc_ValueError, "_ellipse: more crossings than the outputs hold");
    return NULL;
}

static PyMethodDef methods[] = {
    {"crossings", py_crossings, METH_VARARGS,
     "crossings(values, ok, near, level, x0, y0, x, y, group, delta, k, s): level crossings"},
    {"fit", py_fit, METH_VARARGS,
     "fit(x, y, starts, min_points, max_spread, out): each group's ellipse, out (n, 7)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ellipse",
                                    "The batched direct ellipse fit (see detect.ellipse).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__ellipse(void) { return PyModule_Create(&module); }
