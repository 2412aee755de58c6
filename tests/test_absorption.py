"""Absorption and detector model (compute/physics/absorption.py, its OpenCL half compute/opencl/detector.py)."""

import numpy as np
import pytest

pytest.importorskip("xraylib")

from xray_projector.compute.physics.absorption import (
    Detector,
    Readout,
    absorb,
    absorb_views,
    bin_transmission,
    detector_from_spec,
    effective_mu,
    philox4x32,
    poisson,
)
from xray_projector.compute.errors import SceneError
from xray_projector.compute.physics.materials import attenuation_table, material_from_spec
from xray_projector.compute.physics.spectrum import Spectrum, load_spectrum_csv, spectrum_from_samples

WATER = material_from_spec("water", {"database": "water"})
BONE = material_from_spec("bone", {"database": "cortical_bone"})


def tube_spectrum(step=0.1, kvp=120.0):
    """A Kramers-law bremsstrahlung spectrum filtered by 2.5 mm of aluminium."""
    energies = np.arange(15.0 + step / 2, kvp, step)
    aluminium = material_from_spec("al", {"composition": "Al", "density": 2.699})
    photons = (kvp - energies) / energies * np.exp(-aluminium.mu(energies) * 2.5)
    return energies, photons


def slab_lengths(water_mm, bone_mm=0.0, shape=(4, 5)):
    lengths = np.zeros((2, *shape), dtype=np.float32)
    lengths[0] = water_mm
    lengths[1] = bone_mm
    return lengths


def test_philox_matches_random123_known_answers():
    words = philox4x32((0, 0, 0, 0), (0, 0))
    assert [int(w) for w in words] == [0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8]
    words = philox4x32((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0))
    assert [int(w) for w in words] == [0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1]


def test_monochromatic_noise_free_line_integral_is_sum_mu_l():
    spectrum = Spectrum.monochromatic(70.0)
    mu = attenuation_table({"water": WATER, "bone": BONE}, spectrum.energies_keV)
    lengths = slab_lengths(np.linspace(0, 300, 20).reshape(4, 5), 12.5)
    out = absorb(lengths, mu, spectrum, Readout(i0=2.0))
    expected = mu[0, 0] * lengths[0].astype(np.float64) + mu[1, 0] * lengths[1].astype(np.float64)
    np.testing.assert_allclose(out["line_integral"], expected, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out["intensity"], 2.0 * np.exp(-expected), rtol=1e-12)
    assert out["line_integral"].shape == (4, 5)


def test_one_bin_spectrum_equals_monochromatic(tmp_path):
    path = tmp_path / "line.csv"
    path.write_text("keV,photons\n70,1234\n")
    one_bin = load_spectrum_csv(path, bin_width_keV=1.0)
    mono = Spectrum.monochromatic(70.0)
    assert one_bin.bins == 1 and one_bin.energies_keV[0] == 70.0
    lengths = slab_lengths(np.linspace(0, 250, 20).reshape(4, 5), 7.0)
    table = {"water": WATER, "bone": BONE}
    a = absorb(lengths, attenuation_table(table, one_bin.energies_keV), one_bin)
    b = absorb(lengths, attenuation_table(table, mono.energies_keV), mono)
    np.testing.assert_array_equal(a["line_integral"], b["line_integral"])
    c = absorb(lengths, attenuation_table(table, one_bin.energies_keV), one_bin, Readout(n0=1e4, seed=3))
    d = absorb(lengths, attenuation_table(table, mono.energies_keV), mono, Readout(n0=1e4, seed=3))
    np.testing.assert_array_equal(c["counts"], d["counts"])


def test_beam_hardening_lowers_effective_mu_with_thickness():
    energies, photons = tube_spectrum()
    spectrum = spectrum_from_samples(energies, photons, 1.0)
    mus = [effective_mu(WATER, spectrum, thickness_mm=t) for t in (1.0, 20.0, 100.0, 200.0, 350.0)]
    assert np.all(np.diff(mus) < 0)
    assert mus[-1] < 0.9 * mus[0]
    # the polychromatic line integral falls below the straight line mu_eff(thin) * L
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.linspace(1, 300, 12, dtype=np.float32).reshape(1, 3, 4)
    p = absorb(lengths, mu, spectrum)["line_integral"]
    assert np.all(np.diff((p / lengths[0]).ravel()) < 0)
    # a photon-counting window on the high energies hardens less
    pcd = Detector(kind="photon_counting", thresholds_keV=(15.0, 60.0))
    high = absorb(lengths, mu, spectrum, Readout(pcd))["line_integral"]
    assert high.shape == (2, 3, 4)
    assert np.all(high[1] < high[0])


