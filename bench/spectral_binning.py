"""Energy-binning error of polychromatic line integrals (issue 18): water, bone, iodine.

    python bench/spectral_binning.py

The 120 kVp tube spectrum of the sample scenes (SpekPy: W anode, 12°, 2.5 mm Al, 0.25 keV
samples, sample_scenes/tube_120kvp_2.5mmAl.csv) through each case's material, an ideal
energy-integrating detector (weight E). The reference spreads every sample's photons uniformly
over its interval (the midpoints to its neighbours, as ``spectrum_from_samples`` reads samples)
and integrates on a 0.01 keV grid with mu from xraylib at every grid energy; each binned
spectrum (``spectrum_from_samples``) evaluates mu once per bin, at the bin's mean energy, with
and without the bins split at the material's K and L edges. Plus the two-line spectrum of the
issue (40 and 80 keV, 200 mm water) read as lines and as a continuum. Numbers only, no timing.

Writes bench/results/spectral_binning-numpy.json.
"""

from __future__ import annotations

import datetime
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import write_result  # noqa: E402

from xray_projector.compute.physics.materials import material_from_spec  # noqa: E402
from xray_projector.compute.physics.spectrum import spectrum_from_samples, spectrum_from_spec  # noqa: E402

SPECTRUM_CSV = ROOT / "sample_scenes" / "tube_120kvp_2.5mmAl.csv"
RESULTS = ROOT / "bench" / "results"
WIDTHS_KEV = (0.5, 1.0, 2.0, 5.0)
FINE_STEPS = 25  # grid points per 0.25 keV sample: 0.01 keV
CASES = [  # (label, material spec, thickness mm)
    ("water 200 mm", {"composition": "H2O", "density": 1.0}, 200.0),
    ("water 50 mm", {"composition": "H2O", "density": 1.0}, 50.0),
    ("cortical bone 20 mm", {"database": "cortical_bone"}, 20.0),
    ("10 mg/ml iodine in blood, 20 mm", {"iodine_mg_per_ml": 10, "base": "blood"}, 20.0),
]


def tube_samples() -> tuple[np.ndarray, np.ndarray]:
    rows = np.loadtxt(SPECTRUM_CSV, delimiter=",", comments="#", skiprows=2)
    keep = rows[:, 1] > 0
    return rows[keep, 0], rows[keep, 1]


def fine_continuum(energies, photons):
    """The samples spread uniformly over their intervals, on a grid FINE_STEPS times finer."""
    mids = 0.5 * (energies[1:] + energies[:-1])
    lower = np.concatenate([[energies[0] - (mids[0] - energies[0])], mids])
    upper = np.concatenate([mids, [energies[-1] + (energies[-1] - mids[-1])]])
    t = (np.arange(FINE_STEPS) + 0.5) / FINE_STEPS
    fine = (lower[:, None] + (upper - lower)[:, None] * t[None, :]).ravel()
    return fine, np.repeat(photons / FINE_STEPS, FINE_STEPS)


def line_integral(energies, photons, mu, thickness):
    weights = photons * energies
    return float(-np.log(np.dot(weights, np.exp(-mu * thickness)) / weights.sum()))


def case_errors(energies, photons, spec, thickness) -> dict:
    material = material_from_spec("m", spec)
    fine, fine_photons = fine_continuum(energies, photons)
    reference = line_integral(fine, fine_photons, material.mu(fine), thickness)
    rows = []
    for width in WIDTHS_KEV:
        row = {"bin_width_keV": width}
        for key, splits in (("not_split", ()), ("split", material.edges_keV())):
            binned = spectrum_from_samples(energies, photons, width, split_keV=splits)
            value = line_integral(binned.energies_keV, binned.photons, material.mu(binned.energies_keV), thickness)
            row[key] = {"bins": binned.bins, "error": value - reference}
        rows.append(row)
    return {"reference_line_integral": reference, "edges_in_spectrum_keV":
            [e for e in material.edges_keV() if energies[0] < e < energies[-1]], "widths": rows}


def two_lines() -> dict:
    water = material_from_spec("water", {"composition": "H2O", "density": 1.0})
    lines = {"energies_keV": [40.0, 80.0], "photons": [1.0, 1.0]}
    result = {}
    for key, spec in (("lines", lines), ("continuum_1keV", {**lines, "continuum": True})):
        spectrum = spectrum_from_spec(spec)
        result[key] = line_integral(spectrum.energies_keV, spectrum.photons, water.mu(spectrum.energies_keV), 200.0)
    return result


def main():
    energies, photons = tube_samples()
    record = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "spectrum": SPECTRUM_CSV.name,
        "cases": {label: case_errors(energies, photons, spec, t) for label, spec, t in CASES},
        "two_lines_200mm_water": two_lines(),
    }
    path = write_result(RESULTS, "spectral_binning-numpy", record)
    for label, case in record["cases"].items():
        cells = ", ".join(f"{r['bin_width_keV']:g} keV {r['not_split']['error']:+.1e}/{r['split']['error']:+.1e}"
                          for r in case["widths"])
        print(f"{label}: {cells}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
