"""A finite focal spot as a weighted sum of point sources.

The spot is given as its size seen from the detector (the anode's emitting
area projected along the central ray), along the detector's u and v axes.
It is sampled by an ``n x n`` product rule: for a ``uniform`` spot the
midpoints of ``n`` equal strips of its width (weights ``1/n``), for a
``gaussian`` spot of the given FWHM ``n`` cells bounded by the quantiles
``k/n`` of a Gaussian of twice the variance (cells narrow where the spot is
bright, wide in its tails), each sampled at its conditional mean with its
probability as weight. Every sample is one source position
(``geometry.moved_source_geometry``) with the detector fixed; the detector
signal is the weighted sum of the samples' expected signals, before noise
(docs/physics.md).

``"samples": "auto"`` (the default) takes per detector axis the fewest samples
``n`` whose stepped edge penumbra is within 1 % of the edge contrast of the
continuous spot's, as a pixel integrating its area detects it. A uniform spot
whose penumbra is ``w`` pixels wide is off by ``w / (8 n^2)`` of the contrast,
so ``n = ceil(sqrt(w / 0.08))``; a Gaussian one of standard deviation ``s``
pixels by ``sqrt(2 pi) s / (4 n^2)`` (a cell of mass ``m`` and width ``h`` is off by
``m h / 8``, and these cells make ``m h`` the same everywhere), so
``n = ceil(sqrt(sqrt(2 pi) s / 0.04))``; ``w`` (or the FWHM) is the widest penumbra
of the scene (``geometry.penumbra_px_per_mm`` times the spot size).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from ..checks import Field, Fields, FieldSet, pair

SHAPES = ("uniform", "gaussian")
MAX_SAMPLES = 8
AUTO = "auto"
AUTO_MAX_SAMPLES = 24  # per axis: a uniform penumbra up to 46 pixels wide converges, a Gaussian one of FWHM 21
PENUMBRA_TOLERANCE = 0.01  # of an edge's contrast
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FocalSpot:
    size_mm: tuple[float, float]  # full width (uniform) or FWHM (gaussian) along u and v
    shape: str = "uniform"
    samples: int | tuple[int, int] = 3  # n (n x n source positions) or (n_u, n_v)

    def __post_init__(self):
        if isinstance(self.samples, int):
            object.__setattr__(self, "samples", (self.samples, self.samples))
        object.__setattr__(self, "samples", (int(self.samples[0]), int(self.samples[1])))

    def nodes(self, axis: int) -> tuple[np.ndarray, np.ndarray]:
        """1-D offsets (mm) and weights along detector axis ``axis`` (0: u, 1: v)."""
        n, size = self.samples[axis], self.size_mm[axis]
        if size == 0 or n == 1:
            return np.zeros(1), np.ones(1)
        if self.shape == "uniform":
            return ((np.arange(n) + 0.5) / n - 0.5) * size, np.full(n, 1.0 / n)
        return gaussian_cells(n, size / FWHM_PER_SIGMA)

    def positions(self) -> list[tuple[tuple[float, float], float]]:
        """Source offsets ``(du, dv)`` in mm with their weights (summing to 1)."""
        (xu, wu), (xv, wv) = self.nodes(0), self.nodes(1)
        return [((float(a), float(b)), float(p * q)) for a, p in zip(xu, wu) for b, q in zip(xv, wv)]


def gaussian_cells(n: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples of a Gaussian of standard deviation ``sigma``: cells between the quantiles
    ``k/n`` of N(0, 2 sigma^2), each at its conditional mean, weighted by its probability.

    Cell ``i`` of probability ``m`` and width ``h`` puts a step where the continuous spot's
    edge penumbra rises over ``h``; the area-integrated gap is about ``m h / 8``, and with
    cells spaced by the square root of the density, ``m h`` is the same for every cell."""
    unit = NormalDist()
    bounds = np.array([-math.inf] + [math.sqrt(2.0) * unit.inv_cdf(k / n) for k in range(1, n)] + [math.inf])
    cdf = np.array([0.0] + [unit.cdf(z) for z in bounds[1:-1]] + [1.0])
    pdf = np.array([0.0] + [unit.pdf(z) for z in bounds[1:-1]] + [0.0])
    weights = np.diff(cdf)
    return sigma * (pdf[:-1] - pdf[1:]) / weights, weights


