"""The RTK export of a cylindrical detector (``RadiusCylindricalDetector`` in RTK's geometry XML)
against RTK itself (itk-rtk, an optional test dependency): RTK reads the file with its own
reader and projects a ball analytically (``RayEllipsoidIntersectionImageFilter``, which follows
RTK's curved-detector rays); its chords must equal the float64 chords along our pixel rays,
built in closed form on the cylinder (tests/test_cylindrical_detector.py).
"""

import numpy as np
import pytest

itk = pytest.importorskip("itk", reason="itk-rtk not installed (optional test dependency: pip install itk-rtk)")
try:
    from itk import RTK as rtk
except (ImportError, AttributeError) as exc:
    pytest.skip(f"itk is installed without RTK (pip install itk-rtk): {exc}", allow_module_level=True)

from analytic import sphere_chord
from test_cylindrical_detector import DETECTOR, PIXEL, SDD, cylindrical, pixel_centres, rays
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.reconstruction.fdk import rtk_projection_origin, rtk_projections, write_rtk_geometry

pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__ attribute:DeprecationWarning")

TO_RTK = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # RTK (x, y, z) = ours (x, z, -y)
CENTRE, RADIUS = np.array([70.0, 30.0, -5.0]), 45.0  # well off the axis: seen at wide fan angles
ANGLES = [-35.0, 55.0, 145.0, 235.0]


def rtk_ball_projections(path, geometry) -> np.ndarray:
    """RTK's analytic chords of the ball on the geometry RTK reads from ``path``, as (V, H, W) in our row order."""
    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(path))
    reader.GenerateOutputInformation()
    theirs = reader.GetOutputObject()
    image_type = itk.Image[itk.F, 3]
    source = rtk.ConstantImageSource[image_type].New()
    origin = rtk_projection_origin(geometry)
    source.SetOrigin([origin[0], origin[1], 0.0])
    source.SetSpacing([float(PIXEL[0]), float(PIXEL[1]), 1.0])
    source.SetSize([DETECTOR[0], DETECTOR[1], geometry.views])
    source.SetConstant(0.0)
    ball = rtk.RayEllipsoidIntersectionImageFilter[image_type, image_type].New()
    ball.SetInput(source.GetOutput())
    ball.SetGeometry(theirs)
    ball.SetDensity(1.0)
    ball.SetAxis([RADIUS] * 3)
    ball.SetCenter([float(x) for x in TO_RTK @ CENTRE])
    ball.Update()
    return rtk_projections(itk.array_from_image(ball.GetOutput()))  # its rows reversed back to ours


@pytest.mark.parametrize("radius, offset", [(None, (0.0, 0.0)), (1500.0, (2.5, -1.5))])
def test_rtk_projects_a_ball_on_our_exported_cylinder_along_our_rays(tmp_path, radius, offset):
    extra = {} if radius is None else {"detector_radius": radius}
    geometry = read_geometry(cylindrical(views=len(ANGLES), start_angle=ANGLES[0], principal_point_offset=list(offset),
                                         **extra), "t")
    write_rtk_geometry(tmp_path / "cylinder.xml", geometry)
    assert f"<RadiusCylindricalDetector>{radius or SDD:g}</RadiusCylindricalDetector>" in \
        (tmp_path / "cylinder.xml").read_text().replace(".0<", "<")
    theirs = rtk_ball_projections(tmp_path / "cylinder.xml", geometry)
    for k, angle in enumerate(ANGLES):
        # a principal point moved by +offset puts every pixel -offset along the arc and the rows
        ours = sphere_chord(*rays(*pixel_centres(angle, radius or SDD, shift=(-offset[0], -offset[1]))), CENTRE, RADIUS)
        assert np.count_nonzero(ours > 10.0) > 50
        np.testing.assert_allclose(theirs[k], ours, atol=1e-3)
