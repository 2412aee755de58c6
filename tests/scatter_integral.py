"""First-order scatter as a float64 volume integral: a deterministic truth for the scatter estimate
(kernels/scatter.cl) beside the Monte Carlo of tests/scatter_reference.py, whose first-order tally
it should equal within its noise (a test reference, not part of the package).

Per receiving pixel, a sum over voxels (centres inside the body and inside the beam, the pyramid
from the source through the detector): the flat field's one photon per pixel gives a fluence
1 / (Omega_pixel r^2) at a voxel at distance r from the source; it arrives with exp(-int mu) along
the exact chords from the source, scatters with xraylib's DCS_Compt (Compton photons at the
Compton energy) and DCS_Rayl of the voxel's material, into the pixel's solid angle A cos / d^2,
and leaves with exp(-int mu) at its new energy along the exact chords to the pixel. Energies in
the scatter-to-primary ratio are weighted as the Monte Carlo scores them (E, an ideal detector).

Geometry as tests/scatter_reference.py's ``Setup``: source at (0, -sid, 0), detector plane
y = sdd - sid, u along +x, v along -z. Bodies are convex pieces of one material each, the later
ones inside the earlier ones (a rod inside a slab), each given by its line interval function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import xraylib

from scatter_reference import ELECTRON_REST_KEV, HC_KEV_ANGSTROM, Setup, Slab, cylinder_entry

SIN_HALF_SAMPLES = 4096  # the angular tables' steps of sin(theta / 2), 16 times the estimate's


@dataclass(frozen=True)
class Piece:
    """A convex piece of ``formula`` at ``density`` (g/cm^3): ``interval(points, unit directions)``
    gives (enter, leave) distances of each line (enter >= leave where it misses)."""

    formula: str
    density: float
    interval: Callable


def cylinder_piece(radius: float, half_height: float, x: float = 0.0, formula: str = "H2O",
                   density: float = 1.0) -> Piece:
    """A cylinder along z through (x, 0)."""
    def interval(points, directions):
        enter, leave = cylinder_entry(points - [x, 0.0, 0.0], directions, radius, half_height)
        return np.where(np.isfinite(enter), enter, np.inf), leave
    return Piece(formula, density, interval)


def box_piece(half, formula: str = "H2O", density: float = 1.0) -> Piece:
    """An origin-centred box of half sizes ``half`` (x, y, z)."""
    half = np.asarray(half, float)

    def interval(points, directions):
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-half - points) / directions, (half - points) / directions
        low = np.where(directions == 0, np.where(np.abs(points) <= half, -np.inf, np.inf), np.minimum(t0, t1))
        high = np.where(directions == 0, np.where(np.abs(points) <= half, np.inf, -np.inf), np.maximum(t0, t1))
        return low.max(axis=1), high.min(axis=1)
    return Piece(formula, density, interval)


def slab_pieces(slab: Slab, insert_formula: str, insert_density: float) -> list[Piece]:
    return [box_piece(slab.half), cylinder_piece(slab.insert_radius, slab.half[2], slab.insert_x, insert_formula,
                                                 insert_density)]


class Material:
    """xraylib's cross sections of one compound: mu (1/mm) and differential ones (1/(mm sr)) on a
    fine grid of sin(theta / 2)."""

    def __init__(self, formula: str, density: float):
        parsed = xraylib.CompoundParser(formula)
        self.formula, self.density = formula, density
        self.parts = [(int(z), density * w / 10.0) for z, w in zip(parsed["Elements"], parsed["massFractions"])]
        self.sin_half = np.linspace(0.0, 1.0, SIN_HALF_SAMPLES)

    def mu(self, energies) -> np.ndarray:
        return np.array([xraylib.CS_Total_CP(self.formula, float(e)) * self.density / 10.0
                         for e in np.ravel(energies)]).reshape(np.shape(energies))

    def differential(self, energy: float) -> tuple[np.ndarray, np.ndarray]:
        """(Compton, Rayleigh) d mu / d Omega at ``self.sin_half``; zero Compton and the table's
        edge value of Rayleigh closer to the beam than xraylib's tables start (q = 1e-3 / A)."""
        theta = 2.0 * np.arcsin(self.sin_half)
        smallest = 2.0 * np.arcsin(min(1.0, 1e-3 * HC_KEV_ANGSTROM / energy))
        compton, rayleigh = np.zeros(len(theta)), np.zeros(len(theta))
        for z, per_mm in self.parts:
            edge = xraylib.DCS_Rayl(z, float(energy), float(smallest))
            compton += per_mm * np.array([xraylib.DCS_Compt(z, float(energy), float(t)) if t >= smallest else 0.0
                                          for t in theta])
            rayleigh += per_mm * np.array([xraylib.DCS_Rayl(z, float(energy), float(t)) if t >= smallest else edge
                                           for t in theta])
        return compton, rayleigh


def _chords(pieces: list[Piece], start, end) -> np.ndarray:
    """(pieces, n) path lengths of segments start -> end in each piece's own material, an inner
    piece's length taken from the one around it."""
    offset = end - start
    length = np.linalg.norm(offset, axis=1)
    unit = offset / np.maximum(length, 1e-12)[:, None]
    inside = []
    for piece in pieces:
        enter, leave = piece.interval(start, unit)
        inside.append(np.clip(np.minimum(leave, length) - np.maximum(enter, 0.0), 0.0, None))
    own = np.array(inside)
    own[:-1] -= own[1:]  # nested: the inner piece's share is not the outer one's
    return own


