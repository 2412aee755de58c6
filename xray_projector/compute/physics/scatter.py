"""Scatter estimate from per-material path-length maps (issue 18; docs/physics.md, "Scatter").

The model, per view (the device sum in kernels/scatter.cl, driven by compute/opencl/scatter.py):

* The detector is cut into coarse cells (``cell_px`` pixels a side). Each cell receives at its
  centre and emits along the ray through its pixels' centre of material (``emitting_rays``), which
  carries as many of its pixels' photons through as much material as their path lengths say, its
  materials mixed in the cell's proportions ``L_m / T``, spread evenly between the first and last
  crossing of the objects along that ray (``cell_spans``). The cells' rays so make the body: a
  point is inside as far as its distance from the source lies within the crossings of the cells
  about it.
* Single scatter: at ``DEPTH_SAMPLES`` Gauss-Legendre depths ``z`` the photons still unscattered,
  ``exp(-mu(E) z)``, scatter into the solid angle of every receiving cell's pixel with the
  materials' differential cross sections from xraylib (``DCS_Compt``: Klein-Nishina times the
  incoherent scattering function; ``DCS_Rayl``: Thomson times the squared form factor), Compton
  photons at the Compton energy; they cross the body on their way out (marched through the cells'
  spans), attenuated at their new energy by the emitting cell's mixture, and
  are weighted by the detector's response at that energy.
* Multiple scatter (second and higher orders, about as much again as the first order behind 200 mm
  of water): pencil-beam kernels of water slabs (physics/multiple_scatter.py), each emitting cell's
  profile and its sum over the cells made on the device, unless ``multiple`` is false.
* An anti-scatter grid (focused, strips along the detector's v axis) passes the primary with
  ``primary_transmission`` and a photon arriving at angle ``alpha`` to the focal direction, in the
  plane across the strips, with ``primary_transmission * max(0, 1 - ratio * |tan(alpha)|)``; with
  ``strip_um`` its strips are penetrable (physics/grid.py, each photon at its energy) and the
  primary's transmission follows from them.

Only energy-integrating detectors; the heel effect's spectral weights and the beam's fall-off
(``inverse_square``) change the primary only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..checks import Field, Fields, FieldSet
from ..errors import SceneError
from .grid import Strips, strip_transmission, strips_of
from .materials import MaterialSpec, material_from_spec
from .multiple_scatter import MultipleScatterTables, bracket, kernel_table, multiple_scatter_tables

DEPTH_SAMPLES = 4  # Gauss-Legendre depths along each cell's primary ray
COS_SAMPLES = 256  # the angular tables' samples of theta in [0, pi] (cos_grid)
ENERGY_GROUPS = 16  # the spectrum's bins merged into this many for the scatter sum
ELECTRON_REST_KEV = 510.998950
HC_KEV_ANGSTROM = 12.398419843320026  # xraylib's momentum transfer q = sin(theta / 2) E / hc, per Angstrom
Q_TABLE_START = 1e-3

SCATTER_FIELDS = FieldSet(
    "scatter",
    Field("enabled", "`true` computes the scatter estimate (docs/physics.md, \"Scatter\")", default=True),
    Field("cell_px", "coarse cell size in pixels a side (scatter varies slowly), a whole number `>= 1`; "
                     "default: the detector cut into at most 32 cells along its longer side"),
    Field("grid", "an anti-scatter grid ([Anti-scatter grid](#anti-scatter-grid)); absent: none"),
    Field("multiple", "`true` adds second and higher orders of scatter (water-slab kernels, docs/physics.md, "
                      "\"Multiple scatter\") to the first order; `false`: first order only", default=True),
)
GRID_FIELDS = FieldSet(
    "grid",
    Field("ratio", "strip height over interspace width, `> 0`", required=True),
    Field("lines_per_cm", "strip density (lines per cm), `> 0`; without `strip_um` recorded only (the geometric "
                          "model depends on the ratio alone)", required=True),
    Field("primary_transmission", "fraction of the primary passing the grid, in (0, 1]; default 0.7 without "
                                  "`strip_um`, with it given by the strips (not to be given)"),
    Field("strip_um", "strip thickness, um, `> 0` and below the pitch: strips that photons penetrate (docs/physics.md, "
                      "\"Septal penetration\"); absent: opaque strips"),
    Field("strip_material", "the strips' material, a material spec (as `materials` entries); with `strip_um`",
          default={"composition": "Pb", "density": 11.35}),
    Field("interspace_material", "the interspace's material (e.g. `{\"database\": \"air\"}` or aluminium, "
                                 "`{\"composition\": \"Al\", \"density\": 2.7}`); with `strip_um`",
          default={"database": "air"}),
)
GEOMETRIC_PRIMARY_TRANSMISSION = 0.7  # a typical grid's, for opaque strips when none is given


@dataclass(frozen=True)
class Grid:
    ratio: float
    lines_per_cm: float
    primary_transmission: float = GEOMETRIC_PRIMARY_TRANSMISSION
    strip_um: float | None = None  # None: opaque strips
    strip_material: MaterialSpec | None = None
    interspace_material: MaterialSpec | None = None

    @property
    def strips(self) -> Strips | None:
        return None if self.strip_um is None else strips_of(self.ratio, self.lines_per_cm, self.strip_um)

    def transmission(self, tan_across, strip_energies, space_energies=None, secant=None) -> np.ndarray:
        """The penetrable strips' share passed of photons at ``tan_across`` of the given energies
        (keV) in the strips and (default the same) in the interspace."""
        space = strip_energies if space_energies is None else space_energies
        return strip_transmission(tan_across, self.strip_material.mu(strip_energies),
                                  self.interspace_material.mu(space), self.strips, secant)


@dataclass(frozen=True)
class ScatterSettings:
    cell_px: int | None = None
    grid: Grid | None = None
    multiple: bool = True

    @property
    def primary_transmission(self) -> float:
        return 1.0 if self.grid is None else self.grid.primary_transmission

    @property
    def penetrable_grid(self) -> Grid | None:
        return self.grid if self.grid is not None and self.grid.strips is not None else None

    @property
    def interspace_share(self) -> float:
        """What multiplies the scattered photons behind opaque strips: the interspace passes them as
        it passes the primary. Penetrable strips' transmission is in the sums themselves."""
        return 1.0 if self.grid is None or self.penetrable_grid else self.grid.primary_transmission

    def cell_for(self, width: int, height: int) -> int:
        return self.cell_px or max(1, math.ceil(max(width, height) / 32))