def samples_for_penumbra(width_px: float, shape: str = "uniform") -> int:
    """Samples of a spot whose edge penumbra is ``width_px`` pixels wide (full width of a uniform
    spot, FWHM of a Gaussian): the fewest ``n`` whose estimated gap between the n-step penumbra
    and the continuous one, in a pixel that integrates its area, is within
    ``PENUMBRA_TOLERANCE``: ``w / (8 n^2)`` (uniform) or ``sqrt(2 pi) s / (4 n^2)`` with
    ``s = w / FWHM_PER_SIGMA`` (gaussian; tests/test_focal_spot.py)."""
    if width_px <= 0:
        return 1
    gap_at_one_sample = width_px / 8.0 if shape == "uniform" else math.sqrt(2.0 * math.pi) * width_px / FWHM_PER_SIGMA / 4.0
    return max(1, math.ceil(math.sqrt(gap_at_one_sample / PENUMBRA_TOLERANCE)))


FOCAL_SPOT_FIELDS = FieldSet(
    "focal spot",
    Field("size_mm", "the spot's size seen from the detector, a size or `[u, v]` in mm (`>= 0`): full width "
                     "(uniform) or FWHM (gaussian) along the detector axes", required=True),
    Field("shape", f"{' or '.join(f'`{shape}`' for shape in SHAPES)}", default="uniform"),
    Field("samples", f"`n`, 1 to {MAX_SAMPLES}: the spot as `n × n` source positions; `\"{AUTO}\"`: per detector "
                     "axis the fewest samples that keep the widest edge penumbra in the scene within 1 % of the "
                     f"edge contrast of the continuous spot (at most {AUTO_MAX_SAMPLES}; docs/physics.md)",
          default=AUTO),
)


def focal_spot_from_spec(spec, where: str = "focal_spot", penumbra_px_per_mm=(0.0, 0.0)) -> FocalSpot | None:
    """``{"size_mm": [0.8, 0.8], "shape": "uniform", "samples": 3}``; ``None`` for a point source.

    ``penumbra_px_per_mm``: the widest edge penumbra in pixels per mm of spot, along u and v
    (``geometry.penumbra_px_per_mm``), from which ``"samples": "auto"`` counts its strips."""
    if spec is None:
        return None
    fields = Fields(spec, where, FOCAL_SPOT_FIELDS, example="{\"size_mm\": [0.8, 0.8]}")
    size = fields.value("size_mm")
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        size = [size, size]
    size = pair(size, f"{fields.label('size_mm')} (a size or a pair [u, v] of mm)", minimum=0)
    shape = fields.string("shape", SHAPES)
    if fields.value("samples") == AUTO:
        samples = _auto_samples(size, shape, penumbra_px_per_mm, fields.label("samples"))
    else:
        samples = (fields.integer("samples", minimum=1, maximum=MAX_SAMPLES),) * 2
    fields.report_unused()
    if max(size) == 0 or samples == (1, 1):
        return None  # one sample sits at the spot's centre: the point source
    return FocalSpot((float(size[0]), float(size[1])), shape, samples)


def _auto_samples(size, shape: str, penumbra_px_per_mm, label: str) -> tuple[int, int]:
    widths = [s * scale for s, scale in zip(size, penumbra_px_per_mm)]
    counts = [samples_for_penumbra(w, shape) for w in widths]
    if max(counts) > AUTO_MAX_SAMPLES:
        log.warning("%s: the widest penumbra is %.3g pixels; %d samples of the spot keep it within 1 %% of an edge's "
                    "contrast, %d are taken (docs/physics.md)", label, max(widths), max(counts), AUTO_MAX_SAMPLES)
    return tuple(min(n, AUTO_MAX_SAMPLES) for n in counts)
