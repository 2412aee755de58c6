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
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..errors import SceneError

SAMPLE_KEV = 0.25  # SpekPy's energy step; fine enough for 0.5 keV bins and up
TARGETS = ("W", "Mo", "Rh")
KNOWN = {"kvp", "anode_angle_deg", "filtration_mm", "target"}


def tube_samples(spec: dict, where: str = "spectrum: field 'tube'") -> tuple[np.ndarray, np.ndarray, str]:
    """(energies in keV, photons, a label) of ``{"kvp": 120, "anode_angle_deg": 12,
    "filtration_mm": {"Al": 2.5}, "target": "W"}``; ``spectrum.spectrum_from_spec`` bins them."""
    kvp, angle, filtration, target = _read_tube(spec, where)
    energies, photons = _spekpy_samples(kvp, angle, filtration, target)
    label = f"tube {kvp:g} kVp, {angle:g} deg {target} anode" + "".join(f", {t:g} mm {m}" for m, t in filtration)
    return energies, photons, label


def _read_tube(spec, where: str) -> tuple[float, float, tuple, str]:
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: must be an object such as {{\"kvp\": 120, \"filtration_mm\": {{\"Al\": 2.5}}}}, found {spec!r}")
    unknown = sorted(set(spec) - KNOWN)
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))} (known: {', '.join(sorted(KNOWN))})")
    kvp = _positive(spec.get("kvp"), f"{where}: field 'kvp' (tube voltage, kV)")
    angle = _positive(spec.get("anode_angle_deg", 12.0), f"{where}: field 'anode_angle_deg'")
    if angle >= 90:
        raise SceneError(f"{where}: field 'anode_angle_deg' must lie between 0 and 90 degrees, found {angle:g}")
    target = spec.get("target", "W")
    if target not in TARGETS:
        raise SceneError(f"{where}: field 'target' must be one of {', '.join(TARGETS)}, found {target!r}")
    raw = spec.get("filtration_mm", {})
    if not isinstance(raw, dict):
        raise SceneError(f"{where}: field 'filtration_mm' must map materials to thicknesses, e.g. {{\"Al\": 2.5}}, found {raw!r}")
    filtration = []
    for material, thickness in raw.items():
        label = f"{where}: filtration_mm[{material!r}]"
        if isinstance(thickness, bool) or not isinstance(thickness, (int, float)) or not math.isfinite(thickness) or thickness < 0:
            raise SceneError(f"{label}: the thickness must be a non-negative number of mm, found {thickness!r}")
        filtration.append((str(material), float(thickness)))
    return kvp, angle, tuple(filtration), target


def _positive(value, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise SceneError(f"{label} must be a positive number, found {value!r}")
    return float(value)


@lru_cache(maxsize=32)
def _spekpy_samples(kvp: float, angle: float, filtration: tuple, target: str) -> tuple[np.ndarray, np.ndarray]:
    """Photons per ``SAMPLE_KEV`` interval at its centre energy (SpekPy's fluence times the step)."""
    try:
        import spekpy
    except ImportError:
        raise SceneError(
            "spectrum: a tube model needs the optional package spekpy (pip install spekpy==2.5.4; for Blender, "
            "into Blender's Python); or give the spectrum as a CSV file of 'keV, photons' rows"
        ) from None
    try:
        tube = spekpy.Spek(kvp=kvp, th=angle, dk=SAMPLE_KEV, targ=target)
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
    if not np.any(photons > 0):
        raise SceneError(f"spectrum: the filtration {dict(filtration)} absorbs the whole {kvp:g} kVp spectrum")
    return np.asarray(energies, dtype=np.float64), photons