def scatter_from_spec(spec, where: str, spectrum, detector) -> ScatterSettings | None:
    """The imaging settings' ``"scatter"`` object (``None`` or ``enabled: false``: no scatter);
    ``spectrum`` and ``detector`` weigh penetrable strips' primary transmission."""
    if spec is None:
        return None
    fields = Fields(spec, where, SCATTER_FIELDS)
    enabled = fields.flag("enabled")
    cell = fields.integer("cell_px", minimum=1) if fields.has("cell_px") else None
    multiple = fields.flag("multiple")
    grid = None
    if fields.has("grid"):
        grid = _grid_from_spec(fields.value("grid"), fields.label("grid"), spectrum, detector)
        if multiple:
            _check_ratio_in_table(grid.ratio, f"{fields.label('grid')}: field 'ratio'")
    fields.report_unused()
    return ScatterSettings(cell, grid, multiple) if enabled else None


def _check_ratio_in_table(ratio: float, label: str) -> None:
    """The multiple-scatter kernels hold grid shares up to their largest ratio: none is guessed beyond."""
    largest = float(kernel_table()["grid_ratios"][-1])
    if ratio > largest:
        raise SceneError(f"{label}: {ratio:g} lies above {largest:g}, the largest grid ratio of the multiple-scatter "
                         "tables; give one up to it or set 'multiple': false (first order only)")


def _grid_from_spec(spec, where: str, spectrum, detector) -> Grid:
    fields = Fields(spec, where, GRID_FIELDS)
    ratio = fields.number("ratio", positive=True)
    lines = fields.number("lines_per_cm", positive=True)
    if fields.has("strip_um"):
        grid = _penetrable_grid(fields, ratio, lines, spectrum, detector)
    else:
        transmission = fields.number("primary_transmission", positive=True)
        transmission = GEOMETRIC_PRIMARY_TRANSMISSION if transmission is None else transmission
        if transmission > 1:
            raise SceneError(f"{fields.label('primary_transmission')}: must lie in (0, 1], found {transmission}")
        grid = Grid(ratio, lines, transmission)
    fields.report_unused()
    return grid


