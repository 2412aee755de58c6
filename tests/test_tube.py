"""Tube spectra through SpekPy (compute/physics/tube.py), checked against independent physics data."""

import numpy as np
import pytest

pytest.importorskip("spekpy")
xraylib = pytest.importorskip("xraylib")

from xray_projector.compute.errors import SceneError
from xray_projector.compute.physics.materials import material_from_spec
from xray_projector.compute.physics.spectrum import spectrum_from_spec


def tube(kvp=120, filtration=None, width=None, **extra):
    spec = {"tube": {"kvp": kvp, "anode_angle_deg": 12, "filtration_mm": filtration or {}, **extra}}
    spec["bin_width_keV"] = width
    return spectrum_from_spec(spec)


def test_no_photon_above_the_tube_voltage_and_total_kept_by_rebinning():
    fine = tube(90)
    binned = tube(90, width=1.0)
    assert fine.energies_keV.max() < 90.0
    assert binned.edges_keV[-1] <= 90.0 + 1e-9
    np.testing.assert_allclose(binned.photons.sum(), fine.photons.sum(), rtol=1e-12)
    # rebinning keeps the mean energy (each bin's energy is its photon-weighted mean)
    np.testing.assert_allclose(binned.mean_energy, fine.mean_energy, rtol=1e-12)


def test_tungsten_k_lines_sit_at_the_published_energies():
    """Characteristic peaks of W at the K-alpha and K-beta energies of xraylib's tables
    (Ka1 59.32 keV, Kb1 67.24 keV), only above the K edge (69.5 keV)."""
    high = tube(120, width=0.5)
    low = tube(65, width=0.5)
    for line in (xraylib.KL3_LINE, xraylib.KM3_LINE):
        energy = xraylib.LineEnergy(74, line)
        k = int(np.argmin(np.abs(high.energies_keV - energy)))
        neighbours = np.r_[high.photons[k - 6:k - 2], high.photons[k + 3:k + 7]]
        print(f"W line {energy:.2f} keV: peak/neighbours {high.photons[k] / neighbours.mean():.2f}")
        assert high.photons[k] > 1.5 * neighbours.max()
    k = int(np.argmin(np.abs(low.energies_keV - xraylib.LineEnergy(74, xraylib.KL3_LINE))))
    assert low.photons[k] < 1.2 * low.photons[k - 4]  # no K lines below the K edge


def test_filtration_matches_lambert_beer_with_xraylib_attenuation():
    """Filtered / unfiltered photons per energy = exp(-mu_Al(E) t), mu from xraylib (not SpekPy's tables):
    the attenuation the model applied agrees with xraylib's within 1.5 % at every energy (measured: 1.04 %,
    the difference between the two cross-section libraries)."""
    bare = tube(100)
    filtered = tube(100, {"Al": 2.5})
    aluminium = material_from_spec("al", {"composition": "Al", "density": 2.699})
    # empty samples are dropped, so match the energies both spectra kept
    energies, i, j = np.intersect1d(bare.energies_keV, filtered.energies_keV, return_indices=True)
    keep = energies > 20.0  # below, transmission < 1e-3 and the ratio is noise on tiny numbers
    applied_mu = -np.log(filtered.photons[j][keep] / bare.photons[i][keep]) / 2.5
    worst = np.max(np.abs(applied_mu / aluminium.mu(energies[keep]) - 1.0))
    print(f"filtration: worst relative difference of mu_Al, SpekPy against xraylib, {worst:.4f} over 20-100 keV")
    assert worst < 0.015


def test_more_filtration_hardens_the_beam():
    soft, hard = tube(120, {"Al": 2.5}), tube(120, {"Al": 2.5, "Cu": 0.5})
    assert hard.mean_energy > soft.mean_energy + 5.0


@pytest.mark.parametrize(
    "tube_spec, fragment",
    [
        ({"anode_angle_deg": 12}, "'kvp'"),
        ({"kvp": -10}, "'kvp'"),
        ({"kvp": 120, "anode_angle_deg": 95}, "'anode_angle_deg'"),
        ({"kvp": 120, "filtration_mm": {"Al": -1}}, "filtration_mm['Al']"),
        ({"kvp": 120, "filtration_mm": {"Unobtainium": 1}}, "'Unobtainium'"),
        ({"kvp": 120, "filtration_mm": [2.5]}, "'filtration_mm'"),
        ({"kvp": 120, "target": "Au"}, "'target'"),
        ({"kvp": 120, "voltage": 3}, "'voltage'"),
        ({"kvp": 5000}, "5000 kVp"),
    ],
)
def test_bad_tube_settings_are_clear_errors(tube_spec, fragment):
    with pytest.raises(SceneError, match="spectrum") as info:
        spectrum_from_spec({"tube": tube_spec})
    assert fragment in str(info.value)


def test_missing_spekpy_is_a_clear_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def without_spekpy(name, *args, **kwargs):
        if name == "spekpy":
            raise ImportError("No module named 'spekpy'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_spekpy)
    with pytest.raises(SceneError, match="optional package spekpy"):
        # a tube no other test asks for: tube.py's cache of SpekPy's results has no entry for it
        spectrum_from_spec({"tube": {"kvp": 81.25}})


def test_the_sample_csv_spectrum_is_the_tube_model():
    """sample_scenes/tube_120kvp_2.5mmAl.csv (for machines without SpekPy) holds the model's numbers."""
    from pathlib import Path

    from xray_projector.compute.physics.spectrum import load_spectrum_csv

    csv = load_spectrum_csv(Path(__file__).resolve().parent.parent / "sample_scenes" / "tube_120kvp_2.5mmAl.csv", 1.0)
    model = tube(120, {"Al": 2.5}, width=1.0)
    np.testing.assert_allclose(csv.energies_keV, model.energies_keV, rtol=1e-6)
    np.testing.assert_allclose(csv.fractions, model.fractions, rtol=1e-5, atol=1e-12)
