"""Our FDK against RTK's FDK on the same projections (itk-rtk, an optional test dependency).

Closed-form line integrals of an asymmetric ellipsoid phantom are reconstructed
twice: by ``compute.reconstruction.fdk.fdk`` and by RTK's ``FDKConeBeamReconstructionFilter``.
RTK gets its geometry only from our export (``write_rtk_geometry`` read back by
RTK's own XML reader, which also checks every written matrix against the
parameters), its projections from ``rtk_projections`` / ``rtk_projection_origin``,
and its volume in its own frame, RTK (x, y, z) = ours (x, z, -y) (``TO_RTK``).
A wrong sign, offset, row order or angle in the export moves RTK's volume
against ours, which the voxel-wise comparison sees (the last tests show by how
much).

Both use the Hann window: RTK's ``HannCutFrequency`` of ``(N/2) / (N/2 + 1)``
(``N`` the padded row length, the same power of two >= 2W as ours) makes its
frequency response equal to ours to rounding, so the volumes may differ only
by float32 rounding and by RTK skipping voxels that project within one pixel of
the detector's border (compared only inside the field of view).

Geometry: detector 64 x 48 pixels of 1.5 x 1.25 mm (non-square, so u and v
cannot be swapped unnoticed), principal point offset (0.5, -0.25) px, SID 800,
SDD 1200 mm, 180 views over 360 degrees (and 100 over +-200 degrees for the
short scans); 48^3 voxels of 1.25 mm. Measured (PoCL 3.0 CPU device, 2 cores;
about 20 s, most of it ITK loading its modules; docs/physics.md, "Comparison
with RTK"): in the field of view (55 920 voxels) the volumes differ by 1.2e-7
of the water contrast rms, 7.5e-7 at most; ROI means by <= 4e-8 relative; both
read the phantom's mu within 0.013 %. RTK's Parker short-scan weights give the
same agreement (1.4e-7 rms). With the Shepp-Logan window the rms is 2.7e-4,
all of it RTK's slightly different window definition.
"""

import numpy as np
import pytest

itk = pytest.importorskip("itk", reason="itk-rtk not installed (optional test dependency: pip install itk-rtk)")
try:
    from itk import RTK as rtk
except (ImportError, AttributeError) as exc:
    pytest.skip(f"itk is installed without RTK (pip install itk-rtk): {exc}", allow_module_level=True)

from analytic import ellipsoid_chord, pixel_rays

from xray_projector.compute.reconstruction import fdk as fdk_module
from xray_projector.compute.reconstruction.fdk import (
    TO_RTK,
    VolumeGrid,
    fdk,
    ramp_filter,
    rtk_matrices,
    rtk_parameters,
    rtk_projection_origin,
    rtk_projections,
    write_rtk_geometry,
)
from xray_projector.compute.geometry import Geometry, circular_angles, circular_matrices

# ITK's SWIG bindings warn about their own types on Python >= 3.11; nothing of ours
pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__ attribute:DeprecationWarning")

DETECTOR = (64, 48)
PIXEL = (1.5, 1.25)
SID, SDD = 800.0, 1200.0
OFFSET = (0.5, -0.25)  # principal point, pixels: exercises ProjectionOffsetX/Y

MU_WATER = 0.02  # 1/mm; the object contrast against the vacuum around it
BODY_AXES = (26.0, 22.0, 16.0)
DENSE_CENTER, DENSE_AXES = (10.0, -8.0, 5.0), (8.0, 6.0, 5.0)  # off-centre in x, y and z
POCKET_CENTER, POCKET_AXES = (-10.0, 9.0, -4.0), (5.0, 5.0, 5.0)
# additive ellipsoids: (centre, semi-axes, mu added inside)
PHANTOM = [
    ((0.0, 0.0, 0.0), BODY_AXES, MU_WATER),
    (DENSE_CENTER, DENSE_AXES, MU_WATER),
    (POCKET_CENTER, POCKET_AXES, -0.5 * MU_WATER),
]

GRID = VolumeGrid((48, 48, 48), (1.25, 1.25, 1.25))


