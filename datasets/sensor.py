"""The sensor: electrons in, digital numbers out (shot noise, read noise, gain, bits).

A pixel that collects ``S`` signal electrons on top of ``B`` background
electrons reads::

    DN = clip(round(black + gain * (Poisson(S + B) + Normal(0, read_noise))), 0, 2**bits - 1)

The marker regions get exactly that, pixel by pixel. The uniform background
away from the markers follows the same law, but is drawn once per sensor
setting into a bank twice the size of a frame, and each frame copies a window
of it at a random offset: every pixel's distribution is exact, at the cost of
background noise being shared, shifted, between frames. ``exact_background``
draws it afresh for every frame instead (about 100 ms a frame).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from datasets.errors import SceneError

__all__ = ["Sensor"]

_BANK_CACHE: dict[tuple, np.ndarray] = {}


@dataclass(frozen=True)
class Sensor:
    """Sensor and exposure settings.

    Parameters
    ----------
    bit_depth : int
        8, 10, 12 or 16 bits; 8-bit images are ``uint8``, others ``uint16``.
    full_well_e : float
        Electrons at which the output reaches full scale (sets the gain).
    read_noise_e : float
        Read noise, electrons RMS.
    background_e : float
        Mean background (dark current and ambient light) per pixel, electrons.
    black_level_dn : float
        Offset added to every pixel, DN.
    marker_peak_e : float
        Electrons collected at the centre of a marker's image, seen head-on,
        at ``reference_distance_m``, before blur. Falls with distance squared
        (the LED ring lights the marker with an irradiance falling as ``1/d^2``).
    reference_distance_m : float
        Distance at which a marker's peak is ``marker_peak_e``, metres.
    exact_background : bool
        Draw the background noise afresh for every frame (slow) instead of
        from the shared bank.
    """

    bit_depth: int = 8
    full_well_e: float = 10_000.0
    read_noise_e: float = 8.0
    background_e: float = 10.0
    black_level_dn: float = 4.0
    marker_peak_e: float = 8_000.0
    reference_distance_m: float = 4.0
    exact_background: bool = False

    def __post_init__(self) -> None:
        if self.bit_depth not in (8, 10, 12, 16):
            raise SceneError(f"Sensor.bit_depth must be 8, 10, 12 or 16, got {self.bit_depth}")
        for name in ("full_well_e", "marker_peak_e", "reference_distance_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise SceneError(f"Sensor.{name} must be positive, got {v}")
        for name in ("read_noise_e", "background_e", "black_level_dn"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise SceneError(f"Sensor.{name} must be non-negative, got {v}")

    @property
    def max_dn(self) -> int:
        """Full-scale digital number, ``2**bit_depth - 1``."""
        return 2**self.bit_depth - 1

    @property
    def dtype(self) -> type:
        """Image dtype: ``np.uint8`` for 8 bits, else ``np.uint16``."""
        return np.uint8 if self.bit_depth == 8 else np.uint16

    @property
    def gain_dn_per_e(self) -> float:
        """Conversion gain, DN per electron (full well maps to full scale above black)."""
        return (self.max_dn - self.black_level_dn) / self.full_well_e

    def peak_e_at(self, distance_m: np.ndarray) -> np.ndarray:
        """Head-on peak signal of a marker at ``distance_m`` (array, metres), electrons."""
        return self.marker_peak_e * (self.reference_distance_m / np.asarray(distance_m)) ** 2

    def to_dict(self) -> dict:
        """Parameters as a JSON-serialisable dict."""
        return asdict(self)

    # ------------------------------------------------------------------ noise
    def digitise(self, electrons: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Read out pixels with the given expected signal.

        Parameters
        ----------
        electrons : (...) float
            Expected signal electrons per pixel, on top of ``background_e``.
        rng : numpy.random.Generator

        Returns
        -------
        (...) uint8 or uint16, DN.
        """
        lam = np.asarray(electrons, dtype=np.float64) + self.background_e
        e = rng.poisson(lam).astype(np.float64)
        if self.read_noise_e > 0:
            e += self.read_noise_e * rng.standard_normal(lam.shape)
        dn = np.rint(self.black_level_dn + self.gain_dn_per_e * e)
        return np.clip(dn, 0, self.max_dn).astype(self.dtype)

    def expected_dn(self, electrons: np.ndarray) -> np.ndarray:
        """Noise-free, unquantised, unclipped DN of the given signal electrons."""
        return self.black_level_dn + self.gain_dn_per_e * (np.asarray(electrons) + self.background_e)

    def background(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """A frame of background only: (height, width) uint8/uint16."""
        if self.exact_background:
            return self.digitise(np.zeros(shape), rng)
        n = shape[0] * shape[1]
        bank = self._bank(n)
        start = int(rng.integers(0, len(bank) - n + 1))
        return bank[start:start + n].reshape(shape).copy()

    def _bank(self, n_pixels: int) -> np.ndarray:
        key = (self.bit_depth, self.full_well_e, self.read_noise_e, self.background_e,
               self.black_level_dn)
        bank = _BANK_CACHE.get(key)
        if bank is None or len(bank) < 2 * n_pixels:
            size = max(2 * n_pixels, 2 * 1280 * 1024)
            seed = np.random.SeedSequence([int(round(v * 1000)) for v in key] + [size])
            bank = self.digitise(np.zeros(size), np.random.default_rng(seed))
            _BANK_CACHE[key] = bank
        return bank