def _material_index(pieces: list[Piece], points) -> np.ndarray:
    """Index of the innermost piece holding each point (-1: none)."""
    index = np.full(len(points), -1)
    probe = np.tile([[0.48, 0.6, 0.64]], (len(points), 1))  # any direction off the pieces' axes
    for k, piece in enumerate(pieces):
        enter, leave = piece.interval(points, probe)
        index[(enter <= 0.0) & (leave >= 0.0)] = k
    return index


def _voxels(setup: Setup, pieces: list[Piece], box, voxel_mm: float, isotropic: bool):
    """Centres of the voxels inside the body and the beam, their piece index and fluence:
    per flat-field photon per pixel, 1 / (Omega_pixel r^2) (the estimate's source, every pixel's
    ray carrying the same photons), or ``isotropic``, per photon per steradian, 1 / r^2."""
    axes = [np.arange(lo + voxel_mm / 2, hi, voxel_mm) for lo, hi in zip(*box)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    source = np.array([0.0, -setup.sid, 0.0])
    ray = points - source
    scale = setup.sdd / ray[:, 1]
    width, height = setup.detector
    on = ((ray[:, 1] > 0) & (np.abs(ray[:, 0] * scale) < width * setup.pixel_mm / 2)
          & (np.abs(ray[:, 2] * scale) < height * setup.pixel_mm / 2))
    points, ray = points[on], ray[on]
    index = _material_index(pieces, points)
    points, ray, index = points[index >= 0], ray[index >= 0], index[index >= 0]
    r = np.linalg.norm(ray, axis=1)
    to_detector = r * setup.sdd / ray[:, 1]  # along the voxel's ray to the detector plane
    solid_angle = setup.pixel_mm**2 * (setup.sdd / to_detector) / to_detector**2
    return points, index, 1.0 / ((1.0 if isotropic else solid_angle) * r**2)


def first_order_spr(setup: Setup, pieces: list[Piece], box, energies, photons, pixels, voxel_mm: float = 2.0,
                    isotropic: bool = False):
    """(first-order scatter, primary), energy weighted, at ``pixels`` ((n, 2) (column, row)), from
    the body of ``pieces`` inside ``box`` ((2, 3) mm corners): per flat-field photon per pixel, or
    ``isotropic``, per photon per steradian of a point source (the Monte Carlo's)."""
    materials = [Material(p.formula, p.density) for p in pieces]
    points, index, fluence = _voxels(setup, pieces, np.asarray(box, float), voxel_mm, isotropic)
    source = np.array([0.0, -setup.sid, 0.0])
    incoming = _chords(pieces, np.broadcast_to(source, points.shape), points)  # (pieces, voxels)
    energies, fractions = np.asarray(energies, float), np.asarray(photons, float) / np.sum(photons)
    mu = np.array([m.mu(energies) for m in materials])  # (pieces, energies)
    tables = [[m.differential(e) for m in materials] for e in energies]
    width, height = setup.detector
    scatter, primary = np.zeros(len(pixels)), np.zeros(len(pixels))
    for n, (column, row) in enumerate(pixels):
        target = np.array([(column + 0.5 - width / 2) * setup.pixel_mm, setup.sdd - setup.sid,
                           -(row + 0.5 - height / 2) * setup.pixel_mm])
        offset = target - points
        d2 = np.einsum("ij,ij->i", offset, offset)
        cos_theta = np.einsum("ij,ij->i", offset, points - source) / np.sqrt(d2 * np.einsum(
            "ij,ij->i", points - source, points - source))
        receiving = fluence * voxel_mm**3 * setup.pixel_mm**2 * (offset[:, 1] / np.sqrt(d2)) / d2
        outgoing = _chords(pieces, points, np.broadcast_to(target, points.shape))
        sin_half = np.sqrt(np.clip(0.5 * (1.0 - cos_theta), 0.0, 1.0))
        primary_chords = _chords(pieces, source[None], target[None])[:, 0]
        for e, (energy, fraction) in enumerate(zip(energies, fractions)):
            scattered = energy / (1.0 + energy / ELECTRON_REST_KEV * (1.0 - cos_theta))
            before = np.exp(-(mu[:, e:e + 1] * incoming).sum(axis=0))
            rayleigh_after = np.exp(-(mu[:, e:e + 1] * outgoing).sum(axis=0))
            compton_after = np.exp(-sum(_mu_at(m, scattered) * outgoing[k] for k, m in enumerate(materials)))
            compton = np.zeros(len(points))
            rayleigh = np.zeros(len(points))
            for k in range(len(pieces)):
                mine = index == k
                compton[mine] = np.interp(sin_half[mine], materials[k].sin_half, tables[e][k][0])
                rayleigh[mine] = np.interp(sin_half[mine], materials[k].sin_half, tables[e][k][1])
            signal = compton * scattered * compton_after + rayleigh * energy * rayleigh_after
            scatter[n] += fraction * np.sum(receiving * before * signal)
            primary[n] += fraction * energy * np.exp(-(mu[:, e] * primary_chords).sum()) * (
                pixel_solid_angle(setup, target) if isotropic else 1.0)
    return scatter, primary


def pixel_solid_angle(setup: Setup, target) -> float:
    r = np.linalg.norm(target - [0.0, -setup.sid, 0.0])
    return setup.pixel_mm**2 * (setup.sdd / r) / r**2


def _mu_at(material: Material, energies: np.ndarray) -> np.ndarray:
    """mu at many energies: log-log interpolation of a 1 keV-spaced table (the Compton energies)."""
    grid = np.arange(max(1.0, np.floor(energies.min())), np.ceil(energies.max()) + 2.0)
    return np.exp(np.interp(np.log(energies), np.log(grid), np.log(material.mu(grid))))
