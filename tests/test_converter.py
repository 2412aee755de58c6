"""Detector converter layers (compute/physics/converter.py): absorbed energy with K-fluorescence
escape against an independent Monte Carlo of the slab, built from xraylib's data alone."""

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.physics.absorption import Detector, detector_from_spec, expected_signal
from xray_projector.compute.physics.converter import escape_integral
from xray_projector.compute.physics.spectrum import Spectrum
from xray_projector.compute.shapes.primitives import box

xraylib = pytest.importorskip("xraylib", reason="converter layers need xraylib (pip install xraylib)")

PHOTONS = 400_000
K_LINES = [getattr(xraylib, f"K{s}{i}_LINE") for s, n in (("L", 3), ("M", 5), ("N", 7), ("O", 7), ("P", 5))
           for i in range(1, n + 1)]


def compound(name):
    data = xraylib.GetCompoundDataNISTByName(name)
    return list(data["Elements"]), list(data["massFractions"]), data["density"]


def mu_per_mm(elements, fractions, density, energy):
    return density * sum(w * xraylib.CS_Total(z, energy) for z, w in zip(elements, fractions)) / 10.0


def element_lines(z):
    """(energies, probabilities per K vacancy) of element z's K lines, from xraylib."""
    found = []
    for line in K_LINES:
        try:
            found.append((xraylib.LineEnergy(z, line), xraylib.FluorYield(z, xraylib.K_SHELL) * xraylib.RadRate(z, line)))
        except ValueError:
            pass
    return np.array(found).reshape(-1, 2)


def monte_carlo_slab(name, thickness, energy, rng):
    """Energy left per incident photon, by following photons through the slab: depth of the
    first interaction, a K-shell photoabsorption by element, a K line by its yield, an
    isotropic direction, an exponential free path against the distance to the face."""
    elements, fractions, density = compound(name)
    mu = mu_per_mm(elements, fractions, density, energy)
    depth = rng.exponential(1.0 / mu, PHOTONS)
    hit = depth < thickness
    deposit = np.where(hit, energy, 0.0)
    # O and S (K edges below 5 keV) are left out as the model leaves them out: their lines stay in the layer
    edges = [xraylib.EdgeEnergy(z, xraylib.K_SHELL) for z in elements]
    share = [density * w * xraylib.CS_Photo_Partial(z, xraylib.K_SHELL, energy) / 10.0 / mu if energy > edge > 5.0
             else 0.0 for z, w, edge in zip(elements, fractions, edges)]
    which = np.searchsorted(np.cumsum(share), rng.random(PHOTONS), side="right")  # len(share): not a K absorption
    for k, z in enumerate(elements):
        lines = element_lines(z)
        if share[k] == 0:
            continue
        vacancy = hit & (which == k)
        pick = np.searchsorted(np.cumsum(lines[:, 1]), rng.random(PHOTONS), side="right")
        cos = rng.uniform(-1.0, 1.0, PHOTONS)
        distance = np.where(cos > 0, thickness - depth, depth) / np.maximum(np.abs(cos), 1e-300)
        for j, (line_energy, _) in enumerate(lines):
            emitted = vacancy & (pick == j)
            free_path = rng.exponential(1.0 / mu_per_mm(elements, fractions, density, line_energy), PHOTONS)
            deposit[emitted & (free_path > distance)] -= line_energy
    return deposit, hit


CASES = [("Cesium Iodide", "CsI", 0.6, [30.0, 34.0, 40.0, 60.0, 100.0]),
         ("Gadolinium Oxysulfide", "Gd2O2S", 0.2, [45.0, 52.0, 70.0, 120.0])]


@pytest.mark.parametrize("name, short, thickness, energies", CASES)
def test_absorbed_energy_equals_a_monte_carlo_of_the_slab(name, short, thickness, energies):
    detector = detector_from_spec({"material": short, "thickness_mm": thickness})
    eta, mean, second = detector.deposited_moments(np.array(energies))
    rng = np.random.default_rng(7)
    for i, energy in enumerate(energies):
        deposit, hit = monte_carlo_slab(name, thickness, energy, rng)
        spread = 4.0 / np.sqrt(PHOTONS)
        print(f"{short} {thickness} mm, {energy:g} keV: eta {eta[i]:.4f} (MC {hit.mean():.4f}), "
              f"kept {mean[i] / (energy * eta[i]):.4f} (MC {deposit.mean() / (energy * hit.mean()):.4f})")
        assert eta[i] == pytest.approx(hit.mean(), abs=spread * np.sqrt(eta[i] * (1 - eta[i])) + 1e-12)
        assert mean[i] == pytest.approx(deposit.mean(), abs=spread * deposit.std())
        assert second[i] == pytest.approx((deposit**2).mean(), abs=spread * (deposit**2).std())


def test_escape_is_real_above_the_k_edges_and_absent_below():
    csi = detector_from_spec({"material": "CsI", "thickness_mm": 0.6})
    eta, mean, _ = csi.deposited_moments(np.array([32.0, 34.0, 37.0]))
    assert mean[0] == pytest.approx(32.0 * eta[0], rel=1e-14)  # below the I K edge (33.17 keV) all is kept
    assert mean[1] < 0.9 * 34.0 * eta[1] and mean[2] < 0.9 * 37.0 * eta[2]
    gos = detector_from_spec({"material": "Gd2O2S", "thickness_mm": 0.2})
    eta, mean, _ = gos.deposited_moments(np.array([50.0, 50.5]))  # Gd K edge 50.24 keV
    assert mean[0] / (50.0 * eta[0]) > 0.999 and mean[1] / (50.5 * eta[1]) < 0.8


