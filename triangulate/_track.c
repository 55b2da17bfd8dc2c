/*
 * triangulate._track: the frame loop of triangulate.tracks.TrackLinker.link, compiled.
 *
 *   link(frames, xyz, pos, vel, acc, last, count, n_tracks, alive, n_alive, track, par, ipar,
 *        hpos, hvel, hf) -> (n_tracks, n_alive)
 *
 * Arguments (C-contiguous buffers, passed as numpy arrays):
 *   frames (N,) int64            frame of each point, sorted ascending
 *   xyz    (N, 3) float64, m     the points
 *   pos (C, 3), vel (C, 3) float64; acc (C,) float64; last (C,) int64; count (C,) int64:
 *                                the tracks' state (triangulate.tracks._Tracks), written in place;
 *                                C >= n_tracks + N (room for every point to start a track)
 *   n_tracks                     tracks in the state
 *   alive  (n_alive + N,) int64  the tracks that may still take a point (first n_alive), written
 *   track  (N,) int64            out: each point's raw track
 *   par    (10,) float64         gate_m, accel_max, accel_gain, accel_min, spacing_fraction,
 *                                max_gate_m, speed_max, neighbour_radius_m, group_ratio, dt
 *   ipar   (4,) int64            max_missed, confirm (max(min_length, 2)), neighbours, H
 *   hpos (C, H, 3), hvel (C, H, 3) float64; hf (C, H) int64: each track's position, velocity and
 *                                frame after each of its last H frames, by frame mod H (-1: none)
 *
 * The algorithm is tracks.py's, step for step and formula for formula, so that every gate
 * comparison gives the same answer (tests/triangulate/test_track_compiled.py): the gates and
 * predictions (_gates), the assignment that never forces a match (_assign, with the shortest
 * augmenting path assignment of scipy.optimize.linear_sum_assignment, Crouse 2016, on the
 * same cost matrix), the group pass of the crowded tracks (_group_pass), the neighbours'
 * second chance (_with_neighbours), the lost tracks (_lost_gates: crowded ones moved by their sparser
 * neighbours' drift since they were last seen) and the new ones.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double gate_m, amax, again, amin, frac, frac2, max_gate, speed, radius2, ratio2, dt;
    int64_t max_missed, confirm, neighbours;
} Cfg;

typedef struct {           /* one frame's work space, sized for T tracks and N points */
    int64_t T, N;
    double *pred, *gate, *gate2, *kf, *dpp, *dpx, *cap2, *space2, *g2, *npred, *tmp;
    int64_t *sel, *lost, *ti, *pi, *ti2, *pi2, *idx, *idx2, *idx3, *free_;
    unsigned char *flag, *taken, *tk, *missed;
    double *drift;
    /* assignment */
    double *cost, *u, *v, *spc, *sub;
    int64_t *path, *col4row, *row4col, *rem, *rows, *cols, *ptrack, *ppoint;
    unsigned char *SR, *SC, *near;
    int64_t cost_cap;
} Work;

static const double BIG = 1e9;

/* ------------------------------------------------------------ linear_sum_assignment (square) */
static int64_t augment(int64_t nc, const double *cost, double *u, double *v, int64_t *path, int64_t *row4col,
                       double *spc, int64_t i, unsigned char *SR, unsigned char *SC, int64_t *rem, double *pmin) {
    double minVal = 0;
    int64_t nrem = nc;
    for (int64_t it = 0; it < nc; it++) rem[it] = nc - it - 1;
    memset(SR, 0, (size_t)nc);
    memset(SC, 0, (size_t)nc);
    for (int64_t j = 0; j < nc; j++) spc[j] = INFINITY;
    int64_t sink = -1;
    while (sink == -1) {
        int64_t index = -1;
        double lowest = INFINITY;
        SR[i] = 1;
        for (int64_t it = 0; it < nrem; it++) {
            int64_t j = rem[it];
            double r = minVal + cost[i * nc + j] - u[i] - v[j];
            if (r < spc[j]) {
                path[j] = i;
                spc[j] = r;
            }
            if (spc[j] < lowest || (spc[j] == lowest && row4col[j] == -1)) {
                lowest = spc[j];
                index = it;
            }
        }
        minVal = lowest;
        if (minVal == INFINITY) return -1;
        int64_t j = rem[index];
        if (row4col[j] == -1) sink = j;
        else i = row4col[j];
        SC[j] = 1;
        rem[index] = rem[--nrem];
    }
    *pmin = minVal;
    return sink;
}

