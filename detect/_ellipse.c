/*
 * detect._ellipse: the per-point passes of the batched direct ellipse fit of detect.ellipse.
 *
 *   scatter(x, y, starts, mx, my, s, sums) -> None
 *       For each group g of the points x, y (m,) float64, laid out contiguously
 *       (points starts[g] .. starts[g + 1] - 1; starts (n + 1,) int64): the mean mx, my,
 *       the RMS radius s about it (1 where it is 0) and the sums (n, 15) of the 15
 *       monomials u^i v^j (uuuu uuuv uuvv uvvv vvvv uuu uuv uvv vvv uu uv vv u v 1) of
 *       the centred, scaled points u = (x - mx) / s, v = (y - my) / s.
 *
 *   sampson(x, y, starts, mx, my, s, conic, out) -> None
 *       The sum over each group's points of the squared Sampson distance Q^2 / |grad Q|^2
 *       of the conic (n, 6) (A, B, C, D, E, F in u, v), out (n,).
 *
 * The same arithmetic as the numpy path, point by point (sums in order).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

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

static PyObject *py_scatter(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[7];
    if (!PyArg_ParseTuple(args, "OOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6]))
        return NULL;
    Py_buffer b[7];
    int got = 0;
    if (!get(o[0], &b[0], -1, 0, "x")) return NULL;
    got = 1;
    const Py_ssize_t m = b[0].len / 8;
    if (!get(o[1], &b[1], m * 8, 0, "y")) goto done;
    got = 2;
    if (!get(o[2], &b[2], -1, 0, "starts")) goto done;
    got = 3;
    const Py_ssize_t n = b[2].len / 8 - 1;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "_ellipse: starts is empty");
        goto done;
    }
    const Py_ssize_t bytes[4] = {n * 8, n * 8, n * 8, n * 15 * 8};
    const char *names[4] = {"mx", "my", "s", "sums"};
    for (; got < 7; got++)
        if (!get(o[got], &b[got], bytes[got - 3], 1, names[got - 3])) goto done;
    const int64_t *st = b[2].buf;
    if (!check_starts(st, n, m)) goto done;
    const double *x = b[0].buf, *y = b[1].buf;
    double *mx = b[3].buf, *my = b[4].buf, *sc = b[5].buf, *S = b[6].buf;
    for (Py_ssize_t g = 0; g < n; g++) {
        const Py_ssize_t i0 = st[g], i1 = st[g + 1];
        const double c = i1 - i0 > 0 ? (double)(i1 - i0) : 1.0;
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
            acc[0] += u2 * u2;
            acc[1] += u2 * uv;
            acc[2] += u2 * v2;
            acc[3] += uv * v2;
            acc[4] += v2 * v2;
            acc[5] += u2 * u;
            acc[6] += u2 * v;
            acc[7] += u * v2;
            acc[8] += v2 * v;
            acc[9] += u2;
            acc[10] += uv;
            acc[11] += v2;
            acc[12] += u;
            acc[13] += v;
            acc[14] += 1.0;
        }
        mx[g] = ax;
        my[g] = ay;
        sc[g] = s;
        for (int j = 0; j < 15; j++) S[g * 15 + j] = acc[j];
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return NULL;
}

static PyObject *py_sampson(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[8];
    if (!PyArg_ParseTuple(args, "OOOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7]))
        return NULL;
    Py_buffer b[8];
    int got = 0;
    if (!get(o[0], &b[0], -1, 0, "x")) return NULL;
    got = 1;
    const Py_ssize_t m = b[0].len / 8;
    if (!get(o[1], &b[1], m * 8, 0, "y")) goto done;
    got = 2;
    if (!get(o[2], &b[2], -1, 0, "starts")) goto done;
    got = 3;
    const Py_ssize_t n = b[2].len / 8 - 1;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "_ellipse: starts is empty");
        goto done;
    }
    const Py_ssize_t bytes[5] = {n * 8, n * 8, n * 8, n * 6 * 8, n * 8};
    const char *names[5] = {"mx", "my", "s", "conic", "out"};
    for (; got < 8; got++)
        if (!get(o[got], &b[got], bytes[got - 3], got == 7, names[got - 3])) goto done;
    const int64_t *st = b[2].buf;
    if (!check_starts(st, n, m)) goto done;
    const double *x = b[0].buf, *y = b[1].buf, *mx = b[3].buf, *my = b[4].buf, *sc = b[5].buf;
    const double *K = b[6].buf;
    double *out = b[7].buf;
    for (Py_ssize_t g = 0; g < n; g++) {
        const double *k = K + 6 * g;
        double acc = 0.0;
        for (Py_ssize_t i = st[g]; i < st[g + 1]; i++) {
            const double u = (x[i] - mx[g]) / sc[g], v = (y[i] - my[g]) / sc[g];
            const double q = k[0] * (u * u) + k[1] * (u * v) + k[2] * (v * v) + k[3] * u + k[4] * v + k[5];
            const double gx = 2 * k[0] * u + k[1] * v + k[3];
            const double gy = k[1] * u + 2 * k[2] * v + k[4];
            acc += q * q / (gx * gx + gy * gy);
        }
        out[g] = acc;
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return NULL;
}

static PyMethodDef methods[] = {
    {"scatter", py_scatter, METH_VARARGS,
     "scatter(x, y, starts, mx, my, s, sums): each group's mean, scale and monomial sums"},
    {"sampson", py_sampson, METH_VARARGS,
     "sampson(x, y, starts, mx, my, s, conic, out): each group's sum of squared Sampson distances"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ellipse",
                                    "Per-point passes of the batched ellipse fit (see detect.ellipse).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__ellipse(void) { return PyModule_Create(&module); }
