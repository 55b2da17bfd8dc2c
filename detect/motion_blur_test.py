"""Motion blur in the occlusion test: the whole and the cut disc smeared along a free line.

A marker moving during the exposure is a disc smeared along a line: no whole disc, and a
cut disc shaving one long side of the stadium fits it much better, so without motion blur
in the null hypothesis most moving markers would be judged occluded. :func:`smeared_test`
judges the blobs that :func:`detect.occlusion_test.occlusion_test` finds significant again,
with H0' (the whole disc smeared by a free blur vector, with a free lens blur) against H1'
(the smeared cut disc); :func:`asymmetry` lets plainly asymmetric cuts skip it (a smeared
whole disc is symmetric about its centre). The models are those of :mod:`detect.cut_disc`
with 10 parameters.
"""

from __future__ import annotations

import numpy as np

from detect import cut_disc as _cut_disc_module
from detect.cut_disc import cut_disc, fit_cut_discs, hidden_fraction

__all__ = ["ASYMMETRY_Z", "asymmetry", "smeared_test"]

ASYMMETRY_Z = 5.0
"""Third moment (in standard deviations, scaled as the test's statistic) above which a blob
is taken as no smeared whole disc without fitting one (the smeared disc is symmetric)."""

_GRID_KEEP = 2  # starts of the smeared cut disc kept from its grid (_grid_starts)
_MIN_BLUR_PX, _MAX_BLUR_PX = 0.3, 3.0  # range of the smeared models' free blur (lens and pixel)


