"""An anti-scatter grid's strips with septal penetration (issue 18; docs/physics.md, "Septal
penetration").

A focused linear grid of pitch ``p = 10 / lines_per_cm`` mm: strips ``t`` thick (``strip_um``),
interspaces ``D = p - t`` wide, both ``h = ratio * D`` high. A photon entering at ``x`` in one
pitch, at angle ``alpha`` to the strips across them, moves ``s = h |tan alpha|`` across while it
crosses the grid along ``h / cos alpha``; the strips take ``f(x) = F(x + s) - F(x)`` of that
sideways travel (``F(y)``: strip width in ``[0, y]``), so its path through them is
``f / s * h / cos alpha`` and through the interspace the rest. ``f`` is piecewise linear in ``x``
(slopes -1, 0, 1) between the entry positions where ``x`` or ``x + s`` meets a strip's face, so
the mean of ``exp(-mu path)`` over ``x`` is a sum of exponentials over those pieces, exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SMALLEST_SHIFT = 1e-9  # of the strip width: below it the photon runs along the strips (s -> 0 limit)


@dataclass(frozen=True)
class Strips:
    """A grid's strips, mm: pitch, strip thickness and height."""

    pitch: float
    thickness: float
    height: float

    @property
    def interspace(self) -> float:
        return self.pitch - self.thickness


def strips_of(ratio: float, lines_per_cm: float, strip_um: float) -> Strips:
    pitch = 10.0 / lines_per_cm
    thickness = strip_um / 1000.0
    return Strips(pitch, thickness, ratio * (pitch - thickness))


def _strip_width_below(y, strips: Strips):
    """F(y): the width of strip in [0, y] of a periodic grid whose strips start at 0, 1 pitch, ..."""
    whole = np.floor(y / strips.pitch)
    return whole * strips.thickness + np.minimum(y - whole * strips.pitch, strips.thickness)


def _mean_exp(a0, a1):
    """The mean of exp(-a) over a linear run of a from a0 to a1 (from its lower end: no overflow)."""
    low, step = np.minimum(a0, a1), np.abs(a1 - a0)
    small = step < 1e-9
    return np.exp(-low) * np.where(small, 1.0 - 0.5 * step, -np.expm1(-step) / np.where(small, 1.0, step))


def strip_transmission(tan_across, mu_strip, mu_space, strips: Strips, secant=None) -> np.ndarray:
    """The share of photons a grid passes, averaged over their entry position in a pitch: arriving
    at ``tan_across`` (the tangent of the angle to the strips, across them; arrays broadcast) with
    the strips' and the interspace's attenuation ``mu_strip``, ``mu_space`` (1/mm) at their
    energy; ``secant``: the path through the grid over its height (default sqrt(1 + tan^2), a
    photon in the plane across the strips)."""
    tan_across = np.abs(np.asarray(tan_across, np.float64))
    secant = np.sqrt(1.0 + tan_across**2) if secant is None else secant
    tan_across, mu_strip, mu_space, secant = np.broadcast_arrays(tan_across, *(np.asarray(a, np.float64) for a in (
        mu_strip, mu_space, secant)))
    p, t = strips.pitch, strips.thickness
    shift = np.maximum(strips.height * tan_across, SMALLEST_SHIFT * t)
    excess = (mu_strip - mu_space) * strips.height * secant  # through a strip all the way
    zero = np.zeros_like(shift)
    faces = np.sort(np.stack([zero, zero + t, np.mod(-shift, p), np.mod(t - shift, p), zero + p], axis=-1), axis=-1)
    share = (_strip_width_below(faces + shift[..., None], strips) - _strip_width_below(faces, strips)) / shift[..., None]
    exponent = excess[..., None] * share
    pieces = np.diff(faces, axis=-1) * _mean_exp(exponent[..., :-1], exponent[..., 1:])
    return np.exp(-mu_space * strips.height * secant) * pieces.sum(axis=-1) / p