static int lsa(Work *w, int64_t n) { /* col4row of the n x n cost */
    double *u = w->u, *v = w->v;
    for (int64_t i = 0; i < n; i++) {
        u[i] = 0;
        v[i] = 0;
        w->path[i] = -1;
        w->col4row[i] = -1;
        w->row4col[i] = -1;
    }
    for (int64_t cur = 0; cur < n; cur++) {
        double minVal;
        int64_t sink = augment(n, w->cost, u, v, w->path, w->row4col, w->spc, cur, w->SR, w->SC, w->rem, &minVal);
        if (sink < 0) return -1;
        u[cur] += minVal;
        for (int64_t i = 0; i < n; i++)
            if (w->SR[i] && i != cur) u[i] += minVal - w->spc[w->col4row[i]];
        for (int64_t j = 0; j < n; j++)
            if (w->SC[j]) v[j] -= minVal - w->spc[j];
        int64_t j = sink;
        for (;;) {
            int64_t i = w->path[j];
            w->row4col[j] = i;
            int64_t t = w->col4row[i];
            w->col4row[i] = j;
            j = t;
            if (i == cur) break;
        }
    }
    return 0;
}

/* _assign: d (nt, np) row-major, gate2 (nt), cap2 (np). Pairs into ti, pi; returns their number. */
static int64_t assign(Work *w, const double *d, const double *gate2, const double *cap2, int64_t nt, int64_t np_,
                      int64_t *ti, int64_t *pi) {
    unsigned char *near = w->near;
    int64_t *pt = w->ptrack, *pp = w->ppoint;
    memset(pt, 0, (size_t)nt * sizeof(int64_t));
    memset(pp, 0, (size_t)np_ * sizeof(int64_t));
    int64_t maxc = 0;
    for (int64_t i = 0; i < nt; i++)
        for (int64_t j = 0; j < np_; j++) {
            double lim = gate2[i] < cap2[j] ? gate2[i] : cap2[j];
            unsigned char ok = d[i * np_ + j] <= lim;
            near[i * np_ + j] = ok;
            if (ok) {
                pt[i]++;
                pp[j]++;
            }
        }
    for (int64_t i = 0; i < nt; i++) maxc = pt[i] > maxc ? pt[i] : maxc;
    for (int64_t j = 0; j < np_; j++) maxc = pp[j] > maxc ? pp[j] : maxc;
    int64_t m = 0;
    if (maxc <= 1) {
        for (int64_t i = 0; i < nt; i++)
            for (int64_t j = 0; j < np_; j++)
                if (near[i * np_ + j]) {
                    ti[m] = i;
                    pi[m++] = j;
                }
        return m;
    }
    int64_t *rows = w->rows, *cols = w->cols;
    int64_t t = 0, n = 0;
    for (int64_t i = 0; i < nt; i++) {
        int rival = 0;
        for (int64_t j = 0; j < np_; j++) {
            if (!near[i * np_ + j]) continue;
            if (pt[i] == 1 && pp[j] == 1) {
                ti[m] = i;
                pi[m++] = j;
            } else rival = 1;
        }
        if (rival) rows[t++] = i;
    }
    for (int64_t j = 0; j < np_; j++) {
        int rival = 0;
        for (int64_t i = 0; i < nt && !rival; i++)
            if (near[i * np_ + j] && !(pt[i] == 1 && pp[j] == 1)) rival = 1;
        if (rival) cols[n++] = j;
    }
    int64_t sz = t + n;
    if (sz * sz > w->cost_cap) {
        free(w->cost);
        w->cost = (double *)malloc((size_t)(sz * sz) * sizeof(double));
        if (!w->cost) return -1;
        w->cost_cap = sz * sz;
    }
    double *c = w->cost;
    for (int64_t q = 0; q < sz * sz; q++) c[q] = BIG;
    for (int64_t a = 0; a < t; a++)
        for (int64_t b = 0; b < n; b++) {
            int64_t i = rows[a], j = cols[b];
            if (near[i * np_ + j]) c[a * sz + b] = d[i * np_ + j] / gate2[i];
        }
    for (int64_t a = 0; a < t; a++) c[a * sz + n + a] = 0.5;
    for (int64_t b = 0; b < n; b++) c[(t + b) * sz + b] = 0.5;
    for (int64_t a = t; a < sz; a++)
        for (int64_t b = n; b < sz; b++) c[a * sz + b] = 0.0;
    if (lsa(w, sz) < 0) return -1;
    for (int64_t a = 0; a < t; a++) {
        int64_t b = w->col4row[a];
        if (b < n && near[rows[a] * np_ + cols[b]]) {
            ti[m] = rows[a];
            pi[m++] = cols[b];
        }
    }
    return m;
}

static inline double sqd(const double *a, const double *b) {
    double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    return dx * dx + dy * dy + dz * dz;
}

/* The median, coordinate by coordinate, of the shifts of the n_nb nearest references within
 * radius2 (d2 (nref,), inf where not usable); 0 when none is in reach. */
