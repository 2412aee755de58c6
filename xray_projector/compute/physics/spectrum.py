"""X-ray spectra: monochromatic energies and binned polychromatic spectra.

A ``Spectrum`` is a list of energy bins: a representative energy (keV) and a
photon number per bin. Only the relative photon numbers matter to the
absorption model (``compute.physics.absorption``); the photons per pixel of an
unattenuated beam are a separate number, ``n0``.

Polychromatic spectra come from a user CSV file of ``keV, photons`` rows (any
tube model or measurement, e.g. exported from SpekPy or TASMIP), rebinned to a
user bin width, or from a tube model (kVp, anode angle, filtration) through
the optional package SpekPy (``compute.physics.tube``).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..checks import DataFolder, Field, Fields, FieldSet, finite_number, numeric_array
from ..errors import SceneError
from .tube import CATHODE_SIDES, AnodeHeel, anode_edges_keV, read_tube

log = logging.getLogger(__name__)

RECOMMENDED_MAX_BIN_KEV = 2.0


@dataclass(frozen=True)
class Spectrum:
    """Energy bins: ``energies_keV`` (B,) and relative ``photons`` (B,), both float64.

    ``edges_keV`` are the bin edges after rebinning: (B+1,) when the kept bins
    are contiguous, else (B, 2) lower/upper pairs (empty bins are dropped);
    ``None`` for a monochromatic beam or samples used as given.
    """

    energies_keV: np.ndarray
    photons: np.ndarray
    edges_keV: np.ndarray | None = None
    source: str = ""
    heel: object = None  # a tube.TubeModel or tube.AnodeHeel: the spectrum changes across the field; or None

    def __post_init__(self):
        energies = np.atleast_1d(np.asarray(self.energies_keV, dtype=np.float64))
        photons = np.atleast_1d(np.asarray(self.photons, dtype=np.float64))
        label = self.source or "spectrum"
        if energies.ndim != 1 or energies.shape != photons.shape or energies.size == 0:
            raise SceneError(f"{label}: needs matching, non-empty lists of energies and photons, found {energies.shape} and {photons.shape}")
        if not (np.all(np.isfinite(energies)) and np.all(np.isfinite(photons))):
            raise SceneError(f"{label}: energies and photons must be finite")
        if energies.min() <= 0:
            raise SceneError(f"{label}: energies must be positive (keV), found {energies.min()}")
        if photons.min() < 0:
            raise SceneError(f"{label}: photon numbers must not be negative, found {photons.min()}")
        if photons.sum() <= 0:
            raise SceneError(f"{label}: the spectrum holds no photons (all photon numbers are zero)")
        object.__setattr__(self, "energies_keV", energies)
        object.__setattr__(self, "photons", photons)

    @classmethod
    def monochromatic(cls, energy_keV: float) -> "Spectrum":
        energy = float(energy_keV)
        if not math.isfinite(energy) or energy <= 0:
            raise SceneError(f"spectrum: the energy must be positive (keV), found {energy_keV!r}")
        return cls(np.array([energy]), np.array([1.0]), source=f"monochromatic {energy:g} keV")

    @property
    def bins(self) -> int:
        return int(self.energies_keV.size)

    @property
    def fractions(self) -> np.ndarray:
        """Photon fraction per bin, summing to 1."""
        return self.photons / self.photons.sum()

    @property
    def mean_energy(self) -> float:
        return float(np.dot(self.fractions, self.energies_keV))


def spectrum_from_samples(energies_keV, photons, bin_width_keV: float | None = None, source: str = "spectrum",
                          split_keV=()) -> Spectrum:
    """A spectrum from samples of a continuum, rebinned to ``bin_width_keV`` (None: used as given).

    Sample ``i`` stands for the photons in the interval between the midpoints
    to its neighbours (the end samples get half a spacing on their outer
    side); they are spread uniformly over that interval and summed into bins
    of ``bin_width_keV`` aligned to multiples of the width. Each output bin's
    energy is the photon-weighted mean energy of what fell into it; empty bins
    are dropped, so the total photon number is kept exactly.

    ``split_keV``: energies no bin may straddle (absorption edges, where mu
    jumps, and photon-counting thresholds, where a window starts): a bin that
    holds one inside is split there into two bins.
    """
    energies = np.atleast_1d(np.asarray(energies_keV, dtype=np.float64))
    counts = np.atleast_1d(np.asarray(photons, dtype=np.float64))
    raw = Spectrum(energies, counts, source=source)  # checks
    order = np.argsort(raw.energies_keV, kind="stable")
    energies, counts = raw.energies_keV[order], raw.photons[order]
    if np.any(np.diff(energies) <= 0):
        dup = energies[1:][np.diff(energies) <= 0][0]
        raise SceneError(f"{source}: energy {dup:g} keV appears twice")
    if bin_width_keV is None:
        keep = counts > 0
        return Spectrum(energies[keep], counts[keep], source=source)
    width = float(bin_width_keV)
    if not math.isfinite(width) or width <= 0:
        raise SceneError(f"{source}: the bin width must be positive (keV), found {bin_width_keV!r}")
    if width > RECOMMENDED_MAX_BIN_KEV:
        log.warning("%s: bin width %g keV is above the recommended %g keV; polychromatic projections lose accuracy "
                    "(about 1e-3 in the line integral of 200 mm of water at 5 keV bins, docs/benchmarks.md)",
                    source, width, RECOMMENDED_MAX_BIN_KEV)
    if energies.size == 1:
        lo = math.floor(energies[0] / width) * width
        return Spectrum(energies, counts, edges_keV=np.array([lo, lo + width]), source=source)
    lower, upper = _sample_intervals(energies)
    first = math.floor(lower[0] / width)
    last = math.ceil(upper[-1] / width)
    edges = _split_edges(np.arange(first, last + 1) * width, split_keV, width)
    pairs = np.stack([edges[:-1], edges[1:]], axis=1)
    binned, moment = _bin_counts(lower, upper, counts, pairs)
    keep = binned > 0
    mean_energy = moment[keep] / binned[keep]
    return Spectrum(mean_energy, binned[keep], edges_keV=_edges(pairs[keep]), source=source)


def photons_in_bins(spectrum: Spectrum, energies_keV, photons) -> np.ndarray:
    """The photons of samples (read as ``spectrum_from_samples`` reads them) that fall into each
    bin of ``spectrum`` (which must come from a continuum: it has ``edges_keV``), (B,)."""
    edges = np.asarray(spectrum.edges_keV, dtype=np.float64)
    pairs = edges if edges.ndim == 2 else np.stack([edges[:-1], edges[1:]], axis=1)
    energies = np.asarray(energies_keV, dtype=np.float64)
    lower, upper = _sample_intervals(energies)
    return _bin_counts(lower, upper, np.asarray(photons, dtype=np.float64), pairs)[0]


HEEL_POSITIONS = 7  # off-axis tube spectra per field (SpekPy: seconds each); pixels between are interpolated


def heel_weights(spectrum: Spectrum, offsets_mm, sdd_mm: float) -> np.ndarray:
    """(bins, positions): each bin's photons at detector positions ``offsets_mm`` towards the
    cathode of ``spectrum.heel`` relative to the central ray's. A ``tube.AnodeHeel`` computes them
    from the anode's self-filtration; a ``tube.TubeModel`` from SpekPy's off-axis spectra, with
    SpekPy's inverse square taken out (that fall-off is the scene's ``inverse_square``), positions
    between ``HEEL_POSITIONS`` of them linear interpolations."""
    tube = spectrum.heel
    offsets = np.asarray(offsets_mm, dtype=np.float64)
    if isinstance(tube, AnodeHeel):
        return tube.relative_photons(spectrum.energies_keV, offsets, sdd_mm)
    nodes = np.unique(offsets)
    if nodes.size > HEEL_POSITIONS:
        nodes = np.linspace(offsets.min(), offsets.max(), HEEL_POSITIONS)
    central = photons_in_bins(spectrum, *tube.samples(0.0, sdd_mm))
    relative = []
    for x in nodes:
        photons = photons_in_bins(spectrum, *tube.samples(float(x), sdd_mm)) * (1.0 + (x / sdd_mm) ** 2)
        relative.append(np.divide(photons, central, out=np.zeros_like(central), where=central > 0))
    relative = np.stack(relative, axis=1)  # (bins, nodes)
    return np.stack([np.interp(offsets, nodes, row) for row in relative])


def _sample_intervals(energies: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample i's interval: between the midpoints to its neighbours, half a spacing outside the ends."""
    mids = 0.5 * (energies[1:] + energies[:-1])
    lower = np.concatenate([[energies[0] - (mids[0] - energies[0])], mids])
    upper = np.concatenate([mids, [energies[-1] + (energies[-1] - mids[-1])]])
    return np.maximum(lower, 0.0), upper


