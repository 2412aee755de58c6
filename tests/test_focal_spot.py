"""Finite focal spot (compute/physics/focal_spot.py, geometry.moved_source_matrix) and cosine-weighted output."""

import math

import numpy as np
import pytest

from analytic import box_chord, circular_geometry, matrices_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.physics.focal_spot import FWHM_PER_SIGMA, FocalSpot, samples_for_penumbra
from xray_projector.compute.geometry import (
    circular_matrices,
    detector_frame,
    moved_source_matrix,
    source_position,
)
from xray_projector.compute.shapes.primitives import box, uv_sphere

SID, SDD, PIXEL = 600.0, 1000.0, 0.5
DETECTOR = (48, 32)
CENTER, RADIUS, MU = np.array([3.0, 0.0, 1.5]), 8.0, 0.05
BOX = (np.array([-5.0, -6.0, -4.0]), np.array([7.0, 9.0, 3.0]))  # a mesh whose chords are exact


def project(matrix, point):
    h = matrix @ np.r_[point, 1.0]
    return h[:2] / h[2], h[2]


def general_matrix(seed=3):
    """A camera that is not a circular-trajectory one: tilted, skewless, off-centre."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    k = np.array([[1500.0, 0.0, 37.0], [0.0, 1400.0, 21.0], [0.0, 0.0, 1.0]])
    source = np.array([40.0, -700.0, 30.0])
    return 2.5 * k @ np.hstack([q, (-q @ source)[:, None]]), k, q, source


def test_detector_frame_recovers_the_physical_camera():
    matrix, k, rotation, source = general_matrix()
    frame = detector_frame(matrix, (0.8, 0.8 * 1500 / 1400))
    np.testing.assert_allclose(frame["source"], source, atol=1e-9)
    np.testing.assert_allclose(frame["e_u"], rotation[0], atol=1e-12)
    np.testing.assert_allclose(frame["e_v"], rotation[1], atol=1e-12)
    np.testing.assert_allclose(frame["normal"], rotation[2], atol=1e-12)
    assert frame["sdd"] == pytest.approx(1500 * 0.8, rel=1e-12)


@pytest.mark.parametrize("which", ["circular", "general"])
def test_moved_source_keeps_the_detector(which):
    """The new matrix has the moved source as its null vector, maps every point of the
    detector plane to the same pixel as before, and keeps w > 0 in front."""
    if which == "circular":
        matrix, pixel = circular_matrices(SID, SDD, DETECTOR, (PIXEL, PIXEL), [37.0])[0], (PIXEL, PIXEL)
    else:
        matrix, pixel = general_matrix()[0], (0.8, 0.8 * 1500 / 1400)
    frame = detector_frame(matrix, pixel)
    moved = moved_source_matrix(matrix, pixel, (1.2, -0.7))
    expected_source = frame["source"] + 1.2 * frame["e_u"] - 0.7 * frame["e_v"]
    np.testing.assert_allclose(source_position(moved), expected_source, atol=1e-9)
    for a, b in ((0, 0), (-30.0, 12.0), (55.0, -41.0)):
        on_detector = frame["source"] + frame["sdd"] * frame["normal"] + a * frame["e_u"] + b * frame["e_v"]
        np.testing.assert_allclose(project(moved, on_detector)[0], project(matrix, on_detector)[0], atol=1e-9)
    # a point halfway: seen from the moved source it shifts on the detector by -offset * (sdd - d) / d
    halfway = frame["source"] + 0.5 * frame["sdd"] * frame["normal"]
    shift = project(moved, halfway)[0] - project(matrix, halfway)[0]
    np.testing.assert_allclose(shift * np.array(pixel), [-1.2, 0.7], atol=1e-9)
    assert project(moved, halfway)[1] > 0


def test_spot_rules_have_unit_weight_and_the_stated_moments():
    uniform = FocalSpot((1.2, 0.6), "uniform", 4)
    offsets, weights = uniform.nodes(0)
    np.testing.assert_allclose(offsets, [-0.45, -0.15, 0.15, 0.45])
    np.testing.assert_allclose(weights, 0.25)
    gauss = FocalSpot((1.0, 2.0), "gaussian", 4)
    sigma = 2.0 / FWHM_PER_SIGMA
    x, w = gauss.nodes(1)
    assert w.sum() == pytest.approx(1.0, abs=1e-15) and np.dot(w, x) == pytest.approx(0.0, abs=1e-15)
    # each cell, between quantiles k/4 of N(0, 2 s^2), against a dense midpoint integration of the density
    # (its grid cuts the cell bounds to within 4e-5 sigma, hence the tolerances)
    bounds = np.sqrt(2.0) * sigma * np.array([-np.inf, -0.6744897501960817, 0.0, 0.6744897501960817, np.inf])
    grid = (np.arange(400000) + 0.5) * (16 * sigma / 400000) - 8 * sigma
    density = np.exp(-grid**2 / (2 * sigma**2)) / (sigma * np.sqrt(2 * np.pi)) * (16 * sigma / 400000)
    for k in range(4):
        inside = (grid > bounds[k]) & (grid < bounds[k + 1])
        assert w[k] == pytest.approx(density[inside].sum(), abs=2e-5)
        assert x[k] == pytest.approx(np.dot(density[inside], grid[inside]) / density[inside].sum(), abs=1e-4 * sigma)
    positions = gauss.positions()
    assert len(positions) == 16 and sum(p for _, p in positions) == pytest.approx(1.0, abs=1e-15)


def one_object(name, mesh, **top) -> dict:
    """A scene dict of one object of material mu = MU, seen at angle 0 of the test geometry."""
    data = scene_dict([(name, "m", 0, *mesh)], {"m": MU},
                      circular_geometry(detector=DETECTOR, pixel_size=(PIXEL, PIXEL), sid=SID, sdd=SDD))
    data.update(top)
    return data


def sphere_scene(**top):
    return load_scene(one_object("ball", uv_sphere(tuple(CENTER), RADIUS, 48, 96), **top))


def box_scene(**top):
    return load_scene(one_object("box", box(tuple(BOX[0]), tuple(BOX[1])), **top))


def spot_truth(offsets, weights):
    """Sum over source positions of w exp(-mu chord), by closed-form chords of the box.

    At angle 0 the source is at (0, -sid, 0), the detector's u axis is +x and v is -z,
    so pixel (i, j) sits at x = (i - (W-1)/2) du, z = -(j - (H-1)/2) dv on the plane y = sdd - sid.
    """
    width, height = DETECTOR
    j, i = np.mgrid[0:height, 0:width]
    pixels = np.stack([(i - (width - 1) / 2) * PIXEL, np.full(i.shape, SDD - SID), -(j - (height - 1) / 2) * PIXEL], -1)
    total = np.zeros((height, width))
    for (du, dv), weight in zip(offsets, weights):
        source = np.array([du, -SID, -dv])
        d = pixels - source
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        total += weight * np.exp(-MU * box_chord(np.broadcast_to(source, d.shape), d, *BOX))
    return total


@pytest.mark.parametrize("shape", ["uniform", "gaussian"])
def test_focal_spot_image_is_the_weighted_sum_over_source_positions(shape):
    spot = {"size_mm": [1.6, 0.8], "shape": shape, "samples": 3}
    out = render(box_scene(focal_spot=spot), outputs=("line_integral", "intensity"))
    positions = FocalSpot((1.6, 0.8), shape, 3).positions()
    truth = spot_truth([p for p, _ in positions], [w for _, w in positions])
    error = np.abs(out["intensity"][0] - truth)
    print(f"{shape} focal spot: max |I - truth| {error.max():.2e}")
    assert error.max() < 1e-6
    point = render(box_scene(), outputs=("intensity",))["intensity"][0]
    blurred = np.abs(out["intensity"][0] - point).max()
    print(f"largest change from the point source: {blurred:.3f}")
    assert blurred > 0.05  # the spot visibly widens the edges
    np.testing.assert_allclose(out["line_integral"][0], -np.log(out["intensity"][0]), atol=3e-6)


def test_one_sample_or_zero_size_is_the_point_source():
    point = render(sphere_scene())["line_integral"]
    np.testing.assert_array_equal(render(sphere_scene(focal_spot={"size_mm": 1.0, "samples": 1}))["line_integral"], point)
    assert load_scene(dict(sphere_scene_dict(), focal_spot={"size_mm": [0, 0]})).focal_spot is None
    assert load_scene(dict(sphere_scene_dict(), focal_spot={"size_mm": 1.0, "samples": 1})).focal_spot is None


def sphere_scene_dict():
    return one_object("ball", uv_sphere(tuple(CENTER), RADIUS, 8, 16))


def test_focal_spot_with_supersampling_and_noise_runs_and_is_seeded():
    top = {"focal_spot": {"size_mm": 1.0, "samples": 2}, "rays_per_pixel": 2, "n0": 1e4, "seed": 3, "spectrum": 70}
    a = render(sphere_scene(**top), outputs=("line_integral", "counts", "path_length"))
    b = render(sphere_scene(**top), outputs=("line_integral",))
    np.testing.assert_array_equal(a["line_integral"], b["line_integral"])
    # path lengths are the rays' mean: the sphere's volume over the pixel footprint stays the same
    point = render(sphere_scene(), outputs=("path_length",))["path_length.m"]
    assert a["path_length.m"].sum() == pytest.approx(point.sum(), rel=2e-3)


@pytest.mark.parametrize(
    "spot, fragment",
    [
        ({"size_mm": [-1, 1]}, "size_mm"),
        ({"size_mm": "big"}, "size_mm"),
        ({"size_mm": 1, "shape": "square"}, "shape"),
        ({"size_mm": 1, "samples": 0}, "samples"),
        ({"size_mm": 1, "samples": 9}, "samples"),
        ({"size_mm": 1, "width": 2}, "width"),
        ([1, 1], "focal_spot"),
    ],
)
def test_bad_focal_spots_are_clear_errors(spot, fragment):
    with pytest.raises(SceneError, match="focal_spot") as info:
        load_scene(dict(sphere_scene_dict(), focal_spot=spot))
    assert fragment in str(info.value)


def test_cosine_weighted_output_is_the_line_integral_times_the_fdk_cosine():
    """The paper's cosine-weighted projection: depth along the principal axis, i.e. the line
    integral times sdd / sqrt(sdd^2 + x^2 + z^2) at the pixel's detector position (x, z) in mm."""
    width, height = DETECTOR
    out = render(sphere_scene(), outputs=("cosine_weighted",))
    j, i = np.mgrid[0:height, 0:width]
    x, z = (i - (width - 1) / 2) * PIXEL, (j - (height - 1) / 2) * PIXEL
    np.testing.assert_allclose(out["cosine_weighted"][0], out["line_integral"][0] * SDD / np.sqrt(SDD**2 + x**2 + z**2),
                               rtol=1e-6, atol=1e-9)