static int median_shift(const double *d2, int64_t nref, int64_t n_nb, double radius2, const double *shifts,
                        double *out, int64_t *idx) {
    if (n_nb > nref) n_nb = nref;
    int64_t cnt = 0;
    /* the n_nb smallest (ties: any), then those within the radius */
    for (int64_t q = 0; q < n_nb; q++) {
        int64_t best = -1;
        for (int64_t r = 0; r < nref; r++) {
            int used = 0;
            for (int64_t s = 0; s < q; s++)
                if (idx[s] == r) used = 1;
            if (used) continue;
            if (best < 0 || d2[r] < d2[best]) best = r;
        }
        idx[q] = best;
    }
    int64_t keep[64];
    for (int64_t q = 0; q < n_nb && cnt < 64; q++)
        if (d2[idx[q]] <= radius2) keep[cnt++] = idx[q];
    if (!cnt) return 0;
    for (int c = 0; c < 3; c++) {
        double vals[64];
        for (int64_t q = 0; q < cnt; q++) vals[q] = shifts[3 * keep[q] + c];
        for (int64_t a = 1; a < cnt; a++) { /* insertion sort */
            double x = vals[a];
            int64_t b = a - 1;
            while (b >= 0 && vals[b] > x) {
                vals[b + 1] = vals[b];
                b--;
            }
            vals[b + 1] = x;
        }
        out[c] = 0.5 * (vals[(cnt - 1) / 2] + vals[cnt / 2]);
    }
    return 1;
}

typedef struct {
    const Cfg *cfg;
    double *pos, *vel, *acc, *hpos, *hvel; /* hpos, hvel (C, H, 3): after each of the last H frames */
    int64_t *last, *count, *alive, *hf, H;  /* hf (C, H): that frame, -1 none; slot frame mod H */
    const double *p;   /* the frame's points (N, 3) */
    int64_t N, T, S;   /* points, alive tracks, live tracks (sel) */
} Frame;

/* _group_pass: ti/pi (m pairs) rewritten; returns the new number of pairs. */
static int64_t group_pass(Work *w, Frame *F, int64_t m) {
    const Cfg *cfg = F->cfg;
    int64_t S = F->S, T = F->T, N = F->N;
    if (S <= 0 || N <= 0) return m;
    int64_t *sel = w->sel, *ti = w->ti, *pi = w->pi;
    int64_t *ref = w->idx, *refpt = w->idx2, nref = 0;
    for (int64_t q = 0; q < m; q++)
        if (F->count[F->alive[sel[ti[q]]]] >= 2) {
            ref[nref] = ti[q];
            refpt[nref++] = pi[q];
        }
    if (!nref) return m;
    double *np_ = w->npred; /* (S, 3) new predictions */
    for (int64_t s = 0; s < S; s++)
        for (int c = 0; c < 3; c++) np_[3 * s + c] = w->pred[3 * sel[s] + c];
    unsigned char *again = w->flag;
    memset(again, 0, (size_t)S);
    double *d2 = w->tmp, *shifts = w->tmp + nref, med[3];
    int64_t n_nb = cfg->neighbours > 1 ? cfg->neighbours : 1;
    int any = 0;
    for (int64_t c = 0; c < S; c++) {
        if (!(w->g2[c] < w->gate[sel[c]] * w->gate[sel[c]])) continue;
        int young = F->count[F->alive[sel[c]]] < 2;
        for (int64_t r = 0; r < nref; r++) {
            int64_t j = ref[r];
            d2[r] = (w->space2[j] >= cfg->ratio2 * w->space2[c] && j != c) ? w->dpp[sel[c] * T + sel[j]] : INFINITY;
            const double *pt = F->p + 3 * refpt[r];
            const double *base = young ? F->pos + 3 * F->alive[sel[j]] : w->pred + 3 * sel[j];
            for (int k = 0; k < 3; k++) shifts[3 * r + k] = pt[k] - base[k];
        }
        if (median_shift(d2, nref, n_nb, cfg->radius2, shifts, med, w->idx3)) {
            for (int k = 0; k < 3; k++) np_[3 * c + k] += med[k];
            again[c] = 1;
            any = 1;
        }
    }
    if (!any) return m;
    int64_t mk = 0;
    unsigned char *used = w->taken; /* scratch: points of the kept pairs */
    memset(used, 0, (size_t)N);
    for (int64_t q = 0; q < m; q++)
        if (!again[ti[q]]) {
            ti[mk] = ti[q];
            pi[mk] = pi[q];
            used[pi[mk++]] = 1;
        }
    int64_t *fr = w->free_, nf = 0;
    for (int64_t j = 0; j < N; j++)
        if (!used[j]) fr[nf++] = j;
    memset(used, 0, (size_t)N);
    if (!nf) return mk;
    int64_t *g = w->idx3, ng = 0;
    for (int64_t s = 0; s < S; s++)
        if (again[s]) g[ng++] = s;
    double *gg2 = w->tmp, *dx = w->tmp + ng, *cp = w->tmp + ng + ng * nf;
    for (int64_t a = 0; a < ng; a++) {
        int64_t s = g[a], t = sel[s];
        double kf = w->kf[t], gg;
        if (F->count[F->alive[t]] < 2) gg = cfg->gate_m * kf + 0.5 * cfg->amax * ((kf * cfg->dt) * (kf * cfg->dt));
        else gg = w->gate[t];
        if (gg > cfg->max_gate) gg = cfg->max_gate;
        double mn = INFINITY;
        for (int64_t b = 0; b < S; b++)
            if (b != s) {
                double e = sqd(np_ + 3 * s, np_ + 3 * b);
                if (e < mn) mn = e;
            }
        double lim = cfg->frac2 * mn;
        gg2[a] = gg * gg < lim ? gg * gg : lim;
        for (int64_t b = 0; b < nf; b++) dx[a * nf + b] = sqd(np_ + 3 * s, F->p + 3 * fr[b]);
    }
    for (int64_t b = 0; b < nf; b++) cp[b] = w->cap2[fr[b]];
    int64_t n2 = assign(w, dx, gg2, cp, ng, nf, w->ti2, w->pi2);
    if (n2 < 0) return -1;
    for (int64_t q = 0; q < n2; q++) {
        ti[mk] = g[w->ti2[q]];
        pi[mk++] = fr[w->pi2[q]];
    }
    return mk;
}