def _penetrable_grid(fields: Fields, ratio: float, lines: float, spectrum, detector) -> Grid:
    """A grid of ``strip_um`` strips; its primary transmission is theirs at normal incidence,
    weighted over the spectrum by the flat field's detected signal."""
    strip = fields.number("strip_um", positive=True)
    pitch_um = 1e4 / lines
    if strip >= pitch_um:
        raise SceneError(f"{fields.label('strip_um')}: {strip:g} leaves no interspace in a pitch of {pitch_um:g} um "
                         f"({lines:g} lines per cm)")
    if fields.has("primary_transmission"):
        raise SceneError(f"{fields.label('primary_transmission')}: follows from 'strip_um'; give one of the two")
    materials = {name: material_from_spec(name, fields.value(name), fields.where)
                 for name in ("strip_material", "interspace_material")}
    grid = Grid(ratio, lines, 1.0, strip, materials["strip_material"], materials["interspace_material"])
    signal = detector.response(spectrum)[0][0] * spectrum.fractions
    primary = float(np.dot(signal, grid.transmission(0.0, spectrum.energies_keV)) / signal.sum())
    return Grid(ratio, lines, primary, strip, grid.strip_material, grid.interspace_material)


def check_scatter_materials(materials: dict, detector, where: str) -> None:
    """Scatter needs each material's elements (cross sections) and an energy-integrating detector."""
    if detector.kind != "energy_integrating":
        raise SceneError(f"{where}: scatter is modelled for energy-integrating detectors only, found {detector.kind!r}")
    for name, material in materials.items():
        spec = material.spec
        if spec is None or spec.kind != "composition":
            raise SceneError(f"{where}: scatter needs materials given by composition or database name; material "
                             f"{name!r} has no composition")


@dataclass(frozen=True)
class ScatterTables:
    """What the device sum reads: per energy group ``b`` and material ``m``, at cos(theta) samples ``c``."""

    photons: np.ndarray  # (B,) photon fraction of each group
    mu: np.ndarray  # (M, B) total attenuation, 1/mm
    incoherent: np.ndarray  # (M, B, C) d mu_incoh / d Omega, 1/(mm sr)
    coherent: np.ndarray  # (M, B, C) d mu_coh / d Omega
    mu_compton: np.ndarray  # (M, B, C) attenuation at the Compton energy
    response: np.ndarray  # (2, B, C): detector mean and variance weights of Compton photons
    response_coherent: np.ndarray  # (2, B): the same at the group energy
    multiple: MultipleScatterTables  # second and higher orders' kernels at the groups
    energies: np.ndarray  # (B,) keV


def cos_grid() -> np.ndarray:
    """cos(theta) at uniform steps of sin(theta / 2), the momentum transfer over energy: the form
    factors' forward peak gets as many samples as the rest of the sphere's slow change."""
    return 1.0 - 2.0 * np.linspace(0.0, 1.0, COS_SAMPLES) ** 2


def energy_groups(spectrum) -> tuple[np.ndarray, np.ndarray]:
    """(energies, photon fractions) of ``ENERGY_GROUPS`` groups of consecutive bins, each at its
    photon-weighted mean energy."""
    fractions, energies = spectrum.fractions, spectrum.energies_keV
    groups = np.array_split(np.arange(len(energies)), min(ENERGY_GROUPS, len(energies)))
    weight = np.array([fractions[g].sum() for g in groups])
    mean = np.array([np.dot(fractions[g], energies[g]) / w if w > 0 else energies[g].mean()
                     for g, w in zip(groups, weight)])
    return mean, weight


def compton_energy(energies, cos_theta):
    return energies / (1.0 + energies / ELECTRON_REST_KEV * (1.0 - cos_theta))


def scatter_tables(specs: list, spectrum, detector) -> ScatterTables:
    """The xraylib cross sections of ``specs`` (composition ``MaterialSpec``s) at the energy groups."""
    import xraylib

    energies, photons = energy_groups(spectrum)
    cos = cos_grid()
    theta = np.arccos(cos)
    shape = (len(specs), len(energies), len(cos))
    incoherent, coherent, mu_compton = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    mu = np.zeros(shape[:2])
    for m, spec in enumerate(specs):
        per_cm = spec.density / 10.0  # cm^2/g -> 1/mm
        for b, energy in enumerate(energies):
            for z, w in zip(spec.elements, spec.mass_fractions):
                incoherent[m, b] += per_cm * w * _differential(xraylib.DCS_Compt, int(z), energy, theta, forward=0.0)
                coherent[m, b] += per_cm * w * _differential(xraylib.DCS_Rayl, int(z), energy, theta, forward=None)
            mu_compton[m, b] = spec.mu(compton_energy(energy, cos))
        mu[m] = spec.mu(energies)
    water = material_from_spec("water", {"composition": "H2O", "density": 1.0})
    multiple = multiple_scatter_tables(energies, photons, water.mu(energies),
                                       lambda scattered: _responses(detector, spectrum, scattered))
    return ScatterTables(photons, mu, incoherent, coherent, mu_compton, _responses(detector, spectrum, compton_energy(
        energies[:, None], cos[None, :])), _responses(detector, spectrum, energies), multiple, energies)


