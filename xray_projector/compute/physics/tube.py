"""X-ray tube spectra from a physics model, through the optional package SpekPy.

SpekPy (Poludniowski et al., Phys. Med. Biol. 66 (2021) 035021) models the
bremsstrahlung and characteristic emission of a tungsten (or other) anode
for a tube voltage, anode angle and filtration. It is an optional
dependency (164 MB of tables): the project's own environment pins it; a
Blender installation needs it installed into Blender's Python to use
``{"spectrum": {"tube": ...}}``. Everything else works without it.

The spectrum is sampled at ``SAMPLE_KEV`` spacing and then rebinned to the
scene's ``bin_width_keV`` by ``physics.spectrum.spectrum_from_samples``, so
the photon total is kept exactly.

A spectrum that does not come from SpekPy (a CSV file, inline samples) gets its heel
effect from ``AnodeHeel``: the self-filtration of the photons in the tungsten anode, whose
path out of the anode grows as the take-off angle shrinks towards the anode side.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..checks import Field, Fields, FieldSet, finite_number
from ..errors import SceneError
from .materials import material_from_spec, mean_transmission

SAMPLE_KEV = 0.25  # SpekPy's energy step; fine enough for 0.5 keV bins and up
TARGETS = ("W", "Mo", "Rh")
CATHODE_SIDES = ("+u", "-u", "+v", "-v")
TUNGSTEN = {"composition": "W", "density": 19.3}
# Photons of energy E come from depths up to the fraction of the Kanaya-Okayama electron range in
# tungsten at which Thomson-Whiddington slowing leaves the electrons E: x_E = f R (1 - (E/kVp)^2).
# f was fitted to SpekPy's off-axis spectra (80-150 kVp, 10 and 16 degrees, 7 degrees either side;
# docs/physics.md): 1/3 of the range, 4.1 um at 100 kVp.
PRODUCTION_RANGE_FRACTION = 0.33


@dataclass(frozen=True)
class TubeModel:
    """A tube as SpekPy models it; ``cathode_side``: the detector direction from the anode
    towards the cathode, along which the spectrum changes (the heel effect), or None."""

    kvp: float
    angle: float
    filtration: tuple
    target: str
    cathode_side: str | None = None

    @property
    def label(self) -> str:
        return (f"tube {self.kvp:g} kVp, {self.angle:g} deg {self.target} anode"
                + "".join(f", {t:g} mm {m}" for m, t in self.filtration))

    def samples(self, offset_mm: float = 0.0, distance_mm: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
        """Energies (keV) and photons per sample at ``offset_mm`` from the central ray towards the
        cathode, ``distance_mm`` from the focus (SpekPy's x and z)."""
        return _spekpy_samples(self.kvp, self.angle, self.filtration, self.target, offset_mm / 10.0,
                               distance_mm / 10.0)


def read_tube(spec: dict, where: str = "spectrum: field 'tube'") -> TubeModel:
    """``{"kvp": 120, "anode_angle_deg": 12, "filtration_mm": {"Al": 2.5}, "target": "W"}``, optionally
    with ``"cathode_side"``; ``spectrum.spectrum_from_spec`` bins its samples."""
    return TubeModel(*_read_tube(spec, where))


TUBE_FIELDS = FieldSet(
    "tube",
    Field("kvp", "tube voltage, kV, positive", required=True),
    Field("anode_angle_deg", "anode angle, degrees, between 0 and 90", default=12.0),
    Field("filtration_mm", 'an object of filter materials and thicknesses in mm (`{"Al": 2.5}`): element symbols '
                           "or SpekPy material names", default={}),
    Field("target", f"the anode: {', '.join(f'`{t}`' for t in TARGETS)}", default="W"),
    Field("cathode_side", f"the heel effect: {', '.join(f'`{c}`' for c in CATHODE_SIDES)}, the detector direction "
                          "from the anode towards the cathode, along which SpekPy's off-axis spectra change "
                          "(intensity and hardness); absent: the central ray's spectrum everywhere"),
)


def _read_tube(spec, where: str) -> tuple[float, float, tuple, str, str | None]:
    fields = Fields(spec, where, TUBE_FIELDS, example="{\"kvp\": 120, \"filtration_mm\": {\"Al\": 2.5}}")
    kvp = fields.number("kvp", positive=True, unit="tube voltage, kV")
    angle = fields.number("anode_angle_deg", positive=True)
    if angle >= 90:
        raise SceneError(f"{where}: field 'anode_angle_deg' must lie between 0 and 90 degrees, found {angle:g}")
    target = fields.string("target", TARGETS)
    raw = fields.items("filtration_mm", dict)
    filtration = tuple((str(material), finite_number(thickness, f"{where}: filtration_mm[{material!r}]", minimum=0, unit="mm"))
                       for material, thickness in raw.items())
    cathode_side = fields.string("cathode_side", CATHODE_SIDES)
    fields.report_unused()
    return kvp, angle, filtration, target, cathode_side


@lru_cache(maxsize=64)
def _spekpy_samples(kvp: float, angle: float, filtration: tuple, target: str, x_cm: float = 0.0,
                    z_cm: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """Photons per ``SAMPLE_KEV`` interval at its centre energy (SpekPy's fluence times the step),
    ``x_cm`` off the central ray towards the cathode at ``z_cm`` from the focus."""
    try:
        import spekpy
    except ImportError:
        raise SceneError(
            "spectrum: a tube model needs the optional package spekpy (pip install spekpy==2.5.4; for Blender, "
            "into Blender's Python); or give the spectrum as a CSV file of 'keV, photons' rows"
        ) from None
    try:
        tube = spekpy.Spek(kvp=kvp, th=angle, dk=SAMPLE_KEV, targ=target, x=x_cm, z=z_cm)
    except Exception as exc:  # SpekPy raises bare Exceptions with a readable message
        raise SceneError(f"spectrum: the tube model rejected {kvp:g} kVp, {angle:g} deg, target {target}: {exc}") from None
    for material, thickness in filtration:
        if thickness == 0:
            continue
        try:
            tube.filter(material, thickness)
        except Exception:
            raise SceneError(
                f"spectrum: unknown filtration material {material!r} (use an element symbol such as 'Al', 'Cu', 'Sn', "
                f"or a SpekPy material name such as 'Water, Liquid')"
            ) from None
    energies, fluence = tube.get_spectrum()
    photons = np.asarray(fluence, dtype=np.float64) * SAMPLE_KEV
    if x_cm == 0.0 and not np.any(photons > 0):  # off the axis, beyond the anode's shadow, none is right
        raise SceneError(f"spectrum: the filtration {dict(filtration)} absorbs the whole {kvp:g} kVp spectrum")
    return np.asarray(energies, dtype=np.float64), photons


def kanaya_okayama_range_mm(kvp: float) -> float:
    """Electron range in tungsten (Kanaya and Okayama, J. Phys. D 5 (1972) 43):
    0.0276 A E^1.67 / (Z^0.889 rho) um, E in keV, A = 183.84, Z = 74, rho = 19.3 g/cm^3."""
    return 0.0276 * 183.84 * kvp**1.67 / (74**0.889 * TUNGSTEN["density"]) * 1e-3


@dataclass(frozen=True)
class AnodeHeel:
    """The heel effect of a tungsten anode of ``angle`` degrees without SpekPy: photons of energy E
    are made uniformly over depths 0 to ``x_E`` (``PRODUCTION_RANGE_FRACTION``) below the anode's
    face and leave it at the take-off angle ``angle + atan(offset / sdd)``, through
    ``depth / sin(take-off)`` of tungsten. ``cathode_side`` as for a ``TubeModel``."""

    angle: float
    cathode_side: str
    kvp: float

    def relative_photons(self, energies_keV, offsets_mm, sdd_mm: float) -> np.ndarray:
        """(bins, positions): each energy's photons at ``offsets_mm`` towards the cathode relative
        to the central ray's; zero where the take-off angle is not positive (the anode's shadow)."""
        energies = np.asarray(energies_keV, dtype=np.float64)[:, None]
        depth = PRODUCTION_RANGE_FRACTION * kanaya_okayama_range_mm(self.kvp) * np.clip(1.0 - (energies / self.kvp) ** 2, 0.0, None)
        thickness = material_from_spec("anode", TUNGSTEN).mu(energies) * depth  # mu x_E, along the face's normal
        central = mean_transmission(thickness / np.sin(np.radians(self.angle)))
        take_off = np.radians(self.angle) + np.arctan(np.asarray(offsets_mm, dtype=np.float64) / sdd_mm)[None, :]
        shadowed = take_off <= 0
        outward = mean_transmission(thickness / np.where(shadowed, 1.0, np.sin(take_off)))
        return np.where(shadowed, 0.0, outward / central)


def anode_edges_keV() -> tuple[float, ...]:
    """Tungsten's absorption edges: a spectrum whose heel is ``AnodeHeel``'s is split there."""
    return material_from_spec("anode", TUNGSTEN).edges_keV()