def test_rebinning_to_1_kev_changes_projections_by_less_than_1e_4():
    energies, photons = tube_spectrum(step=0.1)
    fine = spectrum_from_samples(energies, photons, None)
    lengths = slab_lengths(np.linspace(0, 200, 20).reshape(4, 5), 10.0)
    table = {"water": WATER, "bone": BONE}
    reference = absorb(lengths, attenuation_table(table, fine.energies_keV), fine)["line_integral"]
    errors = {}
    for width in (1.0, 5.0):
        binned = spectrum_from_samples(energies, photons, width)
        p = absorb(lengths, attenuation_table(table, binned.energies_keV), binned)["line_integral"]
        errors[width] = np.abs(p - reference).max()
    assert errors[1.0] < 1e-4
    assert errors[5.0] > 10 * errors[1.0]  # the error grows as the square of the bin width


def test_bin_transmission_is_lambert_beer_per_bin():
    spectrum = spectrum_from_samples([40.0, 60.0, 80.0], [1.0, 2.0, 1.0])
    mu = attenuation_table({"water": WATER, "bone": BONE}, spectrum.energies_keV)
    lengths = slab_lengths(100.0, 10.0, (2, 2))
    t = bin_transmission(lengths, mu)
    assert t.shape == (3, 2, 2)
    np.testing.assert_allclose(t[:, 0, 0], np.exp(-(mu[0] * 100 + mu[1] * 10)), rtol=1e-6)


@pytest.mark.parametrize("lam", [0.5, 4.0, 20.0, 31.0, 40.0, 900.0, 2.5e5])
def test_poisson_mean_unbiased_and_variance_equals_mean(lam):
    draws = poisson(np.full((1, 256, 512), lam), seed=11, view=0)[0]
    n = draws.size
    assert np.all(draws == np.round(draws)) and draws.min() >= 0
    assert abs(draws.mean() - lam) < 5 * np.sqrt(lam / n)
    # var of the sample variance ~ (2 lam^2 + lam) / n for a Poisson variable
    assert abs(draws.var() - lam) < 5 * np.sqrt((2 * lam**2 + lam) / n) + 0.01 * lam * (lam >= 32)


def test_counts_are_poisson_with_flat_field_mean():
    spectrum = Spectrum.monochromatic(70.0)
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.full((1, 200, 300), 50.0, dtype=np.float32)
    n0 = 2000.0
    out = absorb(lengths, mu, spectrum, Readout(n0=n0, seed=5), view=2)
    mean = n0 * np.exp(-mu[0, 0] * 50.0)
    assert out["expected_counts"][0, 0] == pytest.approx(mean)
    assert np.all(out["flat"] == n0)
    counts = out["counts"]
    assert abs(counts.mean() - mean) < 5 * np.sqrt(mean / counts.size)
    assert counts.var() == pytest.approx(mean, rel=0.03)


def test_noise_scales_as_one_over_sqrt_n0():
    spectrum = Spectrum.monochromatic(70.0)
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.full((1, 128, 256), 100.0, dtype=np.float32)
    p_true = mu[0, 0] * 100.0
    stds = {}
    for n0 in (1e3, 1e5):
        p = absorb(lengths, mu, spectrum, Readout(n0=n0, seed=1))["line_integral"]
        assert p.mean() == pytest.approx(p_true, abs=0.01)
        stds[n0] = p.std()
        assert stds[n0] == pytest.approx(1.0 / np.sqrt(n0 * np.exp(-p_true)), rel=0.05)
    assert stds[1e3] / stds[1e5] == pytest.approx(10.0, rel=0.05)


def test_same_seed_same_image_other_seed_or_view_other_image():
    energies, photons = tube_spectrum(step=1.0)
    spectrum = spectrum_from_samples(energies, photons, 2.0)
    mu = attenuation_table({"water": WATER, "bone": BONE}, spectrum.energies_keV)
    lengths = slab_lengths(np.linspace(0, 200, 64 * 48).reshape(64, 48), 5.0, (64, 48))
    det = Detector(psf_sigma_px=0.7, electronic_noise=3.0)
    a = absorb(lengths, mu, spectrum, Readout(det, n0=1e4, seed=42), view=7)
    b = absorb(lengths, mu, spectrum, Readout(det, n0=1e4, seed=42), view=7)
    c = absorb(lengths, mu, spectrum, Readout(det, n0=1e4, seed=43), view=7)
    d = absorb(lengths, mu, spectrum, Readout(det, n0=1e4, seed=42), view=8)
    np.testing.assert_array_equal(a["line_integral"], b["line_integral"])
    assert np.mean(a["counts"] != c["counts"]) > 0.9
    assert np.mean(a["counts"] != d["counts"]) > 0.9
    assert abs(np.corrcoef((a["counts"] - a["expected_counts"]).ravel(), (c["counts"] - c["expected_counts"]).ravel())[0, 1]) < 0.05
    # a stack of views draws exactly what single views draw
    stack = absorb_views(np.stack([lengths, lengths]), mu, spectrum, Readout(det, n0=1e4, seed=42), first_view=7)
    np.testing.assert_array_equal(stack["counts"][0], a["counts"])
    np.testing.assert_array_equal(stack["counts"][1], d["counts"])


