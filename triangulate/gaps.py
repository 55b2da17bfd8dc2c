"""Gap filling: the frames a track missed, interpolated within the track (one identity).

:func:`fill_gaps` adds rows for the frames inside a track where its marker was not
measured, by a cubic spline through up to ``fill_context`` measured frames on each
side (or a straight line), only where a gap is no longer than ``max_gap`` and the
lines fitted to its two sides agree within ``2 * max_fill_error_m`` across it (a
track handed to another marker across a gap is not filled). The tracks come from
:func:`triangulate.tracks.link_tracks`.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline

from triangulate.tracks import _XYZ, TrackerConfig, _check_points, trajectories

__all__ = ["fill_gaps"]

log = logging.getLogger(__name__)


def _gaps(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interior runs of False in a (n,) bool: their starts and stops (exclusive)."""
    edges = np.diff(valid.astype(np.int8))
    starts, stops = np.flatnonzero(edges == -1) + 1, np.flatnonzero(edges == 1) + 1
    if len(stops) and (len(starts) == 0 or stops[0] < starts[0]):
        stops = stops[1:]
    return starts[:len(stops)], stops


def _fill_error(t_ok: np.ndarray, xyz_ok: np.ndarray, i0: int, a: int, b: int, ctx: int) -> float:
    """Predicted error of filling frames ``a:b``, metres.

    Half the largest distance between straight lines fitted to up to ``ctx``
    measured frames before (``t_ok[:i0]``) and after the gap, each extrapolated
    over the gap and its two ends (frames ``a - 1`` to ``b``).

    Two different markers joined across a gap, or a marker whose motion changes
    more than the fill can follow, give lines that disagree.

    In Python floats, a gap's few numbers not being worth numpy's calls: numpy's
    arithmetic step for step (its sums of fewer than 8 terms are sequential), so
    :func:`_fill_error_numpy`'s value to the bit (compared in the tests); with 8
    or more context frames, that function.
    """
    if ctx >= 8:
        return _fill_error_numpy(t_ok, xyz_ok, i0, a, b, ctx)
    fits = []
    n_ok = len(t_ok)
    for side, (lo, hi) in enumerate(((max(i0 - ctx, 0), i0), (i0, min(i0 + ctx, n_ok)))):
        ts = [float(v) for v in t_ok[lo:hi].tolist()]
        ps = xyz_ok[lo:hi].tolist()
        if len(ts) < 2:  # one point: no velocity, a constant
            fits.append((None, ps[0] if side else ps[-1], None))
            continue
        k = len(ts)
        tm = _seq_sum(ts) / k
        pm = [_seq_sum([p[j] for p in ps]) / k for j in range(3)]
        dt = [t - tm for t in ts]
        den = _seq_sum([d * d for d in dt])
        v = [_seq_sum([d * (p[j] - pm[j]) for d, p in zip(dt, ps)]) / den for j in range(3)]
        fits.append((tm, pm, v))
    worst = -np.inf
    for t in range(a - 1, b + 1):
        t = float(t)
        e2 = 0.0
        for j in range(3):
            d = _line(fits[0], t, j) - _line(fits[1], t, j)
            e2 += d * d
        e = math.sqrt(e2)
        if e != e:  # NaN, as numpy's max
            return math.nan
        worst = max(worst, e)
    return 0.5 * float(worst)


def _fill_error_numpy(t_ok: np.ndarray, xyz_ok: np.ndarray, i0: int, a: int, b: int, ctx: int) -> float:
    """:func:`_fill_error` in numpy (for ``ctx`` of 8 or more, where numpy's sums are pairwise).

    Half the largest distance between straight lines fitted to up to ``ctx``
    measured frames before (``t_ok[:i0]``) and after the gap, each extrapolated
    over the gap and its two ends (frames ``a - 1`` to ``b``).

    Two different markers joined across a gap, or a marker whose motion changes
    more than the fill can follow, give lines that disagree.
    """
    t = np.arange(a - 1, b + 1, dtype=np.float64)
    lines = []
    for side, sel in enumerate((slice(max(i0 - ctx, 0), i0), slice(i0, i0 + ctx))):
        ts, ps = t_ok[sel].astype(np.float64), xyz_ok[sel]
        if len(ts) < 2:  # one point: no velocity, a constant
            lines.append(np.broadcast_to(ps[0] if side else ps[-1], (len(t), 3)))
            continue
        tm = ts.mean()
        v = ((ts - tm)[:, None] * (ps - ps.mean(axis=0))).sum(axis=0) / np.sum((ts - tm) ** 2)
        lines.append(ps.mean(axis=0) + (t - tm)[:, None] * v)
    return 0.5 * float(np.max(np.linalg.norm(lines[0] - lines[1], axis=1)))


def _line(fit: tuple, t: float, j: int) -> float:
    """Coordinate ``j`` of a side's fitted line at frame ``t``: ``pm + (t - tm) v``, or the constant."""
    tm, pm, v = fit
    return pm[j] if tm is None else pm[j] + (t - tm) * v[j]


def _seq_sum(values: list) -> float:
    """Left-to-right sum from 0.0 (numpy's order for fewer than 8 terms; not Python's ``sum``)."""
    s = 0.0
    for x in values:
        s += x
    return s


