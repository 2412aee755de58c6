"""Table 3 of the paper in miniature (bench/reconstruction.py at reduced size).

The static heart phantom (23 NURBS surfaces tessellated once at t = 0, chord
tolerance 0.2 mm: 15 340 triangles), 180 views over 360 degrees, detector
160 x 120 pixels of 3 mm (SID 800, SDD 1200 mm), FDK with the Shepp-Logan
kernel on 64^3 voxels of 4 mm, 70 keV, no noise, HU from
``water_calibration`` (mu_water 0.019288 /mm, mu_air 2.108e-5 /mm). The LV
ROI is the bench's: a sphere of radius 10 mm (0.4 x the LV's smallest
semi-axis) on the LV long axis at z = 0 (64 voxels), every surface that
could bound another material at least 18 mm (radius + 2 voxels) away.

The ROI's std (about 10 HU here) is the reconstruction's own floor at this
sampling (point-sampled sharp edges, the ramp filter's upper band;
docs/physics.md, "Table 3 reproduction"), identical for both projectors; the
full-size run's numbers are in docs/benchmarks.md ("Reconstruction accuracy").
Assertions:

* ours and the float64 reference: ROI means within 0.1 HU and ROI standard
  deviations within 0.05 HU of each other (the issue's targets), and the
  std of the difference volume in the ROI below 0.01 HU (float32 output
  rounding only);
* the integer-depth variant is measurably worse: the std of its difference
  to the reference is above 1 HU and over 100 x ours, its line integrals are
  off by over 100 x ours;
* blood (1.06 g/cm3, water-like, expected 60.17 HU) reads within 2.5 HU
  (with 90 views the view sampling alone takes it beyond, hence 180 views);
* no ray is unpaired in any projector.

The experiment is bench code: ``import reconstruction`` finds bench/reconstruction.py
on the sys.path entry tests/conftest.py adds, as bench's own scripts import it.
"""

import numpy as np
import pytest

from xray_projector.compute.shapes.primitives import uv_sphere


@pytest.fixture(scope="module")
def bench():
    import reconstruction

    return reconstruction


@pytest.fixture(scope="module")
def experiment(bench, opencl_device):
    """The bench's run; skipped only where tests/conftest.py finds no OpenCL device,
    a failure inside the run (a kernel that does not build, too) fails the tests."""
    settings = bench.Settings(views=180, voxels=64, detector_scale=4, workers=1, cache_dir=None)
    return bench.run(settings)


def test_geometry_helpers_on_a_sphere(bench):
    vertices, triangles = uv_sphere((1.0, 2.0, 3.0), 10.0, 32, 64)
    assert bench.winding_number((1.0, 2.0, 3.0), vertices, triangles) == pytest.approx(1.0, abs=1e-9)
    assert bench.winding_number((30.0, 2.0, 3.0), vertices, triangles) == pytest.approx(0.0, abs=1e-9)
    # inside: between the inscribed and circumscribed distance; outside: exact along a vertex ray
    d = bench.distance_to_mesh((1.0, 2.0, 5.0), vertices, triangles)
    assert 10.0 * np.cos(np.pi / 32) - 2.0 - 1e-9 <= d <= 8.0 + 1e-9
    assert bench.distance_to_mesh((1.0, 2.0, 20.0), vertices, triangles) == pytest.approx(7.0, abs=0.2)


def test_roi_lies_in_the_lv_blood_pool_near_the_mid_plane(experiment):
    roi = experiment.results["roi"]
    assert "lv_blood" in roi["inside"] and roi["owner_material"] == "blood"
    assert roi["radius_mm"] == pytest.approx(10.0)
    assert roi["clearance_mm"] >= roi["radius_mm"] + roi["margin_mm"]
    assert abs(roi["center_mm"][2]) <= 5.0
    assert roi["voxels"] >= 50


def test_projectors_are_watertight(experiment):
    for name, entry in experiment.results["variants"].items():
        assert entry["unpaired_pixels"] == 0, name


def test_ours_matches_the_float64_reference_in_the_lv(experiment):
    v = experiment.results["variants"]
    ours, ref = v["ours"], v["reference"]
    assert abs(ours["mean_hu"] - ref["mean_hu"]) <= 0.1
    assert abs(ours["std_hu"] - ref["std_hu"]) <= 0.05
    assert ours["difference_to_reference"]["std_hu"] <= 0.01
    assert experiment.results["targets"]["std_within_0.05"] and experiment.results["targets"]["mean_within_0.1"]


def test_integer_depth_is_measurably_worse(experiment):
    v = experiment.results["variants"]
    ours, integer = v["ours"], v["integer_depth"]
    assert integer["difference_to_reference"]["std_hu"] > 1.0
    assert integer["difference_to_reference"]["std_hu"] > 100.0 * ours["difference_to_reference"]["std_hu"]
    assert integer["line_integral_difference"]["max"] > 100.0 * ours["line_integral_difference"]["max"]


def test_blood_reads_its_expected_hu_near_the_mid_plane(experiment):
    results = experiment.results
    expected = results["blood_expected_hu"]
    assert expected == pytest.approx(60.17, abs=0.1)
    for name in ("reference", "ours"):
        assert abs(results["variants"][name]["mean_hu"] - expected) <= 2.5, name


def test_reference_cache_round_trip(bench, experiment, tmp_path):
    scene = experiment.scene
    first = bench.reference_projections(scene, [3, 40], cache_dir=tmp_path)
    assert first["computed"] == 2 and (tmp_path / ".gitignore").exists()
    again = bench.reference_projections(scene, [40, 3], cache_dir=tmp_path)
    assert again["computed"] == 0 and again["cached"] == 2
    np.testing.assert_array_equal(again["line_integral"][::-1], first["line_integral"])
