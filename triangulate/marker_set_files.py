"""Marker-set files (TOML) and marker sets learned from labelled takes.

A marker-set file names a set's markers and its rigid segments, with the
distances their markers keep (docs/conventions.md, "Marker-set files")::

    name = "lower_body"
    tolerance_m = 0.005                 # optional, default 0.005

    [[markers]]
    name = "LASI"
    [[markers]]
    name = "RASI"
    # ...

    [[segments]]
    name = "pelvis"
    markers = ["LASI", "RASI", "LPSI", "RPSI"]
    distances_m = { "LASI-RASI" = 0.24, "LPSI-RPSI" = 0.09 }   # optional

A segment's pairs without a distance are learned from a labelled take
(:func:`learn_marker_set` with ``template=``); until then they are not used.

- :func:`read_marker_set`, :func:`write_marker_set`: the file, round trip;
- :func:`learn_marker_set`: a set from
  labelled trajectories: the rigid pairs are those whose distance varies by
  less than ``rigid_std_m`` (standard deviation) over the take, the expected
  distance their median, the tolerance from their spread;
- :func:`marker_set_from_take`: the same
  from a labelled C3D or TRC file.
"""

from __future__ import annotations

import json
import logging
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse.csgraph import connected_components

from mocap.errors import MocapError
from mocap.files import write_atomic
from mocap.trajectories import Trajectories
from triangulate.marker_sets import MarkerSet

__all__ = ["MarkerSetFileError", "learn_marker_set", "marker_set_from_take", "marker_set_toml",
           "read_marker_set", "write_marker_set"]

log = logging.getLogger(__name__)

_TOP_KEYS = {"name", "description", "tolerance_m", "markers", "segments"}
_MARKER_KEYS = {"name", "description"}
_SEGMENT_KEYS = {"name", "markers", "distances_m"}
DEFAULT_TOLERANCE_M = 0.005


class MarkerSetFileError(MocapError):
    """A marker-set file, or a labelled take to learn one from, that cannot be used."""


# ---------------------------------------------------------------------- reading
def _keys(table: Any, allowed: set[str], required: set[str], where: str, path: Path) -> dict:
    if not isinstance(table, dict):
        raise MarkerSetFileError(f"{path}: {where} must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise MarkerSetFileError(f"{path}: unknown key {unknown[0]!r} in {where}; "
                                 f"expected keys: {sorted(allowed)}")
    missing = sorted(required - set(table))
    if missing:
        raise MarkerSetFileError(f"{path}: {where} lacks the key {missing[0]!r}")
    return table


def _text(value: Any, field: str, path: Path) -> str:
    if not isinstance(value, str) or not value.strip():
        raise MarkerSetFileError(f"{path}: {field} must be a non-empty string, got {value!r}")
    return value.strip()


def _pair(key: str, members: tuple[str, ...], field: str, path: Path) -> tuple[str, str]:
    """The two marker names of a ``"A-B"`` key (names may hold '-': every split is tried)."""
    splits = [(key[:i], key[i + 1:]) for i, c in enumerate(key) if c == "-"]
    fits = [(a, b) for a, b in splits if a in members and b in members and a != b]
    if len(fits) != 1:
        raise MarkerSetFileError(f"{path}: {field} key {key!r} must be two different markers of the "
                                 f"segment joined by '-' (markers: {list(members)})")
    return fits[0]


