"""Scenes with energy-dependent materials, spectra and noise, end to end."""

import numpy as np
import pytest

from analytic import circular_geometry, pixel_rays, scene_dict, sphere_chord
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.shapes.primitives import uv_sphere

BALL = uv_sphere((0.0, 0.0, 0.0), 50.0, 24, 48)


def water_scene(**top):
    data = scene_dict([("ball", "water", 0, *BALL)], {"water": {"composition": "H2O", "density": 1.0}},
                      circular_geometry(detector=(32, 24), pixel_size=(6.0, 6.0), views=2))
    data.update(top)
    return data


def test_composition_materials_use_nist_mu_at_the_scene_energy():
    scene = load_scene(water_scene())
    assert scene.materials["water"].mu == pytest.approx(0.01929, rel=5e-3)  # NIST water, 70 keV
    at_40 = load_scene(water_scene(energy_keV=40.0)).materials["water"].mu
    assert at_40 == pytest.approx(0.02683, rel=1e-2)  # NIST water, 40 keV: 0.2683 cm2/g
    out = render(scene, outputs=("line_integral", "path_length"))
    np.testing.assert_allclose(out["line_integral"], scene.materials["water"].mu * out["path_length.water"], rtol=1e-6)


def test_one_energy_spectrum_equals_the_monochromatic_projection():
    mono = render(load_scene(water_scene()), outputs=("line_integral", "intensity"))
    binned = render(load_scene(water_scene(spectrum={"energies_keV": [70.0], "photons": [1.0]})),
                    outputs=("line_integral", "intensity"))
    np.testing.assert_allclose(binned["line_integral"], mono["line_integral"], atol=2e-6)
    np.testing.assert_allclose(binned["intensity"], mono["intensity"], rtol=1e-5)


def test_noise_is_seeded_unbiased_and_scales_with_photons():
    clean = render(load_scene(water_scene()))["line_integral"]
    a = render(load_scene(water_scene(spectrum=70, n0=1e5, seed=7)), outputs=("line_integral", "counts"))
    b = render(load_scene(water_scene(spectrum=70, n0=1e5, seed=7)), outputs=("line_integral", "counts"))
    c = render(load_scene(water_scene(spectrum=70, n0=1e5, seed=8)))
    np.testing.assert_array_equal(a["line_integral"], b["line_integral"])
    assert not np.array_equal(a["line_integral"], c["line_integral"])
    # relative noise of the counts is 1/sqrt(expected counts)
    expected = 1e5 * np.exp(-clean)
    z = (a["counts"] - expected) / np.sqrt(expected)
    assert abs(z.mean()) < 0.1 and z.std() == pytest.approx(1.0, rel=0.1)
    # and the noise-free limit is the monochromatic line integral
    scene = load_scene(water_scene(spectrum=70))
    o, d = pixel_rays(scene.geometry.matrices[0], 32, 24)
    assert np.max(render(scene)["line_integral"][0] - scene.materials["water"].mu * sphere_chord(o, d, np.zeros(3), 50.0)) < 1e-6


@pytest.mark.parametrize(
    "top, message",
    [
        ({"n0": -5}, "n0"),
        ({"seed": "x"}, "seed"),
        ({"energy_keV": 0}, "energy_keV"),
        ({"detector": {"kind": "film"}}, "detector"),
    ],
)
def test_bad_imaging_fields_are_named(top, message):
    with pytest.raises(SceneError, match=message):
        load_scene(water_scene(**top))


