"""The disc cut by a straight blurred edge: its model and a batched Levenberg-Marquardt fit.

The model of :mod:`detect.occlusion_test`: ``mu = b + A P(r) E(t)``, with ``P(r) =
sig((R - r) / s) (1 - c r^2 / R^2)`` a blurred, limb-darkened disc and ``E(t) =
sig(-t / s)`` a blurred half-plane (``t = (x - x0) cos(theta) + (y - y0) sin(theta) -
d``); ``sig(z) = 1 / (1 + exp(-1.702 z))``, within 0.01 of the normal CDF and cheaper.
Parameters ``(x0, y0, A, b, R, theta, d)``; an edge offset of 1e6 px is the whole
disc. The numpy fit runs in single precision in window coordinates, the normal equations in
double precision; the compiled kernel :mod:`detect._cutdisc` (when it was built) evaluates
the model, accumulates the normal equations and runs the same Levenberg-Marquardt steps
window by window in double precision, without the (k, q, S, S) Jacobian arrays (the same
fits within their tolerance: ``tests/detect/test_cutdisc_kernel.py``).
"""

from __future__ import annotations

import numpy as np

try:
    from detect import _cutdisc
except ImportError:  # the kernel did not compile: the numpy path (same fits, slower)
    _cutdisc = None

__all__ = ["cut_disc", "fit_cut_discs", "fit_costs", "hidden_fraction", "normal_equations",
           "visible_axis_ratio"]

_LOGISTIC = 1.702  # logistic(1.702 z) is within 0.01 of the normal CDF Phi(z) everywhere


def _sigmoid(z: np.ndarray) -> np.ndarray:
    """``1 / (1 + exp(-1.702 z))``: the blurred step (cheaper than the normal CDF).

    exp(large) = inf gives the exact limit 0: callers quiet the overflow (:func:`cut_disc`).
    """
    return 1.0 / (1.0 + np.exp(-_LOGISTIC * z))


def _spot_raw(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, s: float, c: float, jacobian: bool,
              n_samples: int = 1):
    """:func:`cut_disc`, without the error-state guard.

    ``mu = b + A P(r) E(t)`` with ``P = sig((R - r) / s) (1 - c r^2 / R^2)``, ``E =
    sig(-t / s)`` and ``sig`` the logistic stand-in for the normal CDF; an edge offset
    ``d`` of 1e6 px or more (the whole disc) gives ``E = 1`` exactly. With 9 parameters
    and ``n_samples > 1``, ``P E`` is the mean of ``n_samples`` cut discs spread evenly
    along the blur vector ``(lx, ly)`` (:func:`cut_disc`).
    """
    p = p.astype(xs.dtype, copy=False)
    q = p.shape[1]
    x0, y0, A, b, R = (p[:, j, None, None] for j in range(5))
    ct, st, d = np.cos(p[:, 5, None, None]), np.sin(p[:, 5, None, None]), p[:, 6, None, None]
    dx = xs[:, None, :] - x0
    dy = ys[:, :, None] - y0
    R2 = R * R
    k = _LOGISTIC / s
    if q >= 9 and (n_samples > 1 or q == 10):
        return _blurred(p, dx, dy, A, b, R, ct, st, d, s, c, jacobian, n_samples)
    t = dx * ct + dy * st - d
    E = _sigmoid(-t / s)
    AE = A * E
    r2 = dx * dx + dy * dy
    r = np.sqrt(r2)
    F = _sigmoid((R - r) / s)
    L = 1.0 - (c / R2) * r2
    P = F * L
    mu = b + AE * P
    if not jacobian:
        return mu, None
    g = k * F * (1.0 - F)  # d F / d (R - r)
    # d P / d r divided by r (finite at r = 0 where the blur is smooth).
    dPdr_r = -g * L / np.maximum(r, 1e-9) - F * (2.0 * c / R2)
    APd = -k * A * P * E * (1.0 - E)  # d mu / d t
    J = np.zeros((mu.shape[0], q) + mu.shape[1:], mu.dtype)
    u = AE * dPdr_r
    J[:, 0] = -u * dx - APd * ct
    J[:, 1] = -u * dy - APd * st
    J[:, 2] = E * P
    J[:, 3] = 1.0
    J[:, 4] = AE * (g * L + F * (2.0 * c / (R2 * R)) * r2)
    J[:, 5] = APd * (dy * ct - dx * st)
    J[:, 6] = -APd
    return mu, J