def test_cosine_weighted_output_for_a_general_camera():
    """Tilted camera, principal point (37, 21), focal lengths 1500 and 1400 px: the cosine is
    1 / sqrt(1 + ((u - 37) / 1500)^2 + ((v - 21) / 1400)^2)."""
    matrix, _, rotation, source = general_matrix()
    ball = uv_sphere(tuple(source + 700.0 * rotation[2]), 30.0, 16, 32)
    data = scene_dict([("ball", "m", 0, *ball)], {"m": MU}, matrices_geometry([matrix], (80, 60), (0.8, 0.8 * 1500 / 1400)))
    out = render(load_scene(data), outputs=("cosine_weighted", "line_integral"))
    j, i = np.mgrid[0:60, 0:80]
    cosine = 1.0 / np.sqrt(1.0 + ((i - 37.0) / 1500.0) ** 2 + ((j - 21.0) / 1400.0) ** 2)
    assert out["line_integral"][0].max() > 1.0
    np.testing.assert_allclose(out["cosine_weighted"][0], out["line_integral"][0] * cosine, rtol=1e-6, atol=1e-9)


def pixel_mean_of_edges(centres, edges, weights):
    """Pixel-area mean (pixels 1 wide at ``centres``) of the bright side x > e of sharp edges at ``edges``."""
    return (np.clip(centres[:, None] + 0.5 - edges[None, :], 0.0, 1.0) * weights[None, :]).sum(axis=1)


