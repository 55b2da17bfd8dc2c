/*
 * detect._scan: the two passes over a whole image that numpy cannot do in one go.
 *
 *   runs(image, level, connectivity) -> bytes
 *       The runs (maximal horizontal stretches) of pixels strictly above
 *       `level`, in raster order, each as four int32: row, first column, end
 *       column (exclusive), component. Components are found by union-find on
 *       the runs of consecutive rows and numbered 0..n-1 in order of their
 *       first pixel. connectivity 4, 8, or 6 (the study's left-skewed
 *       neighbourhood: a pixel touches (x-1, y-1) and (x+1, y+1) but not the
 *       other diagonal).
 *
 *   components(image, level, connectivity) -> (bytes, bytes)
 *       The same runs grouped by component, and each component's area,
 *       bounding box, peak and pixel-coordinate sums up to second order
 *       (float64), so that no per-blob statistic needs a pass in numpy.
 *
 *   patches(image, blobs..., index, x0, y0, side, fallback, outputs...) -> None
 *       Fills the stacked windows of detect.regions.Blobs.patches (arrays the
 *       caller allocated, so that no allocation here fails half-way with
 *       buffers exported): values, the
 *       blob's own pixels, other blobs' pixels, and the local background
 *       (median of the ring of free pixels more than 2 px from the blob);
 *       and, for the rim estimators, the blob's mask dilated by one pixel and
 *       its background-subtracted weighted moments over that.
 *
 *   window_sums(image, blobs..., small pixels, windows, grow, fallback, base, out, deviations)
 *           -> (count, median, MAD)
 *       For each blob, in one pass over its window, the background-subtracted centroid
 *       and every sum its uncertainty needs (detect.window_stats, detect.centroid), and
 *       the deviations of the windows' background pixels (the pixel-noise model's v0).
 *
 *   blob_arrays(image, level, connectivity, ..., min_area, max_area, max_blobs, ...)
 *       components() with every per-blob array of detect.regions.Blobs made here (pixels,
 *       values, starts, boxes, peaks, border flags, second moments, the specks below
 *       min_area), bit for bit what numpy made from components()'s output.
 *
 *   frame_sums(image, blobs..., bbox, ..., grow1, out1, grow2, out2, blob_bg, out_blob)
 *       window_groups' windows made here, window_sums for grow1 (with the deviations) and
 *       grow2, and grey_com's sums of each blob's own pixels, in one call: everything
 *       grey_com and grey_com_bg need of an image's blobs.
 *
 *   centroid_sigma(cols, v0, slope, ...) -> None
 *       x, y and sigma of each blob from its window sums under a pixel-noise model
 *       (detect.centroid's numpy formulas, bit for bit).
 *
 *   tail_sums(image, level) -> (count, sum)
 *       Count and sum of the pixel values strictly above `level` (every pixel
 *       for a negative level), in one vectorised pass.
 *
 *   tail_stats(image, level, cap) -> (count, sum, largest, histogram or None)
 *       Both in one pass for uint8 (the histogram when at most `cap` pixels are above),
 *       and the image's largest value.
 *
 *   tail_histogram(image, level) -> bytes
 *       int64 counts of the pixel values strictly above `level`, one bin per
 *       value from 0 to the dtype's maximum (bins at or below `level` are 0).
 *
 * `image` is any C-contiguous buffer of uint8 or uint16 of shape (h, w),
 * passed with its shape. Dark pixels are skipped sixteen at a time (SSE2;
 * eight elsewhere) where none exceeds the level (uint8), so the background,
 * nearly the whole of a motion-capture image, costs little more than reading
 * it.
 */
/* No fused multiply-adds: the window sums must give the bits numpy's do. */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif

typedef struct {
    int32_t y, x0, x1, lab;
} Run;

typedef struct {
    Run *v;
    Py_ssize_t n, cap;
} RunVec;

static int push(RunVec *r, int32_t y, int32_t x0, int32_t x1) {
    if (r->n == r->cap) {
        Py_ssize_t cap = r->cap ? 2 * r->cap : 1024;
        Run *v = (Run *)realloc(r->v, (size_t)cap * sizeof(Run));
        if (!v) return -1;
        r->v = v;
        r->cap = cap;
    }
    r->v[r->n].y = y;
    r->v[r->n].x0 = x0;
    r->v[r->n].x1 = x1;
    r->v[r->n].lab = (int32_t)r->n;
    r->n++;
    return 0;
}

#ifndef __SSE2__
/* Any byte of w greater than t (t < 128)?  Adding 0x7f - t to each byte sets its high
 * bit exactly when the byte exceeds t, and never carries into the next byte; bytes
 * with the high bit already set are caught by the second term. */
static inline int any_above_u8(uint64_t w, unsigned t) {
    const uint64_t ones = 0x0101010101010101ULL, highs = 0x8080808080808080ULL;
    return (((w & ~highs) + (0x7fULL - t) * ones) | w) & highs ? 1 : 0;
}
#endif

/* The first index i >= x (and < n) from which a byte may exceed t: whole blocks of
 * pixels at or below t are skipped, sixteen (SSE2) or eight (elsewhere) at a time. */
static inline Py_ssize_t skip_dark_u8(const uint8_t *p, Py_ssize_t x, Py_ssize_t n, unsigned t) {
#ifdef __SSE2__
    const __m128i flip = _mm_set1_epi8((char)0x80), thr = _mm_set1_epi8((char)(t ^ 0x80u));
    while (x + 16 <= n) {
        __m128i v = _mm_loadu_si128((const __m128i *)(p + x));
        if (_mm_movemask_epi8(_mm_cmpgt_epi8(_mm_xor_si128(v, flip), thr))) break;
        x += 16;
    }
#else
    if (t < 128) {
        while (x + 8 <= n) {
            uint64_t word;
            memcpy(&word, p + x, 8);
            if (any_above_u8(word, t)) break;
            x += 8;
        }
    }
#endif
    return x;
}

/* The same against a level per pixel (lv[i] for p[i]): blocks of pixels each at or
 * below its own level are skipped, sixteen at a time with SSE2. */
static inline Py_ssize_t skip_dark_map_u8(const uint8_t *p, const uint8_t *lv, Py_ssize_t x, Py_ssize_t n) {
#ifdef __SSE2__
    const __m128i flip = _mm_set1_epi8((char)0x80);
    while (x + 16 <= n) {
        __m128i v = _mm_xor_si128(_mm_loadu_si128((const __m128i *)(p + x)), flip);
        __m128i t = _mm_xor_si128(_mm_loadu_si128((const __m128i *)(lv + x)), flip);
        if (_mm_movemask_epi8(_mm_cmpgt_epi8(v, t))) break;
        x += 16;
    }
#else
    (void)p;
    (void)lv;
    (void)n;
#endif
    return x;
}

/* The same for uint16 pixels, eight at a time with SSE2. */
static inline Py_ssize_t skip_dark_map_u16(const uint16_t *p, const uint16_t *lv, Py_ssize_t x, Py_ssize_t n) {
#ifdef __SSE2__
    const __m128i flip = _mm_set1_epi16((short)0x8000);
    while (x + 8 <= n) {
        __m128i v = _mm_xor_si128(_mm_loadu_si128((const __m128i *)(p + x)), flip);
        __m128i t = _mm_xor_si128(_mm_loadu_si128((const __m128i *)(lv + x)), flip);
        if (_mm_movemask_epi8(_mm_cmpgt_epi16(v, t))) break;
        x += 8;
    }
#else
    (void)p;
    (void)lv;
    (void)n;
#endif
    return x;
}

/* The level each pixel is compared with: one for the image, or one per tile (a map of
 * nty x ntx levels over tiles of `tile` x `tile` pixels, the last row and column of tiles
 * taking the remainder of the image). Levels are clamped to the dtype's range: below 0
 * is 0 (every map level of detect.threshold is above 0), above the maximum is the maximum
 * (no pixel is above it). */
typedef struct {
    long level;               /* without a map */
    const int64_t *map;       /* nty * ntx levels, or NULL */
    Py_ssize_t tile, ntx, nty;
} Levels;

static long clamp_level(int64_t v, long top) { return v < 0 ? 0 : (v > top ? top : (long)v); }

/* Fill row[0..w-1] with the levels of image row y (itemsize 1: uint8, 2: uint16). */
static void level_row(const Levels *lv, Py_ssize_t y, Py_ssize_t w, int itemsize, void *row) {
    long top = itemsize == 1 ? 255 : 65535;
    if (!lv->map) {
        long t = clamp_level(lv->level, top);
        for (Py_ssize_t x = 0; x < w; x++) {
            if (itemsize == 1) ((uint8_t *)row)[x] = (uint8_t)t;
            else ((uint16_t *)row)[x] = (uint16_t)t;
        }
        return;
    }
    Py_ssize_t ty = y / lv->tile;
    if (ty >= lv->nty) ty = lv->nty - 1;
    const int64_t *m = lv->map + ty * lv->ntx;
    for (Py_ssize_t x = 0; x < w; x++) {
        Py_ssize_t tx = x / lv->tile;
        if (tx >= lv->ntx) tx = lv->ntx - 1;
        long t = clamp_level(m[tx], top);
        if (itemsize == 1) ((uint8_t *)row)[x] = (uint8_t)t;
        else ((uint16_t *)row)[x] = (uint16_t)t;
    }
}

static int scan_rows_u8(const uint8_t *img, Py_ssize_t h, Py_ssize_t w, const Levels *lv, RunVec *out) {
    uint8_t *lrow = (uint8_t *)malloc((size_t)(w ? w : 1));
    if (!lrow) return -1;
    Py_ssize_t filled_for = -1;   /* the tile row (or, without a map, 0) lrow holds */
    for (Py_ssize_t y = 0; y < h; y++) {
        const uint8_t *row = img + y * w;
        Py_ssize_t key = lv->map ? (y / lv->tile < lv->nty ? y / lv->tile : lv->nty - 1) : 0;
        if (key != filled_for) {
            level_row(lv, y, w, 1, lrow);
            filled_for = key;
        }
        Py_ssize_t x = 0;
        while (x < w) {
            x = lv->map ? skip_dark_map_u8(row, lrow, x, w) : skip_dark_u8(row, x, w, lrow[0]);
            while (x < w && row[x] <= lrow[x]) x++;
            if (x >= w) break;
            Py_ssize_t x0 = x;
            while (x < w && row[x] > lrow[x]) x++;
            if (push(out, (int32_t)y, (int32_t)x0, (int32_t)x)) {
                free(lrow);
                return -1;
            }
        }
    }
    free(lrow);
    return 0;
}

static int scan_rows_u16(const uint16_t *img, Py_ssize_t h, Py_ssize_t w, const Levels *lv, RunVec *out) {
    uint16_t *lrow = (uint16_t *)malloc((size_t)(w ? w : 1) * sizeof(uint16_t));
    if (!lrow) return -1;
    Py_ssize_t filled_for = -1;
    for (Py_ssize_t y = 0; y < h; y++) {
        const uint16_t *row = img + y * w;
        Py_ssize_t key = lv->map ? (y / lv->tile < lv->nty ? y / lv->tile : lv->nty - 1) : 0;
        if (key != filled_for) {
            level_row(lv, y, w, 2, lrow);
            filled_for = key;
        }
        Py_ssize_t x = 0;
        while (x < w) {
            x = skip_dark_map_u16(row, lrow, x, w);
            while (x < w && row[x] <= lrow[x]) x++;
            if (x >= w) break;
            Py_ssize_t x0 = x;
            while (x < w && row[x] > lrow[x]) x++;
            if (push(out, (int32_t)y, (int32_t)x0, (int32_t)x)) {
                free(lrow);
                return -1;
            }
        }
    }
    free(lrow);
    return 0;
}

static int32_t find(Run *r, int32_t i) {
    while (r[i].lab != i) {
        r[i].lab = r[r[i].lab].lab; /* path halving */
        i = r[i].lab;
    }
    return i;
}

static void unite(Run *r, int32_t a, int32_t b) {
    a = find(r, a);
    b = find(r, b);
    if (a == b) return;
    if (a < b) r[b].lab = a; else r[a].lab = b; /* the root is the component's first run */
}

/* Link the runs of each row with those of the row above. Run b (row y) touches run a
 * (row y-1) when their column ranges overlap after widening a by the neighbourhood:
 * 4: [a.x0, a.x1); 8: [a.x0 - 1, a.x1 + 1); 6: [a.x0, a.x1 + 1) (b's pixel x touches
 * x and x-1 above). */
static void link_rows(Run *r, Py_ssize_t n, int connectivity) {
    int lo = connectivity == 8 ? 1 : 0;  /* widening to the left of a */
    int hi = connectivity == 4 ? 0 : 1;  /* and to its right */
    Py_ssize_t prev_start = 0, prev_end = 0, i = 0;
    while (i < n) {
        int32_t y = r[i].y;
        Py_ssize_t cur_start = i;
        while (i < n && r[i].y == y) i++;
        Py_ssize_t cur_end = i;
        if (prev_end > prev_start && r[prev_start].y == y - 1) {
            Py_ssize_t a = prev_start;
            for (Py_ssize_t b = cur_start; b < cur_end; b++) {
                /* skip runs above that end before b can touch them */
                while (a < prev_end && r[a].x1 + hi <= r[b].x0) a++;
                for (Py_ssize_t k = a; k < prev_end && r[k].x0 - lo < r[b].x1; k++) unite(r, (int32_t)k, (int32_t)b);
            }
        }
        prev_start = cur_start;
        prev_end = cur_end;
    }
}

/* Number the components 0..n-1 in order of their first run (= first pixel): a root is
 * its component's smallest run, so it is met before the rest of its component. */
static int rank_components(Run *r, Py_ssize_t n) {
    int32_t *comp = (int32_t *)malloc((size_t)(n ? n : 1) * sizeof(int32_t));
    if (!comp) return -1;
    int32_t next = 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        int32_t root = find(r, (int32_t)k);
        comp[k] = root == k ? next++ : comp[root];
    }
    for (Py_ssize_t k = 0; k < n; k++) r[k].lab = comp[k];
    free(comp);
    return 0;
}