/* _with_neighbours: the live tracks still left out; returns the new number of pairs. */
static int64_t with_neighbours(Work *w, Frame *F, int64_t m) {
    const Cfg *cfg = F->cfg;
    int64_t S = F->S, T = F->T, N = F->N;
    if (S <= 0 || N <= 0) return m;
    int64_t *sel = w->sel, *ti = w->ti, *pi = w->pi;
    int64_t *ref = w->idx, *refpt = w->idx2, nref = 0;
    for (int64_t q = 0; q < m; q++)
        if (F->count[F->alive[sel[ti[q]]]] >= 2) {
            ref[nref] = ti[q];
            refpt[nref++] = pi[q];
        }
    unsigned char *used = w->taken;
    memset(used, 0, (size_t)N);
    for (int64_t q = 0; q < m; q++) used[pi[q]] = 1;
    int64_t *fr = w->free_, nf = 0;
    for (int64_t j = 0; j < N; j++)
        if (!used[j]) fr[nf++] = j;
    memset(used, 0, (size_t)N);
    unsigned char *matched = w->flag;
    memset(matched, 0, (size_t)S);
    for (int64_t q = 0; q < m; q++) matched[ti[q]] = 1;
    if (!nref || !nf) return m;
    int64_t *mm = w->idx3, nm = 0; /* left-out tracks with a neighbour in reach, and their predictions */
    double *np_ = w->npred, *d2 = w->tmp, *shifts = w->tmp + nref, med[3];
    int64_t n_nb = cfg->neighbours < nref ? cfg->neighbours : nref;
    int64_t *scratch = w->ptrack; /* n_nb indices */
    for (int64_t s = 0; s < S; s++) {
        if (matched[s]) continue;
        int young = F->count[F->alive[sel[s]]] < 2;
        for (int64_t r = 0; r < nref; r++) {
            int64_t j = ref[r];
            d2[r] = w->dpp[sel[s] * T + sel[j]];
            const double *pt = F->p + 3 * refpt[r];
            const double *base = young ? F->pos + 3 * F->alive[sel[j]] : w->pred + 3 * sel[j];
            for (int k = 0; k < 3; k++) shifts[3 * r + k] = pt[k] - base[k];
        }
        if (median_shift(d2, nref, n_nb, cfg->radius2, shifts, med, scratch)) {
            for (int k = 0; k < 3; k++) np_[3 * nm + k] = w->pred[3 * sel[s] + k] + med[k];
            mm[nm++] = s;
        }
    }
    if (!nm) return m;
    double *gg2 = w->tmp, *dx = w->tmp + nm, *cp = w->tmp + nm + nm * nf;
    for (int64_t a = 0; a < nm; a++) {
        int64_t t = sel[mm[a]];
        double kf = w->kf[t], gg;
        if (F->count[F->alive[t]] < 2) gg = cfg->gate_m * kf + 0.5 * cfg->amax * ((kf * cfg->dt) * (kf * cfg->dt));
        else gg = w->gate[t];
        if (gg > cfg->max_gate) gg = cfg->max_gate;
        double mn = INFINITY;
        for (int64_t b = 0; b < nm; b++)
            if (b != a) {
                double e = sqd(np_ + 3 * a, np_ + 3 * b);
                if (e < mn) mn = e;
            }
        for (int64_t q = 0; q < m; q++) {
            double e = sqd(np_ + 3 * a, F->p + 3 * pi[q]);
            if (e < mn) mn = e;
        }
        double lim = cfg->frac2 * mn;
        gg2[a] = gg * gg < lim ? gg * gg : lim;
        for (int64_t b = 0; b < nf; b++) dx[a * nf + b] = sqd(np_ + 3 * a, F->p + 3 * fr[b]);
    }
    for (int64_t b = 0; b < nf; b++) cp[b] = w->cap2[fr[b]];
    int64_t n2 = assign(w, dx, gg2, cp, nm, nf, w->ti2, w->pi2);
    if (n2 < 0) return -1;
    for (int64_t q = 0; q < n2; q++) {
        ti[m] = mm[w->ti2[q]];
        pi[m++] = fr[w->pi2[q]];
    }
    return m;
}