def pixel_mean_of_ramp(centres, width, points=4000):
    """Pixel-area mean of a continuous uniform spot's penumbra, a linear ramp ``width`` pixels wide
    (a continuous function, so a dense midpoint rule converges as points^-2)."""
    x = centres[:, None] + (np.arange(points) + 0.5) / points - 0.5
    return np.clip(x / width + 0.5, 0.0, 1.0).mean(axis=1)


@pytest.mark.parametrize("width_px", [0.3, 1.0, 2.7, 8.0, 20.0, 45.0])
def test_auto_strip_count_keeps_the_pixel_integrated_penumbra_within_one_percent(width_px):
    """Against the analytic penumbra of a continuous uniform spot, as pixels that integrate their
    area see it, at every sub-pixel position of the edge."""
    centres = np.linspace(-width_px - 2, width_px + 2, 2001)
    reference = pixel_mean_of_ramp(centres, width_px)

    def error(n):
        spot = FocalSpot((width_px, width_px), "uniform", n)  # 1 mm of spot = 1 pixel of penumbra here
        offsets, weights = spot.nodes(0)
        return np.abs(pixel_mean_of_edges(centres, offsets, weights) - reference).max()

    n = samples_for_penumbra(width_px)
    assert error(n) <= 0.0101
    if n > 1:
        assert error(n - 1) > 0.0095  # one strip fewer is not enough: the rule takes the fewest
    if width_px == 20.0:  # the figures for 3 and 8 strips
        assert error(3) == pytest.approx(0.14, abs=0.005) and error(8) == pytest.approx(0.038, abs=0.001)