def _blurred(p, dx, dy, A, b, R, ct, st, d, s, c, jacobian, n):
    """The cut disc smeared along ``(lx, ly)``: the mean of ``n`` cut discs spread evenly on it.

    With 10 parameters the blur ``s`` is the tenth (per window), else the given one.
    """
    q = p.shape[1]
    lx, ly = p[:, 7, None, None], p[:, 8, None, None]
    if q == 10:
        s = p[:, 9, None, None]
    k = _LOGISTIC / s
    R2 = R * R
    whole = bool(np.all(p[:, 6] >= 1e6))  # no edge: E = 1
    M = S0 = S1 = SR = SA0 = SA1 = St = Sd = Ss = 0.0
    for a in (np.arange(n) + 0.5) / n - 0.5:
        dxj, dyj = dx - a * lx, dy - a * ly
        r2 = dxj * dxj + dyj * dyj
        r = np.sqrt(r2)
        F = _sigmoid((R - r) / s)
        L = 1.0 - (c / R2) * r2
        P = F * L
        if not whole:
            t = dxj * ct + dyj * st - d
            E = _sigmoid(-t / s)
        else:
            E = 1.0
        M = M + P * E
        if jacobian:
            g = k * F * (1.0 - F)
            dPdr_r = -g * L / np.maximum(r, 1e-9) - F * (2.0 * c / R2)
            u = E * dPdr_r
            if whole:
                jx, jy = -u * dxj, -u * dyj
            else:
                APd = -k * P * E * (1.0 - E)  # d (P E) / d t
                jx, jy = -u * dxj - APd * ct, -u * dyj - APd * st
                St = St + APd * (dyj * ct - dxj * st)
                Sd = Sd - APd
            S0, S1 = S0 + jx, S1 + jy
            SA0, SA1 = SA0 + a * jx, SA1 + a * jy
            SR = SR + E * (g * L + F * (2.0 * c / (R2 * R)) * r2)
            if q == 10:  # d (P E) / d s
                ds = -E * L * g * (R - r) / s
                if not whole:
                    ds = ds + APd * (-t / s)
                Ss = Ss + ds
    M = M / n
    mu = b + A * M
    if not jacobian:
        return mu, None
    w = A / n
    J = np.empty((mu.shape[0], q) + mu.shape[1:], mu.dtype)
    J[:, 0] = w * S0
    J[:, 1] = w * S1
    J[:, 2] = M
    J[:, 3] = 1.0
    J[:, 4] = w * SR
    J[:, 5] = w * St
    J[:, 6] = w * Sd
    J[:, 7] = w * SA0
    J[:, 8] = w * SA1
    if q == 10:
        J[:, 9] = w * Ss
    return mu, J


