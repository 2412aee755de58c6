"""The beam's inverse-square and obliquity fall-off across the detector (``"inverse_square": true``).

Truth: for the circular geometry at angle 0 the source is at (0, -sid, 0) and pixel (i, j) at
x = (i - (W-1)/2) du, z = -(j - (H-1)/2) dv on the plane y = sdd - sid, so the photons per pixel
relative to the principal point are (sdd / r)^2 (inverse square) times sdd / r (the pixel's
area seen from the source), r the source-to-pixel distance.
"""

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.shapes.primitives import uv_sphere

SID, SDD, PIXEL, DETECTOR = 800.0, 1200.0, (20.0, 16.0), (32, 24)
N0 = 1e8


def ball_scene(**top):
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 60.0, 24, 48)
    data = scene_dict([("ball", "water", 0, vertices, triangles)], {"water": {"composition": "H2O", "density": 1.0}},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, sid=SID, sdd=SDD))
    data.update(top)
    return data


def falloff_truth():
    width, height = DETECTOR
    j, i = np.mgrid[0:height, 0:width]
    x, z = (i - (width - 1) / 2) * PIXEL[0], -(j - (height - 1) / 2) * PIXEL[1]
    r = np.sqrt(x**2 + SDD**2 + z**2)
    return (SDD / r) ** 3


def test_counts_fall_off_as_the_inverse_square_and_obliquity_and_line_integrals_stay():
    truth = falloff_truth()
    assert truth.min() < 0.88  # the corners get an eighth fewer photons than the centre
    common = dict(spectrum=70, n0=N0, seed=5)
    flat = render(load_scene(ball_scene(**common, inverse_square=True)), outputs=("line_integral", "counts"))
    uniform = render(load_scene(ball_scene(**common)), outputs=("line_integral", "counts"))
    clean = render(load_scene(ball_scene(spectrum=70)), outputs=("line_integral",))["line_integral"][0]
    outside = clean == 0  # vacuum: the counts are the beam itself
    assert outside.sum() > 300
    counts = flat["counts"][0].astype(np.float64)
    # Poisson(n0 cos^3) has a relative spread of 1e-4 here
    np.testing.assert_allclose(counts[outside] / N0, truth[outside], rtol=6e-4)
    np.testing.assert_allclose(uniform["counts"][0][outside] / N0, 1.0, rtol=6e-4)
    # the flat field falls off alike: line integrals keep their value, with the noise of fewer photons
    sigma = 1.0 / np.sqrt(N0 * truth * np.exp(-clean))
    z = (flat["line_integral"][0] - clean) / sigma
    assert np.abs(z).max() < 5.5 and 0.85 < z.std() < 1.15


def test_inverse_square_must_be_a_flag():
    with pytest.raises(SceneError, match="inverse_square"):
        load_scene(ball_scene(n0=N0, inverse_square="yes"))
    assert load_scene(ball_scene(n0=N0)).imaging.inverse_square is False