def pixel_mean_of_gaussian_edge(centres, sigma):
    """Pixel-area mean of an edge blurred by a Gaussian of ``sigma`` pixels, Phi(x / sigma), in
    closed form: the antiderivative of Phi(x / s) is s (z Phi(z) + phi(z)), z = x / s."""
    def antiderivative(x):
        z = x / sigma
        phi = np.exp(-z**2 / 2) / np.sqrt(2 * np.pi)
        cdf = 0.5 * (1 + np.vectorize(math.erf)(z / np.sqrt(2)))
        return sigma * (z * cdf + phi)
    return antiderivative(centres + 0.5) - antiderivative(centres - 0.5)


@pytest.mark.parametrize("fwhm_px", [0.05, 0.3, 1.0, 2.0, 5.0, 12.0, 21.0])
def test_auto_gaussian_samples_keep_the_pixel_integrated_penumbra_within_one_percent(fwhm_px):
    """A Gaussian spot's samples against the error-function penumbra of the continuous spot, at
    every sub-pixel position of the edge; the old 3-point Gauss-Hermite rule as a counter-check."""
    sigma = fwhm_px / FWHM_PER_SIGMA
    centres = np.linspace(-6 * sigma - 2, 6 * sigma + 2, 3001)
    reference = pixel_mean_of_gaussian_edge(centres, sigma)

    def error(offsets, weights):
        return np.abs(pixel_mean_of_edges(centres, offsets, weights) - reference).max()

    n = samples_for_penumbra(fwhm_px, "gaussian")
    assert n <= 24
    assert error(*FocalSpot((fwhm_px, fwhm_px), "gaussian", n).nodes(0)) <= 0.01
    if n > 2:  # fewer samples than the rule takes are not enough (within the rule's estimate)
        assert error(*FocalSpot((fwhm_px, fwhm_px), "gaussian", n - 2).nodes(0)) > 0.01
    if fwhm_px == 5.0:  # what a 3-point Gauss-Hermite rule (the former default) leaves
        x, w = np.polynomial.hermite_e.hermegauss(3)
        assert error(x * sigma, w / w.sum()) > 0.2  # 0.24


def test_auto_samples_follow_the_scene_penumbra():
    # the box's nearest face is at y = -6, 594 mm from the source along the principal axis
    magnification = (SDD - (SID - 6.0)) / (SID - 6.0)
    for sizes in ([1.0, 0.25], [3.0, 0.0], [0.01, 0.01]):
        spot = box_scene(focal_spot={"size_mm": sizes}).focal_spot
        counts = tuple(max(1, int(np.ceil(np.sqrt(s * magnification / PIXEL / 0.08)))) for s in sizes)
        if counts == (1, 1):
            assert spot is None  # a spot too small to show is the point source
        else:
            assert spot.samples == counts
    assert box_scene(focal_spot={"size_mm": 1.0}).focal_spot.samples == (5, 5)  # 1.37 pixels of penumbra
    # FWHM 1.37 pixels: sigma 0.58, ceil(sqrt(sqrt(2 pi) 0.58 / 0.04)) = 7
    assert box_scene(focal_spot={"size_mm": 1.0, "shape": "gaussian"}).focal_spot.samples == (7, 7)
    assert box_scene(focal_spot={"size_mm": 1.0, "samples": 4}).focal_spot.samples == (4, 4)
    with pytest.raises(SceneError, match="samples"):
        box_scene(focal_spot={"size_mm": 1.0, "samples": "many"})