def cut_disc(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, s: float, c: float,
             jacobian: bool, n_samples: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """Cut discs over pixel windows, and their Jacobian.

    Parameters
    ----------
    p : (k, 7), (k, 9) or (k, 10) float
        ``(x0, y0, A, b, R, theta, d[, lx, ly[, s]])``: centre px, central brightness
        DN, background DN, radius px, edge normal direction rad (towards the
        hidden side), edge offset from the centre px (1e6: no edge), and the
        motion blur within the exposure, px: the cut disc's light spread evenly
        along ``(-lx, -ly) / 2 .. (lx, ly) / 2`` about its centre (the edge moves
        with the disc, as tape on the marker does; an edge at rest in front of a
        moving marker gives nearly the same image for a blur short against the
        disc); and the blur ``s`` of the tenth column instead of the argument.
    xs, ys : (k, S) float32 or float64
        Pixel-centre columns and rows of each window, px; the result has their dtype.
    s : float
        Blur (lens and pixel), px.
    c : float
        Limb darkening, ``limb_exponent / 2``.
    jacobian : bool
        Also return ``d mu / d p``.
    n_samples : int
        Discs averaged along the blur vector (9 parameters only; 1: no blur,
        the Jacobian's last two planes are then zero). Spaced by at most
        1.5 ``s`` the ripple of the sum is below 1e-3 of the contrast.

    Returns
    -------
    mu : (k, S, S)
        Model DN, indexed ``[window, row, col]``.
    jac : (k, q, S, S) or None
        Its derivatives, one plane per parameter.

    Overflow of wild trial steps is quiet: their values are not finite.
    """
    if _cutdisc is not None and not jacobian:
        p64, xs64, ys64 = (np.ascontiguousarray(a, np.float64) for a in (p, xs, ys))
        k, q = p64.shape
        S = xs64.shape[1]
        out = np.empty((k, S, S))
        _cutdisc.model(p64, xs64, ys64, out, k, q, S, float(s), float(c), int(n_samples))
        return out.astype(xs.dtype, copy=False), None
    with np.errstate(over="ignore", invalid="ignore"):
        return _spot_raw(p, xs, ys, s, c, jacobian, n_samples)


def fit_costs(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, data: np.ndarray, sw: np.ndarray,
              s: float, c: float, n_samples: int = 1) -> np.ndarray:
    """Weighted residual sums ``sum (sw * (data - mu))^2`` of cut discs ``p`` (k,), DN^2 sw^2.

    Arguments as :func:`normal_equations`; pixels of zero weight are left out.
    """
    k, q = np.shape(p)
    if _cutdisc is not None:
        args = [np.ascontiguousarray(a, np.float64) for a in (p, xs, ys, data, sw)]
        out = np.empty(k)
        _cutdisc.cost(*args, out, k, q, args[1].shape[1], float(s), float(c), int(n_samples))
        return out
    mu, _ = cut_disc(p, xs, ys, s, c, False, n_samples)
    e = np.where(sw > 0, sw * (data - mu), 0.0)
    return np.sum(e * e, axis=(1, 2))


def normal_equations(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, data: np.ndarray,
                     sw: np.ndarray, s: float, c: float, n_samples: int = 1,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weighted normal equations of cut discs at ``p``.

    Parameters
    ----------
    p, xs, ys, s, c, n_samples
        As :func:`cut_disc`.
    data : (k, S, S) float
        Pixel values, DN.
    sw : (k, S, S) float
        Weights, 1 / DN (0 leaves a pixel out).

    Returns
    -------
    H : (k, q, q) float64
        ``J' J`` of the weighted Jacobian ``J = sw * d mu / d p``.
    g : (k, q) float64
        ``J' r`` of the weighted residuals ``r = sw * (data - mu)``.
    cost : (k,) float64
        ``r' r``.
    """
    k, q = np.shape(p)
    if _cutdisc is not None:
        args = [np.ascontiguousarray(a, np.float64) for a in (p, xs, ys, data, sw)]
        S = args[1].shape[1]
        H, g, cost = np.empty((k, q, q)), np.empty((k, q)), np.empty(k)
        _cutdisc.normal(*args, H, g, cost, k, q, S, float(s), float(c), int(n_samples))
        return H, g, cost
    p, xs, ys, data, sw = (np.asarray(a, np.float64) for a in (p, xs, ys, data, sw))
    with np.errstate(over="ignore", invalid="ignore"):
        mu, J = _spot_raw(p, xs, ys, s, c, True, n_samples)
        r = np.where(sw > 0, sw * (data - mu), 0.0).reshape(k, -1)
        Jw = np.where(sw[:, None] > 0, J * sw[:, None], 0.0).reshape(k, q, -1)
    return Jw @ Jw.transpose(0, 2, 1), (Jw @ r[..., None])[..., 0], np.einsum("ki,ki->k", r, r)


def _clip(p: np.ndarray, lower: np.ndarray, upper: np.ndarray, blur: float,
          cut: np.ndarray) -> np.ndarray:
    """Parameters within their bounds; a cut disc's edge offset within ``[-0.9 R, R + 3 s]``."""
    p = np.clip(p, lower, upper)
    p[cut, 6] = np.clip(p[cut, 6], -0.9 * p[cut, 4], p[cut, 4] + 3.0 * blur)
    return p


def fit_cut_discs(p: np.ndarray, data: np.ndarray, sw: np.ndarray, xs: np.ndarray,
                  ys: np.ndarray, lower: np.ndarray, upper: np.ndarray, blur: float, c: float,
                  iterations: int, free: np.ndarray, reweight=None,
                  at: int = 1, n_samples: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt of the weighted residuals ``sw * (data - mu)``, batched over windows.

    ``p`` (k, q) starts (q = 7, or 9 with the motion blur), ``lower, upper`` (k, q)
    bounds (image px), ``data, sw`` (k, S, S) DN and 1 / DN, ``xs, ys`` (k, S) px,
    ``blur, c, n_samples`` as :func:`cut_disc`.

    ``free`` (k, q) float: 1 for a fitted parameter, 0 for one held at its start
    (the whole disc holds its edge far away). Windows leave the batch as they
    converge (the cost falls by less than 0.1 + 3e-4 of itself, the centre moves
    by less than 0.003 px, or no step lowers it).
    The model is evaluated in single precision, in coordinates relative to each
    window's corner (the normal equations are solved in double precision).
    ``reweight(p, rows, resid)``, when given, is called once after ``at`` iterations
    with the parameters (image coordinates) and the residuals ``data - mu`` of the
    windows still fitting (``rows``) and returns new weights ``sw`` for every window;
    the fits go on with them. Returns the parameters, the costs and the final ``sw``.
    """
    if _cutdisc is not None:
        return _fit_compiled(p, data, sw, xs, ys, lower, upper, blur, c, iterations, free,
                             reweight, at, n_samples)
    with np.errstate(over="ignore", invalid="ignore"):
        return _fit(p, data, sw, xs, ys, lower, upper, blur, c, iterations, free, reweight, at,
                    n_samples)


def _fit_compiled(p, data, sw, xs, ys, lower, upper, blur, c, iterations, free, reweight, at,
                  n_samples):
    """:func:`fit_cut_discs` by the compiled kernel (double precision, image coordinates)."""
    f64 = np.float64
    p = np.array(p, f64, order="C")
    k, q = p.shape
    data, sw, xs, ys, lower, upper, free = (np.ascontiguousarray(a, f64) for a in
                                            (data, sw, xs, ys, lower, upper, free))
    S = xs.shape[1]
    cost, lam, active = np.empty(k), np.full(k, 1e-3), np.ones(k, np.uint8)
    first = iterations if reweight is None else min(at, iterations)
    common = (k, q, S, float(blur), float(c), int(n_samples))
    _cutdisc.lm(p, data, sw, xs, ys, lower, upper, free, cost, lam, active, *common, first)
    if reweight is not None and iterations > at:
        act = np.flatnonzero(active)
        mu = np.empty((len(act), S, S))
        _cutdisc.model(np.ascontiguousarray(p[act]), np.ascontiguousarray(xs[act]),
                       np.ascontiguousarray(ys[act]), mu, len(act), q, S, float(blur),
                       float(c), int(n_samples))
        resid = np.where(sw[act] > 0, data[act] - mu, 0.0)
        sw = np.ascontiguousarray(reweight(p.copy(), act, resid), f64)
        _cutdisc.lm(p, data, sw, xs, ys, lower, upper, free, cost, lam, active, *common,
                    iterations - at)
    return p, cost, sw


def _fit(p, data, sw, xs, ys, lower, upper, blur, c, iterations, free, reweight, at, n_samples):
    """:func:`fit_cut_discs` inside its error-state guard."""
    k, q = p.shape
    cut = free[:, 6] > 0
    origin = np.zeros((k, q))
    origin[:, 0], origin[:, 1] = xs[:, 0], ys[:, 0]
    f32 = np.float32
    xs, ys = (xs - xs[:, :1]).astype(f32), (ys - ys[:, :1]).astype(f32)
    data, sw = (data - 0.0).astype(f32), sw.astype(f32)
    p, lower, upper = p - origin, lower - origin, upper - origin
    p = _clip(p, lower, upper, blur, cut)
    cost = np.full(k, np.inf)
    act = np.arange(k)
    lam = np.full(k, 1e-3)
    mu, J = _spot_raw(p, xs, ys, blur, c, True, n_samples)
    res = sw * (data - mu)
    Jw = (J * sw[:, None]).reshape(k, q, xs.shape[1] * ys.shape[1])
    cost = np.einsum("kij,kij->k", res, res).astype(np.float64)
    res = res.reshape(k, -1)
    eye = np.eye(q)
    held = (1.0 - free)[:, :, None] * eye
    for it in range(iterations):
        if reweight is not None and it == at:
            # New weights from the residuals so far (no new model evaluation).
            shape = (len(act),) + sw.shape[1:]
            res3 = res.reshape(shape)
            with np.errstate(divide="ignore"):
                resid = np.where(sw[act] > 0, res3 / sw[act], 0.0)
            sw_new = reweight(p + origin, act, resid).astype(f32)
            with np.errstate(divide="ignore"):
                ratio = np.where(sw[act] > 0, sw_new[act] / sw[act], 0.0)
            res = (res3 * ratio).reshape(len(act), res.shape[1])
            Jw = Jw * ratio.reshape(len(act), 1, Jw.shape[2])
            cost[act] = np.einsum("ki,ki->k", res, res)
            rest = np.ones(k, bool)
            rest[act] = False
            if rest.any():  # converged already: their cost under the new weights
                mu_r, _ = _spot_raw(p[rest], xs[rest], ys[rest], blur, c, False, n_samples)
                e = sw_new[rest] * (data[rest] - mu_r)
                cost[rest] = np.einsum("kij,kij->k", e, e)
            sw = sw_new
        if len(act) == 0:
            break
        fa = free[act]
        H = (Jw @ Jw.transpose(0, 2, 1)).astype(np.float64) * (fa[:, :, None] * fa[:, None, :]) \
            + held[act]
        g = (Jw @ res[..., None])[..., 0].astype(np.float64) * fa
        dg = np.diagonal(H, axis1=1, axis2=2)
        # (a blur vector at zero has a zero gradient: a floor keeps the system regular)
        dg = np.maximum(dg, 1e-9 * dg.max(axis=1, keepdims=True))
        A = H + lam[act, None, None] * dg[:, :, None] * eye
        try:
            delta = np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            delta = np.stack([np.linalg.lstsq(m, v, rcond=None)[0] for m, v in zip(A, g)])
        pt = _clip(p[act] + delta, lower[act], upper[act], blur, cut[act])
        mu_t, J_t = _spot_raw(pt, xs[act], ys[act], blur, c, True, n_samples)
        res_t = (sw[act] * (data[act] - mu_t)).reshape(len(act), res.shape[1])
        cost_t = np.einsum("ki,ki->k", res_t, res_t).astype(np.float64)
        acc = np.isfinite(cost_t) & (cost_t <= cost[act])
        conv = acc & ((cost[act] - cost_t <= 0.1 + 3e-4 * cost_t)
                      | (np.abs(delta[:, :2]).max(axis=1) < 3e-3))
        ia = act[acc]
        p[ia], cost[ia] = pt[acc], cost_t[acc]
        res[acc] = res_t[acc]
        Jw[acc] = (J_t[acc] * sw[ia][:, None]).reshape(len(ia), q, Jw.shape[2])
        lam[act] = np.where(acc, np.maximum(lam[act] / 4.0, 1e-7), lam[act] * 8.0)
        stop = conv | (lam[act] >= 1e6)
        keep = ~stop
        act, Jw, res = act[keep], Jw[keep], res[keep]
    return p + origin, cost, sw


def visible_axis_ratio(offset: np.ndarray, radius: np.ndarray, blur_px: float,
                       theta: np.ndarray | None = None,
                       smear: np.ndarray | None = None) -> np.ndarray:
    """Axis ratio of the visible part of a disc cut by a line, blurred: its short over long extent.

    Parameters
    ----------
    offset, radius : (k,) float
        As :func:`hidden_fraction`, px.
    blur_px : float
        The blur's standard deviation, px: ``2.4 blur`` (the half-maximum width) is
        added to both extents.
    theta : (k,) float, optional
        Direction of the edge's normal, rad (needed with ``smear``).
    smear : (k, 2) float, optional
        Motion blur vector, px: its projections on the normal and along the
        edge are added to the extents.

    Returns
    -------
    (k,) float64 in (0, 1]
    """
    d = np.clip(np.asarray(offset, np.float64), -np.asarray(radius), np.asarray(radius))
    r = np.asarray(radius, np.float64)
    along = r + d
    across = np.where(d >= 0, 2 * r, 2 * np.sqrt(np.maximum(r * r - d * d, 0.0)))
    a, b = along + 2.4 * blur_px, across + 2.4 * blur_px
    if smear is not None:
        smear = np.asarray(smear, np.float64)
        ct, st = np.cos(theta), np.sin(theta)
        a = a + np.abs(smear[:, 0] * ct + smear[:, 1] * st)
        b = b + np.abs(smear[:, 1] * ct - smear[:, 0] * st)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.minimum(a, b) / np.maximum(a, b)


def hidden_fraction(offset: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Share of a uniform disc beyond a straight line at ``offset`` from its centre.

    Parameters
    ----------
    offset : (k,) float
        Signed distance of the line from the centre, px, positive when the
        centre is on the visible side.
    radius : (k,) float
        Disc radius, px.

    Returns
    -------
    (k,) float64 in [0, 1]
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.clip(np.asarray(offset, np.float64) / np.asarray(radius, np.float64), -1.0, 1.0)
    return (np.arccos(u) - u * np.sqrt(1.0 - u * u)) / np.pi