def test_blur_and_electronic_noise_variances():
    spectrum = Spectrum.monochromatic(60.0)
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.zeros((1, 256, 256), dtype=np.float32)
    n0 = 1000.0
    kernel = np.array([[0.0, 1.0, 0.0], [1.0, 4.0, 1.0], [0.0, 1.0, 0.0]])
    blurred = absorb(lengths, mu, spectrum, Readout(Detector(psf_kernel=kernel), n0=n0, seed=9))["counts"]
    inner = blurred[2:-2, 2:-2]
    expected_var = n0 * np.sum((kernel / kernel.sum()) ** 2)
    assert inner.mean() == pytest.approx(n0, rel=0.005)
    assert inner.var() == pytest.approx(expected_var, rel=0.05)
    sigma_e = 20.0
    noisy = absorb(lengths, mu, spectrum, Readout(Detector(electronic_noise=sigma_e), n0=n0, seed=9))["counts"]
    assert noisy.var() == pytest.approx(n0 + sigma_e**2, rel=0.04)
    gauss = absorb(lengths, mu, spectrum, Readout(Detector(psf_sigma_px=1.5), n0=n0, seed=9))
    assert np.allclose(gauss["expected_counts"], n0) and gauss["counts"][8:-8, 8:-8].var() < 0.2 * n0


def test_energy_integrating_weights_and_photon_counting_windows():
    spectrum = spectrum_from_samples([40.0, 80.0], [1.0, 1.0])
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.full((1, 2, 2), 100.0, dtype=np.float32)
    t = np.exp(-mu[0] * 100.0)
    ei = absorb(lengths, mu, spectrum)
    expected = -np.log((40 * t[0] + 80 * t[1]) / 120.0)
    assert ei["line_integral"][0, 0] == pytest.approx(expected, rel=1e-12)
    eta = Detector(efficiency=[[30.0, 1.0], [90.0, 0.4]])  # eta(40)=0.9, eta(80)=0.5
    weighted = absorb(lengths, mu, spectrum, Readout(eta))
    expected = -np.log((40 * 0.9 * t[0] + 80 * 0.5 * t[1]) / (40 * 0.9 + 80 * 0.5))
    assert weighted["line_integral"][0, 0] == pytest.approx(expected, rel=1e-12)
    pcd = absorb(lengths, mu, spectrum, Readout(Detector(kind="photon_counting", thresholds_keV=(20.0, 60.0)), n0=1e6, seed=1))
    assert pcd["counts"].shape == (2, 2, 2)
    assert pcd["expected_counts"][0, 0, 0] == pytest.approx(0.5e6 * t[0])
    assert pcd["expected_counts"][1, 0, 0] == pytest.approx(0.5e6 * t[1])


def test_flat_frames_add_flat_field_noise_and_bad_detectors_are_errors():
    spectrum = Spectrum.monochromatic(70.0)
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.zeros((1, 64, 64), dtype=np.float32)
    out = absorb(lengths, mu, spectrum, Readout(n0=1e4, seed=2, flat_frames=4))
    assert out["flat"].std() == pytest.approx(np.sqrt(1e4 / 4), rel=0.1)
    with pytest.raises(SceneError, match="threshold"):
        Detector(kind="photon_counting")
    with pytest.raises(SceneError, match="'kind'"):
        detector_from_spec({"kind": "film"})
    with pytest.raises(SceneError, match="unknown field"):
        detector_from_spec({"psf": 1})
    with pytest.raises(SceneError, match="attenuation table has shape"):
        absorb(lengths, np.zeros((2, 1)), spectrum)