static int get_image(PyObject *obj, Py_buffer *buf, Py_ssize_t h, Py_ssize_t w, int itemsize) {
    if (PyObject_GetBuffer(obj, buf, PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (h < 0 || w < 0 || (itemsize != 1 && itemsize != 2) || buf->len != h * w * itemsize) {
        PyBuffer_Release(buf);
        PyErr_SetString(PyExc_ValueError, "image buffer does not match its shape and item size");
        return -1;
    }
    return 0;
}

/* The arguments shared by runs() and components(): the image's buffer, its item size,
 * the level and the connectivity, checked, and optionally a map of levels per tile
 * (a C-contiguous int64 buffer of nty * ntx levels, and the tile side) that replaces the
 * level. Returns 0, or -1 with the exception set (and no buffer held). */
static int labelling_args(PyObject *args, Py_buffer *buf, Py_buffer *mapbuf, Py_ssize_t *h, Py_ssize_t *w,
                          int *itemsize, Levels *lv, int *connectivity) {
    PyObject *obj, *o_map = Py_None;
    Py_ssize_t tile = 0;
    long level;
    mapbuf->obj = NULL;
    if (!PyArg_ParseTuple(args, "Onnili|On", &obj, h, w, itemsize, &level, connectivity, &o_map, &tile))
        return -1;
    if (*connectivity != 4 && *connectivity != 6 && *connectivity != 8) {
        PyErr_SetString(PyExc_ValueError, "connectivity must be 4, 6 or 8");
        return -1;
    }
    if (level < 0) {
        PyErr_SetString(PyExc_ValueError, "level must be at least 0");
        return -1;
    }
    lv->level = level;
    lv->map = NULL;
    lv->tile = lv->ntx = lv->nty = 0;
    if (o_map != Py_None) {
        if (tile < 1 || *h < 1 || *w < 1) {
            PyErr_SetString(PyExc_ValueError, "a level map needs a tile side of at least 1 and a non-empty image");
            return -1;
        }
        lv->tile = tile;
        lv->nty = *h / tile > 0 ? *h / tile : 1;
        lv->ntx = *w / tile > 0 ? *w / tile : 1;
        if (PyObject_GetBuffer(o_map, mapbuf, PyBUF_C_CONTIGUOUS) < 0) return -1;
        if (mapbuf->len != lv->nty * lv->ntx * (Py_ssize_t)sizeof(int64_t)) {
            PyBuffer_Release(mapbuf);
            mapbuf->obj = NULL;
            PyErr_SetString(PyExc_ValueError, "level map does not match the image's tiles");
            return -1;
        }
        lv->map = (const int64_t *)mapbuf->buf;
    }
    if (get_image(obj, buf, *h, *w, *itemsize) < 0) {
        if (mapbuf->obj) PyBuffer_Release(mapbuf);
        mapbuf->obj = NULL;
        return -1;
    }
    return 0;
}

static void release_map(Py_buffer *mapbuf) {
    if (mapbuf->obj) PyBuffer_Release(mapbuf);
    mapbuf->obj = NULL;
}

/* Runs above the level, linked and ranked (call without the GIL). Returns 0 or -1 (memory). */
static int label_runs(const void *img, Py_ssize_t h, Py_ssize_t w, int itemsize, const Levels *lv,
                      int connectivity, RunVec *runs) {
    int err = itemsize == 1 ? scan_rows_u8((const uint8_t *)img, h, w, lv, runs)
                            : scan_rows_u16((const uint16_t *)img, h, w, lv, runs);
    if (err) return err;
    link_rows(runs->v, runs->n, connectivity);
    return rank_components(runs->v, runs->n);
}

static PyObject *py_runs(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t h, w;
    int itemsize, connectivity;
    Levels lv;
    Py_buffer buf, mapbuf;
    if (labelling_args(args, &buf, &mapbuf, &h, &w, &itemsize, &lv, &connectivity) < 0) return NULL;
    RunVec runs = {NULL, 0, 0};
    int err;
    Py_BEGIN_ALLOW_THREADS
    err = label_runs(buf.buf, h, w, itemsize, &lv, connectivity, &runs);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    release_map(&mapbuf);
    if (err) {
        free(runs.v);
        return PyErr_NoMemory();
    }
    PyObject *res = PyBytes_FromStringAndSize((const char *)runs.v, runs.n * (Py_ssize_t)sizeof(Run));
    free(runs.v);
    return res;
}

/* Components: the runs grouped by component (raster order within each), and per
 * component its statistics as float64: area, x0, y0, x1, y1 (inclusive bounding box),
 * peak value, and the sums of x, y, x*x, y*y, x*y over its pixels. */
#define N_STATS 11

static double sum_squares_to(double m) { return m * (m + 1.0) * (2.0 * m + 1.0) / 6.0; } /* 1..m */

static PyObject *py_components(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t h, w;
    int itemsize, connectivity;
    Levels lv;
    Py_buffer buf, mapbuf;
    if (labelling_args(args, &buf, &mapbuf, &h, &w, &itemsize, &lv, &connectivity) < 0) return NULL;
    RunVec runs = {NULL, 0, 0};
    Run *grouped = NULL;
    double *stats = NULL;
    Py_ssize_t n_comp = 0;
    int err;
    Py_BEGIN_ALLOW_THREADS
    err = label_runs(buf.buf, h, w, itemsize, &lv, connectivity, &runs);
    if (!err) {
        for (Py_ssize_t k = 0; k < runs.n; k++)
            if (runs.v[k].lab + 1 > n_comp) n_comp = runs.v[k].lab + 1;
        Py_ssize_t *first = (Py_ssize_t *)calloc((size_t)n_comp + 1, sizeof(Py_ssize_t));
        grouped = (Run *)malloc((size_t)(runs.n ? runs.n : 1) * sizeof(Run));
        stats = (double *)calloc((size_t)(n_comp ? n_comp : 1) * N_STATS, sizeof(double));
        if (!first || !grouped || !stats) {
            err = -1;
        } else {
            for (Py_ssize_t k = 0; k < runs.n; k++) first[runs.v[k].lab + 1]++;   /* counting sort */
            for (Py_ssize_t c = 0; c < n_comp; c++) first[c + 1] += first[c];
            for (Py_ssize_t k = 0; k < runs.n; k++) grouped[first[runs.v[k].lab]++] = runs.v[k];
            for (Py_ssize_t c = 0; c < n_comp; c++) {
                double *st = stats + c * N_STATS;
                st[1] = st[2] = 1e300;
                st[3] = st[4] = st[5] = -1e300;
            }
            for (Py_ssize_t k = 0; k < runs.n; k++) {
                const Run *r = &grouped[k];
                double *st = stats + (Py_ssize_t)r->lab * N_STATS;
                double n = r->x1 - r->x0, y = r->y, x0 = r->x0, x1 = r->x1 - 1.0;
                double sx = n * (x0 + x1) / 2.0;
                st[0] += n;
                if (x0 < st[1]) st[1] = x0;
                if (y < st[2]) st[2] = y;
                if (x1 > st[3]) st[3] = x1;
                if (y > st[4]) st[4] = y;
                double peak = st[5];
                if (itemsize == 1) {
                    const uint8_t *row = (const uint8_t *)buf.buf + (Py_ssize_t)r->y * w;
                    for (int32_t x = r->x0; x < r->x1; x++) if (row[x] > peak) peak = row[x];
                } else {
                    const uint16_t *row = (const uint16_t *)buf.buf + (Py_ssize_t)r->y * w;
                    for (int32_t x = r->x0; x < r->x1; x++) if (row[x] > peak) peak = row[x];
                }
                st[5] = peak;
                st[6] += sx;
                st[7] += n * y;
                st[8] += sum_squares_to(x1) - sum_squares_to(x0 - 1.0);
                st[9] += n * y * y;
                st[10] += y * sx;
            }
        }
        free(first);
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    release_map(&mapbuf);
    free(runs.v);
    if (err) {
        free(grouped);
        free(stats);
        return PyErr_NoMemory();
    }
    PyObject *res = Py_BuildValue("y#y#", (const char *)grouped, runs.n * (Py_ssize_t)sizeof(Run),
                                  (const char *)stats, n_comp * N_STATS * (Py_ssize_t)sizeof(double));
    free(grouped);
    free(stats);
    return res;
}

/* blob_arrays: components() with the per-blob arrays of detect.regions.Blobs made here.
 *
 *   blob_arrays(image, h, w, itemsize, level, connectivity, levels or None, tile, min_area,
 *               max_area, max_blobs, elong2, elong_area) -> (kept, n, P, m, bytearray or None,
 *                                                             elongated)
 *
 * The components of area in [min_area, max_area] (max_area < 0: no upper limit) are kept;
 * with more than max_blobs of them (max_blobs >= 0) nothing more is made (None). Otherwise
 * the bytearray holds, 8 bytes an item: x (P int64), y (P int64), value (P float64) of the
 * kept blobs' pixels (grouped by blob in order of their first pixel, raster order within),
 * starts (n + 1 int64), area (n int64), bbox (n x 4 int64: x0, y0, x1, y1), peak (n float64),
 * border (n int64, 0 or 1), cov (n x 2 x 2 float64: the pixel positions' second central
 * moments + 1/12 on the diagonal, as detect.regions computes them from components()'s sums),
 * and the columns and rows (m int64 each) of the pixels of the components below min_area.
 * `elongated` counts the kept blobs of at least elong_area pixels whose moments' larger
 * eigenvalue exceeds elong2 times the smaller (elong2 < 0: none counted): with none, no blob
 * can pass detect.deblend.looks_merged's test when elong2 is below its elongation^2. */
static PyObject *py_blob_arrays(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t na = PyTuple_Size(args);
    if (na != 13) {
        PyErr_SetString(PyExc_TypeError, "blob_arrays takes 13 arguments");
        return NULL;
    }
    Py_ssize_t min_area, max_area, max_blobs, elong_area;
    double elong2;
    PyObject *tail = PyTuple_GetSlice(args, 8, 13);
    if (!tail) return NULL;
    int ok = PyArg_ParseTuple(tail, "nnndn", &min_area, &max_area, &max_blobs, &elong2, &elong_area);
    Py_DECREF(tail);
    if (!ok) return NULL;
    PyObject *head = PyTuple_GetSlice(args, 0, 8);
    if (!head) return NULL;
    Py_ssize_t h, w;
    int itemsize, connectivity;
    Levels lv;
    Py_buffer buf, mapbuf;
    int bad = labelling_args(head, &buf, &mapbuf, &h, &w, &itemsize, &lv, &connectivity);
    Py_DECREF(head);
    if (bad < 0) return NULL;
    RunVec runs = {NULL, 0, 0};
    Run *grouped = NULL;
    double *stats = NULL;
    Py_ssize_t *first = NULL, *ckeep = NULL;
    Py_ssize_t n_comp = 0, kept = 0, n = 0, P = 0, m = 0, n_elong = 0;
    int err;
    Py_BEGIN_ALLOW_THREADS
    err = label_runs(buf.buf, h, w, itemsize, &lv, connectivity, &runs);
    if (!err) {
        for (Py_ssize_t k = 0; k < runs.n; k++)
            if (runs.v[k].lab + 1 > n_comp) n_comp = runs.v[k].lab + 1;
        first = (Py_ssize_t *)calloc((size_t)n_comp + 1, sizeof(Py_ssize_t));
        grouped = (Run *)malloc((size_t)(runs.n ? runs.n : 1) * sizeof(Run));
        stats = (double *)calloc((size_t)(n_comp ? n_comp : 1) * N_STATS, sizeof(double));
        ckeep = (Py_ssize_t *)malloc((size_t)(n_comp ? n_comp : 1) * sizeof(Py_ssize_t));
        if (!first || !grouped || !stats || !ckeep) {
            err = -1;
        } else {
            for (Py_ssize_t k = 0; k < runs.n; k++) first[runs.v[k].lab + 1]++;   /* counting sort */
            for (Py_ssize_t c = 0; c < n_comp; c++) first[c + 1] += first[c];
            for (Py_ssize_t k = 0; k < runs.n; k++) grouped[first[runs.v[k].lab]++] = runs.v[k];
            for (Py_ssize_t c = 0; c < n_comp; c++) {
                double *st = stats + c * N_STATS;
                st[1] = st[2] = 1e300;
                st[3] = st[4] = st[5] = -1e300;
            }
            for (Py_ssize_t k = 0; k < runs.n; k++) {
                const Run *r = &grouped[k];
                double *st = stats + (Py_ssize_t)r->lab * N_STATS;
                double nr = r->x1 - r->x0, y = r->y, x0 = r->x0, x1 = r->x1 - 1.0;
                double sx = nr * (x0 + x1) / 2.0;
                st[0] += nr;
                if (x0 < st[1]) st[1] = x0;
                if (y < st[2]) st[2] = y;
                if (x1 > st[3]) st[3] = x1;
                if (y > st[4]) st[4] = y;
                double peak = st[5];
                if (itemsize == 1) {
                    const uint8_t *row = (const uint8_t *)buf.buf + (Py_ssize_t)r->y * w;
                    for (int32_t x = r->x0; x < r->x1; x++) if (row[x] > peak) peak = row[x];
                } else {
                    const uint16_t *row = (const uint16_t *)buf.buf + (Py_ssize_t)r->y * w;
                    for (int32_t x = r->x0; x < r->x1; x++) if (row[x] > peak) peak = row[x];
                }
                st[5] = peak;
                st[6] += sx;
                st[7] += nr * y;
                st[8] += sum_squares_to(x1) - sum_squares_to(x0 - 1.0);
                st[9] += nr * y * y;
                st[10] += y * sx;
            }
            for (Py_ssize_t c = 0; c < n_comp; c++) {   /* -1 dropped, -2 below min_area, else index */
                double a = stats[c * N_STATS];
                if (a < (double)min_area) {
                    ckeep[c] = -2;
                    m += (Py_ssize_t)a;
                } else if (max_area >= 0 && a > (double)max_area) {
                    ckeep[c] = -1;
                } else {
                    ckeep[c] = kept++;
                    P += (Py_ssize_t)a;
                }
            }
        }
    }
    Py_END_ALLOW_THREADS
    release_map(&mapbuf);
    free(runs.v);
    runs.v = NULL;
    PyObject *res = NULL, *out = NULL;
    if (err) {
        PyErr_NoMemory();
        goto done;
    }
    if (max_blobs >= 0 && kept > max_blobs) {
        res = Py_BuildValue("nnnnOn", kept, (Py_ssize_t)0, (Py_ssize_t)0, (Py_ssize_t)0, Py_None,
                            (Py_ssize_t)0);
        goto done;
    }
    n = kept;
    Py_ssize_t items = 3 * P + (n + 1) + n + 4 * n + n + n + 4 * n + 2 * m;
    out = PyByteArray_FromStringAndSize(NULL, items * 8);
    if (!out) goto done;
    {
        char *base = PyByteArray_AS_STRING(out);
        int64_t *X = (int64_t *)base, *Y = X + P;
        double *V = (double *)(Y + P);
        int64_t *S = (int64_t *)(V + P), *A = S + n + 1, *BB = A + n;
        double *PK = (double *)(BB + 4 * n);
        int64_t *BD = (int64_t *)(PK + n);
        double *CV = (double *)(BD + n);
        int64_t *SX = (int64_t *)(CV + 4 * n), *SY = SX + m;
        const void *img = buf.buf;
        Py_ssize_t p = 0, q = 0;
        for (Py_ssize_t k = 0; k < runs.n; k++) {
            const Run *r = &grouped[k];
            Py_ssize_t c = ckeep[r->lab];
            if (c == -1) continue;
            if (c == -2) {
                for (int32_t x = r->x0; x < r->x1; x++, q++) {
                    SX[q] = x;
                    SY[q] = r->y;
                }
                continue;
            }
            for (int32_t x = r->x0; x < r->x1; x++, p++) {
                X[p] = x;
                Y[p] = r->y;
                Py_ssize_t at = (Py_ssize_t)r->y * w + x;
                V[p] = itemsize == 1 ? ((const uint8_t *)img)[at] : ((const uint16_t *)img)[at];
            }
        }
        S[0] = 0;
        for (Py_ssize_t c = 0; c < n_comp; c++) {
            Py_ssize_t i = ckeep[c];
            if (i < 0) continue;
            const double *st = stats + c * N_STATS;
            int64_t area = (int64_t)st[0];
            A[i] = area;
            S[i + 1] = S[i] + area;
            int64_t bx0 = (int64_t)st[1], by0 = (int64_t)st[2], bx1 = (int64_t)st[3], by1 = (int64_t)st[4];
            BB[4 * i] = bx0;
            BB[4 * i + 1] = by0;
            BB[4 * i + 2] = bx1;
            BB[4 * i + 3] = by1;
            PK[i] = st[5];
            BD[i] = bx0 == 0 || by0 == 0 || bx1 == w - 1 || by1 == h - 1;
            double a = (double)(area > 1 ? area : 1);
            double mx = st[6] / a, my = st[7] / a;
            CV[4 * i] = st[8] / a - mx * mx + 1.0 / 12.0;
            CV[4 * i + 3] = st[9] / a - my * my + 1.0 / 12.0;
            CV[4 * i + 1] = CV[4 * i + 2] = st[10] / a - mx * my;
            if (elong2 >= 0.0 && area >= elong_area) {   /* looks_merged's first test, loosened */
                double c00 = CV[4 * i], c11 = CV[4 * i + 3], c01 = CV[4 * i + 1];
                double tr = c00 + c11, half = sqrt(0.25 * (c00 - c11) * (c00 - c11) + c01 * c01);
                if (0.5 * tr + half > elong2 * (0.5 * tr - half)) n_elong++;
            }
        }
    }
    res = Py_BuildValue("nnnnNn", kept, n, P, m, out, n_elong);
    out = NULL;
done:
    PyBuffer_Release(&buf);
    Py_XDECREF(out);
    free(first);
    free(grouped);
    free(stats);
    free(ckeep);
    return res;
}

/* Windows around blobs (see detect.regions.Blobs.patches): for each of k windows of side
 * s with top-left (x0, y0): the pixel values (float64, NaN outside the image), the blob's
 * own pixels, other blobs' pixels, and the local background: the median of the window's
 * pixels inside the image, in no blob, and more than 2 px (Chebyshev) from the blob's own
 * (NaN when there are none). */
/* The k-th smallest of a[0..n-1] (Hoare's selection; reorders a so that a[k] is in place,
 * smaller ones before it and larger ones after). */
static double select_kth(double *a, Py_ssize_t n, Py_ssize_t k) {
    Py_ssize_t lo = 0, hi = n - 1;
    while (lo < hi) {
        double pivot = a[lo + (hi - lo) / 2];
        Py_ssize_t i = lo, j = hi;
        while (i <= j) {
            while (a[i] < pivot) i++;
            while (a[j] > pivot) j--;
            if (i <= j) {
                double t = a[i];
                a[i] = a[j];
                a[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j) hi = j;
        else if (k >= i) lo = i;
        else break;
    }
    return a[k];
}

static double median(double *a, Py_ssize_t n) {
    Py_ssize_t lo = (n - 1) / 2, hi = n / 2;
    double m = select_kth(a, n, lo);
    if (hi == lo) return m;
    double up = a[hi];                      /* the smallest of the upper part */
    for (Py_ssize_t q = hi + 1; q < n; q++) if (a[q] < up) up = a[q];
    return 0.5 * (m + up);
}

/* Medians of small integers by counting (the values median() gives, exactly: the middle
 * value, or 0.5 (a + b) of the two middle ones). */
static double hist_rank(const int32_t *hist, Py_ssize_t nb, Py_ssize_t k) {   /* bin of rank k */
    Py_ssize_t cum = 0;
    for (Py_ssize_t b = 0; b < nb; b++) {
        cum += hist[b];
        if (cum > k) return (double)b;
    }
    return (double)(nb - 1);
}

static double hist_median(const int32_t *hist, Py_ssize_t nb, Py_ssize_t n) {
    double a = hist_rank(hist, nb, (n - 1) / 2);
    if (n % 2) return a;
    return 0.5 * (a + hist_rank(hist, nb, n / 2));
}

/* median() of n >= 1 pixel values of a uint8 image (held as doubles). */
static double median_u8(const double *a, Py_ssize_t n) {
    int32_t hist[256];
    memset(hist, 0, sizeof hist);
    for (Py_ssize_t j = 0; j < n; j++) hist[(int)a[j]]++;
    return hist_median(hist, 256, n);
}

/* The median of the deviations dev[0..n-1] and their median absolute deviation about it, as
 * median() gives them, for deviations of uint8 pixels from a median of such pixels (multiples
 * of 1/2 within 255): by counting. Returns 0, or -1 (nothing done) for other values. */
static int dev_median_mad_u8(const double *dev, Py_ssize_t n, double *med, double *mad) {
    enum { NB = 1021, NB2 = 2041 };   /* 2 dev + 510; 4 |dev - med| */
    int32_t *hist = (int32_t *)calloc(NB + NB2, sizeof(int32_t));
    if (!hist) return -1;
    int32_t *hist2 = hist + NB;
    for (Py_ssize_t j = 0; j < n; j++) {
        double v = 2.0 * dev[j] + 510.0;
        if (!(v >= 0.0 && v <= NB - 1) || v != (double)(int)v) {
            free(hist);
            return -1;
        }
        hist[(int)v]++;
    }
    double m2 = hist_median(hist, NB, n);          /* the median of 2 dev + 510 */
    double m = (m2 - 510.0) * 0.5;                   /* exact: a multiple of 1/4 */
    for (Py_ssize_t b = 0; b < NB; b++) {
        if (!hist[b]) continue;
        double d4 = fabs((double)b - m2) * 2.0;     /* 4 |dev - med|, an integer */
        hist2[(int)d4] += hist[b];
    }
    *med = m;
    *mad = hist_median(hist2, NB2, n) * 0.25;
    free(hist);
    return 0;
}

static PyObject *py_patches(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_img, *o_starts, *o_px, *o_py, *o_bbox, *o_idx, *o_x0, *o_y0;
    PyObject *o_values, *o_mask, *o_others, *o_bg, *o_near3, *o_mom;
    Py_ssize_t h, w, s;
    int itemsize;
    double fallback_bg;
    if (!PyArg_ParseTuple(args, "OnniOOOOOOOndOOOOOO", &o_img, &h, &w, &itemsize, &o_starts, &o_px, &o_py,
                          &o_bbox, &o_idx, &o_x0, &o_y0, &s, &fallback_bg, &o_values, &o_mask, &o_others,
                          &o_bg, &o_near3, &o_mom))
        return NULL;
    /* Every buffer taken is released at `done`, on every path: the inputs read-only, the
     * six outputs (arrays the caller allocated, so that no allocation here can fail half
     * way through with buffers exported) writable. */
    Py_buffer img, bst, bpx, bpy, bbb, bix, bx0, by0, bv, bm, bo, bb, bn, bmo;
    Py_buffer *bufs[14] = {&img, &bst, &bpx, &bpy, &bbb, &bix, &bx0, &by0, &bv, &bm, &bo, &bb, &bn, &bmo};
    PyObject *objs[14] = {o_img, o_starts, o_px, o_py, o_bbox, o_idx, o_x0, o_y0,
                          o_values, o_mask, o_others, o_bg, o_near3, o_mom};
    int got = 0;
    for (; got < 14; got++) {
        int flags = got < 8 ? PyBUF_C_CONTIGUOUS : PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE;
        if (PyObject_GetBuffer(objs[got], bufs[got], flags) < 0) break;
    }
    PyObject *res = NULL;
    double *ring = NULL;
    unsigned char *near = NULL;
    if (got < 14) goto done;
    if (h < 0 || w < 0 || (itemsize != 1 && itemsize != 2) || img.len != h * w * itemsize) {
        PyErr_SetString(PyExc_ValueError, "image buffer does not match its shape and item size");
        goto done;
    }
    Py_ssize_t n = bst.len / 8 - 1, k = bix.len / 8;
    if (n < 0 || bpx.len != bpy.len || bbb.len != n * 4 * 8 || bx0.len != k * 8 || by0.len != k * 8 || s < 1) {
        PyErr_SetString(PyExc_ValueError, "patches: inconsistent blob arrays");
        goto done;
    }
    Py_ssize_t ss = s * s;
    if (bv.len != k * ss * 8 || bm.len != k * ss || bo.len != k * ss || bb.len != k * 8 || bn.len != k * ss
        || bmo.len != k * 5 * 8) {
        PyErr_SetString(PyExc_ValueError, "patches: output arrays of the wrong size");
        goto done;
    }
    const int64_t *starts = (const int64_t *)bst.buf, *px = (const int64_t *)bpx.buf, *py = (const int64_t *)bpy.buf;
    const int64_t *bbox = (const int64_t *)bbb.buf, *idx = (const int64_t *)bix.buf;
    const int64_t *x0 = (const int64_t *)bx0.buf, *y0 = (const int64_t *)by0.buf;
    for (Py_ssize_t i = 0; i < k; i++)
        if (idx[i] < 0 || idx[i] >= n) {
            PyErr_SetString(PyExc_ValueError, "patches: blob index out of range");
            goto done;
        }
    ring = (double *)malloc((size_t)(ss ? ss : 1) * sizeof(double));
    near = (unsigned char *)malloc((size_t)(ss ? ss : 1) * 2);
    if (!ring || !near) {
        PyErr_NoMemory();
        goto done;
    }
    double *values = (double *)bv.buf, *bg = (double *)bb.buf;
    unsigned char *mask = (unsigned char *)bm.buf;
    unsigned char *others = (unsigned char *)bo.buf;
    unsigned char *near3_all = (unsigned char *)bn.buf;
    double *mom = (double *)bmo.buf;
    memset(mask, 0, (size_t)(k * ss));
    memset(others, 0, (size_t)(k * ss));
    unsigned char *tmp = near + ss;
    for (Py_ssize_t i = 0; i < k; i++) {
        double *v = values + i * ss;
        unsigned char *m = mask + i * ss, *o = others + i * ss;
        int64_t X0 = x0[i], Y0 = y0[i], b = idx[i];
        if (X0 >= 0 && Y0 >= 0 && X0 + s <= w && Y0 + s <= h && itemsize == 1) {
            for (Py_ssize_t r = 0; r < s; r++) {   /* the usual case: wholly inside, 8-bit */
                const uint8_t *src = (const uint8_t *)img.buf + (Y0 + r) * w + X0;
                for (Py_ssize_t c = 0; c < s; c++) v[r * s + c] = src[c];
            }
        } else {
            for (Py_ssize_t r = 0; r < s; r++) {
                int64_t Y = Y0 + r;
                for (Py_ssize_t c = 0; c < s; c++) {
                    int64_t X = X0 + c;
                    double val = NAN;
                    if (X >= 0 && X < w && Y >= 0 && Y < h)
                        val = itemsize == 1 ? ((const uint8_t *)img.buf)[Y * w + X]
                                            : ((const uint16_t *)img.buf)[Y * w + X];
                    v[r * s + c] = val;
                }
            }
        }
        for (int64_t p = starts[b]; p < starts[b + 1]; p++) {
            int64_t lx = px[p] - X0, ly = py[p] - Y0;
            if (lx >= 0 && lx < s && ly >= 0 && ly < s) m[ly * s + lx] = 1;
        }
        for (Py_ssize_t j = 0; j < n; j++) {
            const int64_t *bb = bbox + 4 * j;
            if (j == b || bb[0] > X0 + s - 1 || bb[2] < X0 || bb[1] > Y0 + s - 1 || bb[3] < Y0) continue;
            for (int64_t p = starts[j]; p < starts[j + 1]; p++) {
                int64_t lx = px[p] - X0, ly = py[p] - Y0;
                if (lx >= 0 && lx < s && ly >= 0 && ly < s) o[ly * s + lx] = 1;
            }
        }
        /* 5 x 5 dilation of the blob's mask: along rows, then along columns; with rows as
         * bit masks when the window is at most 64 px wide (the usual case) */
        if (s <= 64) {
            uint64_t rows[64], wide[64];
            for (Py_ssize_t r = 0; r < s; r++) {
                uint64_t bits = 0;
                for (Py_ssize_t c = 0; c < s; c++) bits |= (uint64_t)m[r * s + c] << c;
                rows[r] = bits | bits << 1 | bits << 2 | bits >> 1 | bits >> 2;
            }
            for (Py_ssize_t r = 0; r < s; r++) {
                uint64_t bits = 0;
                for (Py_ssize_t d = r - 2; d <= r + 2; d++) if (d >= 0 && d < s) bits |= rows[d];
                wide[r] = bits;
            }
            for (Py_ssize_t r = 0; r < s; r++)
                for (Py_ssize_t c = 0; c < s; c++) near[r * s + c] = (unsigned char)((wide[r] >> c) & 1u);
        } else {
            for (Py_ssize_t r = 0; r < s; r++)
                for (Py_ssize_t c = 0; c < s; c++) {
                    unsigned char any = 0;
                    for (Py_ssize_t d = c - 2; d <= c + 2; d++)
                        if (d >= 0 && d < s && m[r * s + d]) any = 1;
                    tmp[r * s + c] = any;
                }
            for (Py_ssize_t r = 0; r < s; r++)
                for (Py_ssize_t c = 0; c < s; c++) {
                    unsigned char any = 0;
                    for (Py_ssize_t d = r - 2; d <= r + 2; d++)
                        if (d >= 0 && d < s && tmp[d * s + c]) any = 1;
                    near[r * s + c] = any;
                }
        }
        Py_ssize_t cnt = 0;
        for (Py_ssize_t q = 0; q < ss; q++)
            if (!near[q] && !o[q] && !isnan(v[q])) ring[cnt++] = v[q];
        if (cnt == 0) {
            bg[i] = NAN;
        } else {
            bg[i] = median(ring, cnt);
        }
        /* 3 x 3 dilation of the mask (rim crossings and moments use it); rows as bit
         * masks when the window is at most 64 px wide */
        unsigned char *n3 = near3_all + i * ss;
        if (s <= 64) {
            uint64_t rows3[64];
            for (Py_ssize_t r = 0; r < s; r++) {
                uint64_t bits = 0;
                for (Py_ssize_t c = 0; c < s; c++) bits |= (uint64_t)m[r * s + c] << c;
                rows3[r] = bits | bits << 1 | bits >> 1;
            }
            for (Py_ssize_t r = 0; r < s; r++) {
                uint64_t bits = rows3[r] | (r > 0 ? rows3[r - 1] : 0) | (r + 1 < s ? rows3[r + 1] : 0);
                for (Py_ssize_t c = 0; c < s; c++) n3[r * s + c] = (unsigned char)((bits >> c) & 1u);
            }
        } else {
            for (Py_ssize_t r = 0; r < s; r++)
                for (Py_ssize_t c = 0; c < s; c++) {
                    unsigned char any = 0;
                    for (Py_ssize_t dr = r > 0 ? r - 1 : 0; dr <= r + 1 && dr < s && !any; dr++)
                        for (Py_ssize_t dc = c > 0 ? c - 1 : 0; dc <= c + 1 && dc < s; dc++)
                            if (m[dr * s + dc]) {
                                any = 1;
                                break;
                            }
                    n3[r * s + c] = any;
                }
        }
        /* background-subtracted weighted moments over the dilated blob, window coordinates:
         * cx, cy, sxx, syy, sxy (NaN when no weight) */
        double b0 = isnan(bg[i]) ? fallback_bg : bg[i];
        double sw = 0, sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
        for (Py_ssize_t r = 0; r < s; r++)
            for (Py_ssize_t c = 0; c < s; c++) {
                Py_ssize_t q = r * s + c;
                if (!n3[q] || o[q] || isnan(v[q])) continue;
                double wt = v[q] - b0;
                if (wt <= 0) continue;
                sw += wt;
                sx += wt * c;
                sy += wt * r;
                sxx += wt * c * c;
                syy += wt * r * r;
                sxy += wt * r * c;
            }
        double *mo = mom + i * 5;
        if (sw > 0) {
            double cx = sx / sw, cy = sy / sw;
            mo[0] = cx;
            mo[1] = cy;
            mo[2] = sxx / sw - cx * cx;
            mo[3] = syy / sw - cy * cy;
            mo[4] = sxy / sw - cx * cy;
        } else {
            mo[0] = mo[1] = mo[2] = mo[3] = mo[4] = NAN;
        }
    }
    Py_INCREF(Py_None);
    res = Py_None;
done:
    free(ring);
    free(near);
    for (int q = 0; q < got; q++) PyBuffer_Release(bufs[q]);
    return res;
}

/* Window sums (see detect.window_stats): for each blob, in one pass over its window, the
 * background-subtracted centroid of the blob and its `grow`-px surroundings and every sum its
 * uncertainty needs, with the noise model's two parameters kept apart (var = A v0 + B slope).
 *
 * Blob i's window is the square of side side[i] with top-left (x0[i], y0[i]) (as
 * detect.regions.Blobs.patches makes it). Its pixels: values (outside the image: none), the
 * blob's own (`mine`), other blobs' and the pixels of the regions below min_area (`others`:
 * a bit map of the image built here from every blob's pixels and the small ones). Then:
 *   bg     the median of the window's pixels in the image, in no region, more than 2 px
 *          (Chebyshev) from the blob's own (`fallback` when there are none);
 *   use    the blob's pixels dilated by `grow` px (a square), outside `others`, in the image;
 *   w      max(value - base, 0) on `use` (base: base[i], or bg where base[i] is NaN);
 *   sp     max(value - bg, 0) on `use` (the signal the noise model's slope applies to).
 * The sums run over the used pixels in raster order, the order in which numpy's bincount
 * over the stacked windows adds them (detect.window_stats), so that both give the same bits.
 * Windows of up to 64 px a side (nearly all) are handled as rows of bits.
 * Columns of out (n, WS_COLS) float64, per blob (NaN where undefined, as numpy gives them):
 *   0 x, 1 y          sum(w x) / sum(w), image px
 *   2 a, 3 b          sum(q), sum(q sp) over `use`, / sum(w)^2; q = ((x_i - x)^2 + (y_i - y)^2) / 2
 *   4 ac, 5 bc        the same for the core (weights c = max(w - 0.2 peak, 0)) over c > 0, / sum(c)^2
 *   6 p               0.2^2 / 2 (gx^2 + gy^2), g = sum over c > 0 of (x_i - xc) / sum(c)
 *   7 peak            max(w) (0 without weight)
 *   8 d2              ((x - xc)^2 + (y - yc)^2) / 2
 *   9 split           the checkerboard split variance: ((xw - xb)^2 + (yw - yb)^2) / 8
 *  10 ncore           pixels with c > 0
 *  11 bg              the background (the fallback without ring pixels)
 *  12 sp_peak         sp at the first pixel of largest w (raster order; 0 without weight)
 *  13 aw, 14 bw       sum(q), sum(q sp) over the pixels with w > 0, / sum(w)^2
 * With `deviations`, also the deviations from bg of the pixels in the image more than 2 px
 * from the blob and every other region, pooled over the windows: their count, median and
 * median absolute deviation about the median (NaN for none) are returned. */
#define WS_COLS 15

static const double CORE_LEVEL = 0.2;

typedef struct {
    const void *img;
    Py_ssize_t h, w;
    int itemsize;
    const uint8_t *taken;            /* bit map of the pixels of every region */
    const int64_t *starts, *px, *py;
    int grow;
    double fallback;
} WinCtx;

typedef struct {                     /* the used pixels of one window, in raster order */
    double *x, *y, *w, *sp;
    unsigned char *par;
    Py_ssize_t m;
} Used;

static inline double pixel_at(const WinCtx *cx, int64_t X, int64_t Y) {
    Py_ssize_t at = (Py_ssize_t)(Y * cx->w + X);
    return cx->itemsize == 1 ? ((const uint8_t *)cx->img)[at] : ((const uint16_t *)cx->img)[at];
}

static inline int taken_at(const WinCtx *cx, int64_t X, int64_t Y) {
    Py_ssize_t at = (Py_ssize_t)(Y * cx->w + X);
    return (cx->taken[at >> 3] >> (at & 7)) & 1u;
}

/* Bits [start, start + len) of the bit map as the low bits of a word (len <= 64; the map
 * has 8 bytes of padding). */
static inline uint64_t taken_bits(const uint8_t *map, Py_ssize_t start, Py_ssize_t len) {
    if (len <= 0) return 0;
    uint64_t lo;
    const uint8_t *p = map + (start >> 3);
    int off = (int)(start & 7);
    memcpy(&lo, p, 8);   /* little-endian order of the bits: x86 and ARM */
    uint64_t bits = lo >> off;
    if (off) bits |= (uint64_t)p[8] << (64 - off);
    return len >= 64 ? bits : bits & ((1ULL << len) - 1);
}

static inline int lowest_bit(uint64_t v) {
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_ctzll(v);
#else
    int k = 0;
    while (!(v & 1u)) {
        v >>= 1;
        k++;
    }
    return k;
#endif
}

/* rows[0..s-1] (s <= 64 bits each) dilated by r px, into out. */
static void dilate_bits(const uint64_t *rows, Py_ssize_t s, int r, uint64_t *out) {
    uint64_t wide[64], full = s >= 64 ? ~0ULL : (1ULL << s) - 1;
    for (Py_ssize_t y = 0; y < s; y++) {
        uint64_t b = rows[y], acc = b;
        for (int d = 1; d <= r && d < 64; d++) acc |= b << d | b >> d;
        wide[y] = acc & full;
    }
    for (Py_ssize_t y = 0; y < s; y++) {
        uint64_t acc = 0;
        Py_ssize_t lo = y - r < 0 ? 0 : y - r, hi = y + r >= s ? s - 1 : y + r;
        for (Py_ssize_t d = lo; d <= hi; d++) acc |= wide[d];
        out[y] = acc;
    }
}

/* Byte masks: m (s x s) dilated by r px into out; tmp: s * s scratch. */
static void dilate_bytes(const unsigned char *m, Py_ssize_t s, int r, unsigned char *out, unsigned char *tmp) {
    for (Py_ssize_t y = 0; y < s; y++)
        for (Py_ssize_t c = 0; c < s; c++) {
            unsigned char any = 0;
            for (Py_ssize_t d = c - r; d <= c + r && !any; d++)
                if (d >= 0 && d < s && m[y * s + d]) any = 1;
            tmp[y * s + c] = any;
        }
    for (Py_ssize_t y = 0; y < s; y++)
        for (Py_ssize_t c = 0; c < s; c++) {
            unsigned char any = 0;
            for (Py_ssize_t d = y - r; d <= y + r && !any; d++)
                if (d >= 0 && d < s && tmp[d * s + c]) any = 1;
            out[y * s + c] = any;
        }
}

static inline void use_pixel(Used *u, double val, double b0, double bg, int64_t X, int64_t Y) {
    double wt = val - b0, sg = val - bg;
    Py_ssize_t j = u->m++;
    u->x[j] = (double)X;
    u->y[j] = (double)Y;
    u->w[j] = wt > 0.0 ? wt : 0.0;
    u->sp[j] = sg > 0.0 ? sg : 0.0;
    u->par[j] = (unsigned char)((X + Y) & 1);
}

/* One window of side s <= 64 as rows of bits: its background (returned), its deviations
 * appended to dev (when dev), and its used pixels into u. */
static double gather_bits(const WinCtx *cx, Py_ssize_t i, int64_t X0, int64_t Y0, Py_ssize_t s,
                          double base, double *ring, double *dev, Py_ssize_t *n_dev, Used *u) {
    uint64_t in[64], mine[64], oth[64], near[64], tmp[64];
    Py_ssize_t c0 = X0 < 0 ? -X0 : 0, c1 = X0 + s > cx->w ? cx->w - X0 : s;   /* columns in the image */
    uint64_t cols = c1 > c0 ? (c1 - c0 >= 64 ? ~0ULL : ((1ULL << (c1 - c0)) - 1) << c0) : 0;
    for (Py_ssize_t r = 0; r < s; r++) {
        int64_t Y = Y0 + r;
        in[r] = Y >= 0 && Y < cx->h ? cols : 0;
        mine[r] = 0;
        oth[r] = in[r] ? taken_bits(cx->taken, (Py_ssize_t)(Y * cx->w + X0 + c0), c1 - c0) << c0 : 0;
    }
    for (int64_t p = cx->starts[i]; p < cx->starts[i + 1]; p++) {
        int64_t lx = cx->px[p] - X0, ly = cx->py[p] - Y0;
        if (lx >= 0 && lx < s && ly >= 0 && ly < s) mine[ly] |= 1ULL << lx;
    }
    for (Py_ssize_t r = 0; r < s; r++) oth[r] &= ~mine[r];
    dilate_bits(mine, s, 2, near);
    Py_ssize_t cnt = 0;
    for (Py_ssize_t r = 0; r < s; r++)
        for (uint64_t b = in[r] & ~oth[r] & ~near[r]; b; b &= b - 1)
            ring[cnt++] = pixel_at(cx, X0 + lowest_bit(b), Y0 + r);
    double bg = cnt ? (cx->itemsize == 1 ? median_u8(ring, cnt) : median(ring, cnt)) : cx->fallback;
    if (isnan(bg)) bg = cx->fallback;
    if (dev) {
        for (Py_ssize_t r = 0; r < s; r++) tmp[r] = mine[r] | oth[r];
        dilate_bits(tmp, s, 2, near);
        for (Py_ssize_t r = 0; r < s; r++)
            for (uint64_t b = in[r] & ~near[r]; b; b &= b - 1)
                dev[(*n_dev)++] = pixel_at(cx, X0 + lowest_bit(b), Y0 + r) - bg;
    }
    double b0 = isnan(base) ? bg : base;
    dilate_bits(mine, s, cx->grow, near);
    u->m = 0;
    for (Py_ssize_t r = 0; r < s; r++)
        for (uint64_t b = near[r] & in[r] & ~oth[r]; b; b &= b - 1) {
            int64_t X = X0 + lowest_bit(b), Y = Y0 + r;
            use_pixel(u, pixel_at(cx, X, Y), b0, bg, X, Y);
        }
    return bg;
}

/* The same for any side, with byte masks (flags: 6 s^2 bytes of scratch). */
static double gather_bytes(const WinCtx *cx, Py_ssize_t i, int64_t X0, int64_t Y0, Py_ssize_t s,
                           double base, double *ring, double *dev, Py_ssize_t *n_dev, Used *u,
                           unsigned char *flags) {
    Py_ssize_t ss = s * s;
    unsigned char *in = flags, *mine = flags + ss, *oth = flags + 2 * ss, *near = flags + 3 * ss;
    unsigned char *tmp = flags + 4 * ss, *both = flags + 5 * ss;
    for (Py_ssize_t r = 0; r < s; r++)
        for (Py_ssize_t c = 0; c < s; c++) {
            int64_t X = X0 + c, Y = Y0 + r;
            Py_ssize_t q = r * s + c;
            in[q] = X >= 0 && X < cx->w && Y >= 0 && Y < cx->h;
            oth[q] = in[q] ? (unsigned char)taken_at(cx, X, Y) : 0;
            mine[q] = 0;
        }
    for (int64_t p = cx->starts[i]; p < cx->starts[i + 1]; p++) {
        int64_t lx = cx->px[p] - X0, ly = cx->py[p] - Y0;
        if (lx >= 0 && lx < s && ly >= 0 && ly < s) {
            mine[ly * s + lx] = 1;
            oth[ly * s + lx] = 0;
        }
    }
    dilate_bytes(mine, s, 2, near, tmp);
    Py_ssize_t cnt = 0;
    for (Py_ssize_t r = 0; r < s; r++)
        for (Py_ssize_t c = 0; c < s; c++) {
            Py_ssize_t q = r * s + c;
            if (in[q] && !oth[q] && !near[q]) ring[cnt++] = pixel_at(cx, X0 + c, Y0 + r);
        }
    double bg = cnt ? (cx->itemsize == 1 ? median_u8(ring, cnt) : median(ring, cnt)) : cx->fallback;
    if (isnan(bg)) bg = cx->fallback;
    if (dev) {
        for (Py_ssize_t q = 0; q < ss; q++) both[q] = mine[q] | oth[q];
        dilate_bytes(both, s, 2, near, tmp);
        for (Py_ssize_t r = 0; r < s; r++)
            for (Py_ssize_t c = 0; c < s; c++) {
                Py_ssize_t q = r * s + c;
                if (in[q] && !near[q]) dev[(*n_dev)++] = pixel_at(cx, X0 + c, Y0 + r) - bg;
            }
    }
    double b0 = isnan(base) ? bg : base;
    dilate_bytes(mine, s, cx->grow, near, tmp);
    u->m = 0;
    for (Py_ssize_t r = 0; r < s; r++)
        for (Py_ssize_t c = 0; c < s; c++) {
            Py_ssize_t q = r * s + c;
            if (near[q] && in[q] && !oth[q]) use_pixel(u, pixel_at(cx, X0 + c, Y0 + r), b0, bg, X0 + c, Y0 + r);
        }
    return bg;
}

static void window_columns_of(const Used *u, double bg, double *o) {
    Py_ssize_t m = u->m;
    double peak = 0.0, sp_peak = 0.0, sw = 0, swx = 0, swy = 0;
    for (Py_ssize_t j = 0; j < m; j++) {
        double wt = u->w[j];
        if (wt > peak) {
            peak = wt;
            sp_peak = u->sp[j];
        }
        sw += wt;
        swx += wt * u->x[j];
        swy += wt * u->y[j];
    }
    double x = swx / sw, y = swy / sw, lev = CORE_LEVEL * peak;
    double a = 0, b = 0, aw = 0, bw = 0, sc = 0, scx = 0, scy = 0, s_w = 0, s_b = 0;
    double wx = 0, wy = 0, bx = 0, by = 0, ncore = 0;
    for (Py_ssize_t j = 0; j < m; j++) {
        double xv = u->x[j], yv = u->y[j], wt = u->w[j], sg = u->sp[j];
        double dx = xv - x, dy = yv - y, qq = 0.5 * (dx * dx + dy * dy);
        a += qq;
        b += qq * sg;
        if (wt > 0.0) {
            aw += qq;
            bw += qq * sg;
        }
        double cv = wt - lev;
        cv = cv > 0.0 ? cv : 0.0;
        sc += cv;
        scx += cv * xv;
        scy += cv * yv;
        if (cv > 0.0) ncore += 1.0;
        double ww = u->par[j] ? wt : 0.0, wb = wt - ww;
        s_w += ww;
        s_b += wb;
        wx += ww * xv;
        wy += ww * yv;
        bx += wb * xv;
        by += wb * yv;
    }
    double xc = scx / sc, yc = scy / sc;
    double ac = 0, bc = 0, gx = 0, gy = 0;
    for (Py_ssize_t j = 0; j < m; j++) {
        double cv = u->w[j] - lev;
        double inside = cv > 0.0 ? 1.0 : 0.0;
        double ex = u->x[j] - xc, ey = u->y[j] - yc, qc = 0.5 * (ex * ex + ey * ey) * inside;
        ac += qc;
        bc += qc * u->sp[j];
        gx += ex * inside;
        gy += ey * inside;
    }
    double sw2 = sw * sw, sc2 = sc * sc;
    o[0] = x;
    o[1] = y;
    o[2] = a / sw2;
    o[3] = b / sw2;
    o[4] = ac / sc2;
    o[5] = bc / sc2;
    gx = gx / sc;
    gy = gy / sc;
    o[6] = (CORE_LEVEL * CORE_LEVEL * 0.5) * (gx * gx + gy * gy);
    o[7] = peak;
    o[8] = 0.5 * ((x - xc) * (x - xc) + (y - yc) * (y - yc));
    double dxs = wx / s_w - bx / s_b, dys = wy / s_w - by / s_b;
    o[9] = (dxs * dxs + dys * dys) / 8.0;
    o[10] = ncore;
    o[11] = bg;
    o[12] = sp_peak;
    o[13] = aw / sw2;
    o[14] = bw / sw2;
}

static PyObject *py_window_sums(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_img, *o_starts, *o_px, *o_py, *o_sx, *o_sy, *o_x0, *o_y0, *o_side, *o_base, *o_out;
    Py_ssize_t h, w;
    int itemsize, grow, deviations;
    double fallback;
    if (!PyArg_ParseTuple(args, "OnniOOOOOOOOidOOp", &o_img, &h, &w, &itemsize, &o_starts, &o_px, &o_py,
                          &o_sx, &o_sy, &o_x0, &o_y0, &o_side, &grow, &fallback, &o_base, &o_out, &deviations))
        return NULL;
    Py_buffer img, bst, bpx, bpy, bsx, bsy, bx0, by0, bsd, bba, bou;
    Py_buffer *bufs[11] = {&img, &bst, &bpx, &bpy, &bsx, &bsy, &bx0, &by0, &bsd, &bba, &bou};
    PyObject *objs[11] = {o_img, o_starts, o_px, o_py, o_sx, o_sy, o_x0, o_y0, o_side, o_base, o_out};
    int got = 0;
    for (; got < 11; got++) {
        int fl = got < 10 ? PyBUF_C_CONTIGUOUS : PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE;
        if (PyObject_GetBuffer(objs[got], bufs[got], fl) < 0) break;
    }
    PyObject *res = NULL;
    uint8_t *taken = NULL;
    double *work = NULL, *dev = NULL;
    unsigned char *flags = NULL;
    if (got < 11) goto done;
    if (h < 0 || w < 0 || (itemsize != 1 && itemsize != 2) || img.len != h * w * itemsize) {
        PyErr_SetString(PyExc_ValueError, "image buffer does not match its shape and item size");
        goto done;
    }
    Py_ssize_t n = bst.len / 8 - 1, n_px = bpx.len / 8, n_small = bsx.len / 8;
    if (n < 0 || bpy.len != bpx.len || bsy.len != bsx.len || bx0.len != n * 8 || by0.len != n * 8
        || bsd.len != n * 8 || bba.len != n * 8 || bou.len != n * WS_COLS * 8 || grow < 0) {
        PyErr_SetString(PyExc_ValueError, "window_sums: inconsistent arrays");
        goto done;
    }
    const int64_t *starts = (const int64_t *)bst.buf, *px = (const int64_t *)bpx.buf;
    const int64_t *py = (const int64_t *)bpy.buf, *sx = (const int64_t *)bsx.buf;
    const int64_t *sy = (const int64_t *)bsy.buf, *x0 = (const int64_t *)bx0.buf;
    const int64_t *y0 = (const int64_t *)by0.buf, *side = (const int64_t *)bsd.buf;
    const double *base = (const double *)bba.buf;
    double *out = (double *)bou.buf;
    Py_ssize_t s_max = 1, win_px = 0, n_dev = 0;
    if (starts[0] != 0 || starts[n] != n_px) {
        PyErr_SetString(PyExc_ValueError, "window_sums: starts do not match the pixels");
        goto done;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (side[i] < 1 || starts[i + 1] < starts[i]) {
            PyErr_SetString(PyExc_ValueError, "window_sums: bad window side or starts");
            goto done;
        }
        if (side[i] > s_max) s_max = side[i];
        win_px += side[i] * side[i];
    }
    for (Py_ssize_t p = 0; p < n_px; p++)
        if (px[p] < 0 || px[p] >= w || py[p] < 0 || py[p] >= h) {
            PyErr_SetString(PyExc_ValueError, "window_sums: a blob pixel outside the image");
            goto done;
        }
    for (Py_ssize_t p = 0; p < n_small; p++)
        if (sx[p] < 0 || sx[p] >= w || sy[p] < 0 || sy[p] >= h) {
            PyErr_SetString(PyExc_ValueError, "window_sums: a small-region pixel outside the image");
            goto done;
        }
    Py_ssize_t ss_max = s_max * s_max;
    taken = (uint8_t *)calloc((size_t)((h * w + 7) / 8 + 16), 1);
    work = (double *)malloc((size_t)ss_max * 5 * sizeof(double));
    flags = (unsigned char *)malloc((size_t)ss_max * 7);
    if (deviations) dev = (double *)malloc((size_t)(win_px ? win_px : 1) * sizeof(double));
    if (!taken || !work || !flags || (deviations && !dev)) {
        PyErr_NoMemory();
        goto done;
    }
    double med = NAN, mad = NAN;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n_px; p++) {
        Py_ssize_t q = py[p] * w + px[p];
        taken[q >> 3] |= (uint8_t)(1u << (q & 7));
    }
    for (Py_ssize_t p = 0; p < n_small; p++) {
        Py_ssize_t q = sy[p] * w + sx[p];
        taken[q >> 3] |= (uint8_t)(1u << (q & 7));
    }
    WinCtx cx = {img.buf, h, w, itemsize, taken, starts, px, py, grow, fallback};
    Used u = {work + ss_max, work + 2 * ss_max, work + 3 * ss_max, work + 4 * ss_max, flags + 6 * ss_max, 0};
    for (Py_ssize_t i = 0; i < n; i++) {
        double bg = side[i] <= 64
                        ? gather_bits(&cx, i, x0[i], y0[i], side[i], base[i], work, dev, &n_dev, &u)
                        : gather_bytes(&cx, i, x0[i], y0[i], side[i], base[i], work, dev, &n_dev, &u, flags);
        window_columns_of(&u, bg, out + i * WS_COLS);
    }
    if (n_dev > 0 && (itemsize != 1 || dev_median_mad_u8(dev, n_dev, &med, &mad) < 0)) {
        med = median(dev, n_dev);
        for (Py_ssize_t j = 0; j < n_dev; j++) dev[j] = fabs(dev[j] - med);
        mad = median(dev, n_dev);
    }
    Py_END_ALLOW_THREADS
    res = Py_BuildValue("ndd", n_dev, med, mad);
done:
    free(taken);
    free(work);
    free(flags);
    free(dev);
    for (int q = 0; q < got; q++) PyBuffer_Release(bufs[q]);
    return res;
}

/* frame_sums: everything grey_com and grey_com_bg need of one image's blobs, in one call.
 *
 * The windows of detect.regions.Blobs.window_groups and detect.window_stats._window_frames
 * are made here (the same groups: blobs sorted by size (stable), the largest split off
 * while that saves more than `overhead` window pixels, each group cut into pieces of at
 * most `max_pixels` window pixels; a window's side is its piece's largest bounding-box
 * extent + 2 pad, pad = grow + 2), and then the window sums of window_sums for grow1 (with
 * the deviations: window_stats's pass) and, when grow2 >= 0, for grow2 (the background
 * subtracted: grey_com_bg's pass at its own grow), sharing one map of the regions' pixels.
 * With out_blob, also each blob's own pixels (grey_com's sums, in pixel order as numpy's
 * bincount adds them): sum(I), sum(I x) / sum(I), sum(I y) / sum(I), and with
 * d2 = ((x_i - x)^2 + (y_i - y)^2) / 2, sig_i = max(I_i - bg, 0) (bg: blob_bg[i], or the
 * blob's dimmest pixel less one where that is NaN): sum(d2), sum(d2 sig).
 * Returns (count, median, MAD) of the deviations, and the number of grow1's window groups. */
#define FB_COLS 5

typedef struct {
    int64_t ext;
    Py_ssize_t at;
} ExtAt;

static int ext_order(const void *a, const void *b) {
    const ExtAt *p = (const ExtAt *)a, *q = (const ExtAt *)b;
    if (p->ext != q->ext) return p->ext < q->ext ? -1 : 1;
    return p->at < q->at ? -1 : (p->at > q->at);       /* ties in index order: a stable sort */
}

/* Window frames of window_groups(pad) for blobs 0..n-1 (bbox (n, 4) int64): x0, y0, side
 * per blob, and the number of groups returned. ord (n), side2 (n) scratch. */
static Py_ssize_t group_frames(const int64_t *bbox, Py_ssize_t n, int64_t pad, double overhead,
                               int64_t max_pixels, ExtAt *ord, double *side2,
                               int64_t *x0, int64_t *y0, int64_t *side) {
    if (n == 0) return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t *b = bbox + 4 * i;
        int64_t ex = b[2] - b[0] + 1, ey = b[3] - b[1] + 1;
        ord[i].ext = ex > ey ? ex : ey;
        ord[i].at = i;
    }
    qsort(ord, (size_t)n, sizeof(ExtAt), ext_order);
    for (Py_ssize_t i = 0; i < n; i++) {
        double s = (double)(ord[i].ext + 2 * pad);
        side2[i] = s * s;
    }
    Py_ssize_t n_groups = 0, end = n;
    for (;;) {                                 /* groups [lo, end) from the largest down */
        Py_ssize_t lo = 0;
        if (end > 1) {
            Py_ssize_t best = 1;
            double best_v = 0.0;
            for (Py_ssize_t i = 1; i < end; i++) {
                double v = (double)i * side2[i - 1] + (double)(end - i) * side2[end - 1] + overhead;
                if (i == 1 || v < best_v) {
                    best_v = v;
                    best = i;
                }
            }
            if (!(best_v >= (double)end * side2[end - 1])) lo = best;
        }
        /* group [lo, end): pieces of at most `per` blobs, each window the piece's largest */
        int64_t big = ord[end - 1].ext + 2 * pad;
        int64_t per = max_pixels / (big * big);
        if (per < 1) per = 1;
        for (Py_ssize_t j = lo; j < end; j += per) {
            Py_ssize_t stop = j + per < end ? j + per : end;
            int64_t ext = ord[stop - 1].ext;
            int64_t s = (ext > 1 ? ext : 1) + 2 * pad;
            for (Py_ssize_t q = j; q < stop; q++) side[ord[q].at] = s;
            n_groups++;
        }
        if (lo == 0) break;
        end = lo;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t *b = bbox + 4 * i;
        x0[i] = (b[0] + b[2]) / 2 - (side[i] - 1) / 2;
        y0[i] = (b[1] + b[3]) / 2 - (side[i] - 1) / 2;
    }
    return n_groups;
}

static void blob_sums(const WinCtx *cx, Py_ssize_t n, const double *blob_bg, double *o) {
    for (Py_ssize_t i = 0; i < n; i++, o += FB_COLS) {
        double sw = 0.0, swx = 0.0, swy = 0.0, lo = INFINITY;
        for (int64_t p = cx->starts[i]; p < cx->starts[i + 1]; p++) {
            double v = pixel_at(cx, cx->px[p], cx->py[p]);
            sw += v;
            swx += v * (double)cx->px[p];
            swy += v * (double)cx->py[p];
            if (v < lo) lo = v;
        }
        double x = swx / sw, y = swy / sw;
        double bg = blob_bg && !isnan(blob_bg[i]) ? blob_bg[i] : lo - 1.0;
        double a = 0.0, b = 0.0;
        for (int64_t p = cx->starts[i]; p < cx->starts[i + 1]; p++) {
            double v = pixel_at(cx, cx->px[p], cx->py[p]);
            double dx = (double)cx->px[p] - x, dy = (double)cx->py[p] - y;
            double q = 0.5 * (dx * dx + dy * dy), sg = v - bg;
            a += q;
            b += q * (sg > 0.0 ? sg : 0.0);
        }
        o[0] = sw;
        o[1] = x;
        o[2] = y;
        o[3] = a;
        o[4] = b;
    }
}

static PyObject *py_frame_sums(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_img, *o_starts, *o_px, *o_py, *o_sx, *o_sy, *o_bbox, *o_out1, *o_out2, *o_bbg, *o_ob;
    Py_ssize_t h, w;
    int itemsize, grow1, grow2;
    double fallback, overhead;
    long long max_pixels;
    if (!PyArg_ParseTuple(args, "OnniOOOOOOddLiOiOOO", &o_img, &h, &w, &itemsize, &o_starts, &o_px,
                          &o_py, &o_sx, &o_sy, &o_bbox, &fallback, &overhead, &max_pixels, &grow1,
                          &o_out1, &grow2, &o_out2, &o_bbg, &o_ob))
        return NULL;
    enum { NB = 11 };
    Py_buffer bufs[NB];
    PyObject *objs[NB] = {o_img, o_starts, o_px, o_py, o_sx, o_sy, o_bbox, o_out1, o_out2, o_bbg, o_ob};
    int held[NB] = {0};
    PyObject *res = NULL;
    uint8_t *taken = NULL;
    double *work = NULL, *dev = NULL, *side2 = NULL;
    unsigned char *flags = NULL;
    int64_t *frames = NULL;
    ExtAt *ord = NULL;
    for (int q = 0; q < NB; q++) {
        if (objs[q] == Py_None) {
            if (q < 8) {
                PyErr_SetString(PyExc_ValueError, "frame_sums: a required array is None");
                goto done;
            }
            continue;
        }
        int fl = (q == 7 || q == 8 || q == 10) ? PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE : PyBUF_C_CONTIGUOUS;
        if (PyObject_GetBuffer(objs[q], &bufs[q], fl) < 0) goto done;
        held[q] = 1;
    }
    if (h < 0 || w < 0 || (itemsize != 1 && itemsize != 2) || bufs[0].len != h * w * itemsize) {
        PyErr_SetString(PyExc_ValueError, "image buffer does not match its shape and item size");
        goto done;
    }
    Py_ssize_t n = bufs[1].len / 8 - 1, n_px = bufs[2].len / 8, n_small = bufs[4].len / 8;
    if (n < 0 || bufs[3].len != bufs[2].len || bufs[5].len != bufs[4].len || bufs[6].len != n * 32
        || bufs[7].len != n * WS_COLS * 8 || grow1 < 0 || max_pixels < 1
        || (grow2 >= 0 && (!held[8] || bufs[8].len != n * WS_COLS * 8))
        || (held[9] && bufs[9].len != n * 8) || (held[10] && bufs[10].len != n * FB_COLS * 8)) {
        PyErr_SetString(PyExc_ValueError, "frame_sums: inconsistent arrays");
        goto done;
    }
    const int64_t *starts = (const int64_t *)bufs[1].buf, *px = (const int64_t *)bufs[2].buf;
    const int64_t *py = (const int64_t *)bufs[3].buf, *sx = (const int64_t *)bufs[4].buf;
    const int64_t *sy = (const int64_t *)bufs[5].buf, *bbox = (const int64_t *)bufs[6].buf;
    if (starts[0] != 0 || starts[n] != n_px) {
        PyErr_SetString(PyExc_ValueError, "frame_sums: starts do not match the pixels");
        goto done;
    }
    for (Py_ssize_t i = 0; i < n; i++)
        if (starts[i + 1] < starts[i] || bbox[4 * i] < 0 || bbox[4 * i + 1] < 0
            || bbox[4 * i + 2] < bbox[4 * i] || bbox[4 * i + 3] < bbox[4 * i + 1]) {
            PyErr_SetString(PyExc_ValueError, "frame_sums: bad starts or bounding box");
            goto done;
        }
    for (Py_ssize_t p = 0; p < n_px; p++)
        if (px[p] < 0 || px[p] >= w || py[p] < 0 || py[p] >= h) {
            PyErr_SetString(PyExc_ValueError, "frame_sums: a blob pixel outside the image");
            goto done;
        }
    for (Py_ssize_t p = 0; p < n_small; p++)
        if (sx[p] < 0 || sx[p] >= w || sy[p] < 0 || sy[p] >= h) {
            PyErr_SetString(PyExc_ValueError, "frame_sums: a small-region pixel outside the image");
            goto done;
        }
    Py_ssize_t nn = n ? n : 1;
    frames = (int64_t *)malloc((size_t)nn * 6 * sizeof(int64_t));
    ord = (ExtAt *)malloc((size_t)nn * sizeof(ExtAt));
    side2 = (double *)malloc((size_t)nn * sizeof(double));
    taken = (uint8_t *)calloc((size_t)((h * w + 7) / 8 + 16), 1);
    if (!frames || !ord || !side2 || !taken) {
        PyErr_NoMemory();
        goto done;
    }
    int64_t *x1 = frames, *y1 = frames + nn, *s1 = frames + 2 * nn;
    int64_t *x2 = frames + 3 * nn, *y2 = frames + 4 * nn, *s2 = frames + 5 * nn;
    Py_ssize_t n_groups = group_frames(bbox, n, grow1 + 2, overhead, (int64_t)max_pixels, ord, side2,
                                       x1, y1, s1);
    if (grow2 >= 0)
        group_frames(bbox, n, grow2 + 2, overhead, (int64_t)max_pixels, ord, side2, x2, y2, s2);
    Py_ssize_t s_max = 1, win_px = 0, n_dev = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (s1[i] > s_max) s_max = s1[i];
        if (grow2 >= 0 && s2[i] > s_max) s_max = s2[i];
        win_px += s1[i] * s1[i];
    }
    Py_ssize_t ss_max = s_max * s_max;
    work = (double *)malloc((size_t)ss_max * 5 * sizeof(double));
    flags = (unsigned char *)malloc((size_t)ss_max * 7);
    dev = (double *)malloc((size_t)(win_px ? win_px : 1) * sizeof(double));
    if (!work || !flags || !dev) {
        PyErr_NoMemory();
        goto done;
    }
    double med = NAN, mad = NAN;
    const double *bbg = held[9] ? (const double *)bufs[9].buf : NULL;
    double *out1 = (double *)bufs[7].buf, *out2 = held[8] ? (double *)bufs[8].buf : NULL;
    double *ob = held[10] ? (double *)bufs[10].buf : NULL;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n_px; p++) {
        Py_ssize_t q = py[p] * w + px[p];
        taken[q >> 3] |= (uint8_t)(1u << (q & 7));
    }
    for (Py_ssize_t p = 0; p < n_small; p++) {
        Py_ssize_t q = sy[p] * w + sx[p];
        taken[q >> 3] |= (uint8_t)(1u << (q & 7));
    }
    WinCtx cx = {bufs[0].buf, h, w, itemsize, taken, starts, px, py, grow1, fallback};
    Used u = {work + ss_max, work + 2 * ss_max, work + 3 * ss_max, work + 4 * ss_max, flags + 6 * ss_max, 0};
    for (Py_ssize_t i = 0; i < n; i++) {
        double bg = s1[i] <= 64 ? gather_bits(&cx, i, x1[i], y1[i], s1[i], NAN, work, dev, &n_dev, &u)
                                : gather_bytes(&cx, i, x1[i], y1[i], s1[i], NAN, work, dev, &n_dev, &u, flags);
        window_columns_of(&u, bg, out1 + i * WS_COLS);
    }
    if (grow2 >= 0) {
        cx.grow = grow2;
        for (Py_ssize_t i = 0; i < n; i++) {
            double bg = s2[i] <= 64 ? gather_bits(&cx, i, x2[i], y2[i], s2[i], NAN, work, NULL, NULL, &u)
                                    : gather_bytes(&cx, i, x2[i], y2[i], s2[i], NAN, work, NULL, NULL, &u, flags);
            window_columns_of(&u, bg, out2 + i * WS_COLS);
        }
    }
    if (ob) blob_sums(&cx, n, bbg, ob);
    if (n_dev > 0 && (itemsize != 1 || dev_median_mad_u8(dev, n_dev, &med, &mad) < 0)) {
        med = median(dev, n_dev);
        for (Py_ssize_t j = 0; j < n_dev; j++) dev[j] = fabs(dev[j] - med);
        mad = median(dev, n_dev);
    }
    Py_END_ALLOW_THREADS
    res = Py_BuildValue("nddn", n_dev, med, mad, n_groups);
done:
    free(taken);
    free(work);
    free(flags);
    free(dev);
    free(frames);
    free(ord);
    free(side2);
    for (int q = 0; q < NB; q++)
        if (held[q]) PyBuffer_Release(&bufs[q]);
    return res;
}

/* centroid_sigma(cols, v0, slope, gate2, min_core, mode, out): the centre and sigma of each
 * blob from its window_sums columns (float64 (n, 15)) under the pixel noise v0 + slope s,
 * into out (float64 (n, 3): x, y, sigma), as detect.centroid computes them in numpy, bit
 * for bit:
 *   mode 1 (_windowed_centroid): var = c2 v0 + c3 slope; vd = max((c4 v0 + c5 slope) -
 *     (c13 v0 + c14 slope), 0) + c6 (v0 + slope c12);
 *   mode 0 (WindowStats.var + WindowStats.excess): var as mode 1; vd = max((c4 - c2) v0 +
 *     (c5 - c3) slope, 0) + c6 (v0 + slope c7);
 * excess = d2 - vd where c10 >= min_core and d2 > gate2 vd, else 0 (d2 = c8; NaN -> 0, an
 * infinity -> the largest double, as numpy.nan_to_num); sigma = sqrt(var + excess); a blob
 * whose x or y is not finite gets a NaN sigma (mode 1: NaN for all three).
 * mode 2 (grey_com, with blob: frame_sums's out_blob (n, 5)): x, y the blob sums' centre,
 * sigma = sqrt((b3 v0 + b4 slope) / b0^2 + bias + excess), bias = ((c0 - x)^2 + (c1 - y)^2)
 * / 2 (NaN -> 0), excess as mode 0. */
static PyObject *py_centroid_sigma(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_cols, *o_out, *o_blob = Py_None;
    double v0, slope, gate2, min_core;
    int mode;
    if (!PyArg_ParseTuple(args, "OddddiO|O", &o_cols, &v0, &slope, &gate2, &min_core, &mode, &o_out,
                          &o_blob))
        return NULL;
    Py_buffer bc, bo, bb;
    bb.obj = NULL;
    if (PyObject_GetBuffer(o_cols, &bc, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (PyObject_GetBuffer(o_out, &bo, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&bc);
        return NULL;
    }
    if (o_blob != Py_None && PyObject_GetBuffer(o_blob, &bb, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&bc);
        PyBuffer_Release(&bo);
        return NULL;
    }
    Py_ssize_t n = bc.len / (WS_COLS * 8);
    if (bc.len != n * WS_COLS * 8 || bo.len != n * 3 * 8 || (mode == 2) != (bb.obj != NULL)
        || (bb.obj && bb.len != n * FB_COLS * 8)) {
        PyBuffer_Release(&bc);
        PyBuffer_Release(&bo);
        if (bb.obj) PyBuffer_Release(&bb);
        PyErr_SetString(PyExc_ValueError, "centroid_sigma: inconsistent arrays");
        return NULL;
    }
    const double *c = (const double *)bc.buf;
    double *o = (double *)bo.buf;
    const double *bs = bb.obj ? (const double *)bb.buf : NULL;
    for (Py_ssize_t i = 0; i < n; i++, c += WS_COLS, o += 3) {
        if (mode == 2) {   /* grey_com: its blob sums, the window's centre and excess */
            const double *q = bs + i * FB_COLS;
            double sw = q[0], gx = q[1], gy = q[2];
            double var = (q[3] * v0 + q[4] * slope) / (sw * sw);
            double bias = 0.5 * ((c[0] - gx) * (c[0] - gx) + (c[1] - gy) * (c[1] - gy));
            if (isnan(bias)) bias = 0.0;
            else if (isinf(bias)) bias = bias > 0 ? DBL_MAX : -DBL_MAX;
            double dv = (c[4] - c[2]) * v0 + (c[5] - c[3]) * slope;
            double vd = (dv >= 0.0 || isnan(dv) ? dv : 0.0) + c[6] * (v0 + slope * c[7]);
            double ex = c[10] >= min_core && c[8] > gate2 * vd ? c[8] - vd : 0.0;
            if (isnan(ex)) ex = 0.0;
            else if (isinf(ex)) ex = ex > 0 ? DBL_MAX : -DBL_MAX;
            o[0] = gx;
            o[1] = gy;
            o[2] = sqrt(var + bias + ex);
            continue;
        }
        double x = c[0], y = c[1];
        double var = c[2] * v0 + c[3] * slope, vd;
        if (mode == 1) {
            double var_w = c[13] * v0 + c[14] * slope, var_c = c[4] * v0 + c[5] * slope;
            double dv = var_c - var_w;
            vd = (dv >= 0.0 || isnan(dv) ? dv : 0.0) + c[6] * (v0 + slope * c[12]);
        } else {
            double dv = (c[4] - c[2]) * v0 + (c[5] - c[3]) * slope;
            vd = (dv >= 0.0 || isnan(dv) ? dv : 0.0) + c[6] * (v0 + slope * c[7]);
        }
        double d2 = c[8];
        double ex = c[10] >= min_core && d2 > gate2 * vd ? d2 - vd : 0.0;
        if (isnan(ex)) ex = 0.0;
        else if (isinf(ex)) ex = ex > 0 ? DBL_MAX : -DBL_MAX;
        double sg = sqrt(var + ex);
        if (!isfinite(x) || !isfinite(y)) {
            sg = NAN;
            if (mode == 1) x = y = NAN;
        }
        o[0] = x;
        o[1] = y;
        o[2] = sg;
    }
    PyBuffer_Release(&bc);
    PyBuffer_Release(&bo);
    if (bb.obj) PyBuffer_Release(&bb);
    Py_RETURN_NONE;
}

static PyObject *py_tail_histogram(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj;
    Py_ssize_t h, w;
    int itemsize;
    long level;
    if (!PyArg_ParseTuple(args, "Onnil", &obj, &h, &w, &itemsize, &level)) return NULL;
    Py_buffer buf;
    if (get_image(obj, &buf, h, w, itemsize) < 0) return NULL;
    Py_ssize_t bins = itemsize == 1 ? 256 : 65536;
    PyObject *res = PyBytes_FromStringAndSize(NULL, bins * (Py_ssize_t)sizeof(int64_t));
    if (!res) {
        PyBuffer_Release(&buf);
        return NULL;
    }
    int64_t *hist = (int64_t *)PyBytes_AS_STRING(res);
    memset(hist, 0, (size_t)bins * sizeof(int64_t));
    if (level < bins - 1) {
        unsigned t = level < 0 ? 0 : (unsigned)level;
        Py_ssize_t n = h * w;
        Py_BEGIN_ALLOW_THREADS
        if (itemsize == 1) {
            const uint8_t *p = (const uint8_t *)buf.buf;
            Py_ssize_t i = 0;
            if (level < 0) {
                for (; i < n; i++) hist[p[i]]++;
            } else {
                while (i < n) {
                    i = skip_dark_u8(p, i, n, t);
                    Py_ssize_t end = i + 16 < n ? i + 16 : n;
                    for (; i < end; i++)
                        if (p[i] > t) hist[p[i]]++;
                }
            }
        } else {
            const uint16_t *p = (const uint16_t *)buf.buf;
            for (Py_ssize_t i = 0; i < n; i++)
                if (level < 0 || p[i] > t) hist[p[i]]++;
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&buf);
    return res;
}

/* Count and sum of the pixels above t. With SSE2 (every x86-64) sixteen pixels a step:
 * an unsigned compare as a signed one of the values with their top bit flipped, then
 * the sums of absolute differences against zero add the masked bytes (and the mask's
 * ones) into 64-bit lanes. Elsewhere a branch-free loop. */
static void sums_u8(const uint8_t *p, Py_ssize_t n, unsigned t, int64_t *count, int64_t *sum) {
    int64_t c = 0, s = 0;
    Py_ssize_t i = 0;
#ifdef __SSE2__
    const __m128i flip = _mm_set1_epi8((char)0x80), thr = _mm_set1_epi8((char)(t ^ 0x80u));
    const __m128i one = _mm_set1_epi8(1), zero = _mm_setzero_si128();
    __m128i vs = _mm_setzero_si128(), vc = _mm_setzero_si128();
    for (; i + 16 <= n; i += 16) {
        __m128i v = _mm_loadu_si128((const __m128i *)(p + i));
        __m128i m = _mm_cmpgt_epi8(_mm_xor_si128(v, flip), thr);
        vs = _mm_add_epi64(vs, _mm_sad_epu8(_mm_and_si128(v, m), zero));
        vc = _mm_add_epi64(vc, _mm_sad_epu8(_mm_and_si128(one, m), zero));
    }
    int64_t lanes[2];
    _mm_storeu_si128((__m128i *)lanes, vs);
    s = lanes[0] + lanes[1];
    _mm_storeu_si128((__m128i *)lanes, vc);
    c = lanes[0] + lanes[1];
#endif
    for (; i < n; i++) {
        uint32_t v = p[i];
        uint32_t m = v > t;
        c += m;
        s += v & (0u - m);
    }
    *count = c;
    *sum = s;
}

static void sums_u16(const uint16_t *p, Py_ssize_t n, unsigned t, int64_t *count, int64_t *sum) {
    int64_t c = 0, s = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        uint32_t v = p[i];
        uint32_t m = v > t;
        c += m;
        s += v & (0u - m);
    }
    *count = c;
    *sum = s;
}

/* Count and sum of the uint8 pixels strictly above `level` (>= 0), the image's largest
 * value, and the histogram of those pixels when they are at most `cap` (else None): one pass (the iterative threshold's step,
 * and the histogram that answers its later steps): the count sixteen pixels a step, chunk by
 * chunk, then, when it is within `cap`, the pixels above the level of the chunks that have
 * any are binned (dark blocks skipped sixteen at a time). */
/* sums_u8, and the largest of all n values. */
static void sums_max_u8(const uint8_t *p, Py_ssize_t n, unsigned t, int64_t *count, int64_t *sum,
                        unsigned *top) {
    int64_t c = 0, s = 0;
    unsigned m = 0;
    Py_ssize_t i = 0;
#ifdef __SSE2__
    const __m128i flip = _mm_set1_epi8((char)0x80), thr = _mm_set1_epi8((char)(t ^ 0x80u));
    const __m128i one = _mm_set1_epi8(1), zero = _mm_setzero_si128();
    __m128i vs = _mm_setzero_si128(), vc = _mm_setzero_si128(), vm = _mm_setzero_si128();
    for (; i + 16 <= n; i += 16) {
        __m128i v = _mm_loadu_si128((const __m128i *)(p + i));
        __m128i k = _mm_cmpgt_epi8(_mm_xor_si128(v, flip), thr);
        vs = _mm_add_epi64(vs, _mm_sad_epu8(_mm_and_si128(v, k), zero));
        vc = _mm_add_epi64(vc, _mm_sad_epu8(_mm_and_si128(one, k), zero));
        vm = _mm_max_epu8(vm, v);
    }
    int64_t lanes[2];
    _mm_storeu_si128((__m128i *)lanes, vs);
    s = lanes[0] + lanes[1];
    _mm_storeu_si128((__m128i *)lanes, vc);
    c = lanes[0] + lanes[1];
    uint8_t a[16];
    _mm_storeu_si128((__m128i *)a, vm);
    for (int q = 0; q < 16; q++) if (a[q] > m) m = a[q];
#endif
    for (; i < n; i++) {
        uint32_t v = p[i];
        uint32_t k = v > t;
        c += k;
        s += v & (0u - k);
        if (v > m) m = v;
    }
    *count = c;
    *sum = s;
    *top = m;
}

#define TAIL_CHUNK 8192

/* Add the pixels above t of p[0..n-1] to hist, and their largest to *top. */
static void tail_bins(const uint8_t *p, Py_ssize_t n, unsigned t, int64_t *hist, unsigned *top) {
    for (Py_ssize_t i = 0; i < n;) {
        i = skip_dark_u8(p, i, n, t);
        Py_ssize_t end = i + 16 < n ? i + 16 : n;
        for (; i < end; i++) {
            unsigned v = p[i];
            if (v > t) {
                hist[v]++;
                if (v > *top) *top = v;
            }
        }
    }
}

static PyObject *py_tail_stats(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj;
    Py_ssize_t h, w, cap;
    long level;
    if (!PyArg_ParseTuple(args, "Onnln", &obj, &h, &w, &level, &cap)) return NULL;
    if (level < 0 || level > 255) {
        PyErr_SetString(PyExc_ValueError, "tail_stats: level must be in [0, 255]");
        return NULL;
    }
    Py_buffer buf;
    if (get_image(obj, &buf, h, w, 1) < 0) return NULL;
    int64_t hist[256];
    memset(hist, 0, sizeof(hist));
    int64_t count = 0, sum = 0;
    unsigned top = 0, t = (unsigned)level;
    Py_ssize_t n = h * w, n_chunks = (n + TAIL_CHUNK - 1) / TAIL_CHUNK;
    unsigned char *lit = (unsigned char *)malloc((size_t)(n_chunks ? n_chunks : 1));
    if (!lit) {
        PyBuffer_Release(&buf);
        return PyErr_NoMemory();
    }
    int kept;
    Py_BEGIN_ALLOW_THREADS
    const uint8_t *p = (const uint8_t *)buf.buf;
    /* the count and sum sixteen pixels a step, chunk by chunk, noting the chunks with a pixel
     * above the level; then, if they are at most the cap, the histogram of those chunks */
    for (Py_ssize_t j = 0; j < n_chunks; j++) {
        Py_ssize_t i0 = j * TAIL_CHUNK, len = n - i0 < TAIL_CHUNK ? n - i0 : TAIL_CHUNK;
        int64_t c = 0, sm = 0;
        unsigned m = 0;
        sums_max_u8(p + i0, len, t, &c, &sm, &m);
        if (m > top) top = m;
        lit[j] = c > 0;
        count += c;
        sum += sm;
    }
    kept = count <= cap;
    for (Py_ssize_t j = 0; kept && j < n_chunks; j++) {
        if (!lit[j]) continue;
        Py_ssize_t i0 = j * TAIL_CHUNK, len = n - i0 < TAIL_CHUNK ? n - i0 : TAIL_CHUNK;
        tail_bins(p + i0, len, t, hist, &top);
    }
    Py_END_ALLOW_THREADS
    free(lit);
    PyBuffer_Release(&buf);
    if (!kept) return Py_BuildValue("LLiO", (long long)count, (long long)sum, (int)top, Py_None);
    return Py_BuildValue("LLiy#", (long long)count, (long long)sum, (int)top,
                         (const char *)hist, (Py_ssize_t)sizeof(hist));
}

static PyObject *py_tail_sums(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj;
    Py_ssize_t h, w;
    int itemsize;
    long level;
    if (!PyArg_ParseTuple(args, "Onnil", &obj, &h, &w, &itemsize, &level)) return NULL;
    Py_buffer buf;
    if (get_image(obj, &buf, h, w, itemsize) < 0) return NULL;
    int64_t count = 0, sum = 0;
    long top = itemsize == 1 ? 255 : 65535;
    if (level < top) {
        unsigned t = level < 0 ? 0 : (unsigned)level;
        Py_BEGIN_ALLOW_THREADS
        if (level < 0) {
            /* every pixel: the values above 0 plus the zeros (which add nothing) */
            if (itemsize == 1) sums_u8((const uint8_t *)buf.buf, h * w, 0, &count, &sum);
            else sums_u16((const uint16_t *)buf.buf, h * w, 0, &count, &sum);
            count = h * w;
        } else if (itemsize == 1) {
            sums_u8((const uint8_t *)buf.buf, h * w, t, &count, &sum);
        } else {
            sums_u16((const uint16_t *)buf.buf, h * w, t, &count, &sum);
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&buf);
    return Py_BuildValue("LL", (long long)count, (long long)sum);
}

/* Robust background statistics per tile (see detect.threshold's "noise" method): for each
 * of nty x ntx tiles (side `tile`, the last row and column of tiles taking the remainder),
 * the histogram of every `step`-th pixel of every `step`-th row, and from it, by quantiles
 * that spread each bin's count uniformly over its width (so that integer, quantised values
 * give continuous quantiles), with the sample clipped to [m - 4 s, m + 4 s] about the
 * previous round's median m and spread s (three rounds; the first s is the lower half's):
 *   0: the median m, DN
 *   1: m - q(0.1587)            (the lower half's spread, one sigma for a Gaussian)
 *   2: q(0.8413) - m            (the upper half's)
 *   3: (q(0.97725) - m) / 2     (the upper tail's at two sigma)
 *   4: the pixels left in the last round's clipped sample.
 * A tile's histogram has at most TILE_BINS bins: uint16 values are taken relative to the
 * tile's smallest sample and, when the tile spans more, in bins of a power of two DN. */
#define TILE_BINS 4096
#define TILE_STATS 5

typedef struct {
    const int64_t *cum;     /* cum[j]: samples in bins < j, j = 0..nb */
    Py_ssize_t nb;
    double vmin, width;     /* bin j holds the integers vmin + j * width .. + width - 1 */
} TileHist;

/* The p-quantile of the samples in bins b0..b1; NaN if there are none. */
static double tile_quantile(const TileHist *t, double p, Py_ssize_t b0, Py_ssize_t b1) {
    int64_t lo = t->cum[b0], total = t->cum[b1 + 1] - lo;
    if (total <= 0) return NAN;
    double target = (double)lo + p * (double)total;
    Py_ssize_t a = b0, b = b1;                /* the first bin j with cum[j + 1] > target */
    while (a < b) {
        Py_ssize_t mid = a + (b - a) / 2;
        if ((double)t->cum[mid + 1] > target) b = mid;
        else a = mid + 1;
    }
    double in_bin = (double)(t->cum[a + 1] - t->cum[a]);
    double frac = in_bin > 0 ? (target - (double)t->cum[a]) / in_bin : 0.5;
    return t->vmin - 0.5 + ((double)a + frac) * t->width;
}

static Py_ssize_t tile_bin(const TileHist *t, double v) {   /* bin of a continuous value, clamped */
    double j = floor((v + 0.5 - t->vmin) / t->width);
    if (j < 0) return 0;
    if (j > (double)(t->nb - 1)) return t->nb - 1;
    return (Py_ssize_t)j;
}

static void tile_robust(const TileHist *t, double *out) {
    Py_ssize_t b0 = 0, b1 = t->nb - 1;
    double m = tile_quantile(t, 0.5, b0, b1);
    double s = m - tile_quantile(t, 0.15866, b0, b1);
    double lo = NAN, hi = NAN, hi2 = NAN;
    for (int round = 0; round < 3; round++) {
        Py_ssize_t c0 = tile_bin(t, m - 4.0 * s), c1 = tile_bin(t, m + 4.0 * s);
        if (round > 0 && c0 == b0 && c1 == b1) break;
        b0 = c0;
        b1 = c1;
        m = tile_quantile(t, 0.5, b0, b1);
        lo = m - tile_quantile(t, 0.15866, b0, b1);
        hi = tile_quantile(t, 0.84134, b0, b1) - m;
        hi2 = 0.5 * (tile_quantile(t, 0.97725, b0, b1) - m);
        s = lo > hi ? lo : hi;
    }
    out[0] = m;
    out[1] = lo;
    out[2] = hi;
    out[3] = hi2;
    out[4] = (double)(t->cum[b1 + 1] - t->cum[b0]);
}

static PyObject *py_tile_stats(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj;
    Py_ssize_t h, w, tile, step;
    int itemsize;
    if (!PyArg_ParseTuple(args, "Onninn", &obj, &h, &w, &itemsize, &tile, &step)) return NULL;
    if (tile < 1 || step < 1 || h < 1 || w < 1) {
        PyErr_SetString(PyExc_ValueError, "tile_stats: tile, step and the image's sides must be at least 1");
        return NULL;
    }
    Py_buffer buf;
    if (get_image(obj, &buf, h, w, itemsize) < 0) return NULL;
    Py_ssize_t nty = h / tile > 0 ? h / tile : 1, ntx = w / tile > 0 ? w / tile : 1;
    Py_ssize_t max_side = 2 * tile > h ? h : 2 * tile, max_wide = 2 * tile > w ? w : 2 * tile;
    Py_ssize_t max_samples = (max_side / step + 1) * (max_wide / step + 1);
    double *stats = (double *)malloc((size_t)(nty * ntx * TILE_STATS) * sizeof(double));
    uint16_t *samples = itemsize == 2 ? (uint16_t *)malloc((size_t)max_samples * sizeof(uint16_t)) : NULL;
    int32_t *hist = (int32_t *)calloc((size_t)4 * TILE_BINS, sizeof(int32_t));  /* kept clean */
    int64_t *cum = (int64_t *)malloc((size_t)(TILE_BINS + 1) * sizeof(int64_t));
    if (!stats || (itemsize == 2 && !samples) || !hist || !cum) {
        free(stats);
        free(samples);
        free(hist);
        free(cum);
        PyBuffer_Release(&buf);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    Py_ssize_t off = step / 2;  /* sample the middle of each step x step cell */
    for (Py_ssize_t ty = 0; ty < nty; ty++) {
        Py_ssize_t y0 = ty * tile, y1 = ty == nty - 1 ? h : y0 + tile;
        Py_ssize_t ys = y0 + (y1 - y0 > off ? off : 0);
        for (Py_ssize_t tx = 0; tx < ntx; tx++) {
            Py_ssize_t x0 = tx * tile, x1 = tx == ntx - 1 ? w : x0 + tile;
            Py_ssize_t xs = x0 + (x1 - x0 > off ? off : 0);
            unsigned vmin = 0, vmax = 0;
            int shift = 0;
            Py_ssize_t nb;
            /* four interleaved histograms: a flat background's runs of equal values do not
             * wait on each other's increments */
            int32_t *h0 = hist, *h1, *h2, *h3;
            if (itemsize == 1) {
                /* the sampled rows' range (every pixel of them: a superset of the samples'),
                 * so that only the bins in it are summed and cleared */
                unsigned lo = 255, hi = 0;
#ifdef __SSE2__
                __m128i vlo = _mm_set1_epi8((char)0xff), vhi = _mm_setzero_si128();   /* one reduction a tile */
#endif
                for (Py_ssize_t y = ys; y < y1; y += step) {
                    const uint8_t *row = (const uint8_t *)buf.buf + y * w;
                    Py_ssize_t x = x0;
#ifdef __SSE2__
                    for (; x + 16 <= x1; x += 16) {
                        __m128i v = _mm_loadu_si128((const __m128i *)(row + x));
                        vlo = _mm_min_epu8(vlo, v);
                        vhi = _mm_max_epu8(vhi, v);
                    }
#endif
                    for (; x < x1; x++) {
                        if (row[x] < lo) lo = row[x];
                        if (row[x] > hi) hi = row[x];
                    }
                }
#ifdef __SSE2__
                {
                    uint8_t a[16], b[16];
                    _mm_storeu_si128((__m128i *)a, vlo);
                    _mm_storeu_si128((__m128i *)b, vhi);
                    for (int q = 0; q < 16; q++) {
                        if (a[q] < lo) lo = a[q];
                        if (b[q] > hi) hi = b[q];
                    }
                }
#endif
                vmin = lo;
                vmax = hi;
                nb = (Py_ssize_t)(vmax - vmin) + 1;
                h1 = hist + 256, h2 = hist + 512, h3 = hist + 768;
                for (Py_ssize_t y = ys; y < y1; y += step) {
                    const uint8_t *row = (const uint8_t *)buf.buf + y * w;
                    Py_ssize_t x = xs;
                    for (; x + 3 * step < x1; x += 4 * step) {
                        h0[row[x]]++;
                        h1[row[x + step]]++;
                        h2[row[x + 2 * step]]++;
                        h3[row[x + 3 * step]]++;
                    }
                    for (; x < x1; x += step) h0[row[x]]++;
                }
                cum[0] = 0;
                for (Py_ssize_t j = 0; j < nb; j++) {
                    Py_ssize_t v = (Py_ssize_t)vmin + j;
                    cum[j + 1] = cum[j] + h0[v] + h1[v] + h2[v] + h3[v];
                    h0[v] = h1[v] = h2[v] = h3[v] = 0;   /* clean for the next tile */
                }
            } else {
                Py_ssize_t n = 0;
                vmin = 65535;
                for (Py_ssize_t y = ys; y < y1; y += step) {
                    const uint16_t *row = (const uint16_t *)buf.buf + y * w;
                    for (Py_ssize_t x = xs; x < x1; x += step) {
                        uint16_t v = row[x];
                        samples[n++] = v;
                        if (v < vmin) vmin = v;
                        if (v > vmax) vmax = v;
                    }
                }
                while (((vmax - vmin) >> shift) >= TILE_BINS) shift++;
                nb = (Py_ssize_t)((vmax - vmin) >> shift) + 1;
                h1 = hist + nb, h2 = hist + 2 * nb, h3 = hist + 3 * nb;
                Py_ssize_t i = 0;
                for (; i + 4 <= n; i += 4) {
                    h0[(samples[i] - vmin) >> shift]++;
                    h1[(samples[i + 1] - vmin) >> shift]++;
                    h2[(samples[i + 2] - vmin) >> shift]++;
                    h3[(samples[i + 3] - vmin) >> shift]++;
                }
                for (; i < n; i++) h0[(samples[i] - vmin) >> shift]++;
                cum[0] = 0;
                for (Py_ssize_t j = 0; j < nb; j++) {
                    cum[j + 1] = cum[j] + h0[j] + h1[j] + h2[j] + h3[j];
                    h0[j] = h1[j] = h2[j] = h3[j] = 0;   /* clean for the next tile */
                }
            }
            TileHist t = {cum, nb, (double)vmin, (double)(1 << shift)};
            tile_robust(&t, stats + (ty * ntx + tx) * TILE_STATS);
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    free(samples);
    free(hist);
    free(cum);
    PyObject *res = PyBytes_FromStringAndSize((const char *)stats, nty * ntx * TILE_STATS * (Py_ssize_t)sizeof(double));
    free(stats);
    return res;
}

/* Median of each cell and its eight neighbours (edges repeat) of nz grids of nty x ntx
 * float64, as numpy's sort of the nine gives it: NaN counts as the largest value. */
static PyObject *py_median3x3(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_in, *o_out;
    Py_ssize_t nz, nty, ntx;
    if (!PyArg_ParseTuple(args, "OnnnO", &o_in, &nz, &nty, &ntx, &o_out)) return NULL;
    Py_buffer bi, bo;
    if (PyObject_GetBuffer(o_in, &bi, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (PyObject_GetBuffer(o_out, &bo, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&bi);
        return NULL;
    }
    if (nz < 0 || nty < 1 || ntx < 1 || bi.len != nz * nty * ntx * 8 || bo.len != bi.len) {
        PyBuffer_Release(&bi);
        PyBuffer_Release(&bo);
        PyErr_SetString(PyExc_ValueError, "median3x3: arrays do not match the grids' shape");
        return NULL;
    }
    const double *in = (const double *)bi.buf;
    double *out = (double *)bo.buf;
    for (Py_ssize_t z = 0; z < nz; z++) {
        const double *g = in + z * nty * ntx;
        for (Py_ssize_t y = 0; y < nty; y++)
            for (Py_ssize_t x = 0; x < ntx; x++) {
                double v[9];
                int k = 0;
                for (Py_ssize_t dy = -1; dy <= 1; dy++) {
                    Py_ssize_t yy = y + dy < 0 ? 0 : (y + dy >= nty ? nty - 1 : y + dy);
                    for (Py_ssize_t dx = -1; dx <= 1; dx++) {
                        Py_ssize_t xx = x + dx < 0 ? 0 : (x + dx >= ntx ? ntx - 1 : x + dx);
                        double a = g[yy * ntx + xx];
                        if (isnan(a)) continue;
                        int j = k++;
                        while (j > 0 && v[j - 1] > a) {   /* insertion sort of the finite ones */
                            v[j] = v[j - 1];
                            j--;
                        }
                        v[j] = a;
                    }
                }
                out[z * nty * ntx + y * ntx + x] = k >= 5 ? v[4] : NAN;
            }
    }
    PyBuffer_Release(&bi);
    PyBuffer_Release(&bo);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"patches", py_patches, METH_VARARGS,
     "patches(image, h, w, itemsize, starts, px, py, bbox, index, x0, y0, side, fallback_bg, values, "
     "mask, others, background, near3, moments) -> None: fills the arrays given (C-contiguous: "
     "float64 (k, s, s), bool (k, s, s) x 2, float64 (k,), bool (k, s, s), float64 (k, 5))"},
    {"window_sums", py_window_sums, METH_VARARGS,
     "window_sums(image, h, w, itemsize, starts, px, py, small_x, small_y, x0, y0, side, grow, fallback_bg, "
     "base, out, deviations) -> (count, median, MAD) of the background pixels' deviations: per blob's "
     "window (int64 (n,) x0, y0, side) the sums of detect.window_stats into out (float64 (n, 15))"},
    {"frame_sums", py_frame_sums, METH_VARARGS,
     "frame_sums(image, h, w, itemsize, starts, px, py, small_x, small_y, bbox, fallback_bg, overhead_px, "
     "max_pixels, grow1, out1, grow2, out2, blob_bg, out_blob) -> (count, median, MAD, groups): the "
     "windows of window_groups made here, window_sums for grow1 (with the deviations) into out1 "
     "(float64 (n, 15)) and for grow2 >= 0 into out2, and grey_com's sums of each blob's own pixels "
     "into out_blob (float64 (n, 5): sum I, x, y, sum d2, sum d2 sig; blob_bg (n,) or None)"},
    {"blob_arrays", py_blob_arrays, METH_VARARGS,
     "blob_arrays(image, h, w, itemsize, level, connectivity, levels or None, tile, min_area, max_area, "
     "max_blobs, elong2, elong_area) -> (kept, n, P, m, bytearray or None, elongated): components() "
     "with detect.regions.Blobs' arrays made here (x, y, value, starts, area, bbox, peak, border, cov; "
     "the pixels below min_area) and the count of elongated blobs"},
    {"centroid_sigma", py_centroid_sigma, METH_VARARGS,
     "centroid_sigma(cols, v0, slope, gate2, min_core, mode, out[, blob]) -> None: x, y, sigma of each "
     "blob from its window_sums columns under the pixel noise (mode 1: grey_com_bg's windowed centroid, "
     "0: WindowStats.var + excess, 2: grey_com from frame_sums's blob sums) into out (float64 (n, 3))"},
    {"components", py_components, METH_VARARGS,
     "components(image, h, w, itemsize, level, connectivity[, levels, tile]) -> (runs grouped by component, "
     "float64 stats (n, 11): area, x0, y0, x1, y1, peak, sum x, sum y, sum xx, sum yy, sum xy)"},
    {"tail_stats", py_tail_stats, METH_VARARGS,
     "tail_stats(image, h, w, level, cap) -> (count, sum, the image's largest value, int64 histogram "
     "bytes or None) of the uint8 values above level (the histogram when at most cap of them)"},
    {"tail_sums", py_tail_sums, METH_VARARGS,
     "tail_sums(image, h, w, itemsize, level) -> (count, sum) of the values above level"},
    {"runs", py_runs, METH_VARARGS,
     "runs(image, h, w, itemsize, level, connectivity) -> bytes of int32 (row, x0, x1, label) per run"},
    {"tail_histogram", py_tail_histogram, METH_VARARGS,
     "tail_histogram(image, h, w, itemsize, level) -> bytes of int64 counts of values above level"},
    {"median3x3", py_median3x3, METH_VARARGS,
     "median3x3(grids, nz, nty, ntx, out) -> None: the median of each cell and its eight neighbours "
     "(edges repeat; NaN the largest) of nz float64 grids into out"},
    {"tile_stats", py_tile_stats, METH_VARARGS,
     "tile_stats(image, h, w, itemsize, tile, step) -> bytes of float64 (nty, ntx, 5): median, "
     "lower spread, upper spread, upper-tail spread / 2, pixels used, per tile"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_scan",
                                    "Whole-image passes of marker detection (see _scan.c).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__scan(void) { return PyModule_Create(&module); }
