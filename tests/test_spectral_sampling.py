"""Energy bins against an independent energy integration (issue 18, spectral sampling).

The truth here is computed with numpy and xraylib directly: each spectrum sample's photons
spread uniformly over its interval (the midpoints to its neighbours) and integrated on a grid
50 times finer than the samples, attenuation summed over elements from ``xraylib.CS_Total``
with the mass fractions of data/icru44_tissues.json. The code under test only bins the
spectrum, splits bins and evaluates mu at each bin's mean energy; its results go through
``load_scene`` and ``render`` as a user's scene would.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import xraylib

from analytic import circular_geometry, scene_dict
from xray_projector.compute import load_scene, render
from xray_projector.compute.physics.absorption import Readout, absorb
from xray_projector.compute.physics.materials import attenuation_table, material_from_spec
from xray_projector.compute.physics.spectrum import spectrum_from_samples, spectrum_from_spec
from xray_projector.compute.shapes.primitives import uv_sphere

TISSUES = Path(__file__).resolve().parents[1] / "xray_projector" / "data" / "icru44_tissues.json"
WATER = xraylib.CompoundParser("H2O")
WATER_FRACTIONS = {xraylib.AtomicNumberToSymbol(z): w for z, w in zip(WATER["Elements"], WATER["massFractions"])}
IODINE_K_EDGE_KEV = 33.1694  # xraylib.EdgeEnergy(53, K_SHELL), checked below


def mu_per_mm(energies, fractions: dict, density: float, iodine_g_per_cm3: float = 0.0) -> np.ndarray:
    """Linear attenuation (1/mm) by the mixture rule from xraylib, iodine added without displacing volume."""
    total = sum(fractions.values())
    mass = np.zeros(len(energies))
    for symbol, w in fractions.items():
        z = xraylib.SymbolToAtomicNumber(symbol)
        mass += density * w / total * np.array([xraylib.CS_Total(z, float(e)) for e in energies])
    mass += iodine_g_per_cm3 * np.array([xraylib.CS_Total(53, float(e)) for e in energies])
    return mass / 10.0


def tissue(name: str):
    """Mass fractions and density of a tissue of the material database's data file."""
    entry = json.loads(TISSUES.read_text())["materials"][name]
    return entry["mass_fractions"], entry["density"]


def kramers_samples(step=0.1, kvp=120.0):
    """A Kramers bremsstrahlung spectrum behind 2.5 mm of aluminium, sampled every ``step`` keV."""
    energies = np.arange(15.0 + step / 2, kvp, step)
    return energies, (kvp - energies) / energies * np.exp(-mu_per_mm(energies, {"Al": 1.0}, 2.699) * 2.5)


def continuum(energies, photons, sub=50):
    """Fine energies and photon numbers of the samples spread uniformly over their intervals."""
    mids = 0.5 * (energies[1:] + energies[:-1])
    lower = np.concatenate([[energies[0] - (mids[0] - energies[0])], mids])
    upper = np.concatenate([mids, [energies[-1] + (energies[-1] - mids[-1])]])
    t = (np.arange(sub) + 0.5) / sub
    fine = (lower[:, None] + (upper - lower)[:, None] * t[None, :]).ravel()
    return fine, np.repeat(photons / sub, sub)


def integrating_line_integral(energies, photons, mu, lengths):
    """-ln of the energy-weighted transmission, eta = 1, at every path length (mm)."""
    lengths = np.asarray(lengths, dtype=np.float64)
    weights = photons * energies
    signal = np.exp(-np.multiply.outer(lengths, mu)) @ weights
    return -np.log(signal / weights.sum())


def sphere_scene(material: dict, radius: float, **top):
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), radius, 24, 48)
    data = scene_dict([("ball", "m", 0, vertices, triangles)], {"m": material},
                      circular_geometry(detector=(16, 12), pixel_size=(radius / 5, radius / 5)))
    data.update(top)
    return data


def rendered(data):
    out = render(load_scene(data), outputs=("line_integral", "path_length"))
    return out["line_integral"][0].astype(np.float64), out["path_length.m"][0].astype(np.float64)


def test_iodine_k_edge_splits_its_bin_and_matches_the_energy_integration():
    assert xraylib.EdgeEnergy(53, xraylib.K_SHELL) == pytest.approx(IODINE_K_EDGE_KEV, abs=1e-4)
    energies, photons = kramers_samples()
    fractions, density = tissue("blood")
    contrast = {"iodine_mg_per_ml": 10, "base": "blood"}
    spectrum = {"energies_keV": energies.tolist(), "photons": photons.tolist(), "continuum": True}
    scene = load_scene(sphere_scene(contrast, 10.0, spectrum=spectrum))
    bins = scene.imaging.spectrum.edges_keV
    assert IODINE_K_EDGE_KEV in bins and 33.0 in bins and 34.0 in bins  # [33, 34) split at the edge

    fine, weights = continuum(energies, photons)
    mu = mu_per_mm(fine, fractions, density, 0.010)
    # 20 mm of 10 mg/ml iodinated blood: the issue's case, at an exact path length
    truth_20 = integrating_line_integral(fine, weights, mu, [20.0])[0]
    table = attenuation_table({"m": scene.materials["m"].spec}, scene.imaging.spectrum.energies_keV)
    split = absorb(np.full((1, 1, 1), 20.0, np.float32), table, scene.imaging.spectrum)["line_integral"][0, 0]
    assert abs(split - truth_20) < 5e-5
    # the same 1 keV bins without the split: the error the issue reports (6-8e-4)
    unsplit = spectrum_from_samples(energies, photons, 1.0)
    table = attenuation_table({"m": scene.materials["m"].spec}, unsplit.energies_keV)
    assert abs(absorb(np.full((1, 1, 1), 20.0, np.float32), table, unsplit)["line_integral"][0, 0] - truth_20) > 5e-4

    # rendered end to end: every pixel against the integration at its own path length
    line_integral, lengths = rendered(sphere_scene(contrast, 10.0, spectrum=spectrum))
    assert lengths.max() > 19.0
    np.testing.assert_allclose(line_integral, integrating_line_integral(fine, weights, mu, lengths), atol=6e-5)