static void update(Frame *F, int64_t id, const double *p, int64_t f) {
    double k = (double)(f - F->last[id]);
    double *pos = F->pos + 3 * id, *vel = F->vel + 3 * id, v[3], dv[3];
    for (int c = 0; c < 3; c++) {
        v[c] = (p[c] - pos[c]) / k;
        dv[c] = v[c] - vel[c];
    }
    double a = sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]) / k;
    double decayed = 0.8 * F->acc[id];
    F->acc[id] = F->count[id] >= 2 ? (a > decayed ? a : decayed) : 0.0;
    for (int c = 0; c < 3; c++) {
        vel[c] = v[c];
        pos[c] = p[c];
    }
    F->last[id] = f;
    F->count[id] += 1;
    int64_t slot = ((f % F->H) + F->H) % F->H;
    for (int c = 0; c < 3; c++) {
        F->hpos[3 * (id * F->H + slot) + c] = p[c];
        F->hvel[3 * (id * F->H + slot) + c] = v[c];
    }
    F->hf[id * F->H + slot] = f;
}

/* _lost_gates' drift step: crowded lost tracks moved by their sparser live neighbours' drift since
 * they were last seen; gl (L,) and dx (L, nf) rewritten for the moved ones. */
static void lost_drift(Work *w, Frame *F, int64_t m, int64_t f, const int64_t *fr, int64_t nf, double *gl,
                       double *dx) {
    const Cfg *cfg = F->cfg;
    int64_t T = F->T, S = F->S, H = F->H, L = 0;
    for (int64_t t = 0; t < T; t++)
        if (w->kf[t] != 1.0) L++;
    const double *space_l = w->space2 + S;
    double *np_ = w->npred, *d2r = w->drift, *dr = w->drift + m, med[3];
    unsigned char *moved = w->flag;
    memcpy(np_, w->pred, sizeof(double) * 3 * (size_t)T);
    int any = 0;
    int64_t n_nb = cfg->neighbours > 1 ? cfg->neighbours : 1;
    for (int64_t q = 0; q < L; q++) {
        moved[q] = 0;
        int64_t t = w->lost[q], id = F->alive[t];
        if (!(gl[q] < w->gate2[t] && F->count[id] >= 2)) continue;
        int64_t seen = F->last[id], slot = ((seen % H) + H) % H;
        int ok_any = 0;
        for (int64_t r = 0; r < m; r++) {
            int64_t s = w->ti[r], j = F->alive[w->sel[s]];
            int ok = F->hf[j * H + slot] == seen && w->space2[s] >= cfg->ratio2 * space_l[q];
            d2r[r] = ok ? w->dpp[t * T + w->sel[s]] : INFINITY;
            ok_any |= ok;
            const double *hp = F->hpos + 3 * (j * H + slot), *hv = F->hvel + 3 * (j * H + slot);
            for (int c = 0; c < 3; c++) dr[3 * r + c] = F->pos[3 * j + c] - (hp[c] + hv[c] * (double)(f - seen));
        }
        if (!ok_any) continue;
        if (median_shift(d2r, m, n_nb, cfg->radius2, dr, med, w->idx3)) {
            for (int c = 0; c < 3; c++) np_[3 * t + c] += med[c];
            moved[q] = 1;
            any = 1;
        }
    }
    if (!any) return;
    for (int64_t q = 0; q < L; q++) {
        if (!moved[q]) continue;
        int64_t t = w->lost[q];
        double mn = INFINITY;
        for (int64_t u = 0; u < T; u++)
            if (u != t) {
                double e = sqd(np_ + 3 * t, np_ + 3 * u);
                if (e < mn) mn = e;
            }
        double lim = cfg->frac2 * mn;
        gl[q] = w->gate2[t] < lim ? w->gate2[t] : lim;
        for (int64_t c = 0; c < nf; c++) dx[q * nf + c] = sqd(np_ + 3 * t, F->p + 3 * fr[c]);
    }
}

static void *xmalloc(size_t n, int *bad) {
    void *p = malloc(n ? n : 1);
    if (!p) *bad = 1;
    return p;
}

