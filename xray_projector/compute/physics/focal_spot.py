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

from ..checks import Field, Fields, FieldSet, pair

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


FOCAL_SPOT_FIELDS = FieldSet(
    "focal spot",
    Field("size_mm", "the spot's size seen from the detector, a size or `[u, v]` in mm (`>= 0`): full width "
                     "(uniform) or FWHM (gaussian) along the detector axes", required=True),
    Field("shape", f"{' or '.join(f'`{shape}`' for shape in SHAPES)}", default="uniform"),
    Field("samples", f"`n`, 1 to {MAX_SAMPLES}: the spot as `n × n` source positions", default=3),
)


def focal_spot_from_spec(spec, where: str = "focal_spot") -> FocalSpot | None:
    """``{"size_mm": [0.8, 0.8], "shape": "uniform", "samples": 3}``; ``None`` for a point source."""
    if spec is None:
        return None
    fields = Fields(spec, where, FOCAL_SPOT_FIELDS, example="{\"size_mm\": [0.8, 0.8]}")
    size = fields.value("size_mm")
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        size = [size, size]
    size = pair(size, f"{fields.label('size_mm')} (a size or a pair [u, v] of mm)", minimum=0)
    shape = fields.string("shape", SHAPES)
    samples = fields.integer("samples", minimum=1, maximum=MAX_SAMPLES)
    fields.report_unused()
    if max(size) == 0 or samples == 1:
        return None  # one sample sits at the spot's centre: the point source
    return FocalSpot((float(size[0]), float(size[1])), shape, samples)