def read_marker_set(path: str | os.PathLike) -> MarkerSet:
    """Read a marker-set file (TOML).

    Parameters
    ----------
    path : path-like
        The file (format in this module's docstring and docs/conventions.md).

    Returns
    -------
    MarkerSet
        ``labels`` in the file's ``[[markers]]`` order, ``segments`` the
        file's, ``distances_m`` (n, n) float64 metres with the segments'
        distances (NaN elsewhere and where a segment gives none),
        ``tolerance_m`` the file's or 0.005.

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    MarkerSetFileError
        If it is not TOML, a key is unknown or missing, a marker is named
        twice, a segment names a marker not in ``[[markers]]``, a distance is
        not a positive number, or a pair is given two different distances.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"marker-set file not found: {path}")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise MarkerSetFileError(f"{path}: not a TOML marker-set file: {e}") from None
    _keys(doc, _TOP_KEYS, {"name", "markers"}, "the file's top level", path)
    name = _text(doc["name"], "name", path)
    tol = doc.get("tolerance_m", DEFAULT_TOLERANCE_M)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (np.isfinite(tol) and tol > 0):
        raise MarkerSetFileError(f"{path}: tolerance_m must be a positive number (metres), got {tol!r}")
    markers = doc["markers"]
    if not isinstance(markers, list) or len(markers) < 2:
        raise MarkerSetFileError(f"{path}: [[markers]] must list 2 or more markers, got "
                                 f"{len(markers) if isinstance(markers, list) else markers!r}")
    labels: list[str] = []
    for i, m in enumerate(markers):
        _keys(m, _MARKER_KEYS, {"name"}, f"markers[{i}]", path)
        label = _text(m["name"], f"markers[{i}].name", path)
        if label in labels:
            raise MarkerSetFileError(f"{path}: markers[{i}].name {label!r} names a marker twice "
                                     f"(also markers[{labels.index(label)}])")
        labels.append(label)
    index = {lab: i for i, lab in enumerate(labels)}
    d = np.full((len(labels), len(labels)), np.nan)
    segments = []
    raw_segments = doc.get("segments", [])
    if not isinstance(raw_segments, list):
        raise MarkerSetFileError(f"{path}: segments must be an array of tables ([[segments]])")
    for i, seg in enumerate(raw_segments):
        _keys(seg, _SEGMENT_KEYS, {"name", "markers"}, f"segments[{i}]", path)
        seg_name = _text(seg["name"], f"segments[{i}].name", path)
        where = f"segments[{i}] ({seg_name!r})"
        members = seg["markers"]
        if not isinstance(members, list) or len(members) < 2 or not all(isinstance(m, str) for m in members):
            raise MarkerSetFileError(f"{path}: {where}.markers must list 2 or more marker names, "
                                     f"got {members!r}")
        members = tuple(m.strip() for m in members)
        for m in members:
            if m not in index:
                raise MarkerSetFileError(f"{path}: {where}.markers names {m!r}, which is not in "
                                         f"[[markers]]")
        if len(set(members)) != len(members):
            raise MarkerSetFileError(f"{path}: {where}.markers names a marker twice: {list(members)}")
        dist = seg.get("distances_m", {})
        if not isinstance(dist, dict):
            raise MarkerSetFileError(f"{path}: {where}.distances_m must be a table of \"A-B\" = metres")
        for key, value in dist.items():
            a, b = _pair(key, members, f"{where}.distances_m", path)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (np.isfinite(value) and value > 0):
                raise MarkerSetFileError(f"{path}: {where}.distances_m[{key!r}] must be a positive "
                                         f"distance in metres, got {value!r}")
            i_a, i_b = index[a], index[b]
            if np.isfinite(d[i_a, i_b]) and d[i_a, i_b] != value:
                raise MarkerSetFileError(f"{path}: {where}.distances_m gives {a}-{b} {value} m, but it "
                                         f"was given {d[i_a, i_b]} m before")
            d[i_a, i_b] = d[i_b, i_a] = float(value)
        segments.append((seg_name, members))
    return MarkerSet(name, tuple(labels), d, float(tol), segments=tuple(segments))


# ---------------------------------------------------------------------- writing
def _segments_for_file(ms: MarkerSet) -> list[tuple[str, tuple[str, ...]]]:
    """The set's segments, plus whatever covers its distances outside them."""
    if not ms.segments:
        return [(ms.name, ms.labels)]
    segs = list(ms.segments)
    covered = np.zeros(ms.distances_m.shape, dtype=bool)
    index = {lab: i for i, lab in enumerate(ms.labels)}
    for _, members in segs:
        idx = [index[m] for m in members]
        covered[np.ix_(idx, idx)] = True
    i, j = np.nonzero(np.triu(np.isfinite(ms.distances_m) & ~covered, 1))
    segs += [(f"{ms.labels[a]}-{ms.labels[b]}", (ms.labels[a], ms.labels[b])) for a, b in zip(i, j)]
    return segs


def _q(text: str) -> str:
    """``text`` as a TOML basic string."""
    return json.dumps(text, ensure_ascii=False)


