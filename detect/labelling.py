"""Labelling: the pixels above a threshold grouped into connected components.

Labelling works on the sparse set of pixels above the threshold, as a graph:
each bright pixel is joined to its bright neighbours (found by binary search
in the sorted pixel indices) and the graph's connected components are the
blobs. That costs time in proportion to the bright pixels, not the image, and
has no loop over pixels. Three neighbourhoods:

- 4: left, right, up, down;
- 8: the 4 and the diagonals;
- 6: the study's left-skewed neighbourhood: a pixel joins its left, upper and
  upper-left neighbours (and so, by symmetry, right, lower and lower-right),
  not the upper-right.

With the compiled kernel :mod:`detect._scan` (built at install; C), the
same labelling is done in one pass over the image: the runs of bright pixels
of each row, skipped to eight dark pixels at a time, joined to the runs of
the row above by union-find. Without it the numpy graph above does the work
(same result, about three times slower).

OpenCV's ``connectedComponents`` (4, 8) and ``scipy.ndimage.label`` (4, 6, 8)
give the same blobs and can be chosen with ``labeller``.

A threshold with a level per tile (the ``noise`` method) is labelled in the same
pass, each pixel compared with its tile's level. The compiled kernel is passed in
(``kernel``) by :mod:`detect.regions`, whose ``_scan`` switches it off for all of
detection at once.
"""

from __future__ import annotations

import cv2
import numpy as np

from detect.errors import DetectionInputError
from detect.threshold import Threshold

__all__ = ["CONNECTIVITY", "LABELLERS", "label_bright_pixels", "map_args", "ranges"]

CONNECTIVITY = (4, 6, 8)
LABELLERS = ("sparse", "opencv", "scipy")
_SCIPY_STRUCTURE = {
    4: np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], bool),
    6: np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], bool),  # left-skewed, made symmetric
    8: np.ones((3, 3), bool),
}


def ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(starts[i], starts[i] + lengths[i])``, vectorised."""
    total = int(lengths.sum())
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return offsets + np.arange(total)


def label_bright_pixels(image: np.ndarray, value: float | Threshold, connectivity: int = 8,
                        labeller: str = "sparse", bright: tuple | None = None,
                        kernel=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Find and label the pixels above a threshold.

    Parameters
    ----------
    image : (H, W) uint8 or uint16
    value : float or Threshold
        Pixels strictly above it are bright, DN; a :class:`Threshold` with a
        level per tile (``levels``) compares each pixel with its tile's.
    connectivity : {4, 6, 8}
    labeller : {"sparse", "opencv", "scipy"}
    bright : (x, y, level), optional
        Pixels above ``level`` already found in row-major order (by the
        iterative threshold); used by the sparse labeller when ``level <= value``.
    kernel : module, optional
        The compiled kernel :mod:`detect._scan` for the sparse labeller (None:
        the numpy graph).

    Returns
    -------
    x, y : (P,) int
        Bright pixels, in row-major order.
    labels : (P,) int
        Component of each, 0 .. n-1 numbered in order of first pixel.
    """
    if connectivity not in CONNECTIVITY:
        raise DetectionInputError(f"connectivity must be one of {CONNECTIVITY}, got {connectivity}")
    if labeller not in LABELLERS:
        raise DetectionInputError(f"labeller must be one of {LABELLERS}, got {labeller!r}")
    h, w = image.shape
    top = np.iinfo(image.dtype).max
    level_map = value if isinstance(value, Threshold) and value.levels is not None else None
    if isinstance(value, Threshold):
        value = value.value
    empty = np.zeros(0, np.int64)
    if level_map is not None:
        if labeller == "sparse" and kernel is not None:
            return _label_compiled(kernel, image, 0, connectivity, level_map)
        mask = (image > level_map.pixel_levels(image.shape)).view(np.uint8)
        bright = None
    elif value >= top:
        return empty, empty, empty
    level = int(np.floor(value)) if value >= 0 else -1
    if level_map is None and labeller == "sparse" and kernel is not None and level >= 0:
        return _label_compiled(kernel, image, level, connectivity)
    if level_map is None and labeller == "sparse" and bright is not None and 0 <= bright[2] <= level:
        bx, by = bright[0], bright[1]
        keep = image[by, bx] > level
        x, y = bx[keep], by[keep]
    else:
        if level_map is not None:
            pass
        elif level < 0:
            mask = np.ones_like(image, dtype=np.uint8)
        else:
            mask = (image > level).view(np.uint8) if image.dtype != np.uint8 else \
                cv2.threshold(image, level, 1, cv2.THRESH_BINARY)[1]
        pts = cv2.findNonZero(mask)
        pts = np.zeros((0, 2), np.int64) if pts is None else pts.reshape(-1, 2)  # (N,[1,]2)
        x = pts[:, 0].astype(np.int64)
        y = pts[:, 1].astype(np.int64)
    if len(x) == 0:
        return empty, empty, empty
    if labeller == "opencv":
        if connectivity == 6:
            raise DetectionInputError("OpenCV labels 4- or 8-connected regions only; "
                                      "use labeller='sparse' or 'scipy' for 6")
        _, lab = cv2.connectedComponents(mask, connectivity=connectivity, ltype=cv2.CV_32S)
        return x, y, _renumber(lab[y, x] - 1)
    if labeller == "scipy":
        from scipy import ndimage

        lab, _ = ndimage.label(mask.astype(bool), structure=_SCIPY_STRUCTURE[connectivity])
        return x, y, _renumber(lab[y, x] - 1)
    flat = y * w + x  # sorted: findNonZero scans row by row
    # Runs: maximal horizontal stretches of bright pixels. Pixels of a run are
    # joined already; only runs in consecutive rows need linking.
    new_run = np.ones(len(flat), bool)
    new_run[1:] = flat[1:] != flat[:-1] + 1
    new_run[1:] |= x[1:] == 0  # a run never wraps to the next row
    run = np.cumsum(new_run) - 1
    # Links to the row below: the candidates (x-1, x, x+1 of row y+1) are three
    # consecutive flat indices, so one binary search finds where they would sit
    # and the next three entries are checked.
    n = len(flat)
    j0 = np.searchsorted(flat, flat + (w - 1))
    lo = {4: 0, 6: 0, 8: -1}[connectivity]
    hi = {4: 0, 6: 1, 8: 1}[connectivity]
    ra, rb = [], []
    for d in range(3):
        j = np.minimum(j0 + d, n - 1)
        dx = x[j] - x
        link = (y[j] == y + 1) & (dx >= lo) & (dx <= hi)
        src = np.flatnonzero(link)
        ra.append(run[src])
        rb.append(run[j[src]])
    n_runs = int(run[-1]) + 1
    root = _components(n_runs, np.concatenate(ra), np.concatenate(rb))
    # Roots are each component's first run, so ranking the roots numbers the
    # components in order of their first pixel, with no sort.
    is_root = np.zeros(n_runs, bool)
    is_root[root] = True
    rank = np.cumsum(is_root) - 1
    return x, y, rank[root[run]]