def test_inline_lines_stay_lines_and_a_continuum_is_asked_for():
    water = {"composition": "H2O", "density": 1.0}
    lines = {"energies_keV": [40.0, 80.0], "photons": [1.0, 1.0]}
    mu = mu_per_mm([40.0, 80.0], WATER_FRACTIONS, 1.0)
    energies, photons = np.array([40.0, 80.0]), np.array([1.0, 1.0])
    assert integrating_line_integral(energies, photons, mu, [200.0])[0] == pytest.approx(3.991, abs=5e-4)

    line_integral, lengths = rendered(sphere_scene(water, 100.0, spectrum=lines))
    assert lengths.max() > 195.0
    np.testing.assert_allclose(line_integral, integrating_line_integral(energies, photons, mu, lengths), atol=3e-6)

    # asked for a continuum, the two samples stand for 20-60 and 60-100 keV
    fine, weights = continuum(energies, photons, sub=4000)
    mu_fine = mu_per_mm(fine, WATER_FRACTIONS, 1.0)
    for asked in ({"continuum": True}, {"bin_width_keV": 1.0}):
        line_integral, lengths = rendered(sphere_scene(water, 100.0, spectrum={**lines, **asked}))
        truth = integrating_line_integral(fine, weights, mu_fine, lengths)
        np.testing.assert_allclose(line_integral, truth, atol=2e-4)
        assert np.abs(line_integral - integrating_line_integral(energies, photons, mu, lengths)).max() > 0.05


def test_csv_rows_are_a_continuum_unless_marked_lines(tmp_path):
    (tmp_path / "lines.csv").write_text("keV,photons\n40,1\n80,1\n")
    as_continuum = spectrum_from_spec({"csv": "lines.csv"}, tmp_path)
    assert as_continuum.bins == 80 and as_continuum.edges_keV[0] == 20.0 and as_continuum.edges_keV[-1] == 100.0
    as_lines = spectrum_from_spec({"csv": "lines.csv", "continuum": False}, tmp_path)
    np.testing.assert_array_equal(as_lines.energies_keV, [40.0, 80.0])
    np.testing.assert_array_equal(as_lines.fractions, [0.5, 0.5])


@pytest.mark.parametrize("spec, message", [
    ({"energies_keV": [40, 80], "photons": [1, 1], "continuum": False, "bin_width_keV": 1.0}, "bin_width_keV"),
    ({"energies_keV": [40, 80], "photons": [1, 1], "continuum": "yes"}, "continuum"),
])
def test_contradictory_spectrum_fields_name_the_field(spec, message):
    from xray_projector.compute import SceneError
    with pytest.raises(SceneError, match=message):
        spectrum_from_spec(spec, where="scene.json: spectrum")


def test_photon_counting_thresholds_inside_bins_count_exactly():
    energies, photons = kramers_samples()
    thresholds = [33.6, 47.3, 58.75, 81.2]
    water = material_from_spec("w", {"composition": "H2O", "density": 1.0})
    bone = material_from_spec("b", {"database": "cortical_bone"})
    scene = load_scene(sphere_scene({"database": "water"}, 20.0, detector={"kind": "photon_counting",
                                                                         "thresholds_keV": thresholds},
                                    spectrum={"energies_keV": energies.tolist(), "photons": photons.tolist(),
                                              "bin_width_keV": 1.0}))
    spectrum = scene.imaging.spectrum
    assert all(t in spectrum.edges_keV for t in thresholds)

    lengths = np.zeros((2, 1, 3), np.float32)
    lengths[0] = [[30.0, 100.0, 80.0]]
    lengths[1] = [[0.0, 0.0, 10.0]]
    fine, weights = continuum(energies, photons)
    attenuation = (np.multiply.outer(lengths[0, 0].astype(np.float64), mu_per_mm(fine, WATER_FRACTIONS, 1.0))
                   + np.multiply.outer(lengths[1, 0].astype(np.float64), mu_per_mm(fine, *tissue("cortical_bone"))))
    inside = [(fine >= lo) & (fine < hi) for lo, hi in zip(thresholds, thresholds[1:] + [np.inf])]
    truth = np.array([-np.log(np.exp(-attenuation[:, w]) @ weights[w] / weights[w].sum()) for w in inside])

    def channels(spec):
        table = attenuation_table({"w": water, "b": bone}, spec.energies_keV)
        return absorb(lengths, table, spec, Readout(scene.imaging.detector, n0=1e6))

    out = channels(spectrum)
    # each window's flat field holds exactly the photons between its thresholds
    np.testing.assert_allclose(out["flat"][:, 0, 0], [1e6 * weights[w].sum() / weights.sum() for w in inside],
                               rtol=1e-12)
    # what is left is the 1 keV bins' own error (mu at a bin's mean energy), 7e-5 of the value at most
    np.testing.assert_allclose(-np.log(out["expected_counts"][:, 0] / out["flat"][:, 0]), truth, rtol=1e-4)
    # bins straddling a threshold count photons of the neighbour window: 5e-4 of the value and more
    unsplit = channels(spectrum_from_samples(energies, photons, 1.0))
    assert np.abs(-np.log(unsplit["expected_counts"][:, 0] / unsplit["flat"][:, 0]) / truth - 1).min() > 4e-4