def circular(views=180, arc=360.0):
    angles = circular_angles(views, 0.0, arc)
    return Geometry(circular_matrices(SID, SDD, DETECTOR, PIXEL, angles, OFFSET), DETECTOR, PIXEL, None, angles)


def line_integrals(geometry):
    """(V, H, W) closed-form line integrals of PHANTOM (tests/analytic.py chords)."""
    width, height = geometry.detector
    out = np.zeros((geometry.views, height, width))
    for k, matrix in enumerate(geometry.matrices):
        origins, directions = pixel_rays(matrix, width, height)
        for center, axes, mu in PHANTOM:
            out[k] += mu * ellipsoid_chord(origins, directions, center, axes)
    return out


# --------------------------------------------------------------------------- RTK side


def read_rtk_geometry(path):
    """RTK's geometry object from an XML file, via RTK's own reader."""
    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(path))
    reader.GenerateOutputInformation()  # raises if a Matrix disagrees with the parameters
    return reader.GetOutputObject()


def rtk_geometry_matrices(rtk_geometry):
    return np.array([itk.array_from_matrix(rtk_geometry.GetMatrix(k))
                     for k in range(len(rtk_geometry.GetGantryAngles()))])


def rtk_geometry_from(params, angle_sign=1.0, offset_x_sign=1.0, offset_y_sign=1.0, shift_x=0.0):
    """RTK's geometry built in memory from ``rtk_parameters``, optionally broken on purpose."""
    built = rtk.ThreeDCircularProjectionGeometry.New()
    for sid, sdd, angle, offset_x, offset_y in zip(params["sid"], params["sdd"], params["gantry_angle"],
                                                   params["projection_offset_x"], params["projection_offset_y"]):
        built.AddProjection(float(sid), float(sdd), float(angle_sign * angle % 360.0),
                            float(offset_x_sign * offset_x + shift_x), float(offset_y_sign * offset_y))
    return built


def rtk_projection_image(stack, geometry, reverse_rows=True):
    """Our (V, H, W) stack as RTK's float32 projection image (x = column, y = row, z = view)."""
    rows = rtk_projections(stack) if reverse_rows else np.ascontiguousarray(stack)
    image = itk.image_from_array(rows.astype(np.float32))
    image.SetSpacing([float(geometry.pixel_size[0]), float(geometry.pixel_size[1]), 1.0])
    origin = rtk_projection_origin(geometry)
    image.SetOrigin([origin[0], origin[1], 0.0])
    return image


def rtk_volume_source(grid):
    """An empty RTK volume holding our grid's voxel centres: RTK (X, Y, Z) = (x, z, -y).

    Identity direction, so RTK's array is [Z, Y, X] = [-y, z, x]; ``from_rtk_frame``
    turns it back into our [z, y, x]."""
    image_type = itk.Image[itk.F, 3]
    xs, ys, zs = grid.axes()
    sx, sy, sz = grid.voxel_size
    nx, ny, nz = grid.shape
    source = rtk.ConstantImageSource[image_type].New()
    source.SetOrigin([float(xs[0]), float(zs[0]), float(-ys[-1])])  # RTK Z = -y grows as y falls
    source.SetSpacing([sx, sz, sy])
    source.SetSize([nx, nz, ny])
    source.SetConstant(0.0)
    return source


def from_rtk_frame(array):
    """RTK's [Z, Y, X] = [-y, z, x] volume array as ours, [z, y, x]."""
    return np.ascontiguousarray(np.asarray(array).transpose(1, 0, 2)[:, ::-1, :])


def padded_length(width):
    """The FFT length of both ramp filters: the next power of two >= 2W."""
    return 1 << int(np.ceil(np.log2(2 * width)))