def marker_set_toml(ms: MarkerSet) -> str:
    """The text of a marker-set file for ``ms`` (see :func:`write_marker_set`)."""
    lines = [f"name = {_q(ms.name)}", f"tolerance_m = {ms.tolerance_m!r}", ""]
    for lab in ms.labels:
        lines += ["[[markers]]", f"name = {_q(lab)}", ""]
    index = {lab: i for i, lab in enumerate(ms.labels)}
    for seg, members in _segments_for_file(ms):
        names = ", ".join(_q(m) for m in members)
        lines += ["[[segments]]", f"name = {_q(seg)}", f"markers = [{names}]"]
        pairs = [(a, b) for k, a in enumerate(members) for b in members[k + 1:]
                 if np.isfinite(ms.distances_m[index[a], index[b]])]
        if pairs:
            lines.append("[segments.distances_m]")
            lines += [f"{_q(a + '-' + b)} = {float(ms.distances_m[index[a], index[b]])!r}" for a, b in pairs]
        lines.append("")
    return "\n".join(lines)


def write_marker_set(marker_set: MarkerSet, path: str | os.PathLike) -> Path:
    """Write a marker-set file that :func:`read_marker_set` reads back as the same set.

    Parameters
    ----------
    marker_set : MarkerSet
    path : path-like
        The file to write (written whole or not at all).

    Returns
    -------
    pathlib.Path
        ``path``. A set without segments is written as one segment of all
        its markers (named after the set); every finite distance is written.
    """
    if not isinstance(marker_set, MarkerSet):
        raise MarkerSetFileError(f"write_marker_set needs a MarkerSet, got {type(marker_set).__name__}")
    return write_atomic(path, marker_set_toml(marker_set))