def test_opencl_noise_draws_equal_numpy_draws(opencl_queue):
    from xray_projector.compute.physics.absorption import compound_poisson, normal
    from xray_projector.compute.opencl.detector import DetectorKernels, compound_poisson_opencl, normal_opencl

    queue = opencl_queue
    rng = np.random.default_rng(0)
    lam = np.concatenate([rng.uniform(0, 40, 20000), 10 ** rng.uniform(1, 6, 20000)]).reshape(2, 100, 200)
    var = lam * rng.uniform(1.0, 2.0, lam.shape)
    device = compound_poisson_opencl(lam, var, 2**40 + 5, 9, 0, queue)
    np.testing.assert_array_equal(device, compound_poisson(lam, var, 2**40 + 5, 9, 0))
    np.testing.assert_allclose(normal_opencl((100, 200), 2, 7, 3, 2, queue), normal((100, 200), 2, 7, 3, 2), rtol=0, atol=1e-12)
    # the whole detector chain with device noise
    spectrum = Spectrum.monochromatic(70.0)
    mu = attenuation_table({"water": WATER}, spectrum.energies_keV)
    lengths = np.full((1, 32, 48), 80.0, dtype=np.float32)
    det = Detector(psf_sigma_px=0.8, electronic_noise=2.0)
    a = absorb(lengths, mu, spectrum, Readout(det, n0=5e3, seed=4), view=1)
    b = absorb(lengths, mu, spectrum, Readout(det, n0=5e3, seed=4), view=1, kernels=DetectorKernels(queue))
    np.testing.assert_allclose(b["line_integral"], a["line_integral"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["energy_integrating", "photon_counting"])
def test_expected_signal_on_the_device_equals_numpy(kind, opencl_queue):
    """kernels/absorption.cl's energy loop adds the same terms as numpy: equal to the last bits of exp."""
    from xray_projector.compute.physics.absorption import expected_signal
    from xray_projector.compute.opencl.detector import expected_signal_opencl

    energies, photons = tube_spectrum(step=0.5)
    spectrum = spectrum_from_samples(energies, photons, 1.0)
    detector = Detector(kind=kind, thresholds_keV=(30.0, 60.0) if kind == "photon_counting" else (), efficiency=0.8)
    rng = np.random.default_rng(4)
    lengths = np.stack([rng.uniform(0, 300, (17, 23)), rng.uniform(0, 40, (17, 23))]).astype(np.float32)
    table = attenuation_table({"water": WATER, "bone": BONE}, spectrum.energies_keV)
    mean, var = expected_signal(lengths, table, spectrum, detector)
    mean_cl, var_cl = expected_signal_opencl(lengths, table, spectrum, detector, opencl_queue)
    assert mean.shape == mean_cl.shape == (detector.channels, 17, 23)
    np.testing.assert_allclose(mean_cl, mean, rtol=1e-13, atol=0)
    np.testing.assert_allclose(var_cl, var, rtol=1e-13, atol=0)
    assert mean.min() > 0


def test_layer_efficiency_is_the_absorbed_fraction_of_the_converter_layer():
    """NIST's water (XCOM): mu/rho = 0.2059 cm2/g at 60 keV, so 10 mm absorb 1 - exp(-0.2059)."""
    from xray_projector.compute.physics.absorption import layer_efficiency

    eta = layer_efficiency(WATER, 10.0)
    assert eta(np.array([60.0]))[0] == pytest.approx(1.0 - np.exp(-0.2059), rel=0.01)
    # Lambert-Beer composes: two 5 mm layers let through what one 10 mm layer does
    energies = np.array([20.0, 45.0, 90.0])
    half = layer_efficiency(WATER, 5.0)(energies)
    np.testing.assert_allclose(1.0 - (1.0 - half) ** 2, eta(energies), rtol=1e-12)
    # as a detector's efficiency: a monochromatic flat field detects that fraction of the photons
    spectrum = Spectrum.monochromatic(60.0)
    flat = absorb(np.zeros((1, 2, 3)), attenuation_table({"water": WATER}, spectrum.energies_keV), spectrum,
                  Readout(Detector(efficiency=eta)))["flat"]
    np.testing.assert_allclose(flat, eta(np.array([60.0]))[0], rtol=1e-12)
    with pytest.raises(SceneError, match="thickness"):
        layer_efficiency(WATER, 0.0)


def test_stack_path_lengths_orders_the_materials_as_asked_and_names_a_missing_one():
    from xray_projector.compute.physics.absorption import stack_path_lengths

    water = np.arange(12.0).reshape(2, 2, 3)
    bone = -water
    stack = stack_path_lengths({"path_length.water": water, "path_length.bone": bone, "line_integral": water},
                               ["bone", "water"])
    assert stack.shape == (2, 2, 2, 3)
    np.testing.assert_array_equal(stack[:, 0], bone)
    np.testing.assert_array_equal(stack[:, 1], water)
    with pytest.raises(SceneError, match="'iodine'"):
        stack_path_lengths({"path_length.water": water}, ["water", "iodine"])