def rtk_fdk(stack, geometry, rtk_geometry, grid, window="hann", reverse_rows=True, short_scan=False):
    """RTK's FDK of our stack, returned in our frame and layout [z, y, x]."""
    image_type = itk.Image[itk.F, 3]
    projections = rtk_projection_image(stack, geometry, reverse_rows)
    if short_scan:
        parker = rtk.ParkerShortScanImageFilter[image_type].New()
        parker.SetInput(projections)
        parker.SetGeometry(rtk_geometry)
        parker.Update()
        projections = parker.GetOutput()
    source = rtk_volume_source(grid)
    reconstruction = rtk.FDKConeBeamReconstructionFilter[image_type].New()
    reconstruction.SetInput(0, source.GetOutput())
    reconstruction.SetInput(1, projections)
    reconstruction.SetGeometry(rtk_geometry)
    ramp = reconstruction.GetRampFilter()
    # RTK windows the n = N/2 + 1 rfft bins i < round(n * cut): this cut puts its
    # window's zero exactly at Nyquist, i.e. 0.5 (1 + cos(2 pi f d)), ours
    half = padded_length(geometry.detector[0]) // 2
    if window == "hann":
        ramp.SetHannCutFrequency(half / (half + 1.0))
    elif window == "shepp-logan":
        ramp.SetSheppLoganCutFrequency(1.0)  # the nearest RTK has to sinc(f d): see its test
    elif window != "ram-lak":
        raise ValueError(window)
    reconstruction.Update()
    return from_rtk_frame(itk.array_from_image(reconstruction.GetOutput()))


# --------------------------------------------------------------------------- masks


def field_of_view(geometry, grid, margin=0.5):
    """Voxels that project at least ``margin`` pixels inside the detector in every view.

    RTK interpolates only between existing pixels (u in [0, W-1)), ours also
    fades to zero just outside: the two agree only inside this mask."""
    xs, ys, zs = grid.axes()
    points = np.stack(np.broadcast_arrays(xs[None, None, :], ys[None, :, None], zs[:, None, None], 1.0), axis=-1)
    width, height = geometry.detector
    inside = np.ones(grid.array_shape, dtype=bool)
    for matrix in geometry.matrices:
        image = points @ matrix.T
        u, v = image[..., 0] / image[..., 2], image[..., 1] / image[..., 2]
        inside &= (u >= margin) & (u <= width - 1 - margin) & (v >= margin) & (v <= height - 1 - margin)
    return inside


def ellipsoid_mask(grid, center, axes, margin=0.0):
    """Voxel centres inside the ellipsoid with every semi-axis grown by ``margin`` mm."""
    xs, ys, zs = grid.axes()
    r = (((xs[None, None, :] - center[0]) / (axes[0] + margin)) ** 2
         + ((ys[None, :, None] - center[1]) / (axes[1] + margin)) ** 2
         + ((zs[:, None, None] - center[2]) / (axes[2] + margin)) ** 2)
    return r <= 1.0


def near_mid_plane(grid, half_height):
    """FDK is exact only in the mid-plane; judge the truth near it."""
    zs = grid.axes()[2]
    return np.broadcast_to((np.abs(zs) <= half_height)[:, None, None], grid.array_shape)


def rois(grid):
    """Interiors (3 mm inside every edge) of the water body, the dense insert and the pocket."""
    water = (ellipsoid_mask(grid, (0, 0, 0), BODY_AXES, -3.0) & ~ellipsoid_mask(grid, DENSE_CENTER, DENSE_AXES, 3.0)
             & ~ellipsoid_mask(grid, POCKET_CENTER, POCKET_AXES, 3.0))
    return {
        "water": (water & near_mid_plane(grid, 6.0), MU_WATER),
        "dense": (ellipsoid_mask(grid, DENSE_CENTER, DENSE_AXES, -2.0), 2.0 * MU_WATER),
        "pocket": (ellipsoid_mask(grid, POCKET_CENTER, POCKET_AXES, -2.0), 0.5 * MU_WATER),
    }


def dense_centroid(volume, grid):
    """Centroid (mm, our frame) of the voxels brighter than halfway from water to the dense insert."""
    xs, ys, zs = grid.axes()
    weights = np.where(volume > 1.5 * MU_WATER, volume, 0.0)
    total = weights.sum()
    return np.array([(weights * xs[None, None, :]).sum(), (weights * ys[None, :, None]).sum(),
                     (weights * zs[:, None, None]).sum()]) / total


