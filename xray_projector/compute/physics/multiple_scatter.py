"""Multiple scatter (second and higher orders) from pencil-beam kernels of water slabs (issue 18;
docs/physics.md, "Multiple scatter").

``data/multiple_scatter.npz`` (made by tools/multiple_scatter_table.py, a photon-transport Monte
Carlo of pencil beams entering water slabs normally) holds, per incident energy, slab thickness,
air gap behind the slab and the slab's lateral radius (a disc about the pencil), the photons
scattered two or more times that reach a detector plane, per incident photon and mm^2, in rings
about the pencil's axis; the share of them an ideal grid passes per grid ratio and focal
distance (of the same photons: per lateral radius too); and their energies as fractions of the
incident one.

At render time each coarse cell's primary ray is such a pencil: its photons (one per pixel of the
cell) enter a water disc as thick as the cell's path lengths attenuate at each energy group
(``sum_m mu_m(E) L_m / mu_water(E)``), as wide as the largest disc about the ray inside the body's
footprint, with the gap from where the cell's body ends to the detector, and its kernel, weighed
by the detector's response to the scattered energies, is summed onto every receiving cell by the
distance between the two cells' points on the detector. The approximations (docs/physics.md): the
ray is taken as normal to its slab, the body about it as that uniform disc; a grid's transmission
is the disc's, for directions relative to the focal direction where each photon lands (the grid
focused at the source), averaged over the ring and over the scattered energies; the scattered
energies' distribution does not depend on the radius.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

TABLE_FILE = Path(__file__).resolve().parents[2] / "data" / "multiple_scatter.npz"
EMPTY_BLOCK = 256  # cells outside the body taken at a time: bounds lateral_reach's (cells, empty) arrays
TAN_SAMPLES = 513  # steps of tan a on which penetrable strips' mean transmission is tabulated


@lru_cache(maxsize=1)
def kernel_table() -> dict:
    """The shipped kernels (tools/multiple_scatter_table.py documents each array)."""
    with np.load(TABLE_FILE) as stored:
        return {name: stored[name] for name in stored.files}


def bracket(axis: np.ndarray, values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower and upper indices into the increasing ``axis`` and the linear weight of the upper,
    for each of ``values``; clamped to the axis' ends (the end value holds beyond)."""
    values = np.clip(np.asarray(values, dtype=np.float64), axis[0], axis[-1])
    upper = np.clip(np.searchsorted(axis, values, side="right"), 1, len(axis) - 1)
    lower = upper - 1
    return lower, upper, (values - axis[lower]) / (axis[upper] - axis[lower])


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) distances between points (., 3), from their Gram matrix (one BLAS product)
    about ``a``'s mean: for 768 x 768 cells about a fifth of the time of the (., ., 3) differences'
    norms. Rounding shows only below about 1e-4 mm, where the kernels' first ring (2 mm) holds."""
    return np.sqrt(np.maximum(_squared_distances(a, b), 0.0))


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    centre = a.mean(axis=0)
    a, b = a - centre, b - centre
    return np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :] - 2.0 * (a @ b.T)


