"""What a centre estimator returns, and the registry of estimators.

Every estimator is a function ``estimate(blobs: Blobs, **options) -> Centres``,
vectorised over the blobs of one image. It is registered under its name with
:func:`register`; ``detect.ESTIMATORS`` lists the names.

Whatever an estimator computes, what it returns is passed through :func:`confine`:
a centre lies inside its blob's bounding box grown by half a pixel (the blob's
pixel squares), or is NaN with a NaN ``sigma``. The one exception is a blob that
the estimator flags as occluded (``two_hypothesis``): its two hypotheses are
where the whole marker's centre would be, which lies outside the visible part
when more than half is hidden (by up to the marker's radius; on the simulator's
taped bar up to 2.1 px outside blobs of 1 to 6 px), so only NaN centres get a
NaN ``sigma`` there; ``two_hypothesis`` itself keeps them within its fitted
circle's radius of the box.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from detect.errors import DetectionInputError

__all__ = ["ESTIMATORS", "PIXEL_MARGIN_PX", "Centres", "confine", "get_estimator", "register"]

PIXEL_MARGIN_PX = 0.5
"""How far outside the bounding box of its pixel centres a blob's centre may lie, px: the
pixels' own half width."""

_REGISTRY: dict[str, Callable] = {}
ESTIMATORS: list[str] = []
"""Names of the registered centre estimators, in registration order."""


@dataclass(frozen=True, eq=False)
class Centres:
    """Centres of ``n`` blobs, pixel coordinates ``(x, y)`` = (column, row).

    Attributes
    ----------
    x, y : (n,) float64
        The estimate, px; NaN where the estimator failed.
    sigma : (n,) float64
        The estimator's own 1-sigma uncertainty of each coordinate, px (from a
        fit's covariance or a noise model); NaN where it has none.
    occluded : (n,) bool
        Judged partly hidden (only estimators that judge it set it).
    x_alt, y_alt : (n,) float64
        The other hypothesis of an occluded blob, px; NaN otherwise.
    """

    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    occluded: np.ndarray
    x_alt: np.ndarray
    y_alt: np.ndarray

    @classmethod
    def simple(cls, x: np.ndarray, y: np.ndarray, sigma: np.ndarray | None = None) -> "Centres":
        """Centres of an estimator that does not judge occlusion."""
        n = len(x)
        nan = np.full(n, np.nan)
        return cls(x=np.asarray(x, np.float64), y=np.asarray(y, np.float64),
                   sigma=nan.copy() if sigma is None else np.asarray(sigma, np.float64),
                   occluded=np.zeros(n, bool), x_alt=nan.copy(), y_alt=nan.copy())

    @classmethod
    def empty(cls) -> "Centres":
        """No blobs."""
        return cls.simple(np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.x)


def confine(centres: Centres, blobs) -> Centres:
    """Centres inside their blobs, or NaN (see the module's notes).

    Parameters
    ----------
    centres : Centres
        ``n`` centres.
    blobs : Blobs
        Their blobs (``bbox`` (n, 4) and ``area`` (n,) are used).

    Returns
    -------
    Centres
        ``x, y`` and ``sigma`` NaN where ``x`` or ``y`` is NaN or, for a blob
        not flagged occluded, the centre lies outside the blob's bounding box
        grown by :data:`PIXEL_MARGIN_PX`; ``x_alt, y_alt`` NaN where ``x_alt``
        or ``y_alt`` is.
    """
    n = len(centres)
    if n == 0 or n != len(blobs.area):
        return centres
    box = np.asarray(blobs.bbox, np.float64)
    margin = np.where(centres.occluded, np.inf, PIXEL_MARGIN_PX)

    def inside(x, y):
        with np.errstate(invalid="ignore"):
            return (np.isfinite(x) & np.isfinite(y)
                    & (x >= box[:, 0] - margin) & (x <= box[:, 2] + margin)
                    & (y >= box[:, 1] - margin) & (y <= box[:, 3] + margin))

    ok = inside(centres.x, centres.y)
    alt = inside(centres.x_alt, centres.y_alt)
    if ok.all() and (alt | np.isnan(centres.x_alt)).all():
        return centres
    nan = np.where(ok, 0.0, np.nan)
    alt_nan = np.where(alt, 0.0, np.nan)
    return replace(centres, x=centres.x + nan, y=centres.y + nan, sigma=centres.sigma + nan,
                   x_alt=centres.x_alt + alt_nan, y_alt=centres.y_alt + alt_nan)


def register(name: str) -> Callable[[Callable], Callable]:
    """Decorator: register a centre estimator under ``name``.

    The function registered (and returned) is the estimator with its result
    passed through :func:`confine` and its ``sigma`` widened by the illumination
    gradient's share (:func:`detect.take_noise.with_image_terms`; ``illumination=``, a
    camera's :class:`detect.take_noise.Illumination`, replaces the image's own fit).
    """

    def wrap(fn: Callable) -> Callable:
        if name in _REGISTRY:
            raise DetectionInputError(f"estimator {name!r} is already registered")

        @functools.wraps(fn)
        def confined(blobs, illumination=None, **options) -> Centres:
            from detect.take_noise import with_image_terms  # the light's gradient (its notes)

            return with_image_terms(confine(fn(blobs, **options), blobs), blobs, illumination)

        _REGISTRY[name] = confined
        ESTIMATORS.append(name)
        return confined

    return wrap


def get_estimator(name: str) -> Callable:
    """The estimator registered as ``name``.

    Raises
    ------
    ValueError
        Naming the known estimators.
    """
    from detect.errors import DetectionInputError

    try:
        return _REGISTRY[name]
    except KeyError:
        raise DetectionInputError(
            f"unknown estimator {name!r}; choose one of {ESTIMATORS}") from None