def compare(ours, theirs, mask):
    """RMS and max |difference| inside ``mask``, as fractions of the water contrast."""
    difference = (ours - theirs)[mask]
    return float(np.sqrt(np.mean(difference**2))) / MU_WATER, float(np.abs(difference).max()) / MU_WATER


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """The full scan, its projections, and RTK's geometry read from our XML export."""
    geometry = circular()
    path = tmp_path_factory.mktemp("rtk") / "geometry.xml"
    write_rtk_geometry(path, geometry)
    return geometry, line_integrals(geometry), read_rtk_geometry(path)


@pytest.fixture(scope="module")
def volumes(scan, backend):
    geometry, stack, rtk_geometry = scan
    ours = fdk(stack, geometry, GRID, filter="hann", backend=backend)
    theirs = rtk_fdk(stack, geometry, rtk_geometry, GRID, window="hann")
    return ours, theirs


@pytest.fixture(scope="module")
def fov(scan):
    return field_of_view(scan[0], GRID)


# --------------------------------------------------------------------------- tests


def test_rtk_reads_our_export_and_computes_our_matrices(scan):
    geometry, _, rtk_geometry = scan
    params = rtk_parameters(geometry)
    # RTK's reader recomputed every matrix from the written parameters and found the
    # written Matrix equal; here its matrices also equal ours, and the parameters came through
    np.testing.assert_allclose(rtk_geometry_matrices(rtk_geometry), rtk_matrices(geometry), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.degrees(rtk_geometry.GetGantryAngles()), geometry.angles % 360.0, atol=1e-9)
    np.testing.assert_allclose(rtk_geometry.GetProjectionOffsetsX(), -OFFSET[0] * PIXEL[0])
    np.testing.assert_allclose(rtk_geometry.GetProjectionOffsetsY(), OFFSET[1] * PIXEL[1])
    np.testing.assert_allclose(rtk_geometry.GetSourceToIsocenterDistances(), SID)
    np.testing.assert_allclose(rtk_geometry.GetSourceToDetectorDistances(), SDD)
    # the same geometry built in memory from rtk_parameters
    built = rtk_geometry_from(params)
    np.testing.assert_allclose(rtk_geometry_matrices(built), rtk_geometry_matrices(rtk_geometry), rtol=0, atol=1e-9)


def test_rtk_volume_holds_our_voxel_centers_rotated_by_to_rtk():
    # from_rtk_frame must put at our voxel [z, y, x] the RTK voxel at TO_RTK @ (x, y, z)
    source = rtk_volume_source(GRID)
    source.UpdateOutputInformation()
    image = source.GetOutput()
    origin, spacing = np.array(image.GetOrigin()), np.array(image.GetSpacing())
    size = tuple(int(n) for n in image.GetLargestPossibleRegion().GetSize())
    np.testing.assert_array_equal(np.array(image.GetDirection()), np.eye(3))
    index = np.stack(np.meshgrid(*(np.arange(n) for n in size), indexing="ij"), axis=-1)  # [X, Y, Z, 3]
    rtk_points = (origin + index * spacing).transpose(2, 1, 0, 3)  # RTK's array layout [Z, Y, X]
    xs, ys, zs = GRID.axes()
    ours = np.stack(np.broadcast_arrays(xs[None, None, :], ys[None, :, None], zs[:, None, None]), axis=-1)
    for axis in range(3):
        np.testing.assert_allclose(from_rtk_frame(rtk_points[..., axis]), ours @ TO_RTK[axis], atol=1e-9)


def test_rtk_reader_rejects_a_matrix_that_disagrees_with_the_parameters(scan, tmp_path):
    # the reader's consistency check is what makes the written Matrix elements count
    geometry = scan[0]
    path = tmp_path / "geometry.xml"
    write_rtk_geometry(path, geometry)
    lines = path.read_text(encoding="utf-8").splitlines()
    row = lines.index("    <Matrix>") + 1
    values = lines[row].split()
    values[0] = repr(float(values[0]) * 1.001)
    lines[row] = " ".join(values)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(RuntimeError, match="not consistent"):
        read_rtk_geometry(path)