def asymmetry(data, sw, mask, background, theta, xs, ys) -> np.ndarray:
    """Third moment of each window's light along ``theta``, in standard deviations (m,).

    Under the pixel noise ``1 / sw``, over the blob's own pixels: about 0 for any blob
    symmetric about its centre (a disc, a disc smeared by motion), large for a cut disc.
    By the compiled kernel :mod:`detect._cutdisc` where it was built (the same sums).
    """
    kernel = _cut_disc_module._cutdisc
    if kernel is not None:
        m, S = data.shape[0], data.shape[-1]
        out = np.empty(m)
        f64 = np.float64
        kernel.asymmetry(np.ascontiguousarray(data, f64), np.ascontiguousarray(sw, f64),
                         np.ascontiguousarray(mask, np.uint8), np.ascontiguousarray(background, f64),
                         np.ascontiguousarray(theta, f64), np.ascontiguousarray(xs, f64),
                         np.ascontiguousarray(ys, f64), out, m, S)
        return out
    use = (sw > 0) & mask
    img = np.where(use, data - background[:, None, None], 0.0)
    wgt = np.maximum(img, 0.0)
    W = np.maximum(wgt.sum(axis=(1, 2)), 1e-9)
    ct, st = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    t = xs[:, None, :] * ct + ys[:, :, None] * st
    tc = (wgt * t).sum(axis=(1, 2)) / W
    d = t - tc[:, None, None]
    m2 = (wgt * d * d).sum(axis=(1, 2)) / W
    m3 = (wgt * d**3).sum(axis=(1, 2)) / W
    infl = (d**3 - m3[:, None, None] - 3.0 * m2[:, None, None] * d) / W[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        var = np.where(use & (img > 0), infl**2 / (sw * sw), 0.0).sum(axis=(1, 2))
        return m3 / np.sqrt(var)

def _grid_starts(p_cut, p_smear, data, sw, xs, ys, blur, c, ns, keep) -> list[np.ndarray]:
    """The ``keep`` best starts (each (m, 10)) of the smeared cut disc from a grid of starts.

    The grid: the edge's normal in 8 directions, the edge through the centre or at 0.4 R
    from it, the blur's direction in 4 (from that of the smeared whole disc ``p_smear``,
    its length kept); the centre placed from the pixels' centroid as the cut's visible
    part puts it, the radius the larger of the two fits'. Each is scored by its weighted
    cost with the best brightness and background (linear least squares), no iteration.
    """
    m = len(p_cut)
    use = sw > 0
    img = np.maximum(np.where(use, data, 0.0) - p_cut[:, 3, None, None] * use, 0.0)
    m0 = np.maximum(img.sum(axis=(1, 2)), 1e-9)
    gx = (img.sum(axis=1) * xs).sum(axis=1) / m0
    gy = (img.sum(axis=2) * ys).sum(axis=1) / m0
    R = np.maximum(p_cut[:, 4], p_smear[:, 4])
    L = np.maximum(np.hypot(p_smear[:, 7], p_smear[:, 8]), 1.0)
    phi0 = np.arctan2(p_smear[:, 8], p_smear[:, 7])
    cand = []
    for u in (0.0, 0.4):
        al = np.arccos(u)
        off = (2.0 / 3.0) * R * np.sin(al) ** 3 / (np.pi - al + np.sin(al) * np.cos(al))
        for th in np.arange(8) * (np.pi / 4):
            for ph in np.arange(4) * (np.pi / 4):
                q = np.column_stack([gx + off * np.cos(th), gy + off * np.sin(th), np.ones(m),
                                     np.zeros(m), R, np.full(m, th), u * R,
                                     L * np.cos(phi0 + ph), L * np.sin(phi0 + ph)])
                cand.append(q)
    P = np.concatenate(cand)  # (G m, 9)
    P = np.column_stack([P, np.full(len(P), blur)])
    G = len(cand)
    rep = np.tile(np.arange(m), G)
    shape, _ = cut_disc(P, xs[rep], ys[rep], blur, c, False, ns)
    w2 = (sw[rep] ** 2).astype(np.float64)
    d = data[rep].astype(np.float64)
    # weighted least squares of d = b + A shape, per start
    s00 = w2.sum(axis=(1, 2))
    s01 = (w2 * shape).sum(axis=(1, 2))
    s11 = (w2 * shape * shape).sum(axis=(1, 2))
    t0 = (w2 * d).sum(axis=(1, 2))
    t1 = (w2 * d * shape).sum(axis=(1, 2))
    det = s00 * s11 - s01 * s01
    with np.errstate(invalid="ignore", divide="ignore"):
        A = (s00 * t1 - s01 * t0) / det
        b = (s11 * t0 - s01 * t1) / det
    res = d - b[:, None, None] - A[:, None, None] * shape
    cost = np.where(np.isfinite(A) & (A > 0), (w2 * res * res).sum(axis=(1, 2)), np.inf)
    P[:, 2], P[:, 3] = np.where(A > 0, A, 1.0), np.where(np.isfinite(b), b, P[:, 3])
    order = np.argsort(cost.reshape(G, m), axis=0)[:keep]  # (keep, m)
    P = P.reshape(G, m, 10)
    j = np.arange(m)
    return [P[order[i], j] for i in range(min(keep, G))]


def smeared_test(w, f, sw, p_disc, p_cut, chi_cut, n_used, l0, geo, blur, c, thr, iterations):
    """The significant blobs ``f`` of a size group judged again with motion blur in both models.

    ``p_disc`` (m, 7) and ``p_cut`` (m, 10) are the whole and the cut discs fitted without
    motion blur, ``chi_cut`` (m,) the lower of their costs, ``l0`` (m, 2) the blur's start, px.
    The whole disc smeared by a free blur (H0') is fitted first; where its cost is above
    the cut disc's by more than the threshold, the cut disc smeared as well (H1') can only
    widen the gap: the blob stays significant, and where the unsmeared cut's geometry
    ``geo`` (m,) bool passes it is kept. Elsewhere H1' is fitted from three starts
    (H0' with the edge at the rim on the cut's side, the cut disc with half of H0's
    smear, the cut disc with a tenth of it and H0's lens blur) and from the best
    :data:`_GRID_KEEP` of a grid of starts (:func:`_grid_starts`):
    a smeared cut disc is a landscape of local minima for a start without its blur.
    Both smeared models also fit their lens blur (the tenth parameter, within
    ``_MIN_BLUR_PX .. _MAX_BLUR_PX``): a smeared whole disc with the wrong lens blur
    explains a blurrier half disc better than the model's cut disc does.
    Returns the number of discs averaged, the decision (m,) bool, H1' (m, 10) where it is
    the better cut by more than two of its residual variances (NaN rows elsewhere), its
    hidden fraction and the statistic.
    """
    m, S = len(f), w.s
    L0 = np.hypot(l0[:, 0], l0[:, 1])
    ns = int(np.clip(np.ceil(1.5 * np.max(np.where(np.isfinite(L0), L0, 0.0), initial=0.0)
                             / (2.0 * blur)) + 1, 2, 8))
    xs, ys, data, sw = w.xs[f], w.ys[f], w.data[f], sw[f]
    lower = np.column_stack([xs[:, 0] - 0.5, ys[:, 0] - 0.5, np.full(m, 1e-6), np.full(m, -np.inf),
                             np.full(m, 0.5), np.full((m, 2), -np.inf), np.full((m, 2), -float(S)),
                             np.full(m, _MIN_BLUR_PX)])
    upper = np.column_stack([xs[:, -1] + 0.5, ys[:, -1] + 0.5, np.full(m, np.inf),
                             np.full(m, np.inf), np.full(m, float(S)), np.full((m, 2), np.inf),
                             np.full((m, 2), float(S)), np.full(m, _MAX_BLUR_PX)])
    l0 = np.where(np.isfinite(l0), l0, 0.0)
    l0 = np.where((L0 >= 0.5)[:, None], l0, np.column_stack([np.full(m, 0.5), np.zeros(m)]))
    p0 = np.column_stack([p_disc, l0, np.full(m, blur)])
    free = np.ones((m, 10))
    free[:, 5:7] = 0.0
    pd_, chi0, _ = fit_cut_discs(p0, data, sw, xs, ys, lower, upper, blur, c, iterations, free,
                                 n_samples=ns)
    chi0 = np.where(np.isfinite(chi0), chi0, np.inf)
    dof = np.maximum(n_used - 9, 1)
    gate = (chi0 - chi_cut) / np.maximum(chi_cut / dof, 1.0)
    keep = gate > thr
    stat = gate.copy()
    pcut = np.full((m, 10), np.nan)
    frac = np.full(m, np.nan)
    need = np.flatnonzero(~(keep & geo) & np.isfinite(chi0))
    if len(need):
        a = pd_[need].copy()
        a[:, 5], a[:, 6] = p_cut[need, 5], a[:, 4]
        b = p_cut[need].copy()
        b[:, 7:9] = 0.5 * pd_[need, 7:9]
        e = p_cut[need].copy()  # the cut disc, hardly smeared, with H0's lens blur
        e[:, 7:9] = 0.1 * pd_[need, 7:9]
        e[:, 9] = pd_[need, 9]
        grid = _grid_starts(p_cut[need], pd_[need], data[need], sw[need], xs[need], ys[need],
                            blur, c, ns, _GRID_KEEP)
        starts = np.concatenate([a, b, e] + grid)
        n_st = 3 + len(grid)
        rep = np.tile(need, n_st)
        p1, chi1, _ = fit_cut_discs(starts, data[rep], sw[rep], xs[rep], ys[rep],
                                    lower[rep], upper[rep], blur, c, iterations,
                                    np.ones((n_st * len(need), 10)), n_samples=ns)
        chi1 = np.where(np.isfinite(chi1), chi1, np.inf).reshape(n_st, -1)
        pick = np.argmin(chi1, axis=0)
        j = np.arange(len(need))
        c1 = chi1[pick, j]
        p1 = p1.reshape(n_st, len(need), 10)[pick, j]
        best = np.fmin(np.fmin(c1, chi_cut[need]), chi0[need])
        stat[need] = (chi0[need] - best) / np.maximum(best / dof[need], 1.0)
        keep[need] = stat[need] > thr
        wins = c1 < chi_cut[need] - 2.0 * np.maximum(best / dof[need], 1.0)
        pcut[need[wins]] = p1[wins]
        frac[need[wins]] = hidden_fraction(p1[wins, 6], p1[wins, 4])
    return ns, keep, pcut, frac, stat
