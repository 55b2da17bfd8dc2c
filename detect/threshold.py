"""Thresholds that separate marker pixels from the background.

- ``fixed``: a value given by the user (DN);
- ``iterative``: the study's iterative threshold (Ridler and Calvard's
  "isodata", as in Jain, Kasturi and Schunck): start at the mean intensity,
  split the pixels at T, set T to the mean of the two groups' means, repeat
  until T stops changing. On a noisy background with few marker pixels the
  mean is itself a fixed point of that rule, and the iteration settles inside
  the background's noise (thousands of "blobs"). When it ends with more than
  1% of the pixels above T it starts again from halfway between the mean and
  the maximum, which converges to the fixed point between background and
  markers; ``Threshold.restarted`` says so;
- ``otsu``: Otsu's threshold (maximum between-class variance);
- ``noise`` (the default): a level per tile of the image, its local
  background plus a multiple of its noise set by the false alarms wanted per
  frame (:mod:`detect.noise_threshold`). Unlike the two global thresholds it
  finds (nearly) nothing on a frame with no marker, and a bright reflection
  raises it only around itself.

The iterative and Otsu thresholds are exact (every pixel counts). Otsu works on the histogram; the
iterative threshold of an 8-bit image needs no histogram of the whole image:
the pixels above each level it visits are counted and summed in one pass
(the compiled kernel :mod:`detect._scan`, or OpenCV without it), and once
those are few (among the markers) the histogram of just them answers the
remaining steps.
"""

from __future__ import annotations

import numpy as np

from detect.errors import DetectionInputError
from detect.level import Threshold, check_image

try:  # the compiled whole-image passes; the OpenCV / numpy ones stand in without them
    from detect import _scan
except ImportError:  # pragma: no cover - exercised by forcing the fallback in the tests
    _scan = None

__all__ = ["DEFAULT_THRESHOLD", "THRESHOLDS", "Threshold", "check_image", "compute_threshold",
           "histogram"]

THRESHOLDS = ("fixed", "iterative", "otsu", "noise")
DEFAULT_THRESHOLD = "noise"
"""The method of :func:`compute_threshold`, :func:`detect.detect_markers`,
:func:`detect.detect_blobs` and :mod:`detect.batch` when none is given."""
_MAX_MARKER_FRACTION = 0.01  # markers never cover 1% of a motion-capture image


def histogram(image: np.ndarray) -> np.ndarray:
    """Exact histogram of a uint8 or uint16 image: (2**bits,) int64 counts."""
    import cv2

    n_bins = 256 if image.dtype == np.uint8 else 65536
    if image.dtype == np.uint8:
        h = cv2.calcHist([image], [0], None, [256], [0, 256]).ravel()
        return h.astype(np.int64)
    return np.bincount(image.ravel(), minlength=n_bins)


class _HistogramTail:
    """Counts and sums of the pixels above a level, from the exact histogram."""

    def __init__(self, hist: np.ndarray) -> None:
        levels = np.arange(len(hist), dtype=np.float64)
        self.c = np.cumsum(hist, dtype=np.float64)
        self.s = np.cumsum(hist * levels)
        self.n, self.total = float(self.c[-1]), float(self.s[-1])
        self.top = float(np.flatnonzero(hist)[-1]) if self.n else 0.0

    def above(self, k: int) -> tuple[float, float]:
        k = min(max(k, -1), len(self.c) - 1)
        if k < 0:
            return self.n, self.total
        return self.n - self.c[k], self.total - self.s[k]