@pytest.mark.parametrize("window", ["hann", "ram-lak"])
def test_rtk_ramp_filter_equals_ours(window):
    # a row with one lit pixel: the filtered row is the filter's kernel itself
    width, spacing = DETECTOR[0], PIXEL[0]
    row = np.zeros(width)
    row[20] = 1.0
    image = itk.image_from_array(np.ascontiguousarray(np.broadcast_to(row, (1, 4, width))))
    image.SetSpacing([spacing, 1.0, 1.0])
    ramp = rtk.FFTRampImageFilter[type(image), type(image), itk.D].New()
    ramp.SetInput(image)
    half = padded_length(width) // 2
    if window == "hann":
        ramp.SetHannCutFrequency(half / (half + 1.0))
    ramp.Update()
    theirs = itk.array_from_image(ramp.GetOutput())[0]
    response = ramp_filter(width, spacing, window)
    ours = np.fft.irfft(np.fft.rfft(row, n=2 * half) * response, n=2 * half)[:width]
    print(f"\n{window}: RTK's ramp vs ours, max difference {np.abs(theirs - ours).max() / np.abs(ours).max():.1e} of the peak")
    np.testing.assert_allclose(theirs, np.broadcast_to(ours, theirs.shape), rtol=0, atol=1e-12 * np.abs(ours).max())


def test_fdk_equals_rtk_fdk_inside_the_field_of_view(volumes, fov):
    ours, theirs = volumes
    rms, worst = compare(ours, theirs, fov)
    print(f"\nFDK vs RTK (Hann), {fov.sum()} voxels in the field of view: "
          f"rms {rms:.2e}, max {worst:.2e} of the contrast {MU_WATER} /mm")
    assert fov.sum() > 0.4 * fov.size  # the comparison covers most of the volume
    assert rms < 1e-5, rms  # float32 rounding: measured 1.2e-7
    assert worst < 1e-4, worst  # measured 7.5e-7


def test_roi_means_agree_with_rtk_and_with_the_phantom(volumes):
    ours, theirs = volumes
    for name, (mask, truth) in rois(GRID).items():
        a, b = float(ours[mask].mean(dtype=np.float64)), float(theirs[mask].mean(dtype=np.float64))
        print(f"\n{name:6s} ({mask.sum():5d} voxels): ours {a:.7f}, RTK {b:.7f}, true {truth:.7f} /mm; "
              f"ours - RTK {(a - b) / truth:+.1e}, ours / true - 1 {a / truth - 1:+.3%}")
        assert abs(a - b) < 1e-5 * truth, (name, a, b)  # measured <= 4e-8
        assert abs(a - truth) < 0.005 * truth, (name, a, truth)  # measured <= 0.013 %
        assert abs(b - truth) < 0.005 * truth, (name, b, truth)


def test_both_put_the_off_center_insert_at_its_position(volumes):
    # an RTK volume in the wrong frame (or a wrong export) would move it by ~10 mm
    for name, volume in zip(("ours", "RTK"), volumes):
        centroid = dense_centroid(volume, GRID)
        print(f"\n{name} dense insert centroid {np.round(centroid, 3)} mm, true {DENSE_CENTER}")
        np.testing.assert_allclose(centroid, DENSE_CENTER, atol=0.3)


MISTAKES = {
    "rows not reversed": {},
    "angles negated": {"angle_sign": -1.0},
    "offset x negated": {"offset_x_sign": -1.0},
    "offset y negated": {"offset_y_sign": -1.0},
    "half a pixel along u": {"shift_x": 0.5 * PIXEL[0]},  # e.g. a pixel corner taken for its centre
}