def _bin_counts(lower, upper, counts, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Photons and photon-weighted energy sums per bin (``pairs``: sorted (B, 2) lower/upper edges)
    of samples spread uniformly over their intervals."""
    n_bins = len(pairs)
    binned = np.zeros(n_bins)
    moment = np.zeros(n_bins)
    for lo, hi, n in zip(lower, upper, counts):
        if n == 0 or hi <= lo:
            continue
        # one bin of margin on each side against rounding at an edge; empty overlaps are skipped below
        k0 = max(int(np.searchsorted(pairs[:, 0], lo, side="right")) - 2, 0)
        k1 = min(int(np.searchsorted(pairs[:, 1], hi, side="left")) + 2, n_bins)
        for k in range(k0, k1):
            a, b = max(lo, pairs[k, 0]), min(hi, pairs[k, 1])
            if b > a:
                share = n * (b - a) / (hi - lo)
                binned[k] += share
                moment[k] += share * 0.5 * (a + b)
    return binned, moment


# A split closer than this fraction of the bin width to an existing edge is that edge: the
# sliver bin it would make holds no photons worth a bin, and thresholds on whole keV stay as they were.
SPLIT_MERGE_FRACTION = 1e-6


def _split_edges(edges: np.ndarray, split_keV, width: float) -> np.ndarray:
    """``edges`` with every energy of ``split_keV`` strictly inside the range added."""
    splits = np.asarray(sorted(set(float(e) for e in split_keV)), dtype=np.float64)
    inside = splits[(splits > edges[0]) & (splits < edges[-1])]
    if inside.size == 0:
        return edges
    nearest = np.abs(inside[:, None] - edges[None, :]).min(axis=1)
    return np.union1d(edges, inside[nearest > SPLIT_MERGE_FRACTION * width])


def _edges(pairs: np.ndarray) -> np.ndarray:
    """Edges of the kept bins, (B+1,) when contiguous, else (B, 2) lower/upper pairs."""
    if len(pairs) and np.allclose(pairs[1:, 0], pairs[:-1, 1]):
        return np.concatenate([pairs[:, 0], pairs[-1:, 1]])
    return pairs


_SPLIT = re.compile(r"[,;\t ]+")


def load_spectrum_csv(path, bin_width_keV: float | None = 1.0, split_keV=()) -> Spectrum:
    """Read ``keV, photons`` rows (comma, semicolon, tab or spaces; ``#`` comments;
    an optional header line) and rebin them to ``bin_width_keV`` (None: as given),
    split at ``split_keV`` (``spectrum_from_samples``)."""
    path = Path(path)
    label = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise SceneError(f"{label}: cannot read spectrum file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{label}: the spectrum file is not text (expected CSV rows 'keV, photons')") from None
    energies, photons = [], []
    header_allowed = True
    for number, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].strip()
        if not content:
            continue
        fields = [f for f in _SPLIT.split(content) if f]
        try:
            values = [float(f) for f in fields[:2]]
        except ValueError:
            if header_allowed:
                header_allowed = False  # one header line is allowed before the data
                continue
            raise SceneError(f"{label}, line {number}: expected two numbers 'keV, photons'") from None
        header_allowed = False
        if len(values) < 2:
            raise SceneError(f"{label}, line {number}: expected two columns 'keV, photons'")
        if not all(math.isfinite(v) for v in values):
            raise SceneError(f"{label}, line {number}: values must be finite")
        if values[0] <= 0:
            raise SceneError(f"{label}, line {number}: energy must be positive (keV), found {values[0]:g}")
        if values[1] < 0:
            raise SceneError(f"{label}, line {number}: photon number must not be negative, found {values[1]:g}")
        energies.append(values[0])
        photons.append(values[1])
    if not energies:
        raise SceneError(f"{label}: the spectrum file has no data rows (expected 'keV, photons' per line)")
    return spectrum_from_samples(energies, photons, bin_width_keV, source=label, split_keV=split_keV)


SPECTRUM_FIELDS = FieldSet(
    "spectrum",
    Field("energy_keV", "one energy (keV): a monochromatic beam"),
    Field("csv", "the path of a CSV file of `keV, photons` rows (one header line and `#` comments allowed)"),
    Field("energies_keV", "sample energies (keV), with `photons`"),
    Field("photons", "relative photon numbers of the `energies_keV` samples"),
    Field("tube", "a tube model ([Tube](#tube)), through the optional package spekpy (docs/physics.md)"),
    Field("bin_width_keV", "width of the energy bins a continuum's samples are summed into (keV); null: the "
                           "samples as given", default=1.0),
    Field("continuum", "`true`: the samples sample a continuous spectrum, rebinned into `bin_width_keV` bins split "
                       "at the materials' K and L edges and the detector's thresholds; `false`: every sample is a "
                       "line at its exact energy. Default `true` for `csv` and `tube`; for `energies_keV` lists "
                       "`true` only when `bin_width_keV` is given as a number"),
    Field("cathode_side", f"with `csv` or `energies_keV`: the heel effect of a tungsten anode, "
                          f"{', '.join(f'`{c}`' for c in CATHODE_SIDES)}, the detector direction from the anode "
                          "towards the cathode; approximated from the anode's self-filtration, the kVp taken as the "
                          "spectrum's highest energy (docs/physics.md). A `tube` has its own"),
    Field("anode_angle_deg", "with `cathode_side`: the anode angle, degrees, between 0 and 90", default=12.0),
)


def spectrum_from_spec(spec, base_dir=None, where: str = "spectrum", split_keV=()) -> Spectrum:
    """A spectrum from a scene field: a number (keV), ``{"energy_keV": 70}``,
    ``{"csv": "tube.csv", "bin_width_keV": 1}``, ``{"energies_keV": [...], "photons": [...]}`` (lines) or
    ``{"tube": {"kvp": 120, "anode_angle_deg": 12, "filtration_mm": {"Al": 2.5}}, "bin_width_keV": 1}``.

    ``base_dir``: the folder of the CSV file (a ``DataFolder``, or a path allowing any file).
    ``split_keV``: energies a continuum's bins are split at (``spectrum_from_samples``)."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return _mono(spec, where)
    fields = Fields(spec, where, SPECTRUM_FIELDS, DataFolder.of(base_dir),
                    example="a number of keV or {\"csv\": \"tube.csv\"}")
    spectrum = _spectrum_of(fields, split_keV)
    fields.report_unused()
    return spectrum


def _spectrum_of(fields: Fields, split_keV) -> Spectrum:
    heel_asked = fields.has("cathode_side") or fields.has("anode_angle_deg")
    if heel_asked and not (fields.has("csv") or fields.has("energies_keV")):
        where = "the tube's own 'cathode_side'" if fields.has("tube") else "a spectrum with a kVp ('csv' or 'energies_keV')"
        raise SceneError(f"{fields.label('cathode_side')} and 'anode_angle_deg': the heel effect here needs {where}")
    if fields.has("energy_keV"):
        return _mono(fields.value("energy_keV"), fields.label("energy_keV"))
    inline = not (fields.has("csv") or fields.has("tube"))
    width = _bin_width(fields, inline)
    if fields.has("cathode_side"):
        split_keV = tuple(split_keV) + anode_edges_keV()  # mu of the anode jumps there
    if fields.has("csv"):
        return _with_anode_heel(load_spectrum_csv(fields.path("csv"), width, split_keV), fields)
    if fields.has("tube"):
        tube = read_tube(fields.value("tube"), fields.label("tube"))
        spectrum = spectrum_from_samples(*tube.samples(), width, source=tube.label, split_keV=split_keV)
        if tube.cathode_side is None:
            return spectrum
        if spectrum.edges_keV is None:
            raise SceneError(f"{fields.label('tube')}: the heel effect ('cathode_side') needs the samples binned; "
                             f"give {fields.label('bin_width_keV')} a number")
        return replace(spectrum, heel=tube)
    if fields.has("energies_keV") and fields.has("photons"):
        energies = numeric_array(fields.value("energies_keV"), fields.label("energies_keV"), "a list of numbers")
        photons = numeric_array(fields.value("photons"), fields.label("photons"), "a list of numbers")
        return _with_anode_heel(spectrum_from_samples(energies, photons, width, source=fields.where,
                                                      split_keV=split_keV), fields)
    raise SceneError(f"{fields.where}: needs 'energy_keV', 'csv', 'tube', or 'energies_keV' with 'photons'")


def _with_anode_heel(spectrum: Spectrum, fields: Fields) -> Spectrum:
    """The spectrum with the ``tube.AnodeHeel`` its ``cathode_side`` asks for (kVp: its highest energy)."""
    side = fields.string("cathode_side", CATHODE_SIDES)
    angle = fields.number("anode_angle_deg", positive=True)
    if side is None:
        if fields.has("anode_angle_deg"):
            raise SceneError(f"{fields.label('anode_angle_deg')} needs {fields.label('cathode_side')} (the heel effect's direction)")
        return spectrum
    if angle >= 90:
        raise SceneError(f"{fields.label('anode_angle_deg')} must lie between 0 and 90 degrees, found {angle:g}")
    edges = spectrum.edges_keV
    kvp = float(np.max(edges)) if edges is not None else float(spectrum.energies_keV[spectrum.photons > 0].max())
    return replace(spectrum, heel=AnodeHeel(angle, side, kvp))


def _bin_width(fields: Fields, inline: bool) -> float | None:
    """The continuum's bin width (keV), or None where every sample is a line (docs/scene-format.md's rule):
    CSV files and tubes are continua, inline lists are lines unless they name a bin width;
    ``continuum`` says it outright."""
    width_given = fields.has("bin_width_keV") and fields.value("bin_width_keV") is not None
    continuum = fields.flag("continuum")
    if continuum is None:
        continuum = width_given or not inline
    if not continuum:
        if width_given:
            raise SceneError(f"{fields.label('bin_width_keV')} bins a continuum, but {fields.label('continuum')} is "
                             "false (every sample a line): remove one of the two")
        return None
    width = fields.value("bin_width_keV")
    if width is None:
        return None  # a continuum's samples used as given, each its own bin
    return finite_number(width, fields.label("bin_width_keV"), positive=True, unit="keV")


def _mono(value, label) -> Spectrum:
    return Spectrum.monochromatic(finite_number(value, f"{label}: the energy", positive=True, unit="keV"))