def map_args(threshold: Threshold | None) -> tuple:
    """The level-map arguments of the compiled labelling for a threshold (none for one level)."""
    if threshold is None or threshold.levels is None:
        return ()
    return (np.ascontiguousarray(threshold.levels, np.int64), int(threshold.tile_px))


def _label_compiled(kernel, image: np.ndarray, level: int, connectivity: int,
                    threshold: Threshold | None = None):
    """The sparse labelling by the compiled kernel: runs and their components in one pass."""
    image = np.ascontiguousarray(image)
    h, w = image.shape
    runs = np.frombuffer(kernel.runs(image, h, w, image.itemsize, level, connectivity,
                                    *map_args(threshold)),
                         np.int32).reshape(-1, 4).astype(np.int64)
    lengths = runs[:, 2] - runs[:, 1]
    x = ranges(runs[:, 1], lengths)
    return x, np.repeat(runs[:, 0], lengths), np.repeat(runs[:, 3], lengths)


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of a graph of ``n`` nodes and edges ``a[k] - b[k]``.

    Hook-and-compress (Shiloach-Vishkin style), vectorised over edges: every
    edge hooks the larger of its two roots under the smaller, then pointer
    jumping flattens the trees; rounds repeat until no edge joins two trees.
    Returns each node's root (the smallest node of its component).
    """
    lab = np.arange(n)
    while len(a):
        la, lb = lab[a], lab[b]
        diff = la != lb
        if not diff.any():
            break
        a, b, la, lb = a[diff], b[diff], la[diff], lb[diff]
        lo = np.minimum(la, lb)
        np.minimum.at(lab, np.maximum(la, lb), lo)
        while True:
            nxt = lab[lab]
            if np.array_equal(nxt, lab):
                break
            lab = nxt
    return lab


def _renumber(lab: np.ndarray) -> np.ndarray:
    """Relabel components 0..n-1 in order of their first pixel."""
    uniq, first = np.unique(lab, return_index=True)
    rank = np.empty(len(uniq), np.int64)
    rank[np.argsort(first)] = np.arange(len(uniq))
    return rank[np.searchsorted(uniq, lab)]