class _ImageTail:
    """The same for a uint8 image without its histogram: sums above each level visited.

    Each level visited costs one pass over the image (the compiled kernel's
    ``tail_stats``: count, sum and, while they are at most 2% of the pixels,
    the histogram of the pixels above it; OpenCV without it). Once such a
    histogram is taken every higher level is answered from it: the
    iteration's later steps, among the markers, cost almost nothing. An
    iteration that comes down from above (the restart) moves towards its
    fixed point in shrinking steps, so a level below the histogram's is
    taken as far again below it, and the next steps are answered from
    that histogram too; the last level's answer is kept for a repeated call.
    """

    def __init__(self, image: np.ndarray) -> None:
        import cv2

        self.image = image = np.ascontiguousarray(image)
        self.n = float(image.size)
        self.total = float(cv2.sumElems(image)[0])
        self.level: int | None = None
        self.values: np.ndarray | None = None
        self.tail: _HistogramTail | None = None
        self.points: tuple | None = None
        self._top: float | None = None
        self._last: tuple[int, tuple[float, float]] | None = None

    @property
    def top(self) -> float:
        """The image's largest value."""
        if self._top is None:
            import cv2

            self._top = float(cv2.minMaxLoc(self.image)[1])
        return self._top

    def above(self, k: int) -> tuple[float, float]:
        if k < 0:
            return self.n, self.total
        if k >= 255:
            return 0.0, 0.0
        if self.level is not None and k >= self.level:
            if self.tail is not None:
                return self.tail.above(k)
            v = self.values[self.values > k]
            return float(len(v)), float(v.sum())
        if self._last is not None and self._last[0] == k:
            return self._last[1]
        out = self._above_compiled(k) if _scan is not None else self._above_opencv(k)
        self._last = (k, out)
        return out

    def _above_compiled(self, k: int) -> tuple[float, float]:
        cap = int(0.02 * self.n)
        if self.level is not None and 2 * k - self.level < k:   # coming down: a step further too
            if self._tail_at(max(2 * k - self.level, 0), cap):
                return self.tail.above(k)
        n_hi, s_hi = self._tail_at(k, cap, always=True)
        return float(n_hi), float(s_hi)

    def _tail_at(self, k: int, cap: int, always: bool = False):
        """One pass at level ``k``: keeps its histogram when it has one; (count, sum) or None."""
        h, w = self.image.shape
        n_hi, s_hi, top, hist = _scan.tail_stats(self.image, h, w, k, cap)
        self._top = float(top)
        if hist is not None:
            self.tail, self.level = _HistogramTail(np.frombuffer(hist, np.int64)), k
        elif not always:
            return None
        return n_hi, s_hi

    def prepare(self, level: int) -> None:
        """Take the histogram above ``level`` now if it is small enough (a hint: saves passes)."""
        if _scan is not None and self.level is None and 0 <= level < 255:
            self._tail_at(level, int(0.02 * self.n))

    def _above_opencv(self, k: int) -> tuple[float, float]:
        import cv2

        kept = cv2.threshold(self.image, k, 0, cv2.THRESH_TOZERO)[1]
        n_hi = float(cv2.countNonZero(kept))
        s_hi = float(cv2.sumElems(kept)[0])
        if self.values is None and n_hi <= 0.02 * self.n:
            pts = cv2.findNonZero(kept)
            pts = np.zeros((0, 2), np.int32) if pts is None else pts.reshape(-1, 2)
            self.values = kept[pts[:, 1], pts[:, 0]].astype(np.float64)
            self.level = k
            self.points = (pts[:, 0].astype(np.int64), pts[:, 1].astype(np.int64))
        return n_hi, s_hi


def _iterative(tail, tol: float = 0.5, max_iter: int = 100,
               start: float | None = None) -> tuple[float, int]:
    """Ridler-Calvard fixed point from ``start`` (default the mean): (value, iterations)."""
    n, total = tail.n, tail.total
    t = total / n if start is None else start
    for it in range(1, max_iter + 1):
        k = int(np.floor(t))  # pixels <= k are "below"
        n_hi, s_hi = tail.above(k)
        n_lo, s_lo = n - n_hi, total - s_hi
        if n_lo == 0 or n_hi == 0:
            return t, it
        new = 0.5 * (s_lo / n_lo + s_hi / n_hi)
        if abs(new - t) < tol:
            return new, it
        t = new
    return t, max_iter


