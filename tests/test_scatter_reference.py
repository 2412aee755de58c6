"""The numpy Monte Carlo scatter reference (tests/scatter_reference.py, issue 18) against
xraylib's differential cross sections and Lambert-Beer: what it must get right before its
scatter images can judge a scatter model."""

import numpy as np
import pytest
import xraylib

from scatter_reference import Setup, Water, rotate, sample_compton, sample_rayleigh, transport

WATER = Water()


@pytest.mark.parametrize("energy", [30.0, 60.0, 120.0])
@pytest.mark.parametrize("kind", ["compton", "rayleigh"])
def test_sampled_angles_follow_xraylib_differential_cross_sections(kind, energy):
    """Histogram of cos(theta) for oxygen against 2 pi DCS(theta) integrated over each bin."""
    rng = np.random.default_rng(3)
    count = 100_000
    oxygen = np.full(count, WATER.zs.index(8))
    energies = np.full(count, energy)
    cos = sample_compton(energies, oxygen, WATER, rng)[0] if kind == "compton" else sample_rayleigh(energies, oxygen, WATER, rng)
    edges = np.linspace(-1.0, 1.0, 21)
    observed = np.histogram(cos, edges)[0] / count
    dcs = xraylib.DCS_Compt if kind == "compton" else xraylib.DCS_Rayl
    fine = np.linspace(-1.0, 1.0, 4001)
    density = np.array([dcs(8, energy, float(np.arccos(c))) for c in 0.5 * (fine[1:] + fine[:-1])])
    cumulative = np.concatenate([[0.0], np.cumsum(density * np.diff(fine))])
    expected = np.diff(np.interp(edges, fine, cumulative)) / cumulative[-1]
    sigma = np.sqrt(expected * (1 - expected) / count)
    assert np.all(np.abs(observed - expected) < 5 * sigma + 1e-4)
    # the sampler's normalisation is the cross section's: xraylib's DCS integrates to its CS within 1 %
    total = (xraylib.CS_Compt if kind == "compton" else xraylib.CS_Rayl)(8, energy)
    assert 2 * np.pi * cumulative[-1] == pytest.approx(total, rel=1e-2)


def test_compton_energy_follows_the_compton_formula_and_rotation_keeps_the_angle():
    rng = np.random.default_rng(5)
    energies = np.full(1000, 80.0)
    cos, scattered = sample_compton(energies, np.zeros(1000, int), WATER, rng)
    np.testing.assert_allclose(scattered, 80.0 / (1 + 80.0 / 510.99895 * (1 - cos)), rtol=1e-12)
    directions = rng.normal(size=(1000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    turned = rotate(directions, cos, rng)
    np.testing.assert_allclose(np.einsum("ij,ij->i", directions, turned), cos, atol=1e-12)


def test_unscattered_photons_follow_lambert_beer_through_the_cylinder():
    """A thin cylinder (so enough photons get through): the primary image against
    E exp(-mu chord) times the solid angle of each pixel, mu = xraylib's total for water."""
    setup = Setup(sid=1000.0, sdd=1500.0, radius=30.0, half_height=60.0, detector=(8, 8), pixel_mm=10.0)
    count = 300_000
    primary, scatter = transport(setup, [60.0], [1.0], count, seed=2, water=WATER)
    mu = xraylib.CS_Total_CP("H2O", 60.0) / 10.0
    j, i = np.mgrid[0:8, 0:8]
    x, z = (i - 3.5) * 10.0, -(j - 3.5) * 10.0
    r = np.sqrt(x**2 + z**2 + 1500.0**2)
    d = np.stack([x, np.full(x.shape, 1500.0), z], -1) / r[..., None]
    # chord of the ray from (0, -1000, 0) through the cylinder x^2 + y^2 <= 30^2 (|z| stays below 60)
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = -1000.0 * d[..., 1]
    c = 1000.0**2 - 30.0**2
    chord = 2 * np.sqrt(np.maximum(b * b - a * c, 0)) / a
    # energy times the solid angle of a 10 mm pixel (area cos / r^2) over 4 pi, per emitted photon, times
    # the count: photons aim uniformly at the 80 x 80 mm detector, each weighted by the solid angle it stands for
    expected = count * 60.0 * 10.0**2 * (1500.0 / r) / r**2 / (4 * np.pi) * np.exp(-mu * chord)
    photons_per_pixel = count / 64 * np.exp(-mu * chord)
    z_scores = (primary - expected) / (expected / np.sqrt(photons_per_pixel))
    assert np.abs(z_scores).max() < 5 and abs(z_scores.mean()) < 1