static int run(const Cfg *cfg, const int64_t *frames, const double *xyz, int64_t Np, double *pos, double *vel,
               double *acc, int64_t *last, int64_t *count, int64_t *n_tracks, int64_t *alive, int64_t *n_alive,
               int64_t *track, double *hpos, double *hvel, int64_t *hf, int64_t H) {
    int64_t maxN = 0;
    for (int64_t a = 0; a < Np;) {
        int64_t b = a;
        while (b < Np && frames[b] == frames[a]) b++;
        if (b - a > maxN) maxN = b - a;
        a = b;
    }
    int64_t Tm = *n_alive + Np, Nm = maxN, Mx = Tm > Nm ? Tm : Nm, Q = Tm + Nm;
    Work w;
    memset(&w, 0, sizeof(w));
    int bad = 0;
    w.pred = xmalloc(sizeof(double) * 3 * Tm, &bad);
    w.npred = xmalloc(sizeof(double) * 3 * Tm, &bad);
    w.gate = xmalloc(sizeof(double) * Tm, &bad);
    w.gate2 = xmalloc(sizeof(double) * Tm, &bad);
    w.kf = xmalloc(sizeof(double) * Tm, &bad);
    w.space2 = xmalloc(sizeof(double) * Tm, &bad);
    w.g2 = xmalloc(sizeof(double) * Tm, &bad);
    w.cap2 = xmalloc(sizeof(double) * Nm, &bad);
    w.dpx = xmalloc(sizeof(double) * Tm * Nm, &bad);
    w.tmp = xmalloc(sizeof(double) * (4 * Mx + Tm * Nm + 3 * Mx + 16), &bad);
    w.sub = xmalloc(sizeof(double) * Tm * Nm, &bad);
    w.tk = xmalloc(Nm, &bad);
    w.missed = xmalloc(Tm, &bad);
    w.drift = xmalloc(sizeof(double) * 4 * Tm, &bad);
    w.sel = xmalloc(sizeof(int64_t) * Tm, &bad);
    w.lost = xmalloc(sizeof(int64_t) * Tm, &bad);
    w.ti = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.pi = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.ti2 = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.pi2 = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.idx = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.idx2 = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.idx3 = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.free_ = xmalloc(sizeof(int64_t) * Nm, &bad);
    w.flag = xmalloc(Tm, &bad);
    w.taken = xmalloc(Nm, &bad);
    w.u = xmalloc(sizeof(double) * Q, &bad);
    w.v = xmalloc(sizeof(double) * Q, &bad);
    w.spc = xmalloc(sizeof(double) * Q, &bad);
    w.path = xmalloc(sizeof(int64_t) * Q, &bad);
    w.col4row = xmalloc(sizeof(int64_t) * Q, &bad);
    w.row4col = xmalloc(sizeof(int64_t) * Q, &bad);
    w.rem = xmalloc(sizeof(int64_t) * Q, &bad);
    w.rows = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.cols = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.ptrack = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.ppoint = xmalloc(sizeof(int64_t) * Mx, &bad);
    w.SR = xmalloc(Q, &bad);
    w.SC = xmalloc(Q, &bad);
    w.near = xmalloc((size_t)(Tm * Nm), &bad);
    w.dpp = NULL;
    int64_t dpp_cap = 0;
    int rc = bad ? -1 : 0;
    int64_t na = *n_alive, nt = *n_tracks;
    Frame F = {cfg, pos, vel, acc, hpos, hvel, last, count, alive, hf, H, NULL, 0, 0, 0};
    for (int64_t a = 0; a < Np && rc == 0;) {
        int64_t b = a;
        while (b < Np && frames[b] == frames[a]) b++;
        int64_t f = frames[a], N = b - a;
        if (N <= 0 || N > Nm) break; /* never: b > a, and Nm is the largest frame */
        const double *p = xyz + 3 * a;
        /* the tracks that may still take a point */
        int64_t T = 0;
        for (int64_t q = 0; q < na; q++) {
            int64_t id = alive[q], k = f - last[id];
            if (count[id] >= cfg->confirm ? k <= cfg->max_missed + 1 : k <= 2) alive[T++] = id;
        }
        na = T;
        if (T * T > dpp_cap) {
            free(w.dpp);
            dpp_cap = T * T * 2 + 16;
            w.dpp = malloc(sizeof(double) * (size_t)dpp_cap);
            if (!w.dpp) {
                rc = -1;
                break;
            }
        }
        int64_t S = 0, L = 0;
        for (int64_t t = 0; t < T; t++) { /* _gates */
            int64_t id = alive[t];
            double kf = (double)(f - last[id]);
            w.kf[t] = kf;
            for (int c = 0; c < 3; c++) w.pred[3 * t + c] = pos[3 * id + c] + vel[3 * id + c] * kf;
            double accel = cfg->amax, g;
            if (count[id] >= 3) {
                accel = cfg->again * acc[id] / (cfg->dt * cfg->dt);
                accel = accel < cfg->amin ? cfg->amin : (accel > cfg->amax ? cfg->amax : accel);
            }
            if (count[id] >= 2) g = cfg->gate_m * kf + 0.5 * accel * ((kf * cfg->dt) * (kf * cfg->dt));
            else g = cfg->gate_m + cfg->speed * kf * cfg->dt;
            g = g < cfg->max_gate ? g : cfg->max_gate;
            w.gate[t] = g;
            w.gate2[t] = g * g;
            if (f - last[id] == 1) w.sel[S++] = t;
            else w.lost[L++] = t;
        }
        for (int64_t t = 0; t < T; t++) {
            w.dpp[t * T + t] = INFINITY;
            for (int64_t u = t + 1; u < T; u++) w.dpp[t * T + u] = w.dpp[u * T + t] = sqd(w.pred + 3 * t, w.pred + 3 * u);
            for (int64_t j = 0; j < N; j++) w.dpx[t * N + j] = sqd(w.pred + 3 * t, p + 3 * j);
        }
        for (int64_t j = 0; j < N; j++) {
            double mn = INFINITY;
            for (int64_t q = 0; q < N; q++)
                if (q != j) {
                    double e = sqd(p + 3 * j, p + 3 * q);
                    if (e < mn) mn = e;
                }
            w.cap2[j] = cfg->frac2 * mn;
        }
        unsigned char *taken = w.tk, *missed = w.missed;
        memset(taken, 0, (size_t)N);
        F.p = p;
        F.N = N;
        F.T = T;
        F.S = S;
        int64_t m = 0;
        if (S) {
            int any_crowded = 0;
            for (int64_t s = 0; s < S; s++) {
                double mn = INFINITY;
                for (int64_t u = 0; u < S; u++) {
                    double e = w.dpp[w.sel[s] * T + w.sel[u]];
                    if (e < mn) mn = e;
                }
                w.space2[s] = mn;
                double lim = cfg->frac2 * mn, g2 = w.gate2[w.sel[s]];
                w.g2[s] = g2 < lim ? g2 : lim;
                if (w.g2[s] < g2) any_crowded = 1;
                for (int64_t j = 0; j < N; j++) w.sub[s * N + j] = w.dpx[w.sel[s] * N + j];
            }
            m = assign(&w, w.sub, w.g2, w.cap2, S, N, w.ti, w.pi);
            if (m >= 0 && cfg->ratio2 > 0 && m && any_crowded) m = group_pass(&w, &F, m);
            if (m >= 0) {
                memset(missed, 1, (size_t)S);
                for (int64_t q = 0; q < m; q++) missed[w.ti[q]] = 0;
                int anym = 0;
                for (int64_t s = 0; s < S; s++) anym |= missed[s];
                if (anym && cfg->neighbours && m) {
                    m = with_neighbours(&w, &F, m);
                    if (m >= 0) {
                        memset(missed, 1, (size_t)S);
                        for (int64_t q = 0; q < m; q++) missed[w.ti[q]] = 0;
                    }
                }
            }
            if (m < 0) {
                rc = -1;
                break;
            }
            for (int64_t q = 0; q < m; q++) {
                int64_t id = alive[w.sel[w.ti[q]]], j = w.pi[q];
                update(&F, id, p + 3 * j, f);
                track[a + j] = id;
                taken[j] = 1;
            }
        }
        if (L) {
            int64_t *fr = w.free_, nf = 0;
            for (int64_t j = 0; j < N; j++) {
                if (taken[j]) continue;
                int in_gate = 0;
                for (int64_t s = 0; s < S && !in_gate; s++)
                    if (missed[s] && w.dpx[w.sel[s] * N + j] <= w.gate2[w.sel[s]]) in_gate = 1;
                if (!in_gate) fr[nf++] = j;
            }
            if (nf) {
                double *gl = w.g2, *dx = w.tmp, *cp = w.tmp + L * nf, *space_l = w.space2 + S;
                for (int64_t q = 0; q < L; q++) {
                    int64_t t = w.lost[q];
                    double mn = INFINITY;
                    for (int64_t u = 0; u < T; u++) {
                        double e = w.dpp[t * T + u];
                        if (e < mn) mn = e;
                    }
                    space_l[q] = mn;
                    double lim = cfg->frac2 * mn;
                    gl[q] = w.gate2[t] < lim ? w.gate2[t] : lim;
                    for (int64_t c = 0; c < nf; c++) dx[q * nf + c] = w.dpx[t * N + fr[c]];
                }
                if (cfg->ratio2 > 0 && m > 0) lost_drift(&w, &F, m, f, fr, nf, gl, dx);
                for (int64_t c = 0; c < nf; c++) cp[c] = w.cap2[fr[c]];
                int64_t ml = assign(&w, dx, gl, cp, L, nf, w.ti2, w.pi2);
                if (ml < 0) {
                    rc = -1;
                    break;
                }
                for (int64_t q = 0; q < ml; q++) {
                    int64_t id = alive[w.lost[w.ti2[q]]], j = fr[w.pi2[q]];
                    update(&F, id, p + 3 * j, f);
                    track[a + j] = id;
                    taken[j] = 1;
                }
            }
        }
        for (int64_t j = 0; j < N; j++) {
            if (taken[j]) continue;
            int64_t id = nt++;
            for (int c = 0; c < 3; c++) {
                pos[3 * id + c] = p[3 * j + c];
                vel[3 * id + c] = 0.0;
            }
            acc[id] = 0.0;
            last[id] = f;
            count[id] = 1;
            int64_t slot = ((f % H) + H) % H;
            for (int c = 0; c < 3; c++) {
                hpos[3 * (id * H + slot) + c] = p[3 * j + c];
                hvel[3 * (id * H + slot) + c] = 0.0;
            }
            hf[id * H + slot] = f;
            track[a + j] = id;
            alive[na++] = id;
        }
        a = b;
    }
    *n_alive = na;
    *n_tracks = nt;
    free(w.pred); free(w.npred); free(w.gate); free(w.gate2); free(w.kf); free(w.space2); free(w.g2);
    free(w.cap2); free(w.dpx); free(w.tmp); free(w.sel); free(w.lost); free(w.ti); free(w.pi); free(w.ti2);
    free(w.pi2); free(w.idx); free(w.idx2); free(w.idx3); free(w.free_); free(w.flag); free(w.taken);
    free(w.u); free(w.v); free(w.spc); free(w.path); free(w.col4row); free(w.row4col); free(w.rem);
    free(w.rows); free(w.cols); free(w.ptrack); free(w.ppoint); free(w.SR); free(w.SC); free(w.near);
    free(w.dpp); free(w.cost); free(w.sub); free(w.tk); free(w.missed); free(w.drift);
    return rc;
}