@pytest.mark.parametrize("mu, mu_line, thickness", [(2.0, 0.3, 0.6), (0.3, 2.0, 1.0), (1.0, 1.0, 0.5), (40.0, 0.05, 0.2)])
def test_escape_integral_equals_a_direct_double_integral(mu, mu_line, thickness):
    """The closed-form depth integral against a dense midpoint rule over depth and direction."""
    x = (np.arange(4000) + 0.5) / 4000 * thickness
    c = (np.arange(4000) + 0.5) / 4000
    escape = 0.5 * (np.exp(-mu_line * x[:, None] / c) + np.exp(-mu_line * (thickness - x[:, None]) / c)).mean(axis=1)
    direct = (mu * np.exp(-mu * x) * escape).mean() * thickness
    assert escape_integral(mu, mu_line, thickness) == pytest.approx(direct, rel=2e-4)


def test_flat_field_reads_detected_photons_and_the_escape_lowers_contrast_weights():
    """Energy integration with a converter: the flat field still reads n0 sum(eta f), and a bin
    above the K edge counts its absorbed energy, not E eta."""
    spectrum = Spectrum(np.array([30.0, 45.0, 70.0]), np.array([1.0, 2.0, 1.0]))
    detector = detector_from_spec({"material": "CsI", "thickness_mm": 0.6})
    eta, kept, _ = detector.deposited_moments(spectrum.energies_keV)
    mean, _ = expected_signal(np.zeros((0, 1, 1)), np.zeros((0, 3)), spectrum, detector)
    assert mean[0, 0, 0] == pytest.approx(np.dot(spectrum.fractions, eta), rel=1e-13)
    r, _ = detector.response(spectrum)
    assert r[0, 1] / r[0, 0] == pytest.approx((kept[1] / kept[0]), rel=1e-13)
    plain = Detector(efficiency=lambda e: detector.eta(e)).response(spectrum)[0]
    assert r[0, 1] / r[0, 0] < 0.95 * plain[0, 1] / plain[0, 0]


def test_photon_counting_moves_escapes_to_the_lower_window():
    spectrum = Spectrum(np.array([40.0, 60.0]), np.array([1.0, 1.0]))
    detector = detector_from_spec({"kind": "photon_counting", "thresholds_keV": [20, 35], "material": "CsI",
                                   "thickness_mm": 0.6})
    r, _ = detector.response(spectrum)
    eta = detector.eta(spectrum.energies_keV)
    probability, lines = detector.converter.escape(spectrum.energies_keV)
    # 40 keV less a 28-33 keV I or Cs line is below 20 keV: lost; 60 keV less one lands in [20, 35)
    assert r[1, 0] == pytest.approx(eta[0] - probability[:, 0].sum(), rel=1e-13) and r[0, 0] == 0
    assert r[0, 1] == pytest.approx(probability[:, 1].sum(), rel=1e-13)
    assert r[:, 1].sum() == pytest.approx(eta[1], rel=1e-13)


@pytest.mark.parametrize("detector, fragment", [
    ({"material": "CsI"}, "thickness_mm"),
    ({"thickness_mm": 0.5}, "material"),
    ({"material": "CsI", "thickness_mm": 0.5, "efficiency": 0.8}, "efficiency"),
    ({"material": "CsI", "thickness_mm": -1}, "thickness_mm"),
    ({"material": "kryptonite", "thickness_mm": 0.5}, "kryptonite"),
    ({"material": {"mu": 0.1}, "thickness_mm": 0.5}, "composition"),
])
def test_bad_converters_are_one_line_errors_naming_the_field(detector, fragment):
    with pytest.raises(SceneError, match="detector") as info:
        load_scene(converter_scene(spectrum=60, detector=detector))
    assert fragment in str(info.value) and "\n" not in str(info.value)


def converter_scene(**imaging):
    data = scene_dict([("b", "m", 0, *box((-5, -5, -5), (5, 5, 5)))], {"m": {"database": "water"}},
                      circular_geometry(detector=(8, 8), pixel_size=(1.0, 1.0), sid=500, sdd=1000))
    data.update(imaging)
    return data


def test_a_continuum_is_split_at_the_converter_edges():
    """Water has no edge in the spectrum, so only the converter's K edges (I 33.17, Cs 35.98 keV) split bins."""
    spectrum = {"energies_keV": list(np.arange(20.0, 80.0, 0.25)), "photons": [1.0] * 240, "bin_width_keV": 1.0}
    edges = load_scene(converter_scene(spectrum=spectrum, detector={"material": "CsI", "thickness_mm": 0.6}))
    plain = load_scene(converter_scene(spectrum=spectrum))
    bins = set(np.round(np.ravel(edges.imaging.spectrum.edges_keV), 4))
    assert {33.1694, 35.9846} <= bins and not {33.1694, 35.9846} & set(np.round(np.ravel(plain.imaging.spectrum.edges_keV), 4))
    assert edges.imaging.spectrum.bins == plain.imaging.spectrum.bins + 2