def fill_gaps(points: pd.DataFrame, config: TrackerConfig | None = None, *, origin: int | None = None,
              measured_counts: np.ndarray | None = None) -> pd.DataFrame:
    """Interpolate each track across its gaps of at most ``config.max_gap`` frames.

    Parameters
    ----------
    points : pandas.DataFrame
        Output of :func:`link_tracks`: ``frame``, ``track``, ``x``, ``y``,
        ``z`` (m), any other columns.
    config : TrackerConfig
        ``max_gap``, ``fill`` (spline or linear) and ``fill_context``.
    origin : int, optional
        The first tracked frame of the whole take, when ``points`` is a window
        of it (:mod:`triangulate.stream`): the fits then use the same frame
        offsets, so a window gives the whole take's values to the bit. Default
        the table's first tracked frame.
    measured_counts : (n_tracks,) int, optional
        Measured points of each track (by track number) in the whole take,
        when ``points`` is a window of it (a track of fewer than 4 is filled
        by straight lines). Default: counted in ``points``.

    Returns
    -------
    pandas.DataFrame
        The table with a ``filled`` column (bool): False on the measured
        rows, True on one new row per filled frame and track, sorted by
        frame then track. New rows have ``point = -1``, ``n_cams = 0``,
        ``rms_px = NaN``, -1 in other integer columns, NaN or missing
        elsewhere. Gaps longer than ``max_gap`` stay gaps, and so do gaps whose
        predicted error is over ``max_fill_error_m`` (straight lines fitted to
        ``fill_context`` measured frames each side, extrapolated across the
        gap, more than twice that apart: two markers joined, or motion the
        fill cannot follow); tracks are never extended past their first or
        last measured frame.

    Raises
    ------
    TrackingError
        If the ``track`` column is missing.
    """
    config = config if config is not None else TrackerConfig()
    _check_points(points, ("frame", "track", *_XYZ))
    df = points.copy()
    df["filled"] = df["filled"].to_numpy(bool) if "filled" in df.columns else False
    tr = trajectories(df, by="track")
    new_rows = []
    splines: dict[tuple, list] = {}  # the spline-filled gaps by shape
    refused = 0
    ctx = config.fill_context
    shift = int(tr.frames[0]) - int(origin) if origin is not None and len(tr.frames) else 0
    for c, members in enumerate(tr.tracks):
        valid = np.isfinite(tr.positions[:, c, 0])
        starts, stops = _gaps(valid)
        short = (stops - starts) <= config.max_gap
        if not short.any():
            continue
        t_ok = np.flatnonzero(valid)
        n_measured = len(t_ok) if measured_counts is None else int(measured_counts[members[0]])
        xyz_ok = tr.positions[t_ok, c]
        if shift:
            t_ok, starts, stops = t_ok + shift, starts + shift, stops + shift
        for a, b in zip(starts[short], stops[short]):
            i0 = np.searchsorted(t_ok, a)  # first measured frame after the gap
            err = _fill_error(t_ok, xyz_ok, i0, a, b, ctx)
            if err > config.max_fill_error_m:
                refused += 1
                continue
            t_new = np.arange(a, b)
            if config.fill == "linear" or n_measured < 4:
                xyz = np.column_stack([np.interp(t_new, t_ok, xyz_ok[:, i]) for i in range(3)])
                new_rows.append((tr.frames[t_new - shift], np.full(len(t_new), members[0]), xyz))
            else:  # gaps of one shape (context frames relative to the gap's start) share one spline
                sel = slice(max(i0 - ctx, 0), min(i0 + ctx, len(t_ok)))
                key = (tuple((t_ok[sel] - a).tolist()), b - a)
                splines.setdefault(key, []).append((xyz_ok[sel], tr.frames[t_new - shift], members[0]))
    for (rel, length), gaps in splines.items():
        y = np.stack([g[0] for g in gaps], axis=1).reshape(len(rel), -1)  # (k, n_gaps * 3)
        xyz = CubicSpline(np.asarray(rel, dtype=np.float64), y, axis=0)(np.arange(length, dtype=np.float64))
        xyz = xyz.reshape(length, len(gaps), 3)
        for j, (_, frames, track) in enumerate(gaps):
            new_rows.append((frames, np.full(length, track), xyz[:, j]))
    if new_rows:
        fr, trk, xyz = (np.concatenate(v) for v in zip(*new_rows))
        add = pd.DataFrame({"frame": fr, "track": trk, "x": xyz[:, 0], "y": xyz[:, 1],
                            "z": xyz[:, 2], "filled": True})
        for col in df.columns:
            if col in add.columns:
                continue
            dtype = df[col].dtype
            if col == "point" or pd.api.types.is_integer_dtype(dtype):
                add[col] = np.zeros(len(add), dtype=dtype) if col == "n_cams" else \
                    np.full(len(add), -1, dtype=dtype)
            elif pd.api.types.is_bool_dtype(dtype):
                add[col] = False
            elif pd.api.types.is_float_dtype(dtype):
                add[col] = np.nan
        for col in add.columns:  # keep the table's dtypes where the new rows allow it
            if col in df.columns and add[col].dtype != df[col].dtype:
                try:
                    add[col] = add[col].astype(df[col].dtype)
                except (TypeError, ValueError):
                    pass
        df = pd.concat([df, add[[c for c in df.columns if c in add.columns]]], ignore_index=True)
    df = df.sort_values(["frame", "track"], kind="stable").reset_index(drop=True)
    log.info("filled %d frames in gaps of at most %d frames; %d gaps left whose two sides disagree "
             "by more than twice %g m", int(df["filled"].sum()), config.max_gap, refused,
             config.max_fill_error_m)
    return df