static PyObject *py_link(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bf, bx, bpos, bvel, bacc, blast, bcount, balive, btrack, bpar, bipar, bhpos, bhvel, bhf;
    long long n_tracks, n_alive;
    if (!PyArg_ParseTuple(args, "y*y*w*w*w*w*w*Lw*Lw*y*y*w*w*w*", &bf, &bx, &bpos, &bvel, &bacc, &blast, &bcount,
                          &n_tracks, &balive, &n_alive, &btrack, &bpar, &bipar, &bhpos, &bhvel, &bhf))
        return NULL;
    PyObject *res = NULL;
    Py_ssize_t N = bf.len / 8, C = bacc.len / 8;
    const double *par = (const double *)bpar.buf;
    const int64_t *ipar = (const int64_t *)bipar.buf;
    int64_t H = bipar.len == 32 ? ipar[3] : 0;
    if (bx.len != 24 * N || btrack.len != 8 * N || bpos.len != 24 * C || bvel.len != 24 * C || blast.len != 8 * C ||
        bcount.len != 8 * C || C < n_tracks + N || balive.len < 8 * (n_alive + N) || bpar.len != 80 ||
        bipar.len != 32 || n_tracks < 0 || n_alive < 0 || H < 1 || bhpos.len != 24 * C * H ||
        bhvel.len != 24 * C * H || bhf.len != 8 * C * H) {
        PyErr_SetString(PyExc_ValueError, "link: array sizes inconsistent with the points and the state");
        goto done;
    }
    Cfg cfg = {par[0], par[1], par[2], par[3], par[4], par[4] * par[4], par[5], par[6], par[7] * par[7],
               par[8] * par[8], par[9], ipar[0], ipar[1], ipar[2]};
    if (par[8] <= 0) cfg.ratio2 = 0;
    int64_t nt = n_tracks, na = n_alive;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = run(&cfg, (const int64_t *)bf.buf, (const double *)bx.buf, N, (double *)bpos.buf, (double *)bvel.buf,
             (double *)bacc.buf, (int64_t *)blast.buf, (int64_t *)bcount.buf, &nt, (int64_t *)balive.buf, &na,
             (int64_t *)btrack.buf, (double *)bhpos.buf, (double *)bhvel.buf, (int64_t *)bhf.buf, H);
    Py_END_ALLOW_THREADS
    if (rc < 0) {
        PyErr_NoMemory();
        goto done;
    }
    res = Py_BuildValue("LL", (long long)nt, (long long)na);
done:
    PyBuffer_Release(&bf);
    PyBuffer_Release(&bx);
    PyBuffer_Release(&bpos);
    PyBuffer_Release(&bvel);
    PyBuffer_Release(&bacc);
    PyBuffer_Release(&blast);
    PyBuffer_Release(&bcount);
    PyBuffer_Release(&balive);
    PyBuffer_Release(&btrack);
    PyBuffer_Release(&bpar);
    PyBuffer_Release(&bipar);
    PyBuffer_Release(&bhpos);
    PyBuffer_Release(&bhvel);
    PyBuffer_Release(&bhf);
    return res;
}

static PyMethodDef methods[] = {
    {"link", py_link, METH_VARARGS,
     "link(frames, xyz, pos, vel, acc, last, count, n_tracks, alive, n_alive, track, par, ipar, hpos, hvel, hf) "
     "-> (n_tracks, n_alive)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_track",
                                    "The frame loop of triangulate.tracks.TrackLinker (see _track.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__track(void) { return PyModule_Create(&module); }
