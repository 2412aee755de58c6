"""A finite focal spot as a weighted sum of point sources.

The spot is given as its size seen from the detector (the anode's emitting
area projected along the central ray), along the detector's u and v axes.
It is sampled by an ``n x n`` product rule: for a ``uniform`` spot the
midpoints of ``n`` equal strips of its width (weights ``1/n``), for a
``gaussian`` spot of the given FWHM the ``n``-point Gauss-Hermite rule,
which integrates polynomials up to degree ``2n - 1`` against the Gaussian
exactly. Every sample is one source position (``geometry.moved_source_geometry``)
with the detector fixed; the detector signal is the weighted sum of the
samples' expected signals, before noise (docs/physics.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import SceneError

SHAPES = ("uniform", "gaussian")
MAX_SAMPLES = 8
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class FocalSpot:
    size_mm: tuple[float, float]  # full width (uniform) or FWHM (gaussian) along u and v
    shape: str = "uniform"
    samples: int = 3  # n: n x n source positions

    def nodes(self, axis: int) -> tuple[np.ndarray, np.ndarray]:
        """1-D offsets (mm) and weights along detector axis ``axis`` (0: u, 1: v)."""
        n, size = self.samples, self.size_mm[axis]
        if size == 0 or n == 1:
            return np.zeros(1), np.ones(1)
        if self.shape == "uniform":
            return ((np.arange(n) + 0.5) / n - 0.5) * size, np.full(n, 1.0 / n)
        x, w = np.polynomial.hermite_e.hermegauss(n)
        return x * (size / FWHM_PER_SIGMA), w / w.sum()

    def positions(self) -> list[tuple[tuple[float, float], float]]:
        """Source offsets ``(du, dv)`` in mm with their weights (summing to 1)."""
        (xu, wu), (xv, wv) = self.nodes(0), self.nodes(1)
        return [((float(a), float(b)), float(p * q)) for a, p in zip(xu, wu) for b, q in zip(xv, wv)]


def focal_spot_from_spec(spec, where: str = "focal_spot") -> FocalSpot | None:
    """``{"size_mm": [0.8, 0.8], "shape": "uniform", "samples": 3}``; ``None`` for a point source."""
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: must be an object such as {{\"size_mm\": [0.8, 0.8]}}, found {spec!r}")
    unknown = sorted(set(spec) - {"size_mm", "shape", "samples"})
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))} (known: samples, shape, size_mm)")
    size = spec.get("size_mm")
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        size = [size, size]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or any(isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s < 0 for s in size)):
        raise SceneError(f"{where}: field 'size_mm' must be a size or a pair [u, v] of non-negative mm, found {size!r}")
    shape = spec.get("shape", "uniform")
    if shape not in SHAPES:
        raise SceneError(f"{where}: field 'shape' must be one of {', '.join(SHAPES)}, found {shape!r}")
    samples = spec.get("samples", 3)
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_SAMPLES:
        raise SceneError(f"{where}: field 'samples' must be an integer from 1 to {MAX_SAMPLES}, found {samples!r}")
    if max(size) == 0 or samples == 1:
        return None  # one sample sits at the spot's centre: the point source
    return FocalSpot((float(size[0]), float(size[1])), shape, samples)