def _iterative_threshold(tail) -> Threshold:
    value, it = _iterative(tail)
    restarted = False
    if tail.above(int(np.floor(value)))[0] > _MAX_MARKER_FRACTION * tail.n:
        start = 0.5 * (tail.total / tail.n + tail.top)
        if hasattr(tail, "prepare"):
            # from above, the iteration comes down towards the fixed point between the
            # background and the markers: one histogram a third of the way up from the
            # background's fixed point answers most of its steps (a hint; same result)
            tail.prepare(int(np.floor(value + (start - value) / 3)))
        value, it2 = _iterative(tail, start=start)
        it, restarted = it + it2, True
    points = getattr(tail, "points", None)
    bright = None if points is None else (*points, tail.level)
    return Threshold(float(value), "iterative", it, restarted, bright)


def _otsu(hist: np.ndarray) -> float:
    levels = np.arange(len(hist), dtype=np.float64)
    w0 = np.cumsum(hist, dtype=np.float64)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * levels)
    mt = m0[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        between = (mt * w0 / w0[-1] - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    return float(np.argmax(between))  # pixels > k are foreground


def compute_threshold(image: np.ndarray, threshold: str | float = DEFAULT_THRESHOLD,
                      **options) -> Threshold:
    """Choose the marker threshold of an image.

    Parameters
    ----------
    image : (H, W) uint8 or uint16
    threshold : {"noise", "iterative", "otsu"} or float
        A method (default ``"noise"``), or a fixed value in DN: ``0 <= value <``
        the dtype's largest value (255 or 65,535; at or above it no pixel could
        be bright).
    **options
        For ``"noise"``: the options of
        :func:`detect.noise_threshold.noise_threshold` (``tile_px``,
        ``false_alarms``, ``min_contrast_dn``, ``bit_depth``).

    Returns
    -------
    Threshold

    Raises
    ------
    DetectionInputError
        For an unknown method, options it does not take, or a fixed value
        that is not finite or out of range (naming the valid range).

    Examples
    --------
    >>> img = np.zeros((20, 20), np.uint8); img[5:8, 5:8] = 200
    >>> compute_threshold(img, "iterative").value
    100.0
    """
    check_image(image)
    if isinstance(threshold, str):
        if threshold == "fixed":
            raise DetectionInputError("threshold='fixed' needs a value: pass the number itself")
        if threshold not in THRESHOLDS:
            raise DetectionInputError(
                f"threshold must be a number or one of {THRESHOLDS[1:]}, got {threshold!r}")
        if threshold == "noise":
            from detect.noise_threshold import noise_threshold

            try:
                return noise_threshold(image, **options)
            except TypeError as err:
                raise DetectionInputError(f"threshold='noise': {err}") from None
        if options:
            raise DetectionInputError(
                f"threshold={threshold!r} takes no options, got {sorted(options)}")
        if threshold == "iterative":
            tail = _ImageTail(image) if image.dtype == np.uint8 else _HistogramTail(histogram(image))
            return _iterative_threshold(tail)
        return Threshold(_otsu(histogram(image)), "otsu")
    if options:
        raise DetectionInputError(f"a fixed threshold takes no options, got {sorted(options)}")
    try:
        value = float(threshold)
    except (TypeError, ValueError):
        raise DetectionInputError(f"threshold must be a number or a method name, got {threshold!r}") from None
    top = int(np.iinfo(image.dtype).max)
    if not np.isfinite(value):
        raise DetectionInputError(f"threshold must be finite, got {value}")
    if not 0 <= value < top:
        raise DetectionInputError(
            f"a fixed threshold of a {image.dtype} image must be in [0, {top}) DN "
            f"(pixels strictly above it are marker pixels), got {value:g}")
    return Threshold(value, "fixed")
