"""Scenes with energy-dependent materials, spectra and noise, end to end."""

import numpy as np
import pytest

from analytic import circular_geometry, pixel_rays, scene_dict, sphere_chord
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.primitives import uv_sphere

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