def edge_scene(rays_per_pixel, material=0.1, **top):
    """A slab between z = 100 and 110 mm whose side faces lie in planes through
    the source, so its image has a sharp straight edge at u = 10.3 px."""
    from analytic import matrices_geometry

    from xray_projector.compute.shapes.primitives import box

    vertices, triangles = box((0.103, -0.2, 100.0), (0.3, 0.2, 110.0))
    vertices[:, :2] *= vertices[:, 2:3]  # (s, t, z) -> (s z, t z, z)
    p = np.array([[100.0, 0.0, 0.0, 0.0], [0.0, 100.0, 25.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    data = scene_dict([("slab", "m", 0, vertices, triangles)], {"m": material}, matrices_geometry([p], (40, 50)))
    data["rays_per_pixel"] = rays_per_pixel
    data.update(top)
    return load_scene(data)


def pixel_area_transmission(i, j, samples=1200, transmission=lambda length: np.exp(-0.1 * length)):
    """The slab's transmission averaged over the area of pixel (i, j), by dense quadrature;
    ``transmission`` of the path length through the slab (mm)."""
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    u, v = np.meshgrid(i + offsets, j + offsets)
    s, t = u / 100.0, (v - 25.0) / 100.0
    inside = (s > 0.103) & (s < 0.3) & (np.abs(t) < 0.2)
    return float(np.mean(np.where(inside, transmission(10.0 * np.sqrt(1 + s**2 + t**2)), 1.0)))


def test_supersampling_converges_to_the_area_integral_across_an_edge():
    truth_edge = pixel_area_transmission(10, 25)  # 20 % of this pixel lies beyond the edge
    truth_inside = pixel_area_transmission(20, 25)
    contrast = 1.0 - np.exp(-1.0)
    errors = []
    for n in (1, 2, 4, 8):
        out = render(edge_scene(n), outputs=("line_integral", "intensity"))
        edge = float(out["intensity"][0, 25, 10])
        errors.append(abs(edge - truth_edge))
        assert errors[-1] <= contrast / n + 1e-6  # n x n rays resolve the covered fraction to 1/n
        # inside, the transmission varies smoothly: the centre ray is within its curvature of the mean
        assert float(out["intensity"][0, 25, 20]) == pytest.approx(truth_inside, abs=1e-5)
        np.testing.assert_allclose(out["line_integral"][0], -np.log(out["intensity"][0]), atol=2e-6)
    assert errors[-1] < errors[0] / 4
    print("edge pixel error by rays per pixel 1, 2, 4, 8:", ", ".join(f"{e:.2e}" for e in errors))


TWO_BINS = {"energies_keV": [50.0, 90.0], "photons": [0.6, 0.4], "bin_width_keV": None}  # two bins as given


def test_supersampling_with_a_spectrum_averages_the_detected_signal():
    """Rays of a pixel average the energy-weighted signal sum_b f_b E_b/E_flat exp(-mu_b L),
    not line integrals and not per energy bin after the log."""
    water = {"composition": "H2O", "density": 1.0}
    scene = edge_scene(4, water, spectrum=TWO_BINS)
    mu = [scene.materials["m"].spec.mu(np.array([e]))[0] for e in TWO_BINS["energies_keV"]]
    f, e = np.array(TWO_BINS["photons"]), np.array(TWO_BINS["energies_keV"])
    weights = f * e / np.dot(f, e)  # energy-integrating, eta = 1: the flat field reads 1

    def detected(length):
        return sum(w * np.exp(-m * length) for w, m in zip(weights, mu))

    out = render(scene, outputs=("line_integral", "intensity"))
    for i, j in ((10, 25), (20, 25), (29, 5)):
        truth = pixel_area_transmission(i, j, transmission=detected)
        contrast = 1.0 - detected(10.0)
        assert float(out["intensity"][0, j, i]) == pytest.approx(truth, abs=contrast / 4 + 1e-6)
    assert float(out["intensity"][0, 25, 20]) == pytest.approx(pixel_area_transmission(20, 25, transmission=detected),
                                                               abs=1e-5)
    np.testing.assert_allclose(out["line_integral"][0], -np.log(out["intensity"][0]), atol=2e-6)


def test_supersampling_with_noise_draws_one_poisson_number_per_pixel():
    """Noise acts on the pixel's averaged signal: inside the slab the counts have
    variance equal to their mean (noise per ray, then averaged, would give mean / n^2)."""
    a = render(edge_scene(3, n0=1e4, seed=5, spectrum=70), outputs=("line_integral", "counts"))
    b = render(edge_scene(3, n0=1e4, seed=5, spectrum=70), outputs=("line_integral", "counts"))
    np.testing.assert_array_equal(a["counts"], b["counts"])
    clean = render(edge_scene(3, spectrum=70), outputs=("counts",))["counts"][0]
    interior = (slice(8, 42), slice(12, 29))
    expected = 1e4 * clean[interior]
    z = (a["counts"][0][interior] - expected) / np.sqrt(expected)
    print(f"pixel counts inside the slab: z mean {z.mean():.3f}, std {z.std():.3f} over {z.size} pixels")
    assert abs(z.mean()) < 0.15 and z.std() == pytest.approx(1.0, rel=0.1)