@pytest.mark.parametrize("mistake", list(MISTAKES))
def test_the_comparison_sees_a_wrong_export(mistake, scan, volumes, fov):
    # each convention of the export matters: break one and RTK's volume no longer matches ours
    geometry, stack, _ = scan
    wrong_geometry = rtk_geometry_from(rtk_parameters(geometry), **MISTAKES[mistake])
    wrong = rtk_fdk(stack, geometry, wrong_geometry, GRID, reverse_rows=mistake != "rows not reversed")
    rms, worst = compare(volumes[0], wrong, fov)
    print(f"\n{mistake}: rms {rms:.2e}, max {worst:.2e} of the contrast")
    assert rms > 100 * 1e-5, (mistake, rms)  # over 100 x the tolerance the correct export meets


def rtk_shepp_logan(n, spacing, window="shepp-logan", pad_to=None):
    """Our ramp times RTK's Shepp-Logan window at cut 1: sin(x)/x, x = pi i / (2 (N/2 + 1))."""
    response = ramp_filter(n, spacing, "ram-lak", pad_to)
    x = 0.5 * np.pi * np.arange(len(response)) / len(response)
    return response * np.sinc(x / np.pi)


def test_shepp_logan_differs_from_rtk_only_by_rtks_window(scan, backend, fov, monkeypatch):
    # RTK's Shepp-Logan window is sin(x)/x with x = pi i / (2 round(n c)) over the
    # n = N/2 + 1 rfft bins (cut c <= 1): c = 1 stretches ours, sinc(i / N), by
    # (N/2 + 1) / (N/2), and no cut gives it exactly. That stretch is all that
    # differs: with RTK's window in our filter the volumes agree as for Hann.
    geometry, stack, rtk_geometry = scan
    ours = fdk(stack, geometry, GRID, filter="shepp-logan", backend=backend)
    theirs = rtk_fdk(stack, geometry, rtk_geometry, GRID, window="shepp-logan")
    rms, worst = compare(ours, theirs, fov)
    water, truth = rois(GRID)["water"]
    water_difference = float(ours[water].mean(dtype=np.float64) - theirs[water].mean(dtype=np.float64)) / truth
    monkeypatch.setattr(fdk_module, "ramp_filter", rtk_shepp_logan)
    same_window = fdk(stack, geometry, GRID, filter="shepp-logan", backend=backend)
    rms_same, worst_same = compare(same_window, theirs, fov)
    print(f"\nFDK vs RTK (Shepp-Logan): rms {rms:.2e}, max {worst:.2e} of the contrast, water ROI mean "
          f"{water_difference:+.1e}; with RTK's window: rms {rms_same:.2e}, max {worst_same:.2e}")
    assert rms < 1e-3, rms  # measured 2.7e-4
    assert abs(water_difference) < 1e-4  # measured 3e-6
    assert rms_same < 1e-5 and worst_same < 1e-4, (rms_same, worst_same)  # measured 1.7e-7, 1.3e-6


@pytest.mark.parametrize("arc", [200.0, -200.0])
def test_short_scan_parker_weights_equal_rtks(arc, backend, tmp_path):
    # RTK weights its short scan with its own ParkerShortScanImageFilter (its own
    # delta, fan-angle sign and first angle); ours picks Parker weights by itself.
    # Fan half-angle atan(48.75 / 1200) = 2.3 degrees < delta = 10 degrees.
    geometry = circular(views=100, arc=arc)
    stack = line_integrals(geometry)
    path = tmp_path / "geometry.xml"
    write_rtk_geometry(path, geometry)
    ours = fdk(stack, geometry, GRID, filter="hann", backend=backend)
    theirs = rtk_fdk(stack, geometry, read_rtk_geometry(path), GRID, window="hann", short_scan=True)
    rms, worst = compare(ours, theirs, field_of_view(geometry, GRID))
    water, truth = rois(GRID)["water"]
    mean = float(ours[water].mean(dtype=np.float64))
    print(f"\nshort scan {arc:+.0f} degrees vs RTK (Parker, Hann): rms {rms:.2e}, max {worst:.2e} of the contrast; "
          f"water ours / true - 1 {mean / truth - 1:+.3%}")
    assert rms < 1e-5, rms  # measured 1.4e-7; a flipped fan-angle sign gives 2.6e-2, delta 20 % too big 1.5e-3
    assert worst < 1e-4, worst
    assert abs(mean - truth) < 0.005 * truth