def lateral_reach(points: np.ndarray, thickness: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(P,) mm: the radius of the largest disc about each cell's ray inside the body's footprint,
    the distance on the detector (``points`` (P, 3)) to the nearest cell whose rays miss the body,
    times ``scale`` (P,), the demagnification to the body's middle; infinite where every cell's
    rays cross the body, 0 for the cells that miss it."""
    inside = thickness > 0
    reach = np.zeros(len(points))
    if inside.any():  # a view whose rays all miss has no cell to reach from
        empty, cells = points[~inside], points[inside]
        nearest = np.full(len(cells), np.inf)  # squared: one root per cell
        for start in range(0, len(empty), EMPTY_BLOCK):
            nearest = np.minimum(nearest, _squared_distances(cells, empty[start:start + EMPTY_BLOCK]).min(axis=1))
        reach[inside] = np.sqrt(np.maximum(nearest, 0.0))
    return reach * scale


@dataclass(frozen=True)
class MultipleScatterTables:
    """The kernels at a scene's energy groups ``b``: radial (B, T, G, L, r) photons per incident
    photon per mm^2 at thickness ``T``, gap ``G``, lateral radius ``L``, ring ``r``; passing
    (B, T, G, L, R, C, r) their share an ideal grid of ratio ``R`` focused at 1 / ``C`` passes; weights (2, B, T) the
    detector's mean and variance weights of such a photon (as ScatterTables.response)."""

    radial: np.ndarray
    passing: np.ndarray
    weights: np.ndarray
    photons: np.ndarray  # (B,) photon fraction of each group
    water_mu: np.ndarray  # (B,) 1/mm
    thicknesses: np.ndarray
    gaps: np.ndarray
    lateral_radii: np.ndarray
    grid_ratios: np.ndarray
    focal_curvatures: np.ndarray  # (C,) 1 / the grid's focal distance, 1/mm
    radii: np.ndarray  # (r,) ring centres, mm
    energies: np.ndarray  # (B,) keV
    energy_fractions: np.ndarray  # (B, T, F) the scattered photons' energies as fractions of E_b, histogram
    fraction_centres: np.ndarray  # (F,)

    def grid_kernels(self, grid_ratio: float, strips=None, focal_curvature: float = 0.0) -> np.ndarray:
        """(B, T, G, L, 2, r): the kernels behind the grid (``_grid_shares``) focused at
        1 / ``focal_curvature`` mm (the source's distance to the detector), weighted by the
        detector's mean and variance weights: the same for every view of a render with one source distance."""
        shares = self._grid_shares(grid_ratio, strips, focal_curvature)
        kernels = self.radial * shares  # (B, T, G, L, r)
        weights = self.weights.transpose(1, 2, 0)[:, :, None, None, :, None]  # (B, T, 1, 1, 2, 1)
        return np.ascontiguousarray(kernels[:, :, :, :, None, :] * weights)

    def emitter_brackets(self, mu_mix, thickness, photons, points, gaps, sdd: float) -> dict:
        """Where the emitting cells read the kernels of ``grid_kernels``, for cells of mixed attenuation
        ``mu_mix`` (P, B) 1/mm over ``thickness`` (P,) mm carrying ``photons`` (P,); ``points`` (P, 3)
        the cells' primary rays on the detector, ``gaps`` (P,) mm from each cell's body to it along the
        principal axis, ``sdd`` the source's distance to the detector. ``emitting``: the indices of the
        cells with photons; ``thickness`` (P', B), per energy group, ``gap`` and ``lateral`` (P',): the
        lower table index of the water-equivalent thickness, the gap and the lateral radius and the
        upper's weight (``bracket``); ``weight`` (P', B) the photons each cell carries per group. A
        cell's profile at the rings is the kernels trilinear there, weighted and summed over the
        groups, and each receiving cell gets it at its distance from the emitter's point (both on the
        device: kernels/scatter.cl's ``multiple_profiles`` and ``multiple_sum``)."""
        thickness = np.asarray(thickness, np.float64)
        reach = lateral_reach(points, thickness, (sdd - gaps - thickness / 2) / sdd)
        emitting = np.flatnonzero(np.asarray(photons) > 0)
        water = np.asarray(mu_mix)[emitting] * thickness[emitting, None] / self.water_mu[None, :]  # (P', B)
        lower_and_weight = {name: bracket(axis, values)[::2] for name, axis, values in (
            ("thickness", self.thicknesses, water), ("gap", self.gaps, gaps[emitting]),
            ("lateral", self.lateral_radii, reach[emitting]))}
        return {"emitting": emitting, **lower_and_weight,
                "weight": np.asarray(photons, np.float64)[emitting, None] * self.photons[None, :]}

    def _grid_shares(self, grid_ratio: float, strips, focal_curvature: float) -> np.ndarray:
        """(B, T, G, L, r) the share of the multiply scattered photons a grid passes: the table's ideal
        grid's, interpolated in the ratio and in the focal curvature (a photon landing x from the
        pencil meets strips turned by x / f; beyond the table's largest curvature its value holds).
        Penetrable strips pass, at the scattered energies, what they pass of photons at the one
        angle tan a = (1 - share) / ratio that the ideal grid passes as much of as it passes of the
        ring (the table keeps no angles): the ideal share again where the strips are thin and opaque."""
        r0, r1, fr = bracket(self.grid_ratios, grid_ratio)
        c0, c1, fc = bracket(self.focal_curvatures, focal_curvature)
        at_ratio = (1 - fr) * self.passing[:, :, :, :, r0] + fr * self.passing[:, :, :, :, r1]  # (B, T, G, L, C, r)
        ideal = (1 - fc) * at_ratio[:, :, :, :, c0] + fc * at_ratio[:, :, :, :, c1]
        if strips is None or grid_ratio <= 0:
            return ideal
        return self._penetrable_shares((1.0 - ideal) / grid_ratio, grid_ratio, strips, ideal)

    def _penetrable_shares(self, tan_across, grid_ratio: float, strips, ideal) -> np.ndarray:
        """(B, T, G, L, r) what penetrable strips pass of photons at ``tan_across`` (in [0, 1 / ratio]),
        averaged over the scattered energies of each group and thickness: that average tabulated on
        ``TAN_SAMPLES`` steps of tan a and interpolated (one transmission per ring and energy, 4 million
        for 16 groups, took 14 s a render on the 2-core host)."""
        steps = np.linspace(0.0, 1.0 / grid_ratio, TAN_SAMPLES)
        energies = self.energies[:, None, None] * self.fraction_centres[None, :, None]  # (B, F, 1)
        passed = strips.transmission(steps[None, None, :], energies)  # (B, F, steps)
        totals = self.energy_fractions.sum(axis=-1)  # (B, T)
        curves = np.einsum("btf,bfn->btn", self.energy_fractions, passed) / np.where(totals > 0, totals, 1.0)[..., None]
        shares = np.empty_like(tan_across)
        for b, t in np.ndindex(totals.shape):
            shares[b, t] = np.interp(tan_across[b, t], steps, curves[b, t])
        return np.where((totals > 0)[:, :, None, None, None], shares, ideal)


def multiple_scatter_tables(energies, photons, water_mu, response) -> MultipleScatterTables:
    """The shipped kernels at the energy groups ``energies`` (keV) with photon fractions
    ``photons``; ``water_mu`` (B,) water's attenuation there, 1/mm; ``response(energies)`` ->
    (2, ...) the detector's mean and variance weights of photons of those energies."""
    table = kernel_table()
    e0, e1, fe = bracket(table["energies_keV"], energies)

    def at_energies(array, dtype=np.float64):  # linear in energy between the table's energies
        f = fe.reshape((-1,) + (1,) * (array.ndim - 1)).astype(dtype)
        return (1 - f) * array[e0].astype(dtype) + f * array[e1].astype(dtype)

    fractions = at_energies(table["energy_fractions"])  # (B, T, F)
    edges = table["energy_fraction_edges"]
    centres = 0.5 * (edges[1:] + edges[:-1])
    weights = response(np.asarray(energies, np.float64)[:, None] * centres[None, :])  # (2, B, F)
    totals = fractions.sum(axis=2)  # (B, T)
    weights = np.einsum("btf,cbf->cbt", fractions, weights) / np.where(totals > 0, totals, 1.0)
    radii = table["radius_edges_mm"]
    # the grid's shares in float32: 46 MB at 16 groups (float64 twice that), far finer than their noise
    return MultipleScatterTables(at_energies(table["radial"]), at_energies(table["grid_passing"], np.float32), weights,
                                 np.asarray(photons, np.float64), np.asarray(water_mu, np.float64),
                                 table["thicknesses_mm"], table["gaps_mm"], table["lateral_radii_mm"],
                                 table["grid_ratios"], table["focal_curvatures_per_mm"], 0.5 * (radii[1:] + radii[:-1]),
                                 np.asarray(energies, np.float64), fractions, centres)
