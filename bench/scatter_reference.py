"""Scatter-to-primary ratios of the numpy Monte Carlo reference (tests/scatter_reference.py,
issue 18): a 200 mm water cylinder (axis across the beam, 200 mm long), SID 1000 mm, SDD 1500 mm
(a 300 mm air gap behind the cylinder), a 512 x 384 mm detector of 8 mm pixels, no grid; 60 keV
and the sample scenes' 120 kVp SpekPy spectrum, an energy-integrating detector (weight E). The
scatter comes from the Monte Carlo in 4 batches of different seeds (its spread over them is the
uncertainty); the primary is Lambert-Beer along each pixel's ray (the Monte Carlo's own primary
agrees, tests/test_scatter_reference.py, but is noisy behind 200 mm of water). SPR in the central
64 x 64 mm and along the central 16 mm wide row. Numbers only (photons and seeds recorded; no timing).

    python bench/scatter_reference.py [--photons 1000000]

Writes bench/results/scatter_reference-numpy.json.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))

from machine import write_result  # noqa: E402
from scatter_reference import Setup, Water, cylinder_entry, transport  # noqa: E402

BATCHES = 4

SPECTRUM_CSV = ROOT / "sample_scenes" / "tube_120kvp_2.5mmAl.csv"


def spectra() -> dict:
    rows = np.loadtxt(SPECTRUM_CSV, delimiter=",", comments="#", skiprows=2)
    keep = (rows[:, 1] > 0) & (rows[:, 0] >= 10.0)  # below 10 keV nothing crosses 2.5 mm Al
    return {"60 keV": ([60.0], [1.0]), "120 kVp (SpekPy, 2.5 mm Al)": (rows[keep, 0], rows[keep, 1])}


def lambert_beer_primary(setup: Setup, water: Water, energies, photons, count: int) -> np.ndarray:
    """The primary image ``transport`` scores in expectation: per pixel centre ray, count times the
    mean of E exp(-mu chord) over the spectrum times the pixel's solid angle over 4 pi."""
    width, height = setup.detector
    j, i = np.mgrid[0:height, 0:width]
    x, z = (i + 0.5 - width / 2) * setup.pixel_mm, -(j + 0.5 - height / 2) * setup.pixel_mm
    r = np.sqrt(x**2 + z**2 + setup.sdd**2)
    directions = (np.stack([x, np.full(x.shape, setup.sdd), z], -1) / r[..., None]).reshape(-1, 3)
    source = np.broadcast_to([0.0, -setup.sid, 0.0], directions.shape)
    enter, leave = cylinder_entry(source, directions, setup.radius, setup.half_height)
    chord = np.where(np.isfinite(enter), leave - enter, 0.0).reshape(height, width)
    energies = np.asarray(energies, float)
    fractions = np.asarray(photons, float) / np.sum(photons)
    mu = sum(water.mu(kind, energies).sum(axis=0) for kind in ("photo", "compton", "rayleigh"))
    signal = np.tensordot(fractions * energies, np.exp(-np.multiply.outer(mu, chord)), axes=(0, 0))
    return count * signal * setup.pixel_mm**2 * (setup.sdd / r) / r**2 / (4 * np.pi)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photons", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    setup, water = Setup(), Water()
    results = {}
    for k, (label, (energies, photons)) in enumerate(spectra().items()):
        per_batch = args.photons // BATCHES
        scatters = [transport(setup, energies, photons, per_batch, seed=10 * k + b, water=water)[1]
                    for b in range(BATCHES)]
        primary = lambert_beer_primary(setup, water, energies, photons, per_batch)
        h, w = primary.shape
        centre = (slice(h // 2 - 4, h // 2 + 4), slice(w // 2 - 4, w // 2 + 4))
        row = slice(h // 2 - 1, h // 2 + 1)
        spr = np.array([s[centre].sum() / primary[centre].sum() for s in scatters])
        mean_scatter = np.mean(scatters, axis=0)
        results[label] = {
            "spr_centre": float(spr.mean()), "spr_centre_std_of_mean": float(spr.std(ddof=1) / np.sqrt(BATCHES)),
            "spr_row": (mean_scatter[row].sum(axis=0) / primary[row].sum(axis=0)).tolist(),
            "column_mm": ((np.arange(w) + 0.5 - w / 2) * setup.pixel_mm).tolist(),
        }
        print(f"{label}: SPR at the centre {spr.mean():.3f} +- {results[label]['spr_centre_std_of_mean']:.3f}")
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "photons": args.photons, "setup": setup.__dict__ | {"detector": list(setup.detector)}, "results": results}
    print(f"wrote {write_result(ROOT / 'bench' / 'results', 'scatter_reference-numpy', record)}")


if __name__ == "__main__":
    main()