# ---------------------------------------------------------------------- learning
def _pair_moments(pos: np.ndarray, min_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median (m), standard deviation (m) and shared frames of every marker pair's distance.

    pos : (F, n, 3) m, NaN = missing. Returns three (n, n) arrays; NaN where
    the pair shares fewer than ``min_frames`` frames and on the diagonal.
    """
    n = pos.shape[1]
    med, std = np.full((n, n), np.nan), np.full((n, n), np.nan)
    count = np.zeros((n, n), dtype=np.int64)
    for i in range(n):  # one marker at a time: no (F, n, n) array
        d = np.linalg.norm(pos[:, i:i + 1] - pos, axis=2)  # (F, n)
        cnt = np.isfinite(d).sum(axis=0)
        count[i] = cnt
        ok = cnt >= max(min_frames, 2)
        ok[i] = False
        if ok.any():
            med[i, ok] = np.nanmedian(d[:, ok], axis=0)
            std[i, ok] = np.nanstd(d[:, ok], axis=0)
    return med, std, count


def learn_marker_set(trajectories: Trajectories, name: str = "markers", *, template: MarkerSet | None = None,
                     frames: slice | np.ndarray | None = None, rigid_std_m: float = 0.003,
                     min_frames: int = 10, min_tolerance_m: float = 0.003) -> MarkerSet:
    """A marker set learned from labelled trajectories.

    Parameters
    ----------
    trajectories : Trajectories
        Labelled markers (a static trial, a labelled C3D or TRC take);
        filled samples are not used.
    name : str
        The set's name (a template's name wins).
    template : MarkerSet, optional
        A set read from a file: its labels, segments and distances are kept
        and only the missing distances of its segments' pairs are learned
        (those whose standard deviation is under ``rigid_std_m``). Without
        one, every label of the take is a marker, every pair whose distance
        varies by less than ``rigid_std_m`` is rigid and the segments are the
        groups of markers joined by rigid pairs.
    frames : slice or (k,) int array, optional
        Rows of the trajectories to learn from (e.g. ``slice(0, 100)``, the
        first 100 frames); default all.
    rigid_std_m : float
        Largest standard deviation, metres, of a rigid pair's distance.
    min_frames : int
        Least frames a pair must be seen together to be learned.
    min_tolerance_m : float
        Least tolerance, metres.

    Returns
    -------
    MarkerSet
        Distances the medians of the rigid pairs (NaN for the others);
        ``tolerance_m`` twice the 90th percentile of their standard
        deviations, at least ``min_tolerance_m``.

    Raises
    ------
    MarkerSetFileError
        If a template's marker is not in the trajectories, fewer than two
        markers are seen, or no pair is rigid.
    """
    if not isinstance(trajectories, Trajectories):
        raise MarkerSetFileError(f"learn_marker_set needs Trajectories, got {type(trajectories).__name__}")
    if not (np.isfinite(rigid_std_m) and rigid_std_m > 0):
        raise MarkerSetFileError(f"rigid_std_m must be positive (metres), got {rigid_std_m!r}")
    src = trajectories.source or "the trajectories"
    pos = np.array(trajectories.positions)
    pos[trajectories.filled] = np.nan
    if frames is not None:
        pos = pos[frames]
    if template is not None:
        missing = [lab for lab in template.labels if lab not in trajectories.labels]
        if missing:
            raise MarkerSetFileError(f"{src} lacks the marker set {template.name!r}'s markers {missing}")
        labels = template.labels
    else:
        seen = np.isfinite(pos[..., 0]).sum(axis=0) >= max(min_frames, 2)
        labels = tuple(lab for lab, s in zip(trajectories.labels, seen) if s)
        if not seen.all():
            log.warning("%s: markers seen in fewer than %d frames left out of the set: %s", src,
                        min_frames, [lab for lab, s in zip(trajectories.labels, seen) if not s])
    if len(labels) < 2:
        raise MarkerSetFileError(f"{src}: a marker set needs 2 or more markers seen in {min_frames} "
                                 f"frames or more, got {list(labels)}")
    idx = [trajectories.labels.index(lab) for lab in labels]
    med, std, _ = _pair_moments(pos[:, idx], min_frames)
    rigid = np.nan_to_num(std, nan=np.inf) < rigid_std_m
    if template is not None:
        d = np.array(template.distances_m)
        np.fill_diagonal(d, np.nan)
        within = np.zeros_like(rigid)
        index = {lab: i for i, lab in enumerate(labels)}
        for _, members in template.segments:
            k = [index[m] for m in members]
            within[np.ix_(k, k)] = True
        np.fill_diagonal(within, False)
        learn = within & np.isnan(d)
        loose = learn & ~rigid
        if loose.any():
            i, j = np.nonzero(np.triu(loose))
            log.warning("%s: %d pairs of the segments vary by %g m or more and stay without a "
                        "distance, e.g. %s-%s", src, len(i), rigid_std_m, labels[i[0]], labels[j[0]])
        learn &= rigid
        d[learn] = med[learn]
        segments, set_name = template.segments, template.name
    else:
        learn = rigid
        d = np.where(rigid, med, np.nan)
        n_seg, comp = connected_components(rigid, directed=False)
        segments = []
        for k in range(n_seg):
            members = tuple(lab for lab, c in zip(labels, comp) if c == k)
            if len(members) >= 2:
                segments.append((f"segment{len(segments) + 1}", members))
        segments, set_name = tuple(segments), name
    np.fill_diagonal(d, 0.0)
    if not (np.isfinite(d) & ~np.eye(len(labels), dtype=bool)).any():
        raise MarkerSetFileError(f"{src}: no pair of markers keeps its distance within {rigid_std_m} m "
                                 f"(standard deviation): nothing to label a take by")
    tol = template.tolerance_m if template is not None and not learn.any() else \
        max(float(min_tolerance_m), 2.0 * float(np.percentile(std[learn], 90)))
    log.info("%s: marker set %r of %d markers, %d rigid pairs in %d segments, tolerance %.4f m", src,
             set_name, len(labels), int(np.triu(np.isfinite(d), 1).sum()), len(segments), tol)
    return MarkerSet(set_name, labels, d, tol, segments=segments)


def marker_set_from_take(path: str | os.PathLike, name: str | None = None, **kwargs) -> MarkerSet:
    """:func:`learn_marker_set` of a labelled C3D or TRC file (``name`` default: the file's stem).

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    MarkerSetFileError
        If the file is neither ``.c3d`` nor ``.trc``, or as :func:`learn_marker_set`.
    """
    from mocap.motion_files import read_c3d, read_trc

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".c3d", ".trc"):
        raise MarkerSetFileError(f"{path}: a labelled take must be a .c3d or .trc file")
    tr = read_c3d(path) if suffix == ".c3d" else read_trc(path)
    return learn_marker_set(tr, name if name is not None else path.stem, **kwargs)
