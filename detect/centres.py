"""What a centre estimator returns, and the registry of estimators.

Every estimator is a function ``estimate(blobs: Blobs, **options) -> Centres``,
vectorised over the blobs of one image. It is registered under its name with
:func:`register`; ``detect.ESTIMATORS`` lists the names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from detect.errors import DetectionInputError

__all__ = ["ESTIMATORS", "Centres", "get_estimator", "register"]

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


def register(name: str) -> Callable[[Callable], Callable]:
    """Decorator: register a centre estimator under ``name``."""

    def wrap(fn: Callable) -> Callable:
        if name in _REGISTRY:
            raise DetectionInputError(f"estimator {name!r} is already registered")
        _REGISTRY[name] = fn
        ESTIMATORS.append(name)
        return fn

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