def grid_arguments(grid: Grid | None, energies) -> tuple[np.ndarray, np.ndarray]:
    """The device sum's grid (kernels/scatter.cl): (ratio, pitch, thickness, height) mm (zeros:
    no grid; thickness 0: opaque strips) and, for penetrable strips, the strips' and interspace's
    mu (1/mm) at the Compton energies (2, B, COS) then at the groups' energies (2, B), flat."""
    if grid is None:
        return np.zeros(4), np.zeros(1)
    strips = grid.strips
    if strips is None:
        return np.array([grid.ratio, 0.0, 0.0, 0.0]), np.zeros(1)
    compton = compton_energy(np.asarray(energies, np.float64)[:, None], cos_grid()[None, :])
    at = [material.mu(e) for e in (compton, energies) for material in (grid.strip_material, grid.interspace_material)]
    return np.array([grid.ratio, strips.pitch, strips.thickness, strips.height]), np.concatenate(
        [a.reshape(-1) for a in at])


def _differential(function, z: int, energy: float, theta: np.ndarray, forward) -> np.ndarray:
    """xraylib's ``function(z, energy, theta)`` (cm^2/g/sr). Its S(q) and F(q) tables start at
    q = 1e-3 per Angstrom: closer to the beam, ``forward`` (``None``: the value at that q)."""
    smallest = 2.0 * np.arcsin(min(1.0, Q_TABLE_START * HC_KEV_ANGSTROM / energy))
    edge = function(z, float(energy), float(smallest))
    return np.array([function(z, float(energy), float(t)) if t >= smallest else (edge if forward is None else forward)
                     for t in theta])


def _responses(detector, spectrum, energies) -> np.ndarray:
    """(2, ...) mean and variance weights of photons of ``energies`` on the energy-integrating
    ``detector``, in the flat field's photon equivalents (as ``Detector.response``)."""
    r, _ = detector.response(spectrum)
    b = int(np.argmax(r[0]))  # Detector.response's r_b = E_b eta_b / E_flat: E_flat from any bin it detects
    e_flat = float(spectrum.energies_keV[b] * detector.eta(spectrum.energies_keV[b:b + 1])[0] / r[0, b])
    eta = detector.eta(energies)
    return np.stack([energies * eta / e_flat, energies**2 * eta / e_flat**2])


def gauss_depths(thickness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, K) depths and weights (mm) of Gauss-Legendre quadrature over each slab [0, T]."""
    nodes, weights = np.polynomial.legendre.leggauss(DEPTH_SAMPLES)
    t = np.asarray(thickness, dtype=np.float64)[:, None]
    return 0.5 * t * (nodes[None, :] + 1.0), 0.5 * t * weights[None, :]


def cell_spans(thickness: np.ndarray, crossings: np.ndarray, middle: np.ndarray) -> np.ndarray:
    """(P, 3): where each cell's path lengths ``thickness`` (P,) lie along its emitting ray, from
    ``a`` to ``b`` (mm from the source), and their density ``T / (b - a)``: between the ray's first
    and last crossings of the objects (``crossings`` (P, 2)); where it crosses none (a voxel volume),
    centred at ``middle`` (P,), the mid-plane. A span
    shorter than ``T`` (a cell's thickness above its ray's) grows about its middle to ``T``."""
    first, last = np.asarray(crossings, np.float64).T
    known = np.isfinite(first) & np.isfinite(last)
    centre = np.where(known, 0.5 * (first + last), middle)
    width = np.maximum(np.where(known, last - first, 0.0), thickness)
    density = np.divide(thickness, width, out=np.zeros_like(width), where=width > 0)
    return np.stack([centre - width / 2, centre + width / 2, density], axis=1)


@dataclass(frozen=True)
class CellGrid:
    """The coarse cells of ``cell`` x ``cell`` pixels of a ``width`` x ``height`` detector (the last
    row and column of cells may be partial): what every view of a render shares. ``counts`` (Hc, Wc)
    pixels per cell, ``centres`` (2, Hc, Wc) their centres in pixel coordinates (u, v); ``across``
    (Wc, W) and ``down`` (H, Hc) the bilinear upsampling's weights, constant beyond the outer centres."""

    width: int
    height: int
    cell: int
    counts: np.ndarray
    centres: np.ndarray
    across: np.ndarray
    down: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.counts.shape

    def sums(self, images: np.ndarray) -> np.ndarray:
        """(..., Hc, Wc) per-cell sums of (..., H, W) ``images``."""
        lines, columns = self.shape
        blocks = images.shape[:-2] + (lines, self.cell, columns, self.cell)
        return self.padded(images).reshape(blocks).sum(axis=(-3, -1))

    def padded(self, images: np.ndarray) -> np.ndarray:
        """(..., Hc cell, Wc cell) float64: ``images`` with zeros beyond the detector (itself where the
        cells fit)."""
        lines, columns = self.shape
        full = (lines * self.cell, columns * self.cell)
        if images.shape[-2:] == full:
            return np.asarray(images, np.float64)
        padded = np.zeros(images.shape[:-2] + full)
        padded[..., :self.height, :self.width] = images
        return padded

    def means(self, paths: np.ndarray) -> np.ndarray:
        """(M, Hc, Wc) mean path lengths of (M, H, W) ``paths`` per cell."""
        return self.sums(paths) / self.counts

    def upsample(self, coarse: np.ndarray) -> np.ndarray:
        """(..., Hc, Wc) values at the cells' centres -> (..., H, W)."""
        return self.down @ (coarse @ self.across)


