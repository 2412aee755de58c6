"""A volume projected by our device projector against RTK's Joseph forward projector
(``JosephForwardProjectionImageFilter``, itk-rtk, an optional test dependency) on the same
voxels and views: RTK gets the geometry through our export (``rtk_parameters``), the volume in
its frame, RTK (x, y, z) = ours (x, z, -y) (``TO_RTK``), and returns projections with row 0 at
the bottom (``rtk_projections``).

Joseph interpolates linearly within the slices across the ray's main axis and sums one sample
per slice; we interpolate trilinearly and march half-voxel steps. On a smooth volume (two
Gaussian blobs, off centre, near zero at the box faces, where the two treat the border
differently) both are second-order accurate, so they agree to a small fraction of the signal;
a transposed, flipped or shifted volume misses by far more (the last test shows by how much).
Measured (PoCL CPU device): rms 2.5e-4 and at most 3.0e-3 of the peak line integral over 6 views
of 64 x 48 pixels; the largest differences lie on rays through the top and bottom faces, where
the blobs are still 1.5e-3 of their peak and the two treat the border differently (we fill the box
X
"""

import numpy as np
import pytest

itk = pytest.importorskip("itk", reason="itk-rtk not installed (optional test dependency: pip install itk-rtk)")
try:
    from itk import RTK as rtk
except (ImportError, AttributeError) as exc:
    pytest.skip(f"itk is installed without RTK (pip install itk-rtk): {exc}", allow_module_level=True)

from analytic import circular_geometry
from xray_projector.compute import load_scene, render
from xray_projector.compute.reconstruction.fdk import rtk_parameters, rtk_projection_origin, rtk_projections
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION

pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__ attribute:DeprecationWarning")

SHAPE = (40, 36, 40)  # i, j, k along our x, y, z
SPACING = (1.25, 1.5, 1.0)
DETECTOR, PIXEL = (64, 48), (1.25, 1.25)
BLOBS = [((4.0, -3.0, 2.0), 5.0, 0.04), ((-8.0, 6.0, -3.0), 3.5, 0.05)]  # centre (mm), sigma (mm), peak mu


def voxel_centres(origin):
    axes = [origin[a] + np.arange(SHAPE[a]) * SPACING[a] for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def smooth_volume(origin) -> np.ndarray:
    points = voxel_centres(origin)
    values = np.zeros(SHAPE)
    for centre, sigma, peak in BLOBS:
        values += peak * np.exp(-np.sum((points - centre) ** 2, axis=-1) / (2 * sigma**2))
    return values.astype(np.float32)


def rtk_joseph(values, origin, spacing, geometry):
    """RTK's Joseph projections of our (i, j, k) volume (voxel (0, 0, 0)'s centre at ``origin``,
    ``spacing`` mm), as our (V, H, W) stack (bench/volume.py uses it too)."""
    image_type = itk.Image[itk.F, 3]
    # RTK's array is [Z, Y, X] = [-y, z, x]: ours [i, j, k] -> [j reversed, k, i]
    array = np.ascontiguousarray(np.asarray(values).transpose(1, 2, 0)[::-1])
    volume = itk.image_from_array(array)
    volume.SetSpacing([float(spacing[0]), float(spacing[2]), float(spacing[1])])
    y_last = origin[1] + (values.shape[1] - 1) * spacing[1]
    volume.SetOrigin([float(origin[0]), float(origin[2]), float(-y_last)])
    params = rtk_parameters(geometry)
    rtk_geometry = rtk.ThreeDCircularProjectionGeometry.New()
    for sid, sdd, angle, offset_x, offset_y in zip(params["sid"], params["sdd"], params["gantry_angle"],
                                                   params["projection_offset_x"], params["projection_offset_y"]):
        rtk_geometry.AddProjection(float(sid), float(sdd), float(angle), float(offset_x), float(offset_y))
    source = rtk.ConstantImageSource[image_type].New()
    source.SetOrigin([*rtk_projection_origin(geometry), 0.0])
    source.SetSpacing([float(geometry.pixel_size[0]), float(geometry.pixel_size[1]), 1.0])
    source.SetSize([int(geometry.detector[0]), int(geometry.detector[1]), geometry.views])
    source.SetConstant(0.0)
    joseph = rtk.JosephForwardProjectionImageFilter[image_type, image_type].New()
    joseph.SetInput(0, source.GetOutput())
    joseph.SetInput(1, volume)
    joseph.SetGeometry(rtk_geometry)
    joseph.Update()
    return rtk_projections(itk.array_from_image(joseph.GetOutput()))


def our_projections(tmp_path, values, origin, views=6):
    np.save(tmp_path / "ct.npy", values)
    data = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "materials": {"tissue": {"mu": 0.02}},
            "objects": [{"name": "ct", "type": "volume", "material": "tissue", "values": "ct.npy", "unit": "mu",
                         "origin": list(origin), "spacing": list(SPACING)}],
            "geometry": circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=views, start_angle=10.0,
                                          principal_point_offset=[0.5, -0.25])}
    scene = load_scene(data, base_dir=tmp_path)
    return scene, render(scene)["line_integral"]


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    origin = -(np.array(SHAPE) - 1) / 2 * np.array(SPACING)
    values = smooth_volume(origin)
    scene, ours = our_projections(tmp_path_factory.mktemp("rtk_volume"), values, origin)
    return values, origin, scene, ours, rtk_joseph(values, origin, SPACING, scene.geometry)


def test_our_volume_projection_equals_rtks_joseph_projection(both):
    _, _, _, ours, theirs = both
    signal = theirs.max()
    assert signal > 0.5
    difference = ours - theirs
    rms = np.sqrt(np.mean(difference**2)) / signal
    print(f"vs RTK Joseph: rms {rms:.2e}, max {np.abs(difference).max() / signal:.2e} of the peak {signal:.3f}")
    assert rms < 5e-4 and np.abs(difference).max() < 6e-3 * signal


def test_the_comparison_sees_a_volume_moved_by_one_voxel(both, tmp_path):
    values, origin, scene, ours, theirs = both
    moved = rtk_joseph(values, origin + np.array([SPACING[0], 0.0, 0.0]), SPACING, scene.geometry)
    rms = np.sqrt(np.mean((ours - moved) ** 2)) / theirs.max()
    assert rms > 1e-2