@lru_cache(maxsize=8)
def cell_grid(width: int, height: int, cell: int) -> CellGrid:
    """The ``CellGrid`` of a detector (kept for the next view: its arrays are read-only): each
    cell's centre is the mean of its pixels' (a partial cell's of those it holds)."""
    u_first, v_first = (np.arange(0, size, cell) for size in (width, height))
    u_count, v_count = (np.minimum(first + cell, size) - first for first, size in ((u_first, width), (v_first, height)))
    u, v = u_first + 0.5 * (u_count - 1), v_first + 0.5 * (v_count - 1)
    centres = np.stack([np.broadcast_to(u[None, :], (len(v), len(u))), np.broadcast_to(v[:, None], (len(v), len(u)))])
    arrays = [np.outer(v_count, u_count).astype(np.float64), np.array(centres),
              np.ascontiguousarray(_interpolation_weights(u, width).T), _interpolation_weights(v, height)]
    for array in arrays:
        array.flags.writeable = False
    return CellGrid(width, height, cell, *arrays)


def _interpolation_weights(centres: np.ndarray, size: int) -> np.ndarray:
    """(size, len(centres)): pixel k's linear weights of the centres about it (``np.interp``'s rule:
    the end values beyond the outer centres)."""
    weights = np.zeros((size, len(centres)))
    if len(centres) == 1:
        weights[:, 0] = 1.0
        return weights
    lower, upper, f = bracket(centres, np.arange(size, dtype=np.float64))
    rows = np.arange(size)
    weights[rows, lower] = 1.0 - f
    weights[rows, upper] += f
    return weights


def emitting_rays(paths: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each cell's emitting ray for (M, H, W) path lengths, cells of ``cell_grid``: through its
    pixels' centre of material (``T``-weighted; the cell's first pixel where it holds none), (P, 2)
    pixel coordinates (u, v); the thickness its material lies in, ``sum T^2 / sum T``; and
    the pixels' worth of photons crossing it, ``(sum T)^2 / sum T^2`` (their product is the cell's
    material). A cell at a silhouette, half of whose pixels miss, so emits the other half's photons
    from inside the body at their own thickness, not twice as many from its centre ray at half of it."""
    grid = cell_grid(paths.shape[2], paths.shape[1], cell)
    lines, columns = grid.shape
    blocks = grid.padded(paths.sum(axis=0)).reshape(lines, cell, columns, cell)
    # the centre's moments from each cell's column and row sums: no (H, W) index images
    column_sums, row_sums = blocks.sum(axis=1), blocks.sum(axis=3)  # (Hc, Wc, cell), (Hc, cell, Wc)
    material = column_sums.sum(axis=2).ravel()
    squares = np.einsum("aibj,aibj->ab", blocks, blocks).ravel()
    within = np.arange(cell, dtype=np.float64)
    first = cell * np.stack(np.meshgrid(np.arange(columns), np.arange(lines)), axis=-1).reshape(-1, 2)
    moments = np.stack([(column_sums @ within).ravel(), np.einsum("aib,i->ab", row_sums, within).ravel()], axis=1)
    held = material > 0
    weight = np.where(held, material, 1.0)
    centre = first + moments / weight[:, None]
    seen = np.divide(squares, material, out=np.zeros_like(material), where=held)
    photons = np.divide(material**2, squares, out=np.zeros_like(material), where=held)
    return np.where(held[:, None], centre, first), seen, photons
